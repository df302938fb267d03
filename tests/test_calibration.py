"""Honest uncertainty (issue 11, item 5): the log-normal hyperprior of the GP fit (gp.hyperprior)
against scipy's log-density and finite differences, and its Bayesian limits (the coverage it
restores on the arm's shoulder: tests/test_testbeds.py)."""

import math

import numpy as np
import pytest
import torch
from scipy.stats import norm

from dfsb.gp import PRIOR_SCALES, ExactGP, hyperprior
from dfsb.kernels import RBF, Block, Poly, Sum

LAYOUT = {"x": slice(0, 2), "u": slice(2, 3)}


def _gp(seed=0):
    gp = ExactGP(Sum(RBF(Block("x", LAYOUT)), Poly(Block("u", LAYOUT), degree=1)))
    torch.manual_seed(seed)
    with torch.no_grad():
        for p in gp.parameters():
            p.normal_()
    return gp


def test_hyperprior_is_the_lognormal_log_density_per_point_over_the_kernel_scales():
    gp = _gp()
    start = gp._vector() + np.random.default_rng(1).normal(size=gp._vector().size)
    width, n = 1.7, 37
    names = [name for name, p in gp.named_parameters() for _ in range(p.numel())]
    covered = np.array([name.rsplit(".", 1)[-1] in PRIOR_SCALES for name in names])
    assert covered.sum() == len(names) - 1 and names[int(np.flatnonzero(~covered)[0])] == "log_noise"
    v = gp._vector()
    gp.zero_grad(set_to_none=True)
    value = hyperprior(gp, start, width, n)
    # -log N(v; start, width^2) summed over the covered entries, less its constant, per point
    logpdf = norm.logpdf(v[covered], start[covered], width).sum()
    const = covered.sum() * math.log(width * math.sqrt(2 * math.pi))
    assert value == pytest.approx(-(logpdf + const) / n, rel=1e-12)
    grad = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1)
                      for p in gp.parameters()]).numpy()
    h = 1e-6
    for j in range(v.size):
        e = np.zeros_like(v)
        e[j] = h
        gp._assign(v + e)
        up = hyperprior(gp, start, width, n)
        gp._assign(v - e)
        down = hyperprior(gp, start, width, n)
        assert grad[j] == pytest.approx((up - down) / (2 * h), rel=1e-6, abs=1e-12)
    gp._assign(v)
    assert hyperprior(gp, start, None, n) == 0.0


def _toy(n, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-2, 2, size=(n, 3))
    y = np.sin(1.5 * X[:, 0]) * X[:, 1] + 0.7 * X[:, 2] + 0.1 * rng.normal(size=n)
    return X, y


def _fit(n, width, seed=0):
    X, y = _toy(n, seed)
    gp = ExactGP(Sum(RBF(Block("x", LAYOUT)), Poly(Block("u", LAYOUT), degree=1)))
    gp.hyperprior_width = width
    report = gp.fit(X, y, max_iter=200)
    return gp, report


def test_map_fit_reports_the_plain_nll_and_the_data_outweigh_the_prior():
    """MAP-II -> ML-II as n grows (the prior is per point): the two fits' predictions differ
    less with 400 points than with 15; the reported nll is the marginal likelihood alone."""
    Xs, _ = _toy(300, seed=5)
    gap = {}
    for n in (15, 400):
        ml, _ = _fit(n, None)
        gp, report = _fit(n, 1.0)
        assert report.nll == pytest.approx(float(gp.nll().detach()), rel=1e-6, abs=1e-9)
        assert report.nll >= float(ml.nll().detach()) - 1e-6   # ML-II maximises the likelihood
        diff = ml.predict(Xs)[0].numpy() - gp.predict(Xs)[0].numpy()
        gap[n] = float(np.sqrt(np.mean(diff ** 2)))
    # measured: 0.034 (n = 15), 0.005 (n = 400); the targets' noise std is 0.1
    assert gap[400] < 0.3 * gap[15] and gap[400] < 0.02
