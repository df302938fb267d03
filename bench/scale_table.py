"""Issue 14's scale table: fit time, peak memory and test scores from 2000 windows to 10^5.

Each row runs in its own child process (`--row JSON`), so its peak RSS (getrusage(RUSAGE_SELF)
.ru_maxrss of the child: after the fit, and after fit + scoring) is that row's alone; one torch
thread. Rows:

  dfsb       `dfsb fit ARGS --threads 1` in the child (dfsb.cli.main: what a user runs, its
             defaults), then `evaluate_file` on the test file: nRMSE, the reference's nRMSE
             (training mean for an inverse model, constant velocity for a forward one), NLPD and
             2-sigma coverage of the calibrated predictive. Fit seconds: the model's report
             (training, as `dfsb fit` prints it), the wall time of the whole command and its
             CPU time (process_time: what the load of a shared machine leaves alone); the
             evaluations that took the bound's Gram route (sparse.GRAM_FALLBACKS, all fits of
             the command: physics stage, guards).
  gpytorch   GPyTorch SGPR (bench/sparse_speed.py: `gpytorch_sgpr`, `train_gpytorch`) with the
             ARD RBF of a fitted dfsb np model (`--r identity`: the RBF on the raw window inputs,
             which SGPR's RBFKernel(ard_num_dims) is) on the same windows (that model's
             `windows` and `prepare`, the same --max-points), from the data-based start that
             dfsb's SparseGP.fit also begins from (kernel.init_from_data, noise variance 0.01,
             m k-means++ inducing windows at that start, seed 0), trained by torch L-BFGS
             (strong Wolfe, 100 iterations as bench/sparse_speed.py, inducing points trained:
             GPyTorch's default). Per evaluation: one bound + gradient of each engine at that start
             (median of 3, interleaved; both bounds -F/n there, to check that the two engines
             hold the same model). Scores as above; GPyTorch's predictive as shipped (its
             sgpr_diagonal_correction on), the Titsias mean's nRMSE beside it. Fit seconds:
             the start and the inducing draw (``start_s``: the same work dfsb's fit timer
             counts for its data-based start; outside the timer before session 16) plus the
             L-BFGS training (``train_s``); ``cpu_s``: their CPU seconds (process_time);
             ``"iter": 0`` in the row: the start's seconds alone.

With `--z-trained`, each sparse np row also runs with its inducing windows trained (`dfsb fit
--optimise-inducing`, as SGPR trains its own), GPyTorch's fit seconds over its own beside it.

Beds: EMPS (train DATA_EMPS.mat, test DATA_EMPS_PULSES.mat, examples/emps/emps.toml, the
README's `dfsb fit` settings) at n = 2000 and 8400 evenly spread windows and every window: exact
SP (2000 only), sparse SP as `dfsb fit` does at that n (m = cli.AUTO_INDUCING), sparse np (same
m), GPyTorch. Plant: `dfsb simulate --excitation sin --duration 60 / 720 --seed 0` (8389 /
100,789 windows), tested on `--duration 60 --seed 1`, the Furuta SP of src/dfsb/furuta.toml
(lags 10, input u, theta periodic): sparse SP default, sparse np, GPyTorch. The plant files are
simulated into OUT/data when missing. Writes OUT/rows.jsonl (one JSON per row, with the load
average before it) and OUT/table.md.

    OMP_NUM_THREADS=1 python bench/scale_table.py --out DIR [--beds emps,plant] [--skip-exact]
        [--structured-np] [--only LABEL,...]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
EMPS_DIR = ROOT.parent / "shared" / "data" / "emps"
EMPS_TASK = ["--task", "inverse", "--target", "vir", "--positions", "qm"]
EMPS_PHYSICS = ["--physics", str(ROOT / "examples" / "emps" / "emps.toml")]
PLANT_TASK = ["--task", "forward", "--target", "theta", "--positions", "alpha,theta", "--input",
              "u", "--periodic", "theta", "--lags", "10"]
PLANT_PHYSICS = ["--physics", str(ROOT / "src" / "dfsb" / "furuta.toml")]


def _peak_mb() -> float:
    """This process's peak resident set so far (Linux: ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _scores(mean, var, y, ref) -> dict:
    from dfsb.metrics import coverage, nlpd, nrmse
    return {"nrmse": nrmse(mean, y), "nlpd": nlpd(mean, var, y),
            "coverage_2sigma": coverage(mean, var, y),
            "reference_nrmse": None if ref is None else nrmse(ref, y)}


def dfsb_row(row: dict) -> dict:
    """`dfsb fit` with the row's arguments, then its scores on the test file (module doc)."""
    from dfsb import cli, sparse
    from dfsb.evaluation import evaluate_file
    from dfsb.model import DynamicsModel

    before = dict(sparse.GRAM_FALLBACKS)
    t0, c0 = time.perf_counter(), time.process_time()
    code = cli.main(["fit", *row["fit"], "--out", row["model"], "--threads", "1", "--quiet"])
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if code:
        return {"error": f"dfsb fit exited {code}"}
    peak_fit = _peak_mb()
    fallbacks = {k: v - before[k] for k, v in sparse.GRAM_FALLBACKS.items()}
    model = DynamicsModel.load(row["model"])
    guard = model.config.extra.get("rbf_guard")
    out = evaluate_file(model, row["test"])
    return {"n": int(model.gp.X.shape[0]), "m": int(model.config.sparse) or None,
            "fit_s": model.report.seconds, "wall_s": wall, "cpu_s": cpu,
            "evaluations": model.report.evaluations, "nll": model.report.nll,
            "peak_fit_mb": peak_fit, "peak_mb": _peak_mb(),
            "nrmse": out["nrmse"], "nlpd": out["nlpd"], "coverage_2sigma": out["coverage_2sigma"],
            "reference_nrmse": out["reference"]["nrmse"], "reference": out["reference"]["kind"],
            "rbf_kept": None if guard is None else guard["kept"],
            "lengthscale_cap": model.config.extra.get("lengthscale_cap") is not None,
            "gram_fallbacks": fallbacks}


def gpytorch_row(row: dict) -> dict:
    """GPyTorch SGPR on the windows and RBF of the fitted dfsb np model row["np_model"]
    (module doc); {"skipped": why} without the bench extra."""
    try:
        import gpytorch  # noqa: F401
    except ImportError as exc:
        return {"skipped": f"gpytorch not installed ({exc}): pip install -e '.[bench]'"}
    import torch
    sys.path.insert(0, str(HERE))
    from sparse_speed import bound_calls, gpytorch_sgpr, train_gpytorch
    from dfsb.data import load_trajectory
    from dfsb.evaluation import reference_prediction, scoring_first_step
    from dfsb.model import DynamicsModel

    torch.set_num_threads(1)
    fitted = DynamicsModel.load(row["np_model"])
    cfg = fitted.config
    if cfg.r_kind != "identity":
        raise ValueError(f"{row['np_model']}: the GPyTorch row needs an np model with --r identity "
                         f"(an ARD RBF on the raw windows), got R {cfg.r_kind!r}")
    model = DynamicsModel.create("np", cfg.spec, cfg.dt, r_kind="identity", periodic=cfg.periodic,
                                 sparse=row["m"])
    spec = model.spec
    needed = (*spec.positions, *spec.inputs, spec.target)
    trajs = [load_trajectory(f, required=needed) for f in row["train"]]
    w = model.windows(trajs, max_points=row["max_points"])
    gp = model.gp
    gp.set_data(model.prepare(w.X), w.y)
    t0, c0 = time.perf_counter(), time.process_time()   # the start and the inducing draw too
    gp.kernel.init_from_data(gp.X)                       # SparseGP.fit's data-based start
    with torch.no_grad():
        gp.log_noise.fill_(math.log(0.01))
    gp.choose_inducing(row.get("seed", 0))
    start_s, start_cpu = time.perf_counter() - t0, time.process_time() - c0
    if row.get("iter") == 0:            # the start's seconds alone (docs/decisions.md, fitcost)
        return {"n": int(gp.X.shape[0]), "m": int(gp.Z.shape[0]), "start_s": start_s,
                "start_cpu_s": start_cpu}
    X, Z = gp.rbf.inputs(gp.X).detach(), gp.rbf.inputs(gp.Z).detach()
    sgpr, lik, gpytorch = gpytorch_sgpr(X, gp.y, Z, gp)
    mll, ours, theirs = bound_calls(gp, sgpr, lik, X)
    start = {"start_nll_dfsb": ours(), "start_nll_gpytorch": theirs()}   # the same model?
    t_ours, t_theirs = [], []
    for _ in range(3):
        for fn, acc in ((ours, t_ours), (theirs, t_theirs)):
            t0 = time.perf_counter()
            fn()
            acc.append(time.perf_counter() - t0)
    sgpr.zero_grad(set_to_none=True)
    t0, c0 = time.perf_counter(), time.process_time()
    evaluations = train_gpytorch(sgpr, mll, X, gp.y, "lbfgs", row["iter"])
    train_s, train_cpu = time.perf_counter() - t0, time.process_time() - c0
    fit_s = start_s + train_s
    with torch.no_grad():
        nll = float(-mll(sgpr(X), gp.y))
    peak_fit = _peak_mb()

    test = load_trajectory(row["test"], required=needed)
    tw = model.windows([test], max_points=None)
    keep = tw.origin[:, 1] >= scoring_first_step(model)
    Xt = gp.rbf.inputs(model.prepare(tw.X[keep])).detach()
    yt, steps = tw.y[keep], tw.origin[keep, 1]
    sgpr.eval(), lik.eval()
    mean, var, titsias = [], [], []
    with torch.no_grad():
        for j in range(0, Xt.shape[0], 2000):
            pred = lik(sgpr(Xt[j:j + 2000]))
            mean.append(pred.mean), var.append(pred.variance)
        with gpytorch.settings.sgpr_diagonal_correction(False):
            sgpr.train(), lik.train()                    # drops the cached predictive
            sgpr.eval(), lik.eval()
            titsias = [sgpr(Xt[j:j + 2000]).mean for j in range(0, Xt.shape[0], 2000)]
    scale, shift = float(gp.y_scale), float(gp.y_mean)
    mean = torch.cat(mean).numpy() * scale + shift
    var = torch.cat(var).numpy() * scale ** 2
    titsias = torch.cat(titsias).numpy() * scale + shift
    _, ref = reference_prediction(fitted, test, steps)
    from dfsb.metrics import nrmse
    med = statistics.median
    return {"n": int(X.shape[0]), "m": int(Z.shape[0]), "fit_s": fit_s, "start_s": start_s,
            "train_s": train_s, "cpu_s": start_cpu + train_cpu, "evaluations": evaluations,
            "nll": nll, "peak_fit_mb": peak_fit, "peak_mb": _peak_mb(),
            **_scores(mean, var, yt, ref), "nrmse_titsias": nrmse(titsias, yt),
            "eval_s_gpytorch": med(t_theirs), "eval_s_dfsb": med(t_ours),
            "eval_ratio": med(t_theirs) / med(t_ours), **start, "gpytorch": gpytorch.__version__}


def run_row(row: dict) -> dict:
    """One row in this process: the row's description with its results."""
    result = (gpytorch_row if row["engine"] == "gpytorch" else dfsb_row)(row)
    return {**row, **result}


def child(row_json: str) -> int:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    row = run_row(json.loads(row_json))
    print(json.dumps(row))
    return 0


def spawn(row: dict, log: Path) -> dict:
    """`row` in a child process (its own peak RSS); the load average before it."""
    load = os.getloadavg()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with open(log, "w") as err:
        proc = subprocess.run([sys.executable, __file__, "--row", json.dumps(row)],
                              stdout=subprocess.PIPE, stderr=err, text=True, env=env)
    lines = proc.stdout.strip().splitlines()
    try:
        result = json.loads(lines[-1])
    except (IndexError, json.JSONDecodeError):
        result = {**row, "error": f"exit {proc.returncode}, see {log}"}
    return {**result, "load_before": [round(v, 2) for v in load],
            "load_after": [round(v, 2) for v in os.getloadavg()]}


def emps_rows(out: Path, m: int, ns, exact: bool) -> list[dict]:
    train, test = str(EMPS_DIR / "DATA_EMPS.mat"), str(EMPS_DIR / "DATA_EMPS_PULSES.mat")
    rows = []
    for n in ns:
        cap = ["--max-points", str(n or 0)]
        tag = f"emps-{n or 'all'}"
        if exact and n == 2000:
            rows.append({"bed": "emps", "label": "exact SP", "engine": "dfsb", "test": test,
                         "fit": ["--data", train, *EMPS_TASK, *EMPS_PHYSICS, "--model", "sp", *cap],
                         "model": str(out / f"{tag}-exact-sp.pt")})
        sparse = ["--sparse", str(m)] if n and n <= 4000 else []   # above: dfsb fit's default
        rows.append({"bed": "emps", "label": "sparse SP", "engine": "dfsb", "test": test,
                     "fit": ["--data", train, *EMPS_TASK, *EMPS_PHYSICS, "--model", "sp", *sparse,
                             *(cap if n else [])],
                     "model": str(out / f"{tag}-sparse-sp.pt")})
        rows += np_rows("emps", tag, [train], test, EMPS_TASK, cap, m, n or None, out)
    return rows


def np_rows(bed, tag, train, test, fit, cap, m, max_points, out) -> list[dict]:
    """The sparse np row (ARD RBF on the raw windows), GPyTorch's on the same windows, the
    sparse np with `dfsb fit --model np`'s own R (structured; not a model GPyTorch's RBFKernel
    holds, so beside the table only: `--structured-np`) and the sparse np with its inducing
    windows trained as GPyTorch trains its own (`dfsb fit --optimise-inducing`: `--z-trained`)."""
    model = str(out / f"{tag}-sparse-np.pt")
    data = [a for f in train for a in ("--data", f)]
    return [{"bed": bed, "label": "sparse np", "engine": "dfsb", "test": test, "model": model,
             "fit": [*data, *fit, "--model", "np", "--r", "identity", "--sparse", str(m), *cap]},
            {"bed": bed, "label": "GPyTorch SGPR", "engine": "gpytorch", "test": test,
             "np_model": model, "train": train, "max_points": max_points, "m": m, "iter": 100},
            {"bed": bed, "label": "sparse np (R structured)", "engine": "dfsb", "test": test,
             "model": model.replace("-np.pt", "-np-structured.pt"),
             "fit": [*data, *fit, "--model", "np", "--sparse", str(m), *cap]},
            {"bed": bed, "label": "sparse np (Z trained)", "engine": "dfsb", "test": test,
             "model": model.replace("-np.pt", "-np-z.pt"),
             "fit": [*data, *fit, "--model", "np", "--r", "identity", "--sparse", str(m), *cap,
                     "--optimise-inducing"]}]


def plant_rows(out: Path, m: int, durations) -> list[dict]:
    data = out / "data"
    data.mkdir(parents=True, exist_ok=True)
    files = {}
    for duration, seed in [(d, 0) for d in durations] + [(60, 1)]:
        f = data / f"sin{duration}_s{seed}.npz"
        if not f.exists():
            from dfsb import cli
            cli.main(["simulate", "--excitation", "sin", "--duration", str(duration), "--seed",
                      str(seed), "--out", str(f)])
        files[duration, seed] = str(f)
    rows = []
    for duration in durations:
        train, tag = files[duration, 0], f"plant-{duration}s"
        rows.append({"bed": "plant", "label": "sparse SP", "engine": "dfsb",
                     "test": files[60, 1], "model": str(out / f"{tag}-sparse-sp.pt"),
                     "fit": ["--data", train, *PLANT_TASK, *PLANT_PHYSICS, "--model", "sp"]})
        rows += np_rows("plant", tag, [train], files[60, 1], PLANT_TASK, ["--max-points", "0"],
                        m, None, out)
    return rows


def _f(v, fmt):
    return "-" if v is None else format(v, fmt)


def table(rows) -> str:
    """The markdown table of the rows (module doc), the GPyTorch / dfsb np ratios beside."""
    head = ("| bed | n | model | m | fit s | wall s | peak MB | test nRMSE | reference | NLPD | "
            "2-sigma cov. | GPyTorch / dfsb np: fit, per evaluation | load |\n"
            "| --- | ---: | --- |" + " ---: |" * 10 + "\n")
    lines, np_fit, gp_fit = [], {}, {}
    for r in rows:
        key = (r["bed"], r.get("n"))
        if r.get("skipped") or r.get("error"):
            lines.append(f"| {r['bed']} | - | {r['label']} | - | {r.get('skipped') or r['error']} "
                         f"| | | | | | | | |")
            continue
        if r["label"] == "sparse np":
            np_fit[key] = r["fit_s"]
        ratio = ""
        if r["engine"] == "gpytorch" and key in np_fit:
            ratio = f"{r['fit_s'] / np_fit[key]:.2f}x, {r['eval_ratio']:.2f}x"
        if r["engine"] == "gpytorch":
            gp_fit[key] = r["fit_s"]
        if r["label"] == "sparse np (Z trained)" and key in gp_fit:   # GPyTorch / this row's fit
            ratio = f"{gp_fit[key] / r['fit_s']:.2f}x (fit)"
        lines.append(f"| {r['bed']} | {r['n']} | {r['label']} | {r.get('m') or '-'} | "
                     f"{r['fit_s']:.1f} | {_f(r.get('wall_s'), '.1f')} | {r['peak_mb']:.0f} | "
                     f"{r['nrmse']:.4f} | {_f(r['reference_nrmse'], '.4f')} | {r['nlpd']:.2f} | "
                     f"{r['coverage_2sigma']:.3f} | {ratio} | {r['load_before'][0]:.1f} |")
    return head + "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--row", help=argparse.SUPPRESS)     # child mode: one row, JSON in and out
    ap.add_argument("--out", type=Path)
    ap.add_argument("--beds", default="emps,plant")
    ap.add_argument("--m", type=int, default=None, help="inducing windows (cli.AUTO_INDUCING)")
    ap.add_argument("--emps-n", default="2000,8400,0", help="EMPS windows (0: every window)")
    ap.add_argument("--plant-s", default="60,720", help="plant training durations [s]")
    ap.add_argument("--skip-exact", action="store_true", help="no exact SP row")
    ap.add_argument("--structured-np", action="store_true",
                    help="also the sparse np rows with np's default R (structured)")
    ap.add_argument("--z-trained", action="store_true",
                    help="also the sparse np rows with their inducing windows trained "
                         "(dfsb fit --optimise-inducing), GPyTorch's ratio to them beside")
    ap.add_argument("--only", default=None, help="comma list of labels to run")
    args = ap.parse_args(argv)
    if args.row:
        return child(args.row)
    if args.out is None:
        ap.error("--out DIR is required")
    from dfsb.cli import AUTO_INDUCING
    m = args.m or AUTO_INDUCING
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    if "emps" in args.beds:
        ns = [int(n) for n in args.emps_n.split(",")]
        rows += emps_rows(args.out, m, ns, not args.skip_exact)
    if "plant" in args.beds:
        rows += plant_rows(args.out, m, [int(s) for s in args.plant_s.split(",")])
    if not args.structured_np:
        rows = [r for r in rows if r["label"] != "sparse np (R structured)"]
    if not args.z_trained:
        rows = [r for r in rows if r["label"] != "sparse np (Z trained)"]
    if args.only:
        rows = [r for r in rows if r["label"] in args.only.split(",")]
    done = []
    with open(args.out / "rows.jsonl", "a") as log:
        for i, row in enumerate(rows):
            r = spawn(row, args.out / f"row{i:02d}.log")
            done.append(r)
            log.write(json.dumps(r) + "\n")
            log.flush()
            print(table([r]).splitlines()[-1], flush=True)
    (args.out / "table.md").write_text(table(done))
    print(table(done))
    return 0


if __name__ == "__main__":
    sys.exit(main())
