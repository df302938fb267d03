"""Pictures of plant runs: a PNG of angles and set-points, a GIF rendered headless by MuJoCo."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import mujoco
import numpy as np

from ..data import Trajectory
from ..errors import DfsbError
from . import gl
from .mjcf import build_model
from .params import FurutaParams

__all__ = ["frame_renderer", "plot_columns", "plot_run", "render_gif"]


def plot_columns(measured: Trajectory, panels, ylabels, path: str | Path) -> Path:
    """PNG: one panel per group of columns against time (e.g. arm3's angles and torques)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(panels), 1, figsize=(10, 2.6 * len(panels)), sharex=True)
    for ax, names, label in zip(np.atleast_1d(axes), panels, ylabels):
        for name in names:
            ax.plot(measured.t, measured.column(name), lw=1.0, label=name)
        ax.set_ylabel(label)
        ax.legend(loc="upper right", fontsize=8)
    np.atleast_1d(axes)[-1].set_xlabel("t (s)")
    meta = measured.meta
    fig.suptitle(f"dfsb {meta.get('plant', 'plant')}: excitation {meta.get('excitation', '?')}, "
                 f"seed {meta.get('excitation_seed', meta.get('seed', '?'))}")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_run(measured: Trajectory, truth: dict[str, np.ndarray] | None, path: str | Path) -> Path:
    """PNG: set-point u, wrist alpha (and the base arm's true beta), pendulum theta."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    t = measured.t
    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    ax = axes[0]
    ax.plot(t, measured.column("u"), lw=1.0, label="u (set-point sent)")
    ax.plot(t, measured.column("alpha"), lw=1.0, label="alpha (wrist encoder)")
    if truth is not None:
        ax.plot(t, truth["beta"], lw=0.8, ls="--", label="beta (base arm, true, not measured)")
    ax.set_ylabel("rad")
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[1]
    ax.plot(t, measured.column("theta"), lw=1.0, color="C3", label="theta (pendulum encoder)")
    top = np.pi * (2 * np.arange(-20, 21) + 1)
    lo, hi = ax.get_ylim()
    for y in top[(top > lo) & (top < hi)]:
        ax.axhline(y, color="k", lw=0.5, ls=":")
    ax.set_ylabel("rad (pi = upright)")
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[2]
    if truth is not None:
        ax.plot(t, truth["beta"] - truth["alpha"], lw=0.8, color="C2", label="beta - alpha (compliance, true)")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_ylabel("rad")
    ax.set_xlabel("t (s)")
    meta = measured.meta
    fig.suptitle(f"dfsb plant: excitation {meta.get('excitation', '?')}, seed {meta.get('excitation_seed', meta.get('seed', '?'))}")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def frame_renderer(model: mujoco.MjModel, width: int = 320, height: int = 240) -> mujoco.Renderer:
    """A MuJoCo offscreen renderer in this process, or a DfsbError saying why there is none
    (MuJoCo picks its OpenGL backend, ``MUJOCO_GL``, when it is first imported: ``dfsb.plant.gl``)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return mujoco.Renderer(model, height, width)
        except Exception as exc:  # every backend fails in its own way
            raise DfsbError(
                f"cannot render on this machine with {gl.describe()} ({_one_line(exc)}); headless "
                f"rendering needs EGL or OSMesa (e.g. apt-get install libegl1 or libosmesa6), or "
                f"MUJOCO_GL=egl/osmesa set before mujoco is imported"
            ) from None


def _one_line(text: object) -> str:
    return " ".join(str(text).split())[:300] or "unknown error"


def render_gif(
    params: FurutaParams,
    truth: dict[str, np.ndarray],
    path: str | Path,
    fps: int = 35,
    max_seconds: float = 20.0,
) -> Path:
    """GIF of the true motion (first ``max_seconds``), replayed kinematically at ``fps``.

    Rendered in a fresh Python process, so that its OpenGL backend can be chosen headless
    (the user's ``MUJOCO_GL``, else EGL, then OSMesa) whatever this process imported, and a
    failing driver cannot take this process down. DfsbError when no backend works.
    """
    path = Path(path)
    backends = [gl.USER_CHOICE] if gl.USER_CHOICE else ["egl", "osmesa"]
    errors = []
    with tempfile.TemporaryDirectory() as tmp:
        job = Path(tmp) / "job.npz"
        np.savez(
            job,
            params=json.dumps(params.to_dict()),
            qpos=np.stack([truth["alpha"], truth["beta"] - truth["alpha"], truth["theta"]], axis=1),
            fps=fps,
            max_seconds=max_seconds,
        )
        for backend in backends:
            env = {**os.environ, "MUJOCO_GL": backend}
            env.pop("PYOPENGL_PLATFORM", None)
            proc = subprocess.run(
                [sys.executable, "-m", "dfsb.plant.viz", str(job), str(path)],
                env=env, capture_output=True, text=True, timeout=600,
            )
            if proc.returncode == 0:
                return path
            lines = [ln for ln in (proc.stderr or "").splitlines() if ln.strip()]
            errors.append(f"MUJOCO_GL={backend}: {_one_line(lines[-1] if lines else f'exit {proc.returncode}')}")
    raise DfsbError("cannot render a GIF on this machine (" + "; ".join(errors) + ")")


def _render_job(job: Path, out: Path) -> None:
    """The child process of :func:`render_gif`."""
    from PIL import Image

    spec = np.load(job)
    params = FurutaParams.from_dict(json.loads(str(spec["params"])))
    qpos = spec["qpos"]
    model = build_model(params)
    data = mujoco.MjData(model)
    renderer = frame_renderer(model)
    every = max(1, int(round(params.sample_rate / float(spec["fps"]))))
    n = min(qpos.shape[0], int(float(spec["max_seconds"]) * params.sample_rate))
    frames = []
    try:
        for k in range(0, n, every):
            data.qpos[:] = qpos[k]
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera="view")
            frames.append(Image.fromarray(renderer.render()))
    finally:
        renderer.close()
    tmp = out.with_name(out.name + ".part")
    ms = int(round(1000 * every / params.sample_rate))
    frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:], duration=ms, loop=0)
    tmp.replace(out)


if __name__ == "__main__":  # pragma: no cover - run by render_gif in a child process
    _render_job(Path(sys.argv[1]), Path(sys.argv[2]))
