"""The fast marginal-likelihood gradient (ExactGP.nll_and_grad) against autograd through Cholesky.

Every model kind and R parametrisation, the blocked sweep with many blocks, the jitter path, a
kernel without a closed form (the generic block route), and the benchmark's output format.
Speed itself is measured in bench/gp_speed.py, not asserted here.
"""

import json
import math
import subprocess
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
import torch

import dfsb.gp
from dfsb.features import R_KINDS
from dfsb.gp import ExactGP, robust_cholesky, row_blocks
from dfsb.kernels import RBF, Block, Concat, Kernel, Poly
from dfsb.physics import MODEL_KINDS, PhysicalModel, build_kernel, lags_needed

ROOT = Path(__file__).resolve().parents[1]
FURUTA = PhysicalModel.from_toml(resources.files("dfsb").joinpath("furuta.toml").read_text())
EMPS = PhysicalModel.load(ROOT / "examples" / "emps" / "emps.toml")


def furuta_windows(n, lags, seed=0):
    """Random-walk alpha/theta histories (newest first), an input u, a Furuta-like target."""
    rng = np.random.default_rng(seed)
    T = n + lags
    alpha = np.cumsum(rng.normal(0, 0.05, T))
    theta = np.cumsum(rng.normal(0, 0.05, T))
    u = rng.normal(size=T)
    idx = np.arange(lags, T)[:, None] - np.arange(lags + 1)[None, :]
    X = np.concatenate([alpha[idx], theta[idx], u[lags:, None]], 1)
    layout = {"alpha": slice(0, lags + 1), "theta": slice(lags + 1, 2 * lags + 2),
              "u": slice(2 * lags + 2, 2 * lags + 3)}
    ad = (X[:, 0] - X[:, 1]) / 0.01
    y = (0.05 * np.sin(X[:, lags + 1]) + 1e-3 * ad * np.cos(X[:, lags + 1]) + 0.01 * X[:, -1]
         + 0.01 * rng.normal(size=n))
    return X, y, layout


def perturb(gp, seed=1, scale=0.3):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in gp.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g, dtype=torch.float64))
    gp._cache = None


def both_gradients(gp):
    """(nll, grad) of the plain autograd path and of the fast path, as numpy."""
    gp.zero_grad(set_to_none=True)
    ref = gp.nll()
    ref.backward()
    g_ref = torch.cat([p.grad.reshape(-1) for p in gp.parameters()]).numpy().copy()
    gp.zero_grad(set_to_none=True)
    fast = gp.nll_and_grad()
    g_fast = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1)
                        for p in gp.parameters()]).numpy().copy()
    return float(ref.detach()), g_ref, float(fast), g_fast


def assert_same(ref, g_ref, fast, g_fast):
    assert abs(fast - ref) <= 1e-10
    # 1e-8 relative per component (scale floor: 1e-6 of the largest component)
    tol = 1e-8 * np.maximum(np.abs(g_ref), 1e-6 * np.abs(g_ref).max())
    worst = np.max(np.abs(g_fast - g_ref) / tol)
    assert worst <= 1.0, f"gradient differs: {worst:.2g} x tolerance"


@pytest.fixture
def small_blocks(monkeypatch):
    """Many row blocks even at small n, so that the blocked sweep is what the tests check."""
    monkeypatch.setattr(dfsb.gp, "BLOCK_ELEMENTS", 1500)


CASES = [(kind, "structured") for kind in MODEL_KINDS] + [
    (kind, r) for kind in ("np", "sp") for r in R_KINDS if r != "structured"]


@pytest.mark.parametrize("kind,r_kind", CASES)
def test_fast_gradient_equals_autograd_through_cholesky(kind, r_kind, small_blocks):
    lags = lags_needed(kind, 10)
    X, y, layout = furuta_windows(120, lags)
    assert len(row_blocks(120)) > 5
    k = build_kernel(kind, layout, ["alpha", "theta"], ["u"], 0.01, physics=FURUTA,
                     r_kind=r_kind, lags=10)
    gp = ExactGP(k)
    gp.set_data(X, y)
    k.init_from_data(gp.X)
    perturb(gp)
    assert_same(*both_gradients(gp))


def test_fast_gradient_on_emps_physics_with_constant_and_sign(small_blocks):
    """The EMPS model: sign of the differenced history (Difference + Transform) and an offset."""
    rng = np.random.default_rng(2)
    q = np.cumsum(rng.normal(0, 0.01, 140))
    idx = np.arange(10, 140)[:, None] - np.arange(11)[None, :]
    X = q[idx]
    y = 3.0 * (X[:, 0] - X[:, 1]) + 0.2 * np.sign(X[:, 0] - X[:, 1]) + 0.01 * rng.normal(size=130)
    k = build_kernel("sp", {"qm": slice(0, 11)}, ["qm"], [], 0.001, physics=EMPS, lags=10)
    gp = ExactGP(k)
    gp.set_data(X, y)
    k.init_from_data(gp.X)
    perturb(gp, seed=3)
    assert_same(*both_gradients(gp))


SUMS = PhysicalModel.from_toml("""
target = "theta"
[[term]]
factors = [{var = ["alpha", "theta"], fn = "cos"}]
[[term]]
factors = [{var = ["alpha", "theta"], coef = [1, -2], order = 2}, {var = "theta", fn = "sin"}]
[[term]]
factors = [{var = ["theta", "alpha"], coef = [-1, 1], order = 1, fn = "sign", power = 2}]
""")


@pytest.mark.parametrize("kind", ["pi", "sp", "pi-der", "sp-der"])
def test_fast_gradient_on_sums_of_positions(kind, small_blocks):
    """Factors of sum_i c_i q_i (LinearCombination, and phi's summed derivatives)."""
    lags = lags_needed(kind, 6)
    X, y, layout = furuta_windows(110, lags, seed=5)
    k = build_kernel(kind, layout, ["alpha", "theta"], ["u"], 0.01, physics=SUMS, lags=6)
    gp = ExactGP(k)
    gp.set_data(X, y)
    k.init_from_data(gp.X)
    perturb(gp, seed=6)
    assert_same(*both_gradients(gp))


class Periodic(Kernel):
    """A kernel with no closed-form gram term: exercises the generic (autograd per block) route."""

    def __init__(self, inputs):
        super().__init__()
        self.inputs = inputs
        self.log_period = torch.nn.Parameter(torch.tensor(0.3, dtype=torch.float64))

    def forward(self, A, B):
        d = self.inputs(A)[:, None, :] - self.inputs(B)[None, :, :]
        return torch.exp(-2 * torch.sin(math.pi * d / self.log_period.exp()).pow(2).sum(-1))

    def diag(self, A):
        return torch.ones(A.shape[0], dtype=torch.float64)


def test_generic_kernel_route(small_blocks):
    X, y, layout = furuta_windows(100, 4)
    lay = {"alpha": layout["alpha"], "theta": layout["theta"]}
    k = Periodic(Block("theta", lay)) * Poly(Block("alpha", lay)) + RBF(Concat([Block("alpha", lay)]))
    gp = ExactGP(k)
    gp.set_data(X, y)
    k.init_from_data(gp.X)
    assert_same(*both_gradients(gp))


def test_jitter_enters_value_and_gradient(small_blocks, monkeypatch):
    """A failed first factorisation: K is rebuilt, and the jitter (a multiple of the mean
    diagonal, so a function of the hyperparameters) is in the value and the gradient."""
    monkeypatch.setattr(dfsb.gp, "JITTERS", (-1.0, 1e-2))   # the first try cannot succeed
    X, y, layout = furuta_windows(100, 10)
    k = build_kernel("sp", layout, ["alpha", "theta"], ["u"], 0.01, physics=FURUTA, lags=10)
    gp = ExactGP(k)
    gp.set_data(X, y)
    k.init_from_data(gp.X)
    perturb(gp, seed=4)
    with torch.no_grad():
        K = k(gp.X, gp.X) + gp.log_noise.exp() * torch.eye(100, dtype=torch.float64)
    assert robust_cholesky(K)[1] == 1e-2
    assert_same(*both_gradients(gp))


@pytest.mark.parametrize("physics", ["furuta", "sums"])
def test_fast_gradient_matches_central_differences(physics):
    X, y, layout = furuta_windows(60, 4)
    k = build_kernel("sp", layout, ["alpha", "theta"], ["u"], 0.01,
                     physics={"furuta": FURUTA, "sums": SUMS}[physics], lags=4)
    gp = ExactGP(k)
    gp.set_data(X, y)
    k.init_from_data(gp.X)
    v = gp._vector()
    gp._assign(v)
    gp.zero_grad(set_to_none=True)
    gp.nll_and_grad()
    grad = torch.cat([p.grad.reshape(-1) for p in gp.parameters()]).numpy()
    h, fd = 1e-6, np.empty_like(v)
    for i in range(len(v)):
        e = np.zeros_like(v)
        e[i] = h
        gp._assign(v + e)
        fp = float(gp.nll_and_grad())
        gp._assign(v - e)
        fm = float(gp.nll_and_grad())
        fd[i] = (fp - fm) / (2 * h)
    assert np.allclose(grad, fd, rtol=1e-5, atol=1e-7)


def test_cholesky_reads_only_the_lower_triangle():
    """nll_and_grad leaves garbage above the diagonal of the factored buffer: torch must ignore it."""
    g = torch.Generator().manual_seed(0)
    A = torch.randn(64, 64, generator=g, dtype=torch.float64)
    S = A @ A.T + 64 * torch.eye(64, dtype=torch.float64)
    B = S.clone()
    B[torch.ones(64, 64, dtype=torch.bool).triu(1)] = float("nan")
    L = B.T.contiguous().T                   # the same matrix, column-major like buffer.mT
    torch.linalg.cholesky_ex(L, out=(L, torch.empty((), dtype=torch.int32)))
    assert torch.allclose(L, torch.linalg.cholesky(S), rtol=1e-12, atol=1e-12)
    torch.cholesky_inverse(L, out=L)
    assert torch.allclose(L, torch.linalg.inv(S), rtol=1e-10, atol=1e-12)


def test_fit_uses_the_fast_path(monkeypatch):
    X, y, layout = furuta_windows(80, 4)
    k = build_kernel("sp", layout, ["alpha", "theta"], ["u"], 0.01, physics=FURUTA, lags=4)
    gp = ExactGP(k)

    def no_autograd(self):
        raise AssertionError("fit must not backpropagate through the Cholesky")
    monkeypatch.setattr(ExactGP, "nll", no_autograd)
    report = gp.fit(X, y, max_iter=10)
    assert math.isfinite(report.nll) and report.evaluations > 1
    monkeypatch.undo()
    assert float(gp.nll().detach()) == pytest.approx(report.nll, abs=1e-10)


def test_bench_script_prints_one_json_line(tmp_path):
    table = tmp_path / "t.md"
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "gp_speed.py"), "--n", "150",
                          "--repeats", "1", "--slow-repeats", "1", "--no-gpytorch", "--json",
                          "--table", str(table)], capture_output=True, text=True, check=True)
    row = json.loads(out.stdout.strip().splitlines()[-1])
    for key in ("n", "dfsb_s", "bound_s", "gpytorch_s", "autograd_s", "threads"):
        assert key in row
    assert row["n"] == 150 and row["gpytorch_s"] is None
    assert row["autograd_nll_diff"] < 1e-10
    assert "| 150 |" in table.read_text()
