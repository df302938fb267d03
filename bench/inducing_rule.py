"""Where the inducing windows' rule moves the sparse fit's test error (session 11, greedyz).

On bench/sparse_speed.py's data (--n 10000 training windows of the 22-input random walk, 2000
test windows that continue it off the training region), SparseGP.fit's path taken apart: its first
L-BFGS run (reselect=False), then the re-selection at the trained hyperparameters by each rule,
each scored at the first run's hyperparameters and after the fit's short second run (max(10,
max_iter // 4) iterations from there, as SparseGP.fit does): "kmeans++" with the fit's seed (the
default fit, to the digit), k-means++ draws with --draws more seeds, "greedy+fill"
(sparse.greedy_variance filled up to m by k-means++: the "greedy-variance" rule) and
"greedy-only" (its windows alone, fewer than m where its residual vanished). "by_bound": the
candidate among greedy+fill and the k-means++ draws with the lowest bound after the second run
(candidate B of issue 14, item 3). One JSON line.

    python bench/inducing_rule.py --seed 1 --m 256 [--draws 2]
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from gp_speed import history_data  # noqa: E402

from dfsb.kernels import RBF, Block  # noqa: E402
from dfsb.sparse import SparseGP, greedy_variance, select_inducing  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--m", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-iter", type=int, default=100, help="as bench/sparse_speed.py's")
    ap.add_argument("--draws", type=int, default=2, help="k-means++ draws beyond the fit's seed")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    X, y, Xt = history_data(args.n, seed=args.seed, test=2000)
    _, yt_all, _ = history_data(args.n + 2000, seed=args.seed, test=0)
    yt = yt_all[args.n:]
    X, y, Xt = torch.tensor(X), torch.tensor(y), torch.tensor(Xt)
    gp = SparseGP(RBF(Block("x", {"x": slice(0, X.shape[1])})), m=args.m, center=True)
    rep = gp.fit(X, y, max_iter=args.max_iter, seed=args.seed, reselect=False)
    first = gp._point()

    def rmse():
        mean, _ = gp.predict(Xt, with_var=False)
        return float(np.sqrt(np.mean((mean.numpy() - yt) ** 2)))

    idx, resid = greedy_variance(gp.rbf, gp.X, args.m)
    cands = {"kmeans++": select_inducing(gp.rbf, gp.X, args.m, args.seed)}
    for s in range(1, args.draws + 1):
        cands[f"kmeans++ seed+{s}"] = select_inducing(gp.rbf, gp.X, args.m, args.seed + s)
    cands["greedy+fill"] = (select_inducing(gp.rbf, gp.X, args.m, args.seed, start=idx.tolist())
                            if len(idx) < args.m else idx)
    cands["greedy-only"] = idx
    out = {"seed": args.seed, "m": args.m, "greedy_picks": len(idx),
           "first": {"rmse": rmse(), "nll": rep.nll}}
    for name, ids in cands.items():
        gp._restore(first)
        gp.set_inducing(gp.X[ids])
        with torch.no_grad():
            at_first = float(gp.nll_and_grad())
        row = {"windows": len(ids), "at_first_rmse": rmse(), "at_first_nll": at_first,
               "trace_over_n": float(_trace(gp)) / gp.X.shape[0]}
        second = gp._minimise(max(10, args.max_iter // 4), 0, args.seed, None)
        row.update(rmse=rmse(), nll=second.nll,
                   log_lengthscale=[round(v, 2) for v in gp.rbf.log_lengthscale.tolist()],
                   log_outputscale=round(float(gp.rbf.log_outputscale), 2),
                   log_noise=round(float(gp.log_noise), 2))
        out[name] = row
    pool = [k for k in cands if k != "greedy-only"]
    best = min(pool, key=lambda k: out[k]["nll"])
    out["by_bound"] = {"choice": best, "rmse": out[best]["rmse"], "nll": out[best]["nll"]}
    print(json.dumps(out), flush=True)


@torch.no_grad()
def _trace(gp):
    """tr(K_ff - Q_ff) / s_f^2 at the current windows and hyperparameters (the jittered K_uu)."""
    _, Luu = gp._kuu(gp.Z)
    V = torch.linalg.solve_triangular(Luu, gp.rbf(gp.Z, gp.X), upper=False)
    return gp.X.shape[0] - float((V * V).sum() / (2 * gp.rbf.log_outputscale).exp())


if __name__ == "__main__":
    main()
