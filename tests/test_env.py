"""The Gymnasium environment of the plant."""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import subprocess
import sys
import warnings
from importlib import metadata
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dfsb.plant  # noqa: F401  (registers dfsb/FurutaWrist-v0)
from dfsb.plant import ENV_ID, FurutaParams, FurutaWristEnv


def _loads(*names) -> bool:
    for name in names:
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            pass
    return False


# a headless OpenGL library exists on this machine (checked here, not with dfsb's own code)
HEADLESS_GL = _loads("libEGL.so.1", "libEGL.so") or _loads("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so")
ROOT = Path(__file__).resolve().parents[1]


def test_check_env_passes():
    env = FurutaWristEnv(render_mode="rgb_array" if HEADLESS_GL else None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # advice only (e.g. "use a symmetric, normalised action space")
        check_env(env, skip_render_check=not HEADLESS_GL)
    env.close()


def fresh_python(code: str, drop=("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY", "WAYLAND_DISPLAY"),
                 **extra_env) -> subprocess.CompletedProcess:
    """Run code in a new interpreter (nothing imported yet), without a display or MUJOCO_GL."""
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env.update(extra_env)
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          timeout=300)


RENDER = """
import json, os
import dfsb, gymnasium
env = gymnasium.make("dfsb/FurutaWrist-v0", render_mode="rgb_array")
env.reset(seed=0)
img = env.render()
print(json.dumps({"shape": list(img.shape), "std": float(img.std()), "gl": os.environ.get("MUJOCO_GL")}))
"""


def test_render_without_mujoco_gl_picks_a_headless_backend():
    proc = fresh_python(RENDER)
    if HEADLESS_GL:
        assert proc.returncode == 0, proc.stderr[-1500:]
        out = json.loads(proc.stdout.strip().splitlines()[-1])
        assert out["shape"] == [240, 320, 3] and out["std"] > 10   # a picture, not a blank
        assert out["gl"] in ("egl", "osmesa")
    else:
        last = proc.stderr.strip().splitlines()[-1]
        assert proc.returncode != 0 and "cannot render on this machine" in last and "EGL" in last


def test_a_users_mujoco_gl_is_respected():
    proc = fresh_python(RENDER + "\nassert os.environ['MUJOCO_GL'] == 'osmesa'", MUJOCO_GL="osmesa")
    if proc.returncode != 0:  # no OSMesa here: the one line says whose choice failed
        last = proc.stderr.strip().splitlines()[-1]
        assert "cannot render on this machine with MUJOCO_GL=osmesa (set by the user)" in last
    else:
        assert json.loads(proc.stdout.strip().splitlines()[-1])["gl"] == "osmesa"


def test_import_dfsb_registers_both_envs_in_a_fresh_interpreter():
    proc = fresh_python(
        "import sys, dfsb\n"
        "assert 'gymnasium' not in sys.modules and 'torch' not in sys.modules\n"
        "import gymnasium\n"
        "print(sorted(k for k in gymnasium.registry if k.startswith('dfsb/')))\n"
        "gymnasium.make('dfsb/FurutaWrist-v0').reset(seed=0)\n")
    assert proc.returncode == 0, proc.stderr[-1500:]
    assert proc.stdout.strip().splitlines()[-1] == "['dfsb/FurutaWrist-v0', 'dfsb/Learned-v0']"
    proc = fresh_python("import gymnasium\ngymnasium.make('dfsb.envs:dfsb/FurutaWrist-v0').reset(seed=0)")
    assert proc.returncode == 0, proc.stderr[-1500:]


def test_gymnasium_envs_entry_point_registers_both(tmp_path):
    """The package metadata declares register_envs in the `gymnasium.envs` group, and calling it
    as Gymnasium 0.26-0.29 does at `import gymnasium` registers both ids. Uses the installed
    metadata when it has the entry point (CI installs from pyproject), else installs a copy."""
    path = os.environ.get("PYTHONPATH", "")
    eps = [ep for ep in metadata.distribution("dfsb").entry_points if ep.group == "gymnasium.envs"]
    if not eps:
        src = tmp_path / "checkout"
        shutil.copytree(ROOT / "src", src / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        for name in ("pyproject.toml", "README.md"):
            shutil.copy(ROOT / name, src / name)
        subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                        "--target", str(tmp_path / "site"), str(src)], check=True, capture_output=True,
                       timeout=300)
        path = str(tmp_path / "site")
    proc = fresh_python(
        "import sys\nfrom importlib.metadata import entry_points\n"
        "(ep,) = entry_points(group='gymnasium.envs', name='dfsb')\n"
        "assert ep.value == 'dfsb.envs:register_envs', ep.value\n"
        "import gymnasium\n"
        "from gymnasium.envs.registration import registry\n"
        "for k in [k for k in registry if k.startswith('dfsb/')]: del registry[k]\n"
        "ep.load()()\n"
        "print(sorted(k for k in registry if k.startswith('dfsb/')))\n"
        "gymnasium.make('dfsb/FurutaWrist-v0').reset(seed=0)\n", PYTHONPATH=path)
    assert proc.returncode == 0, proc.stderr[-1500:]
    assert proc.stdout.strip().splitlines()[-1] == "['dfsb/FurutaWrist-v0', 'dfsb/Learned-v0']"


def test_registered_and_spaces():
    env = gym.make(ENV_ID)
    p = FurutaParams()
    assert env.action_space.shape == (1,) and env.observation_space.shape == (2,)
    np.testing.assert_allclose(env.action_space.high, [p.u_max])
    obs, info = env.reset(seed=0)
    assert obs.shape == (2,) and abs(obs[1]) < 0.01  # hanging down, measured angles only
    assert "theta_true" in info
    env.close()


def test_seeded_reset_is_reproducible_and_episode_truncates():
    env = FurutaWristEnv(max_steps=30)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(30, 1))

    def episode(seed):
        obs, _ = env.reset(seed=seed, options={"theta_std": 0.05})
        out, rewards = [obs], []
        for k, a in enumerate(actions):
            obs, r, terminated, truncated, _ = env.step(a)
            out.append(obs)
            rewards.append(r)
            assert not terminated and truncated == (k == 29)
        return np.array(out), np.array(rewards)

    a1, r1 = episode(3)
    a2, r2 = episode(3)
    a3, _ = episode(4)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(r1, r2)
    assert not np.array_equal(a1, a3)
    assert np.all((r1 >= -0.01) & (r1 <= 1.0))


def test_upright_pays_more_than_hanging():
    env = FurutaWristEnv()
    env.reset(seed=0)
    _, r_down, *_ = env.step(np.zeros(1))
    env.plant.reset(initial_theta=np.pi)
    _, r_up, *_ = env.step(np.zeros(1))
    assert r_up > 0.99 > 0.01 > r_down


@pytest.mark.parametrize("action", [[5.0], [-5.0]])
def test_action_outside_the_limits_is_clipped(action):
    env = FurutaWristEnv()
    env.reset(seed=0)
    env.step(np.array(action))
    assert abs(env.plant.last_u) <= FurutaParams().rate_max * FurutaParams().dt + 1e-12


def test_no_loadable_backend_is_one_clear_line():
    """PYOPENGL_PLATFORM=osmesa limits the choice to OSMesa: without libOSMesa the render
    fails with one line naming what was tried (with it, the render works through OSMesa)."""
    proc = fresh_python(RENDER, PYOPENGL_PLATFORM="osmesa")
    if _loads("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so"):
        assert proc.returncode == 0, proc.stderr[-1500:]
        assert json.loads(proc.stdout.strip().splitlines()[-1])["gl"] == "osmesa"
    else:
        last = proc.stderr.strip().splitlines()[-1]
        assert last.startswith("dfsb.errors.DfsbError: cannot render on this machine with MUJOCO_GL=(default): "
                               "no display, and osmesa (libOSMesa.so.8) does not load"), last
