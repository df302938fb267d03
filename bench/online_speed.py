"""Cost per sample of online GP updates (``dfsb.online.OnlineGP``) against a from-scratch refit.

12-dimensional RBF kernel with fixed ARD lengthscales, noise variance 0.01, inputs uniform in
[-1, 1]^12, smooth targets. For each budget n:
  add          add one sample to n samples (no budget): block Cholesky extension, O(n^2);
  window       window full at n: drop the oldest (rank-one downdate) and add one, O(n^2);
  information  budget full at n: add one, drop argmax diag(K^-1), O(n^2);
  refit        kernel matrix + Cholesky + solve of n samples from scratch, O(n^3);
  sparse_window  the sparse online form (SparseOnlineGP, --sparse-m inducing windows): predict,
               add one, drop the oldest of a window of n, O((p + m)^2) whatever n.
Prints the median microseconds per sample; ``--json`` adds one JSON object as the last line.
One torch thread by default: per-sample updates are many small kernels, and on a shared
machine two OpenMP threads per process make their timings erratic (--threads 0: torch default).

    .venv/bin/python bench/online_speed.py [--json] [--budgets 500 1000 2000] [--reps 40]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import time

import numpy as np
import torch

from dfsb.kernels import RBF as KRBF
from dfsb.kernels import Block
from dfsb.online import OnlineGP, SparseOnlineGP
from dfsb.sparse import SparseGP

DIM = 12
NOISE = 0.01


class RBF:
    """k(a, b) = s^2 exp(-|(a - b) / l|^2 / 2) with fixed ARD lengthscales l."""

    def __init__(self, lengthscales, variance=1.0):
        self.ls = torch.as_tensor(lengthscales, dtype=torch.float64)
        self.variance = variance

    def __call__(self, A, B):
        A, B = A / self.ls, B / self.ls
        d2 = (A * A).sum(1)[:, None] + (B * B).sum(1) - 2.0 * A @ B.T
        return self.variance * torch.exp(-0.5 * d2.clamp(min=0.0))

    def diag(self, A):
        return torch.full((len(A),), self.variance, dtype=torch.float64)


def median_us(step, count):
    """Median wall time of `count` calls step(t), t = 0..count-1, in microseconds."""
    times = []
    for t in range(count):
        t0 = time.perf_counter()
        step(t)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e6


def dfsb_rbf(lengthscales, variance):
    """The same RBF as a dfsb kernel (for the sparse engine)."""
    k = KRBF(Block("x", {"x": slice(0, DIM)}))
    with torch.no_grad():
        k.log_lengthscale.copy_(torch.as_tensor(lengthscales, dtype=torch.float64).log())
        k.log_outputscale.fill_(0.5 * math.log(variance))
    return k


def run(budgets, reps, seed, sparse_m=128):
    rng = np.random.default_rng(seed)
    kernel = RBF(np.linspace(0.8, 2.0, DIM))
    rows = []
    for n in budgets:
        X = torch.from_numpy(rng.uniform(-1.0, 1.0, (n + reps, DIM)))
        y = torch.sin(X @ torch.from_numpy(rng.standard_normal(DIM)) / 2.0)
        Xn, yn = X[n:], y[n:]
        row = {"budget": n}
        gp = OnlineGP(kernel, NOISE, X[:n], y[:n], budget=n + reps)     # room reserved up front
        gp.add(Xn[0], yn[0])
        gp.remove(-1)
        row["add_us"] = median_us(lambda t: gp.add(Xn[t], yn[t]), reps)
        for policy in ("window", "information"):
            gp = OnlineGP(kernel, NOISE, X[:n], y[:n], budget=n, policy=policy)
            row[f"{policy}_us"] = median_us(lambda t: gp.add(Xn[t], yn[t]), reps)
        row["refit_us"] = median_us(lambda t: OnlineGP(kernel, NOISE, X[t:t + n], y[t:t + n]),
                                    max(3, reps // 8))
        row["refit_over_window"] = row["refit_us"] / row["window_us"]
        # the sparse online form (dfsb.online.SparseOnlineGP): same kernel, m inducing windows
        sgp = SparseGP(dfsb_rbf(kernel.ls, kernel.variance), m=min(sparse_m, n), center=False)
        sgp.set_data(X[:n], y[:n])
        sgp.choose_inducing(seed)
        with torch.no_grad():
            sgp.log_noise.fill_(math.log(NOISE))
        sgp.y_scale = torch.ones((), dtype=torch.float64)
        sgp.y = y[:n].clone()
        sgp._stats = sgp._cache = None
        sonline = SparseOnlineGP(sgp, budget=n)
        row["sparse_m"] = sgp.Z.shape[0]
        row["sparse_window_us"] = median_us(lambda t: sonline.update(Xn[t:t + 1], yn[t:t + 1]), reps)
        row["window_over_sparse"] = row["window_us"] / row["sparse_window_us"]
        rows.append(row)
        print(f"n={n:5d}  add {row['add_us']:9.0f} us   window {row['window_us']:9.0f} us   "
              f"information {row['information_us']:9.0f} us   refit {row['refit_us']:9.0f} us   "
              f"refit/window {row['refit_over_window']:5.1f}x   sparse window (m={row['sparse_m']}) "
              f"{row['sparse_window_us']:7.0f} us", flush=True)
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budgets", type=int, nargs="+", default=[500, 1000, 2000])
    parser.add_argument("--reps", type=int, default=40, help="timed samples per configuration")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sparse-m", type=int, default=128, help="inducing windows of the sparse form")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (0: default)")
    parser.add_argument("--json", action="store_true", help="print one JSON object last")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"online GP updates, RBF D={DIM}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, {platform.processor() or platform.machine()}")
    rows = run(args.budgets, args.reps, args.seed, args.sparse_m)
    if args.json:
        print(json.dumps({"bench": "online_speed", "dim": DIM, "reps": args.reps,
                          "threads": torch.get_num_threads(), "torch": torch.__version__,
                          "results": rows}))


if __name__ == "__main__":
    main()
