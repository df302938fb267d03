"""Rollouts and the ARX model against hand-computable facts."""

import numpy as np
import pytest
import torch

from dfsb.arx import ARXModel
from dfsb.data import Trajectory, WindowSpec
from dfsb.metrics import kstep_band, kstep_rmse, nrmse
from dfsb.model import DynamicsModel, wrap_periodic
from dfsb.rollout import rollout


def arx_trajectory(n=800, seed=0):
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.uniform(-1, 1, n // 20 + 1), 20)[:n]
    a = np.zeros(n)
    for k in range(2, n - 1):
        a[k + 1] = 1.2 * a[k] - 0.4 * a[k - 1] + 0.1 * u[k - 1] + 0.05 * u[k - 2]
    theta = np.cumsum(0.02 * np.sin(np.arange(n) * 0.05)) + 0.1 * a
    return Trajectory(t=np.arange(n) * 0.01, columns={"alpha": a, "theta": theta, "u": u})


def test_arx_recovers_the_coefficients_and_simulates_exactly():
    tr = arx_trajectory()
    arx = ARXModel.fit([tr], "alpha", "u", na=2, nb=3)
    assert np.allclose(arx.coef, [1.2, -0.4, 0.0, 0.1, 0.05, 0.0], atol=1e-9)
    sim = arx.simulate(tr, 100, 50)
    assert np.allclose(sim, tr.column("alpha")[101:151], atol=1e-9)
    # the rollout predictor gives the same next value from (B, t+1) buffers
    buf = {"alpha": torch.as_tensor(tr.column("alpha")[None, :101]),
           "u": torch.as_tensor(tr.column("u")[None, :101])}
    assert float(arx(buf)) == pytest.approx(tr.column("alpha")[101], abs=1e-9)
    # one_step: every one-step prediction of the file is the recursion's next value
    pred, target = arx.one_step(tr)
    assert len(target) == len(tr) - 1 - arx.lags
    np.testing.assert_allclose(target, tr.column("alpha")[arx.lags + 1:], atol=0)
    np.testing.assert_allclose(pred, target, atol=1e-9)


def test_rollout_first_step_equals_one_step_prediction_and_known_come_from_file():
    tr = arx_trajectory()
    spec = WindowSpec(task="forward", target="theta", positions=("alpha", "theta"), lags=4)
    model = DynamicsModel.create("np", spec, tr.dt)
    model.fit([tr], max_points=200, max_iter=20)
    res = rollout(model, tr, 15, starts=[50, 300, 600], known=("alpha",), particles=4, seed=3)
    w = model.windows([tr], max_points=None)
    ks = w.origin[:, 1]
    mean, _ = model.predict(w.X, with_var=False)
    for i, k0 in enumerate(res.starts):
        row = int(np.flatnonzero(ks == k0)[0])
        assert res.mean[i, 0] == pytest.approx(tr.column("theta")[k0] + float(mean[row]), abs=1e-12)
    assert np.allclose(res.truth, tr.column("theta")[res.starts[:, None] + np.arange(1, 16)])
    assert res.particles.shape == (3, 4, 15)
    # with ARX-predicted alpha on an exact ARX system the rollout is the same
    arx = ARXModel.fit([tr], "alpha", "u", na=2, nb=3)
    res2 = rollout(model, tr, 15, starts=[50, 300, 600], predictors={"alpha": arx})
    assert np.allclose(res2.mean, res.mean, atol=1e-7)
    # an ARX with more input lags than the model's windows: the buffers hold what it needs
    long = ARXModel.fit([tr], "alpha", "u", na=2, nb=12)
    res3 = rollout(model, tr, 15, starts=[50, 300, 600], predictors={"alpha": long})
    assert np.allclose(res3.mean, res.mean, atol=1e-6)


def test_wrap_periodic_keeps_differences_and_puts_newest_in_range():
    X = torch.tensor([[7.0, 6.9, 6.8, 0.1], [-9.5, -9.4, -9.3, 0.2]], dtype=torch.float64)
    W = wrap_periodic(X, {"theta": slice(0, 3), "u": slice(3, 4)}, ("theta",))
    assert torch.all((W[:, 0] >= -np.pi) & (W[:, 0] < np.pi))
    assert torch.allclose(W[:, :3].diff(dim=1), X[:, :3].diff(dim=1))
    assert torch.equal(W[:, 3], X[:, 3])


def test_metrics():
    truth = np.array([1.0, -1.0, 1.0, -1.0])
    assert nrmse(truth, truth) == 0
    assert nrmse(np.zeros(4), truth) == pytest.approx(1.0)
    e = np.random.default_rng(0).normal(size=(200, 5)) * np.arange(1, 6)
    r = kstep_rmse(e)
    lo, hi = kstep_band(e)
    assert np.all(lo <= r) and np.all(r <= hi) and r[-1] > r[0]


def test_arx_select_prefers_the_smaller_model_among_ties():
    """An exact ARX(1, 2) system with small output noise: larger orders fit as well (ties within
    noise), and the parsimonious choice is the true order."""
    rng = np.random.default_rng(3)
    n = 3000
    u = np.sin(np.arange(n) * 0.05) + 0.5 * np.sin(np.arange(n) * 0.013)
    q = np.zeros(n)
    for k in range(1, n - 1):
        q[k + 1] = 0.8 * q[k] + 0.15 * u[k] + 0.05 * u[k - 1]
    tr = Trajectory(t=np.arange(n) * 0.01, columns={"alpha": q + rng.normal(0, 1e-4, n), "u": u})
    m = ARXModel.select([tr], "alpha", "u")
    assert (m.na, m.nb) == (1, 2)
    assert m.coef[:3] == pytest.approx([0.8, 0.15, 0.05], abs=5e-3)
    strict = ARXModel.select([tr], "alpha", "u", tolerance=0.0)
    assert strict.na + strict.nb >= m.na + m.nb


def test_robust_kstep_statistics():
    from dfsb.metrics import diverged_fraction, kstep_median_abs
    e = np.array([[0.1, -0.2], [0.0, 0.1], [1.0, 6.3]])
    assert kstep_median_abs(e) == pytest.approx([0.1, 0.2])
    assert diverged_fraction(e, 0.5) == pytest.approx(1 / 3)
