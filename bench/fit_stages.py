"""Where a dfsb sparse fit's seconds go (docs/decisions.md, "Where a sparse fit's seconds go
(session 16, fitcost)"): bench/scale_table.py's sparse np rows (`dfsb fit ... --r identity
--sparse 128`, its own child process each), with SparseGP's stages wrapped by wall + CPU timers
(inclusive, and exclusive of the stages nested in them; nested timers named by the phase they
ran in: the start, the first L-BFGS run "main", the re-selection's "reselect run", the noise
re-fit, the fit, the calibration after it). One torch thread. Writes OUT/ROW.json per row and
prints the stage table (wall / CPU seconds, share of the fit's `report.seconds`).

    OMP_NUM_THREADS=1 python bench/fit_stages.py --out DIR [--rows emps-2000,plant-60s,...]
"""
import argparse, json, os, subprocess, sys, time
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROWS = ("emps-2000", "emps-8400", "emps-all", "plant-60s", "plant-720s")


def child(row_file, out_file):
    """One row in this process, its stages timed."""
    import torch
    torch.set_num_threads(1)
    from dfsb import sparse, model as modelmod, kernels
    T = defaultdict(lambda: [0.0, 0.0, 0])      # name -> [wall, cpu, calls] inclusive
    X = defaultdict(lambda: [0.0, 0.0])         # exclusive
    stack = []
    ctx = {"phase": "outside"}

    def timed(name_fn):
        def deco(fn):
            def wrapper(*a, **k):
                name = name_fn(a, k) if callable(name_fn) else name_fn
                w0, c0 = time.perf_counter(), time.process_time()
                stack.append([0.0, 0.0])
                try:
                    return fn(*a, **k)
                finally:
                    dw, dc = time.perf_counter() - w0, time.process_time() - c0
                    child = stack.pop()
                    t = T[name]; t[0] += dw; t[1] += dc; t[2] += 1
                    x = X[name]; x[0] += dw - child[0]; x[1] += dc - child[1]
                    if stack:
                        stack[-1][0] += dw; stack[-1][1] += dc
            wrapper.__wrapped__ = fn
            return wrapper
        return deco

    SG = sparse.SparseGP
    orig = {}

    def wrap(cls, attr, name):
        f = getattr(cls, attr)
        orig[(cls, attr)] = f
        setattr(cls, attr, timed(name)(f))

    def phase_wrap(cls, attr, phase):
        f = getattr(cls, attr)

        def w(*a, **k):
            old = ctx["phase"]
            ctx["phase"] = phase(a, k) if callable(phase) else phase
            try:
                return f(*a, **k)
            finally:
                ctx["phase"] = old
        setattr(cls, attr, w)


    # the fit's stages
    wrap(SG, "fit", "SparseGP.fit (all)")
    wrap(SG, "set_data", "set_data")
    wrap(SG, "_fit_physics_first", "physics first")
    wrap(SG, "_warm_start", "start: exact warm start (500)")
    wrap(SG, "_refit_noise", "start: noise re-fit")
    wrap(SG, "_probe", "start: probe")
    wrap(SG, "fixed_stats", "fixed_stats")
    wrap(SG, "_factor", lambda a, k: f"posterior _factor [{ctx['phase']}]")
    wrap(kernels.RBF, "init_from_data", "init_from_data")
    sparse.select_inducing = timed(lambda a, k: f"inducing: k-means++ [{ctx['phase']}]")(sparse.select_inducing)
    wrap(SG, "nll_and_grad", lambda a, k: f"bound eval [{ctx['phase']}]")
    wrap(SG, "_sums", lambda a, k: f"  _sums (K_uf, Psi, Xi, b) [{ctx['phase']}]")
    wrap(SG, "_small_bound", lambda a, k: f"  _small_bound [{ctx['phase']}]")
    wrap(sparse._GramSums, "values", lambda a, k: f"  Gram route values [{ctx['phase']}]")

    nmin = [0]

    def minimise_phase(a, k):
        if ctx["phase"] in ("probe", "guard", "calibrate"):
            return ctx["phase"]
        nmin[0] += 1
        return "main" if nmin[0] == 1 else ("reselect run" if nmin[0] == 2 else f"run{nmin[0]}")


    _min = SG._minimise
    SG._minimise = timed(lambda a, k: f"L-BFGS run (incl. evals) [{ctx['phase']}]")(_min)
    phase_wrap(SG, "_minimise", minimise_phase)
    phase_wrap(SG, "_start_by_bound", "start")
    _choose = SG.choose_inducing
    SG.choose_inducing = timed(lambda a, k: f"choose_inducing [{ctx['phase']}]")(_choose)
    phase_wrap(SG, "_probe", "probe")
    wrap(SG, "_start_by_bound", "start: _start_by_bound (all)")
    wrap(modelmod.DynamicsModel, "windows", "windows")
    wrap(modelmod.DynamicsModel, "prepare", "prepare")
    wrap(modelmod.DynamicsModel, "guard_range", "after: range guard")
    wrap(modelmod.DynamicsModel, "guard_rbf", "after: rbf guard")
    wrap(modelmod.DynamicsModel, "calibrate", "after: calibrate")
    wrap(modelmod.DynamicsModel, "save", "save")
    wrap(modelmod.DynamicsModel, "fit_windows", "fit_windows")
    phase_wrap(modelmod.DynamicsModel, "guard_range", "guard")
    phase_wrap(SG, "_refit_noise", "refit")
    phase_wrap(SG, "_warm_start", "warm")
    phase_wrap(SG, "_fit_here", lambda a, k: "fit" if ctx["phase"] == "outside" else ctx["phase"])
    phase_wrap(modelmod.DynamicsModel, "calibrate", "calibrate")

    row = json.loads(open(row_file).read())
    from dfsb import cli
    reports = []
    _fw = modelmod.DynamicsModel.fit_windows

    def fw(self, *a, **k):
        r = _fw(self, *a, **k)
        reports.append({"seconds": r.seconds, "evaluations": r.evaluations, "nll": r.nll,
                        "phase": ctx["phase"]})
        return r
    modelmod.DynamicsModel.fit_windows = fw
    before = dict(sparse.GRAM_FALLBACKS)
    w0, c0 = time.perf_counter(), time.process_time()
    code = cli.main(["fit", *row["fit"], "--out", row["model"], "--threads", "1", "--quiet"])
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    m = modelmod.DynamicsModel.load(row["model"])
    out = {"row": row["model"], "code": code, "cmd_wall": wall, "cmd_cpu": cpu,
           "report_s": m.report.seconds, "evaluations": m.report.evaluations, "nll": m.report.nll,
           "fits": reports, "fallbacks": {k: v - before[k] for k, v in sparse.GRAM_FALLBACKS.items()},
           "incl": {k: v for k, v in T.items()}, "excl": {k: v for k, v in X.items()},
           "load": os.getloadavg()}
    json.dump(out, open(out_file, "w"), indent=1)
    print(json.dumps({k: out[k] for k in ("row", "cmd_wall", "report_s", "evaluations", "nll", "fits",
                                          "fallbacks")}))
    for k, v in sorted(T.items(), key=lambda kv: -kv[1][0]):
        print(f"{k:45s} {v[0]:8.2f} s wall {v[1]:8.2f} s cpu {v[2]:5d} calls   excl {X[k][0]:7.2f}")
    return 0


def table(d, rows):
    """The stage table of the rows' JSON outputs in `d` (markdown)."""
    def g(j, k, w="incl"):
        v = j[w].get(k); return (v[0], v[1]) if v else (0.0, 0.0)
    def calls(j, k):
        v = j["incl"].get(k); return v[2] if v else 0
    lines = ["| stage | " + " | ".join(rows) + " |", "| --- |" + " ---: |" * len(rows)]
    J = {r: json.load(open(f"{d}/{r}.json")) for r in rows}
    def add(label, fn):
        lines.append(f"| {label} | " + " | ".join(fn(J[r]) for r in rows) + " |")
    def ws(k, w="incl"):
        def f(j):
            a, b = g(j, k, w); return f"{a:.2f} / {b:.2f} ({100*a/j['report_s']:.0f} %)"
        return f
    add("fit, `report.seconds` (wall / CPU)", lambda j: f"{j['report_s']:.2f} / {g(j,'SparseGP.fit (all)')[1]:.2f}")
    add("L-BFGS evaluations (main + re-selection run)", lambda j: f"{calls(j,'bound eval [main]')} + {calls(j,'bound eval [reselect run]')} = {j['evaluations']}")
    add("Gram fallbacks (bound, posterior)", lambda j: f"{j['fallbacks']['bound']}, {j['fallbacks']['posterior']}")
    def evals(j):
        a = g(j, "bound eval [main]")[0] + g(j, "bound eval [reselect run]")[0]
        b = g(j, "bound eval [main]")[1] + g(j, "bound eval [reselect run]")[1]
        return f"{a:.2f} / {b:.2f} ({100*a/j['report_s']:.0f} %)"
    add("**bound + gradient evaluations, all** (L-BFGS)", evals)
    def ph(k, w="incl"):
        def f(j):
            a = sum(g(j, f"{k} [{p}]", w)[0] for p in ("main", "reselect run"))
            b = sum(g(j, f"{k} [{p}]", w)[1] for p in ("main", "reselect run"))
            return f"{a:.2f} / {b:.2f} ({100*a/j['report_s']:.0f} %)"
        return f
    add("  of which K_uf, Psi, Xi, b (`_sums`)", ph("  _sums (K_uf, Psi, Xi, b)"))
    add("  of which the Gram route's values (fallbacks)", ph("  Gram route values"))
    add("  of which the small algebra (`_small_bound`, excl.)", ph("  _small_bound", "excl"))
    def chain(j):
        a = g(j, "bound eval [main]", "excl")[0] + g(j, "bound eval [reselect run]", "excl")[0]
        b = g(j, "bound eval [main]", "excl")[1] + g(j, "bound eval [reselect run]", "excl")[1]
        return f"{a:.2f} / {b:.2f} ({100*a/j['report_s']:.0f} %)"
    add("  of which the chain rule to the RBF (`nll_and_grad` excl.)", chain)
    def lb(j):
        a = g(j, "L-BFGS run (incl. evals) [main]", "excl")[0] + g(j, "L-BFGS run (incl. evals) [reselect run]", "excl")[0]
        return f"{a:.2f}"
    add("L-BFGS-B's own work (runs excl. evaluations)", lb)
    add("**start ranking, all** (`_start_by_bound`)", ws("start: _start_by_bound (all)"))
    add("  exact warm start (500 windows)", ws("start: exact warm start (500)"))
    add("  k-means++ at both starts", ws("inducing: k-means++ [start]"))
    add("  noise re-fits (both starts; incl. their `_sums`)", ws("start: noise re-fit"))
    add("  probes", ws("start: probe"))
    add("re-selection's k-means++", ws("inducing: k-means++ [fit]"))
    add("posterior on every window (`_factor` in the fit: subset rows)", ws("posterior _factor [fit]"))
    def other(j):
        tot = j["report_s"]
        parts = (g(j, "L-BFGS run (incl. evals) [main]")[0] + g(j, "L-BFGS run (incl. evals) [reselect run]")[0]
                 + g(j, "start: _start_by_bound (all)")[0] + g(j, "choose_inducing [fit]")[0])
        return f"{tot - parts - g(j,'posterior _factor [fit]')[0]:.2f}"
    add("rest of `report.seconds`", other)
    add("outside the timer: windows + prepare", lambda j: f"{g(j,'windows')[0]+g(j,'prepare')[0]:.2f}")
    add("outside the timer: calibration, guards, save", lambda j: f"{g(j,'after: calibrate')[0]+g(j,'after: range guard')[0]+g(j,'after: rbf guard')[0]+g(j,'save')[0]:.2f}")
    add("the whole `dfsb fit` command (wall / CPU)", lambda j: f"{j['cmd_wall']:.2f} / {j['cmd_cpu']:.2f}")
    add("load (1-min, after)", lambda j: f"{j['load'][0]:.1f}")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--rows", default=",".join(ROWS))
    args = ap.parse_args(argv)
    if args.child:
        return child(*args.child)
    sys.path.insert(0, str(HERE))
    import scale_table as st
    args.out.mkdir(parents=True, exist_ok=True)
    rows = st.emps_rows(args.out, 128, [2000, 8400, 0], False) + st.plant_rows(args.out, 128, [60, 720])
    rows = {Path(r["model"]).stem.replace("-sparse-np", ""): r for r in rows if r["label"] == "sparse np"}
    names = args.rows.split(",")
    for name in names:
        rf = args.out / f"{name}.row.json"
        rf.write_text(json.dumps(rows[name]))
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        subprocess.run([sys.executable, __file__, "--child", str(rf), str(args.out / f"{name}.json")],
                       env=env, check=True, stdout=subprocess.DEVNULL)
    print(table(args.out, names))
    return 0


if __name__ == "__main__":
    sys.exit(main())
