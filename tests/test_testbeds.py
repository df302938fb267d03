"""The off-training-region test beds: their data leave the training region (measured), and the
scoring puts every kind on the same windows with the right reference, NLPD and coverage."""

import math

import numpy as np
import pytest

from dfsb import calibration as cal
from dfsb.data import Trajectory, WindowSpec
from dfsb.plant.arm3 import JOINTS, TORQUES, arm3_physics_text, run_arm3
from dfsb.physics import PhysicalModel
from dfsb.testbeds import (Bed, arm3_bed, emps_bed, emps_data_dir, furuta_bed, noise_floor,
                           outside_share, reliability, score_bed)


@pytest.fixture(scope="module")
def whirl_bed():
    return furuta_bed(seed=0, quick=True)


@pytest.fixture(scope="module")
def arm_bed():
    return arm3_bed(seed=0, quick=True, target="tau3")


def test_arm3_bed_test_run_leaves_the_training_postures(arm_bed):
    bed = arm_bed
    assert len(bed.train) == 2 and bed.spec.task == "inverse" and bed.spec.positions == JOINTS
    assert [len(t) for t in bed.train] == [7500, 7500] and len(bed.test) == 5000
    for tr in bed.train:
        assert tr.meta["excitation"] == "sin" and list(tr.columns) == [*JOINTS, *TORQUES]
    assert bed.test.meta["excitation"] == "reach"
    out = bed.info["outside"]
    # measured for seed 0: q1 24 %, q2 64 %, q3 27 % of the test samples outside the training range
    assert out["q2"] > 0.4 and out["q3"] > 0.15 and out["q1"] > 0.1
    # the two training runs are different realisations in the same range of postures
    a, b = bed.train
    assert not np.allclose(a.column("q2")[:500], b.column("q2")[:500])
    assert outside_share([a], b, ("q2",))["q2"] < 0.05


def test_outside_share_counts_samples_beyond_the_training_range():
    t = np.arange(5.0)
    train = Trajectory(t=t, columns={"q": np.array([0.0, 1.0, 2.0, 1.0, 0.5])})
    test = Trajectory(t=t, columns={"q": np.array([-1.0, 0.0, 2.0, 2.5, 3.0])})
    assert outside_share([train], test, ("q",)) == {"q": pytest.approx(0.6)}


def test_furuta_bed_swings_where_the_training_data_never_went(whirl_bed):
    bed = whirl_bed
    assert bed.spec.task == "forward" and bed.periodic == ("theta",)
    assert len(bed.train[0]) == 4200 and len(bed.test) == 2800
    info = bed.info
    assert info["above_horizontal"]["train"] < 0.02 and info["above_horizontal"]["test"] > 0.1
    assert info["passes_over_top"]["test"] >= 2


def test_emps_bed_reads_the_benchmark():
    try:
        emps_data_dir()
    except Exception:
        pytest.skip("EMPS data not present")
    bed = emps_bed()
    assert bed.spec.target == "vir" and len(bed.test) == 24841


def test_reliability_bins_follow_the_ideal_line_for_an_honest_model():
    rng = np.random.default_rng(1)
    std = rng.uniform(0.1, 10.0, 30000)
    rel = reliability(std, np.abs(rng.normal(size=std.size) * std), bins=10)
    assert rel["count"].sum() == std.size
    np.testing.assert_allclose(rel["rms_error"], rel["std"], rtol=0.1)


def test_score_bed_scores_every_kind_on_the_same_windows():
    train = [run_arm3("sin", 3.0, s)[0] for s in (1, 2)]
    test = run_arm3("reach", 2.0, 3)[0]
    spec = WindowSpec(task="inverse", target="tau3", positions=JOINTS, lags=6)
    bed = Bed("tiny", spec, train, test, PhysicalModel.from_toml(arm3_physics_text("tau3")))
    scores = score_bed(bed, ("np", "der", "pi-der"), max_points=150, max_iter=15)
    s = scores.summary
    # der reads longer histories than np: still one n for all, the steps every kind can predict
    from dfsb.physics import lags_needed
    assert lags_needed("der", 6) > 6
    assert s["n"] == (len(test) - 2) - (lags_needed("der", 6) - 1) + 1   # inverse: k = M-1 .. T-2
    for kind in ("np", "der", "pi-der"):
        row = s["kinds"][kind]
        assert set(row) >= {"nrmse", "rmse", "nlpd", "coverage_2sigma", "fit_s"}
        assert scores.predictions[kind]["y"].shape == (s["n"],)
        assert 0.0 <= row["coverage_2sigma"] <= 1.0 and math.isfinite(row["nlpd"])
    np.testing.assert_array_equal(scores.predictions["np"]["y"], scores.predictions["der"]["y"])
    # the predictions kept for the plot are those dfsb evaluate scored (same windows, same std)
    from dfsb.metrics import coverage, nrmse
    for kind, p in scores.predictions.items():
        assert nrmse(p["mean"], p["y"]) == pytest.approx(s["kinds"][kind]["nrmse"], rel=1e-12)
        assert coverage(p["mean"], p["std"] ** 2, p["y"]) == s["kinds"][kind]["coverage_2sigma"]
        # each calibration method from the same fit: c = 1 std times c(x) at the window's r
        row = s["kinds"][kind]
        assert set(row["by_method"]) == set(cal.METHODS) and row["calibration_method"] == cal.DEFAULT_METHOD
        calib = cal.Calibration.from_json(row["calibration"])
        for m in cal.METHODS:
            c = calib.with_method(m).scales(p["ratio"])
            np.testing.assert_allclose(p[f"std_{m}"], c * p["std_uncalibrated"], rtol=1e-12)
            assert row["by_method"][m]["coverage_2sigma"] == coverage(p["mean"], p[f"std_{m}"] ** 2, p["y"])
            assert row["by_method"][m]["c_median"] >= calib.scale
        # these kinds have no input-noise term by default: the default std is the method's
        # (sqrt(c^2 (latent + noise)) against c sqrt(latent + noise): equal to rounding)
        assert row["input_noise"] == "none"
        np.testing.assert_allclose(p["std"], p[f"std_{cal.DEFAULT_METHOD}"], rtol=1e-14)
        for source, entry in row["by_input"].items():   # each input-noise source, the same fit
            assert entry["coverage_2sigma"] == coverage(p["mean"], p[f"std_input_{source}"] ** 2, p["y"])
        assert row["low_speed"] == "none" and set(row["by_low_speed"]) == set(cal.LOW_SPEED_VARIANTS)
        for variant, entry in row["by_low_speed"].items():   # each low-speed variant, the same fit
            assert entry["coverage_2sigma"] == coverage(p["mean"], p[f"std_low_{variant}"] ** 2, p["y"])
            if variant.endswith("keep"):                     # only widens
                assert np.all(p[f"std_low_{variant}"] >= p["std"] * (1 - 1e-12))
        assert row["by_method"]["latent"]["coverage_2sigma"] >= row["by_method"]["scale"]["coverage_2sigma"]
        assert row["high_speed"] == "none" and set(row["by_high_speed"]) == set(cal.HIGH_SPEED_VARIANTS)
        for variant, entry in row["by_high_speed"].items():  # each high-speed variant: only widens
            assert entry["coverage_2sigma"] == coverage(p["mean"], p[f"std_high_{variant}"] ** 2, p["y"])
            assert np.all(p[f"std_high_{variant}"] >= p["std"] * (1 - 1e-12))
    # the reference of an inverse model: a constant, the training targets' mean
    y = scores.predictions["np"]["y"]
    mean = np.mean(np.concatenate([t.column("tau3") for t in train]))
    assert s["reference"]["kind"] == "training_mean"
    assert s["reference"]["nrmse"] >= 1.0
    assert s["reference"]["nrmse"] == pytest.approx(np.sqrt(np.mean((y - mean) ** 2)) / y.std(), rel=0.02)
    assert s["noise_floor"] is None          # a bed built without the test run's truth


def test_noise_floor_is_the_logged_targets_measurement_noise(arm_bed, whirl_bed):
    from dfsb.plant.arm3 import Arm3Params
    from dfsb.plant.params import FurutaParams
    k = np.arange(20, len(arm_bed.test) - 1)
    # inverse: the logged torque is the applied one plus N(0, torque_noise_std^2)
    sd = Arm3Params().torque_noise_std[TORQUES.index("tau3")]
    tau = arm_bed.test.column("tau3")[k]
    assert noise_floor(arm_bed, k) == pytest.approx(sd / tau.std(), rel=0.1)
    # forward: the encoder's quantisation (uniform, q^2 / 12) and its noise on theta_{k+1}
    p = FurutaParams()
    q = 2 * np.pi / p.counts_per_rev
    th = whirl_bed.test.column("theta")
    k = np.arange(20, len(th) - 2)
    expected = np.sqrt(q ** 2 / 12 + p.noise_std ** 2) / np.std(th[k + 1] - th[k])
    assert noise_floor(whirl_bed, k) == pytest.approx(expected, rel=0.1)
    # an oracle that knows the logged target exactly has no floor; real data have none
    exact = Bed("exact", arm_bed.spec, arm_bed.train, arm_bed.test, arm_bed.physics,
                test_truth={"tau3": arm_bed.test.column("tau3")})
    assert noise_floor(exact, k) == 0.0
    assert noise_floor(Bed("real", arm_bed.spec, arm_bed.train, arm_bed.test, arm_bed.physics), k) is None


def test_goals_compare_each_kind_with_the_reference_and_physics_with_the_best_gp():
    from dfsb.testbeds import goals
    rows = {"der": {"nrmse": 0.4}, "np": {"nrmse": 0.2}, "pi": {"nrmse": 0.05}, "sp": {"error": "x"}}
    g = goals(rows, 0.5)
    assert g["vs_reference"] == {"der": pytest.approx(0.8), "np": pytest.approx(0.4),
                                 "pi": pytest.approx(0.1)}
    assert g["physics_vs_nonparametric"]["pi"] == pytest.approx(0.25)
    assert g["physics_vs_nonparametric"]["sp"] is None


def test_example_script_writes_table_json_and_reliability_plot(tmp_path):
    import importlib.util
    import json
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "examples" / "testbeds.py"
    spec = importlib.util.spec_from_file_location("testbeds_example", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--out", str(tmp_path), "--quick", "--beds", "arm3-tau3", "--kinds", "np,pi-der",
                     "--max-points", "60", "--max-iter", "5"]) == 0
    saved = json.loads((tmp_path / "testbeds.json").read_text())
    assert saved["beds"][0]["bed"] == "arm3-tau3" and set(saved["beds"][0]["kinds"]) == {"np", "pi-der"}
    assert "| arm3-tau3 |" in (tmp_path / "testbeds.md").read_text()
    assert (tmp_path / "reliability_arm3-tau3.png").stat().st_size > 5000
    pred = np.load(tmp_path / "predictions_arm3-tau3.npz")
    assert pred["np__y"].shape == pred["pi-der__std"].shape == (saved["beds"][0]["n"],)
    assert mod.main(["--out", str(tmp_path), "--render"]) == 0


@pytest.fixture(scope="module")
def shoulder_pi(arm_bed):
    """arm3 shoulder, quick bed, pi: its scores under one hyperprior setting (``"ml"``: ML-II,
    ``"map"``: the log-normal hyperprior of width 2, ``"floor"``: the one-sided scale floor of
    margin 2), each fitted once for the module."""
    from dfsb.gp import ExactGP
    spec = WindowSpec(task="inverse", target="tau2", positions=JOINTS, lags=10)
    # the quick bed's runs do not depend on the target: arm3_bed(0, True, "tau2") on the same data
    bed = Bed("arm3-tau2", spec, arm_bed.train, arm_bed.test,
              PhysicalModel.from_toml(arm3_physics_text("tau2")))
    settings = {"ml": (None, None), "map": (2.0, None), "floor": (None, 2.0)}
    rows = {}

    def score(name):
        if name not in rows:
            old = ExactGP.hyperprior_width, ExactGP.hyperprior_floor
            ExactGP.hyperprior_width, ExactGP.hyperprior_floor = settings[name]
            try:
                rows[name] = score_bed(bed, ("pi",), max_points=500, max_iter=80,
                                       low_speed=False).summary["kinds"]["pi"]
            finally:
                ExactGP.hyperprior_width, ExactGP.hyperprior_floor = old
        return rows[name]
    return score


def test_shoulder_torque_off_the_training_postures_is_undercovered_by_ml_ii(shoulder_pi):
    """arm3 shoulder, quick bed, pi: ML-II with the variance floor off leaves 17 % of the test
    torques outside 2 sigma (a slow, systematic extrapolation error: the weights of pruned terms
    are 'known' to be zero); the default floor (profile + the weights' sandwich) covers it on the
    same fit (measured 0.931, docs/testbeds.md "The weights' sandwich (session 16, covgap)"; the
    profile floor alone 0.921), the mean unchanged."""
    ml = shoulder_pi("ml")
    # the fit's own calibration with the variance floor off (by_variance_floor "off": the
    # default, model.VARIANCE_FLOOR, is the profile floor with the weights' sandwich for pi)
    off = ml["by_variance_floor"]["off"]
    assert off["coverage_2sigma"] < 0.88 and off["z_rms"] > 1.3
    assert 0.90 <= ml["coverage_2sigma"] <= 0.98


@pytest.mark.parametrize("name", ["map", "floor"])
def test_shoulder_torque_off_the_training_postures_is_covered_with_the_hyperprior(shoulder_pi, name):
    """The same bed: MAP-II with the log-normal hyperprior ("map") covers 0.90-0.98 of the test
    torques with the variance floor off, and is more accurate than ML-II; so does the one-sided
    floor on the physics scales alone ("floor", gp.scale_floor, margin 2; measured 0.953)."""
    off = shoulder_pi(name)["by_variance_floor"]["off"]
    assert 0.90 <= off["coverage_2sigma"] <= 0.98 and off["z_rms"] < 1.15
    assert shoulder_pi(name)["nrmse"] < shoulder_pi("ml")["nrmse"]
