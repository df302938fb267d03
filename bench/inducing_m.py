"""The number of inducing windows m of the sparse SP across the test beds (issue 14: the CLI's
automatic choice, cli.AUTO_INDUCING): every training window, one fit per m (the RBF guard
on, model.RBF_GUARD), scored
on the bed's test file as ``dfsb evaluate --json`` does (nRMSE, NLPD, 2-sigma coverage), with the
fit's CPU time. One JSON line per (bed, m).

    python bench/inducing_m.py --beds emps,furuta-whirl,arm3-tau2,arm3-tau3 --m 64,128,256 > out.jsonl
"""
import argparse
import json
import time
import warnings

import torch

from dfsb import sparse
from dfsb.evaluation import one_step_scores
from dfsb.model import DynamicsModel
from dfsb.testbeds import PHYSICS_KINDS, make_bed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--beds", default="emps,furuta-whirl,arm3-tau2,arm3-tau3")
    ap.add_argument("--m", default="64,128,256", help="inducing windows, comma-separated")
    ap.add_argument("--kind", default="sp")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-iter", type=int, default=200, help="as dfsb fit's default")
    ap.add_argument("--inducing-first", action="store_true",
                    help="sparse.INDUCING_FIRST on: Z trained with the hyperparameters first")
    ap.add_argument("--start-probe", type=int, default=None, metavar="N",
                    help="sparse.START_PROBE: L-BFGS iterations from each start before ranking")
    ap.add_argument("--inducing-rule", choices=sparse.INDUCING_RULES, default=None,
                    help="sparse.INDUCING_RULE: how SparseGP.fit re-chooses the inducing windows")
    args = ap.parse_args()
    if args.inducing_rule is not None:
        sparse.INDUCING_RULE = args.inducing_rule
    if args.inducing_first:
        sparse.INDUCING_FIRST = True
    if args.start_probe is not None:
        sparse.START_PROBE = args.start_probe
    torch.set_num_threads(1)
    for name in args.beds.split(","):
        bed = make_bed(name, seed=args.seed)
        for m in (int(v) for v in args.m.split(",")):
            model = DynamicsModel.create(args.kind, bed.spec, bed.dt, sparse=m, periodic=bed.periodic,
                                         physics=bed.physics if args.kind in PHYSICS_KINDS else None)
            before = dict(sparse.GRAM_FALLBACKS)
            t0 = time.process_time()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                model.fit(bed.train, max_points=None, max_iter=args.max_iter, seed=args.seed)
                fit_s = time.process_time() - t0
                s = one_step_scores(model, bed.test)
            print(json.dumps({"bed": name, "kind": args.kind, "m": m, "seed": args.seed,
                              "n_train": int(model.gp.X.shape[0]),
                              "fit_cpu_s": round(fit_s, 1), "nrmse": s["nrmse"], "nlpd": s["nlpd"],
                              "coverage_2sigma": s["coverage_2sigma"],
                              "reference_nrmse": s["reference"]["nrmse"],
                              "rbf_guard": model.config.extra.get("rbf_guard"),
                              "inducing_rule": sparse.INDUCING_RULE,
                              "greedy_picks": getattr(model.gp, "greedy_picks", None),
                              "gram_fallbacks": {k: v - before[k]
                                                 for k, v in sparse.GRAM_FALLBACKS.items()}}),
                  flush=True)


if __name__ == "__main__":
    main()
