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
from numdiff import central_differences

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
    fd = central_differences(gp, lambda: hyperprior(gp, start, width, n))
    assert grad == pytest.approx(fd, rel=1e-6, abs=1e-12)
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


def _pi_gp(seed=0):
    """A physics-like GP (polynomial terms and a constant, no RBF): what scale_floor covers."""
    from dfsb.kernels import Constant, Product
    gp = ExactGP(Sum(Poly(Block("x", LAYOUT), degree=1),
                     Product(Poly(Block("u", LAYOUT), degree=2), Poly(Block("x", LAYOUT))),
                     Constant()), center=False)
    torch.manual_seed(seed)
    with torch.no_grad():
        for p in gp.parameters():
            p.normal_()
    return gp


def test_scale_floor_is_a_one_sided_lognormal_below_start_minus_margin():
    """Against scipy: -log N(theta; c - m, w^2) (less its constant) per point where theta < c - m,
    0 above, over the physics terms' log Sigma and log c only; gradient by finite differences."""
    from dfsb.gp import FLOOR_WIDTH, scale_floor
    gp = _pi_gp()
    v = gp._vector()
    start = v + np.random.default_rng(2).normal(0.0, 2.0, v.size)
    margin, n, w = 1.3, 29, FLOOR_WIDTH
    names = [name for name, p in gp.named_parameters() for _ in range(p.numel())]
    covered = np.array([name.rsplit(".", 1)[-1] in ("log_sigma", "log_c") for name in names])
    below = covered & (v < start - margin)
    assert below.sum() >= 2 and (covered & ~below).sum() >= 2     # both sides are exercised
    gp.zero_grad(set_to_none=True)
    value = scale_floor(gp, start, margin, n)
    logpdf = norm.logpdf(v[below], start[below] - margin, w).sum()
    const = below.sum() * math.log(w * math.sqrt(2 * math.pi))
    assert value == pytest.approx(-(logpdf + const) / n, rel=1e-12)
    grad = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1)
                      for p in gp.parameters()]).numpy()
    assert np.all(grad[~below] == 0.0)
    idx = np.flatnonzero(covered)
    fd = central_differences(gp, lambda: scale_floor(gp, start, margin, n), idx)
    assert grad[idx] == pytest.approx(fd, rel=1e-6, abs=1e-12)
    assert scale_floor(gp, start, None, n) == 0.0


def test_scale_floor_does_nothing_where_the_scales_sit_above_it():
    """Above c - m (and on a nonparametric kernel, and on an SP's RBF part) the floor is 0 with no
    gradient, and a fit whose box (gp.LOG_BOUND) never reaches it is the ML-II fit exactly."""
    from dfsb.gp import LOG_BOUND, scale_floor
    from dfsb.kernels import Semiparametric
    gp = _pi_gp()
    v = gp._vector()
    gp.zero_grad(set_to_none=True)
    assert scale_floor(gp, v + 0.5, 1.0, 10) == 0.0
    assert all(p.grad is None or float(p.grad.abs().max()) == 0.0 for p in gp.parameters())
    rbf = _gp()
    assert scale_floor(rbf, rbf._vector() + 50.0, 0.0, 10) == 0.0      # no physics terms
    sp = ExactGP(Semiparametric(Poly(Block("u", LAYOUT)), RBF(Block("x", LAYOUT))))
    names = [name for name, p in sp.named_parameters() for _ in range(p.numel())]
    start = sp._vector().copy()
    start[[i for i, nm in enumerate(names) if "parts.1" in nm]] += 50.0   # the RBF part far above
    assert scale_floor(sp, start, 0.0, 10) == 0.0
    X, y = _toy(60)
    fits = []
    for margin in (None, LOG_BOUND + 1.0):
        g = ExactGP(Sum(Poly(Block("x", LAYOUT)), Poly(Block("u", LAYOUT))), center=False)
        g.hyperprior_floor = margin
        g.fit(X, y, max_iter=60)
        fits.append(g._vector())
    assert np.array_equal(fits[0], fits[1])


def test_scale_floor_keeps_a_pruned_physics_term_alive():
    """ML-II prunes a term the training data barely excite (u ~ 0.01): its log Sigma runs to the
    box, 18 below its start, and the posterior is certain its weight is 0 where u = 1 (measured
    std 0.014 there). With the floor (margin 2) it stays near start - 2 (measured 2.4 below) and
    the posterior std where u = 1 is that of the prior on the term (0.60)."""
    rng = np.random.default_rng(4)
    n = 80
    X = np.zeros((n, 3))
    X[:, 0] = rng.uniform(-1, 1, n)
    X[:, 2] = 0.01 * rng.normal(size=n)          # u barely varies in training
    y = 2.0 * X[:, 0] + 0.05 * rng.normal(size=n)
    Xs = np.zeros((5, 3))
    Xs[:, 2] = 1.0                               # ... and is large off the training region
    std, below = {}, {}
    for margin in (None, 2.0):
        g = ExactGP(Sum(Poly(Block("x", LAYOUT)), Poly(Block("u", LAYOUT))), center=False)
        g.hyperprior_floor = margin
        g.fit(X, y, max_iter=200)
        start = -math.log(float(np.mean(X[:, 2] ** 2)))     # Poly.init_from_data on u
        below[margin] = start - float(g.kernel.parts[1].log_sigma)
        std[margin] = float(np.sqrt(g.predict(Xs)[1].numpy().mean()))
    assert below[None] > 15.0 and 2.0 < below[2.0] < 3.5
    assert std[2.0] > 10.0 * std[None]
