"""Noise that rises as a joint stops (dfsb.calibration's low-speed factor): on windows whose noise
std is known to rise as a speed goes to 0 the fit recovers the shape and covers the slow windows
that one homoscedastic noise under-covers; off by default (today's predictive to the bit, nothing
stored, an older file predicts as before); on through fit, the file and the CLI; on by default
for sp ("heldout-keep")."""

import json

import numpy as np
import pytest
import torch

from dfsb import calibration as cal
from dfsb.cli import LOW_SPEED_CHOICES, main
from dfsb.data import WindowSpec
from dfsb.gp import ExactGP
from dfsb.kernels import RBF, Block
from dfsb.model import DynamicsModel
from dfsb.physics import PhysicalModel
from test_cli import PHYSICS   # a mass-spring physics file
from test_input_noise import cli_fit_info, fit_physics_toy   # the toy fitted by the CLI / briefly
from test_recalibration import toy   # a forced oscillator, position noise 1e-4 rad

DT = 0.01
S0, A, S = 0.02, 8.0, 0.3     # noise std far from rest; its variance x (1 + A) at rest; width (1/s)


def slow_noise_windows(n, seed):
    """Windows [x_k, x_k-1, x_k-2] of a position moving at speed v ~ U(-2, 2) at x ~ U(-2, 2);
    y = sin(x) + N(0, S0^2 (1 + A exp(-(v / S)^2))): the noise variance 9x at rest."""
    rng = np.random.default_rng(seed)
    x, v = rng.uniform(-2, 2, n), rng.uniform(-2, 2, n)
    X = np.stack([x, x - v * DT, x - 2 * v * DT], 1)
    sd = S0 * np.sqrt(1 + A * np.exp(-(v / S) ** 2))
    return X, np.sin(x) + sd * rng.normal(size=n), np.abs(v)


@pytest.fixture(scope="module")
def slow_gp():
    X, y, _ = slow_noise_windows(1000, 0)
    gp = ExactGP(RBF(Block("x", {"x": slice(0, 3)})))
    gp.fit(X, y, max_iter=60)
    return gp


def test_window_speeds_are_the_newest_samples_difference_over_two_steps():
    X, _, v = slow_noise_windows(50, 1)
    np.testing.assert_allclose(cal.window_speeds(X, [range(3)], DT)[:, 0], v, rtol=1e-9)
    assert cal.low_speed_factor(np.zeros((1, 2)), [2.0, 3.0], [1.0, 1.0])[0] == 6.0


@pytest.mark.parametrize("variant", ["heldout-mean", "train-mean"])
def test_a_known_low_speed_noise_is_recovered_and_the_slow_windows_covered(slow_gp, variant):
    gp = slow_gp
    origin = np.stack([np.arange(1000) // 500, np.arange(1000) % 500], 1)   # two "recordings"
    base = cal.calibrate(gp, origin, span=1, columns=[0])
    found = cal.low_speed_calibration(gp, origin, 1, [0], [range(3)], ["x"], DT, base)
    entry = found[variant]
    assert 0.65 * A < entry["a"][0] < 1.5 * A, entry      # measured 10.3 / 10.0
    assert 0.75 * S < entry["s"][0] < 1.3 * S, entry      # 0.286 / 0.287
    Xf, yf, vf = slow_noise_windows(20000, 7)
    mean, latent = (a.numpy() for a in gp.predict(torch.as_tensor(Xf)))
    speed = cal.window_speeds(Xf, [range(3)], DT)
    slow = vf < 0.5 * S
    cov, nlpd = {}, {}
    for name, c in (("today", base), ("low", base.with_low_speed(entry))):
        v = c.variance(latent, gp.target_noise_var, None, speed)
        inside = np.abs(yf - mean) <= 2 * np.sqrt(v)
        cov[name] = (inside[slow].mean(), inside[~slow].mean())
        nlpd[name] = 0.5 * np.mean(np.log(2 * np.pi * v) + (yf - mean) ** 2 / v)
    assert cov["today"][0] < 0.9                 # one noise: the wrong shape at rest
    assert 0.93 < cov["low"][0] < 0.99 and 0.93 < cov["low"][1] < 0.99
    assert nlpd["low"] < nlpd["today"] - 0.05


def test_fit_low_speed_recovers_a_known_shape_from_residuals():
    rng = np.random.default_rng(3)
    n = 20000
    speed = rng.uniform(0, 2, size=(n, 2))
    a, s = np.array([5.0, 0.0]), np.array([0.2, 0.5])
    e = rng.normal(size=n) * np.sqrt(0.1 + 1.0 * cal.low_speed_factor(speed, a, s))
    grid = cal.speed_grid(speed)
    ahat, shat = cal.fit_low_speed(e, np.full(n, 0.1), 1.0, speed, grid)
    assert ahat[0] == pytest.approx(5.0, rel=0.2) and ahat[1] < 0.2
    assert shat[0] == pytest.approx(0.2, rel=0.25)


@pytest.fixture(scope="module")
def pi_model():
    physics = PhysicalModel.from_toml(PHYSICS.replace('target = "q"', 'target = "f"'))
    spec = WindowSpec(task="inverse", target="f", positions=("q",), lags=4)
    model = DynamicsModel.create("pi", spec, 0.01, physics=physics)
    model.fit([toy(seed=0), toy(seed=1)], max_points=200, max_iter=15)
    return model


def test_off_by_default_is_todays_predictive_to_the_bit_and_an_old_file_predicts_as_before(pi_model, tmp_path):
    model = pi_model                          # pi: no low-speed factor by default
    c = model.calibration
    assert c.low_speed is None and "low_speed" not in model.config.extra["calibration"]
    inp = c.input_noise                       # pi: the input-noise term on (session 12)
    X = model.windows([toy(seed=3)], max_points=None).X
    mean, var = model.predictive(X)
    m2, latent = model.predict(X, floored=True)   # the variance floor's latent where on (pi: sandwich)
    noise = model.gp.target_noise_var
    before = (latent.numpy() + float(inp["beta"]) * noise + model.input_term(X) @ np.asarray(inp["var"])
              ) * float(inp["scale"]) ** 2      # Calibration.variance as session 12 wrote it
    np.testing.assert_array_equal(var, before)
    np.testing.assert_array_equal(mean, m2.numpy())
    model.save(tmp_path / "old.pt")           # what a dfsb without the factor writes: no key
    payload = torch.load(tmp_path / "old.pt", weights_only=True)
    assert "low_speed" not in json.loads(payload["description"])["extra"]["calibration"]
    back = DynamicsModel.load(tmp_path / "old.pt")
    assert back.calibration == c
    np.testing.assert_array_equal(back.predictive(X)[1], var)
    # the factor off again on a calibration that had it: today's variance to the bit
    origin = model.windows([toy(seed=0), toy(seed=1)], max_points=200).origin
    entry = model.measure_low_speed(origin, c)["heldout-add"]
    on = c.with_low_speed(entry)
    np.testing.assert_array_equal(model.predictive(X, calibration=on.with_low_speed(None))[1], var)
    v_on = model.predictive(X, calibration=on)[1]
    speed = model.window_speeds(X)
    f = cal.low_speed_factor(speed, entry["a"], entry["s"])
    expect = (latent.numpy() + model.input_term(X) @ np.asarray(inp["var"])
              + float(inp["beta"]) * noise * f) * entry["scale"] ** 2
    np.testing.assert_allclose(v_on, expect, rtol=1e-12)
    keep = model.measure_low_speed(origin, c)["train-keep"]     # only widens: never below today
    assert keep["scale"] >= inp["scale"]
    assert np.all(model.predictive(X, calibration=c.with_low_speed(keep))[1] >= var * (1 - 1e-12))


def test_on_through_fit_the_file_and_the_cli(tmp_path, capsys):
    assert LOW_SPEED_CHOICES == (*cal.LOW_SPEED_VARIANTS, "off")
    spec = WindowSpec(task="inverse", target="f", positions=("q",), lags=4)
    trajs = [toy(seed=0), toy(seed=1)]
    model = DynamicsModel.create("np", spec, 0.01)
    model.fit(trajs, max_points=200, max_iter=20, low_speed="train-mean")
    ls = model.calibration.low_speed
    assert ls["variant"] == "train-mean" and ls["positions"] == ["q"] and ls["norm"] >= 1.0
    X = model.windows([toy(seed=3)], max_points=None).X
    _, var = model.predictive(X)
    model.save(tmp_path / "m.pt")
    back = DynamicsModel.load(tmp_path / "m.pt")
    assert back.calibration.low_speed == ls
    np.testing.assert_array_equal(back.predictive(X)[1], var)
    with pytest.raises(Exception, match="low_speed must be one of"):
        model.calibrate(model.windows(trajs, max_points=200).origin, low_speed="wrong")
    path, data, info = cli_fit_info(tmp_path, capsys, trajs[0], "--low-speed-noise", "heldout-add")
    assert "low-speed noise (heldout-add)" in info
    assert main(["evaluate", "--model", str(path), "--data", str(data), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["low_speed"] == "heldout-add"


def test_the_default_is_heldout_keep_for_sp_only_and_off_on_request():
    from dfsb import model as model_module
    assert model_module.LOW_SPEED == {"sp": "heldout-keep"}
    for option, variant in ((None, "heldout-keep"), ("off", None)):
        model = fit_physics_toy("sp", low_speed=option)
        ls = model.calibration.low_speed
        assert (ls["variant"] if ls else None) == variant
        if ls:   # "keep": the std scale at least the input-noise calibration's c_in
            assert ls["scale"] >= model.calibration.input_noise["scale"]
