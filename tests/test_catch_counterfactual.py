"""bench/catch_counterfactual.py: its branch at the switch to the LQR (``MPCController.on_switch``)
and its oracle, the simulator's own linearised sample map (``dfsb.plant.sim.sample_jacobians``).

Outside facts: MuJoCo's next sample (the delayed plant, stepped by ``FurutaPlant.step``) for the
linearisation and the oracle's closed loop; the run without the hook for the factual run.
"""

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from dfsb.control.mpc import MPCSettings, lqr_terms
from dfsb.learn import LearnSettings
from dfsb.plant.params import FurutaParams
from dfsb.plant.sim import FurutaPlant, sample_jacobians

from test_learn import LIM, TINY_SWING, _controller, tiny  # noqa: F401  (the fixture)

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("catch_counterfactual", ROOT / "bench" / "catch_counterfactual.py")
CF = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(CF)

P = FurutaParams()


def _episode(dyn, hook: bool, steps: int = 60, names=("lqr", "oracle")):
    """The tiny controller on the plant from upright + 0.05 rad (the basin check switches at once);
    with ``hook``, every switch branches the plant into the lqr and oracle candidates."""
    plant = FurutaPlant(P, seed=3)
    obs = plant.reset(initial_theta=math.pi + 0.05)
    ctrl = _controller(dyn, budget_ms=None)
    br = None
    restored = []
    if hook:
        br = CF.Brancher(plant, CF.Candidates(LearnSettings(swing=TINY_SWING), P, 1), list(names), 40)

        def on_switch(k, x, prev):
            before = (plant.true_state(), plant.last_u, plant.rng.bit_generator.state)
            br(ctrl, k, x, prev)
            after = (plant.true_state(), plant.last_u, plant.rng.bit_generator.state)
            restored.append(np.array_equal(before[0], after[0]) and before[1:] == after[1:])
        ctrl.on_switch = on_switch
    out = []
    for _ in range(steps):
        u = ctrl.act(obs[1], obs[0])
        obs = plant.step(u)
        out.append((u, *obs, *plant.true_state()))
    return np.array(out), ctrl, br, restored


def test_the_branch_leaves_the_factual_run_unchanged_and_restores_the_plant(tiny):  # noqa: F811
    plain, c0, _, _ = _episode(tiny, hook=False)
    hooked, c1, br, restored = _episode(tiny, hook=True)
    assert c1.switches and c1.switches == c0.switches
    np.testing.assert_array_equal(hooked, plain)          # set-points, measurements, true states
    assert restored and all(restored)                     # true state, set-point, noise stream
    recs = br.finish(LIM, 40, n_hold=420, tol=0.2)
    assert len(recs) == len(c1.switches)
    # the lqr candidate replayed from the snapshot is the factual run, step for step
    assert all(r["replay_diff"] == 0.0 for r in recs)
    assert all(r["cands"]["lqr"]["held"] == r["factual"]["held"] for r in recs if r["factual"]["decided"])


def test_the_estimator_candidates_leave_the_run_unchanged_and_read_the_true_state(tiny):  # noqa: F811
    """lqr-true, lqr-ekf and lqr-wait branch without touching the factual run; the
    plant's positions recorded for lqr-true are the true states the episode went through, and
    the EKF's theta over the first steps is within a few encoder counts of the true one."""
    names = ("lqr", "lqr-true", "lqr-ekf", "lqr-wait0.2")
    plain, c0, _, _ = _episode(tiny, hook=False)
    hooked, c1, br, restored = _episode(tiny, hook=True, names=names)
    np.testing.assert_array_equal(hooked, plain)
    assert restored and all(restored)
    truth = np.asarray(br.truth)          # [alpha, theta] after each step (the reset came before the Brancher)
    np.testing.assert_array_equal(truth, plain[:, [3, 5]])
    recs = br.finish(LIM, 40, n_hold=420, tol=0.2)
    assert recs
    for r in recs:
        n, e_theta = r["cands"]["lqr-ekf"]["sq_est"][:2]
        assert n > 0 and math.sqrt(e_theta / n) < 5 * P.encoder_step
        assert r["cands"]["lqr-wait0.2"]["waited"] is not None or r["cands"]["lqr-wait0.2"]["fall"]


def _one_step_errors(A, B, zs, params, scale: float, steps: int = 40):
    """Largest |A, B prediction - the plant's next sample| and largest one-sample change, from
    upright + ``scale`` rad under random set-points of size ``scale``."""
    rng = np.random.default_rng(0)
    plant = FurutaPlant(params, seed=0)
    plant.reset(initial_theta=math.pi + scale)
    past, worst, moved = [0.0, 0.0], 0.0, 0.0
    for _ in range(steps):
        u = scale * rng.standard_normal()
        z = np.r_[plant.true_state(), plant.last_u, past[-2]]
        pred = zs + A @ (z - zs) + B[:, 0] * u
        plant.step(u)
        past.append(u)
        z1 = np.r_[plant.true_state(), plant.last_u, past[-2]]
        worst = max(worst, np.abs(pred - z1).max())
        moved = max(moved, np.abs(z1 - z).max())
    return worst, moved


def test_sample_jacobians_predict_the_delayed_simulator():
    """A, B against the plant's next sample (MuJoCo's delay buffer, not the model's lags) from
    small perturbations of upright rest: without Coulomb friction the error is of higher order
    (halving the perturbation divides it by more than 3) and under 1e-3 of the step's change;
    with it, at most the friction torque's one-sample velocity change
    (2e-4 N m / (J2 + m2 l2^2) x dt = 3.6e-3 rad/s, with the arm's coupling 6e-3)."""
    A, B, zs = sample_jacobians(P)
    smooth = P.replace(friction2=0.0)
    w1, m1 = _one_step_errors(A, B, zs, smooth, 0.01)
    w2, _ = _one_step_errors(A, B, zs, smooth, 0.005)
    assert w1 < 1e-3 * m1 and w2 < w1 / 3
    w3, m3 = _one_step_errors(A, B, zs, P, 0.01)
    assert w3 < 6e-3 < m3 / 20
    # the set-point reaches the servo one sample later: no physics row depends on u_k
    assert np.all(B[:6] == 0) and B[6, 0] == 1.0


def test_oracle_lqr_holds_the_plant_from_upright_plus_005_for_3_s():
    t = CF.oracle_terms(P, MPCSettings())
    assert np.abs(np.linalg.eigvals(t["A"] - t["B"] @ t["K"])).max() < 1.0
    # the plant's Coulomb friction holds the pendulum in a band of ~0.014 rad (its torque
    # balances gravity's 0.0294 N m/rad there); without it the loop converges to upright
    for params, band in ((P, 0.03), (P.replace(friction2=0.0), 1e-3)):
        plant = FurutaPlant(params, seed=0)
        plant.reset(initial_theta=math.pi + 0.05)
        sent, th = [], []
        for _ in range(420):
            prev = sent[-1] if sent else 0.0
            u = LIM.clamp(float(-(t["K"] @ CF.oracle_deviation(t["zs"], plant, sent))[0]), prev)
            plant.step(u)
            sent.append(u)
            th.append(plant.true_state()[2])
        err = np.abs(np.asarray(th) - math.pi)
        assert err.max() < 0.06 and err[-140:].max() < band


def test_lqr_terms_at_the_rest_state_is_the_default(tiny):  # noqa: F811
    s = MPCSettings()
    a = lqr_terms(tiny, math.pi, s, P.dt)
    b = lqr_terms(tiny, math.pi, s, P.dt, at=(a["xs"], 0.0))
    np.testing.assert_array_equal(a["K"], b["K"])


@pytest.mark.parametrize("theta, rate", [(0.75, -9.0), (-0.4, 3.0)])
def test_outcome_reads_falls_holds_and_limits(theta, rate):
    n = 300
    hold = np.full(n, math.pi + 0.01)
    fall = math.pi + theta + rate * P.dt * np.arange(1, n + 1)
    u = np.r_[np.linspace(0, 1.2, 40), np.full(n - 40, 1.2)]
    h = CF.outcome(hold, np.zeros(n), 0.0, math.pi, n, LIM)
    f = CF.outcome(fall, u, 0.0, math.pi, n, LIM)
    assert h["held"] and h["fall"] is None and h["at_box"] == 0 and h["at_rate"] == 0
    first = int(np.flatnonzero(np.abs(fall - math.pi) > 1.0)[0]) + 1
    assert not f["held"] and f["fall"] == first
    assert f["at_box"] == max(0, first - 39) and f["umax"] == pytest.approx(min(1.2, u[first - 1]))


def test_oracle_lqg_holds_the_plant_from_its_measurements_alone():
    """The oracle's gain on the Kalman filter of the measured angles (no true state read) holds
    the plant from upright + 0.05 rad after 25 samples of history at rest set-point."""
    t = CF.oracle_terms(P, MPCSettings())
    plant = FurutaPlant(P, seed=0)
    obs = plant.reset(initial_theta=math.pi + 0.05)
    th, al, sent = [obs[1]], [obs[0]], []
    for _ in range(25):
        obs = plant.step(0.0)
        sent.append(0.0)
        al.append(obs[0])
        th.append(obs[1])
    kf = CF.OracleKF(t, P)
    for _ in range(420):
        u = LIM.clamp(kf(th, al, sent, None), sent[-1])
        obs = plant.step(u)
        sent.append(u)
        al.append(obs[0])
        th.append(obs[1])
    err = np.abs(np.asarray(th[26:]) - math.pi)
    assert err.max() < 0.2 and err[-140:].max() < 0.03


def test_a_hand_over_plays_the_first_candidate_for_n_steps_then_the_second():
    """``A+B@N``: A's set-points on the first N calls of the catch, B's after; ``oracle-firstN``
    is oracle+lqr@N and ``lqr-firstN`` lqr+oracle@N."""

    class Fake(CF.Candidates):
        def make(self, name, *a):
            if name in ("x", "y", "lqr", "oracle"):
                return lambda *q, _n=name: _n
            return super().make(name, *a)

    c = Fake(MPCSettings(), FurutaParams(), 1)
    pi = c.make("x+y@3", None, 0, None, 0.0)
    assert [pi(None, None, None, None) for _ in range(5)] == ["x", "x", "x", "y", "y"]
    pi = c.make("oracle-first2", None, 0, None, 0.0)
    assert [pi(None, None, None, None) for _ in range(3)] == ["oracle", "oracle", "lqr"]
    pi = c.make("lqr-first1", None, 0, None, 0.0)
    assert [pi(None, None, None, None) for _ in range(2)] == ["lqr", "oracle"]
