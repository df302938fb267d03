"""The prior mean chosen on held-out data (prior_mean "heldout", ``DynamicsModel.choose_prior_mean``):
a wheel spinning faster than it was trained at (Newton's first law: the reference is right), a
strongly damped servo (the velocity does not persist: the reference is wrong), the chosen model
against the one fitted directly, the model file, the CLI."""

import math
import warnings

import numpy as np
import pytest
import torch

from dfsb import model as dm
from dfsb.cli import main
from dfsb.data import Trajectory, WindowSpec, save_trajectory
from dfsb.evaluation import one_step_scores
from dfsb.model import DynamicsModel, ModelConfig

DT = 0.01


def wheel(v0, n=300, seed=0):
    """A wheel spinning down by viscous friction (0.3 / s) with a cogging torque, angle x."""
    rng = np.random.default_rng(seed)
    x, v = np.zeros(n), v0
    x[0] = rng.uniform(-3, 3)
    for k in range(n - 1):
        v += DT * (-0.3 * v - 0.5 * math.sin(x[k]))
        x[k + 1] = x[k] + DT * v
    return Trajectory(t=np.arange(n) * DT, columns={"x": x + 1e-5 * rng.standard_normal(n)})


def servo(n=300, seed=0, noise=1e-3):
    """A first-order servo (no velocity memory): Delta x_{k+1} = 0.05 (u_k - x_k), u a smooth command."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    u = np.sin(1.3 * t + rng.uniform(0, 6)) + 0.5 * np.sin(3.1 * t + rng.uniform(0, 6))
    x = np.zeros(n)
    for k in range(1, n - 1):
        x[k + 1] = x[k] + 0.05 * (u[k] - x[k])
    return Trajectory(t=t, columns={"x": x + noise * rng.standard_normal(n), "u": u})


WHEEL = WindowSpec(task="forward", target="x", positions=("x",), lags=3)
SERVO = WindowSpec(task="forward", target="x", positions=("x",), inputs=("u",), lags=3, input_lags=2)


def fitted(kind, spec, trajs, prior_mean, **options):
    m = DynamicsModel.create(kind, spec, DT, prior_mean=prior_mean, **options)
    m.fit(trajs, max_points=400, max_iter=30, calibrate=False)
    return m


def nrmse(model, traj):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return one_step_scores(model, traj)["nrmse"]


def test_a_wheel_tested_faster_than_trained_chooses_the_reference_and_it_extrapolates():
    trajs = [wheel(2.0, seed=1), wheel(4.0, seed=2)]
    chosen = fitted("der", WHEEL, trajs, "heldout", periodic=("x",))
    assert chosen.config.prior_mean == "reference"
    record = chosen.config.extra["prior_mean_choice"]
    assert record["chosen"] == "reference" and record["log_ratio"] < -0.5
    assert set(record["held_out"]) == set(dm.PRIOR_MEAN_DESIGNS)
    # the fact the choice stands for: at 4x the training speed the constant mean bends away
    fast = wheel(15.0, seed=3)
    constant = fitted("der", WHEEL, trajs, "constant", periodic=("x",))
    assert nrmse(chosen, fast) < 0.2 * nrmse(constant, fast)


@pytest.mark.parametrize("kind, noise", [("np", 1e-3), ("der", 1e-4)])
def test_a_strongly_damped_servo_in_region_keeps_the_constant_mean(kind, noise):
    trajs = [servo(seed=1, noise=noise), servo(seed=2, noise=noise)]
    chosen = fitted(kind, SERVO, trajs, "heldout")
    assert chosen.config.prior_mean == "constant"
    assert chosen.config.extra["prior_mean_choice"]["log_ratio"] > 0.3
    test = servo(seed=3, noise=noise)     # the same region: the reference's residual fit is worse
    reference = fitted(kind, SERVO, trajs, "reference")
    assert nrmse(chosen, test) < nrmse(reference, test)


@pytest.mark.parametrize("kind, spec, trajs, options", [
    ("der", WHEEL, lambda: [wheel(2.0, seed=1), wheel(4.0, seed=2)], {"periodic": ("x",)}),
    ("np", SERVO, lambda: [servo(seed=1), servo(seed=2)], {})])
def test_the_chosen_model_is_the_model_fitted_directly_with_that_prior_mean(kind, spec, trajs, options):
    trajs = trajs()
    chosen = DynamicsModel.create(kind, spec, DT, prior_mean="heldout", **options)
    chosen.fit(trajs, max_points=400, max_iter=30)        # calibrated, range-guarded (np)
    direct = DynamicsModel.create(kind, spec, DT, prior_mean=chosen.config.prior_mean, **options)
    direct.fit(trajs, max_points=400, max_iter=30)
    X = chosen.windows([wheel(8.0, seed=5)] if spec is WHEEL else [servo(seed=5)]).X
    (m1, v1), (m2, v2) = chosen.predict(X), direct.predict(X)
    assert torch.allclose(m1, m2, atol=1e-10, rtol=0) and torch.allclose(v1, v2, atol=1e-10, rtol=0)
    p1, p2 = chosen.predictive(X)[1], direct.predictive(X)[1]
    assert np.allclose(p1, p2, atol=1e-12, rtol=1e-10)      # the calibration is the chosen fit's
    extra = {k: v for k, v in chosen.config.extra.items() if k != "prior_mean_choice"}
    assert extra.keys() == direct.config.extra.keys()


def test_the_file_holds_the_choice_and_an_old_file_reads_as_before(tmp_path):
    trajs = [wheel(2.0, seed=1), wheel(4.0, seed=2)]
    chosen = fitted("der", WHEEL, trajs, "heldout", periodic=("x",))
    chosen.save(tmp_path / "m.dfsb")
    loaded = DynamicsModel.load(tmp_path / "m.dfsb")
    assert loaded.config.prior_mean == "reference" and not loaded.chooses_prior_mean
    X = chosen.windows([wheel(8.0, seed=5)]).X
    assert torch.allclose(loaded.predict(X)[0], chosen.predict(X)[0], atol=1e-12, rtol=0)
    # a description without the key (every file before the setting) is a constant model
    d = chosen.config.to_json()
    del d["prior_mean"]
    assert ModelConfig.from_json(d).prior_mean == "constant"
    # "heldout" is never what a description holds
    assert ModelConfig.from_json(chosen.config.to_json()).prior_mean in dm.PRIOR_MEANS


def test_an_inverse_model_makes_no_choice():
    spec = WindowSpec(task="inverse", target="u", positions=("x",), lags=3)
    m = DynamicsModel.create("np", spec, DT, prior_mean="heldout")
    assert not m.chooses_prior_mean and m.config.prior_mean == "constant"


def test_cli_fit_prior_mean_heldout_and_sklearn_refuses_it(tmp_path, capsys):
    data = []
    for i, tr in enumerate([wheel(2.0, seed=1), wheel(4.0, seed=2)]):
        save_trajectory(tr, tmp_path / f"r{i}.npz")
        data += ["--data", str(tmp_path / f"r{i}.npz")]
    out = tmp_path / "m.pt"
    assert main(["fit", *data, "--task", "forward", "--target", "x", "--positions", "x",
                 "--model", "der", "--lags", "3", "--periodic", "x", "--max-points", "400",
                 "--max-iter", "30", "--prior-mean", "heldout", "--quiet", "--out", str(out)]) == 0
    assert DynamicsModel.load(out).config.prior_mean == "reference"
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    assert "reference chosen on held-out windows" in capsys.readouterr().out
    from dfsb.sklearn import DFSBRegressor
    w = DynamicsModel.create("np", WHEEL, DT).windows([wheel(2.0)])
    with pytest.raises(ValueError, match="heldout"):
        DFSBRegressor(kind="np", positions=("x",), target="x", dt=DT, lags=3,
                      prior_mean="heldout").fit(w.X, w.y)
