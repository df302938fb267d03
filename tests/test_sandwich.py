"""The physics weights' HAC sandwich (``gp.hac_meat``, ``gp.bartlett_bandwidth``,
``gp.weight_sandwich``, ``gp.sandwich_excess``, ``ExactGP.variance_floor = "sandwich"``) against
outside facts: the meat is the textbook Newey-West (1987) sum of Bartlett-weighted lag
autocovariances (numpy loops), White's HC0 at bandwidth 0; on a linear regression with a known
design and a vague prior the sandwich is the OLS sandwich (X^T X)^-1 X^T Omega X (X^T X)^-1
(HC0 and Newey-West); with homoscedastic white noise of the assumed variance it is the
model-based posterior (seeded, in expectation) and Andrews' bandwidth is near 0, with AR(1)
errors it is larger and the bandwidth Andrews' closed form; the floored variance is never below
the profile floor's, PSD; the file round trip and the CLI."""

import math

import numpy as np
import pytest
import torch

from dfsb.gp import SANDWICH, bartlett_bandwidth, hac_meat, sandwich_excess, weight_sandwich
from dfsb.cli import main
from dfsb.model import DynamicsModel
from test_input_noise import fit_physics_toy
from test_recalibration import toy
from test_variance_floor import cli_floor_json


def newey_west(U, L):
    """sum_{l=-L..L} (1 - |l| / (L + 1)) sum_t u_t u_{t+l}^T, by loops."""
    n, p = U.shape
    out = U.T @ U
    for lag in range(1, L + 1):
        G = sum(np.outer(U[t], U[t + lag]) for t in range(n - lag))
        out = out + (1 - lag / (L + 1)) * (G + G.T)
    return out


def test_the_meat_is_newey_west_and_hc0_at_bandwidth_zero():
    U = np.random.default_rng(0).normal(size=(60, 3))
    np.testing.assert_allclose(hac_meat(U, 0), U.T @ U, rtol=1e-12)
    for L in (1, 4, 7.9):
        np.testing.assert_allclose(hac_meat(U, L), newey_west(U, int(L)), rtol=1e-9, atol=1e-9)
    assert np.linalg.eigvalsh(hac_meat(U, 12)).min() > -1e-9       # Bartlett: PSD


def regression(n, errors, seed=0):
    rng = np.random.default_rng(seed)
    X = np.c_[np.ones(n), rng.normal(size=n), np.sin(np.arange(n) / 7.0)]
    return X, X @ np.array([0.5, -1.0, 2.0]) + errors(rng, n)


def test_a_vague_prior_gives_the_ols_sandwich():
    X, y = regression(200, lambda rng, n: rng.normal(size=n) * (1 + np.abs(np.arange(n) - 100) / 50))
    h = torch.full((3,), 1e4, dtype=torch.float64)
    for L in (0, 5):
        Ci, HBH, bw = weight_sandwich(torch.as_tensor(X), torch.as_tensor(y), h, bandwidth=L)
        V = (h[:, None] * Ci * h[None, :]).numpy()
        Vs = (h[:, None] * (Ci @ HBH @ Ci) * h[None, :]).numpy()
        XtXi = np.linalg.inv(X.T @ X)
        e = y - X @ (XtXi @ X.T @ y)
        ols = XtXi @ newey_west(X * e[:, None], L) @ XtXi
        np.testing.assert_allclose(V, XtXi, rtol=1e-6)
        np.testing.assert_allclose(Vs, ols, rtol=1e-5)
        assert bw == L


def ar1(rho):
    def draw(rng, n):
        e = np.zeros(n)
        for t in range(1, n):
            e[t] = rho * e[t - 1] + math.sqrt(1 - rho ** 2) * rng.normal()
        return e
    return draw


def test_white_noise_of_the_assumed_variance_gives_the_posterior_and_ar1_more():
    h = torch.full((3,), 10.0, dtype=torch.float64)
    ratios = []
    for seed in range(5):
        X, y = regression(4000, lambda rng, n: rng.normal(size=n), seed)
        Ci, HBH, bw = weight_sandwich(torch.as_tensor(X), torch.as_tensor(y), h)
        ratios.append(np.diag((Ci @ HBH @ Ci).numpy()) / np.diag(Ci.numpy()))
        assert bw < 6                      # Andrews: alpha ~ 0 for white scores
    np.testing.assert_allclose(np.mean(ratios, 0), 1.0, atol=0.08)
    # AR(1) errors, rho = 0.8: the slowly varying regressor's weight far less certain, and the
    # bandwidth Andrews' AR(1) formula at the scores' own rho
    X, y = regression(4000, ar1(0.8))
    Ci, HBH, bw = weight_sandwich(torch.as_tensor(X), torch.as_tensor(y), h)
    assert (np.diag((Ci @ HBH @ Ci).numpy()) / np.diag(Ci.numpy()))[2] > 3
    U = X * (y - X @ np.linalg.lstsq(X, y, rcond=None)[0])[:, None]
    a, b = U[1:], U[:-1]
    rho = (a * b).sum(0) / (b * b).sum(0)
    s2 = ((a - rho * b) ** 2).mean(0)
    alpha = (4 * rho ** 2 * s2 ** 2 / ((1 - rho) ** 6 * (1 + rho) ** 2)).sum() / (s2 ** 2 / (1 - rho) ** 4).sum()
    assert bw == pytest.approx(1.1447 * (alpha * 4000) ** (1 / 3), rel=1e-3)
    assert bartlett_bandwidth(np.zeros((10, 2))) == 0.0


def test_on_a_fitted_physics_model_never_below_the_profile_floor_and_psd():
    for kind in ("pi", "sp"):
        model = fit_physics_toy(kind, variance_floor="profile")
        g = model.gp
        W = model.prepare(model.windows([toy(seed=3)], max_points=None).X[:200])
        m0, v0 = g.predict(W, floored=True)
        F, info = sandwich_excess(g)
        assert info["bandwidth"] >= 0 and info["ratio"] >= 1.0
        g.variance_floor = SANDWICH
        g.__dict__.pop("_sandwich", None)
        m1, v1 = g.predict(W, floored=True)
        np.testing.assert_allclose(m1.numpy(), m0.numpy(), rtol=0, atol=1e-12)
        assert (v1 >= v0 - 1e-12).all()
        if F is not None:
            E = F.T @ F                                     # the excess in weight space: PSD
            assert torch.linalg.eigvalsh(E).min() > -1e-10 * E.diagonal().max()


def test_the_file_keeps_it_and_the_cli_switches_it(tmp_path, capsys):
    model = fit_physics_toy("pi", variance_floor=SANDWICH)
    floor = model.calibration.variance_floor
    assert floor["margin"] == SANDWICH and "bandwidth" in floor["sandwich"]
    X = model.windows([toy(seed=3)], max_points=None).X
    mean, var = model.predictive(X)
    model.save(tmp_path / "m.pt")
    back = DynamicsModel.load(tmp_path / "m.pt")
    m2, v2 = back.predictive(X)
    np.testing.assert_allclose(v2, var, rtol=1e-10)
    np.testing.assert_array_equal(m2, mean)
    capsys.readouterr()
    assert main(["info", str(tmp_path / "m.pt")]) == 0
    assert "HAC sandwich excess" in capsys.readouterr().out
    _, said = cli_floor_json(tmp_path, capsys, ("sandwich", "profile"))
    assert said == ["sandwich", "profile"]
