"""EMPS: derivative-free inverse dynamics of a real prismatic joint from its encoder only.

Trains der, np, pi, sp, pi-der and sp-der on DATA_EMPS.mat (estimation) through dfsb's public API
and validates them on DATA_EMPS_PULSES.mat, beside the benchmark's published rigid model
(Janot, Gautier, Brunot 2019) evaluated with the benchmark's own derivative estimate. Measures
how the derivative-free kernel should treat the Coulomb term sign(qd), and runs the best model
online (prequential: each validation sample is predicted, then learned) at several budgets.

    .venv/bin/python examples/emps/run.py --out DIR [--max-points 1000] [--seed 0] [--sparse 64]

Writes DIR/emps_report.md (tables), DIR/emps_results.json, DIR/emps_force.png (measured vs
predicted force, 2-sigma band, full run and zoom), DIR/emps_online.png (running error online vs
fixed), DIR/emps_online.npz (per-sample online predictions) and DIR/models/*.pt.
The data folder: --data, else $DFSB_EMPS, else ../shared/data/emps beside the repository.
See docs/emps.md for the results and the decisions they support.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO / "src"))          # run from a checkout without installing

os.environ.setdefault("MPLBACKEND", "Agg")

from dfsb.data import WindowSpec, load_trajectory  # noqa: E402
from dfsb.evaluation import online_predictions  # noqa: E402
from dfsb.metrics import nrmse, rmse  # noqa: E402
from dfsb.model import DynamicsModel  # noqa: E402
from dfsb.physics import DEFAULT_DER_POLE, PhysicalModel  # noqa: E402
from dfsb.errors import DfsbError  # noqa: E402
from dfsb.testbeds import emps_data_dir  # noqa: E402

KINDS = ("der", "np", "pi", "sp", "pi-der", "sp-der")
# Published reference model (Janot et al. 2019): force = M qdd + Fv qd + Fc sign(qd) + offset
REFERENCE = {"M": 95.1089, "Fv": 203.5034, "Fc": 20.3935, "offset": -3.1648}
GTAU = 35.15065188248547   # N/V, also stored in the MAT files (read from there when present)


# ----------------------------------------------------------------------------- data
def data_dir(arg: str | None) -> Path:
    """--data, else $DFSB_EMPS, else ../shared/data/emps relative to the repository root
    (`dfsb.testbeds.emps_data_dir`, the one lookup)."""
    try:
        return emps_data_dir(arg)
    except DfsbError:
        sys.exit("emps: data folder not found (give --data DIR or set DFSB_EMPS); it holds "
                 "DATA_EMPS.mat and DATA_EMPS_PULSES.mat")


# ----------------------------------------------------------------------------- reference model
def reference_force(q: np.ndarray, dt: float, method: str) -> np.ndarray:
    """Published rigid model with a standard derivative estimate, force at every sample k.

    zero-phase: the benchmark's own identification script (Main_EMPS.m): qm filtered forward and
      backward (filtfilt) by a 4th-order Butterworth low-pass at 100 Hz, then velocity and
      acceleration by central differences (acceleration = central difference of the velocity).
      Non-causal: uses positions after k+1.
    causal: the derivative estimate of dfsb's derivative baselines without their FIR truncation:
      first and second backward differences low-passed by (1 - b) / (1 - b z^-1), b = 0.6 (unit
      DC gain, about 80 Hz at 1 kHz), ending at q_{k+1} (the newest sample of an inverse window),
      as an exact IIR (scipy.signal.lfilter), so constants and ramps give exactly zero.
    """
    p = REFERENCE
    if method == "zero-phase":
        from scipy.signal import butter, filtfilt
        b, a = butter(4, 100.0 / (0.5 / dt))
        qf = filtfilt(b, a, q)
        qd = np.gradient(qf, dt)            # central differences inside, one-sided at the ends
        qdd = np.gradient(qd, dt)
    elif method == "causal":
        from scipy.signal import lfilter
        b = DEFAULT_DER_POLE
        dq = np.diff(q, prepend=q[0])       # dq[j] = q_j - q_{j-1}
        d2q = np.diff(dq, prepend=0.0)
        qd = lfilter([1 - b], [1, -b], dq / dt)
        qdd = lfilter([1 - b], [1, -b], d2q / dt ** 2)
        qd, qdd = np.append(qd[1:], np.nan), np.append(qdd[1:], np.nan)   # value at k from q_{k+1}
    else:
        raise ValueError(method)
    return p["M"] * qdd + p["Fv"] * qd + p["Fc"] * np.sign(qd) + p["offset"]


# ----------------------------------------------------------------------------- models
def physics_variant(name: str, scale: float | None = None) -> PhysicalModel:
    """sign (emps.toml), none (emps_no_coulomb.toml) or tanh (emps_tanh.toml at `scale`)."""
    path = HERE / {"sign": "emps.toml", "none": "emps_no_coulomb.toml",
                   "tanh": "emps_tanh.toml"}[name]
    text = path.read_text()
    if scale is not None:
        text, count = re.subn(r'fn = "tanh", scale = [0-9.eE+-]+', f'fn = "tanh", scale = {scale!r}',
                              text)
        assert count == 1, "emps_tanh.toml: expected one tanh factor with a scale"
    return PhysicalModel.from_toml(text, f"{path.name}" + (f" (scale {scale:g})" if scale else ""))


def fit_or_load(kind, physics, tag, train, args, log, sparse: int = 0) -> tuple[DynamicsModel, dict]:
    """Fit one model on the estimation file (or reuse DIR/models/TAG.pt with --reuse);
    `sparse` M > 0: the sparse SP with M inducing windows on every window (--sparse)."""
    path = args.out / "models" / f"{tag}.pt"
    if args.reuse and path.is_file():
        model = DynamicsModel.load(path)
        rep = model.report
        log(f"  {tag:18s} reused {path}")
    else:
        spec = WindowSpec(task="inverse", target="vir", positions=("qm",), lags=args.lags)
        model = DynamicsModel.create(kind, spec, train.dt, physics=physics, sparse=sparse)
        rep = model.fit([train], max_points=None if sparse else (args.max_points or None),
                        max_iter=args.max_iter, seed=args.seed)
        model.save(path)
    info = {"kind": kind, "windows": int(model.gp.X.shape[0]),
            "fit_s": float(rep.seconds) if rep else float("nan"),
            "nll": float(rep.nll) if rep else float("nan"),
            "evaluations": int(rep.evaluations) if rep else 0}
    log(f"  {tag:18s} fit {info['fit_s']:7.1f} s  NLL/n {info['nll']:8.4f}  "
        f"({info['evaluations']} evaluations, {info['windows']} windows)")
    return model, info


def predict_by_step(model: DynamicsModel, traj) -> dict:
    """Validation predictions of a model indexed by step k: mean, predictive variance (latent +
    noise) in V^2."""
    w = model.windows([traj], max_points=None)
    mean, var = model.predict(w.X)
    noise = float(model.gp.noise_var) * float(model.gp.y_scale) ** 2
    return {"step": w.origin[:, 1].copy(), "mean": mean.numpy(), "var": var.numpy() + noise,
            "y": w.y.copy()}


def scores(pred: np.ndarray, vir: np.ndarray, gtau: float) -> dict:
    return {"nrmse": nrmse(pred, vir), "rmse_vir": rmse(pred, vir),
            "rmse_force": gtau * rmse(pred, vir)}


# ----------------------------------------------------------------------------- figures
def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def force_figure(path, t, force, pred, sd, label, ref, zoom):
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(10, 7))
    for ax, (lo, hi) in zip(axes, [(t[0], t[-1]), zoom]):
        m = (t >= lo) & (t <= hi)
        ax.fill_between(t[m], pred[m] - 2 * sd[m], pred[m] + 2 * sd[m], color="C3", alpha=0.25,
                        lw=0, label=f"{label} $\\pm 2\\sigma$ (predictive)")
        ax.plot(t[m], force[m], color="k", lw=0.8, label="measured $g_\\tau v_{ir}$")
        ax.plot(t[m], pred[m], color="C3", lw=0.8, label=f"{label} (derivative-free)")
        ax.plot(t[m], ref[m], color="C0", lw=0.6, ls="--", alpha=0.8,
                label="published rigid model (zero-phase derivatives)")
        ax.set_xlim(lo, hi)
        ax.set_ylabel("force [N]")
        ax.grid(alpha=0.3)
    axes[0].set_title("EMPS validation (DATA_EMPS_PULSES.mat): one-step inverse dynamics")
    axes[1].set_title(f"zoom {zoom[0]:g}-{zoom[1]:g} s")
    axes[1].set_xlabel("t [s]")
    axes[0].legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _trailing_rmse(err: np.ndarray, width: int) -> np.ndarray:
    c = np.concatenate([[0.0], np.cumsum(err ** 2)])
    idx = np.arange(1, len(err) + 1)
    lo = np.maximum(idx - width, 0)
    return np.sqrt((c[idx] - c[lo]) / (idx - lo))


def online_figure(path, t, y, fixed, online: dict, gtau, width, label):
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    axes[0].plot(t, gtau * _trailing_rmse(fixed - y, width), color="k", lw=1.0,
                 label=f"fixed {label}")
    for i, (name, pred) in enumerate(online.items()):
        axes[0].plot(t, gtau * _trailing_rmse(pred - y, width), lw=0.9, color=f"C{i}",
                     label=f"online, {name}")
    axes[0].set_ylabel(f"RMSE of force [N]\n(trailing {width} samples)")
    axes[0].set_title(f"EMPS validation, prequential: each sample predicted, then learned ({label})")
    n = np.arange(1, len(y) + 1)
    dev = np.sqrt(np.maximum(np.cumsum(y ** 2) / n - (np.cumsum(y) / n) ** 2, 1e-300))
    axes[1].plot(t, np.sqrt(np.cumsum((fixed - y) ** 2) / n) / dev, color="k", lw=1.0,
                 label=f"fixed {label}")
    for i, (name, pred) in enumerate(online.items()):
        axes[1].plot(t, np.sqrt(np.cumsum((pred - y) ** 2) / n) / dev, lw=0.9, color=f"C{i}",
                     label=f"online, {name}")
    axes[1].set_ylabel("cumulative nRMSE")
    axes[1].set_xlabel("t [s]")
    axes[1].set_ylim(0, None)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[1].set_ylim(0, min(1.0, axes[1].get_ylim()[1]))
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


# ----------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, metavar="DIR")
    ap.add_argument("--data", help="folder with DATA_EMPS.mat and DATA_EMPS_PULSES.mat")
    ap.add_argument("--max-points", type=int, default=1000, help="training windows (0: all)")
    ap.add_argument("--max-iter", type=int, default=200, help="L-BFGS iterations per fit")
    ap.add_argument("--lags", type=int, default=10, help="history length M (default 10)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--models", default=",".join(KINDS), help="comma-separated model kinds")
    ap.add_argument("--tanh-scales", default="30,100,300,1000,3000",
                    help="scales of tanh(scale * qd) tried for the Coulomb term [s/m]; '' skips "
                         "the sign(qd) study")
    ap.add_argument("--online", default="500,1000,2000", metavar="BUDGET[:POLICY],...",
                    help="online runs of the best model, e.g. 500,1000,2000,1000:information "
                         "(policy window unless given); '' skips them")
    ap.add_argument("--online-samples", type=int, default=None,
                    help="only the first N validation samples online (default: all)")
    ap.add_argument("--zoom", default="6.0,8.0", help="T0,T1 [s] of the zoomed panel")
    ap.add_argument("--reuse", action="store_true", help="reuse DIR/models/*.pt when present")
    ap.add_argument("--sparse", default="", metavar="M,...",
                    help="also the sparse sp on every window with M inducing windows, one row "
                         "each (sp-sparseM), e.g. 32,64 (docs/emps.md)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    folder = data_dir(args.data)
    t_start = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t_start:7.1f} s] {msg}", flush=True)

    train = load_trajectory(folder / "DATA_EMPS.mat", required=("qm", "vir"))
    valid = load_trajectory(folder / "DATA_EMPS_PULSES.mat", required=("qm", "vir"))
    gtau = float(valid.meta.get("gtau", GTAU))
    vir_all, t_all = valid.column("vir"), valid.t
    log(f"data {folder}: train {len(train)} samples, validation {len(valid)}; gtau {gtau:.4f} N/V")

    # ---- models of the main table
    kinds = [k for k in args.models.split(",") if k]
    models, infos, preds = {}, {}, {}
    log("fitting the models on DATA_EMPS.mat")
    for kind in kinds:
        physics = physics_variant("sign") if kind in ("pi", "sp", "pi-der", "sp-der") else None
        models[kind], infos[kind] = fit_or_load(kind, physics, kind, train, args, log)
        preds[kind] = predict_by_step(models[kind], valid)
    for m in (int(v) for v in args.sparse.split(",") if v):     # sp on every window, sparse
        tag = f"sp-sparse{m}"
        models[tag], infos[tag] = fit_or_load("sp", physics_variant("sign"), tag, train, args,
                                              log, sparse=m)
        preds[tag] = predict_by_step(models[tag], valid)
        kinds.append(tag)

    # ---- sign(qd) study: (a) sign of backward differences, (b) none, (c) tanh(scale * .)
    study = {}
    scales = [float(s) for s in args.tanh_scales.split(",") if s]
    if scales:
        log("sign(qd) study")
        for kind in ("pi", "sp"):
            if kind not in models:
                models[kind], infos[kind] = fit_or_load(kind, physics_variant("sign"), kind,
                                                        train, args, log)
                preds[kind] = predict_by_step(models[kind], valid)
            study[f"{kind}/sign"] = (infos[kind], preds[kind])
            tag = f"{kind}-nocoulomb"
            m, info = fit_or_load(kind, physics_variant("none"), tag, train, args, log)
            study[f"{kind}/none"] = (info, predict_by_step(m, valid))
        tanh = {}
        for s in scales:
            m, info = fit_or_load("pi", physics_variant("tanh", s), f"pi-tanh{s:g}", train,
                                  args, log)
            tanh[s] = info["nll"]
            study[f"pi/tanh{s:g}"] = (info, predict_by_step(m, valid))
        best_scale = min(tanh, key=tanh.get)       # by the training marginal likelihood
        log(f"  tanh scale by training NLL of pi: {best_scale:g}")
        m, info = fit_or_load("sp", physics_variant("tanh", best_scale), f"sp-tanh{best_scale:g}",
                              train, args, log)
        study[f"sp/tanh{best_scale:g}"] = (info, predict_by_step(m, valid))

    # ---- the same validation samples for every entry
    all_preds = [p for p in preds.values()] + [p for _, p in study.values()]
    common = np.arange(max(int(p["step"][0]) for p in all_preds),
                       min(int(p["step"][-1]) for p in all_preds) + 1)

    def on_common(p, key="mean"):
        return p[key][np.searchsorted(p["step"], common)]

    vir = vir_all[common]
    rows = {}
    for kind in kinds:
        rows[kind] = {**scores(on_common(preds[kind]), vir, gtau), **infos[kind]}
    refs = {}
    for method in ("zero-phase", "causal"):
        refs[method] = reference_force(valid.column("qm"), valid.dt, method)
        rows[f"reference ({method})"] = scores(refs[method][common] / gtau, vir, gtau)
    study_rows = {name: {**scores(on_common(p), vir, gtau), **info}
                  for name, (info, p) in study.items()}

    # ---- figure of the best model
    best = min(kinds, key=lambda k: rows[k]["nrmse"])
    zoom = tuple(float(v) for v in args.zoom.split(","))
    force_figure(args.out / "emps_force.png", t_all[common], gtau * vir,
                 gtau * on_common(preds[best]), gtau * np.sqrt(on_common(preds[best], "var")),
                 best, refs["zero-phase"][common], zoom)
    sd = np.sqrt(on_common(preds[best], "var"))
    coverage = float(np.mean(np.abs(on_common(preds[best]) - vir) <= 2 * sd))
    log(f"best model {best}: nRMSE {rows[best]['nrmse']:.4f}; 2-sigma coverage {coverage:.3f}")

    # ---- online, prequential
    online = {}
    runs = []
    for item in (i for i in args.online.split(",") if i):
        b, _, policy = item.partition(":")
        runs.append((int(b), policy or "window"))
    online_preds = {}
    for b, policy in runs:
        log(f"online {best}, budget {b}, policy {policy}")
        res = online_predictions(models[best], valid, budget=b, policy=policy,
                                 max_samples=args.online_samples,
                                 progress=lambda i, n: log(f"    {i}/{n}") if i % 5000 == 0
                                 else None)
        s = res.summary()
        y, om, fm, st = res.y, res.online_mean, res.fixed_mean, res.step
        times = valid.t[st]
        over_time = {}
        for t_end in [t for t in (5.0, 10.0, 15.0, 20.0) if t < times[-1]] + [float(times[-1])]:
            m = times <= t_end
            over_time[f"{t_end:g}"] = {"online": nrmse(om[m], y[m]), "fixed": nrmse(fm[m], y[m])}
        s["over_time"] = over_time
        s["online_rmse_force"] = gtau * s["online_rmse"]
        s["rmse_force"] = gtau * s["rmse"]
        s["update_us_median"] = float(np.median(res.update_s) * 1e6)
        s["first_minus_fixed"] = float(om[0] - fm[0])   # round-off when the budget holds the
        #                                                 training set (it is trimmed below it)
        # the plain alternative to learning online: the fixed prediction plus the last residual
        s["fixed_plus_last_residual_nrmse"] = nrmse(fm[1:] + (y - fm)[:-1], y[1:])
        online[f"{b}:{policy}"] = s
        online_preds[f"budget {b} ({policy})"] = om
        log(f"    nRMSE online {s['online_nrmse']:.4f} vs fixed {s['nrmse']:.4f}; "
            f"{s['online_update_us']:.0f} us/sample (median {s['update_us_median']:.0f})")
    if online:
        np.savez(args.out / "emps_online.npz", step=st, t=times, y=y, fixed=fm,
                 **{f"online_{b}_{pol}": p for (b, pol), p in zip(runs, online_preds.values())})
        online_figure(args.out / "emps_online.png", times, y, fm, online_preds, gtau, 1000, best)

    # ---- report
    results = {"settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
               "data": str(folder), "gtau": gtau, "validation_samples": int(len(common)),
               "validation_steps": [int(common[0]), int(common[-1])],
               "table": rows, "sign_study": study_rows, "best": best,
               "best_2sigma_coverage": coverage, "online": online,
               "seconds": time.perf_counter() - t_start}
    (args.out / "emps_results.json").write_text(json.dumps(results, indent=1))
    (args.out / "emps_report.md").write_text(report(results))
    log(f"wrote {args.out}/emps_report.md, emps_results.json, emps_force.png"
        + (", emps_online.png" if online else ""))
    print(report(results))
    return 0


def report(r: dict) -> str:
    s = r["settings"]
    lines = [
        "# EMPS: derivative-free inverse dynamics on a real prismatic joint", "",
        f"Train DATA_EMPS.mat ({s['max_points'] or 'all'} windows, lags {s['lags']}, "
        f"seed {s['seed']}, L-BFGS <= {s['max_iter']} iterations); validate on "
        f"DATA_EMPS_PULSES.mat, {r['validation_samples']} samples (steps "
        f"{r['validation_steps'][0]}..{r['validation_steps'][1]}, the same for every row). "
        f"force = gtau * vir, gtau = {r['gtau']:.4f} N/V.", "",
        "| model | nRMSE | RMSE vir [V] | RMSE force [N] | fit [s] | NLL/n |",
        "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for name, row in r["table"].items():
        fit = f"{row['fit_s']:.1f}" if "fit_s" in row else "-"
        nll = f"{row['nll']:.3f}" if "nll" in row else "-"
        lines.append(f"| {name} | {row['nrmse']:.4f} | {row['rmse_vir']:.4f} | "
                     f"{row['rmse_force']:.2f} | {fit} | {nll} |")
    lines += ["", "Reference: force = M qdd + Fv qd + Fc sign(qd) + offset with the published "
              "M = 95.11 kg, Fv = 203.5 N s/m, Fc = 20.39 N, offset = -3.16 N; zero-phase = the "
              "benchmark's Butterworth (4th order, 100 Hz) filtfilt + central differences (non-causal); "
              "causal = backward differences low-passed by (1 - 0.6)/(1 - 0.6 z^-1) (exact IIR), "
              "ending at q_{k+1} like the models' windows.",
              *[f"{name}: the sparse sp (M = {name[9:]} inducing windows) on every window "
                f"({row['windows']}), trained physics first (docs/emps.md)."
                for name, row in r["table"].items() if name.startswith("sp-sparse")],
              f"Best model: {r['best']}; share of validation samples inside its 2-sigma "
              f"predictive band: {r['best_2sigma_coverage']:.3f}.", ""]
    if r["sign_study"]:
        lines += ["## Coulomb term sign(qd) in the derivative-free kernel", "",
                  "| variant | nRMSE | RMSE force [N] | NLL/n (train) | fit [s] |",
                  "| --- | ---: | ---: | ---: | ---: |"]
        for name, row in r["sign_study"].items():
            lines.append(f"| {name} | {row['nrmse']:.4f} | {row['rmse_force']:.2f} | "
                         f"{row['nll']:.4f} | {row['fit_s']:.1f} |")
        lines += ["", "sign: sign of the history of backward differences (default); none: term "
                  "dropped (left to the NP part); tanhS: tanh(S * backward differences), S in s/m "
                  "(sp at the scale of best pi training NLL).", ""]
    if r["online"]:
        lines += ["## Online (prequential) on the validation file", "",
                  "| budget | policy | nRMSE online | nRMSE fixed | RMSE force online [N] | "
                  "update [us/sample] mean (median) |", "| ---: | --- | ---: | ---: | ---: | ---: |"]
        for o in r["online"].values():
            lines.append(f"| {o['online_budget']} | {o['online_policy']} | {o['online_nrmse']:.4f} | "
                         f"{o['nrmse']:.4f} | {o['online_rmse_force']:.2f} | "
                         f"{o['online_update_us']:.0f} ({o['update_us_median']:.0f}) |")
        o = next(iter(r["online"].values()))
        lines += ["", "Update: mean wall time per sample of `OnlineGP.update` (predict, learn, "
                  "drop), one torch thread. For scale, the fixed prediction plus the previous "
                  "sample's residual (which the online model also sees) scores nRMSE "
                  f"{o['fixed_plus_last_residual_nrmse']:.4f}."]
        lines += ["", "Cumulative nRMSE up to t (online / fixed):", "",
                  "| budget:policy | " + " | ".join(f"t <= {t} s" for t in
                                              next(iter(r["online"].values()))["over_time"]) + " |",
                  "| ---: |" + " ---: |" * len(next(iter(r["online"].values()))["over_time"])]
        for b, o in r["online"].items():
            lines.append(f"| {b} | " + " | ".join(f"{v['online']:.3f} / {v['fixed']:.3f}"
                                                  for v in o["over_time"].values()) + " |")
        lines.append("")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
