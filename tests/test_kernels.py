"""Kernels, feature matrices and the physics builder against facts from outside this code."""

import itertools
import math

import numpy as np
import pytest
import torch

from kernel_facts import assert_symmetric_psd
from dfsb.errors import ModelError
from dfsb.features import (DiagonalR, IdentityR, LowRankR, StructuredR, filtered_derivative_rows,
                           structured_rows)
from dfsb.kernels import RBF, Block, Concat, Transform
from dfsb.physics import MODEL_KINDS, PhysicalModel, build_kernel, derivative_free_kernel

M = 4
LAYOUT = {"alpha": slice(0, M + 1), "theta": slice(M + 1, 2 * M + 2), "u": slice(2 * M + 2, 2 * M + 3)}
FURUTA = """
target = "theta"
[[term]]
factors = [{var = "alpha", order = 2}, {var = "theta", fn = "cos"}]
[[term]]
factors = [{var = "alpha", order = 1, power = 2}, {var = "theta", fn = "sin", scale = 2}]
[[term]]
factors = [{var = "theta", order = 1}]
[[term]]
factors = [{var = "theta", fn = "sin"}]
"""


def random_windows(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 2 * M + 3, generator=g, dtype=torch.float64)


def randomise(kernel, seed=1):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in kernel.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g, dtype=torch.float64))
    return kernel


CASES = [(kind, "structured") for kind in MODEL_KINDS] + [
    (kind, r) for kind in ("np", "sp") for r in ("identity", "diagonal", "lowrank")]


@pytest.mark.parametrize("kind,r_kind", CASES)
def test_every_kernel_is_symmetric_psd(kind, r_kind):
    physics = PhysicalModel.from_toml(FURUTA)
    k = build_kernel(kind, LAYOUT, ["alpha", "theta"], ["u"], 0.01, physics=physics,
                     r_kind=r_kind, lags=M, der_pole=0.1)
    X = random_windows(60)
    k.init_from_data(X)
    randomise(k)
    assert_symmetric_psd(k, X)


def test_derivative_free_pi_equals_bayesian_linear_regression_on_explicit_features():
    """Two-term model a_ddot*cos(theta) + a_dot^2: k must equal Phi Sigma_w Phi^T (eq. 2)."""
    physics = PhysicalModel.from_toml("""
target = "theta"
[[term]]
factors = [{var = "alpha", order = 2}, {var = "theta", fn = "cos"}]
[[term]]
factors = [{var = "alpha", order = 1, power = 2}]
""")
    k = randomise(derivative_free_kernel(physics, LAYOUT, 0.01))
    X = random_windows(30)
    # Feature map by hand (docs/decisions.md): an order-r factor reads the r-th backward
    # differences of the history / dt^r, a transform g(q) the newest sample only:
    # term 1 -> d2_i * cos(theta_k) with weight s1_i * s2; term 2 -> d1_i * d1_j (i <= j) with
    # weight s_i s_j (times 2 off the diagonal).
    t1, t2 = k.parts
    s_a, s_c = t1.parts[0].log_sigma.exp().detach(), t1.parts[1].log_sigma.exp().detach()
    s_q = t2.log_sigma.exp().detach()
    assert s_a.shape == (M - 1,) and s_c.shape == (1,) and s_q.shape == (M,)
    raw, th = X[:, LAYOUT["alpha"]], X[:, LAYOUT["theta"]]
    d1 = (raw[:, :-1] - raw[:, 1:]) / 0.01
    d2 = (raw[:, :-2] - 2 * raw[:, 1:-1] + raw[:, 2:]) / 0.01**2
    feats, weights = [], []
    for i in range(M - 1):
        feats.append(d2[:, i] * torch.cos(th[:, 0]))
        weights.append(s_a[i] * s_c[0])
    for i, j in itertools.combinations_with_replacement(range(M), 2):
        feats.append(d1[:, i] * d1[:, j])
        weights.append(s_q[i] * s_q[j] * (1 if i == j else 2))
    Phi, W = torch.stack(feats, 1), torch.stack(weights)
    K_blr = Phi @ torch.diag(W) @ Phi.T
    assert torch.allclose(k(X, X).detach(), K_blr, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("order", [1, 2])
def test_derivative_factor_annihilates_polynomials_below_its_order(order):
    """A factor of order r reads nothing of a polynomial of degree < r added to the history:
    a velocity term cannot see the position level, an acceleration term neither level nor ramp."""
    physics = PhysicalModel.from_toml(f"""
target = "theta"
[[term]]
factors = [{{var = "alpha", order = {order}}}]
""")
    k = randomise(derivative_free_kernel(physics, LAYOUT, 0.01))
    X = random_windows(12)
    shifted = X.clone()
    lag = torch.arange(M + 1, dtype=torch.float64)
    shifted[:, LAYOUT["alpha"]] += 3.0 + (-2.0 * lag if order == 2 else 0.0)
    assert torch.allclose(k(shifted, X), k(X, X), rtol=1e-9, atol=1e-9)
    if order == 1:       # ...but it does see a ramp (a velocity)
        ramp = X.clone()
        ramp[:, LAYOUT["alpha"]] += -2.0 * lag
        assert not torch.allclose(k(ramp, X), k(X, X), rtol=1e-6)


def test_transformed_position_reads_the_newest_sample_only():
    physics = PhysicalModel.from_toml("""
target = "theta"
[[term]]
factors = [{var = "theta", fn = "sin"}]
""")
    k = randomise(derivative_free_kernel(physics, LAYOUT, 0.01))
    X = random_windows(10)
    older = X.clone()
    older[:, LAYOUT["theta"].start + 1:LAYOUT["theta"].stop] += 0.7
    assert torch.allclose(k(older, X), k(X, X), rtol=1e-12)
    newest = X.clone()
    newest[:, LAYOUT["theta"].start] += 0.7
    assert not torch.allclose(k(newest, X), k(X, X), rtol=1e-6)


def test_structured_R_reproduces_filtered_backward_differences_of_a_polynomial():
    """Rows 2-3 equal the IIR filters of Appendix 4 applied by scipy.signal.lfilter."""
    from scipy.signal import lfilter
    dt, b1, b2, lags = 0.05, 0.4, 0.3, 40
    t = np.arange(200) * dt
    q = 1.0 + 2.0 * t - 3.0 * t**2 + 0.5 * t**3
    vel_iir = lfilter([1 / dt, -1 / dt], [1, -b1], q)
    acc_iir = lfilter(np.array([1, -2, 1]) / dt**2, [1, -b2], q)
    R = structured_rows(1 / dt, 1 / dt**2, b1, b2, lags).numpy()
    k = 150
    hist = q[k - np.arange(lags + 1)]
    xi = R @ hist
    assert xi[0] == pytest.approx(q[k])
    assert xi[1] == pytest.approx(vel_iir[k], rel=1e-9)
    assert xi[2] == pytest.approx(acc_iir[k], rel=1e-9)
    # With unit-gain poles the fixed filter estimates the true derivative of a slow polynomial.
    D = filtered_derivative_rows(lags, dt, 0.2, 0.2).numpy()
    qd_true = 2.0 - 6.0 * t[k] + 1.5 * t[k] ** 2
    assert (D @ hist)[1] == pytest.approx(qd_true, rel=0.02)
    # exact on constants and ramps whatever the truncation (short window, slow pole)
    D = filtered_derivative_rows(6, 0.001, 0.9, 0.9).numpy()
    h = np.arange(7.0)[::-1] * 0.001 * 3.0 + 5.0          # q = 5 + 3 t, newest first
    assert abs(D[1] @ np.full(7, 5.0)) < 1e-9 and abs(D[2] @ np.full(7, 5.0)) < 1e-6
    assert D[1] @ h == pytest.approx(3.0, rel=1e-9) and abs(D[2] @ h) < 1e-6


def test_feature_maps_shapes_and_constraints():
    h = torch.randn(7, M + 1, dtype=torch.float64)
    assert torch.equal(IdentityR(M)(h), h)
    d = DiagonalR(M)
    with torch.no_grad():
        d.r.copy_(torch.arange(1.0, M + 2, dtype=torch.float64))
    assert torch.allclose(d(h), h * torch.arange(1.0, M + 2, dtype=torch.float64))
    lr = LowRankR(M, rank=2)
    with torch.no_grad():
        lr.w.mul_(7.0)
    assert torch.allclose(lr.matrix().norm(dim=1), torch.ones(2, dtype=torch.float64))
    s = StructuredR(M, dt=0.1)
    assert s.matrix().shape == (3, M + 1) and sum(p.numel() for p in s.parameters()) == 4
    with pytest.raises(ModelError):
        LowRankR(M, rank=M + 1)


def test_transform_and_block_read_the_named_columns():
    X = random_windows(5)
    inp = Transform(Block("theta", LAYOUT), "sin", scale=2.0)
    assert torch.allclose(inp(X), torch.sin(2.0 * X[:, LAYOUT["theta"]]))
    with pytest.raises(ModelError, match="no input block 'beta'"):
        Block("beta", LAYOUT)


def test_rbf_matches_sklearn_kernel():
    from sklearn.gaussian_process.kernels import RBF as SkRBF, ConstantKernel
    X = random_windows(20)
    k = RBF(Concat([Block("alpha", LAYOUT), Block("theta", LAYOUT)]))
    ls = np.linspace(0.5, 2.0, 2 * M + 2)
    with torch.no_grad():
        k.log_lengthscale.copy_(torch.as_tensor(np.log(ls)))
        k.log_outputscale.fill_(math.log(1.7))
    sk = ConstantKernel(1.7**2) * SkRBF(length_scale=ls)
    Xn = X[:, : 2 * M + 2].numpy()
    assert np.allclose(k(X, X).detach().numpy(), sk(Xn), rtol=1e-10)


def test_physics_errors_name_the_term():
    with pytest.raises(ModelError, match="term 1"):
        PhysicalModel.from_toml('target = "theta"\n[[term]]\nfactors = [{var = "theta", fn = "exp"}]')
    with pytest.raises(ModelError, match="order must be"):
        PhysicalModel.from_toml('target = "theta"\n[[term]]\nfactors = [{var = "theta", order = 3}]')
    pm = PhysicalModel.from_toml('target = "theta"\n[[term]]\nfactors = [{var = "beta"}]')
    with pytest.raises(ModelError, match=r"unknown variables \['beta'\] \(term 1"):
        derivative_free_kernel(pm, LAYOUT, 0.01)
    with pytest.raises(ModelError, match="not valid TOML"):
        PhysicalModel.from_toml("target = ")
    with pytest.raises(ModelError, match="needs a physical model"):
        build_kernel("sp", LAYOUT, ["alpha"], [], 0.01)


def test_furuta_pi_kernel_has_the_feature_count_of_design():
    """Explicit features at M = 10: 9 + 55 + 10 + 1 = 75 (second differences of alpha x cos(theta_k),
    squared first differences x sin(2 theta_k), first differences of theta, sin(theta_k)).
    DESIGN.md's 869 (121 + 11 + 11 + 66 x 11) counts the whole history in every factor; the
    factor rules of docs/decisions.md cut it."""
    physics = PhysicalModel.from_toml(FURUTA)
    m = 10
    layout = {"alpha": slice(0, m + 1), "theta": slice(m + 1, 2 * m + 2)}
    k = derivative_free_kernel(physics, layout, 0.01)
    count = 0
    for term in k.parts:
        factors = term.parts if hasattr(term, "parts") else [term]
        n = 1
        for f in factors:
            d = f.inputs.out_dim
            n *= d if f.degree == 1 else math.comb(d + f.degree - 1, f.degree)
        count += n
    assert count == 75
