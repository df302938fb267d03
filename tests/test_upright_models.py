"""bench/upright_models.py: the upright linearisations learned from data (docs/learn.md, "A better
upright linearisation (session 12, uprightlin)").

Outside facts: a known linear system in the history state (a model's linearisation with its
stiffness changed by a known amount) whose simulated data the fits must recover.
"""

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from dfsb.data import Trajectory

from test_learn import P, tiny  # noqa: F401  (the fixture)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
_spec = importlib.util.spec_from_file_location("upright_models", ROOT / "bench" / "upright_models.py")
UM = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(UM)

STIFF = 25.0       # rad/s^2 per rad added to the true system's theta row


def _truth(dyn):
    """(A, B, c) of a known system: dyn's upright linearisation with STIFF more stiffness."""
    A, B, c = UM.linearisation(dyn)
    A = A.copy()
    A[dyn.i_theta] += STIFF * P.dt ** 2 * UM.theta_basis(dyn)[0]
    return A, B, c


def _data(dyn, A, B, c, runs=12, steps=60, seed=0):
    """Trajectories of the affine system from small upright offsets under random set-points:
    theta_k = pi + d_k[theta], alpha_k = d_k[alpha], every history consistent with the state."""
    rng = np.random.default_rng(seed)
    it, ia = dyn.i_theta, dyn.i_alpha
    out = []
    for _ in range(runs):
        d = np.zeros(dyn.n)
        d[dyn.slices["theta"]] = rng.uniform(-0.05, 0.05)
        th, al, u = [], [], []
        for _ in range(steps):
            th.append(math.pi + d[it])
            al.append(d[ia])
            u.append(float(np.clip(0.1 * rng.standard_normal() - 2.0 * d[it], -1.0, 1.0)))
            d = c + A @ d + B * u[-1]
        keep = np.abs(np.asarray(th) - math.pi) < 1.0
        n = int(np.argmin(keep)) if not keep.all() else len(th)
        if n > 30:
            out.append(Trajectory(t=np.arange(n) * P.dt, columns={
                "theta": np.asarray(th[:n]), "alpha": np.asarray(al[:n]), "u": np.asarray(u[:n])}))
    return out


def test_multistep_fit_recovers_a_known_stiffness(tiny):  # noqa: F811
    A, B, c = _truth(tiny)
    trajs = _data(tiny, A, B, c)
    fitted, info = UM.multistep_dynamics(tiny, trajs, horizon=10)
    assert info["rows"] >= 10
    A2, B2, c2 = UM.linearisation(fitted)
    it = tiny.i_theta
    # its 10-step predictions match the known system's on fresh data, the dyn's own do not
    test = _data(tiny, A, B, c, runs=6, seed=1)
    D0, U, Y = UM.segments(tiny, test, 10)
    A0, B0, c0 = UM.linearisation(tiny)

    def err(Am, Bm, cm):
        d = D0
        for j in range(10):
            d = cm + d @ Am.T + U[:, j:j + 1] * Bm
        return np.sqrt(np.mean((d[:, it] - Y[:, -1]) ** 2))

    assert err(A2, B2, c2) < 0.2 * err(A0, B0, c0)
    # the stiffness within 20 % (the prior shrinks it towards the model's), the unstable pole
    # nearer the known system's than the model's own
    assert info["p_over_prior"][0] * UM.PRIOR_STIFF == pytest.approx(STIFF, rel=0.2)
    eig = [np.abs(np.linalg.eigvals(m)).max() for m in (A, A2, A0)]
    assert abs(eig[1] - eig[0]) < 0.25 * abs(eig[2] - eig[0])


def test_multistep_fit_without_data_is_the_model_itself(tiny):  # noqa: F811
    fitted, info = UM.multistep_dynamics(tiny, [], horizon=10)
    A, B, c = UM.linearisation(tiny)
    A2, B2, c2 = UM.linearisation(fitted)
    assert info["rows"] == 0
    np.testing.assert_array_equal(A, A2)
    np.testing.assert_array_equal(B, B2)


def test_true_closed_loop_predicts_the_plant_under_a_history_gain(tiny):  # noqa: F811
    """The closed loop of ``true_closed_loop`` (the simulator's linearisation, the history shifts)
    against MuJoCo under the same gain, ideal encoder, no noise, no Coulomb friction, no clamp,
    from upright + 0.01 rad: theta agrees within 5 % of its excursion over 30 samples."""
    from dfsb.control.mpc import MPCSettings, lqr_terms
    from dfsb.plant.sim import FurutaPlant, sample_jacobians

    prm = P.replace(friction2=0.0, counts_per_rev=0, noise_std=0.0)
    Ao, Bo, zs = sample_jacobians(prm)
    t = lqr_terms(tiny, math.pi, MPCSettings(), P.dt)
    K, xs = t["K"], t["xs"]
    Acl = UM.true_closed_loop(K, tiny, Ao, Bo)
    X = np.zeros(len(Acl))
    X[2] = 0.01
    X[len(zs) + tiny.slices["theta"].start:len(zs) + tiny.slices["theta"].stop] = 0.01
    plant = FurutaPlant(prm, seed=0)
    obs = plant.reset(initial_theta=math.pi + 0.01)
    th, al, sent, lin, true = [obs[1]], [obs[0]], [], [], []
    for _ in range(30):
        u = float(-(K @ (tiny.state_from_history(th, al, sent) - xs))[0])
        obs = plant.step(u)
        sent.append(u)
        al.append(obs[0])
        th.append(obs[1])
        X = Acl @ X
        lin.append(X[2])
        true.append(plant.true_state()[2] - math.pi)
    lin, true = np.asarray(lin), np.asarray(true)
    assert np.abs(lin - true).max() < 0.05 * max(np.abs(true).max(), 0.01)
