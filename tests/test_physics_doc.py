"""docs/physics.md stays true: its examples parse and build kernels, every key and fn is on it,
the shipped files it quotes are quoted verbatim, and the code cites the page."""

import re
from pathlib import Path

import pytest
import torch

import dfsb.physics
from dfsb.data import WindowSpec
from dfsb.kernels import TRANSFORMS
from dfsb.physics import FACTOR_KEYS, PhysicalModel, build_kernel, lags_needed

ROOT = Path(__file__).resolve().parents[1]
PAGE = (ROOT / "docs" / "physics.md").read_text()
EXAMPLES = re.findall(r"```toml\n(.*?)```", PAGE, flags=re.S)


def test_the_page_names_every_key_and_transform():
    for key in (*FACTOR_KEYS, "target", "[[term]]", "factors", "name"):
        assert f"`{key}`" in PAGE, key
    for fn in TRANSFORMS:
        assert f"`{fn}`" in PAGE, fn


def test_physics_module_cites_the_page():
    assert "docs/physics.md" in dfsb.physics.__doc__
    assert "DESIGN.md" not in dfsb.physics.__doc__


@pytest.mark.parametrize("kind", ["pi", "sp", "pi-der"])
@pytest.mark.parametrize("index", range(3))
def test_each_example_builds_a_psd_kernel(index, kind):
    assert len(EXAMPLES) == 3
    model = PhysicalModel.from_toml(EXAMPLES[index], f"docs/physics.md example {index + 1}")
    positions = sorted(model.variables())
    inverse = model.target not in positions
    spec = WindowSpec(task="inverse" if inverse else "forward", target=model.target,
                      positions=positions, lags=lags_needed(kind, 4))
    kernel = build_kernel(kind, spec.layout, spec.positions, (), 0.01, physics=model,
                          lags=spec.lags)
    X = torch.randn(30, spec.dim, generator=torch.Generator().manual_seed(index),
                    dtype=torch.float64).cumsum(1) * 0.1
    with torch.no_grad():
        K = kernel(X, X)
    assert torch.allclose(K, K.T)
    assert torch.linalg.eigvalsh(K).min() > -1e-8 * K.diagonal().max()


@pytest.mark.parametrize("index, path", [(0, "src/dfsb/furuta.toml"),
                                         (1, "examples/emps/emps.toml")])
def test_quoted_files_are_quoted_verbatim(index, path):
    body = [line for line in (ROOT / path).read_text().splitlines()
            if line.strip() and not line.startswith("#")]
    assert body == [line for line in EXAMPLES[index].splitlines() if line.strip()]


def _one_factor_kernel(factor: str):
    model = PhysicalModel.from_toml(f'target = "y"\n[[term]]\nfactors = [{factor}]\n')
    spec = WindowSpec(task="inverse", target="y", positions=["q"], lags=5)
    return dfsb.physics.derivative_free_kernel(model, spec.layout, 0.01), spec


@pytest.mark.parametrize("factor, change, invariant", [
    # what the page says each factor reads: velocity kernels ignore the level, acceleration
    # kernels a ramp, a transformed position everything but q_k; a position kernel sees all
    ('{var = "q", order = 1}', "level", True),
    ('{var = "q", order = 2}', "ramp", True),
    ('{var = "q", order = 1}', "ramp", False),
    ('{var = "q", fn = "cos"}', "older", True),
    ('{var = "q"}', "level", False),
    ('{var = "q", order = 1, fn = "sign"}', "level", True),
])
def test_the_page_says_what_each_factor_reads(factor, change, invariant):
    kernel, spec = _one_factor_kernel(factor)
    g = torch.Generator().manual_seed(0)
    A = torch.randn(6, spec.dim, generator=g, dtype=torch.float64)
    B = A.clone()
    j = torch.arange(spec.dim, dtype=torch.float64)   # newest first: column 0 is q_k
    if change == "level":
        B += 0.7
    elif change == "ramp":
        B += 0.7 - 0.3 * j
    else:
        B[:, 1:] += torch.randn(6, spec.dim - 1, generator=g, dtype=torch.float64)
    with torch.no_grad():
        same = torch.allclose(kernel(A, A), kernel(B, B), rtol=1e-9, atol=1e-9)
    assert same == invariant
