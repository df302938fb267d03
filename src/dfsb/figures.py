"""Figures of the study, drawn like the paper's Figures 1, 2 and 5 (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

COLOURS = {"der": "#7f7f7f", "np": "#1f77b4", "pi": "#2ca02c", "sp": "#d62728",
           "pi-der": "#98df8a", "sp-der": "#ff9896"}
LABELS = {"der": "$f_{der}$", "np": "$f_{NP}$", "pi": "$f_{PI}$", "sp": "$f_{SP}$",
          "pi-der": "$f_{PI}$ (der. feat.)", "sp-der": "$f_{SP}$ (der. feat.)"}


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def fig1_nrmse(nrmse: dict, paper: dict, path: Path, kinds=("der", "np", "pi", "sp"),
               floors: dict | None = None) -> None:
    """Bar plot of one-step nRMSE per model on D_sin and D_trw, the paper's values beside;
    `floors[name]`: the nRMSE of a perfect model (encoder noise), drawn as a dashed line."""
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(6.4, 5.6), sharex=True)
    x = np.arange(len(kinds))
    for ax, name in zip(axes, ("D_sin", "D_trw")):
        ours = [nrmse[name][k] for k in kinds]
        bars = ax.bar(x - 0.18, ours, 0.36, color=[COLOURS[k] for k in kinds], label="dfsb (simulated plant)")
        ax.bar(x + 0.18, [paper[name][k] for k in kinds], 0.36, color="white",
               edgecolor=[COLOURS[k] for k in kinds], hatch="//", label="paper (real robot)")
        for b, v in zip(bars, ours):
            ax.text(b.get_x() + b.get_width() / 2, v, f"{v:.3f}", ha="center", va="bottom", fontsize=8)
        if floors and name in floors:
            ax.axhline(floors[name], color="k", ls="--", lw=0.9, label="encoder noise floor")
        ax.set_ylabel("nRMSE")
        ax.set_title(f"{name}: one-step $\\Delta\\theta$")
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[1].set_xticks(x, [LABELS[k] for k in kinds])
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def fig2_kstep(kstep: dict, bands: dict, dt: float, path: Path, kinds=("np", "pi", "sp")) -> None:
    """RMSE^k of open-loop rollouts on D_trw, k = 1..K, with bootstrap bands over starts."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for k in kinds:
        r = np.asarray(kstep[k])
        steps = np.arange(1, len(r) + 1)
        ax.plot(steps, r, color=COLOURS[k], label=LABELS[k])
        lo, hi = bands[k]
        ax.fill_between(steps, lo, hi, color=COLOURS[k], alpha=0.2)
    ax.set_xlabel(f"k (steps of {dt * 1e3:.2f} ms)")
    ax.set_ylabel("RMSE$^k$ of $\\theta$ [rad]")
    ax.set_yscale("log")
    ax.set_title("D_trw: open-loop k-step prediction")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def fig_rollout_particles(t, truth, mean, particles, path: Path, title: str) -> None:
    """One rollout with its Monte-Carlo particle band (5-95 %)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.4))
    ax.plot(t, truth, "k", label="plant")
    ax.plot(t, mean, color=COLOURS["sp"], label="mean rollout")
    if particles is not None and len(particles):
        lo, hi = np.quantile(particles, [0.05, 0.95], axis=0)
        ax.fill_between(t, lo, hi, color=COLOURS["sp"], alpha=0.25, label="particles 5-95 %")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("$\\theta$ [rad]")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def fig5_swingup(t, theta_plan, theta_plant, u, u_min, u_max, path: Path, success: bool, *,
                 horizon: float | None = None, target: float | None = None, alpha=None,
                 alpha_plan=None, window: tuple[float, float] | None = None,
                 rmse: float | None = None) -> None:
    """Figure 5: planned (model) vs plant theta of an open-loop iLQG swing-up, and the
    set-points within their bounds (with the wrist angle alpha, measured and predicted).

    ``horizon``: end of the plan (s), a vertical line; ``target``: the planned upright angle
    (+pi or -pi); ``window``: the (start, end) times where success is looked for, shaded;
    ``rmse``: predicted-vs-plant RMSE for the title.  All keywords are optional.
    """
    plt = _plt()
    t = np.asarray(t, dtype=float)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.0, 5.6), sharex=True,
                                 gridspec_kw={"height_ratios": [3, 2]})
    a1.plot(t[: len(theta_plant)], theta_plant, "k", label="plant (open loop)")
    a1.plot(t[: len(theta_plan)], theta_plan, "--", color=COLOURS["sp"], label="SP model (plan)")
    for y in (np.pi, -np.pi):
        a1.axhline(y, color="0.6", lw=0.8)
    if target is not None:
        for y in (target - 0.3, target + 0.3):
            a1.axhline(y, color="0.6", lw=0.6, ls=":")
    for ax in (a1, a2):
        if horizon is not None:
            ax.axvline(horizon, color="0.4", lw=0.8, ls="--")
        if window is not None:
            ax.axvspan(window[0], window[1], color="C2", alpha=0.12, lw=0)
    title = "iLQG swing-up" + (" (success)" if success else " (not reached)")
    if rmse is not None and np.isfinite(rmse):
        title += f", RMSE first 100 steps {rmse:.3f} rad"
    a1.set_title(title, fontsize=10)
    a1.set_ylabel("$\\theta$ [rad]")
    a1.legend(fontsize=8, loc="upper left")
    a1.grid(alpha=0.3)
    a2.step(t[: len(u)], u, where="post", color="C0", label="set-point u")
    if alpha is not None:
        a2.plot(t[: len(alpha)], alpha, color="C1", lw=1.0, label="$\\alpha$ (plant)")
    if alpha_plan is not None:
        a2.plot(t[: len(alpha_plan)], alpha_plan, "--", color="C3", lw=1.0, label="$\\alpha$ (ARX plan)")
    a2.axhline(u_min, color="r", lw=0.8, ls=":")
    a2.axhline(u_max, color="r", lw=0.8, ls=":", label="bounds")
    a2.set_xlabel("time [s]")
    a2.set_ylabel("wrist [rad]")
    a2.legend(fontsize=7, loc="upper left", ncol=2)
    a2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
