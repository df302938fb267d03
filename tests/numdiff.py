"""Central differences over a model's L-BFGS parameter vector (the outside fact gradients are
checked against): d f / d v_i ~ (f(v + h e_i) - f(v - h e_i)) / 2h."""

from __future__ import annotations

import numpy as np


def central_differences(module, f, indices=None, h: float = 1e-6) -> np.ndarray:
    """Central differences of the scalar ``f()`` with respect to ``module._vector()`` entries
    ``indices`` (all by default), each set through ``module._assign``; the vector is restored."""
    v0 = module._vector()
    indices = range(len(v0)) if indices is None else indices
    out = []
    for i in indices:
        e = np.zeros_like(v0)
        e[i] = h
        module._assign(v0 + e)
        fp = float(f())
        module._assign(v0 - e)
        fm = float(f())
        out.append((fp - fm) / (2 * h))
    module._assign(v0)
    return np.asarray(out)
