"""A fit over many files as a map-reduce on Dask (issue 14, "beyond one machine").

With the hyperparameters and inducing windows fixed, the sparse SP sees the data only through
sums over samples (dfsb.sparse, module doc):

    n, y^T y, phi0^T phi0, phi0^T y, K_uf K_fu, K_uf phi0, K_uf y        (y standardised)

so each worker reduces its chunks of files to these (p + m)-sized sums, the sums are added, and
the posterior (weights for prediction, CompiledMean and rollouts) follows from them exactly as
from one process: `posterior_from_sums`. One reduction runs at fixed hyperparameters: the
model is first trained (`dfsb fit --sparse M`) on a subset of windows that fits one machine
(e.g. evenly spread over the files), then its posterior is recomputed from every window of
every file (docs/decisions.md, ## sparse). Dask over Ray: Dask's `distributed` runs the same
code on a laptop (LocalCluster), an SSH/Kubernetes/HPC cluster (dask-jobqueue), and it is
already a dependency of the scientific Python stack users have; its futures and `client.map`
are all a reduction of numpy sums needs, where Ray would add a second scheduler and object store.

    from dask.distributed import Client, LocalCluster
    with Client(LocalCluster(n_workers=2, threads_per_worker=1, processes=True)) as client:
        sums = reduce_files(model, ["log1.npz", "log2.npz"], client, chunk_windows=20000)
    posterior_from_sums(model, sums)
"""

from __future__ import annotations

from typing import Sequence

import torch

from .errors import ModelError

KEYS = ("n", "yy", "PtP", "Pty", "Psi", "Xi", "b")


def _check(model):
    from .sparse import SparseGP
    if not isinstance(model.gp, SparseGP) or model.gp.method != "titsias":
        raise ModelError("a distributed reduction needs a sparse model with the Titsias bound "
                         "(fit --sparse M)")
    if model.gp.Z.shape[0] == 0 and model.gp.rbf is not None:
        raise ModelError("the sparse model has no inducing windows: fit it first")


@torch.no_grad()
def window_sums(model, X, y) -> dict:
    """The sums of one chunk of windows X (k, D) (raw, as `model.windows` gives them) and
    targets y (k,), in the model's standardised units."""
    gp = model.gp
    X = model.prepare(X)
    y = gp.standardise(X, y)
    Phi = gp.primal.features(X)
    out = {"n": int(X.shape[0]), "yy": float(y @ y), "PtP": Phi.T @ Phi, "Pty": Phi.T @ y}
    if gp.rbf is not None:
        Kuf = gp.rbf(gp.Z, X)
        out.update(Psi=Kuf @ Kuf.T, Xi=Kuf @ Phi, b=Kuf @ y)
    return {k: (v.numpy() if torch.is_tensor(v) else v) for k, v in out.items()}


def add_sums(parts: Sequence[dict]) -> dict:
    """Sum of several chunks' sums (the reduce step)."""
    parts = list(parts)
    return {k: sum(p[k] for p in parts) for k in parts[0]}


def chunk_sums(model, path: str, start: int, stop: int) -> dict:
    """The map step: windows [start, stop) of one file (run on a worker)."""
    torch.set_num_threads(1)
    traj = _load(model, path)
    w = model.windows([traj], max_points=None)
    return window_sums(model, w.X[start:stop], w.y[start:stop])


def _load(model, path):
    from .data import load_trajectory
    spec = model.spec
    return load_trajectory(path, required=(*spec.positions, *spec.inputs, spec.target))


def file_chunks(model, paths: Sequence[str], chunk_windows: int) -> list[tuple[str, int, int]]:
    """(path, start, stop) chunks of at most `chunk_windows` windows covering every file."""
    if chunk_windows < 1:
        raise ModelError(f"chunk_windows must be >= 1, got {chunk_windows}")
    out = []
    for path in paths:
        traj = _load(model, path)
        n = max(0, len(traj) - 1 - model.spec.first_step)
        out += [(str(path), s, min(n, s + chunk_windows)) for s in range(0, n, chunk_windows)]
    return out


def reduce_files(model, paths: Sequence[str], client=None, *, chunk_windows: int = 20000) -> dict:
    """Sums over every window of every file: one task per chunk on the Dask `client` (or here,
    in this process, when `client` is None), then added on the workers by a tree of
    pairwise reductions."""
    _check(model)
    chunks = file_chunks(model, paths, chunk_windows)
    if not chunks:
        raise ModelError("no windows in the given files")
    if client is None:
        return add_sums(chunk_sums(model, *c) for c in chunks)
    remote = client.scatter(model, broadcast=True)
    futures = [client.submit(chunk_sums, remote, *c, pure=False) for c in chunks]
    while len(futures) > 1:                       # pairwise tree reduction on the workers
        futures = [client.submit(add_sums, futures[i:i + 2], pure=False) if i + 1 < len(futures)
                   else futures[i] for i in range(0, len(futures), 2)]
    return futures[0].result()


@torch.no_grad()
def posterior_from_sums(model, sums: dict) -> None:
    """Set the model's posterior (prediction, CompiledMean) from reduced sums, in place.

    Prediction then reflects every summed window; the model's stored training windows (the
    subset its hyperparameters were trained on) stay as they are.
    """
    _check(model)
    gp = model.gp
    t = {k: (torch.as_tensor(v, dtype=torch.float64) if k != "n" else int(v)) for k, v in sums.items()}
    gp._cache = gp.posterior(t)
