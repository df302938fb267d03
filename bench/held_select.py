"""The exact SP's stage-2 modes chosen by the held-out designs instead of the likelihood (issue 11
item 4, "more data never hurts" on EMPS; docs/decisions.md, "Held-out choice of the exact SP's
mode (session 9, heldsel)").

    python bench/held_select.py --bed emps --n 1000,1250,1500,2000 --starts 3 > modes.jsonl
    python bench/held_select.py --quick --bed arm3-tau1,arm3-tau2,arm3-tau3,furuta-whirl \
        --n 500 --max-iter 80 > beds.jsonl
    python bench/held_select.py --rules modes.jsonl
    python bench/held_select.py --twins --bed emps

Per N windows (seed 0): stage 1 (PI) once as the library fits it; then stage 2 from the
library's start for both posteriors, "joint" and "residual" (``ExactGP.sp_posterior``), each
from `--starts` starts (start 0 and the perturbed restarts of ``gp.lbfgs_restarts``, the same
draws), each start's end kept as a mode. Per mode: the penalised NLL/n it ended at, its
held-out RMSE h_d on the calibration's designs (``calibration.design_folds``: the last fifth in
time / another recording, and the range edges; conditioned on the rest with the fitted
hyperparameters, ``calibration.held_out_predictions``), the noise ratio s_PI^2 / s^2 of the
"auto" rule, and its test nRMSE (``one_step_scores``, the means only); the PI part (stage 1's
kernel and noise) the same. One JSON line per N; `--rules` reads such lines and prints the
choice of each selection rule (``RULES``).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
import warnings

import numpy as np
import torch

from dfsb import calibration as cal
from dfsb import gp as gpmod
from dfsb.evaluation import one_step_scores
from dfsb.gp import JOINT_NOISE_RATIO, ExactGP
from dfsb.model import GUARD_TOLERANCE, DynamicsModel
from dfsb.testbeds import make_bed


def per_start(ends: list):
    """``gp.lbfgs_restarts`` run one start at a time (the same perturbed starts), each start's
    end (loss, vector) appended to ``ends``; the best is assigned, as the library does."""
    original = gpmod.lbfgs_restarts

    def run(module, objective, start, bounds, *, restarts, seed, **kw):
        rng = np.random.default_rng(seed)
        best = None
        for r in range(restarts + 1):
            v0 = start if r == 0 else start + rng.normal(0.0, 1.0, start.shape)
            out = original(module, objective, v0, bounds, restarts=0, seed=seed, **kw)
            ends.append((out[0], module._vector()))
            if best is None or out[0] < best[0][0]:
                best = (out, module._vector())
        module._assign(best[1])
        return best[0]
    return original, run


def held_out_rmse(gp, designs) -> dict:
    """Held-out RMSE (target units) of ``gp`` per design."""
    out = {}
    with torch.no_grad():
        for name, (folds, _how) in designs.items():
            if folds:
                err = [(y - m).cpu().numpy() for y, m, _ in cal.held_out_predictions(gp, folds)]
                out[name] = float(np.sqrt(np.mean(np.concatenate(err) ** 2)))
    return out


def physics_part(gp: ExactGP, log_noise: float) -> ExactGP:
    """The PI model of an SP's stage 1: its physics kernel and noise on the same windows."""
    pi = ExactGP(copy.deepcopy(gp.kernel.physics), center=gp.center)
    pi.X, pi.y, pi.y_mean, pi.y_scale = gp.X, gp.y, gp.y_mean, gp.y_scale
    with torch.no_grad():
        pi.log_noise.fill_(log_noise)
    return pi


def score(model, gp, test) -> float:
    model.gp = gp
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return float(one_step_scores(model, test, calibrated=False)["nrmse"])


def interleaved(origin: np.ndarray, span: int, every: int = 5) -> dict:
    """A design the library does not use: every ``every``-th window in time held out, the rest
    (less the windows within a span of one) conditioned on: interpolation between training
    windows, the one a test file that repeats the training trajectory rewards."""
    held = np.argsort(origin[:, 1], kind="stable")[::every]
    return {"interleaved": ([cal.fold_with_gap(held, origin, span)], f"every {every}th window")}


def modes_at(bed, n: int, starts: int, seed: int, max_iter: int,
             with_interleaved: bool = False) -> dict:
    model = DynamicsModel.create("sp", bed.spec, bed.dt, physics=bed.physics, periodic=bed.periodic)
    w = model.windows(bed.train, max_points=n)
    gp = model.gp
    X = model.prepare(w.X)
    y = np.asarray(w.y, dtype=np.float64)
    torch.manual_seed(seed)
    t0 = time.process_time()
    gp.set_data(X, y)
    gp.kernel.init_from_data(gp.X)
    with torch.no_grad():
        gp.log_noise.fill_(math.log(0.01))
        gp.physics_log_noise.fill_(math.nan)
    first = gp._fit_physics_first(X, y, max_iter, 0, seed, None, residual=False)
    stage1_s = time.process_time() - t0
    state0 = copy.deepcopy(gp.state_dict())
    pi_noise = float(state0["log_noise"])
    designs = cal.design_folds(gp, w.origin, *model._fold_span_columns())
    extra = interleaved(w.origin, model._fold_span_columns()[0]) if with_interleaved else {}
    pi = physics_part(gp, pi_noise)
    out = {"n": n, "stage1_cpu_s": stage1_s, "pi": {"held_out": held_out_rmse(pi, designs),
                                                    "nrmse": score(model, pi, bed.test),
                                                    **held_out_rmse(pi, extra)},
           "modes": []}
    for posterior in ("joint", "residual"):
        gp.load_state_dict(state0)
        if posterior == "residual":
            with torch.no_grad():
                gp.physics_log_noise.fill_(pi_noise)
        gp._cache = None
        ends = []
        original, run = per_start(ends)
        gpmod.lbfgs_restarts = run
        t1 = time.process_time()
        try:
            gp._train(first, max_iter, starts - 1, seed, None)
        finally:
            gpmod.lbfgs_restarts = original
        out[f"{posterior}_cpu_s"] = time.process_time() - t1
        for r, (loss, v) in enumerate(ends):
            gp._assign(v)
            gp.zero_grad(set_to_none=True)
            mode = copy.deepcopy(gp)
            out["modes"].append({
                "posterior": posterior, "start": r, "loss": float(loss),
                "noise_ratio": math.exp(pi_noise - float(mode.log_noise.detach())),
                "rbf": {k: np.round(t.detach().reshape(-1).numpy(), 2).tolist()
                        for k, t in mode.kernel.nonparametric.named_parameters()},
                "held_out": held_out_rmse(mode, designs), "nrmse": score(model, mode, bed.test),
                **held_out_rmse(mode, extra)})
            print(json.dumps({"n": n, **out["modes"][-1]}), file=sys.stderr, flush=True)
    return out


# ---------------------------------------------------------------- the selection rules
def guarded(mode: dict, pi: dict) -> dict:
    """The RBF guard: PI where the mode's held-out RMSE is above GUARD_TOLERANCE x PI's on a
    design."""
    ok = all(mode["held_out"][d] <= GUARD_TOLERANCE * pi["held_out"][d] for d in pi["held_out"])
    return mode if ok else {**pi, "posterior": "pi", "start": "-"}


def held_score(mode: dict) -> float:
    """sum_d log h_d: the geometric mean of the held-out RMSE over the designs."""
    return sum(math.log(h) for h in mode["held_out"].values())


def auto(modes: list) -> dict:
    """``ExactGP._fit_auto`` on these modes: the joint stage's best loss if its noise ratio is
    >= JOINT_NOISE_RATIO, else the residual stage's best loss."""
    def best(post):
        return min((m for m in modes if m["posterior"] == post), key=lambda m: m["loss"])
    joint = best("joint")
    return joint if joint["noise_ratio"] >= JOINT_NOISE_RATIO else best("residual")


def rules(line: dict) -> dict:
    """L: today's default (start 0 of each posterior); A: L guarded; H: the least held-out score
    over every mode, guarded; Ha: the same over the starts of L's posterior; B: the library
    with the stage-2 restarts (``auto`` over every start), ranked by the likelihood; I (where
    measured, ``--interleaved``; a check, not a candidate): the least interleaved RMSE."""
    modes, pi = line["modes"], line["pi"]
    default = auto([m for m in modes if m["start"] == 0])
    same = [m for m in modes if m["posterior"] == default["posterior"]]
    return {"L": default, "A": guarded(default, pi),
            "H": guarded(min(modes, key=held_score), pi),
            "Ha": guarded(min(same, key=held_score), pi), "B": auto(modes),
            **({"I": min(modes, key=lambda m: m["interleaved"])} if "interleaved" in pi else {})}


RULES = ("L", "A", "H", "Ha", "B", "I")


def twins(bed) -> dict:
    """RMS difference, sample by sample, between the test file and the (first) training file,
    against the test file's own spread: each position and the target."""
    train, test = bed.train[0], bed.test
    n = min(len(train), len(test))
    out = {}
    for name in (*bed.spec.positions, bed.spec.target):
        a, b = train.column(name)[:n], test.column(name)[:n]
        out[name] = {"rms_difference": float(np.sqrt(np.mean((a - b) ** 2))),
                     "test_std": float(np.std(b))}
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bed", default="emps", help="test beds, comma-separated (dfsb.testbeds.BEDS)")
    p.add_argument("--quick", action="store_true", help="the quick beds (the arm and Furuta)")
    p.add_argument("--n", default="1000,1250,1500,2000")
    p.add_argument("--starts", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-iter", type=int, default=200)
    p.add_argument("--rules", help="a JSONL file written by this script: print each rule's choice")
    p.add_argument("--interleaved", action="store_true",
                   help="also the held-out RMSE of every 5th window (``interleaved``; rule I)")
    p.add_argument("--twins", action="store_true",
                   help="only how far the test file lies from the training file, sample by sample")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    if a.rules:
        for text in open(a.rules):
            line = json.loads(text)
            picks = rules(line)
            print(line.get("bed", ""), line["n"],
                  " ".join(f"{k}={v['posterior']}/{v['start']}:{v['nrmse']:.4f}"
                           for k, v in picks.items()), f"pi={line['pi']['nrmse']:.4f}")
        return
    for name in a.bed.split(","):
        bed = make_bed(name, seed=a.seed, quick=a.quick)
        if a.twins:
            print(json.dumps({"bed": name, "twins": twins(bed)}))
            continue
        for n in (int(s) for s in a.n.split(",")):
            line = modes_at(bed, n, a.starts, a.seed, a.max_iter, a.interleaved)
            print(json.dumps({"bed": name, **line}), flush=True)


if __name__ == "__main__":
    main()
