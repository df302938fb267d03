"""Noise that rises with speed (dfsb.calibration's high-speed term): the profile-likelihood bound
is the 1.92-nat bound of the Gaussian likelihood and covers a known slope as often as a 95 %
interval should; on windows whose noise rises with speed the term recovers the slope and covers
windows faster than the training ones that one homoscedastic noise under-covers; with
homoscedastic noise it stays near off; pi's and sp's default ("typical-ml"); "off" is the
predictive without it to the bit (nothing stored, an older file predicts as before); on through
fit, the file and the CLI."""

import json

import numpy as np
import pytest
import torch

from dfsb import calibration as cal
from dfsb.cli import HIGH_SPEED_CHOICES, main
from dfsb.data import Trajectory
from dfsb.gp import ExactGP
from dfsb.kernels import RBF, Block
from dfsb.model import DynamicsModel
from test_input_noise import cli_fit_info, fit_physics_toy   # the toy fitted by the CLI / briefly
from test_recalibration import toy   # a forced oscillator, position noise 1e-4 rad

DT = 0.01
S0 = 0.02          # the noise std at rest


def fast_noise_windows(n, seed, vmax, slope):
    """Windows [x_k, x_k-1, x_k-2] at x ~ U(-2, 2), speed v ~ U(-vmax, vmax); y = sin(x) +
    N(0, S0^2 (1 + slope v^2)): the noise variance rises with the speed."""
    rng = np.random.default_rng(seed)
    x, v = rng.uniform(-2, 2, n), rng.uniform(-vmax, vmax, n)
    X = np.stack([x, x - v * DT, x - 2 * v * DT], 1)
    return X, np.sin(x) + S0 * np.sqrt(1 + slope * v * v) * rng.normal(size=n), np.abs(v)


def test_the_bound_is_the_likelihoods_1_92_nat_bound_and_covers_a_known_slope():
    n, b_true, unit = 800, 0.5, 1.0
    covered, ml = 0, []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        phi = rng.uniform(0, 3, (n, 1)) ** 2
        base = np.full(n, 1.0)
        e = rng.normal(size=n) * np.sqrt(base + unit * b_true * phi[:, 0])
        fit = cal.fit_high_speed(e, base, unit, phi)
        # the bound: NLL(bound) - NLL(ml) = 1.92 (the numpy Gaussian log density, constants kept)
        def nll(b):
            w = base + unit * phi[:, 0] * b
            return -np.sum(-0.5 * np.log(2 * np.pi * w) - 0.5 * e * e / w)
        assert nll(fit["bound"][0]) - nll(fit["ml"][0]) == pytest.approx(1.9207294, abs=1e-6)
        assert fit["bound"][0] > fit["ml"][0]
        covered += b_true <= fit["bound"][0]
        ml.append(fit["ml"][0])
    assert covered >= 36                       # a one-sided 97.5 % bound: 39 expected of 40
    assert np.mean(ml) == pytest.approx(b_true, rel=0.1)
    # with no slope the maximum is ~0 and the bound small
    rng = np.random.default_rng(99)
    phi = rng.uniform(0, 3, (n, 2)) ** 2
    fit = cal.fit_high_speed(rng.normal(size=n), np.ones(n), 1.0, phi)
    assert np.all(fit["ml"] < 0.05) and np.all(fit["bound"] < 0.1), fit


@pytest.mark.parametrize("slope, rises", [(4.0, True), (0.0, False)])
def test_a_rising_noise_is_recovered_and_faster_windows_covered_homoscedastic_stays_off(slope, rises):
    X, y, _ = fast_noise_windows(1000, 0, 1.0, slope)
    gp = ExactGP(RBF(Block("x", {"x": slice(0, 3)})))
    gp.fit(X, y, max_iter=60)
    origin = np.stack([np.zeros(1000, int), np.arange(1000)], 1)
    base = cal.calibrate(gp, origin, span=1, columns=[0])
    found = cal.high_speed_calibration(gp, origin, 1, [0], [range(3)], ["x"], DT, base)
    entry = found["bound"]
    assert entry["r"][0] == pytest.approx(1 / np.sqrt(3), rel=0.1)   # RMS of U(-1, 1)
    # test windows up to 3x faster than any training one
    Xt, yt, vt = fast_noise_windows(3000, 1, 3.0, slope)
    with torch.no_grad():
        mean, latent = (a.numpy() for a in gp.predict(Xt))
    speed = cal.window_speeds(Xt, [range(3)], DT)
    today = base.variance(latent, gp.target_noise_var)
    high = base.with_high_speed(entry).variance(latent, gp.target_noise_var, speed=speed)
    assert np.all(high >= today)
    fast = vt > 1.5
    cover = {k: np.mean(np.abs(yt - mean)[fast] <= 2 * np.sqrt(v[fast])) for k, v in
             (("today", today), ("high", high))}
    if rises:
        # the term only adds to the calibrated variance (whose noise part is the training
        # average): at the fastest test windows it reaches the true noise variance to within 2x
        top = vt > 2.7
        truth = S0 ** 2 * (1 + slope * vt[top] ** 2)
        ratio = np.median(high[top] / truth)
        print(entry["ml"], entry["b"], ratio, cover)
        assert entry["ml"][0] > 0.1 and 0.5 < ratio < 2.0, (entry, ratio)
        assert cover["today"] < 0.6 and cover["high"] > 0.88, cover   # 0.48 -> 0.90
    else:
        assert entry["ml"][0] < 0.05 and entry["b"][0] < 0.15, entry
        slow = vt < 1.0   # at the training speeds the variance barely moves
        assert np.median(high[slow] / today[slow]) < 1.05
        assert cover["high"] < 0.995, cover


def test_beyond_is_zero_up_to_the_training_speeds_and_covers_faster_windows():
    """Form "beyond": phi = (max(0, v - m) / r)^2 (the closed form at hand-made speeds); on
    windows whose noise rises with speed, windows no faster than the training ones keep today's
    variance exactly and the 2x-3x faster ones are covered; form "typical" the same with the
    edge at the training windows' RMS speed r."""
    v = np.array([[0.0, 2.0], [1.0, 3.0], [3.0, 1.0]])
    r, m, b = np.array([2.0, 1.0]), np.array([1.5, 2.5]), np.array([0.5, 2.0])
    expect = 0.5 * (np.maximum(v[:, 0] - 1.5, 0) / 2) ** 2 + 2.0 * np.maximum(v[:, 1] - 2.5, 0) ** 2
    np.testing.assert_allclose(cal.high_speed_term(v, b, r, m), expect, rtol=1e-15)
    X, y, _ = fast_noise_windows(1000, 0, 1.0, 4.0)
    gp = ExactGP(RBF(Block("x", {"x": slice(0, 3)})))
    gp.fit(X, y, max_iter=60)
    origin = np.stack([np.zeros(1000, int), np.arange(1000)], 1)
    base = cal.calibrate(gp, origin, span=1, columns=[0])
    found = cal.high_speed_calibration(gp, origin, 1, [0], [range(3)], ["x"], DT, base,
                                       variants=("beyond-ml", "beyond-bound", "typical-ml"))
    Xt, yt, vt = fast_noise_windows(3000, 1, 3.0, 4.0)
    with torch.no_grad():
        mean, latent = (a.numpy() for a in gp.predict(Xt))
    speed = cal.window_speeds(Xt, [range(3)], DT)
    today = base.variance(latent, gp.target_noise_var)
    for variant, entry in found.items():
        assert entry["form"] == cal.high_speed_form(variant) and entry["b"][0] > 0.1, entry
        high = base.with_high_speed(entry).variance(latent, gp.target_noise_var, speed=speed)
        edge = entry["train_speed_max"][0] if entry["form"] == "beyond" else entry["r"][0]
        slow = speed[:, 0] <= edge
        assert slow.mean() > 0.1
        np.testing.assert_array_equal(high[slow], today[slow])      # at the data's speeds: today's
        fast = vt > 1.5
        cover = np.mean(np.abs(yt - mean)[fast] <= 2 * np.sqrt(high[fast]))
        assert np.mean(np.abs(yt - mean)[fast] <= 2 * np.sqrt(today[fast])) < 0.6 < 0.85 < cover, cover


@pytest.fixture(scope="module")
def pi_model():
    return fit_physics_toy("pi", high_speed="off")


def test_typical_ml_by_default_for_pi_and_sp():
    """model.HIGH_SPEED: "typical-ml" for pi and sp (session 19's pooled rules), off for every
    other kind; a default fit carries it, "off" drops it."""
    from dfsb import model as model_module
    assert model_module.HIGH_SPEED == {"pi": "typical-ml", "sp": "typical-ml"}
    for kind in ("pi", "sp"):
        hs = fit_physics_toy(kind).calibration.high_speed
        assert hs["variant"] == "typical-ml" and hs["form"] == "typical"
    assert fit_physics_toy("sp", high_speed="off").calibration.high_speed is None


def test_beyond_ml_only_above_the_training_speeds(pi_model):
    """A pi fit with "beyond-ml" is the off fit with
    the term on top: the same calibration below it, the variance equal at every window no faster
    than the training ones and the off fit's plus unit * the closed-form term elsewhere."""
    model = fit_physics_toy("pi", high_speed="beyond-ml")
    hs = model.calibration.high_speed
    assert hs["variant"] == "beyond-ml" and hs["form"] == "beyond"
    below, off = model.calibration, pi_model.calibration     # the same measurement below it
    assert (below.scale, below.input_noise, below.by_fold) == (off.scale, off.input_noise, off.by_fold)
    slow_run = toy(seed=3)     # the same system driven 3x harder: 3x the speeds (it is linear)
    fast_run = Trajectory(t=slow_run.t, columns={k: 3.0 * slow_run.column(k) for k in ("q", "f")},
                          source="fast")
    X = model.windows([slow_run, fast_run], max_points=None).X
    _, var = model.predictive(X)
    _, var_off = pi_model.predictive(X)
    speed = model.window_speeds(X)
    term = np.maximum(speed - np.asarray(hs["train_speed_max"]), 0) ** 2 / np.asarray(hs["r"]) ** 2
    np.testing.assert_allclose(var, var_off + hs["unit"] * term @ np.asarray(hs["b"]), rtol=1e-12)
    slow = np.all(speed <= np.asarray(hs["train_speed_max"]), axis=1)
    assert slow.any() and (~slow).any()
    np.testing.assert_array_equal(var[slow], var_off[slow])


def test_off_is_todays_predictive_to_the_bit_and_an_old_file_predicts_as_before(pi_model, tmp_path):
    model = pi_model
    c = model.calibration
    assert c.high_speed is None and "high_speed" not in model.config.extra["calibration"]
    X = model.windows([toy(seed=3)], max_points=None).X
    mean, var = model.predictive(X)
    inp = c.input_noise
    m2, latent = model.predict(X, floored=True)
    before = (latent.numpy() + float(inp["beta"]) * model.gp.target_noise_var
              + model.input_term(X) @ np.asarray(inp["var"])) * float(inp["scale"]) ** 2
    np.testing.assert_array_equal(var, before)            # session 16's variance
    model.save(tmp_path / "old.pt")
    payload = torch.load(tmp_path / "old.pt", weights_only=True)
    assert "high_speed" not in json.loads(payload["description"])["extra"]["calibration"]
    back = DynamicsModel.load(tmp_path / "old.pt")
    assert back.calibration == c
    np.testing.assert_array_equal(back.predictive(X)[1], var)
    # on, then off again: today's to the bit; on: today's plus the term, the mean unchanged
    origin = model.windows([toy(seed=0), toy(seed=1)], max_points=150).origin
    entry = model.measure_high_speed(origin, c)["bound"]
    on = c.with_high_speed(entry)
    np.testing.assert_array_equal(model.predictive(X, calibration=on.with_high_speed(None))[1], var)
    zero = c.with_high_speed({**entry, "b": [0.0] * len(entry["b"])})   # b = 0: today's to the bit
    np.testing.assert_array_equal(model.predictive(X, calibration=zero)[1], var)
    m_on, v_on = model.predictive(X, calibration=on)
    np.testing.assert_array_equal(m_on, mean)
    expect = var + entry["unit"] * cal.high_speed_term(model.window_speeds(X), entry["b"], entry["r"])
    np.testing.assert_allclose(v_on, expect, rtol=1e-12)
    assert entry["unit"] == pytest.approx(float(inp["scale"]) ** 2 * float(inp["beta"])
                                          * model.gp.target_noise_var, rel=1e-12)


def test_on_through_fit_the_file_and_the_cli(tmp_path, capsys):
    assert HIGH_SPEED_CHOICES == (*cal.HIGH_SPEED_VARIANTS, "off")
    model = fit_physics_toy("sp", high_speed="ml")          # on top of sp's low-speed factor
    hs = model.calibration.high_speed
    assert hs["variant"] == "ml" and hs["positions"] == ["q"] and len(hs["b"]) == 1
    assert model.calibration.low_speed is not None
    # the unit: the calibrated noise part, c_ls^2 beta noise (the low-speed scale is the final one)
    ls, inp = model.calibration.low_speed, model.calibration.input_noise
    assert hs["unit"] == pytest.approx(float(ls["scale"]) ** 2 * float(inp["beta"])
                                       * model.gp.target_noise_var, rel=1e-12)
    X = model.windows([toy(seed=3)], max_points=None).X
    _, var = model.predictive(X)
    model.save(tmp_path / "m.pt")
    back = DynamicsModel.load(tmp_path / "m.pt")
    assert back.calibration.high_speed == hs
    np.testing.assert_array_equal(back.predictive(X)[1], var)
    with pytest.raises(Exception, match="high_speed must be one of"):
        model.calibrate(model.windows([toy(seed=0), toy(seed=1)], max_points=150).origin,
                        high_speed="wrong")
    path, data, info = cli_fit_info(tmp_path, capsys, toy(seed=0), "--high-speed-noise", "bound")
    assert "high-speed noise (bound)" in info
    assert main(["evaluate", "--model", str(path), "--data", str(data), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["high_speed"] == "bound"
    (tmp_path / "beyond").mkdir()
    _, _, info = cli_fit_info(tmp_path / "beyond", capsys, toy(seed=0), "--high-speed-noise", "beyond-ml")
    assert "high-speed noise (beyond-ml)" in info and "max(0, v - m) / r" in info
    (tmp_path / "typical").mkdir()
    _, _, info = cli_fit_info(tmp_path / "typical", capsys, toy(seed=0), "--high-speed-noise", "typical-ml")
    assert "high-speed noise (typical-ml)" in info and "max(0, v - r) / r" in info
