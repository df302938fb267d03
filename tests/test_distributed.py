"""The Dask map-reduce of the sparse posterior against the single-process result."""

import time

import numpy as np
import pytest
import torch

from dfsb.data import Trajectory, WindowSpec, load_trajectory, save_trajectory
from dfsb.distributed import posterior_from_sums, reduce_files, window_sums
from dfsb.errors import ModelError
from dfsb.model import DynamicsModel
from dfsb.physics import PhysicalModel

PHYS = PhysicalModel.from_toml('target = "u"\n[[term]]\nfactors = [{var = "q", order = 2}]\n'
                               '[[term]]\nfactors = [{var = "q", order = 1, fn = "sign"}]\n'
                               '[[term]]\nfactors = []\n')
SPEC = WindowSpec(task="inverse", target="u", positions=("q",), lags=4)


def logs(tmp_path, count=3):
    paths = []
    for i in range(count):
        rng = np.random.default_rng(i)
        t = np.arange(700 + 150 * i) * 0.01
        u = np.sin((1.1 + 0.2 * i) * t) + 0.4 * np.sin(3.3 * t + i) + 0.02 * rng.normal(size=t.size)
        q = np.cumsum(np.cumsum(u)) * 1e-4
        path = tmp_path / f"log{i}.npz"
        save_trajectory(Trajectory(t=t, columns={"q": q, "u": u}, source=f"log{i}"), path)
        paths.append(str(path))
    return paths


def trained(paths):
    model = DynamicsModel.create("sp", SPEC, 0.01, physics=PHYS, sparse=24)
    model.fit([load_trajectory(paths[0])], max_points=300, max_iter=25)
    return model


def single_process(model, paths):
    """The same posterior from all windows in one SparseGP (hyperparameters, Z, scaling fixed)."""
    w = model.windows([load_trajectory(p) for p in paths], max_points=None)
    return window_sums(model, w.X, w.y), w


def test_local_reduction_equals_the_single_process_sums(tmp_path):
    paths = logs(tmp_path)
    model = trained(paths)
    ref, _ = single_process(model, paths)
    got = reduce_files(model, paths, None, chunk_windows=333)
    assert got["n"] == ref["n"]
    for k in ("yy", "PtP", "Pty", "Psi", "Xi", "b"):
        assert np.allclose(got[k], ref[k], rtol=1e-10, atol=1e-10 * np.abs(ref[k]).max())


def test_dask_two_workers_equal_one_process(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    paths = logs(tmp_path)
    model = trained(paths)
    ref, w = single_process(model, paths)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        t0 = time.perf_counter()
        sums = reduce_files(model, paths, client, chunk_windows=400)
        wall = time.perf_counter() - t0
    print(f"dask reduction on 2 workers: {wall:.2f} s for {sums['n']} windows")
    posterior_from_sums(model, sums)
    dist_mean, dist_var = model.predict(w.X[::7])
    posterior_from_sums(model, ref)
    one_mean, one_var = model.predict(w.X[::7])
    assert torch.allclose(dist_mean, one_mean, rtol=1e-8, atol=1e-8 * float(one_mean.abs().max()))
    assert torch.allclose(dist_var, one_var, rtol=1e-8, atol=1e-12)


def test_the_posterior_from_the_training_sums_is_the_fitted_one(tmp_path):
    paths = logs(tmp_path, 1)
    model = trained(paths)
    w = model.windows([load_trajectory(paths[0])], max_points=300)
    before, _ = model.predict(w.X)
    posterior_from_sums(model, window_sums(model, w.X, w.y))
    after, _ = model.predict(w.X)
    assert torch.allclose(before, after, rtol=1e-9, atol=1e-9 * float(before.abs().max()))


def test_exact_models_are_refused(tmp_path):
    paths = logs(tmp_path, 1)
    model = DynamicsModel.create("np", SPEC, 0.01)
    with pytest.raises(ModelError):
        reduce_files(model, paths)
