"""The exact GP against scikit-learn and finite differences; model save/load."""

import math

import numpy as np
import pytest
import torch

from dfsb.data import Trajectory, WindowSpec
from dfsb.errors import ModelError
from dfsb.gp import ExactGP
from dfsb.kernels import RBF, Block
from dfsb.model import DynamicsModel
from dfsb.physics import PhysicalModel, build_kernel
from numdiff import central_differences

LAYOUT = {"x": slice(0, 3)}


def toy(n=80, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-2, 2, size=(n, 3))
    y = np.sin(X[:, 0]) + 0.5 * X[:, 1] * X[:, 2] + 0.05 * rng.normal(size=n)
    return X, y


def test_rbf_gp_matches_sklearn_at_fixed_hyperparameters():
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF as SkRBF, ConstantKernel, WhiteKernel
    X, y = toy()
    Xs = np.random.default_rng(1).uniform(-2, 2, size=(25, 3))
    ls, sf2, sn2 = np.array([0.7, 1.3, 2.1]), 1.9, 0.04
    gp = ExactGP(RBF(Block("x", LAYOUT)))
    gp.set_data(X, y)
    with torch.no_grad():
        gp.kernel.log_lengthscale.copy_(torch.as_tensor(np.log(ls)))
        gp.kernel.log_outputscale.fill_(0.5 * math.log(sf2))
        gp.log_noise.fill_(math.log(sn2))
    ys = (y - y.mean()) / y.std()   # our targets: centred, over their RMS (ddof 0)
    sk = GaussianProcessRegressor(ConstantKernel(sf2) * SkRBF(ls) + WhiteKernel(sn2),
                                  optimizer=None, normalize_y=False).fit(X, ys)
    mu_sk, sd_sk = sk.predict(Xs, return_std=True)
    mu, var = gp.predict(Xs)
    scale = y.std()
    assert np.allclose(mu.numpy(), mu_sk * scale + y.mean(), rtol=1e-8, atol=1e-10)
    # sklearn's std includes the WhiteKernel noise; ours is the latent variance.
    assert np.allclose(var.numpy() + sn2 * scale**2, (sd_sk * scale) ** 2, rtol=1e-7)
    lml = sk.log_marginal_likelihood_value_
    assert float(gp.nll().detach()) * len(y) == pytest.approx(-lml, rel=1e-9)


def test_marginal_likelihood_gradient_matches_central_differences():
    physics = PhysicalModel.from_toml("""
target = "a"
[[term]]
factors = [{var = "a", order = 2}, {var = "b", fn = "cos"}]
[[term]]
factors = [{var = "b", fn = "sin"}]
""")
    layout = {"a": slice(0, 4), "b": slice(4, 8)}
    k = build_kernel("sp", layout, ["a", "b"], [], 0.1, physics=physics, lags=3)
    rng = np.random.default_rng(3)
    X = torch.as_tensor(rng.normal(size=(50, 8)))
    y = torch.sin(X[:, 4]) + 0.1 * X[:, 0]
    gp = ExactGP(k)
    gp.set_data(X, y)
    k.init_from_data(gp.X)
    v = gp._vector()
    gp._assign(v)
    gp.zero_grad()
    gp.nll().backward()
    grad = torch.cat([p.grad.reshape(-1) for p in gp.parameters()]).numpy()
    fd = central_differences(gp, lambda: gp.nll().detach())
    assert np.allclose(grad, fd, rtol=1e-5, atol=1e-7)


def test_training_improves_likelihood_and_predicts():
    X, y = toy(150)
    gp = ExactGP(RBF(Block("x", LAYOUT)))
    gp.set_data(X, y)
    gp.kernel.init_from_data(gp.X)
    before = float(gp.nll().detach())
    report = gp.fit(X, y, max_iter=60)
    assert report.nll < before and math.isfinite(report.nll)
    Xt, yt = toy(100, seed=5)
    mu, var = gp.predict(Xt)
    assert np.sqrt(np.mean((mu.numpy() - yt) ** 2)) < 0.2
    assert torch.all(var >= 0)


def ramp_trajectory(n=300, dt=0.01, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    u = np.sin(2 * t) + 0.3 * np.sin(7 * t + 1)
    a = np.cumsum(u) * dt
    th = np.sin(3 * t) + 0.01 * rng.normal(size=n)
    return Trajectory(t=t, columns={"alpha": a, "theta": th, "u": u}, source="toy")


def test_model_save_load_round_trip_gives_identical_predictions(tmp_path):
    physics = PhysicalModel.from_toml('target = "theta"\n[[term]]\nfactors = [{var = "theta", fn = "sin"}]')
    spec = WindowSpec(task="forward", target="theta", positions=("alpha", "theta"), inputs=("u",), lags=4)
    tr = ramp_trajectory()
    model = DynamicsModel.create("sp", spec, tr.dt, physics=physics, periodic=("theta",))
    model.fit([tr], max_points=120, max_iter=15)
    path = tmp_path / "m.pt"
    model.save(path)
    again = DynamicsModel.load(path)
    w = model.windows([tr])
    m1, v1 = model.predict(w.X)
    m2, v2 = again.predict(w.X)
    assert torch.equal(m1, m2) and torch.equal(v1, v2)
    assert again.config == model.config


def test_loading_a_broken_or_foreign_model_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a model")
    with pytest.raises(ModelError, match="not a dfsb model file"):
        DynamicsModel.load(bad)
    with pytest.raises(ModelError, match="no such model file"):
        DynamicsModel.load(tmp_path / "missing.pt")
    other = tmp_path / "other.pt"
    torch.save({"format": "dfsb-model", "format_version": 99, "dfsb_version": "9.9"}, other)
    with pytest.raises(ModelError, match="refit"):
        DynamicsModel.load(other)


def test_physics_kernels_keep_the_targets_mean():
    """y = 2 x + 3 exactly: a GP with a linear kernel cannot represent the offset, so it is scaled
    but not centred only when the kernel has a constant term to carry it (as PI files declare)."""
    from dfsb.kernels import Constant, Poly, Sum
    X = np.linspace(-1, 1, 30)[:, None]
    y = 2 * X[:, 0] + 3
    gp = ExactGP(Sum(Poly(Block("x", {"x": slice(0, 1)})), Constant()), center=False)
    gp.set_data(X, y)
    assert float(gp.y_mean) == 0.0 and float(gp.y_scale) == pytest.approx(np.sqrt(np.mean(y ** 2)))
    gp.fit(X, y, max_iter=100)
    mu, _ = gp.predict(np.array([[0.0], [2.0]]))
    assert mu.numpy() == pytest.approx([3.0, 7.0], abs=1e-3)
    centred = ExactGP(Poly(Block("x", {"x": slice(0, 1)})))
    centred.set_data(X, y)
    assert float(centred.y_mean) == pytest.approx(3.0)


def test_model_kinds_center_only_nonparametric_targets():
    from dfsb.physics import centers_targets
    assert centers_targets("np") and centers_targets("der")
    assert not any(centers_targets(k) for k in ("pi", "sp", "pi-der", "sp-der"))


def test_physics_model_without_constant_warns_about_an_offset():
    from dfsb.data import Trajectory, WindowSpec
    from dfsb.model import DynamicsModel
    t = np.arange(400) * 0.01
    q = np.sin(t * 3.0)
    f = 2.0 * np.gradient(np.gradient(q, 0.01), 0.01) + 40.0        # force with a large offset
    tr = Trajectory(t=t, columns={"q": q, "f": f})
    spec = WindowSpec(task="inverse", target="f", positions=("q",), lags=4)
    bare = PhysicalModel.from_toml('target = "f"\n[[term]]\nfactors = [{var = "q", order = 2}]\n')
    with pytest.warns(UserWarning, match="no constant term"):
        DynamicsModel.create("pi", spec, 0.01, physics=bare).fit([tr], max_iter=5)
    offset = PhysicalModel.from_toml(bare.text + "[[term]]\nfactors = []\n")
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        DynamicsModel.create("pi", spec, 0.01, physics=offset).fit([tr], max_iter=5)


def _sp_toy(n=120, seed=4, missing=0.0):
    """y = 0.8 sin(b_k) + 0.3 (a_k - a_{k-1}) (+ `missing` * cos(3 a_k), an effect the physics lacks)."""
    physics = PhysicalModel.from_toml("""
target = "a"
[[term]]
factors = [{var = "b", fn = "sin"}]
[[term]]
factors = [{var = "a", order = 1}]
""")
    layout = {"a": slice(0, 4), "b": slice(4, 8)}
    rng = np.random.default_rng(seed)
    X = torch.as_tensor(rng.uniform(-1.5, 1.5, size=(n, 8)))
    y = (0.8 * torch.sin(X[:, 4]) + 0.3 * (X[:, 0] - X[:, 1]) + missing * torch.cos(3 * X[:, 0])
         + 0.02 * torch.as_tensor(rng.normal(size=n)))
    make = lambda kind: build_kernel(kind, layout, ["a", "b"], [], 1.0, physics=physics, lags=3)
    return make, X, y


@pytest.mark.parametrize("posterior", ["residual", "joint"])
def test_semiparametric_fit_trains_the_physics_first_and_holds_it(posterior, monkeypatch):
    """SP's physics hyperparameters are those of PI fitted alone on the same data; with complete
    physics SP predicts as PI does; the joint SP's marginal likelihood is no worse than PI's."""
    monkeypatch.setattr(ExactGP, "sp_posterior", posterior)
    make, X, y = _sp_toy()
    pi, sp = ExactGP(make("pi"), center=False), ExactGP(make("sp"), center=False)
    r_pi = pi.fit(X, y, max_iter=60)
    r_sp = sp.fit(X, y, max_iter=60)
    for (n1, p1), (n2, p2) in zip(pi.kernel.named_parameters(), sp.kernel.physics.named_parameters()):
        assert n1 == n2 and torch.allclose(p1, p2)
    assert sp.two_stage == (posterior == "residual")
    if posterior == "joint":
        assert r_sp.nll <= r_pi.nll + 1e-6
    Xs = X + 0.05
    m_pi, _ = pi.predict(Xs, with_var=False)
    m_sp, _ = sp.predict(Xs, with_var=False)
    spread = float(y.std())
    assert float((m_sp - m_pi).abs().max()) < 0.05 * spread


def test_semiparametric_fit_learns_what_the_physics_misses():
    """With an effect the physics file lacks, SP's RBF part picks it up: its training error is
    well below PI's."""
    make, X, y = _sp_toy(missing=0.4)
    pi, sp = ExactGP(make("pi"), center=False), ExactGP(make("sp"), center=False)
    pi.fit(X, y, max_iter=60)
    sp.fit(X, y, max_iter=60)
    e_pi = float((pi.predict(X, with_var=False)[0] - y).square().mean().sqrt())
    e_sp = float((sp.predict(X, with_var=False)[0] - y).square().mean().sqrt())
    assert e_sp < 0.5 * e_pi
