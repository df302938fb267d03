"""The reference as prior mean (ModelConfig.prior_mean "reference"): m0(x) = theta_k - theta_{k-1}
against a GP fitted by hand to y - m0, far from the data, rollouts, the model file, online."""

import copy
import json
import math

import numpy as np
import pytest
import torch

from dfsb.data import Trajectory, WindowSpec
from dfsb.gp import CompiledMean, ExactGP
from dfsb.model import DynamicsModel, ModelConfig
from dfsb.online import OnlineGP, SparseOnlineGP
from dfsb.physics import PhysicalModel
from dfsb.rollout import rollout, window_at

PHYSICS = """
target = "theta"
[[term]]
factors = [{var = "theta", fn = "sin"}]
[[term]]
factors = [{var = "theta", order = 1}]
"""
SPEC = WindowSpec(task="forward", target="theta", positions=("alpha", "theta"), lags=3)
DT = 0.01


def pendulum(n=500, seed=0):
    """A damped pendulum theta, its pivot driven by alpha = a sum of sines (semi-implicit Euler)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    w1, w2, p = 2.0, 5.3, rng.uniform(0, 6)
    a = 0.3 * np.sin(w1 * t) + 0.1 * np.sin(w2 * t + p)
    add = -0.3 * w1 ** 2 * np.sin(w1 * t) - 0.1 * w2 ** 2 * np.sin(w2 * t + p)
    th, v = np.zeros(n), 0.0
    th[0] = 0.6 * rng.uniform(0.5, 1.0)
    for k in range(n - 1):
        v += DT * (-9.0 * math.sin(th[k]) - 0.5 * v + 2.0 * math.cos(th[k]) * add[k])
        th[k + 1] = th[k] + DT * v
    return Trajectory(t=t, columns={"alpha": a, "theta": th + 1e-5 * rng.standard_normal(n)})


def fitted(kind="np", prior_mean="reference", **options):
    physics = PhysicalModel.from_toml(PHYSICS, "test") if kind in ("pi", "sp") else None
    model = DynamicsModel.create(kind, SPEC, DT, physics=physics, prior_mean=prior_mean, **options)
    model.fit([pendulum()], max_points=200, max_iter=15, calibrate=False)
    return model


def velocity(model, X):
    s = model.layout["theta"].start
    X = torch.as_tensor(X, dtype=torch.float64)
    return X[:, s] - X[:, s + 1]


@pytest.fixture(scope="module")
def np_model():
    return fitted("np")


def test_reference_equals_a_gp_fitted_by_hand_to_the_residual(np_model):
    m = np_model
    X = m.gp.X
    dv = velocity(m, X)
    y = m.gp.targets()
    by_hand = ExactGP(m.gp.kernel, center=True)           # prior mean: the residual's mean
    by_hand.set_data(X, y - dv)
    by_hand.log_noise.data.copy_(m.gp.log_noise.data)
    test = m.prepare(m.windows([pendulum(300, seed=1)], max_points=None).X)
    mean, var = m.predict(test)
    hm, hv = by_hand.predict(test)
    assert torch.allclose(mean, hm + velocity(m, test), atol=1e-10, rtol=0)
    assert torch.allclose(var, hv, atol=1e-14, rtol=1e-10)
    # the stored targets are the observed ones: Delta theta_{k+1} of the windows
    w = m.windows([pendulum()], max_points=200)
    assert torch.allclose(y, torch.as_tensor(w.y), atol=1e-12)


@pytest.mark.parametrize("kind", ["np", "der", "pi"])
def test_far_from_the_data_the_mean_is_the_constant_velocity_guess(kind):
    m = fitted(kind)
    s = m.layout["theta"].start
    L = m.spec.lags                                   # der reads longer windows
    X = np.zeros((3, m.spec.dim))
    for i, v in enumerate((0.8, -1.5, 3.0)):          # rad per step: 20-90x the training speeds
        X[i, s:s + L + 1] = 50.0 * v - v * np.arange(L + 1)
    mean, _ = m.predict(X)
    v = np.array([0.8, -1.5, 3.0])
    # an RBF kind falls back to its prior, m0 + the residual's mean (small); PI keeps its basis
    # functions, which grow with the velocity: only the RBF kinds must meet the reference there
    if kind != "pi":
        assert np.allclose(mean.numpy(), v + float(m.gp.y_mean), atol=1e-6)
    off = fitted(kind, "constant")
    if kind != "pi":
        assert np.allclose(off.predict(X)[0].numpy(), float(off.gp.y_mean), atol=1e-6)


def test_compiled_mean_mean_function_and_rollout_follow_the_prior(np_model):
    m = np_model
    tr = pendulum(300, seed=2)
    X = m.prepare(m.windows([tr], max_points=None).X)
    mean = m.predict(X, with_var=False)[0]
    cm = CompiledMean(m.gp)
    assert torch.allclose(cm(X), mean, atol=1e-10)
    assert np.allclose(cm.numpy(X.numpy()), mean.numpy(), atol=1e-10)
    assert torch.allclose(m.gp.mean_function()(X), mean, atol=1e-10)
    # a 20-step rollout (alpha from the file) against stepping the residual GP by hand
    by_hand = ExactGP(m.gp.kernel, center=True)
    by_hand.set_data(m.gp.X, m.gp.targets() - velocity(m, m.gp.X))
    by_hand.log_noise.data.copy_(m.gp.log_noise.data)
    k0, K = 50, 20
    res = rollout(m, tr, K, starts=[k0], known=("alpha",))
    theta = list(tr.column("theta")[: k0 + 1])
    for k in range(k0, k0 + K):
        bufs = {"alpha": torch.as_tensor(tr.column("alpha")[None, : k + 1]),
                "theta": torch.as_tensor(np.array(theta)[None, :])}
        W = m.prepare(window_at(m, bufs, k))
        theta.append(theta[-1] + float(by_hand.predict(W)[0][0]) + float(velocity(m, W)[0]))
    assert np.allclose(res.mean[0], theta[k0 + 1:], atol=1e-9)


def test_constant_is_main_and_its_file_has_no_new_key(tmp_path):
    m = fitted("np", "constant")
    assert m.gp.prior_w is None and m.config.prior_mean == "constant"
    by_hand = ExactGP(m.gp.kernel, center=True)
    by_hand.set_data(m.gp.X, m.gp.targets())
    by_hand.log_noise.data.copy_(m.gp.log_noise.data)
    X = m.gp.X[:50]
    assert torch.allclose(m.predict(X)[0], by_hand.predict(X)[0], atol=1e-12)
    assert "prior_mean" not in m.config.to_json()        # the file a dfsb before the setting wrote
    d = m.config.to_json()
    assert ModelConfig.from_json(d).prior_mean == "constant"
    m.save(tmp_path / "c.pt")
    assert DynamicsModel.load(tmp_path / "c.pt").gp.prior_w is None


def test_an_old_file_reads_as_constant_even_where_the_default_is_reference(tmp_path, monkeypatch):
    import dfsb.model as dm
    m = fitted("np", "constant")
    m.save(tmp_path / "old.pt")
    monkeypatch.setattr(dm, "PRIOR_MEAN", {"np": "reference"})
    new = DynamicsModel.load(tmp_path / "old.pt")
    assert new.config.prior_mean == "constant" and new.gp.prior_w is None
    assert torch.allclose(new.predict(m.gp.X[:20])[0], m.predict(m.gp.X[:20])[0], atol=1e-12)
    created = DynamicsModel.create("np", SPEC, DT)            # a new model takes the default
    assert created.config.prior_mean == "reference" and created.gp.prior_w is not None


@pytest.mark.parametrize("kind", ["np", "sp"])
def test_saved_and_loaded_model_predicts_the_same(kind, tmp_path):
    m = fitted(kind)
    m.save(tmp_path / "m.pt")
    assert json.loads(torch.load(tmp_path / "m.pt", weights_only=True)["description"])["prior_mean"] == "reference"
    new = DynamicsModel.load(tmp_path / "m.pt")
    X = m.prepare(m.windows([pendulum(200, seed=3)], max_points=None).X)
    for a, b in zip(m.predict(X), new.predict(X)):
        assert torch.allclose(a, b, atol=1e-12)


def test_inverse_models_are_unchanged():
    spec = WindowSpec(task="inverse", target="alpha", positions=("theta",), lags=3)
    m = DynamicsModel.create("np", spec, DT, prior_mean="reference")
    assert m.gp.prior_w is None


def test_bad_setting_is_one_line():
    from dfsb.errors import ModelError
    with pytest.raises(ModelError, match="prior_mean must be one of"):
        DynamicsModel.create("np", SPEC, DT, prior_mean="zero")


@pytest.mark.parametrize("kind", ["np", "sp"])
def test_online_gp_starts_where_the_fixed_model_is_and_learns_full_targets(kind):
    m = fitted(kind)
    tr = pendulum(120, seed=4)
    w = m.windows([tr], max_points=None)
    X, y = m.prepare(w.X), torch.as_tensor(w.y)
    ogp = OnlineGP.from_gp(m.gp)
    fixed = m.predict(X)
    mean, var = ogp.predict(X)
    assert torch.allclose(mean, fixed[0], atol=1e-8) and torch.allclose(var, fixed[1], atol=1e-10)
    # learning them = the fixed GP (same hyperparameters and standardisation) on every window
    for i in range(len(y)):
        ogp.update(X[i:i + 1], y[i:i + 1])
    if kind == "np":
        both = copy.deepcopy(m.gp)
        both.X, both.y = torch.cat([m.gp.X, X]), torch.cat([m.gp.y, m.gp.standardise(X, y)])
        both._cache = None
        test = X[::7]
        assert torch.allclose(ogp.predict(test)[0], both.predict(test)[0], atol=1e-8)
        assert torch.allclose(ogp.y, torch.cat([m.gp.targets(), y]), atol=1e-12)


def test_sparse_engine_far_mean_compiled_mean_and_online():
    m = fitted("sp", sparse=16)
    s = m.layout["theta"].start
    X = np.zeros((1, SPEC.dim))
    X[0, s:s + SPEC.lags + 1] = 40.0 - 2.0 * np.arange(SPEC.lags + 1)
    X = m.prepare(X)
    mean = m.predict(X)[0]
    assert torch.allclose(CompiledMean(m.gp)(X), mean, atol=1e-9)
    tr = pendulum(100, seed=5)
    w = m.windows([tr], max_points=None)
    W, y = m.prepare(w.X), torch.as_tensor(w.y)
    ogp = SparseOnlineGP.from_gp(m.gp)
    assert torch.allclose(ogp.predict(W)[0], m.predict(W)[0], atol=1e-8)
    first, _ = ogp.update(W[:5], y[:5])                  # prequential: each before it is learned
    assert float(first[0]) == pytest.approx(float(m.predict(W[:1])[0][0]), abs=1e-8)
    # the learned targets enter as y - m0: the predictions stay where the data are (a target
    # learned without its m0 would pull them by about |Delta theta_k|)
    err = (ogp.predict(W)[0] - y).abs().max() / velocity(m, W).abs().max()
    assert float(err) < 0.05


def test_sklearn_and_cli_pass_the_setting(tmp_path):
    from dfsb.cli import main
    from dfsb.data import save_trajectory
    from dfsb.sklearn import DFSBRegressor, trajectory_windows
    X, y = trajectory_windows(pendulum(), target="theta", positions=("alpha", "theta"), lags=3)
    est = DFSBRegressor(kind="np", positions=("alpha", "theta"), target="theta", dt=DT,
                        max_iter=10, max_points=150, prior_mean="reference").fit(X, y)
    assert est.model_.config.prior_mean == "reference"
    assert np.allclose(est.predict(X[:30]), est.model_.predict(X[:30])[0].numpy())
    with pytest.raises(ValueError, match="prior_mean"):
        DFSBRegressor(kind="np", positions=("alpha", "theta"), prior_mean="x").fit(X, y)
    save_trajectory(pendulum(), tmp_path / "d.npz")
    assert main(["fit", "--data", str(tmp_path / "d.npz"), "--task", "forward", "--target", "theta",
                 "--positions", "alpha,theta", "--model", "np", "--lags", "3", "--max-points", "150",
                 "--max-iter", "10", "--prior-mean", "reference", "--quiet",
                 "--out", str(tmp_path / "m.pt")]) == 0
    assert DynamicsModel.load(tmp_path / "m.pt").config.prior_mean == "reference"


def test_offset_warning_reads_the_targets_the_gp_fits():
    """A pendulum whirling at a steady rate: Delta theta's mean is far above its spread, which a
    physics model without a constant term cannot fit under the constant prior (warned), while
    y - m0 = Delta theta_{k+1} - Delta theta_k has no offset under the reference (no warning)."""
    import warnings
    t = np.arange(300) * DT
    traj = Trajectory(t=t, columns={"alpha": 0.1 * np.sin(3 * t),
                                    "theta": 4.0 * t + 0.02 * np.sin(7 * t)})
    physics = PhysicalModel.from_toml(PHYSICS, "test")
    const = DynamicsModel.create("pi", SPEC, DT, physics=physics, prior_mean="constant")
    w = const.windows([traj], max_points=None)
    with pytest.warns(UserWarning, match="no constant term"):
        const.fit_windows(w.X, w.y, max_iter=3)
    ref = DynamicsModel.create("pi", SPEC, DT, physics=physics, prior_mean="reference")
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        ref.fit_windows(w.X, w.y, max_iter=3)
