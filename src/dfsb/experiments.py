"""The study (`dfsb reproduce`): the paper's Section 2.1 experiment on the simulated plant.

Stages: data (standard D_sin/D_trw sets from the plant) -> alpha ARX -> choice of R and M for
f_NP by validation on training data -> all models -> one-step nRMSE (Figure 1) -> 100-step
open-loop rollouts with particles (Figure 2) -> iLQG swing-up (Figure 5) -> results.json and
report.md. Everything goes through the library's public API.
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from . import __version__
from .arx import ARXModel
from .data import Trajectory, WindowSpec, save_trajectory
from .errors import DfsbError
from .figures import fig1_nrmse, fig2_kstep, fig_rollout_particles
from .metrics import diverged_fraction, kstep_band, kstep_median_abs, kstep_rmse, nrmse, rmse
from .model import DynamicsModel
from .physics import PhysicalModel
from .rollout import default_starts, history_needed, rollout

PAPER_NRMSE = {"D_sin": {"der": 0.091, "np": 0.085, "pi": 0.084, "sp": 0.083},
               "D_trw": {"der": 0.174, "np": 0.305, "pi": 0.102, "sp": 0.085}}
MAIN_KINDS = ("der", "np", "pi", "sp")
EXTRA_KINDS = ("pi-der", "sp-der")
R_KINDS = ("identity", "diagonal", "lowrank", "structured")
DIVERGED_RAD = 0.5   # a rollout whose theta is this far off after 100 steps counts as diverged


@dataclass(frozen=True)
class StudySettings:
    """Sizes of the study; `quick` fits `make demo` into a few minutes on 2 cores."""

    max_points: int            # training windows per model
    select_points: int         # windows for the R / M selection fits
    lags_grid: tuple[int, ...]  # M candidates for f_NP
    max_iter: int              # L-BFGS iterations
    horizon: int = 100         # k-step rollouts
    starts: int = 40           # rollout starting points per test set
    particles: int = 20        # Monte-Carlo particles per start
    swingup_iters: int | None = None   # iLQG iterations (None: dfsb.tasks.furuta's defaults)
    swingup_gif: bool = True

    @classmethod
    def for_mode(cls, quick: bool) -> "StudySettings":
        if quick:
            return cls(max_points=800, select_points=400, lags_grid=(10,), max_iter=80,
                       starts=30, particles=10)
        return cls(max_points=2000, select_points=800, lags_grid=(6, 10, 14), max_iter=200)


def furuta_physics() -> PhysicalModel:
    """The Furuta pendulum's theta forward model (eq. 7 with DESIGN.md's erratum), shipped."""
    text = resources.files("dfsb").joinpath("furuta.toml").read_text()
    return PhysicalModel.from_toml(text, "dfsb/furuta.toml")


def furuta_spec(lags: int) -> WindowSpec:
    """x_{k-} = [alpha_{k-}, theta_{k-}], target Delta theta_{k+1} (Section 2.1)."""
    return WindowSpec(task="forward", target="theta", positions=("alpha", "theta"), lags=lags)


def split(traj: Trajectory, fraction: float) -> tuple[Trajectory, Trajectory]:
    """The first `fraction` of a trajectory and the rest (for validation)."""
    n = int(len(traj) * fraction)
    return traj.segment(0, n, "fit"), traj.segment(n, None, "validation")


class Stages:
    """Progress per stage on stderr and wall time per stage for the report."""

    def __init__(self, quiet: bool):
        self.quiet, self.times, self.t0 = quiet, {}, time.perf_counter()

    def run(self, name: str, fn, *args, **kwargs):
        if not self.quiet:
            print(f"[dfsb reproduce] {name} ...", file=sys.stderr, flush=True)
        t = time.perf_counter()
        out = fn(*args, **kwargs)
        self.times[name] = round(time.perf_counter() - t, 2)
        if not self.quiet:
            print(f"[dfsb reproduce] {name}: {self.times[name]:.1f} s", file=sys.stderr, flush=True)
        return out


def make_model(kind: str, lags: int, dt: float, r_kind: str = "structured") -> DynamicsModel:
    return DynamicsModel.create(kind, furuta_spec(lags), dt, physics=furuta_physics(),
                                r_kind=r_kind, periodic=("theta",))


def fit_model(kind, train, dt, settings, seed, *, lags, r_kind="structured", max_points=None,
              quiet=True):
    model = make_model(kind, lags, dt, r_kind)
    progress = None
    if not quiet:
        def progress(evals, loss, _kind=kind):
            if evals % 25 == 0:
                print(f"    {_kind}: {evals} evaluations, NLL/n {loss:.4f}", file=sys.stderr, flush=True)
    model.fit(train, max_points=max_points or settings.max_points, max_iter=settings.max_iter,
              seed=seed, progress=progress)
    return model


def one_step_nrmse(model: DynamicsModel, traj: Trajectory) -> float:
    w = model.windows([traj], max_points=None)
    mean, _ = model.predict(w.X, with_var=False)
    return nrmse(mean.numpy(), w.y)


def select_np(train: Trajectory, dt: float, settings: StudySettings, seed: int, quiet: bool) -> dict:
    """Choose R and M of f_NP by validation nRMSE on the last quarter of the training data."""
    fit_part, val_part = split(train, 0.75)
    table = {}
    for lags in settings.lags_grid:
        for r_kind in R_KINDS:
            m = fit_model("np", [fit_part], dt, settings, seed, lags=lags, r_kind=r_kind,
                          max_points=settings.select_points)
            table[f"{r_kind}/M={lags}"] = {"r_kind": r_kind, "lags": lags,
                                           "validation_nrmse": one_step_nrmse(m, val_part)}
            if not quiet:
                print(f"    np {r_kind} M={lags}: validation nRMSE "
                      f"{table[f'{r_kind}/M={lags}']['validation_nrmse']:.4f}", file=sys.stderr)
    best = min(table.values(), key=lambda r: r["validation_nrmse"])
    return {"table": table, "r_kind": best["r_kind"], "lags": best["lags"]}


def arx_report(arx: ARXModel, tests: dict[str, Trajectory], horizon: int) -> dict:
    out = {"na": arx.na, "nb": arx.nb, "coef": [float(c) for c in arx.coef]}
    for name, tr in tests.items():
        q = tr.column(arx.output)
        one = rmse(*arx.one_step(tr))
        starts = np.linspace(arx.lags, len(tr) - horizon - 2, 30).astype(int)
        errs = [arx.simulate(tr, s, horizon)[-1] - q[s + horizon] for s in starts]
        out[name] = {"one_step_rmse": one, f"rmse_{horizon}": float(np.sqrt(np.mean(np.square(errs))))}
    return out


def reproduce(out: Path, *, quick: bool = False, seed: int = 0, quiet: bool = False,
              settings: StudySettings | None = None) -> dict:
    """Run the whole study and write results.json, report.md and the figures into `out`."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DfsbError(f"{out}: cannot create the output folder ({exc.strerror})") from None
    settings = settings or StudySettings.for_mode(quick)
    np.random.seed(seed)
    torch.manual_seed(seed)
    st = Stages(quiet)
    from .plant import standard_datasets

    data = st.run("simulate the standard data sets", standard_datasets, seed, quick)
    (out / "data").mkdir(exist_ok=True)
    for name, tr in data.items():
        save_trajectory(tr, out / "data" / f"{name}.npz")
    train, tests = data["train"], {"D_sin": data["D_sin"], "D_trw": data["D_trw"]}
    dt = train.dt

    arx = st.run("identify the alpha ARX model", ARXModel.select, [train], "alpha", "u",
                 horizon=settings.horizon)
    arx_info = arx_report(arx, tests, settings.horizon)

    choice = st.run("choose R and M of f_NP (validation)", select_np, train, dt, settings, seed, quiet)
    lags, r_kind = choice["lags"], choice["r_kind"]

    models, fit_info = {}, {}
    for kind in MAIN_KINDS + EXTRA_KINDS:
        models[kind] = st.run(f"train {kind}", fit_model, kind, [train], dt, settings, seed,
                              lags=lags, r_kind=r_kind, quiet=quiet)
        models[kind].attach_arx(arx)
        models[kind].save(out / "models" / f"{kind}.pt")
        rep = models[kind].report
        fit_info[kind] = {"seconds": rep.seconds, "evaluations": rep.evaluations, "nll": rep.nll,
                          "n": int(models[kind].gp.X.shape[0])}

    def evaluate_all():
        return {name: {kind: one_step_nrmse(m, tr) for kind, m in models.items()}
                for name, tr in tests.items()}
    table = st.run("one-step nRMSE", evaluate_all)

    def rollouts():
        res, known = {}, {}
        for name, tr in tests.items():
            starts = default_starts(tr, models["sp"], settings.horizon, settings.starts)
            starts = starts[starts >= max(history_needed(m, {"alpha": arx}) for m in models.values())]
            res[name], known[name] = {}, {}
            for kind, m in models.items():
                t0 = time.perf_counter()
                res[name][kind] = rollout(m, tr, settings.horizon, starts=starts,
                                          predictors={"alpha": arx}, particles=settings.particles,
                                          seed=seed)
                # the same starts with alpha from the file: the theta model's own error, without ARX's
                known[name][kind] = kstep_rmse(rollout(m, tr, settings.horizon, starts=starts,
                                                       known=("alpha",)).errors)
                if not quiet:
                    print(f"    {name} {kind}: {len(starts)} starts x {1 + settings.particles} rollouts, "
                          f"RMSE^{settings.horizon} {kstep_rmse(res[name][kind].errors)[-1]:.3f} rad "
                          f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr, flush=True)
        return res, known
    rolls, known = st.run("100-step open-loop rollouts", rollouts)

    kstep = {name: {k: kstep_rmse(r.errors) for k, r in by.items()} for name, by in rolls.items()}
    bands = {name: {k: kstep_band(r.errors, seed=seed) for k, r in by.items()} for name, by in rolls.items()}

    signal = {name: signal_floor(tr) for name, tr in tests.items()}
    fig1_nrmse(table, PAPER_NRMSE, out / "fig1_nrmse.png",
               floors={name: f["nrmse_floor"] for name, f in signal.items()})
    fig2_kstep(kstep["D_trw"], bands["D_trw"], dt, out / "fig2_kstep.png")
    r = rolls["D_trw"]["sp"]
    i = int(np.argmin(np.abs(r.starts - np.median(r.starts))))
    steps = np.arange(1, settings.horizon + 1) * dt
    fig_rollout_particles(steps, r.truth[i], r.mean[i], None if r.particles is None else r.particles[i],
                          out / "fig_rollout_sp.png", "f_SP, one 100-step rollout on D_trw")

    swing = st.run("iLQG swing-up", run_swingup, models["sp"], arx, out, seed, quick, quiet,
                   settings)

    results = {
        "nrmse": {name: {k: float(table[name][k]) for k in MAIN_KINDS} for name in tests},
        "nrmse_extra": {name: {k: float(table[name][k]) for k in EXTRA_KINDS} for name in tests},
        "kstep_rmse": {"D_trw": {k: [float(v) for v in kstep["D_trw"][k]] for k in ("np", "pi", "sp")}},
        "kstep_rmse_extra": {name: {k: [float(v) for v in kstep[name][k]] for k in kstep[name]
                                    if name != "D_trw" or k not in ("np", "pi", "sp")}
                             for name in kstep},
        "kstep_rmse_known_alpha": {name: {k: [float(x) for x in v] for k, v in by.items()}
                                   for name, by in known.items()},
        "kstep_median_abs": {name: {k: [float(x) for x in kstep_median_abs(r.errors)] for k, r in by.items()}
                             for name, by in rolls.items()},
        "kstep_diverged": {name: {k: diverged_fraction(r.errors, DIVERGED_RAD) for k, r in by.items()}
                           for name, by in rolls.items()},
        "test_signal": signal,
        "swingup": swing["keys"],
        "swingup_detail": swing.get("detail", {}),
        "np_selection": choice,
        "alpha_arx": arx_info,
        "fits": fit_info,
        "settings": {**settings.__dict__, "quick": quick, "seed": seed, "lags": lags, "r_kind": r_kind},
        "timings_s": st.times,
        "claims": claims(table, kstep["D_trw"], kstep,
                         errors={name: {k: r.errors for k, r in by.items()} for name, by in rolls.items()},
                         seed=seed),
        "environment": {"dfsb": __version__, "python": platform.python_version(),
                        "torch": torch.__version__, "threads": torch.get_num_threads()},
    }
    results["timings_s"]["total"] = round(time.perf_counter() - st.t0, 2)
    _write_json(out / "results.json", results)
    (out / "report.md").write_text(report_markdown(results))
    if not quiet:
        print(f"[dfsb reproduce] done in {results['timings_s']['total']:.0f} s: {out}/results.json, "
              f"report.md, fig1_nrmse.png, fig2_kstep.png, fig5_swingup.png", file=sys.stderr)
    return results


def run_swingup(model, arx, out: Path, seed: int, quick: bool, quiet: bool,
                study: StudySettings) -> dict:
    """Figure 5 and the swing-up keys; `success: false` with the reason if control is missing."""
    try:
        from .tasks.furuta import swingup_on_plant
    except ImportError as exc:
        from .figures import fig5_swingup
        fig5_swingup(np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1), -1, 1,
                     out / "fig5_swingup.png", False)
        return {"keys": {"success": False, "final_theta_error": float("nan"),
                         "predicted_vs_plant_rmse": float("nan")},
                "detail": {"note": f"iLQG swing-up not available in this build ({exc})"}}
    from .tasks.furuta import SwingupSettings
    options = (SwingupSettings(max_iter=study.swingup_iters, starts=1)
               if study.swingup_iters is not None else None)
    return swingup_on_plant(model, arx, out, seed=seed, quick=quick, quiet=quiet,
                            settings=options, gif=study.swingup_gif)


def signal_floor(traj: Trajectory) -> dict:
    """std of the one-step target and the nRMSE that the encoder alone costs on it.

    A perfect model still errs by the measurement noise of theta_{k+1}: quantisation (uniform,
    step q: variance q^2/12) plus the additive noise. nRMSE divides by std(Delta theta), so a test
    set on which the pendulum swings less has a higher floor.
    """
    from .plant.params import FurutaParams
    p = FurutaParams.from_dict(traj.meta["plant"]) if "plant" in traj.meta else FurutaParams()
    std = float(np.std(np.diff(traj.column("theta"))))
    noise = math.sqrt(p.encoder_step ** 2 / 12 + p.noise_std ** 2)
    return {"std_delta_theta": std, "encoder_noise_rmse": noise, "nrmse_floor": noise / std}


def parts_ratio_band(e_sp: np.ndarray, e_pi: np.ndarray, e_np: np.ndarray, *, draws: int = 1000,
                     seed: int = 0) -> dict:
    """Bootstrap over rollout starts of rho_k = RMSE^k_SP / min(RMSE^k_PI, RMSE^k_NP): the starts
    (rows of the (S, K) error arrays) resampled with replacement, the same rows for the three
    models. Returns the 5 / 50 / 95 % points of max_k rho_k, the largest width of the per-k 90 %
    interval, and that interval at the last k."""
    rng = np.random.default_rng(seed)
    S = e_sp.shape[0]
    worst, per_k = np.empty(draws), np.empty((draws, e_sp.shape[1]))
    for d in range(draws):
        i = rng.integers(0, S, S)
        rms = [np.sqrt(np.mean(e[i] ** 2, axis=0)) for e in (e_sp, e_pi, e_np)]
        per_k[d] = rms[0] / np.minimum(rms[1], rms[2])
        worst[d] = per_k[d].max()
    lo, hi = np.percentile(per_k, [5, 95], axis=0)
    return {"worst_k": [float(x) for x in np.percentile(worst, [5, 50, 95])],
            "widest_k_interval": float((hi - lo).max()),
            "last_k": [float(lo[-1]), float(hi[-1])]}


def claims(table: dict, kstep_trw: dict, kstep: dict | None = None, *, errors: dict | None = None,
           seed: int = 0) -> dict:
    """The study's claims (issues 4 and 11), each true or false, with the numbers behind it.

    `kstep`: RMSE^k by test set and model, for issue 11's "SP never worse than its parts":
    SP <= 1.02 min(PI, NP) one step on both test sets, and at every k of the rollouts.
    `errors`: the rollouts' per-start errors by test set and model; adds the bootstrap of
    SP / min(PI, NP) over the starts (`parts_ratio_band`), how far chance alone moves the ratio.
    """
    s, t = table["D_sin"], table["D_trw"]
    r100 = {k: float(v[-1]) for k, v in kstep_trw.items()}

    def sp_over_best_other(scores: dict) -> float:
        """SP over the best of the other main models (< 1: SP ahead, <= 1: SP lowest)."""
        return float(scores["sp"] / min(scores[k] for k in MAIN_KINDS if k in scores and k != "sp"))

    ratio = {"D_sin": sp_over_best_other(s), "D_trw": sp_over_best_other(t),
             "rmse_100": sp_over_best_other(r100)}
    parts_one = {name: float(table[name]["sp"] / min(table[name]["pi"], table[name]["np"]))
                 for name in ("D_sin", "D_trw")}
    out = {
        "sp_lowest_nrmse_D_sin": bool(ratio["D_sin"] <= 1.0),
        "sp_lowest_nrmse_D_trw": bool(ratio["D_trw"] <= 1.0),
        "sp_trw_within_30pct_of_sin": bool(t["sp"] <= 1.3 * s["sp"]),
        "der_30pct_worse_than_sp_on_D_trw": bool(t["der"] >= 1.3 * t["sp"]),
        "sp_lowest_rmse_at_100_steps": bool(ratio["rmse_100"] <= 1.0),
        "sp_within_2pct_of_its_parts_one_step": bool(max(parts_one.values()) <= 1.02),
        "rmse_100": r100,
        "sp_over_best_other": ratio,   # how close each comparison is
        "sp_over_best_part_one_step": parts_one,
    }
    if kstep is not None:
        worst = {name: float(np.max(np.asarray(by["sp"]) / np.minimum(np.asarray(by["pi"]),
                                                                      np.asarray(by["np"]))))
                 for name, by in kstep.items()}
        out["sp_within_2pct_of_its_parts_every_k"] = bool(max(worst.values()) <= 1.02)
        out["sp_over_best_part_worst_k"] = worst
    if errors is not None:
        out["sp_over_best_part_bootstrap"] = {
            name: parts_ratio_band(by["sp"], by["pi"], by["np"], seed=seed)
            for name, by in errors.items() if all(k in by for k in ("sp", "pi", "np"))}
    return out


def _write_json(path: Path, obj) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=lambda o: None if o != o else o))
    os.replace(tmp, path)


def _kstep_row(kind: str, v) -> str:
    """A markdown row of RMSE^k at k = 1, 10, 50, 100."""
    return f"| {kind} | " + " | ".join(f"{v[i - 1]:.4g}" for i in (1, 10, 50, 100) if i <= len(v)) + " |"


def report_markdown(r: dict) -> str:
    """report.md: tables, figures, the paper's numbers beside ours, settings, timings."""
    n, p = r["nrmse"], PAPER_NRMSE
    lines = ["# dfsb reproduce: derivative-free semiparametric GP models on the simulated Furuta pendulum",
             "", f"Settings: {'quick' if r['settings']['quick'] else 'full'} run, seed "
             f"{r['settings']['seed']}, M = {r['settings']['lags']} lags, R = {r['settings']['r_kind']}, "
             f"{r['settings']['max_points']} training windows per model, total "
             f"{r['timings_s']['total']:.0f} s.", "",
             "## One-step nRMSE (Figure 1)", "",
             "| test set | model | dfsb (simulated plant) | paper (real robot) |", "| --- | --- | --- | --- |"]
    for name in n:
        for k in MAIN_KINDS:
            lines.append(f"| {name} | {k} | {n[name][k]:.4f} | {p[name][k]:.3f} |")
        for k in EXTRA_KINDS:
            lines.append(f"| {name} | {k} (derivative features) | {r['nrmse_extra'][name][k]:.4f} | - |")
    lines += ["", "What a perfect model would score (the encoder's quantisation and noise on theta_{k+1}, "
              "divided by std(Delta theta)), and SP's nRMSE in units of it:", "",
              "| test set | std(Delta theta) [rad] | nRMSE floor | SP / floor |", "| --- | --- | --- | --- |"]
    for name, f in r["test_signal"].items():
        lines.append(f"| {name} | {f['std_delta_theta']:.4f} | {f['nrmse_floor']:.4f} | "
                     f"{n[name]['sp'] / f['nrmse_floor']:.2f} |")
    lines += ["", "![Figure 1](fig1_nrmse.png)", "", "## k-step open-loop RMSE of theta on D_trw (Figure 2)",
              "", "alpha is predicted by the ARX model during rollouts (as in control).", "",
              "| model | k = 1 | k = 10 | k = 50 | k = 100 |", "| --- | --- | --- | --- | --- |"]
    ks = {**r["kstep_rmse"]["D_trw"], **r["kstep_rmse_extra"].get("D_trw", {})}
    for k, v in ks.items():
        lines.append(_kstep_row(k, v))
    lines += ["", f"RMSE^k is dominated by the few rollouts that leave the data (e.g. over the top in the "
              f"model, not on the plant). Robust view of the same rollouts: median |error| and the share "
              f"of starts more than {DIVERGED_RAD} rad off after 100 steps:", "",
              "| model | median k = 10 | median k = 50 | median k = 100 | diverged |", "| --- | --- | --- | --- | --- |"]
    for k, v in r["kstep_median_abs"]["D_trw"].items():
        lines.append(f"| {k} | {v[9]:.4g} | {v[49]:.4g} | {v[99]:.4g} | "
                     f"{100 * r['kstep_diverged']['D_trw'][k]:.0f} % |" if len(v) >= 100 else f"| {k} | - | - | - | - |")
    lines += ["", "The same rollouts with alpha taken from the file (the theta model's own error, without "
              "the ARX model's):", "", "| model | k = 1 | k = 10 | k = 50 | k = 100 |", "| --- | --- | --- | --- | --- |"]
    for k, v in r["kstep_rmse_known_alpha"]["D_trw"].items():
        lines.append(_kstep_row(k, v))
    lines += ["", "![Figure 2](fig2_kstep.png)", "", "![one rollout with particles](fig_rollout_sp.png)", "",
              "## Claims of the paper, checked on this plant", ""]
    for key, val in r["claims"].items():
        if not isinstance(val, dict):
            lines.append(f"- {key.replace('_', ' ')}: **{'holds' if val else 'does not hold'}**")
    m = r["claims"]["sp_over_best_other"]
    lines += ["", f"SP over the best other model (< 1: SP ahead): nRMSE D_sin {m['D_sin']:.3f}, "
              f"D_trw {m['D_trw']:.3f}, RMSE^100 on D_trw {m['rmse_100']:.3f}. SP over its own D_sin: "
              f"{r['nrmse']['D_trw']['sp'] / r['nrmse']['D_sin']['sp']:.2f}."]
    band = r["claims"].get("sp_over_best_part_bootstrap", {})
    if band:
        lines += ["", "SP / min(PI, NP) at its worst k, bootstrap over the rollout starts (5 / 50 / 95 %): "
                  + "; ".join(f"{name} {b['worst_k'][0]:.2f} / {b['worst_k'][1]:.2f} / {b['worst_k'][2]:.2f}"
                              for name, b in band.items()) + "."]
    sw = r["swingup"]
    lines += ["", "## iLQG swing-up (Figure 5)", "",
              f"success: **{sw['success']}**, final |theta - pi| = {sw['final_theta_error']:.3f} rad, "
              f"predicted-vs-plant RMSE (first 100 steps) = {sw['predicted_vs_plant_rmse']:.3f} rad.", ""]
    if r["swingup_detail"].get("note"):
        lines += [f"Note: {r['swingup_detail']['note']}", ""]
    lines += ["![Figure 5](fig5_swingup.png)", "", "## Choice of R and M for f_NP (validation nRMSE)", "",
              "| R / M | validation nRMSE |", "| --- | --- |"]
    for key, row in r["np_selection"]["table"].items():
        lines.append(f"| {key} | {row['validation_nrmse']:.4f} |")
    a = r["alpha_arx"]
    lines += ["", "## alpha ARX model", "", f"na = {a['na']}, nb = {a['nb']}.", "",
              "| test set | one-step RMSE [rad] | 100-step RMSE [rad] |", "| --- | --- | --- |"]
    for name in ("D_sin", "D_trw"):
        lines.append(f"| {name} | {a[name]['one_step_rmse']:.2e} | {a[name]['rmse_100']:.2e} |")
    lines += ["", "## Wall time per stage", "", "| stage | seconds |", "| --- | --- |"]
    lines += [f"| {k} | {v:.1f} |" for k, v in r["timings_s"].items()]
    lines += ["", "## Training", "", "| model | windows | evaluations | NLL/n | seconds |", "| --- | --- | --- | --- | --- |"]
    lines += [f"| {k} | {v['n']} | {v['evaluations']} | {v['nll']:.4f} | {v['seconds']:.1f} |"
              for k, v in r["fits"].items()]
    lines.append("")
    return "\n".join(lines)
