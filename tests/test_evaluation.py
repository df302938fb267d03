"""Honest uncertainty in `dfsb evaluate`: NLPD, 2-sigma coverage, the trivial reference, and the
same scored windows for every kind of model."""

import json

import numpy as np
import pytest
from scipy.stats import norm

from dfsb.cli import main
from dfsb.data import Trajectory, WindowSpec, save_trajectory
from dfsb.evaluation import one_step_scores, reference_prediction, scoring_first_step
from dfsb.metrics import coverage, nlpd
from dfsb.model import DynamicsModel
from test_cli import mass_spring

# The forward model of the toy mass: Delta q_{k+1} from q, q', the force and Coulomb friction (an
# order-r factor reads r-th differences, so the velocity is a term of its own).
FORWARD_PHYSICS = """
target = "q"
[[term]]
factors = [{var = "q", order = 1}]
[[term]]
factors = [{var = "q"}]
[[term]]
factors = [{var = "f"}]
[[term]]
factors = [{var = "q", order = 1, fn = "sign"}]
"""


def test_nlpd_is_the_mean_negative_gaussian_log_density():
    rng = np.random.default_rng(0)
    mean, std = rng.normal(size=50), rng.uniform(0.1, 3.0, 50)
    y = mean + std * rng.normal(size=50)
    assert nlpd(mean, std**2, y) == pytest.approx(-norm.logpdf(y, mean, std).mean(), rel=1e-12)


def test_coverage_counts_targets_within_two_predictive_std():
    assert coverage([0, 0, 0, 0], [1, 1, 4, 0.25], [1.9, -2.1, 3.9, 1.1]) == 0.5
    rng = np.random.default_rng(1)
    mean, std = rng.normal(size=40000), rng.uniform(0.5, 2.0, 40000)
    y = mean + std * rng.normal(size=40000)
    # a calibrated Gaussian: 0.9545 (binomial std 0.001)
    assert coverage(mean, std**2, y) == pytest.approx(norm.cdf(2) - norm.cdf(-2), abs=0.005)
    assert coverage(mean, (std / 2) ** 2, y) == pytest.approx(norm.cdf(1) - norm.cdf(-1), abs=0.005)


def quadratic(n=80, dt=0.01):
    """q = 3 t^2 + t: Delta q_{k+1} = 3 dt^2 (2k + 1) + dt, and the constant-velocity guess
    q_k - q_{k-1} = 3 dt^2 (2k - 1) + dt misses it by 6 dt^2 at every step."""
    t = np.arange(n) * dt
    return Trajectory(t=t, columns={"q": 3 * t**2 + t, "f": np.sin(t)}, source="quadratic")


def test_constant_velocity_reference_on_a_hand_made_trajectory():
    tr, dt = quadratic(), 0.01
    spec = WindowSpec(task="forward", target="q", positions=("q",), inputs=("f",), lags=3)
    model = DynamicsModel.create("np", spec, dt)
    steps = np.array([3, 10, 50])
    kind, guess = reference_prediction(model, tr, steps)
    assert kind == "constant_velocity"
    assert np.allclose(guess, 3 * dt**2 * (2 * steps - 1) + dt, rtol=1e-12)
    truth = 3 * dt**2 * (2 * steps + 1) + dt
    assert np.allclose(truth - guess, 6 * dt**2, rtol=1e-9)


def test_training_mean_reference_and_old_files_without_it(tmp_path):
    tr = mass_spring()
    spec = WindowSpec(task="inverse", target="f", positions=("q",), lags=4)
    model = DynamicsModel.create("np", spec, tr.dt)
    model.fit([tr], max_points=100, max_iter=5)
    w = model.windows([tr], max_points=100)
    assert model.training_target_mean() == pytest.approx(np.mean(w.y), rel=1e-12)
    kind, guess = reference_prediction(model, tr, np.arange(10, 20))
    assert kind == "training_mean" and np.all(guess == model.training_target_mean())
    # a file written before the mean was stored: the mean of the training windows it holds
    del model.config.extra["target_mean"]
    model.save(tmp_path / "old.pt")
    old = DynamicsModel.load(tmp_path / "old.pt")
    assert "target_mean" not in old.config.extra
    assert old.training_target_mean() == pytest.approx(np.mean(w.y), rel=1e-10)


def test_scores_use_the_predictive_variance_with_noise():
    tr = mass_spring(seed=2)
    spec = WindowSpec(task="forward", target="q", positions=("q",), inputs=("f",), lags=4)
    model = DynamicsModel.create("np", spec, tr.dt)
    model.fit([tr], max_points=150, max_iter=20)
    s = one_step_scores(model, tr)
    w = model.windows([tr], max_points=None)
    keep = w.origin[:, 1] >= scoring_first_step(model)
    mean, latent = model.predict(w.X[keep])
    sd = np.sqrt(latent.numpy() + model.gp.noise_var * float(model.gp.y_scale) ** 2)
    assert s["nlpd"] == pytest.approx(-norm.logpdf(w.y[keep], mean.numpy(), sd).mean(), rel=1e-10)
    assert s["n"] == keep.sum() < len(w.y)


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("kinds")
    train, test, phys = tmp / "train.csv", tmp / "test.csv", tmp / "model.toml"
    save_trajectory(mass_spring(seed=0), train)
    save_trajectory(mass_spring(seed=1), test)
    phys.write_text(FORWARD_PHYSICS)
    models = {}
    for kind in ("der", "np", "pi", "sp", "pi-der"):
        models[kind] = tmp / f"{kind}.pt"
        assert main(["fit", "--data", str(train), "--task", "forward", "--target", "q",
                     "--positions", "q", "--input", "f", "--model", kind, "--physics", str(phys),
                     "--lags", "5", "--max-points", "150", "--max-iter", "15", "--quiet",
                     "--out", str(models[kind])]) == 0
    return models, test, tmp


def test_every_kind_is_scored_on_the_same_windows(fitted, capsys):
    models, test, _ = fitted
    ns, refs = {}, {}
    for kind, path in models.items():
        capsys.readouterr()
        assert main(["evaluate", "--model", str(path), "--data", str(test), "--json"]) == 0
        res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        ns[kind], refs[kind] = res["n"], res["reference"]["nrmse"]
        assert 0.0 <= res["coverage_2sigma"] <= 1.0 and np.isfinite(res["nlpd"])
    # 600 samples, scored from step 14 (der's filters at pole 0.6) to 598
    assert set(ns.values()) == {600 - 1 - 14}, ns
    assert len(set(refs.values())) == 1


def test_a_model_worse_than_its_reference_warns_in_one_line(fitted, capsys):
    models, test, tmp = fitted
    assert main(["evaluate", "--model", str(models["pi"]), "--data", str(test), "--json"]) == 0
    assert "warning" not in capsys.readouterr().err
    # a smooth ramp far outside the training positions (q up to 30, trained within +-0.3): the
    # constant-velocity guess is nearly exact there, and np's RBF reverts to its prior mean
    ramp = tmp / "ramp.csv"
    save_trajectory(quadratic(300), ramp)
    assert main(["evaluate", "--model", str(models["np"]), "--data", str(ramp), "--json"]) == 0
    out = capsys.readouterr()
    res = json.loads(out.out)
    assert res["nrmse"] > res["reference"]["nrmse"]
    lines = out.err.strip().splitlines()
    assert all(line.startswith("dfsb: warning: ") for line in lines)
    # one line each: the windows leave the training range, and the model loses to the reference
    assert len(lines) == 2 and "training range" in lines[0] and "reference" in lines[1]
    assert res["outside_training"]["share"] == 1.0


def test_windows_leaving_the_training_range_are_counted_against_numpy(fitted, capsys):
    """The stored range is the training windows' [min, max] of q_k, (q_k - q_{k-1}) / dt,
    the second difference / dt^2 and the force; the test file's share outside it (with the 5 %
    margin) is counted here by hand on the same windows."""
    models, test, tmp = fitted
    model = DynamicsModel.load(models["pi"])
    train = mass_spring(seed=0)
    fitted_X = model.windows([train], max_points=150).X                       # --max-points 150
    dt = 0.01
    q0, q1, q2 = fitted_X[:, 0], fitted_X[:, 1], fitted_X[:, 2]
    ranges = model.config.extra["training_range"]
    assert ranges["q"]["position"] == pytest.approx([q0.min(), q0.max()], abs=1e-9)
    assert ranges["q"]["acceleration"] == pytest.approx(
        [((q0 - 2 * q1 + q2) / dt ** 2).min(), ((q0 - 2 * q1 + q2) / dt ** 2).max()], rel=1e-9)
    # a test run at 1.6x the force: some windows leave the range, counted by hand
    big = mass_spring(seed=1)
    big = Trajectory(t=big.t, columns={"q": 1.6 * big.column("q"), "f": 1.6 * big.column("f")},
                     source="big")
    X = model.windows([big], max_points=None).X
    by_hand = np.zeros(len(X), dtype=bool)
    for values, (lo, hi) in [(X[:, 0], ranges["q"]["position"]),
                             ((X[:, 0] - X[:, 1]) / dt, ranges["q"]["velocity"]),
                             ((X[:, 0] - 2 * X[:, 1] + X[:, 2]) / dt ** 2, ranges["q"]["acceleration"]),
                             (X[:, model.layout["f"].start], ranges["f"]["value"])]:
        pad = 0.05 * (hi - lo)
        by_hand |= (values < lo - pad) | (values > hi + pad)
    out = model.outside_training(X)
    assert out["share"] == pytest.approx(by_hand.mean(), abs=1e-12) and 0.1 < out["share"] < 1
    inside = model.outside_training(fitted_X)
    assert inside["share"] == 0.0 and set(inside["by"]) == {"q", "f"}
    # dfsb evaluate reports it and says it in one line; an older file (no range) reports null
    path = tmp / "big.csv"
    save_trajectory(big, path)
    assert main(["evaluate", "--model", str(models["pi"]), "--data", str(path), "--json"]) == 0
    out = capsys.readouterr()
    scored = model.windows([big], max_points=None).origin[:, 1] >= scoring_first_step(model)
    assert json.loads(out.out)["outside_training"]["share"] == pytest.approx(by_hand[scored].mean())
    assert "leave the training range (q " in out.err
    model.config.extra.pop("training_range")
    assert one_step_scores(model, big)["outside_training"] is None
