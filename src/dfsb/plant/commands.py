"""``dfsb simulate``: one excitation run on an embedded plant (Furuta or arm3), written to a data file."""

from __future__ import annotations

from pathlib import Path

from ..data import save_trajectory
from ..errors import DfsbError
from .excitation import run_excitation

__all__ = ["simulate_command"]


def simulate_command(
    excitation: str,
    duration: float,
    seed: int,
    out: str,
    plot: bool = False,
    gif: str | None = None,
    plant: str = "furuta",
) -> None:
    """Simulate ``excitation`` for ``duration`` s with ``seed`` on ``plant`` and write ``out``
    (.npz/.csv; meta = plant parameters). furuta (``sin`` = D_sin, ``trw`` = D_trw, ``whirl``):
    columns t, alpha, theta, u; with ``plot`` a PNG beside it (``out`` with suffix .png), with
    ``gif`` an animation there. arm3 (``sin``, ``reach``): columns t, q1, q2, q3, tau1, tau2,
    tau3, with ``plot`` a PNG of the joint angles and torques."""
    if plant == "arm3":
        from .arm3 import run_arm3

        if gif is not None:
            raise DfsbError("--gif renders the Furuta plant only")
        traj, truth = run_arm3(excitation, duration, seed)
        save_trajectory(traj, Path(out))
        if plot:
            from .viz import plot_columns

            plot_columns(traj, (("q1", "q2", "q3"), ("tau1", "tau2", "tau3")),
                         ("joint angle [rad]", "joint torque [N m]"), Path(out).with_suffix(".png"))
        return
    if plant != "furuta":
        raise DfsbError(f"unknown plant {plant!r} (choose furuta or arm3)")
    traj, truth = run_excitation(excitation, duration, seed)
    out_path = Path(out)
    save_trajectory(traj, out_path)
    if plot:
        from .viz import plot_run

        plot_run(traj, truth, out_path.with_suffix(".png"))
    if gif is not None:
        from .params import FurutaParams
        from .viz import render_gif

        try:
            render_gif(FurutaParams.from_dict(traj.meta["plant"]), truth, gif)
        except DfsbError as exc:
            raise DfsbError(f"{exc} (the data were written to {out_path})") from None
