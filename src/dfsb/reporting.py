"""What a user takes away from a model: per-sample predictions, the evaluation figure, a summary.

* `one_step(model, traj)`: the one-step predictions of every window of a file with the
  predictive standard deviation of a measurement, std = c sqrt(latent variance + noise variance)
  (c: the model's held-out calibration scale, dfsb.calibration),
  as `dfsb predict` writes them. Forward models predict the next position,
  target_{k+1} = target_k + Delta (at t_{k+1}); inverse models the target at t_k.
* `plot_evaluation(...)`: measurement vs mean with the 2-sigma band, residuals, and RMSE^k.
* `model_info(model)`: kind, windows, lags, hyperparameters, NLL, fit time, physics terms.
"""

from __future__ import annotations

import math

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .data import Trajectory, save_trajectory
from .errors import DfsbError
from .metrics import nrmse
from .model import DynamicsModel


@dataclass
class OneStep:
    """One-step predictions on one file (target units), one row per window.

    t, mean, std, measured (None where the file lacks the target): the predicted quantity
    (forward: target_{k+1}; inverse: target_k). y_mean, y: the model's own output (forward:
    Delta = target_{k+1} - target_k), with the same std.
    """

    target: str
    task: str
    t: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    measured: np.ndarray | None
    y_mean: np.ndarray
    y: np.ndarray | None


def one_step(model: DynamicsModel, traj: Trajectory) -> OneStep:
    """Predictive mean and std (noise included, times the held-out calibration scale c:
    ``DynamicsModel.predictive``) of every window of `traj`; warns where many leave the
    training range (``evaluation.outside_training``)."""
    spec = model.spec
    has_target = spec.target in traj.columns
    if not has_target:
        if spec.task == "forward":
            traj.column(spec.target)   # a forward target is a position: DataError naming it
        # an inverse target is only read as y: windows need a column, the predictions do not
        traj = Trajectory(t=traj.t, columns={**traj.columns, spec.target: np.zeros(len(traj))},
                          source=traj.source, meta=traj.meta)
    w = model.windows([traj], max_points=None)
    from .evaluation import outside_training   # evaluation imports the rollouts: only when used
    outside_training(model, w.X, traj.source)
    y_mean, var = model.predictive(w.X)
    std = np.sqrt(var)
    k = w.origin[:, 1]
    if spec.task == "forward":
        q = traj.column(spec.target)
        t, pred, measured = traj.t[k + 1], q[k] + y_mean, q[k + 1]
    else:
        t, pred, measured = traj.t[k], y_mean, w.y
    return OneStep(target=spec.target, task=spec.task, t=t, mean=pred, std=std,
                   measured=measured if has_target else None, y_mean=y_mean,
                   y=w.y if has_target else None)


def write_predictions(pred: OneStep, path, meta: dict | None = None) -> None:
    """Columns t, mean, std and (where measured) the target's own name; .csv or .npz."""
    cols = {"mean": pred.mean, "std": pred.std}
    if pred.measured is not None:
        if pred.target in cols:
            raise DfsbError(f"the target column {pred.target!r} clashes with the prediction "
                            "columns mean/std")
        cols[pred.target] = pred.measured
    save_trajectory(Trajectory(t=pred.t, columns=cols, source=str(path), meta=dict(meta or {})),
                    path)


def plot_evaluation(pred: OneStep, path, kstep_rmse=None, title: str = "") -> None:
    """Figure: (1) measurement vs mean +- 2 std, (2) residual with the +- 2 std band,
    (3) with k-step rollouts, RMSE^k against k. Forward models show the one-step increment in
    (1): next positions and their predictions coincide at plotting scale."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if pred.y is None:
        raise DfsbError("--plot needs the measured target in the data file")
    forward = pred.task == "forward"
    shown, measured = (pred.y_mean, pred.y) if forward else (pred.mean, pred.measured)
    label = (f"Δ{pred.target} per step" if forward else pred.target)
    rows = 3 if kstep_rmse else 2
    fig, axes = plt.subplots(rows, 1, figsize=(9, 2.6 * rows + 0.4), constrained_layout=True)
    t, band = pred.t, 2 * pred.std
    ax = axes[0]
    ax.fill_between(t, shown - band, shown + band, color="tab:blue", alpha=0.25, lw=0,
                    label="mean ± 2 std")
    ax.plot(t, measured, color="black", lw=0.8, label="measured")
    ax.plot(t, shown, color="tab:blue", lw=0.8, label="predicted mean")
    ax.set_ylabel(label)
    ax.legend(loc="best", fontsize=8, ncol=3)
    inside = float(np.mean(np.abs(measured - shown) <= band))
    ax.set_title(f"{title}one-step nRMSE {nrmse(shown, measured):.4f}, "
                 f"{100 * inside:.1f} % within 2 std", fontsize=10)
    ax = axes[1]
    ax.fill_between(t, -band, band, color="tab:blue", alpha=0.25, lw=0, label="± 2 std")
    ax.plot(t, measured - shown, color="tab:red", lw=0.6, label="measured − mean")
    ax.axhline(0.0, color="black", lw=0.5)
    ax.set_ylabel("residual")
    ax.set_xlabel("t [s]")
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    if kstep_rmse:
        ax = axes[2]
        k = np.arange(1, len(kstep_rmse) + 1)
        ax.plot(k, kstep_rmse, color="tab:green", marker="." if len(k) < 30 else None)
        ax.set_xlabel("steps ahead k (open loop)")
        ax.set_ylabel(f"RMSE$^k$ of {pred.target}")
        ax.set_yscale("log" if min(kstep_rmse) > 0 else "linear")
        ax.grid(True, which="both", alpha=0.3)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _value(t):
    v = t.detach().reshape(-1).tolist()
    return v[0] if t.dim() == 0 else v


def model_info(model: DynamicsModel) -> dict:
    """The summary of `dfsb info` / `fit --json`: a JSON-able dict."""
    cfg, spec, gp = model.config, model.spec, model.gp
    hyper = {}
    for name, p in gp.named_parameters():
        if name == "log_noise":
            continue
        key = name.replace("log_", "") if "log_" in name else name
        value = p.detach().exp() if "log_" in name else p.detach()
        hyper[key] = _value(value)
    report = model.report
    physics = None
    if model.physics is not None:
        physics = {"target": model.physics.target,
                   "terms": [t.describe() for t in model.physics.terms]}
    return {
        "kind": cfg.kind, "task": spec.task, "target": spec.target,
        "positions": list(spec.positions), "inputs": list(spec.inputs),
        "lags": spec.lags, "input_lags": spec.input_lags, "dt": cfg.dt,
        "periodic": list(cfg.periodic), "r_kind": cfg.r_kind, "prior_mean": cfg.prior_mean,
        "windows": int(gp.X.shape[0]),
        "noise_var": gp.target_noise_var,
        "hyperparameters": hyper,
        "nll": report.nll if report else None,
        "fit_seconds": report.seconds if report else None,
        "evaluations": report.evaluations if report else None,
        "physics": physics,
        "arx": sorted(cfg.extra.get("arx", {})),
        "calibration": model.calibration.to_json(),
        "rbf_guard": cfg.extra.get("rbf_guard"),
        "range_guard": cfg.extra.get("range_guard"),
        "training_range": cfg.extra.get("training_range"),
        "prior_mean_choice": cfg.extra.get("prior_mean_choice"),
    }


def guard_text(guard: dict) -> str:
    """The RBF guard's record (``DynamicsModel.guard_rbf``) as one clause: held-out RMSE of the
    SP and of its PI part alone, per design."""
    return "held-out RMSE: " + "; ".join(f"{d} sp {r['sp']:.4g} / pi {r['pi']:.4g}"
                                         for d, r in guard["held_out"].items())


def range_guard_text(guard: dict) -> str:
    """The range guard's record (``DynamicsModel.guard_range``) as one clause: held-out RMSE of
    the ML-II fit, the range-bounded refit and the conditioning mean, per design."""
    return "held-out RMSE: " + "; ".join(f"{d} ML-II {r['ml']:.4g} / bounded {r['capped']:.4g} / "
                                         f"mean {r['mean']:.4g}" for d, r in guard["held_out"].items())


def format_info(info: dict) -> str:
    """`dfsb info` without --json: one fact per line."""
    lines = [f"kind        {info['kind']} ({info['task']}, target {info['target']})",
             f"positions   {', '.join(info['positions'])}"
             + (f"   inputs {', '.join(info['inputs'])}" if info["inputs"] else ""),
             f"lags        {info['lags']} (input lags {info['input_lags']}), dt {info['dt']:.6g} s",
             f"windows     {info['windows']}"]
    if info.get("prior_mean") == "reference" and info["task"] == "forward":
        lines.append(f"prior mean  the constant-velocity reference, {info['target']}_k - "
                     f"{info['target']}_(k-1)")
    choice = info.get("prior_mean_choice")
    if choice and choice["held_out"]:
        lines.append(f"prior mean  {choice['chosen']} chosen on held-out windows (RMSE constant / "
                     "reference: " + "; ".join(f"{d} {r['constant']['rmse']:.4g} / "
                                               f"{r['reference']['rmse']:.4g}"
                                               for d, r in choice["held_out"].items()) + ")")
    if info["nll"] is not None:
        lines.append(f"fit         NLL/n {info['nll']:.4f}, {info['fit_seconds']:.1f} s, "
                     f"{info['evaluations']} evaluations")
    lines.append(f"noise var   {info['noise_var']:.4g}")
    guard = info.get("rbf_guard")
    if guard:
        lines.append(f"rbf guard   {'kept' if guard['kept'] else 'switched off (the PI part alone)'}"
                     f" ({guard_text(guard)})")
    guard = info.get("range_guard")
    if guard:
        lines.append(f"range guard {'the range-bounded refit' if guard['capped'] else 'ML-II kept'}"
                     f" (lengthscales <= {guard['cap']:g} x the training range; "
                     f"{range_guard_text(guard)})")
    c = info.get("calibration") or {}
    if c.get("n"):
        held = "; ".join(f"{f['how']}: {f['n']} windows, scale {f['raw']:.3g}, "
                         f"{100 * f['coverage_2sigma']:.1f} % within 2 std"
                         for f in c["by_fold"].values())
        lines.append(f"calibration predictive std x {c['scale']:.3g} (held out: {held})")
        lat = c.get("latent")
        if c.get("method") == "latent" and lat:
            lines.append(f"            method latent: std x max({c['scale']:.3g}, sqrt({lat['alpha']:.3g} "
                         f"(1 + {lat['rho']:.3g} r) / (1 + r))), r = latent / noise variance")
        inp = c.get("input_noise")
        if inp:
            sx = ", ".join(f"{p} {math.sqrt(v):.3g}" for p, v in zip(inp["positions"], inp["var"]))
            lines.append(f"            input noise ({inp['source']}): std x {inp['scale']:.3g} of "
                         f"sqrt(latent + {inp['beta']:.3g} noise + g^T Sigma_x g), Sigma_x std {sx}")
        slow = c.get("low_speed")
        if slow:
            parts = ", ".join(f"{p} a = {a:.3g}, s = {s:.3g} {p} units per s" for p, a, s in
                              zip(slow["positions"], slow["a"], slow["s"]))
            lines.append(f"            low-speed noise ({slow['variant']}): std x {slow['scale']:.3g}, "
                         f"noise x (1 + sum a exp(-(v / s)^2)) / {slow['norm']:.3g}; {parts}")
        fast = c.get("high_speed")
        if fast:
            parts = ", ".join(f"{p} b = {b:.3g} at r = {r:.3g} {p} units per s" for p, b, r in
                              zip(fast["positions"], fast["b"], fast["r"]))
            phi = {"beyond": "(max(0, v - m) / r)^2, m the training windows' largest speed",
                   "typical": "(max(0, v - r) / r)^2, 0 up to the training windows' RMS speed"
                   }.get(fast.get("form"), "(v / r)^2")
            lines.append(f"            high-speed noise ({fast['variant']}): variance + {fast['unit']:.3g} "
                         f"x sum b {phi}; {parts}")
        floor = c.get("variance_floor")
        if floor:
            to = ("their profile-likelihood bounds" if floor["margin"] in ("profile", "sandwich")
                  else f"start - {floor['margin']:g}")
            lines.append(f"            variance floor: {floor['terms']} pruned physics scales raised to "
                         f"{to} for the variance (the mean unchanged)")
            hac = floor.get("sandwich") or {}
            if "bandwidth" in hac:
                lines.append(f"            + the physics weights' HAC sandwich excess (Bartlett bandwidth "
                             f"{hac['bandwidth']:.3g}, rank {hac['rank']}, training variance x {hac['ratio']:.3g})")
    else:
        lines.append(f"calibration none (std x 1: {c.get('folds', 'not measured')})")
    for name, v in info["hyperparameters"].items():
        vals = v if isinstance(v, list) else [v]
        text = ", ".join(f"{x:.4g}" for x in vals[:8]) + (", ..." if len(vals) > 8 else "")
        lines.append(f"  {name} = {text}")
    if info["physics"]:
        lines.append(f"physics     target {info['physics']['target']}: "
                     + " + ".join(f"[{t}]" for t in info["physics"]["terms"]))
    if info["arx"]:
        lines.append(f"arx         {', '.join(info['arx'])}")
    for i, (name, qs) in enumerate((info.get("training_range") or {}).items()):
        ranges = ", ".join(f"{q} [{lo:.4g}, {hi:.4g}]" for q, (lo, hi) in qs.items())
        lines.append(f"{'trained on' if i == 0 else '':<11} {name}: {ranges}")
    return "\n".join(lines)
