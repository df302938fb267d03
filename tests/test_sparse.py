"""The sparse SP (dfsb.sparse) against the exact GP, finite differences and a hand numpy SGPR."""

import math

import numpy as np
import pytest
import torch

from dfsb.data import Trajectory, WindowSpec
from dfsb.errors import ModelError
from dfsb.gp import CompiledMean, ExactGP
from dfsb.kernels import RBF, Block
from dfsb.model import DynamicsModel
from dfsb.physics import PhysicalModel, build_kernel
from numdiff import central_differences
from dfsb.sparse import (PrimalFeatures, SparseGP, greedy_variance, select_inducing,
                         split_kernel)

PHYSICS = PhysicalModel.from_toml("""
target = "a"
[[term]]
factors = [{var = "a", order = 2}, {var = "b", fn = "cos"}]
[[term]]
factors = [{var = "a", order = 1, power = 2}, {var = "b", fn = "sin", scale = 2}]
[[term]]
factors = [{var = "b", fn = "sin"}]
[[term]]
factors = []
""")
LAYOUT = {"a": slice(0, 4), "b": slice(4, 8)}


def data(n=60, seed=0):
    rng = np.random.default_rng(seed)
    X = torch.tensor(rng.normal(size=(n, 8)))
    y = torch.sin(X[:, 0]) + X[:, 5] * X[:, 1] + 0.1 * torch.tensor(rng.normal(size=n))
    return X, y


def kernel(kind="sp", seed=0, X=None):
    torch.manual_seed(seed)
    k = build_kernel(kind, LAYOUT, ["a", "b"], [], 0.1, physics=PHYSICS, lags=3)
    k.init_from_data(X)
    with torch.no_grad():
        for p in k.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return k


def pair(kind="sp", m=None, method="titsias", noise=0.05):
    X, y = data()
    k = kernel(kind, X=X)
    center = kind == "np"
    ex = ExactGP(k, center=center)
    ex.set_data(X, y)
    sp = SparseGP(k, m=m or len(X), center=center, method=method)
    sp.set_data(X, y)
    if m is None:
        sp.set_inducing(X)
    else:
        sp.choose_inducing(0)
    with torch.no_grad():
        ex.log_noise.fill_(math.log(noise))
        sp.log_noise.fill_(math.log(noise))
    return ex, sp


def grads(gp, fn):
    gp.zero_grad(set_to_none=True)
    v = float(fn())
    return v, torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1)
                         for p in gp.parameters()])


def test_primal_features_reproduce_the_pi_kernel():
    X, _ = data()
    primal, rbf = split_kernel(kernel("sp", X=X))
    pf = PrimalFeatures(primal)
    Phi, g = pf.features(X), pf.log_g().exp().detach()
    K = sum(t(X, X) for t in primal).detach()
    assert rbf is not None
    # a degree-p factor on d inputs has comb(d + p - 1, p) symmetric monomials
    expected = 0
    for k in primal:
        parts = list(k.parts) if hasattr(k, "parts") else [k]
        expected += math.prod(math.comb(q.inputs.out_dim + q.degree - 1, q.degree)
                              for q in parts if hasattr(q, "degree"))
    assert pf.p == expected
    # second differences of a (2) x cos(b_k); squared first differences (3 values: 6 monomials)
    # x sin(2 b_k); sin(b_k); the constant (docs/decisions.md: the factor rules)
    assert pf.p == expected == 2 * 1 + 6 * 1 + 1 + 1
    assert torch.allclose((Phi * g) @ Phi.T, K, rtol=1e-12, atol=1e-12 * float(K.abs().max()))


def test_primal_pi_equals_the_exact_pi_gp():
    ex, sp = pair("pi")
    assert float(sp.nll().detach()) == pytest.approx(float(ex.nll().detach()), rel=1e-10)
    Xs = data(15, seed=3)[0]
    m1, v1 = ex.predict(Xs)
    m2, v2 = sp.predict(Xs)
    assert torch.allclose(m1, m2, rtol=1e-8, atol=1e-8)
    assert torch.allclose(v1, v2, rtol=1e-8, atol=1e-8)


@pytest.mark.parametrize("kind", ["sp", "np"])
def test_titsias_with_all_points_as_inducing_equals_the_exact_gp(kind):
    ex, sp = pair(kind)
    assert float(sp.nll().detach()) == pytest.approx(float(ex.nll().detach()), rel=1e-5)
    Xs = data(15, seed=3)[0]
    m1, v1 = ex.predict(Xs)
    m2, v2 = sp.predict(Xs)
    assert torch.allclose(m1, m2, rtol=1e-4, atol=1e-5)
    assert torch.allclose(v1, v2, rtol=1e-3, atol=1e-5)


@pytest.mark.parametrize("m", [5, 20, 40])
def test_titsias_bound_is_below_the_log_marginal_likelihood(m):
    ex, sp = pair("sp", m=m)
    assert float(sp.nll().detach()) >= float(ex.nll().detach()) - 1e-9      # -F/n >= -log p(y)/n


def test_fitc_is_not_a_bound_but_exact_at_all_points():
    ex, sp = pair("sp", method="fitc")
    assert float(sp.nll().detach()) == pytest.approx(float(ex.nll().detach()), rel=1e-5)


@pytest.mark.parametrize("kind,method", [("sp", "titsias"), ("np", "titsias"), ("sp", "fitc"),
                                         ("pi", "titsias")])
def test_analytic_gradient_matches_autograd_and_central_differences(kind, method):
    _, sp = pair(kind, m=12, method=method)
    v1, g1 = grads(sp, sp.nll_and_grad)

    def ref():
        v = sp.nll()
        v.backward()
        return v.detach()
    v2, g2 = grads(sp, ref)
    assert v1 == pytest.approx(v2, rel=1e-12)
    assert torch.allclose(g1, g2, rtol=1e-9, atol=1e-11)
    fd = central_differences(sp, lambda: sp.nll().detach())
    assert np.allclose(g1.numpy(), fd, rtol=1e-4, atol=1e-6)


def test_sparse_rbf_posterior_matches_a_hand_numpy_sgpr():
    X, y = data()
    k = RBF(Block("x", {"x": slice(0, 8)}))
    sp = SparseGP(k, m=10, center=True)
    sp.set_data(X, y)
    sp.choose_inducing(1)
    with torch.no_grad():
        k.log_lengthscale.fill_(0.4)
        k.log_outputscale.fill_(0.2)
        sp.log_noise.fill_(math.log(0.1))
    Xs = data(7, seed=5)[0]
    mu, var = sp.predict(Xs)

    def kern(A, B):
        ls, s2 = math.exp(0.4), math.exp(0.4)
        d = ((A[:, None, :] - B[None, :, :]) / ls) ** 2
        return s2 * np.exp(-0.5 * d.sum(-1))
    Xn, Zn, Xsn = X.numpy(), sp.Z.numpy(), Xs.numpy()
    yc = (y.numpy() - y.numpy().mean()) / y.numpy().std()
    s2 = 0.1
    Kuu = kern(Zn, Zn) + 1e-6 * math.exp(0.4) * np.eye(10)
    Kuf, Kus = kern(Zn, Xn), kern(Zn, Xsn)
    Sig = np.linalg.inv(Kuu + Kuf @ Kuf.T / s2)           # Titsias (2009), eq. 6 / 10
    mu_ref = Kus.T @ Sig @ Kuf @ yc / s2
    var_ref = (math.exp(0.4) - np.einsum("ij,ij->j", Kus, np.linalg.solve(Kuu, Kus))
               + np.einsum("ij,ij->j", Kus, Sig @ Kus))
    F = (-0.5 * len(yc) * math.log(2 * math.pi)
         - 0.5 * np.linalg.slogdet(Kuf.T @ np.linalg.solve(Kuu, Kuf) + s2 * np.eye(len(yc)))[1]
         - 0.5 * yc @ np.linalg.solve(Kuf.T @ np.linalg.solve(Kuu, Kuf) + s2 * np.eye(len(yc)), yc)
         - 0.5 * (len(yc) * math.exp(0.4) - np.trace(Kuf.T @ np.linalg.solve(Kuu, Kuf))) / s2)
    assert float(sp.nll().detach()) == pytest.approx(-F / len(yc), rel=1e-9)
    scale = y.numpy().std()
    assert np.allclose(mu.numpy(), mu_ref * scale + y.numpy().mean(), rtol=1e-8, atol=1e-10)
    assert np.allclose(var.numpy(), var_ref * scale ** 2, rtol=1e-7, atol=1e-10)


def test_compiled_mean_of_a_sparse_model_equals_its_prediction():
    _, sp = pair("sp", m=12)
    Xs = data(9, seed=4)[0]
    ref, _ = sp.predict(Xs, with_var=False)
    cm = CompiledMean(sp)
    assert torch.allclose(cm(Xs), ref, rtol=1e-10, atol=1e-10)
    assert np.allclose(cm.numpy(Xs.numpy()), ref.numpy(), rtol=1e-10, atol=1e-10)
    assert torch.allclose(sp.mean_function()(Xs), ref, rtol=1e-10, atol=1e-10)


def test_inducing_windows_are_distinct_and_seeded():
    X, _ = data(200)
    k = RBF(Block("x", {"x": slice(0, 8)}))
    a, b = select_inducing(k, X, 30, seed=2), select_inducing(k, X, 30, seed=2)
    assert torch.equal(a, b) and len(set(a.tolist())) == 30
    dup = torch.cat([X[:5], X[:5]])
    assert len(select_inducing(k, dup, 10)) == 5          # only distinct windows


def test_sparse_fit_predicts_and_survives_save_and_load(tmp_path):
    rng = np.random.default_rng(0)
    t = np.arange(600) * 0.01
    u = np.sin(1.3 * t) + 0.5 * np.sin(3.1 * t + 1)
    q = np.cumsum(np.cumsum(u)) * 1e-4
    traj = Trajectory(t=t, columns={"q": q, "u": u + 0.01 * rng.normal(size=t.size)},
                      source="toy")
    phys = PhysicalModel.from_toml('target = "u"\n[[term]]\nfactors = [{var = "q", order = 2}]\n'
                                   '[[term]]\nfactors = [{var = "q", order = 1}]\n')
    spec = WindowSpec(task="inverse", target="u", positions=("q",), lags=4)
    model = DynamicsModel.create("sp", spec, 0.01, physics=phys, sparse=20)
    model.fit([traj], max_points=None, max_iter=30)
    assert isinstance(model.gp, SparseGP) and model.gp.Z.shape[0] == 20
    w = model.windows([traj], max_points=None)
    mean, var = model.predict(w.X)
    assert np.sqrt(np.mean((mean.numpy() - w.y) ** 2)) < 0.2 * np.std(w.y)
    assert torch.all(var >= 0)
    model.save(tmp_path / "m.pt")
    back = DynamicsModel.load(tmp_path / "m.pt")
    assert isinstance(back.gp, SparseGP) and back.config.sparse == 20
    assert torch.allclose(back.predict(w.X)[0], mean, rtol=1e-12, atol=1e-12)


def test_sparse_engine_rejects_what_has_no_weight_space():
    from dfsb.kernels import Poly, Product
    x = Block("x", {"x": slice(0, 3)})
    with pytest.raises(ModelError):
        SparseGP(Product(Poly(x), RBF(x)))
    with pytest.raises(ModelError):
        SparseGP(RBF(x) + RBF(x))
    with pytest.raises(ModelError):
        SparseGP(RBF(x), m=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_sparse_fit_on_cuda_equals_the_cpu_fit():
    X, y = data(200)
    fits = []
    for device in ("cpu", "cuda"):
        gp = SparseGP(kernel("sp", X=X), m=20, center=False)
        gp.fit(X, y, max_iter=20, device=device)
        fits.append(gp.predict(X[:10])[0])
    assert torch.allclose(fits[0], fits[1], rtol=1e-6, atol=1e-8)


def test_cli_fit_sparse_and_device_errors(tmp_path):
    from dfsb.cli import main
    from dfsb.data import save_trajectory
    t = np.arange(800) * 0.01
    u = np.sin(1.3 * t) + 0.5 * np.sin(3.1 * t + 1)
    traj = Trajectory(t=t, columns={"q": np.cumsum(np.cumsum(u)) * 1e-4, "u": u}, source="toy")
    save_trajectory(traj, tmp_path / "d.npz")
    base = ["fit", "--data", str(tmp_path / "d.npz"), "--task", "inverse", "--target", "u",
            "--positions", "q", "--model", "np", "--lags", "4", "--max-iter", "5", "--quiet",
            "--out", str(tmp_path / "m.pt")]
    assert main(base + ["--sparse", "16"]) == 0
    model = DynamicsModel.load(tmp_path / "m.pt")
    assert model.config.sparse == 16 and model.gp.X.shape[0] == 800 - 1 - 3   # every window
    assert main(base + ["--sparse", "16", "--max-points", "100"]) == 0
    assert DynamicsModel.load(tmp_path / "m.pt").gp.X.shape[0] == 100
    assert main(base + ["--max-points", "-1"]) == 2
    assert main(base + ["--optimise-inducing"]) == 2             # needs --sparse
    Z0 = DynamicsModel.load(tmp_path / "m.pt").gp.Z
    assert main(base + ["--sparse", "16", "--max-points", "100", "--optimise-inducing"]) == 0
    moved = DynamicsModel.load(tmp_path / "m.pt")
    assert moved.gp.Z.shape == Z0.shape and not moved.gp.Z.requires_grad
    if not torch.cuda.is_available():
        assert main(base + ["--sparse", "16", "--device", "cuda"]) == 2
    assert main(base + ["--inducing-rule", "greedy-variance"]) == 2  # needs --sparse
    assert main(base + ["--sparse", "16", "--max-points", "100",
                        "--inducing-rule", "greedy-variance"]) == 0
    greedy = DynamicsModel.load(tmp_path / "m.pt").gp
    assert (greedy.Z[:, None, :] == greedy.X[None]).all(-1).any(1).all()    # training windows


def test_hyper_points_trains_on_a_subset_and_predicts_from_every_window():
    X, y = data(300, seed=2)
    gp = SparseGP(kernel("sp", X=X), m=15, center=False)
    gp.fit(X, y, max_iter=10, hyper_points=100)
    assert gp.X.shape[0] == 300
    mean, _ = gp.predict(X[:20], with_var=False)
    # the same hyperparameters, Z and standardisation: the posterior of all 300 windows
    ref = SparseGP(gp.kernel, m=15, center=False)
    ref.log_noise.data.copy_(gp.log_noise.data)
    ref.X, ref.y, ref.y_scale, ref.y_mean = gp.X, gp.y, gp.y_scale, gp.y_mean
    ref.set_inducing(gp.Z)
    assert torch.allclose(ref.predict(X[:20], with_var=False)[0], mean, rtol=1e-12, atol=1e-12)
    sub = SparseGP(gp.kernel, m=15, center=False)
    sub.log_noise.data.copy_(gp.log_noise.data)
    sub.X, sub.y, sub.y_scale, sub.y_mean = gp.X[::3], gp.y[::3], gp.y_scale, gp.y_mean
    sub.set_inducing(gp.Z)
    assert not torch.allclose(sub.predict(X[:20], with_var=False)[0], mean, rtol=1e-6)


@pytest.mark.parametrize("kind", ["np", "sp"])
def test_inducing_window_gradient_matches_autograd_and_central_differences(kind):
    """dF/dZ of `nll_and_grad` (K_uu by autograd, K_uf by the closed-form chain) against
    autograd of the whole dense bound and central differences of it."""
    from dfsb.sparse import _WithInducing
    _, sp = pair(kind, m=7)
    joint = _WithInducing(sp)
    try:
        joint.zero_grad()
        v1 = float(sp.nll_and_grad())
        g1 = sp.Z.grad.clone()
        joint.zero_grad()
        v2 = sp.nll()
        v2.backward()
        g2 = sp.Z.grad.clone()
        assert v1 == pytest.approx(float(v2.detach()), rel=1e-12)
        assert torch.allclose(g1, g2, rtol=1e-8, atol=1e-10)
        n, k = len(joint._vector()), sp.Z.numel()
        fd = central_differences(joint, lambda: sp.nll().detach(), range(n - k, n))
        assert np.allclose(g1.reshape(-1).numpy(), fd, rtol=1e-4, atol=1e-6)
        assert np.abs(fd).max() > 1e-4          # the bound does depend on Z here
    finally:
        joint.release()
    assert not sp.Z.requires_grad


def test_optimising_the_inducing_windows_improves_the_bound():
    X, y = data(n=120)
    fits = {}
    for opt in (False, True):
        sp = SparseGP(kernel("sp", X=X), m=6)
        sp.fit(X, y, max_iter=40, optimise_inducing=opt)
        with torch.no_grad():
            fits[opt] = (float(sp.nll()), sp.Z.clone())
    assert fits[True][0] < fits[False][0]
    # the optimised Z are no longer training windows
    assert not any(torch.equal(z, x) for z in fits[True][1] for x in X)


def test_inducing_first_trains_the_windows_and_stays_a_lower_bound():
    """`inducing_first` (Z with the hyperparameters, then the hyperparameters at that Z): the
    windows leave the training windows, and the trained -F/n is no lower than the exact GP's
    NLL/n at the same hyperparameters (Titsias 2009: F <= log p(y) for any Z)."""
    X, y = data(n=120)
    sp = SparseGP(RBF(Block("x", {"x": slice(0, 8)})), m=6)
    report = sp.fit(X, y, max_iter=30, inducing_first=True)
    assert not any(torch.equal(z, x) for z in sp.Z for x in X)
    exact = ExactGP(sp.kernel)
    exact.set_data(X, y)
    with torch.no_grad():
        exact.log_noise.copy_(sp.log_noise)
        bound, nll = float(sp.nll()), float(exact.nll())
    assert report.nll == pytest.approx(bound, rel=1e-6)
    assert nll <= bound + 1e-9
    assert bound < 0.5 * math.log(2 * math.pi * math.e) - 0.1     # it explains the data


def test_sparse_sp_is_trained_physics_first_and_holds_it():
    """The sparse SP's physics hyperparameters are those of the PI part fitted alone (exactly,
    in weight space) on the same windows, its bound is no worse than PI's marginal likelihood,
    and with an effect the physics misses its RBF part picks it up (as the exact SP's does,
    tests/test_gp.py)."""
    from test_gp import _sp_toy
    make, X, y = _sp_toy(missing=0.4)
    pi, sp = SparseGP(make("pi"), center=False), SparseGP(make("sp"), m=20, center=False)
    r_pi = pi.fit(X, y, max_iter=60)
    r_sp = sp.fit(X, y, max_iter=60)
    for (n1, p1), (n2, p2) in zip(pi.kernel.named_parameters(), sp.kernel.physics.named_parameters()):
        assert n1 == n2 and torch.allclose(p1, p2)
    assert r_sp.nll <= r_pi.nll + 1e-6
    e_pi = float((pi.predict(X, with_var=False)[0] - y).square().mean().sqrt())
    e_sp = float((sp.predict(X, with_var=False)[0] - y).square().mean().sqrt())
    assert e_sp < 0.5 * e_pi
    SparseGP.physics_first = False        # the joint policy moves the physics hyperparameters
    try:
        joint = SparseGP(make("sp"), m=20, center=False)
        joint.fit(X, y, max_iter=60)
    finally:
        SparseGP.physics_first = True
    assert not all(torch.allclose(p1, p2) for p1, p2 in
                   zip(pi.kernel.parameters(), joint.kernel.physics.parameters()))


def test_a_bound_that_lost_its_precision_is_refused_not_kept():
    """-F/n >= log(2 pi s^2) / 2 in exact arithmetic (F <= log p(y) and C >= s^2 I). Far out in
    the box (windows 1e4 from the origin, lengthscales e^-12 of the data's, output scale e^12) the
    trace term's rounding once gave NLL/n -1.9e15, which the fit kept as its best (EMPS, m = 64):
    such an evaluation must raise (L-BFGS then scores it 1e10), and a sane one must stand."""
    X, y = data(200)
    X = X + 1e4
    sp = SparseGP(kernel("np", X=X), m=40, center=True)
    sp.set_data(X, y)
    sp.choose_inducing(0)
    floor = 0.5 * math.log(2 * math.pi * 1e-6)
    with torch.no_grad():
        sp.log_noise.fill_(math.log(1e-6))
    assert float(sp.nll_and_grad()) >= floor
    with torch.no_grad():
        sp.rbf.log_lengthscale.add_(-12.0)
        sp.rbf.log_outputscale.add_(12.0)
    with pytest.raises(np.linalg.LinAlgError, match="lost its precision"):
        sp.nll_and_grad()


def test_rbf_off_is_the_pi_part_fitted_alone():
    """``SparseGP.rbf_off`` after a physics-first fit predicts as the PI model fitted alone
    (the same hyperparameters and noise): Bayesian linear regression on its features."""
    from test_gp import _sp_toy
    make, X, y = _sp_toy(missing=0.4)
    pi, sp = SparseGP(make("pi"), center=False), SparseGP(make("sp"), m=20, center=False)
    pi.fit(X, y, max_iter=60)
    sp.fit(X, y, max_iter=60)
    off = sp.rbf_off()
    m_pi, v_pi = pi.predict(X)
    m_off, v_off = off.predict(X)
    assert torch.allclose(m_off, m_pi, rtol=1e-6, atol=1e-8 * float(y.std()))
    assert torch.allclose(v_off, v_pi, rtol=1e-5, atol=1e-10)
    assert not torch.allclose(sp.predict(X)[0], m_pi, atol=1e-3)    # the fitted SP differs


def _two_recordings(effect: float):
    """Two recordings of q'' = u (the physics file's one term is exact) plus ``effect`` x
    sin(4 q), a position-dependent torque the physics file misses."""
    trajs = []
    for k, (f1, f2) in enumerate(((1.3, 3.1), (1.7, 2.3))):
        rng = np.random.default_rng(k)
        t = np.arange(700) * 0.01
        q = np.sin(f1 * t) + 0.5 * np.sin(f2 * t + 1)
        u = -f1 ** 2 * np.sin(f1 * t) - 0.5 * f2 ** 2 * np.sin(f2 * t + 1)      # q''
        tau = u + effect * np.sin(3 * q) + 0.01 * rng.normal(size=t.size)
        trajs.append(Trajectory(t=t, columns={"q": q, "u": tau}, source=f"rec{k}"))
    phys = PhysicalModel.from_toml('target = "u"\n[[term]]\nfactors = [{var = "q", order = 2}]\n')
    spec = WindowSpec(task="inverse", target="u", positions=("q",), lags=4)
    return trajs, phys, spec


def test_rbf_guard_keeps_an_rbf_that_predicts_held_out_windows_better():
    trajs, phys, spec = _two_recordings(effect=0.5)
    model = DynamicsModel.create("sp", spec, 0.01, physics=phys, sparse=30)
    model.fit(trajs, max_points=None, max_iter=40, calibrate=False)
    g = model.config.extra["rbf_guard"]
    assert g["kept"] and "recording" in g["held_out"]
    assert g["held_out"]["recording"]["sp"] < g["held_out"]["recording"]["pi"]


def test_rbf_guard_switches_off_an_rbf_that_predicts_held_out_windows_worse():
    """The physics file is complete; an RBF forced to fit the noise of the training windows
    (short lengthscale, output scale 100x the noise) predicts the held-out windows worse than
    the PI part, and the guard makes the model that PI part."""
    trajs, phys, spec = _two_recordings(effect=0.0)
    model = DynamicsModel.create("sp", spec, 0.01, physics=phys, sparse=30)
    model.fit(trajs, max_points=None, max_iter=40, calibrate=False)
    gp = model.gp
    with torch.no_grad():
        gp.rbf.log_lengthscale.add_(-3.0)
        gp.rbf.log_outputscale.fill_(0.5 * (float(gp.log_noise) + math.log(100.0)))
    gp._cache = None
    w = model.windows(trajs, max_points=None)
    expected = gp.rbf_off().predict(model.prepare(w.X))[0]
    g = model.guard_rbf(w.origin)
    assert not g["kept"] and any(r["sp"] > 1.02 * r["pi"] for r in g["held_out"].values())
    assert torch.allclose(model.predict(w.X)[0], expected, rtol=1e-10, atol=1e-12)


def test_cli_fit_keeps_every_window_for_pi_and_sp_by_default(tmp_path, monkeypatch):
    """Without --sparse and --max-points: pi and sp above DEFAULT_MAX_POINTS windows go sparse
    with AUTO_INDUCING inducing windows on every window (docs/decisions.md, "Every window by
    default, the RBF guard, a bound that lost its precision (session 8, lead)"); the other kinds
    keep the exact GP's cap."""
    import dfsb.cli as cli
    from dfsb.data import save_trajectory
    monkeypatch.setattr(cli, "AUTO_INDUCING", 12)
    monkeypatch.setattr("dfsb.data.DEFAULT_MAX_POINTS", 300)
    trajs, phys, _ = _two_recordings(effect=0.5)
    files = []
    for k, tr in enumerate(trajs):
        save_trajectory(tr, tmp_path / f"d{k}.npz")
        files.append(str(tmp_path / f"d{k}.npz"))
    (tmp_path / "p.toml").write_text(phys.text)
    base = ["fit", "--data", files[0], "--data", files[1], "--task", "inverse", "--target", "u", "--positions", "q",
            "--lags", "4", "--max-iter", "5", "--quiet", "--out", str(tmp_path / "m.pt")]
    for kind, sparse, n in (("sp", 12, 2 * (700 - 1 - 3)), ("pi", 12, 2 * (700 - 1 - 3)), ("np", 0, 300)):
        extra = ["--physics", str(tmp_path / "p.toml")] if kind != "np" else []
        assert cli.main(base + ["--model", kind] + extra) == 0
        model = DynamicsModel.load(tmp_path / "m.pt")
        assert model.config.sparse == sparse and model.gp.X.shape[0] == n, kind


def _linear_target(n=300, seed=0):
    """A linear target on wide inputs: an RBF imitates it with long lengthscales and an output
    scale above the targets' variance (here s_f^2 = 1.6 var(y) uncapped)."""
    rng = np.random.default_rng(seed)
    X = torch.tensor(rng.uniform(-30.0, 30.0, size=(n, 2)))
    return X, X[:, 0] + 0.05 * torch.tensor(rng.normal(size=n))


def test_the_rbf_output_scale_stays_under_its_cap():
    """s_f^2 <= c var(y) (standardised targets: log s_f <= log(c) / 2) after a fit, in the
    sparse bound's box and its exact warm start's; without the cap this fit goes above it (c = 0.5
    here to make it bind; the default ``OUTPUTSCALE_CAP`` is None: no cap)."""
    X, y = _linear_target()
    scales = {}
    for cap in (None, 0.5):
        k = RBF(Block("x", {"x": slice(0, 2)}))
        gp = SparseGP(k, m=16)
        gp.max_outputscale = cap
        gp.fit(X, y, max_iter=60)
        scales[cap] = float(2 * k.log_outputscale.detach())
    assert scales[None] > math.log(0.5) + 0.5
    assert scales[0.5] <= math.log(0.5) + 1e-9


def test_the_start_is_the_one_the_bound_prefers(monkeypatch):
    """`SparseGP._start_by_bound`: an exact warm start that ended at the trivial optimum (noise
    variance 1, the RBF off) loses to the data-based start by the bound after the noise re-fit,
    and the fit from there explains the data (NLL/n below the all-noise log(2 pi e) / 2)."""
    import dfsb.sparse as sparse
    X, y = data(200)

    def trivial(self, max_iter, seed):
        with torch.no_grad():
            self.log_noise.fill_(0.0)
            self.rbf.log_outputscale.fill_(-7.0)
    monkeypatch.setattr(SparseGP, "_warm_start", trivial)
    trivial_nll = 0.5 * math.log(2 * math.pi * math.e)
    fits = {}
    for by_bound in (False, True):
        monkeypatch.setattr(sparse, "WARM_BY_BOUND", by_bound)
        gp = SparseGP(RBF(Block("x", {"x": slice(0, 8)})), m=16)
        fits[by_bound] = gp.fit(X, y, max_iter=40, optimise_inducing=False).nll
    assert fits[False] == pytest.approx(trivial_nll, abs=1e-3)
    assert fits[True] < trivial_nll - 0.2


def test_a_start_probe_ranks_the_starts_where_a_short_run_takes_them(monkeypatch):
    """``START_PROBE``: the trivial optimum (noise variance 1, the RBF off: -F/n = log(2 pi e) / 2,
    a stationary point L-BFGS does not leave) ranked first at the start point is kept without
    the probe; with it the data-based start, trained 20 iterations, wins and explains the data."""
    import dfsb.sparse as sparse
    X, y = data(200)
    refit = SparseGP._refit_noise

    def trivial(self, max_iter, seed):
        with torch.no_grad():
            self.log_noise.fill_(0.0)
            self.rbf.log_outputscale.fill_(-7.0)

    def data_start_ranked_last(self):       # the data-based start scores worse where it starts
        value = refit(self)
        return value if float(self.rbf.log_outputscale.detach()) < -5.0 else value + 1.0
    monkeypatch.setattr(SparseGP, "_warm_start", trivial)
    monkeypatch.setattr(SparseGP, "_refit_noise", data_start_ranked_last)
    trivial_nll = 0.5 * math.log(2 * math.pi * math.e)
    fits = {}
    for probe, trivial_probe in ((0, 0), (20, 0), (0, 20)):
        monkeypatch.setattr(sparse, "START_PROBE", probe)
        monkeypatch.setattr(sparse, "TRIVIAL_PROBE", trivial_probe)
        gp = SparseGP(RBF(Block("x", {"x": slice(0, 8)})), m=16)
        fits[probe, trivial_probe] = gp.fit(X, y, max_iter=40, optimise_inducing=False).nll
        assert gp._all_noise_bound() == pytest.approx(trivial_nll, abs=1e-12)   # y standardised
    assert fits[0, 0] == pytest.approx(trivial_nll, abs=1e-3)
    assert fits[20, 0] < trivial_nll - 0.2
    # TRIVIAL_PROBE (the default): the winner at the start points is the all-noise model, so the
    # starts are ranked after the probe instead, as START_PROBE ranks them
    assert fits[0, 20] == pytest.approx(fits[20, 0], rel=1e-9)


def test_the_trivial_probe_changes_nothing_where_the_chosen_start_explains_the_data(monkeypatch):
    """``TRIVIAL_PROBE`` acts only where the better start is the all-noise model: on data an RBF
    explains, the fit with it equals the fit without it."""
    import dfsb.sparse as sparse
    X, y = data(200)
    fits = []
    for trivial_probe in (0, 20):
        monkeypatch.setattr(sparse, "TRIVIAL_PROBE", trivial_probe)
        gp = SparseGP(RBF(Block("x", {"x": slice(0, 8)})), m=16)
        fits.append((gp.fit(X, y, max_iter=40).nll, gp.predict(X, with_var=False)[0]))
    assert fits[0][0] == fits[1][0] and torch.equal(fits[0][1], fits[1][1])
    assert fits[0][0] < 0.5 * math.log(2 * math.pi * math.e) - 0.2


def test_a_reselection_whose_every_evaluation_failed_restores_the_first_fit(monkeypatch):
    """`SparseGP.fit`: where no evaluation of the second run at the re-chosen windows stood
    (its bound is not finite), the first run's hyperparameters and windows come back, and the
    model predicts as the first fit did."""
    from dfsb.gp import TrainReport
    X, y = data(120)
    calls, first = [], {}
    original = SparseGP._minimise

    def minimise(self, *args, **kwargs):
        if self is not gp:                               # the physics-first stage's own fit
            return original(self, *args, **kwargs)
        calls.append(1)
        if len(calls) == 1:
            report = original(self, *args, **kwargs)
            first.update(v=self._vector(), Z=self.Z.clone())
            return report
        with torch.no_grad():
            self.rbf.log_outputscale.fill_(30.0)         # where nothing can be evaluated
        return TrainReport(nll=math.inf, evaluations=3, seconds=0.0)
    monkeypatch.setattr(SparseGP, "_minimise", minimise)
    gp = SparseGP(kernel("sp", X=X), m=10)
    gp.max_outputscale = None
    report = gp.fit(X, y, max_iter=20, optimise_inducing=False)
    assert len(calls) == 2 and math.isfinite(report.nll)
    assert np.array_equal(gp._vector(), first["v"]) and torch.equal(gp.Z, first["Z"])
    assert torch.isfinite(gp.predict(X[:5])[0]).all()


def _psi_route_fails(monkeypatch):
    """Make the Psi route of the bound's algebra raise, as B's Cholesky does where T rounds
    indefinite, so every evaluation goes the Gram route."""
    from dfsb import sparse
    original = SparseGP._small_bound_at

    def at(self, *args, gram=None, **kwargs):
        if gram is None and self.rbf is not None:
            raise torch.linalg.LinAlgError("forced")
        return original(self, *args, gram=gram, **kwargs)
    monkeypatch.setattr(SparseGP, "_small_bound_at", at)
    before = dict(sparse.GRAM_FALLBACKS)
    return lambda: {k: v - before[k] for k, v in sparse.GRAM_FALLBACKS.items()}


@pytest.mark.parametrize("by_t", [False, True])
@pytest.mark.parametrize("kind", ["sp", "np"])
def test_the_gram_fallback_gives_the_bound_its_gradient_and_the_posterior(monkeypatch, kind, by_t):
    """Where the Psi route fails, the bound -F/n, its closed-form gradient (through K_uu and
    K_uf) and the posterior come from V = L_uu^-1 K_uf and equal the Psi route's where both
    stand, the gradient also central differences of the autograd reference `nll`; also with
    L_uu^-1 Psi as T L_uu^T (``GRAM_M1_BY_T``)."""
    from dfsb import sparse
    monkeypatch.setattr(sparse, "GRAM_M1_BY_T", by_t)
    _, sp = pair(kind, m=12)
    v0, g0 = grads(sp, sp.nll_and_grad)
    mean0, var0 = sp.predict(sp.X[:7])
    sp._cache = None
    fd = central_differences(sp, lambda: sp.nll().detach())      # the autograd reference
    counts = _psi_route_fails(monkeypatch)
    v1, g1 = grads(sp, sp.nll_and_grad)
    assert counts()["bound"] == 1
    assert v1 == pytest.approx(v0, rel=1e-10)
    assert torch.allclose(g1, g0, rtol=1e-7, atol=1e-10)
    assert np.allclose(g1.numpy(), fd, rtol=1e-4, atol=1e-6)
    mean1, var1 = sp.predict(sp.X[:7])
    assert counts()["posterior"] == 1
    assert torch.allclose(mean1, mean0, rtol=1e-8, atol=1e-10)
    assert torch.allclose(var1, var0, rtol=1e-7, atol=1e-10)


def test_the_gram_fallback_evaluates_where_the_psi_route_rounds_indefinite():
    """A near-linear target seen by an RBF with a large output scale and long lengthscales
    (cond(K_uu) ~ 1e13, the bench's seed-1 region): T = L_uu^-1 Psi L_uu^-T is indefinite by
    rounding and the Psi route raises; the Gram route evaluates the bound and predicts."""
    from dfsb import sparse
    rng = np.random.default_rng(1)
    X = torch.tensor(rng.normal(size=(2000, 6)))
    y = X @ torch.tensor(rng.normal(size=6)) + 0.01 * torch.tensor(rng.normal(size=2000))
    gp = SparseGP(RBF(Block("x", {"x": slice(0, 6)})), m=64)
    gp.set_data(X, y)
    gp.choose_inducing(0)
    with torch.no_grad():
        gp.rbf.log_lengthscale.fill_(3.0)
        gp.rbf.log_outputscale.fill_(8.0)
        gp.log_noise.fill_(math.log(1e-4))
    st = gp.fixed_stats()
    r = gp.rbf
    ell = r.log_lengthscale.exp()
    Kuf, Psi, Xi, b, _, _ = gp._sums(r.inputs(gp.X) / ell, r.inputs(gp.Z) / ell,
                                     float(2 * r.log_outputscale.detach()), st["Phi"], gp.y)
    tr = st["n"] * float((2 * r.log_outputscale.detach()).exp())
    with pytest.raises((RuntimeError, np.linalg.LinAlgError)):
        gp._small_bound(st["n"], st["yy"], st["PtP"], st["Pty"], Psi, Xi, b, tr)
    before = dict(sparse.GRAM_FALLBACKS)
    value = float(gp.nll_and_grad())
    assert sparse.GRAM_FALLBACKS["bound"] == before["bound"] + 1
    assert math.isfinite(value) and value >= 0.5 * math.log(2 * math.pi * 1e-4) - 1e-9
    mean, var = gp.predict(X[:50])
    assert float(((mean - y[:50]) ** 2).mean().sqrt()) < 0.1 * float(y.std())
    assert torch.isfinite(var).all()


def test_the_gram_fallback_gives_the_inducing_window_gradient(monkeypatch):
    """dF/dZ through the Gram route (K_uu by autograd through `_Solved`, K_uf by the closed-form
    chain) equals autograd of the dense Psi-route bound."""
    from dfsb.sparse import _WithInducing
    _, sp = pair("sp", m=7)
    joint = _WithInducing(sp)
    try:
        joint.zero_grad()
        v0 = sp.nll()
        v0.backward()
        g0 = sp.Z.grad.clone()
        counts = _psi_route_fails(monkeypatch)
        joint.zero_grad()
        v1 = float(sp.nll_and_grad())
        assert counts()["bound"] == 1
        assert v1 == pytest.approx(float(v0.detach()), rel=1e-10)
        assert torch.allclose(sp.Z.grad, g0, rtol=1e-7, atol=1e-10)
        assert g0.abs().max() > 1e-4
    finally:
        joint.release()


def _rbf_problem(n=80, d=3, seed=0):
    rng = np.random.default_rng(seed)
    X = torch.tensor(rng.uniform(-2, 2, size=(n, d)))
    k = RBF(Block("x", {"x": slice(0, d)}))
    with torch.no_grad():
        k.log_lengthscale.copy_(torch.tensor(rng.uniform(-0.5, 0.5, size=d)))
        k.log_outputscale.fill_(0.4)
    return k, X


def _nystrom_residual(k, X, idx):
    """diag(K_ff - K_fu K_uu^-1 K_uf) / s_f^2, by a direct solve (no jitter, no Cholesky)."""
    with torch.no_grad():
        Kfu, Kuu = k(X, X[idx]), k(X[idx], X[idx])
        q = (Kfu * torch.linalg.solve(Kuu, Kfu.T).T).sum(1)
        return (k.diag(X) - q) / (2 * k.log_outputscale).exp()


def test_lloyd_steps_never_raise_the_kmeans_cost_and_snap_to_distinct_windows():
    """Lloyd's iteration (assign to the nearest centre, move each centre to its windows' mean)
    cannot raise the k-means cost sum_i min_j |a_i - c_j|^2 in the RBF's scaled features (a
    linear input map: the mean of the windows is the mean of their features); `on_windows` keeps
    m distinct training windows."""
    from dfsb.sparse import lloyd_steps, select_inducing
    k, X = _rbf_problem(n=400, d=3, seed=2)
    idx = select_inducing(k, X, 16, 0)

    def cost(Z):
        with torch.no_grad():
            return float(torch.cdist(k._scaled(X), k._scaled(Z)).min(1).values.pow(2).sum())
    costs = [cost(X[idx])] + [cost(lloyd_steps(k, X, idx, s)) for s in (1, 2, 5)]
    assert all(b <= a * (1 + 1e-12) for a, b in zip(costs, costs[1:])) and costs[-1] < costs[0]
    Z = lloyd_steps(k, X, idx, 3, on_windows=True)
    rows = {tuple(r) for r in X.tolist()}
    assert len({tuple(z) for z in Z.tolist()}) == 16 and all(tuple(z) in rows for z in Z.tolist())


def test_greedy_variance_residual_is_the_nystrom_trace_and_falls_with_m():
    """Burt et al. (2020)'s greedy selection: the residual it returns is diag(K_ff - Q_ff)
    computed directly, its trace (Titsias' trace term x 2 s^2 / s_f^2) never rises with m, and
    each m's windows are the first m of the next m's."""
    k, X = _rbf_problem()
    traces, prev = [], None
    for m in range(1, 25):
        idx, r = greedy_variance(k, X, m)
        assert len(idx) == m and len(set(idx.tolist())) == m
        assert torch.allclose(r, _nystrom_residual(k, X, idx).clamp(min=0), atol=1e-8)
        if prev is not None:
            assert torch.equal(idx[:-1], prev)
        traces.append(float(r.sum()))
        prev = idx
    assert all(b <= a + 1e-10 for a, b in zip(traces, traces[1:]))
    assert traces[-1] < 0.5 * traces[0]


def test_greedy_variance_picks_the_largest_residual_by_brute_force():
    """First pick: the prior diagonal s_f^2 is one tie, resolved to the lowest index; each next
    pick: the argmax of the residual recomputed from scratch for the windows chosen so far."""
    k, X = _rbf_problem(n=60, seed=1)
    idx, _ = greedy_variance(k, X, 12)
    assert int(idx[0]) == 0
    for j in range(1, 12):
        r = _nystrom_residual(k, X, idx[:j])
        assert int(idx[j]) == int(torch.argmax(r))
        assert float(r[idx[j]]) > float(r.sort(descending=True).values[1]) - 1e-9


def test_greedy_variance_stops_where_the_residual_vanishes_and_kmeans_fills():
    """10 distinct windows, each with a near-copy 1e-5 away: once one of each pair is chosen
    every residual is ~1e-10 s_f^2, below GREEDY_TOL, so the greedy stops there and k-means++
    fills up to m."""
    k, X0 = _rbf_problem(n=10, seed=2)
    X = torch.cat([X0, X0 + 1e-5])
    idx, r = greedy_variance(k, X, 15)
    assert sorted((idx % 10).tolist()) == list(range(10)) and float(r.max()) < 1e-8
    gp = SparseGP(k, m=15)
    gp.set_data(X, torch.zeros(20))
    gp.choose_inducing(0, "greedy-variance")
    assert gp.greedy_picks == 10 and gp.Z.shape[0] == 15
    assert torch.equal(gp.Z[:10], X[idx])
    assert len({tuple(z.tolist()) for z in gp.Z}) == 15
    with pytest.raises(ModelError, match="inducing rule"):
        gp.choose_inducing(0, "farthest")


def test_the_default_inducing_rule_fits_as_before(monkeypatch):
    """The default (k-means++ re-selection) fit gives the figures of commit 3b96a42 (before the
    greedy rule existed) to rounding, with the re-selection's run kept as it then was
    (KEEP_BETTER_RUN off); the greedy rule fits to a different model. With KEEP_BETTER_RUN (the
    default since session 15) the first run's better end comes back here."""
    from dfsb import sparse
    monkeypatch.setattr(sparse, "KEEP_BETTER_RUN", False)
    rng = np.random.default_rng(5)
    X = torch.tensor(rng.uniform(-2, 2, size=(300, 3)))
    y = torch.sin(2 * X[:, 0]) * X[:, 1] + 0.05 * torch.tensor(rng.normal(size=300))
    gp = SparseGP(RBF(Block("x", {"x": slice(0, 3)})), m=12)
    rep = gp.fit(X, y, max_iter=40, seed=1)
    mean, _ = gp.predict(X[:3] + 0.1)
    assert rep.nll == pytest.approx(-0.2671080058234825, rel=1e-8)
    assert mean.tolist() == pytest.approx([0.6858583051185041, 1.5950871160599185,
                                           0.8531170288548247], rel=1e-6)
    greedy = SparseGP(RBF(Block("x", {"x": slice(0, 3)})), m=12)
    rep_g = greedy.fit(X, y, max_iter=40, seed=1, inducing_rule="greedy-variance")
    assert greedy.greedy_picks == 12 and rep_g.nll != rep.nll
    monkeypatch.setattr(sparse, "KEEP_BETTER_RUN", True)
    best = SparseGP(RBF(Block("x", {"x": slice(0, 3)})), m=12)
    rep_b = best.fit(X, y, max_iter=40, seed=1)
    assert rep_b.nll == pytest.approx(-0.5323135185236952, rel=1e-8) and rep_b.nll < rep.nll


# ------------------------------------------------ a Gram route that stays chosen (session 15)
def test_the_route_sticks_after_k_fallbacks_and_retries_every_n():
    """`_Route`: the Psi route first until `stick` fallbacks in a row, then the Gram route
    directly, the Psi route tried again every `retry` direct evaluations; a retry that stands
    returns the fit to the Psi route; stick 0 never goes direct."""
    from dfsb.sparse import _Route
    assert not any(_Route(0, 0).direct() for _ in range(5))
    r = _Route(2, 3)
    r.record(True)
    assert not r.direct()               # one fallback of two
    r.record(False)
    r.record(True)
    assert not r.direct()               # the row was broken
    r.record(True)                      # two in a row: stuck
    assert [r.direct() for _ in range(4)] == [True, True, True, False]    # the 4th retries Psi
    r.record(True)                      # the retry fell back: still stuck
    assert r.direct()
    r.direct(), r.direct()
    assert not r.direct()
    r.record(False)                     # the retry stood: back to the Psi route
    assert not r.direct()


@pytest.mark.parametrize("kind", ["sp", "np"])
def test_the_direct_gram_route_equals_the_psi_route_where_both_stand(kind):
    """With the route stuck (`_Route`: no K_uf K_fu, K_uf phi0, K_uf y formed) the bound and its
    gradient equal the Psi route's where that stands (rel 1e-10, 1e-7), dF/dZ too."""
    from dfsb import sparse
    from dfsb.sparse import _Route, _WithInducing
    _, sp = pair(kind, m=12)
    joint = _WithInducing(sp)
    try:
        v0, g0 = grads(joint, sp.nll_and_grad)
        route = _Route(1, 0)
        route.record(True)
        sp._route = route
        before = sparse.GRAM_FALLBACKS["direct"]
        v1, g1 = grads(joint, sp.nll_and_grad)
        assert sparse.GRAM_FALLBACKS["direct"] == before + 1
    finally:
        sp._route = None
        joint.release()
    assert v1 == pytest.approx(v0, rel=1e-10)
    assert torch.allclose(g1, g0, rtol=1e-7, atol=1e-10)


def test_a_stuck_route_fits_to_the_same_bound_with_one_fallback(monkeypatch):
    """Where every Psi route fails, the fit with GRAM_STICK = 1 falls back once and then goes
    straight to the Gram route (with GRAM_RETRY = 10 it tries the Psi route again every 10),
    ending at the bound and hyperparameters of today's fit (GRAM_STICK = 0), which falls back
    at every evaluation; where none fails the route never sticks (the same fit)."""
    from dfsb import sparse
    X, y = data(n=80)

    def fit(stick, retry=0):
        monkeypatch.setattr(sparse, "GRAM_STICK", stick)
        monkeypatch.setattr(sparse, "GRAM_RETRY", retry)
        gp = SparseGP(kernel("np", X=X), m=10, center=True)
        report = gp.fit(X, y, max_iter=15)
        assert gp._route is None                                  # held for the fit only
        return report, gp._vector()
    clean0, v_clean0 = fit(0)
    before = dict(sparse.GRAM_FALLBACKS)
    clean1, v_clean1 = fit(1, 10)
    assert sparse.GRAM_FALLBACKS == before                      # no fallback: nothing direct
    assert clean1.nll == clean0.nll and np.array_equal(v_clean1, v_clean0)
    counts = _psi_route_fails(monkeypatch)
    today, v_today = fit(0)
    fell = counts()
    assert fell["bound"] > 10 and fell["direct"] == 0
    for retry in (0, 10):
        done = counts()
        stuck, v_stuck = fit(1, retry)
        now = {k: v - done[k] for k, v in counts().items()}
        calls = now["bound"] + now["direct"]
        assert now["bound"] <= 1 + (calls // retry if retry else 0) and now["direct"] > 10
        assert stuck.nll == pytest.approx(today.nll, rel=1e-12)
        assert np.allclose(v_stuck, v_today, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("keep_better", [True, False])
def test_a_reselection_that_ends_worse_is_dropped_with_keep_better_run(monkeypatch, keep_better):
    """`KEEP_BETTER_RUN`: where the re-selection's run ends at a worse bound than the first run,
    the first run's hyperparameters and windows come back and the reported -F/n is the bound
    there (re-evaluated); off, the second run's end is kept (today's)."""
    from dfsb import sparse
    from dfsb.gp import TrainReport
    monkeypatch.setattr(sparse, "KEEP_BETTER_RUN", keep_better)
    X, y = data(120)
    calls, first = [], {}
    original = SparseGP._minimise

    def minimise(self, *args, **kwargs):
        if self is not gp:
            return original(self, *args, **kwargs)
        calls.append(1)
        report = original(self, *args, **kwargs)
        if len(calls) == 1:
            first.update(v=self._vector(), Z=self.Z.clone(), nll=report.nll)
            return report
        with torch.no_grad():                            # a worse end than the first run's
            self.rbf.log_outputscale.add_(1.0)
        return TrainReport(nll=float(self.nll_and_grad()), evaluations=report.evaluations,
                           seconds=0.0)
    monkeypatch.setattr(SparseGP, "_minimise", minimise)
    gp = SparseGP(kernel("np", X=X), m=10, center=True)
    report = gp.fit(X, y, max_iter=20)
    assert len(calls) == 2
    restored = np.array_equal(gp._vector(), first["v"]) and torch.equal(gp.Z, first["Z"])
    assert restored == keep_better
    assert (report.nll == first["nll"]) == keep_better
    assert report.nll == pytest.approx(float(gp.nll_and_grad()), rel=1e-12)


def test_the_reselection_run_has_its_share_of_the_iterations(monkeypatch):
    """The re-selection's warm-started run gets max(10, max_iter // RESELECT_SHARE) L-BFGS
    iterations, the first run max_iter."""
    from dfsb import sparse
    X, y = data(120)
    seen = []
    original = SparseGP._minimise

    def minimise(self, max_iter, *args, **kwargs):
        if self is gp:
            seen.append(max_iter)
        return original(self, max_iter, *args, **kwargs)
    monkeypatch.setattr(SparseGP, "_minimise", minimise)
    for share, expected in ((4, 10), (2, 20), (1, 40)):
        monkeypatch.setattr(sparse, "RESELECT_SHARE", share)
        seen.clear()
        gp = SparseGP(kernel("np", X=X), m=10, center=True)
        gp.fit(X, y, max_iter=40)
        assert seen[-2:] == [40, expected]


def test_the_warm_start_runs_at_most_warm_iter_iterations(monkeypatch):
    """``WARM_ITER`` caps the exact warm start's L-BFGS-B iterations (scipy's own count, nit);
    None leaves it the fit's max_iter (here it then runs past the cap, so the cap binds), and a
    cap above max_iter changes nothing: the same fit to the bit."""
    from dfsb import gp as gpmod, sparse
    X, y = data(120)
    inside, nits = [False], []
    minimize, warm_start = gpmod.minimize, SparseGP._warm_start

    def counted(*args, **kwargs):
        res = minimize(*args, **kwargs)
        if inside[0]:
            nits.append(int(res.nit))
        return res

    def warm(self, *args, **kwargs):
        inside[0] = True
        try:
            return warm_start(self, *args, **kwargs)
        finally:
            inside[0] = False
    monkeypatch.setattr(gpmod, "minimize", counted)
    monkeypatch.setattr(SparseGP, "_warm_start", warm)
    fits = {}
    for cap in (None, 3, 1000):
        monkeypatch.setattr(sparse, "WARM_ITER", cap)
        nits.clear()
        gp = SparseGP(kernel("np", X=X), m=10, center=True)
        report = gp.fit(X, y, max_iter=40)
        fits[cap] = (report.nll, report.evaluations, gp._vector().copy(), list(nits))
    assert len(fits[3][3]) == 1 and fits[3][3][0] <= 3
    assert fits[None][3][0] > 3
    assert fits[1000][0] == fits[None][0] and fits[1000][1] == fits[None][1]
    assert np.array_equal(fits[1000][2], fits[None][2]) and fits[1000][3] == fits[None][3]
