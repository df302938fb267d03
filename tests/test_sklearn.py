"""dfsb.sklearn.DFSBRegressor: scikit-learn's own estimator checks, model selection, and
agreement with the DynamicsModel it wraps."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from importlib import resources

import numpy as np
import pytest
from sklearn.model_selection import GridSearchCV, KFold

from dfsb.model import DynamicsModel
from dfsb.data import WindowSpec
from dfsb.physics import PhysicalModel
from dfsb.sklearn import DFSBRegressor, trajectory_windows

PENDULUM = """target = "q"
[[term]]
factors = [{var = "q", order = 1}]
[[term]]
factors = [{var = "q", fn = "sin"}]
"""

# scikit-learn's check suite, run in a fresh interpreter: SCIPY_ARRAY_API=1 must be set before
# scipy is imported, else sklearn skips check_array_api_input. Every check must pass, none skipped.
CHECKS = r"""
import json, sys, warnings
from sklearn.utils.estimator_checks import check_estimator
from dfsb.sklearn import DFSBRegressor
physics, which = sys.argv[1], sys.argv[2]
est = {"np": DFSBRegressor(max_iter=5), "sp": DFSBRegressor(kind="sp", physics=physics, max_iter=5),
       "sparse": DFSBRegressor(sparse=32, r="identity", max_iter=30)}[which]
out = []
def record(estimator, check_name, exception, status, expected_to_fail, expected_to_fail_reason):
    out.append({"estimator": repr(estimator), "check": check_name, "status": status,
                "error": None if exception is None else repr(exception)[:300]})
check_estimator(est, on_fail=None, on_skip=None, callback=record)
print(json.dumps(out))
"""


@pytest.mark.parametrize("which", ["np", "sp", "sparse"])
def test_check_estimator_passes_every_check(which):
    """One estimator per interpreter (exact np, exact sp with a physics file, sparse np)."""
    env = {**os.environ, "SCIPY_ARRAY_API": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", CHECKS, PENDULUM, which], env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    bad = [r for r in results if r["status"] != "passed"]
    assert not bad, bad
    names = {r["check"] for r in results}
    for must in ("check_regressors_train", "check_estimators_pickle", "check_fit_idempotent",
                 "check_methods_subset_invariance", "check_array_api_input",
                 "check_regressor_data_not_an_array", "check_n_features_in_after_fitting"):
        assert must in names
    assert len({r["estimator"] for r in results}) == 1 and len(results) >= 50


def ar_data(n=400, seed=0):
    """q_{k+1} = -0.8 q_{k-2} + 0.5 sin(q_k) + 0.1 e_k: the next step needs two lags of history."""
    rng = np.random.default_rng(seed)
    q = np.zeros(n)
    for k in range(3, n - 1):
        q[k + 1] = -0.8 * q[k - 2] + 0.5 * np.sin(q[k]) + 0.1 * rng.normal()
    X = np.stack([q[k - np.arange(5)] for k in range(4, n - 1)])  # windows of W = 4 lags
    return X, q[5:] - q[4:-1]


def test_grid_search_chooses_lags_and_r():
    X, y = ar_data()
    gs = GridSearchCV(DFSBRegressor(max_iter=50), {"lags": [1, 2, 4], "r": ["identity", "diagonal"]},
                      cv=KFold(3), scoring="neg_root_mean_squared_error")
    gs.fit(X, y)
    rmse = {(p["lags"], p["r"]): -s for p, s in zip(gs.cv_results_["params"], gs.cv_results_["mean_test_score"])}
    assert gs.best_params_["lags"] >= 2               # the process reads q_{k-2}
    assert min(rmse[(1, r)] for r in ("identity", "diagonal")) > 1.4 * -gs.best_score_
    assert -gs.best_score_ < 0.12                     # the innovation noise is 0.1
    assert gs.best_estimator_.lags == gs.best_params_["lags"] and gs.best_estimator_.window_lags_ == 4


def test_predictive_std_covers_new_measurements():
    X, y = ar_data(n=700, seed=1)
    est = DFSBRegressor(lags=2, max_iter=50).fit(X[:350], y[:350])
    mean, std = est.predict(X[350:], return_std=True)
    inside = np.abs(y[350:] - mean) <= 2 * std
    assert 0.90 <= inside.mean() <= 0.99                # Gaussian noise: 95.4 %
    assert np.all(std >= 0.09)                          # the noise (0.1) is part of the band
    np.testing.assert_allclose(est.predict(X[350:]), mean)


def test_windows_of_a_trajectory_match_the_dynamics_model():
    from dfsb.plant.excitation import run_excitation

    traj, _ = run_excitation("sin", 3.0, 1)
    text = resources.files("dfsb").joinpath("furuta.toml").read_text()
    X, y = trajectory_windows(traj, target="theta", positions=("alpha", "theta"), inputs=("u",), lags=8)
    est = DFSBRegressor(kind="sp", physics=text, lags=5, positions=("alpha", "theta"), inputs=("u",),
                        periodic=("theta",), dt=traj.dt, max_iter=15, max_points=None).fit(X, y)
    # the estimator's training inputs are exactly DynamicsModel's lags-5 windows from step 3 on
    # (lags 8 start at step 8), and with the same hyperparameters it predicts what that model does
    spec = WindowSpec(task="forward", target="theta", positions=("alpha", "theta"), inputs=("u",), lags=5)
    ref = DynamicsModel.create("sp", spec, traj.dt, physics=PhysicalModel.from_toml(text),
                               periodic=("theta",))
    w = ref.windows([traj.segment(3)], max_points=None)
    np.testing.assert_array_equal(est.model_.gp.X.numpy(), ref.prepare(w.X).numpy())
    np.testing.assert_array_equal(w.y, y)
    ref.gp.X, ref.gp.y = est.model_.gp.X, est.model_.gp.y
    ref.gp.load_state_dict(est.model_.gp.state_dict())
    m_ref, v_ref = ref.predict(w.X)
    mean, std = est.predict(X, return_std=True)
    np.testing.assert_allclose(mean, m_ref.numpy(), rtol=1e-12, atol=1e-15)
    noise = ref.gp.noise_var * float(ref.gp.y_scale) ** 2
    np.testing.assert_allclose(std, np.sqrt(v_ref.numpy() + noise), rtol=1e-12)
    # and fit_windows on those windows is the trajectory fit: same NLL to rounding
    # (BLAS results depend on memory alignment; L-BFGS carries last bits along)
    ref2 = DynamicsModel.create("sp", spec, traj.dt, physics=PhysicalModel.from_toml(text),
                                periodic=("theta",))
    ref2.fit([traj.segment(3)], max_points=None, max_iter=15)
    assert abs(ref2.report.nll - est.nll_) < 1e-4 * abs(est.nll_)
    assert est.score(X, y) > 0.9


@pytest.mark.parametrize("kwargs, n_features, match", [
    ({"positions": ("a", "b")}, 7, "7 feature"),
    ({"lags": 9}, 5, "lags must be"),
    ({"kind": "pi"}, 5, "needs a physical model"),
    ({"kind": "der"}, 5, "needs windows of 14 lags"),
    ({"kind": "nope"}, 5, "kind must be"),
    ({"kind": "pi", "physics": "/nonexistent/physics.toml"}, 5, "physics.toml"),
    ({"kind": "pi", "physics": PENDULUM, "target": "p"}, 5, "differs from target='p'"),
])
def test_bad_parameters_fail_at_fit_with_one_line(kwargs, n_features, match):
    est = DFSBRegressor(**kwargs)                       # __init__ never fails
    X = np.random.default_rng(0).normal(size=(30, n_features))
    with pytest.raises(ValueError, match=match):
        est.fit(X, X[:, 0])
