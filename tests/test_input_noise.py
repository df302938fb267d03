"""Noise on the inputs (dfsb.calibration's input-noise term, NIGP: McHutchon & Rasmussen 2011):
the mean's input gradient against finite differences; on data with Gaussian input noise of known
variance the held-out fit recovers it and the term covers the steep windows that a homoscedastic
noise under-covers; the position noise read from windows of a noisy or quantised signal; off
(np's default: today's predictive exactly, nothing stored), on through fit / the file / the CLI,
on by default for pi and sp."""

import json
import math

import numpy as np
import pytest
import torch

from dfsb import calibration as cal
from dfsb.cli import main
from dfsb.data import WindowSpec, save_trajectory
from dfsb.gp import ExactGP
from dfsb.kernels import RBF, Block
from dfsb.model import DynamicsModel
from dfsb.physics import PhysicalModel
from test_cli import PHYSICS   # a mass-spring physics file
from test_recalibration import toy   # a forced oscillator, position noise 1e-4 rad

SX, SY = 0.1, 0.03      # input noise std, output noise std


def noisy_input_sine(n, seed):
    """y = sin(3 x_true) + N(0, SY^2), observed at x = x_true + N(0, SX^2), x_true ~ U(-2, 2)."""
    rng = np.random.default_rng(seed)
    xt = rng.uniform(-2, 2, size=(n, 1))
    return xt + SX * rng.normal(size=(n, 1)), np.sin(3 * xt[:, 0]) + SY * rng.normal(size=n)


@pytest.fixture(scope="module")
def sine_gp():
    X, y = noisy_input_sine(1000, 0)
    gp = ExactGP(RBF(Block("x", {"x": slice(0, 1)})))
    gp.fit(X, y, max_iter=60)
    return gp


@pytest.fixture(scope="module")
def toy_model():
    spec = WindowSpec(task="inverse", target="f", positions=("q",), lags=4)
    model = DynamicsModel.create("np", spec, 0.01)
    model.fit([toy(seed=0), toy(seed=1)], max_points=200, max_iter=20)
    return model


@pytest.mark.parametrize("kind, sparse", [("np", 0), ("sp", 0), ("sp", 16)])
def test_the_input_term_is_the_squared_gradient_of_the_mean_by_finite_differences(toy_model, kind, sparse):
    if kind == "np":
        model = toy_model
    else:   # a physics model (exact two-stage SP, sparse SP) of the same toy, calibrated with the term
        physics = PhysicalModel.from_toml(PHYSICS.replace('target = "q"', 'target = "f"'))
        spec = WindowSpec(task="inverse", target="f", positions=("q",), lags=4)
        model = DynamicsModel.create(kind, spec, 0.01, physics=physics, sparse=sparse)
        model.fit([toy(seed=0), toy(seed=1)], max_points=200, max_iter=15, input_noise="heldout")
        assert model.calibration.input_noise["source"] == "heldout"
    X = model.windows([toy(seed=3)], max_points=40).X
    term = model.input_term(X)
    assert term.shape == (40, 1)
    h = 1e-6
    g = np.zeros_like(X)
    for j in range(X.shape[1]):
        e = np.zeros(X.shape[1])
        e[j] = h
        g[:, j] = (model.predict(X + e, with_var=False)[0].numpy()
                   - model.predict(X - e, with_var=False)[0].numpy()) / (2 * h)
    np.testing.assert_allclose(term[:, 0], (g * g).sum(1), rtol=1e-5, atol=1e-6 * term.max())


def test_known_input_noise_is_recovered_and_the_steep_windows_covered(sine_gp):
    gp = sine_gp
    origin = np.stack([np.zeros(1000, dtype=np.int64), np.arange(1000)], 1)
    base = cal.calibrate(gp, origin, span=1, columns=[0])
    found = cal.input_noise_calibration(gp, origin, 1, [0], [range(1)], ["x"])
    s = found["heldout"]["var"][0]
    assert 0.6 * SX ** 2 < s < 1.5 * SX ** 2, found["heldout"]
    # the output noise: what is left of the homoscedastic fit's (SY^2 + the slope's average)
    assert found["heldout"]["beta"] * gp.target_noise_var < 0.3 * gp.target_noise_var
    Xf, yf = noisy_input_sine(20000, 7)
    mean, latent = (a.numpy() for a in gp.predict(torch.as_tensor(Xf)))
    term = cal.input_term(gp, torch.as_tensor(Xf), [range(1)])
    steep = term[:, 0] > np.quantile(term[:, 0], 0.7)
    cov, nlpd = {}, {}
    for name, c in (("today", base), ("input", base.with_input_noise(found["heldout"]))):
        v = c.variance(latent, gp.target_noise_var, term)
        inside = np.abs(yf - mean) <= 2 * np.sqrt(v)
        cov[name] = (inside[steep].mean(), inside[~steep].mean())
        nlpd[name] = 0.5 * np.mean(np.log(2 * np.pi * v) + (yf - mean) ** 2 / v)
    assert cov["today"][0] < 0.92 and cov["today"][1] > 0.98     # one noise: the wrong shape
    assert 0.93 < cov["input"][0] < 0.99 and 0.93 < cov["input"][1] < 0.99
    assert nlpd["input"] < nlpd["today"] - 0.1


def test_fit_input_variances_recovers_known_parts():
    rng = np.random.default_rng(2)
    n = 20000
    latent = rng.uniform(0, 0.2, n)
    term = rng.exponential(1.0, size=(n, 2)) * [1.0, 5.0]
    beta, s = 0.5, np.array([0.3, 0.02])
    e = rng.normal(size=n) * np.sqrt(latent + beta * 1.0 + term @ s)
    b, shat = cal.fit_input_variances(e, latent, 1.0, term)
    assert b == pytest.approx(beta, rel=0.1)
    np.testing.assert_allclose(shat, s, rtol=0.15)
    b0, s0 = cal.fit_input_variances(rng.normal(size=n), np.zeros(n), 1.0, term)   # no input noise
    assert b0 == pytest.approx(1.0, rel=0.05) and np.all(s0 < 0.01)


@pytest.mark.parametrize("how", ["gauss", "quantised"])
def test_position_noise_reads_the_noise_of_a_smooth_history(how):
    rng = np.random.default_rng(4)
    t = np.arange(20000) / 250.0
    q = 0.8 * np.sin(1.7 * t) + 0.3 * np.sin(5.3 * t + 1)
    if how == "gauss":
        obs, var = q + 2e-4 * rng.normal(size=len(q)), 4e-8
    else:
        step = 2 * math.pi / 2 ** 16
        obs, var = np.round(q / step) * step, step ** 2 / 12
    X = np.lib.stride_tricks.sliding_window_view(obs, 11)[::7]
    assert cal.position_noise(X, [range(11)])[0] == pytest.approx(var, rel=0.1)


def test_off_is_todays_predictive_and_stores_nothing(toy_model, tmp_path):   # np: off by default
    model = toy_model
    c = model.calibration
    assert c.input_noise is None and "input_noise" not in model.config.extra["calibration"]
    X = model.windows([toy(seed=3)], max_points=None).X
    mean, var = model.predictive(X)
    m2, latent = model.predict(X)
    noise = model.gp.target_noise_var
    np.testing.assert_array_equal(var, (latent.numpy() + noise) * c.scales(latent.numpy() / noise) ** 2)
    np.testing.assert_array_equal(mean, m2.numpy())
    model.save(tmp_path / "m.pt")
    back = DynamicsModel.load(tmp_path / "m.pt")
    assert back.calibration == c
    np.testing.assert_array_equal(back.predictive(X)[1], var)


def cli_fit_info(tmp_path, capsys, traj, *options):
    """``dfsb fit`` of an np inverse model of the toy ``traj`` with ``options``, then ``dfsb
    info``: (the model file, the data file, info's output)."""
    data = tmp_path / "train.csv"
    save_trajectory(traj, data)
    path = tmp_path / "cli.pt"
    assert main(["fit", "--data", str(data), "--task", "inverse", "--target", "f", "--positions", "q",
                 "--lags", "4", "--model", "np", "--max-points", "150", "--max-iter", "15", "--quiet",
                 "--out", str(path), *options]) == 0
    assert main(["info", str(path)]) == 0
    return path, data, capsys.readouterr().out


def test_on_through_fit_the_file_and_the_cli(tmp_path, capsys):
    spec = WindowSpec(task="inverse", target="f", positions=("q",), lags=4)
    trajs = [toy(seed=0), toy(seed=1)]
    model = DynamicsModel.create("np", spec, 0.01)
    model.fit(trajs, max_points=200, max_iter=20, input_noise="resolution")
    inp = model.calibration.input_noise
    assert inp["source"] == "resolution" and inp["positions"] == ["q"]
    assert inp["var"][0] == pytest.approx(1e-8, rel=0.2)     # the toy's position noise, 1e-4 rad
    X = model.windows([toy(seed=3)], max_points=None).X
    mean, var = model.predictive(X)
    _, latent = model.predict(X)
    term = model.input_term(X)
    expect = (latent.numpy() + inp["beta"] * model.gp.target_noise_var + term @ inp["var"]) * inp["scale"] ** 2
    np.testing.assert_allclose(var, expect, rtol=1e-12)
    model.save(tmp_path / "m.pt")
    assert DynamicsModel.load(tmp_path / "m.pt").calibration.input_noise == inp
    with pytest.raises(Exception, match="input_noise must be one of"):
        model.calibrate(model.windows(trajs, max_points=200).origin, input_noise="wrong")
    path, _data, info = cli_fit_info(tmp_path, capsys, trajs[0], "--input-noise", "heldout")
    assert "input noise (heldout)" in info
    assert main(["info", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["calibration"]["input_noise"]["source"] == "heldout"


def fit_physics_toy(kind, **options):
    """A ``kind`` physics model (mass-spring file) of the toy's force, fitted briefly."""
    physics = PhysicalModel.from_toml(PHYSICS.replace('target = "q"', 'target = "f"'))
    spec = WindowSpec(task="inverse", target="f", positions=("q",), lags=4)
    model = DynamicsModel.create(kind, spec, 0.01, physics=physics)
    model.fit([toy(seed=0), toy(seed=1)], max_points=150, max_iter=10, **options)
    return model


def test_the_default_is_per_kind_resolution_for_pi_and_sp_and_off_on_request():
    from dfsb import model as model_module
    assert model_module.INPUT_NOISE == {"pi": "resolution", "sp": "resolution"}
    for option, source in ((None, "resolution"), ("off", None)):
        inp = fit_physics_toy("pi", input_noise=option).calibration.input_noise
        assert (inp["source"] if inp else None) == source
