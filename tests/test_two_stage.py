"""The two-stage (residual) SP posterior (ExactGP.sp_posterior = "residual") against a hand numpy
two-stage GP, PI itself where the RBF is off, central differences, and its consumers (CompiledMean,
the variance function of control, save/load, the online form)."""

import math

import numpy as np
import pytest
import torch

from dfsb.gp import CompiledMean, ExactGP
from dfsb.model import DynamicsModel
from dfsb.online import OnlineGP, TwoStageOnlineGP
from dfsb.physics import PhysicalModel, build_kernel

PHYSICS = PhysicalModel.from_toml("""
target = "a"
[[term]]
factors = [{var = "b", fn = "sin"}]
[[term]]
factors = [{var = "a", order = 1}]
""")
LAYOUT = {"a": slice(0, 4), "b": slice(4, 8)}


def data(n=120, missing=0.4, seed=0):
    """y = 0.8 sin(b_k) + 0.3 (a_k - a_{k-1}) + missing * cos(3 a_k) + noise: the physics file
    lacks the cosine."""
    rng = np.random.default_rng(seed)
    X = torch.as_tensor(rng.uniform(-1.5, 1.5, size=(n, 8)))
    y = (0.8 * torch.sin(X[:, 4]) + 0.3 * (X[:, 0] - X[:, 1]) + missing * torch.cos(3 * X[:, 0])
         + 0.02 * torch.as_tensor(rng.normal(size=n)))
    return X, y


def kernel(kind):
    return build_kernel(kind, LAYOUT, ["a", "b"], [], 1.0, physics=PHYSICS, lags=3)


@pytest.fixture(scope="module")
def fitted():
    X, y = data()
    sp = ExactGP(kernel("sp"), center=False)
    sp.sp_posterior = "residual"
    sp.fit(X, y, max_iter=40)
    return sp, X, y


def numpy_two_stage(sp, X, Xs):
    """mean and latent variance of the two-stage posterior by plain numpy algebra (R&W 2.25-2.26
    per stage, the second stage on y - m_PI(X))."""
    with torch.no_grad():
        k1, k2 = sp.kernel.physics, sp.kernel.nonparametric
        K1, K2 = k1(X, X).numpy(), k2(X, X).numpy()
        S1, S2 = k1(Xs, X).numpy(), k2(Xs, X).numpy()
        d1, d2 = k1.diag(Xs).numpy(), k2.diag(Xs).numpy()
    y = sp.y.numpy()
    n = len(y)
    A1 = K1 + math.exp(float(sp.physics_log_noise)) * np.eye(n)
    A2 = K2 + sp.noise_var * np.eye(n)
    a1 = np.linalg.solve(A1, y)
    r = y - K1 @ a1
    a2 = np.linalg.solve(A2, r)
    mean = S1 @ a1 + S2 @ a2
    var = (d1 - np.einsum("ij,ji->i", S1, np.linalg.solve(A1, S1.T))
           + d2 - np.einsum("ij,ji->i", S2, np.linalg.solve(A2, S2.T)))
    scale = float(sp.y_scale)
    nll_r = 0.5 * r @ a2 + 0.5 * np.linalg.slogdet(A2)[1] + 0.5 * n * math.log(2 * math.pi)
    return mean * scale, var * scale ** 2, r, nll_r / n


def test_two_stage_equals_a_hand_numpy_two_stage_gp(fitted):
    sp, X, y = fitted
    assert sp.two_stage
    Xs = data(40, seed=5)[0]
    mean, var = sp.predict(Xs)
    m_np, v_np, r_np, nll_np = numpy_two_stage(sp, X, Xs)
    assert np.allclose(mean.numpy(), m_np, rtol=1e-8, atol=1e-10)
    assert np.allclose(var.numpy(), v_np, rtol=1e-6, atol=1e-12)
    assert np.allclose(sp.residuals().numpy(), r_np, atol=1e-9)
    assert float(sp.nll().detach()) == pytest.approx(nll_np, rel=1e-9)   # the residual stage's


def test_physics_stage_is_pi_and_the_rbf_learns_what_it_misses(fitted):
    sp, X, y = fitted
    pi = ExactGP(kernel("pi"), center=False)
    pi.fit(X, y, max_iter=40)
    for (n1, p1), (n2, p2) in zip(pi.kernel.named_parameters(), sp.kernel.physics.named_parameters()):
        assert n1 == n2 and torch.equal(p1, p2)
    assert float(sp.physics_log_noise) == float(pi.log_noise.detach())
    Xt, yt = data(200, seed=7)
    e_pi = float((pi.predict(Xt, with_var=False)[0] - yt).square().mean().sqrt())
    e_sp = float((sp.predict(Xt, with_var=False)[0] - yt).square().mean().sqrt())
    assert e_sp < 0.5 * e_pi          # off the training windows


def test_two_stage_with_the_rbf_off_is_pi():
    """RBF output scale e^-40 and the same noise: SP's mean and variance are PI's to rounding."""
    X, y = data(missing=0.0)
    pi = ExactGP(kernel("pi"), center=False)
    pi.fit(X, y, max_iter=30)
    sp = ExactGP(kernel("sp"), center=False)
    sp.set_data(X, y)
    with torch.no_grad():
        for p, q in zip(sp.kernel.physics.parameters(), pi.kernel.parameters()):
            p.copy_(q)
        sp.physics_log_noise.copy_(pi.log_noise)
        sp.log_noise.copy_(pi.log_noise)
        sp.kernel.nonparametric.log_outputscale.fill_(-40.0)
    Xs = data(30, seed=3)[0]
    m_pi, v_pi = pi.predict(Xs)
    m_sp, v_sp = sp.predict(Xs)
    assert torch.allclose(m_sp, m_pi, rtol=1e-12, atol=1e-14)
    assert torch.allclose(v_sp, v_pi, rtol=1e-10, atol=1e-16)


def test_residual_objective_gradient_matches_central_differences(fitted):
    sp, X, y = fitted
    sp.zero_grad(set_to_none=True)
    sp.nll_and_grad()
    physics = {id(p) for p in sp.kernel.physics.parameters()}
    h = 1e-5
    for p in sp.parameters():
        if id(p) in physics:
            assert p.grad is None       # held in the second stage: no gradient
            continue
        g = p.grad.reshape(-1)
        flat = p.data.reshape(-1)
        for i in range(flat.numel()):
            old = float(flat[i])
            flat[i] = old + h
            fp = float(sp.nll().detach())
            flat[i] = old - h
            fm = float(sp.nll().detach())
            flat[i] = old
            assert float(g[i]) == pytest.approx((fp - fm) / (2 * h), rel=1e-4, abs=1e-7)


def test_compiled_mean_and_variance_function_follow_the_stages(fitted):
    sp, X, y = fitted
    Xs = data(25, seed=9)[0]
    mean, var = sp.predict(Xs)
    cm = CompiledMean(sp)
    assert torch.allclose(cm(Xs), mean, rtol=1e-9, atol=1e-11)
    assert np.allclose(cm.numpy(Xs.numpy()), mean.numpy(), rtol=1e-9, atol=1e-11)
    assert torch.allclose(sp.mean_function()(Xs), mean, rtol=1e-10, atol=1e-12)
    v = sp.variance_function()(Xs) * sp.y_scale ** 2
    assert torch.allclose(v, var, rtol=1e-8, atol=1e-14)
    # differentiable in the window (what control's Jacobians and risk term need)
    W = Xs[:3].clone().requires_grad_(True)
    cm(W).sum().backward()
    assert torch.isfinite(W.grad).all() and W.grad.abs().sum() > 0


def test_warm_refit_keeps_two_stages(fitted):
    sp, X, y = fitted
    import copy
    gp = copy.deepcopy(sp)
    gp.fit(X[:100], y[:100], init=False, max_iter=5)
    assert gp.two_stage and "two-stage" in gp.fit(X[:100], y[:100], init=False, max_iter=2).message


@pytest.mark.parametrize("missing, joint", [(0.0, False), (0.4, True)])
def test_auto_posterior_is_joint_only_where_the_physics_misses_an_effect(missing, joint):
    """"auto": with complete physics the joint fit cannot halve PI's noise variance (0.02^2 here)
    and the posterior is the two-stage one, equal to a "residual" fit; with cos(3 a_k) of
    amplitude 0.4 missing from the physics file the joint fit keeps its posterior."""
    X, y = data(missing=missing)
    sp = ExactGP(kernel("sp"), center=False)
    report = sp.fit(X, y, max_iter=40)
    assert sp.two_stage != joint
    assert ("joint SP posterior" in report.message) == joint
    if not joint:
        ref = ExactGP(kernel("sp"), center=False)
        ref.sp_posterior = "residual"
        ref.fit(X, y, max_iter=40)
        Xs = data(20, seed=4)[0]
        assert torch.allclose(sp.predict(Xs)[0], ref.predict(Xs)[0], rtol=1e-10, atol=1e-12)
        assert float(sp.physics_log_noise) == float(ref.physics_log_noise)


def test_joint_posterior_stays_available(monkeypatch):
    monkeypatch.setattr(ExactGP, "sp_posterior", "joint")
    X, y = data()
    sp = ExactGP(kernel("sp"), center=False)
    sp.fit(X, y, max_iter=20)
    assert not sp.two_stage
    (L, alpha), = [(L, a) for _, L, a in sp.parts()]
    assert torch.equal(alpha, sp._factor()[1])


def _model_and_windows():
    from dfsb.plant.excitation import run_excitation
    from dfsb.experiments import furuta_physics, furuta_spec
    tr, _ = run_excitation("sin", 4.0, 2)
    model = DynamicsModel.create("sp", furuta_spec(4), tr.dt, physics=furuta_physics(),
                                 periodic=("theta",))
    model.gp.sp_posterior = "residual"
    model.fit([tr], max_points=150, max_iter=10, seed=0)
    return model, model.windows([tr])


def test_save_load_and_files_written_before_the_two_stage_sp(tmp_path):
    model, w = _model_and_windows()
    assert model.gp.two_stage
    model.save(tmp_path / "sp.pt")
    back = DynamicsModel.load(tmp_path / "sp.pt")
    assert back.gp.two_stage
    m0, v0 = model.predict(w.X[:50])
    m1, v1 = back.predict(w.X[:50])
    assert torch.equal(m0, m1) and torch.equal(v0, v1)
    # an older file has no physics noise: it is read as the joint GP it was fitted as
    payload = torch.load(tmp_path / "sp.pt", weights_only=True)
    del payload["state"]["physics_log_noise"]
    torch.save(payload, tmp_path / "old.pt")
    old = DynamicsModel.load(tmp_path / "old.pt")
    assert not old.gp.two_stage
    K = old.gp.kernel(old.gp.X, old.gp.X) + old.gp.noise_var * torch.eye(old.gp.X.shape[0])
    Xs = old.prepare(w.X[:20])
    joint = old.gp.kernel(Xs, old.gp.X) @ torch.linalg.solve(K, old.gp.y) * old.gp.y_scale
    assert torch.allclose(old.predict(w.X[:20], with_var=False)[0], joint, rtol=1e-7, atol=1e-12)


def test_online_form_starts_at_the_batch_stages_and_learns_both(fitted):
    sp, X, y = fitted
    ogp = OnlineGP.from_gp(sp)
    assert isinstance(ogp, TwoStageOnlineGP)
    Xn, yn = data(3, seed=11)
    m, v = ogp.update(Xn[:1], yn[:1])
    m0, v0 = sp.predict(Xn[:1])
    assert torch.allclose(m, m0, rtol=1e-9) and torch.allclose(v, v0, rtol=1e-7)
    # after learning x1: the physics stage is PI's batch posterior on X + x1; the residual stage
    # the nonparametric GP on the old residuals and x1's residual under that physics posterior
    X2, y2 = torch.cat([X, Xn[:1]]), torch.cat([y, yn[:1]])
    with torch.no_grad():
        k1, k2 = sp.kernel.physics, sp.kernel.nonparametric
        s = float(sp.y_scale)
        A1 = k1(X2, X2) + math.exp(float(sp.physics_log_noise)) * torch.eye(len(y2))
        a1 = torch.linalg.solve(A1, y2 / s)
        r_new = yn[0] / s - k1(Xn[:1], X2) @ a1
        r2 = torch.cat([sp.residuals(), r_new])
        A2 = k2(X2, X2) + sp.noise_var * torch.eye(len(y2))
        a2 = torch.linalg.solve(A2, r2)
        want = (k1(Xn[1:], X2) @ a1 + k2(Xn[1:], X2) @ a2) * s
    assert torch.allclose(ogp.predict(Xn[1:])[0], want, rtol=1e-8, atol=1e-10)


def test_online_retraining_rebuilds_both_stages_on_the_kept_samples(fitted):
    """retrain_every 2: after two samples the stages are those of the refitted two-stage GP on
    the kept samples (budget 100: the newest 100), i.e. its batch prediction."""
    import copy
    sp, X, y = fitted
    latest = {}

    def retrain(Xk, yk):
        gp = copy.deepcopy(sp)
        gp.fit(Xk, yk, init=False, max_iter=3)
        latest["gp"] = gp
        return gp
    ogp = OnlineGP.from_gp(sp, budget=100, retrain=retrain, retrain_every=2)
    Xn, yn = data(3, seed=12)
    ogp.update(Xn[:1], yn[:1])
    assert ogp.retrains == 0
    ogp.update(Xn[1:2], yn[1:2])
    assert ogp.retrains == 1 and len(ogp) == 100
    kept = torch.cat([X, Xn[:2]])[-100:]
    assert torch.equal(latest["gp"].X, kept)
    m, v = ogp.predict(Xn[2:])
    m0, v0 = latest["gp"].predict(Xn[2:])
    assert torch.allclose(m, m0, rtol=1e-8) and torch.allclose(v, v0, rtol=1e-6)


def test_parts_ratio_band_is_exact_where_the_ratio_is_fixed():
    """Bootstrap of SP / min(PI, NP) over rollout starts: SP's errors 1.1 x PI's and NP's twice
    PI's give 1.1 in every resample; independent errors give an interval around the plain ratio."""
    from dfsb.experiments import parts_ratio_band
    rng = np.random.default_rng(0)
    e = rng.normal(size=(30, 100))
    b = parts_ratio_band(1.1 * e, e, 2 * e, draws=200)
    assert b["worst_k"] == pytest.approx([1.1] * 3, rel=1e-12) and b["widest_k_interval"] < 1e-12
    e2 = rng.normal(size=(30, 100))
    b = parts_ratio_band(e2, e, 2 * e, draws=200)
    plain = np.sqrt((e2 ** 2).mean(0)) / np.sqrt((e ** 2).mean(0))
    assert b["last_k"][0] < plain[-1] < b["last_k"][1]
    assert b["worst_k"][2] >= plain.max() * 0.9
