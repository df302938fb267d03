"""The profile-likelihood floor (``gp.profile_scales``, ``ExactGP.variance_floor = "profile"``)
against outside facts. On a Bayesian linear regression with a known design (one degree-1 term
per feature, prior w_j ~ N(0, exp(theta_j))) the bound t_j of a pruned scale is where the
closed-form log evidence log N(y; 0, X diag(g) X^T + s^2 I) (numpy, dense) falls by 1.92 nats
below its value at the fit; a feature that is zero on every training window gets t_j = start_j;
nothing pruned: today's variance; the mean unchanged; on a fitted physics model the floored
posterior covariance is PSD and never below today's, and the joint raise's rise is the exact
engine's own NLL difference; the file and the CLI."""

import copy
import math

import numpy as np
import torch
from scipy.optimize import brentq

from dfsb.gp import PROFILE, PROFILE_DELTA, ExactGP, profile_scales
from dfsb.kernels import Block, Poly, Sum
from dfsb.model import DynamicsModel
from dfsb.sparse import SparseGP
from test_input_noise import fit_physics_toy
from test_recalibration import toy
from test_variance_floor import assert_posterior_psd, cli_floor_json

D = 4


def blr_gp(theta, X, y, cls=ExactGP, **kw):
    """One degree-1 Poly per feature (each its own scale vector), hyperparameters set by hand."""
    layout = {f"x{j}": slice(j, j + 1) for j in range(X.shape[1])}
    gp = cls(Sum(*[Poly(Block(f"x{j}", layout), 1) for j in range(X.shape[1])]), center=False, **kw)
    gp.set_data(torch.as_tensor(X), torch.as_tensor(y))
    with torch.no_grad():
        for part, t in zip(gp.kernel.parts, theta):
            part.log_sigma.fill_(float(t))
        gp.log_noise.fill_(math.log(0.05))
    return gp


def design(zero_column=False):
    rng = np.random.default_rng(1)
    X = rng.normal(size=(80, D)) * np.array([1.0, 2.0, 0.5, 1.5])
    if zero_column:
        X[:, 3] = 0.0
    y = X @ np.array([0.7, -0.2, 0.05, 0.0]) + 0.2 * rng.normal(size=80)
    return X, y


def log_evidence(Xs, ys, log_g, s2):
    """log N(ys; 0, Xs diag(g) Xs^T + s2 I), dense numpy (standardised units)."""
    K = Xs @ np.diag(np.exp(log_g)) @ Xs.T + s2 * np.eye(len(ys))
    sign, logdet = np.linalg.slogdet(K)
    return -0.5 * (ys @ np.linalg.solve(K, ys) + logdet + len(ys) * math.log(2 * math.pi))


def test_the_bound_is_where_the_closed_form_log_evidence_falls_by_delta():
    X, y = design()
    start = -np.log(np.mean(X ** 2, 0))          # Poly.init_from_data, one feature per term
    theta = start + np.array([0.3, -0.5, -14.0, -20.0])   # the 3rd and 4th pruned
    for cls, kw in ((ExactGP, {}), (SparseGP, {"m": 8})):
        gp = blr_gp(theta, X, y, cls, **kw)
        raised, info = profile_scales(gp)
        assert sorted(raised) == ["kernel.parts.2.log_sigma", "kernel.parts.3.log_sigma"]
        Xs, ys, s2 = X / float(gp.y_scale) ** 0, gp.y.numpy(), gp.noise_var
        for j in (2, 3):
            base = log_evidence(Xs, ys, theta, s2)

            def drop(t, j=j):
                lg = theta.copy()
                lg[j] = t
                return base - log_evidence(Xs, ys, lg, s2) - PROFILE_DELTA
            want = start[j] if drop(start[j]) <= 0 else brentq(drop, theta[j], start[j], xtol=1e-12)
            got = raised[f"kernel.parts.{j}.log_sigma"][0]
            assert abs(got - want) < 1e-6, (cls, j, got, want)
        # the joint raise: its rise is the closed form's too
        lg = theta.copy()
        lg[2], lg[3] = raised["kernel.parts.2.log_sigma"][0], raised["kernel.parts.3.log_sigma"][0]
        joint = log_evidence(Xs, ys, theta, s2) - log_evidence(Xs, ys, lg, s2)
        assert abs(info["rise"] - joint) < 1e-6 and info["delta"] == PROFILE_DELTA


def test_a_feature_the_training_windows_never_see_goes_back_to_its_start():
    X, y = design(zero_column=True)
    gp = blr_gp(np.zeros(D), X, y)
    with torch.no_grad():
        gp.kernel.init_from_data(gp.X)
        start = gp.kernel.parts[3].log_sigma.item()
        gp.kernel.parts[3].log_sigma.fill_(start - 20.0)
    raised, info = profile_scales(gp)
    assert list(raised) == ["kernel.parts.3.log_sigma"]
    assert raised["kernel.parts.3.log_sigma"][0] == start and info["margins"]["kernel.parts.3.log_sigma"] == 0.0
    assert abs(info["rise"]) < 1e-9


def test_nothing_pruned_gives_todays_variance_and_the_mean_is_kept():
    X, y = design()
    gp = blr_gp(np.zeros(D), X, y)
    with torch.no_grad():
        gp.kernel.init_from_data(gp.X)
    Xs = torch.as_tensor(np.random.default_rng(2).normal(size=(30, D)) * 3)
    m0, v0 = gp.predict(Xs)
    gp.variance_floor = PROFILE
    assert gp.floored() is gp and gp.floor_raised == {}
    m1, v1 = gp.predict(Xs, floored=True)
    np.testing.assert_allclose(v1.numpy(), v0.numpy(), rtol=0, atol=1e-10)
    # pruned: the mean the same to 1e-12, the variance larger
    gp2 = blr_gp(np.r_[np.log(np.full(D - 1, 0.5)), -21.0], X, y)
    m2, v2 = gp2.predict(Xs)
    gp2.variance_floor = PROFILE
    m3, v3 = gp2.predict(Xs, floored=True)
    np.testing.assert_allclose(m3.numpy(), m2.numpy(), rtol=0, atol=1e-12)
    assert (v3 >= v2).all() and v3.sum() > v2.sum()
    # no weight-space form (here: more features than the limit): nothing raised, today's variance
    from dfsb import gp as gp_module
    limit, gp_module.PROFILE_MAX_FEATURES = gp_module.PROFILE_MAX_FEATURES, D - 1
    try:
        raised, info = profile_scales(gp2)
    finally:
        gp_module.PROFILE_MAX_FEATURES = limit
    assert raised == {} and "features" in info["skipped"]


def test_on_a_fitted_physics_model_psd_never_below_and_the_rise_is_the_engines():
    for kind in ("pi", "sp-joint", "sp-two-stage"):
        model = fit_physics_toy(kind[:2], variance_floor="off")
        g = model.gp
        with torch.no_grad():    # prune the Coulomb term as ML-II does where the data hold none
            phys = g.kernel.physics if kind != "pi" else g.kernel
            phys.parts[3].log_sigma.sub_(15.0)
            # the same hyperparameters as one joint GP (K_NP + s^2 I held) or as a two-stage SP
            # (the physics stage with its own noise, here twice the joint one's)
            g.physics_log_noise.fill_(math.nan if kind == "sp-joint" else float(g.log_noise) + math.log(2))
        assert g.two_stage == (kind == "sp-two-stage")
        g._cache = None
        g.__dict__.pop("_residual_cache", None)
        raised, info = profile_scales(g)
        assert raised, kind
        # the exact engine's own NLL of the objective (the physics stage or the joint GP)
        probe = copy.deepcopy(g)
        if g.two_stage:
            probe = ExactGP(copy.deepcopy(g.kernel.physics), center=g.center)
            probe.set_data(g.X, g.y)
            with torch.no_grad():
                probe.log_noise.copy_(g.physics_log_noise)
            prefix = "kernel.parts.0."
        else:
            prefix = ""
        before = float(probe.nll().detach()) * g.X.shape[0]
        with torch.no_grad():
            params = dict(probe.named_parameters())
            for name, values in raised.items():
                key = "kernel." + name[len(prefix):] if prefix else name
                params[key].copy_(torch.as_tensor(values).reshape(params[key].shape))
        after = float(probe.nll().detach()) * g.X.shape[0]
        assert abs((after - before) - info["rise"]) < 1e-5 * max(1.0, abs(info["rise"])), (kind, after - before, info)
        g.variance_floor, g.floor_raised = PROFILE, raised
        twin = g.floored()
        W = model.prepare(model.windows([toy(seed=3)], max_points=None).X[:80])
        if not g.two_stage:
            assert_posterior_psd(twin, W)
        m0, v0 = g.predict(W)
        m1, v1 = g.predict(W, floored=True)
        np.testing.assert_allclose(m1.numpy(), m0.numpy(), rtol=0, atol=1e-12)
        assert (v1 >= v0 - 1e-10 * v0.max()).all()


def test_the_file_keeps_it_and_the_cli_switches_it(tmp_path, capsys):
    model = fit_physics_toy("pi", variance_floor=PROFILE)
    floor = model.calibration.variance_floor
    assert floor["margin"] == PROFILE and floor["delta"] == PROFILE_DELTA and "rise" in floor
    X = model.windows([toy(seed=3)], max_points=None).X
    mean, var = model.predictive(X)
    model.save(tmp_path / "m.pt")
    back = DynamicsModel.load(tmp_path / "m.pt")
    m2, v2 = back.predictive(X)
    np.testing.assert_array_equal(v2, var)
    np.testing.assert_array_equal(m2, mean)
    _, said = cli_floor_json(tmp_path, capsys, ("profile", "off"))
    assert said == ["profile", "none"]
