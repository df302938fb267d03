"""The variance-only floor (``ExactGP.variance_floor``, ``gp.raised_scales``): against outside
facts. On a Bayesian linear regression with known features (the PI kernel of one degree-1 term,
k(a, b) = a^T diag(s) b) the floored variance is the closed-form posterior variance under the
raised prior x^T (X^T X / s_n^2 + diag(s')^-1)^-1 x, s' = max(s, start - m); the mean is the
unfloored one; nothing pruned: today's variance; the floored posterior covariance is PSD and
never below today's (Schur: raising a product of PSD kernels' scales adds a PSD kernel); the
sparse engine's weight space gives the exact engine's; the model, the file, the CLI."""

import copy
import json
import math

import numpy as np
import pytest
import torch

from dfsb import calibration as cal
from dfsb.cli import main
from dfsb.data import save_trajectory
from dfsb.gp import ExactGP, raised_scales
from dfsb.kernels import Block, Poly, Sum
from dfsb.model import VARIANCE_FLOOR, DynamicsModel
from dfsb.sparse import SparseGP
from test_input_noise import fit_physics_toy   # a mass-spring physics model of a toy, fitted briefly
from test_recalibration import toy

M = 2.0
D = 3


def linear_gp(log_sigma, cls=ExactGP, **kw):
    """A GP with one degree-1 polynomial term on 3 features (Bayesian linear regression, prior
    w ~ N(0, diag(exp(log_sigma)))), data y = X w + noise, hyperparameters set, not fitted."""
    rng = np.random.default_rng(0)
    X = rng.normal(size=(60, D)) * np.array([1.0, 2.0, 0.5])
    y = X @ np.array([0.7, -0.2, 0.0]) + 0.1 * rng.normal(size=60)
    gp = cls(Sum(Poly(Block("x", {"x": slice(0, D)}), 1)), center=False, **kw)
    gp.set_data(torch.as_tensor(X), torch.as_tensor(y))
    with torch.no_grad():
        gp.kernel.parts[0].log_sigma.copy_(torch.as_tensor(log_sigma, dtype=torch.float64))
        gp.log_noise.fill_(math.log(0.05))
    return gp, X, rng.normal(size=(40, D)) * 3.0


def closed_form_variance(X, Xs, prior_var, noise):
    """x^T (X^T X / s_n^2 + diag(prior_var)^-1)^-1 x (standardised units)."""
    cov = np.linalg.inv(X.T @ X / noise + np.diag(1.0 / prior_var))
    return np.einsum("ij,jk,ik->i", Xs, cov, Xs), cov


def test_the_floored_variance_is_the_closed_form_posterior_under_the_raised_prior():
    start = -np.log(D * np.mean(linear_gp(np.zeros(D))[1] ** 2, 0))   # Poly.init_from_data
    theta = start + np.array([0.5, -9.0, -21.0])     # the 2nd and 3rd pruned below start - M
    gp, X, Xs = linear_gp(theta)
    raised = raised_scales(gp, M)
    expect = np.maximum(theta, start - M)
    np.testing.assert_allclose(raised["kernel.parts.0.log_sigma"], expect, rtol=0, atol=1e-12)
    mean0, var0 = gp.predict(torch.as_tensor(Xs))
    gp.variance_floor = M
    mean1, var1 = gp.predict(torch.as_tensor(Xs), floored=True)
    scale2 = float(gp.y_scale) ** 2
    want, _ = closed_form_variance(X, Xs, np.exp(expect), gp.noise_var)
    np.testing.assert_allclose(var1.numpy() / scale2, want, rtol=1e-8)
    np.testing.assert_allclose(mean1.numpy(), mean0.numpy(), rtol=0, atol=1e-12)   # the mean kept
    old, _ = closed_form_variance(X, Xs, np.exp(theta), gp.noise_var)
    np.testing.assert_allclose(var0.numpy() / scale2, old, rtol=1e-8)              # today's as before
    assert (var1 >= var0).all() and var1.sum() > 2 * var0.sum()   # pruned weights uncertain again


def test_nothing_pruned_gives_todays_variance_and_the_posterior_stays_psd():
    gp, X, Xs = linear_gp(np.zeros(D))
    with torch.no_grad():
        gp.kernel.init_from_data(gp.X)          # every scale at its start: none below start - M
    mean0, var0 = gp.predict(torch.as_tensor(Xs))
    gp.variance_floor = M
    assert raised_scales(gp, M) == {} and gp.floored() is gp
    mean1, var1 = gp.predict(torch.as_tensor(Xs), floored=True)
    np.testing.assert_allclose(var1.numpy(), var0.numpy(), rtol=0, atol=1e-10)
    assert torch.equal(mean1, mean0)
    # a fitted PI of a real physics file: floored covariance PSD and >= today's everywhere
    model = fit_physics_toy("pi", variance_floor="off")
    g = model.gp
    g.variance_floor = M
    twin = g.floored()
    W = model.windows([toy(seed=3)], max_points=None).X[:80]
    Xw = model.prepare(W)
    for gpx in (g, twin):
        assert_posterior_psd(gpx, Xw)
    _, v0 = g.predict(Xw)
    _, v1 = g.predict(Xw, floored=True)
    assert (v1 >= v0 - 1e-10 * v0.max()).all()


def assert_posterior_psd(gp, Xw) -> None:
    """The latent posterior covariance of one GP at windows Xw, k(W, W) - k(W, X) (K + s^2 I)^-1
    k(X, W) in dense torch, is PSD (to rounding)."""
    K = gp.kernel(gp.X, gp.X) + gp.noise_var * torch.eye(gp.X.shape[0], dtype=torch.float64)
    Ks = gp.kernel(Xw, gp.X)
    cov = gp.kernel(Xw, Xw) - Ks @ torch.linalg.solve(K, Ks.T)
    assert torch.linalg.eigvalsh(0.5 * (cov + cov.T)).min() > -1e-8 * cov.diagonal().max()


def test_the_sparse_engines_weight_space_gives_the_exact_engines_floored_variance():
    start = -np.log(D * np.mean(linear_gp(np.zeros(D))[1] ** 2, 0))
    theta = start + np.array([0.0, -8.0, -15.0])
    exact, _, Xs = linear_gp(theta)
    sparse, _, _ = linear_gp(theta, cls=SparseGP, m=8)
    for gp in (exact, sparse):
        gp.variance_floor = M
    m0, v0 = exact.predict(torch.as_tensor(Xs), floored=True)
    m1, v1 = sparse.predict(torch.as_tensor(Xs), floored=True)
    np.testing.assert_allclose(v1.numpy(), v0.numpy(), rtol=1e-7)
    np.testing.assert_allclose(m1.numpy(), m0.numpy(), rtol=1e-7, atol=1e-10)


def test_on_the_model_the_calibration_reads_the_floored_variance_and_the_file_keeps_it(tmp_path):
    model = fit_physics_toy("pi", variance_floor="off")
    origin = model.windows([toy(seed=0), toy(seed=1)], max_points=150).origin
    with torch.no_grad():     # prune the Coulomb term as ML-II does where the data hold none
        model.gp.kernel.parts[3].log_sigma.sub_(15.0)
    model.gp._cache = None
    model.calibrate(origin, variance_floor=M)
    floor = model.calibration.variance_floor
    assert floor["margin"] == M and floor["terms"] == len(floor["raised"]) >= 1
    # the held-out z: the conditioned GP's mean, the latent variance of a copy with the raised
    # scales written in by hand (no floor machinery)
    raised = copy.deepcopy(model.gp)
    raised.variance_floor = None
    with torch.no_grad():
        params = dict(raised.named_parameters())
        for name, values in floor["raised"].items():
            params[name].copy_(torch.as_tensor(values).reshape(params[name].shape))
    folds, _ = cal.holdout_folds(origin, model.spec.first_step + 2)
    for (held, cond), (y, mean, latent) in zip(folds, cal.held_out_predictions(model.gp, folds)):
        Xh = model.gp.X[torch.as_tensor(held)]
        m0, _ = model.gp.conditioned_on(cond).predict(Xh, with_var=False)
        _, v1 = raised.conditioned_on(cond).predict(Xh)
        np.testing.assert_allclose(mean.numpy(), m0.numpy(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(latent.numpy(), v1.numpy(), rtol=1e-7)
    X = model.windows([toy(seed=3)], max_points=None).X
    mean, var = model.predictive(X)
    _, latent = model.predict(X, floored=True)
    model.save(tmp_path / "m.pt")
    back = DynamicsModel.load(tmp_path / "m.pt")
    mean2, var2 = back.predictive(X)
    np.testing.assert_array_equal(var2, var)
    np.testing.assert_array_equal(mean2, mean)
    # off: the calibration of the same fit, measured again (the mean the same to the bit)
    off = model.measure_variance_floor(origin, None)
    assert off.variance_floor is None and "variance_floor" not in off.to_json()
    mean3, var3 = model.predictive(X, calibration=off)
    np.testing.assert_array_equal(mean3, mean)
    np.testing.assert_array_equal(model.predictive(X)[1], var)      # the stored one again
    plain = fit_physics_toy("pi", variance_floor="off")
    assert "variance_floor" not in plain.config.extra["calibration"]
    plain.save(tmp_path / "old.pt")                                 # what a dfsb without it wrote
    np.testing.assert_array_equal(DynamicsModel.load(tmp_path / "old.pt").predictive(X)[1],
                                  plain.predictive(X)[1])
    assert (latent.numpy() >= model.predict(X)[1].numpy() - 1e-12).all()


def cli_floor_json(tmp_path, capsys, options) -> tuple[list, list]:
    """(the fit command's words, ``evaluate --json``'s variance_floor per option) of a pi fit of
    the toy through the CLI with each of ``options`` (--variance-floor's values)."""
    data = tmp_path / "train.csv"
    save_trajectory(toy(seed=0), data)
    test = tmp_path / "test.csv"
    save_trajectory(toy(seed=3), test)
    physics = tmp_path / "ms.toml"
    from test_cli import PHYSICS
    physics.write_text(PHYSICS.replace('target = "q"', 'target = "f"'))
    base = ["fit", "--data", str(data), "--task", "inverse", "--target", "f", "--positions", "q",
            "--lags", "4", "--model", "pi", "--physics", str(physics), "--max-points", "150",
            "--max-iter", "10", "--quiet"]
    out = []
    for option in options:
        path = tmp_path / "m.pt"
        assert main([*base, "--out", str(path), "--variance-floor", option]) == 0
        capsys.readouterr()
        assert main(["evaluate", "--model", str(path), "--data", str(test), "--json"]) == 0
        out.append(json.loads(capsys.readouterr().out)["variance_floor"])
    return base, out


def test_the_cli_switches_it_and_evaluate_json_says_so(tmp_path, capsys):
    base, said = cli_floor_json(tmp_path, capsys, ("2", "off"))
    assert said == [2.0, "none"]
    with pytest.raises(SystemExit):
        main([*base, "--out", str(tmp_path / "x.pt"), "--variance-floor", "-1"])
    assert set(VARIANCE_FLOOR) <= {"pi", "sp", "pi-der", "sp-der"}
