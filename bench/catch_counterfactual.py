"""Paired, counterfactual catches (docs/learn.md, "Counterfactual catches (session 12, catchcf)").

The loop (`dfsb.learn.learn`, sp, 5 learning episodes; ``grey_balance`` off unless ``--mpc
grey_balance=True``: the history model's LQR balances, as before session 15) runs unchanged; at
every switch to the LQR (`MPCController.on_switch`) the plant is branched: snapshot (`FurutaPlant.snapshot`) and the
encoder-noise generator's state, then each candidate balance controller plays ``--steps`` steps
from that state on the restored plant, starting from the measured histories the controller had
and seeing the same noise draws (common random numbers); then the plant and the generator are
restored and the loop goes on.  Candidates (every set-point through `SetpointLimits.clamp`, the
plant's own delay):

- ``lqr``: the loop's LQR (`Balance.u` on the measured state), replayed;
- ``oracle``: the LQR of the simulator itself (`dfsb.plant.sim.sample_jacobians`: the sample
  map at upright rest by central differences, the delayed set-points as states; DARE with the
  loop's LQR weights on the true angle, rate, arm angle and set-point rate / acceleration),
  fed the simulator's true state;
- ``oracle-qp``: the same model, cost and true state in a constrained linear MPC (`BalanceQP`:
  box and rate as hard constraints, the DARE's P as terminal cost, 100 steps): what the limits
  allow a linear-model controller that plans with them;
- ``oracle-measured``: the oracle's gain on the state read from the measurements alone
  (``measured_deviation``: one-step differences for the rates, the arm behind the compliance
  taken as the wrist): a perfect linear model with the loop's information;
- ``oracle-lqg``: the oracle's gain on a Kalman filter of the measurements on the same
  linearisation (``OracleKF``): a perfect linear model, the loop's information, a proper estimate
  (``oracle-lqgS``: the filter started S samples before the switch, 20 by default);
- ``oracle-agile``, ``oracle-qp-agile``: the same with the set-point rate weight of before
  session 4 (1e-4) and no acceleration weight (``AGILE``): the true state has no noise to chatter on;
- ``mpc-physics`` (``mpc-physics3``: 3 iterations per step): receding-horizon iLQG on the physics part the LQR is linearised from (the
  controller's ``balance_dyn``) with the MPC's balance stages (an `MPCController` with
  balance="mpc", horizon 40, ``--mpc-iterations`` per step, warm-started from the running plan),
  its CPU time per step recorded, its compute counted as instant;
- ``lqr-relin``: the LQR re-linearised at every step at the measured state (SDRE-like: the
  DARE of the physics part's Jacobians at (x_k, u_{k-1}), u = -K(x_k) (x_k - s*));
- ``lqr-arx``, ``lqr-arx-free``, ``lqr-pi-upright``, ``lqr-ms`` (``-ms20``, ``-ms-full``),
  ``lqr-ms-sim`` (``-sim-full``, a diagnostic on the simulator's upright data): the LQR (the
  loop's weights) on an upright linearisation whose theta row is learned from the loop's data
  (``upright_models``; docs/learn.md, "A better upright linearisation (session 12, uprightlin)");
  ``lqr-kf`` (``-kf-q``): the loop's gain on a Kalman filter of its own model (``HistoryKF``);
  ``lqr-mm``: one gain for the physics part, lqr-pi-upright and lqr-arx (``multi_model_gain``);
  ``lqr-acc``: the loop's linearisation with the set-point acceleration weight ``ACC_R``.
- ``lqr-post``, ``lqr-post-pick``, ``lqr-margin``, ``lqr-jerk``: gains with a margin from the
  loop's own model (``Candidates._robust``; docs/learn.md, "A robust balance gain (session 13,
  robustgain)");
- ``lqr-true`` (a diagnostic): the loop's gain on the plant's noise-free alpha and theta in its
  histories (the plant knows them, the loop never does); ``lqr-ekf`` (``lqr-ekfv``, ``lqr-ekfp``):
  the loop's gain on an extended Kalman filter of the learned model's nonlinear mean
  (``HistoryEKF``), ``oracle-ekf`` the oracle's gain on its pendulum estimate (the arm from
  oracle-lqg's filter), ``oracle-lqg-tp`` the same on the true pendulum (a diagnostic);
  ``lqr-waitA`` (``lqr-waitArR``): the swing-up plan until |theta - pi| < A rad (and the measured
  rate < R rad/s), then the loop's LQR
  (``Candidates._wait``; docs/learn.md, "A state estimate at the switch (session 14, nlfilter)").
  Each record's ``sq_meas`` / ``sq_est``: the squared errors of the measured-difference state and
  of the candidate's estimate against the true theta, its rate and alpha's rate over the first
  EST_STEPS steps (``summary``'s estimate table);
- ``lqr-grey``: the LQR (the loop's weights) on a grey-box upright model with the compliance
  as a hidden state (``greybox``: the arm behind the wrist on a spring-damper driven by the
  measured alpha, the Furuta pendulum driven by the arm), identified from the loop's
  trajectories by multi-step output error, with the loop's ARX for alpha; fed an extended
  Kalman filter of the model started GREY_START samples before the switch; ``oracle-grey``
  (a diagnostic) the same structure with the simulator's config values (``greybox.plant_values``).
  Each record's ``grey``: the fit and the LTI controller's spectral radius on the simulator's
  linearised plant (docs/learn.md, "An upright model with the compliance (session 15, greybox)");
  ``grey-ztrue`` (a diagnostic), ``grey-zX``, ``grey-mmX``, ``grey-w:KEY=VALUE``: lqr-grey's fit
  and filter, the gain on the simulator's z, on X times the fitted z, for z X, z, z / X at once,
  or with one LQR weight of ``MPCSettings`` changed (docs/learn.md,
  "The hidden arm state's missing terms (session 21, lead)");
- ``A+B@N`` (e.g. ``lqr+oracle@105``; ``oracle-firstN`` = oracle+lqr@N, ``lqr-firstN`` =
  lqr+oracle@N): candidate A's set-points for the first N steps, then B's (which phase of a
  catch a controller loses).

With ``oracle`` among the candidates each record also has ``pred`` (each affine model's theta RMS
error 1 and 20 steps ahead on the oracle's branch, ``prediction_errors``), ``eig`` (largest
abs(eig A)) and ``rho`` (each history gain's spectral radius on the simulator's linearised
plant, ``true_closed_loop``).

Per catch and candidate: held (never beyond 1 rad from the switch's upright, within 0.2 rad over
the last 1 s), steps to the fall, max |u|, steps at the rate limit and at the box; the factual
outcome from the controller's own histories.

    OMP_NUM_THREADS=1 PYTHONPATH=src python bench/catch_counterfactual.py run OUT SEEDS [--label cf]
        [--candidates lqr,oracle,...] [--steps 300] [--no-branch] [--mpc KEY=VALUE ...]
    python bench/catch_counterfactual.py summary OUT [OUT ...]
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import scipy.linalg
import scipy.stats

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import learn_ceiling as LC  # noqa: E402  (_settings, _seeds)
import upright_models as UM  # noqa: E402  (the lqr-arx, lqr-pi-upright linearisations)

from dfsb import learn as L  # noqa: E402
from dfsb.control import mpc as M  # noqa: E402
from dfsb.control import estimate as E  # noqa: E402
from dfsb.tasks import furuta_greybox as GB  # noqa: E402  (lqr-grey: the upright model with the compliance)
from dfsb.plant.sim import sample_jacobians  # noqa: E402

FALL = 1.0          # rad from the switch's upright: fallen
HOLD_TOL = 0.2      # rad over the last second: held
SPEED_BINS = (0.0, 5.0, 8.0, 11.0, math.inf)
ORACLE_QP_HORIZON = 100   # steps (0.71 s) of oracle-qp's constrained plan
LEARNED = ("lqr-arx", "lqr-arx-free", "lqr-pi-upright", "lqr-ms", "lqr-ms-full", "lqr-ms20",
           "lqr-ms-sim", "lqr-ms-sim-full")   # upright_models'
ACC_R = 1e-4              # lqr-acc's set-point acceleration weight (the loop's: 1e-5)
KF_Q = 1e-6              # lqr-kf's one-step model error variance (rad^2) on theta and alpha (lqr-kf-q: 100 x)
MS_HORIZON = 10           # steps of lqr-ms's output-error fit
SIM_UPRIGHT_S = 16        # s of the simulator's balanced upright data (lqr-ms-sim, a diagnostic)
ARX_FREE_TAU = 10.0       # lqr-arx-free's prior std on the theta row (rad per rad: broad, ridge)
ROBUST = ("lqr-post", "lqr-jerk", "lqr-post-pick", "lqr-margin")   # session 13's (``Candidates._robust``)
POST_SAMPLES = 8          # posterior models of lqr-post, lqr-post-pick
JERK_R = 1e-8             # lqr-jerk's weight on ((u_k - 3 u_{k-1} + 3 u_{k-2} - u_{k-3}) / dt^3)^2
EKF_START = 100          # samples before the switch that lqr-ekf's filter starts (0.71 s)
WAIT_ERR = 0.2           # rad: lqr-wait's default |wrap(theta - pi)| bound (where lqr held 6 of 13 in run d, 0-29)
WAIT_MAX = 70            # steps (0.5 s) lqr-wait waits at most
EST_STEPS = 25           # steps after the switch of the estimate-error table
GREY = ("lqr-grey", "oracle-grey")   # session 15's (``Candidates._grey``); session 21's variants
#   on lqr-grey's fit and filter are named "grey-..." (``Candidates._grey_variant``)
GREY_START = 100          # samples before the switch that lqr-grey's filter starts (0.71 s)
PRED_HORIZON = 20         # steps of the open-loop prediction check on the oracle's branch
AGILE = {"lqr_r_rate": 1e-4, "lqr_r_acc": 0.0}   # the -agile oracles: the set-point rate weight
#   before session 4's no-chatter change, no acceleration weight (no encoder noise to chatter on)


# --------------------------------------------------------------------------- candidates


def _is_grey(name: str) -> bool:
    """lqr-grey, oracle-grey and session 21's grey-... variants."""
    return name in GREY or name.startswith("grey-")


def oracle_terms(params, s: M.MPCSettings) -> dict:
    """K, z*, A, B, Q, R, N, P of the simulator's own LQR: z+ = z* + A (z - z*) + B u (``sample_jacobians``),
    stage cost q_theta (theta - pi)^2 + q_speed theta_dot^2 + q_alpha alpha^2
    + r_rate ((u_k - u_{k-1}) / dt)^2 + r_acc ((u_k - 2 u_{k-1} + u_{k-2}) / dt^2)^2 + 1e-3 u_k^2
    (+ 1e-6 |z|^2), the weights of the loop's LQR (`lqr_terms`) on the true state; DARE."""
    A, B, zs = sample_jacobians(params)
    dt, n = params.dt, len(zs)
    e = np.eye(n + 1)
    th, thd, al, u1, u2, uk = e[2], e[5], e[0], e[6], e[7], e[n]
    terms = [(s.lqr_q_theta, th), (s.lqr_q_speed, thd), (s.lqr_q_alpha, al),
             (s.lqr_r_rate / dt ** 2, uk - u1), (s.lqr_r_acc / dt ** 4, uk - 2 * u1 + u2), (1e-3, uk)]
    Qz = sum(w * np.outer(c, c) for w, c in terms) + 1e-6 * np.diag(np.r_[np.ones(n), 0.0])
    Q, R, N = Qz[:n, :n], Qz[n:, n:], Qz[:n, n:]
    P = scipy.linalg.solve_discrete_are(A, B, Q, R, s=N)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A + N.T)
    return {"K": K, "zs": zs, "A": A, "B": B, "Q": Q, "R": R, "N": N, "P": P}


def oracle_deviation(zs, plant, sent) -> np.ndarray:
    """z - z* of the simulator's true state z (``true_state``, the last two set-points), about
    the nearest upright."""
    z = np.r_[plant.true_state(), plant.last_u, sent[-2] if len(sent) > 1 else 0.0]
    d = z - zs
    d[2] = M.wrap_angle(z[2] - math.pi)
    return d


def measured_deviation(zs, th, al, sent, dt) -> np.ndarray:
    """z - z* from the measurements alone: alpha_k, theta_k, their one-step differences / dt as
    the rates, the arm behind the compliance taken as the wrist (beta = alpha), the last two
    set-points; about the nearest upright."""
    a_dot, t_dot = (al[-1] - al[-2]) / dt, (th[-1] - th[-2]) / dt
    z = np.array([al[-1], al[-1], th[-1], a_dot, a_dot, t_dot,
                  sent[-1] if sent else 0.0, sent[-2] if len(sent) > 1 else 0.0])
    d = z - zs
    d[2] = M.wrap_angle(th[-1] - math.pi)
    return d


class OracleKF:
    """oracle-lqg: the oracle's gain on a Kalman filter's estimate of z - z* from the measured
    alpha and theta (the loop's information) on the simulator's own linearisation:
    d+ = A d + B u + w, y = [alpha, wrap(theta - pi)] + v; w ~ N(0, diag(1e-8 on the angles,
    2.5e-3 on the rates: 0.05 rad/s per sample for the nonlinearity away from upright, 0 on the
    set-points)), v ~ N(0, (encoder step^2 / 12 + noise_std^2) I).  Started ``start`` samples
    before the switch from the one-step-difference state (``measured_deviation``, variance 1e-4
    on the angles, 1 on the rates) and run through the measured history."""

    def __init__(self, t: dict, params, start: int = 20):
        self.A, self.B, self.K, self.zs = t["A"], t["B"][:, 0], t["K"], t["zs"]
        n = len(self.zs)
        self.C = np.eye(n)[[0, 2]]
        self.W = np.diag(np.r_[1e-8, 1e-8, 1e-8, 2.5e-3, 2.5e-3, 2.5e-3, np.zeros(n - 6)])
        self.V = (params.encoder_step ** 2 / 12 + params.noise_std ** 2) * np.eye(2)
        self.dt, self.start, self.d = params.dt, start, None
        self.est = []

    def _update(self, th, al):
        y = np.array([al, M.wrap_angle(th - math.pi)])
        S = self.C @ self.P @ self.C.T + self.V
        G = self.P @ self.C.T @ np.linalg.inv(S)
        self.d = self.d + G @ (y - self.C @ self.d)
        self.P = (np.eye(len(self.d)) - G @ self.C) @ self.P

    def _predict(self, u, u_prev):
        self.d = self.A @ self.d + self.B * u
        self.d[6], self.d[7] = u, u_prev       # the set-points sent are known exactly
        self.P = self.A @ self.P @ self.A.T + self.W

    def __call__(self, th, al, sent, plant) -> float:
        if self.d is None:                      # first call: filter the history up to now
            j0 = max(1, len(th) - 1 - self.start)
            self.d = measured_deviation(self.zs, th[:j0 + 1], al[:j0 + 1], sent[:j0], self.dt)
            self.P = np.diag(np.r_[1e-4, 1e-4, 1e-4, 1.0, 1.0, 1.0, np.zeros(len(self.d) - 6)])
            self._update(th[j0], al[j0])
            for j in range(j0 + 1, len(th)):
                self._predict(sent[j - 1], sent[j - 2] if j >= 2 else 0.0)
                self._update(th[j], al[j])
        else:
            self._predict(sent[-1], sent[-2] if len(sent) > 1 else 0.0)
            self._update(th[-1], al[-1])
        self.est.append((self.d[2] + math.pi, self.d[5], self.d[3]))   # theta, its rate, alpha's rate
        return float(-(self.K @ self.d)[0])


class HistoryEKF:
    """lqr-ekf / oracle-ekf: the learned model's nonlinear mean as an extended Kalman filter of
    the history state (``dfsb.control.estimate.history_ekf``: the planner's model ``ctrl.dyn``,
    or with ``physics`` the balance LQR's ``balance_dyn``; process noise its GP variance and the
    ARX's one-step residual variance less the readings' share V (1 + sum a_i^2), at least V / 100
    (``q_alpha``); measurement noise V = ``encoder_variance``),
    started ``start`` samples before the switch from the measured history state and run through
    the measured history (the same start for every candidate: one filter to the switch, cached,
    ``Candidates._ekf_at``).  Its estimate s^ feeds the loop's gain (u = -K (s^ - s*),
    ``lqr-ekf``; ``lqr-ekfv``: the process noise on theta with the GP's latent variance at the
    window, not its noise alone; ``lqr-ekfp``: the filter on ``balance_dyn``) or, as a
    diagnostic, the oracle's gain on the physical state with the pendulum (theta, its rate by
    ``estimate.rate``) read from s^ and the wrist and the arm behind the compliance from
    oracle-lqg's linear filter (``oracle-ekf``: the learned model has no arm)."""

    def __init__(self, filt, ctrl, dt, oracle=None, arm=None):
        self.filt, self.ctrl, self.dt, self.oracle, self.arm = filt, ctrl, dt, oracle, arm
        self.first, self.est, self.ms = True, [], []

    def state(self, th, al, sent) -> np.ndarray:
        t0 = time.process_time()
        if not self.first:
            self.filt.predict(sent[-1])
            self.filt.update([th[-1], al[-1]])
        self.first = False
        x = self.filt.x
        d = self.ctrl.balance_dyn
        h_t, h_a = x[d.slices["theta"]], x[d.slices["alpha"]]
        rt = E.rate(h_t, self.dt) if len(h_t) >= 3 else (h_t[0] - h_t[1]) / self.dt
        self.est.append((h_t[0], rt, E.rate(h_a, self.dt)))
        self.ms.append(1e3 * (time.process_time() - t0))
        return x

    def __call__(self, th, al, sent, plant) -> float:
        x = self.state(th, al, sent)
        if self.oracle is None:
            return self.ctrl._bal.u(x, M.nearest_upright(th[-1]))
        t = self.oracle
        theta, th_dot, _ = self.est[-1]
        self.arm(th, al, sent, plant)     # the linear filter (OracleKF) for the wrist and the arm
        dz = self.arm.d.copy()
        dz[2], dz[5] = M.wrap_angle(theta - math.pi), th_dot - t["zs"][5]
        return float(-(t["K"] @ dz)[0])


class Candidates:
    """Policies pi(theta, alpha, sent, plant) -> set-point for one catch of ``ctrl`` at step k."""

    def __init__(self, settings, params, mpc_iterations: int):
        self.s, self.p, self.iters = settings, params, mpc_iterations
        self._oracle = {}                 # agile (bool) -> oracle_terms
        self.mpc_ms = []                  # mpc-physics: CPU ms per step, all catches
        self.trajs = []                   # the loop's trajectories at the last fit (``run``)
        self._learned = {}                # (id(ctrl), name) -> (Balance | None, affine model, info)
        self._gains = {}                  # (id(ctrl), name) -> (K, own gain (not the fallback), ..) of lqr-mm, lqr-acc
        self._views = {}                  # (id(ctrl), name) -> the augmented state's view (``true_closed_loop``)
        self._ekfs = {}                   # (id(ctrl), k, physics, variance) -> the EKF at the switch (``_ekf_at``)
        self.truth = []                   # the plant's [alpha, theta] at each sample of the episode (lqr-true)
        self.innovations = {}             # (id(ctrl), k) -> the variance of the EKF's normalised innovations to the switch
        self._grey = {}                   # (id(ctrl), name) -> lqr-grey's (p, GreyModel, K, Q, info) or None

    def gains(self, ctrl, names) -> dict:
        """name -> the history-state gain K each candidate of ``names`` applies (lqr, the learned
        linearisations' LQRs, lqr-mm, lqr-acc), for ``UM.true_closed_loop``."""
        out = {"lqr": ctrl._bal.K} if "lqr" in names else {}
        for n in names:
            v = self._learned.get((id(ctrl), n))
            if v is not None:
                out[n] = v[0].K if v[0] is not None else ctrl._bal.K
            if (id(ctrl), n) in self._gains:
                out[n] = self._gains[(id(ctrl), n)][0]
        return out

    def affine(self, ctrl, names) -> dict:
        """name -> (A, B, c, s* at pi, theta slice) of the learned-linearisation candidates of
        ``names`` built for ``ctrl`` (and ``lqr``: the loop's own), for ``prediction_errors``."""
        bal, sl = ctrl._bal, ctrl.balance_dyn.slices["theta"]
        out = {"lqr": (bal.A, bal.B, bal.c, bal.rest_state(math.pi), sl)} if "lqr" in names else {}
        for n in names:
            v = self._learned.get((id(ctrl), n))
            if v is not None and v[1] is not None:
                out[n] = (*v[1], sl)
        return out

    def _sim_upright(self, ctrl):
        """lqr-ms-sim's data (a diagnostic: the loop never has them): SIM_UPRIGHT_S seconds of the
        plant balanced by the oracle on its true state with a random set-point offset of
        +-0.15 rad switched every 0.2 s, from upright + 0.1 rad, 4 s per run; measured angles."""
        if getattr(self, "_sim", None) is None:
            from dfsb.data import Trajectory
            from dfsb.plant.sim import FurutaPlant

            t = self._oracle.setdefault(False, oracle_terms(self.p, ctrl.s))
            rng, out = np.random.default_rng(12), []
            for r in range(int(SIM_UPRIGHT_S / 4)):
                plant = FurutaPlant(self.p, seed=100 + r)
                obs = plant.reset(initial_theta=math.pi + (0.1 if r % 2 else -0.1))
                th, al, sent = [obs[1]], [obs[0]], []
                for j in range(int(4 / self.p.dt)):
                    if j % 28 == 0:
                        off = rng.uniform(-0.15, 0.15)
                    prev = sent[-1] if sent else 0.0
                    u = ctrl.lim.clamp(off + float(-(t["K"] @ oracle_deviation(t["zs"], plant, sent))[0]), prev)
                    obs = plant.step(u)
                    sent.append(u)
                    al.append(obs[0])
                    th.append(obs[1])
                out.append(Trajectory(t=np.arange(len(th)) * self.p.dt, columns={
                    "alpha": np.asarray(al), "theta": np.asarray(th), "u": np.asarray(sent + [sent[-1]])}))
            self._sim = out
        return self._sim

    def _learned_balance(self, ctrl, name):
        """The Balance (same weights, limits) on the ``name`` linearisation of this episode's
        data, or None where its DARE has no stabilising gain (the catch then plays the loop's LQR)."""
        key = (id(ctrl), name)
        if key not in self._learned:
            base = ctrl.balance_dyn
            if name == "lqr-arx":
                d, info = UM.arx_dynamics(base, self.trajs, prior="physics")
            elif name == "lqr-arx-free":
                d, info = UM.arx_dynamics(base, self.trajs, prior="zero", tau=ARX_FREE_TAU)
            elif name in ("lqr-ms-sim", "lqr-ms-sim-full"):   # diagnostic: the fit on the simulator's upright data
                d, info = UM.multistep_dynamics(base, self._sim_upright(ctrl), horizon=MS_HORIZON,
                                                basis=name == "lqr-ms-sim")
            elif name in ("lqr-ms", "lqr-ms-full", "lqr-ms20"):
                d, info = UM.multistep_dynamics(base, self.trajs, horizon=2 * MS_HORIZON if name == "lqr-ms20"
                                                else MS_HORIZON, basis=name != "lqr-ms-full")
            else:                         # lqr-pi-upright
                d, nup = UM.pi_upright_dynamics(base, self.trajs)
                info = {"rows": nup}
            A, B, c = UM.linearisation(d)
            try:
                bal = M.Balance(d, math.pi, ctrl.s, ctrl.lim)
            except M.DfsbError:
                bal = None
            info["stable"] = bal is not None
            self._learned[key] = (bal, (A, B, c, d.rest_state(theta=math.pi)), info)
        return self._learned[key][0]

    def make(self, name, ctrl, k, x, prev):
        if "@" in name or name.startswith(("oracle-first", "lqr-first")):
            # a hand-over: A's set-points for the first N steps, then B's ("A+B@N"; the diagnostic
            # "oracle-firstN" is oracle+lqr@N, "lqr-firstN" lqr+oracle@N)
            if "@" in name:
                pair, n_first = name.split("@")
                first, then = pair.split("+")
            else:
                first, n_first = name.split("-first")
                then = "lqr" if first == "oracle" else "oracle"
            a, b = self.make(first, ctrl, k, x, prev), self.make(then, ctrl, k, x, prev)
            count = [0]

            def pi(th, al, sent, plant):
                count[0] += 1
                return (a if count[0] <= int(n_first) else b)(th, al, sent, plant)
            return pi
        if name == "lqr":
            bal = ctrl._bal
            return lambda th, al, sent, plant: bal.u(ctrl.dyn.state_from_history(th, al, sent),
                                                    M.nearest_upright(th[-1]))
        if name == "lqr-true":            # diagnostic: the loop's gain on the plant's noise-free positions
            bal, dyn = ctrl._bal, ctrl.dyn
            tt, ta = [v[1] for v in self.truth[:-1]], [v[0] for v in self.truth[:-1]]

            def pi(th, al, sent, plant):
                z = plant.true_state()
                tt.append(float(z[2]))
                ta.append(float(z[0]))
                return bal.u(dyn.state_from_history(tt, ta, sent), M.nearest_upright(th[-1]))
            return pi
        if name in ("lqr-ekf", "lqr-ekfv", "lqr-ekfp", "oracle-ekf"):
            ora = arm = None
            if name == "oracle-ekf":
                ora = self._oracle.setdefault(False, oracle_terms(self.p, ctrl.s))
                arm = OracleKF(ora, self.p)
            return HistoryEKF(self._ekf_at(ctrl, k, physics=name == "lqr-ekfp", variance=name == "lqr-ekfv"),
                              ctrl, self.p.dt, ora, arm)
        if name.startswith("lqr-wait"):   # lqr-waitA[rR]: the swing-up plan until |theta - pi| < A (and rate < R)
            a, _, r = name[len("lqr-wait"):].partition("r")
            return self._wait(ctrl, float(a or WAIT_ERR), float(r or math.inf))
        if name.startswith("oracle"):
            agile = name.endswith("-agile")
            if agile not in self._oracle:
                ws = replace(ctrl.s, **AGILE) if agile else ctrl.s
                self._oracle[agile] = oracle_terms(self.p, ws)
            t = self._oracle[agile]
        if name in ("oracle", "oracle-agile"):
            K, zs = t["K"], t["zs"]
            return lambda th, al, sent, plant: float(-(K @ oracle_deviation(zs, plant, sent))[0])
        if name == "oracle-lqg-tp":       # diagnostic: oracle-lqg's wrist and arm, the true pendulum
            kf, zs, K = OracleKF(t, self.p), t["zs"], t["K"]

            def pi(th, al, sent, plant):
                kf(th, al, sent, plant)
                d, z = kf.d.copy(), plant.true_state()
                d[2], d[5] = M.wrap_angle(z[2] - math.pi), z[5] - zs[5]
                return float(-(K @ d)[0])
            return pi
        if name.startswith("oracle-lqg"):   # oracle-lqgS: the filter started S samples before the switch (20)
            return OracleKF(t, self.p, start=int(name[len("oracle-lqg"):] or 20))
        if name == "oracle-measured":
            K, zs, dt = t["K"], t["zs"], self.p.dt
            return lambda th, al, sent, plant: float(-(K @ measured_deviation(zs, th, al, sent, dt))[0])
        if name in ("oracle-qp", "oracle-qp-agile"):
            qp = M.BalanceQP(t["A"], t["B"], np.zeros(len(t["zs"])), t["Q"], t["R"], t["N"], t["P"],
                             ctrl.lim, ORACLE_QP_HORIZON)

            def pi(th, al, sent, plant):
                U = qp.solve(oracle_deviation(t["zs"], plant, sent), plant.last_u)
                return float(U[0]) if U is not None else float(-(t["K"] @ oracle_deviation(t["zs"], plant, sent))[0])
            return pi
        if name in ("mpc-physics", "mpc-physics3"):
            return self._mpc(ctrl, k, x, 3 if name.endswith("3") else self.iters)
        if name == "lqr-relin":
            return self._relin(ctrl)
        if name == "lqr-mm":              # one gain for the physics part, lqr-pi-upright and lqr-arx
            key = (id(ctrl), name)
            if key not in self._gains:
                t = M.lqr_terms(ctrl.balance_dyn, math.pi, ctrl.s, ctrl.lim.dt)
                lins = [(t["A"], t["B"])]
                for other in ("lqr-pi-upright", "lqr-arx"):
                    self._learned_balance(ctrl, other)
                    A, B, _, _ = self._learned[(id(ctrl), other)][1]
                    lins.append((A, B.reshape(-1, 1)))
                K = UM.multi_model_gain(lins, t["Q"], t["R"], t["N"], t["K"])
                self._gains[key] = (K if K is not None else ctrl._bal.K, K is not None)
            K, bal = self._gains[key][0], ctrl._bal
            return lambda th, al, sent, plant: float(-(K @ bal._deviation(
                ctrl.dyn.state_from_history(th, al, sent), M.nearest_upright(th[-1])))[0])
        if name == "lqr-acc":             # the loop's linearisation, set-point acceleration weight x10
            key = (id(ctrl), name)
            if key not in self._gains:
                b = M.Balance(ctrl.balance_dyn, ctrl._bal.target, replace(ctrl.s, lqr_r_acc=ACC_R), ctrl.lim)
                self._gains[key] = (b.K, True, b)
            b = self._gains[key][2]
            return lambda th, al, sent, plant: b.u(ctrl.dyn.state_from_history(th, al, sent), M.nearest_upright(th[-1]))
        if name in ROBUST:                # session 13's robust gains (``_robust``)
            K, aug = self._robust(ctrl, name)
            dyn, bal = ctrl.dyn, ctrl._bal
            if not aug:
                return lambda th, al, sent, plant: float(-(K @ bal._deviation(
                    dyn.state_from_history(th, al, sent), M.nearest_upright(th[-1])))[0])
            return lambda th, al, sent, plant: float(-(K @ (UM.augmented_state(dyn, th, al, sent) - np.r_[
                bal.rest_state(M.nearest_upright(th[-1])), 0.0]))[0])
        if _is_grey(name):
            g = self._grey_at(ctrl, name) if name in GREY else self._grey_variant(ctrl, name)
            if g is None:                 # no fit or no stabilising gain: the loop's LQR
                return self.make("lqr", ctrl, k, x, prev)
            return GreyPolicy(g, self.p)
        if name in ("lqr-kf", "lqr-kf-q"):   # the loop's LQR on a Kalman filter of its own model
            bal = ctrl._bal
            return UM.HistoryKF(bal.A, bal.B, bal.c, bal.K, ctrl.balance_dyn, self.p,
                                q=KF_Q * (100.0 if name == "lqr-kf-q" else 1.0))
        if name in LEARNED:
            bal = self._learned_balance(ctrl, name) or ctrl._bal
            return lambda th, al, sent, plant: bal.u(ctrl.dyn.state_from_history(th, al, sent),
                                                    M.nearest_upright(th[-1]))
        raise SystemExit(f"unknown candidate {name!r}")

    def _grey_at(self, ctrl, name):
        """lqr-grey's model for this episode (cached): the grey-box fit on the loop's trajectories
        (``GB.fit``; oracle-grey: the simulator's values, the noise of lqr-grey's fit), the
        sampled upright model with the loop's ARX rows (``GB.GreyModel``), its LQR gain and the
        filter's process noise; None where the gain does not stabilise the model."""
        key = (id(ctrl), name)
        if key not in self._grey:
            dt = self.p.dt
            if name == "oracle-grey":
                base = self._grey_at(ctrl, "lqr-grey")
                info = dict(base[4]) if base is not None else {"one_step_rms": 1e-3}
                p = GB.plant_values(self.p)
            else:
                t0 = time.process_time()
                p, info = GB.fit(self.trajs, dt)
                info["fit_s"] = time.process_time() - t0
            V = E.encoder_variance(self.p)
            Q = GB.process_noise(info["one_step_rms"], V, dt)
            try:
                model = GB.GreyModel(p, ctrl.dyn, dt)
                K = model.lqr(ctrl.s, dt)
                info["stable"] = True
                self._grey[key] = (p, model, K, Q, info)
            except (ValueError, np.linalg.LinAlgError):
                info["stable"] = False
                self._grey[key] = None
                self._grey[(id(ctrl), name, "info")] = info
        return self._grey[key]

    def _grey_variant(self, ctrl, name):
        """session 21's variants of lqr-grey: the same fit and filter, the gain designed on z
        changed (grey-ztrue: the simulator's, a diagnostic; grey-zX: X times the fitted z), for
        z X, z, z / X at once (grey-mmX: ``UM.multi_model_gain``), or with one LQR weight of
        ``MPCSettings`` changed (grey-w:KEY=VALUE)."""
        key = (id(ctrl), name)
        if key not in self._grey:
            base = self._grey_at(ctrl, "lqr-grey")
            self._grey[key] = None
            if base is None:
                return None
            p, model, K, Q, info = base
            dt, zi = self.p.dt, GB.NAMES.index("z")

            def at(z):
                q = np.array(p, np.float64)
                q[zi] = min(max(z, GB.LO[zi]), GB.HI[zi])
                return GB.GreyModel(q, ctrl.dyn, dt)
            try:
                if name == "grey-ztrue":
                    K = at(GB.plant_values(self.p)[zi]).lqr(ctrl.s, dt)
                elif name.startswith("grey-w:"):   # grey-w:KEY=VALUE: the gain with one LQR weight changed
                    weight, val = name[len("grey-w:"):].split("=")
                    K = model.lqr(replace(ctrl.s, **{weight: float(val)}), dt)
                elif name.startswith("grey-mm"):
                    x = float(name[len("grey-mm"):])
                    ms = [at(p[zi] * x), model, at(p[zi] / x)]
                    Qw, R, N = model.lqr_weights(ctrl.s, dt)
                    K = UM.multi_model_gain([(m.A, m.B[:, None]) for m in ms], Qw, R, N, K[None])
                    if K is None:
                        return None
                    K = K[0]
                else:
                    K = at(p[zi] * float(name[len("grey-z"):])).lqr(ctrl.s, dt)
            except (ValueError, np.linalg.LinAlgError):
                return None
            self._grey[key] = (p, model, K, Q, info)
        return self._grey[key]

    def _wait(self, ctrl, max_err: float, max_rate: float):
        """lqr-waitA (lqr-waitArR): a switch that waits.  The swing-up's running plan
        (``ctrl._planned``: its set-points with its iLQG feedback on the measured state; not
        replanned in the branch) until the measured |wrap(theta_k - pi)| is below ``max_err`` (and
        the rate |theta_k - theta_{k-1}| / dt below ``max_rate``) and the loop's basin check
        (``Balance.catches``) holds, at most WAIT_MAX steps; then the loop's LQR.  ``waited``:
        the steps it waited."""
        bal, dyn, dt = ctrl._bal, ctrl.dyn, ctrl.lim.dt
        state = {"lqr": False, "n": 0}

        def pi(th, al, sent, plant):
            x = dyn.state_from_history(th, al, sent)
            tgt = M.nearest_upright(th[-1])
            if not state["lqr"]:
                rate = abs(th[-1] - th[-2]) / dt if len(th) > 1 else 0.0
                near = abs(M.wrap_angle(th[-1] - math.pi)) < max_err and rate < max_rate
                if state["n"] >= WAIT_MAX or (near and bal.catches(x, sent[-1] if sent else 0.0, tgt)):
                    state["lqr"] = True
                    pi.waited = state["n"]
                else:
                    state["n"] += 1
                    return ctrl._planned(len(sent), x)
            return bal.u(x, tgt)
        pi.waited = None
        return pi

    def _ekf_at(self, ctrl, k, physics: bool = False, variance: bool = False):
        """A copy of the EKF (``HistoryEKF``) run from EKF_START samples before step k through
        the measured history to step k (cached per controller, step and model)."""
        key = (id(ctrl), k, physics, variance)
        if key not in self._ekfs:
            dyn = ctrl.balance_dyn if physics else ctrl.dyn
            arx = ctrl.dyn.arx
            res = []
            for tr in self.trajs:
                pred, b = arx.one_step(tr)
                res.append(b - pred)
            # the residual of an ARX row on noisy readings carries V (1 + sum a_i^2) of them
            v = E.encoder_variance(self.p)
            share = v * (1.0 + float(np.sum(np.asarray(arx.coef[:arx.na]) ** 2)))
            q_alpha = max(float(np.var(np.concatenate(res))) - share, 0.01 * v) if res else v
            th, al, sent = ctrl.theta, ctrl.alpha, ctrl.sent
            j0 = max(1, len(th) - 1 - EKF_START)
            f = E.history_ekf(dyn, ctrl.dyn.state_from_history(th[:j0 + 1], al[:j0 + 1], sent[:j0]),
                              E.encoder_variance(self.p), q_alpha, variance=variance)
            f.q_alpha = q_alpha
            zs = []
            for j in range(j0 + 1, len(th)):
                f.predict(sent[j - 1])
                zs.append(f.update([th[j], al[j]]))
            self._ekfs[key] = f
            self.innovations[(id(ctrl), k)] = np.var(np.asarray(zs), axis=0).tolist() if zs else None
        f = copy.copy(self._ekfs[key])
        f.x, f.P = f.x.copy(), f.P.copy()
        return f

    def _robust(self, ctrl, name):
        """(K, augmented?) of a robust-gain candidate for this episode's controller, cached; its
        choice (family member, worst model radius) in ``self._gains[key][2]``:

        - ``lqr-post``: ``multi_model_gain`` (average cost) over POST_SAMPLES models whose theta
          rows are drawn from the physics part's posterior (``posterior_models``), from the loop's K;
        - ``lqr-jerk``: the loop's weights plus the set-point jerk weight JERK_R (``shaped_weights``);
        - ``lqr-post-pick`` / ``lqr-margin``: the ``gain_family`` member with the smallest worst
          closed-loop radius on POST_SAMPLES posterior models / on the ``structural_models``."""
        key = (id(ctrl), name)
        if key not in self._gains:
            bd, dt = ctrl.balance_dyn, ctrl.lim.dt
            info = {}
            if name == "lqr-post":
                t = M.lqr_terms(bd, math.pi, ctrl.s, dt)
                K = UM.multi_model_gain(UM.posterior_models(bd, POST_SAMPLES, seed=13), t["Q"], t["R"], t["N"], t["K"])
                info["own"] = K is not None
                self._gains[key] = (K if K is not None else ctrl._bal.K, False, info)
            else:
                A, B, fam = UM.gain_family(bd, ctrl.s, dt)
                if name == "lqr-jerk":
                    lab = f"acc {UM.FAMILY_ACC[0]:g} jerk {JERK_R:g}"
                    pick = [f for f in fam if f[0] == lab] or fam[:1]
                    lab, K = pick[0]
                else:
                    if name == "lqr-margin":
                        models = UM.structural_models(A, B, bd)
                    else:
                        models = [UM.augment_u_lags(Ai, Bi, bd) for Ai, Bi in
                                  UM.posterior_models(bd, POST_SAMPLES, seed=13)]
                    worst = [(UM.worst_radius(K, models), lab, K) for lab, K in fam]
                    w, lab, K = min(worst, key=lambda v: v[0])
                    info["worst"] = w
                    info["worst_nominal"] = worst[0][0]
                info["member"] = lab
                self._gains[key] = (K, True, info)
                self._views[key] = UM.augmented_view(bd)
        return self._gains[key][0], self._gains[key][1]

    def _mpc(self, ctrl, k, x, iters):
        bd = ctrl.balance_dyn
        ms = replace(ctrl.s, balance="mpc", budget_ms=None, iterations=iters)
        c2 = M.MPCController(bd, ctrl.lim, L._task_costs(bd, self.s.swing, self.p), ms, guesses=None)
        U0 = ctrl._plan_rest(k, ms.horizon)
        c2.start(U0, bd.simulate(x, U0)[0], M.nearest_upright(ctrl.theta[-1]), k)
        c2.theta, c2.alpha, c2.sent = list(ctrl.theta[:-1]), list(ctrl.alpha[:-1]), list(ctrl.sent)
        c2.plan_k = k                     # the warm start is the running plan from step k

        def pi(th, al, sent, plant):
            u = c2.act(th[-1], al[-1])
            self.mpc_ms.append(c2.replan_ms[-1])
            return u
        return pi

    def _relin(self, ctrl):
        bal, dyn, lim = ctrl._bal, ctrl.balance_dyn, ctrl.lim

        def pi(th, al, sent, plant):
            x = ctrl.dyn.state_from_history(th, al, sent)
            tgt = M.nearest_upright(th[-1])
            z = x.copy()
            z[dyn.slices["theta"]] += bal.target - tgt
            try:
                t = M.lqr_terms(dyn, bal.target, ctrl.s, lim.dt, at=(z, sent[-1] if sent else 0.0))
                return float(-(t["K"] @ (z - bal.xs))[0])
            except M.DfsbError:           # no stabilising gain there: the LQR at upright
                return bal.u(x, tgt)
        return pi


class GreyPolicy:
    """lqr-grey: ``GB.GreyBalance``'s set-point, its filter started GREY_START samples before the
    switch; records the estimate (theta, its rate) and, a diagnostic, the arm's error."""

    def __init__(self, g, params):
        p, model, K, Q, _ = g
        self.bal = GB.GreyBalance(p, model, K, Q, E.encoder_variance(params), params.dt)
        self.est, self.arm = [], []
        self.ms = self.bal.ms

    def __call__(self, th, al, sent, plant) -> float:
        self.bal.observe(th, al, start=len(th) - 1 - GREY_START)
        u = self.bal.u(th, al, sent, M.nearest_upright(th[-1]))
        x = self.bal.ekf.x
        self.est.append((x[2], x[3], (al[-1] - al[-2]) / self.bal.dt))
        z = plant.true_state()
        self.arm.append((float(x[0] - z[1]), float(x[1] - z[4])))   # a diagnostic: the arm's estimate error
        return u


def play(policy, plant, ctrl, tgt: float, steps: int) -> dict:
    """``steps`` steps of ``policy`` from the plant as it is, the controller's histories
    continued; stops at the fall."""
    lim, dt = ctrl.lim, ctrl.lim.dt
    th, al, sent = list(ctrl.theta), list(ctrl.alpha), list(ctrl.sent)
    us, trace, truth, meas = [], [], [], []
    for j in range(steps):
        prev = sent[-1] if sent else 0.0
        if j < EST_STEPS:                 # the true (theta, its rate, alpha's rate) and the measured-difference one
            z = plant.true_state()
            truth.append((z[2], z[5], z[3]))
            j1 = -2 if len(th) > 1 else -1
            meas.append((th[-1], (th[-1] - th[j1]) / dt, (al[-1] - al[j1]) / dt))
        u = lim.clamp(policy(th, al, sent, plant), prev)
        obs = plant.step(u)
        sent.append(u)
        al.append(float(obs[0]))
        th.append(float(obs[1]))
        us.append(u)
        trace.append(th[-1])
        if abs(th[-1] - tgt) > FALL:
            break
    out = outcome(np.asarray(trace), np.asarray(us), ctrl.sent[-1] if ctrl.sent else 0.0, tgt, steps, lim)
    out["_hist"] = (th, al, sent)
    out["sq_meas"] = _sq_errors(meas, truth)
    if getattr(policy, "est", None):
        out["sq_est"] = _sq_errors(policy.est[:len(truth)], truth)
    if getattr(policy, "ms", None):
        out["ms"] = policy.ms
    if getattr(policy, "arm", None):      # lqr-grey: RMS of the arm (beta, beta') estimate over EST_STEPS
        a = np.asarray(policy.arm[:EST_STEPS])
        out["arm_rms"] = np.sqrt((a ** 2).mean(0)).tolist()
    if hasattr(policy, "waited"):
        out["waited"] = policy.waited
    return out


def _sq_errors(est, truth) -> list:
    """[n, sum of squared errors of theta (wrapped), its rate, alpha's rate] of estimates against
    the true values, step by step."""
    e = np.asarray(est, dtype=np.float64)[:, :3] - np.asarray(truth, dtype=np.float64)[:len(est)]
    e[:, 0] = M.wrap_angle(e[:, 0])
    return [int(len(e)), *map(float, (e ** 2).sum(0))]


def outcome(theta, u, prev0, tgt, steps, lim) -> dict:
    """held / fall / limits of a catch from its measured theta after the switch and its set-points
    (held: never beyond FALL from ``tgt``, within HOLD_TOL over the last second of ``steps``)."""
    step, u_max, last = lim.rate_max * lim.dt, lim.u_max, int(round(1.0 / lim.dt))
    err = np.abs(theta - tgt)
    out_idx = np.flatnonzero(err > FALL)
    fall = int(out_idx[0]) + 1 if out_idx.size else None
    n = fall if fall is not None else len(theta)
    held = fall is None and len(theta) >= steps and bool(np.all(err[steps - last:steps] < HOLD_TOL))
    uu = u[:n]
    du = np.abs(np.diff(np.r_[prev0, uu]))
    return {"held": held, "fall": fall, "n": int(len(theta)),
            "umax": float(np.abs(uu).max()) if uu.size else 0.0,
            "at_rate": int(np.sum(du >= step * (1 - 1e-9))),
            "at_box": int(np.sum(np.abs(uu) >= u_max - 1e-9)),
            "trace": theta[:n].tolist()}


# --------------------------------------------------------------------------- the run


def _success_step(theta, n_hold: int, tol: float):
    run = 0
    for i in range(1, len(theta)):
        run = run + 1 if abs(M.wrap_angle(theta[i] - math.pi)) < tol else 0
        if run >= n_hold:
            return i
    return None


class Brancher:
    """``MPCController.on_switch``: at each switch, the plant's snapshot and noise state; each
    candidate of ``names`` played ``steps`` steps from them (``play``); the plant and the noise
    state restored.  ``finish`` adds the factual outcomes from the controllers' histories."""

    def __init__(self, plant, cands: Candidates, names, steps: int, seed=None):
        self.plant, self.cands, self.names, self.steps, self.seed = plant, cands, list(names), steps, seed
        self.episode = 0
        self.records = []                 # (controller, upright, record)
        self.truth, self.branching = [], False   # the plant's [alpha, theta] at each sample (lqr-true)
        step, reset = plant.step, plant.reset

        def stepping(u):
            obs = step(u)
            if not self.branching:
                self.truth.append(plant.true_state()[[0, 2]])
            return obs

        def resetting(*a, **kw):
            obs = reset(*a, **kw)
            self.truth = [plant.true_state()[[0, 2]]]
            return obs
        plant.step, plant.reset = stepping, resetting

    def __call__(self, ctrl, k, x, prev) -> None:
        plant = self.plant
        snap, rs = plant.snapshot(), copy.deepcopy(plant.rng.bit_generator.state)
        tgt = M.nearest_upright(ctrl.theta[-1])
        rec = {"seed": self.seed, "episode": self.episode, "k": k,
               "err": float(abs(M.wrap_angle(ctrl.theta[-1] - math.pi))),
               "rate": float(ctrl.switches[-1][2]), "jump": float(ctrl.switches[-1][3]),
               "true_theta_dot": float(plant.true_state()[5]), "cands": {}}
        t0 = time.perf_counter()
        self.branching = True
        self.cands.truth = list(self.truth)
        rec["truth_aligned"] = len(self.truth) == len(ctrl.theta)
        for name in self.names:
            plant.restore(snap)
            plant.rng.bit_generator.state = copy.deepcopy(rs)
            n_ms = len(self.cands.mpc_ms)
            rec["cands"][name] = play(self.cands.make(name, ctrl, k, x, prev), plant, ctrl, tgt, self.steps)
            if name.startswith("mpc-physics"):
                rec["cands"][name]["ms"] = self.cands.mpc_ms[n_ms:]
        hists = {n: c.pop("_hist") for n, c in rec["cands"].items()}
        if (id(ctrl), k) in self.cands.innovations:   # [theta, alpha]: 1 where the filter's noise is right
            rec["ekf_innovation_var"] = self.cands.innovations[(id(ctrl), k)]
        for name in self.names:           # the learned linearisations' fit (rows, tau, sigma, stable)
            v = self.cands._learned.get((id(ctrl), name))
            if v is not None:
                rec["cands"][name]["fit"] = v[2]
        if "oracle" in hists:             # each linear model's predictions on the oracle's branch
            th, al, sent = hists["oracle"]
            i0, n = len(ctrl.theta) - 1, rec["cands"]["oracle"]["n"]
            rec["eig"] = {n: float(np.abs(np.linalg.eigvals(v[0])).max())
                          for n, v in self.cands.affine(ctrl, self.names).items()}
            rec["eig"]["oracle"] = float(np.abs(np.linalg.eigvals(self.cands._oracle[False]["A"])).max())
            Ao, Bo = self.cands._oracle[False]["A"], self.cands._oracle[False]["B"]
            rec["rho"] = {n: float(np.abs(np.linalg.eigvals(UM.true_closed_loop(
                K, self.cands._views.get((id(ctrl), n), ctrl.balance_dyn), Ao, Bo))).max())
                for n, K in self.cands.gains(ctrl, self.names).items()}
            rec["robust"] = {n: self.cands._gains[(id(ctrl), n)][2] for n in self.names if n in ROBUST}
            rec["pred"] = UM.prediction_errors(self.cands.affine(ctrl, self.names), ctrl.dyn.state_from_history,
                                               th, al, sent, i0, n, PRED_HORIZON)
        g_names = [n for n in self.names if _is_grey(n)]
        if g_names:                       # the grey box's fit and its controller's radius on the plant
            t = self.cands._oracle.setdefault(False, oracle_terms(self.cands.p, ctrl.s))
            V = E.encoder_variance(self.cands.p)
            rec["grey"] = {}
            for n in g_names:
                g = self.cands._grey.get((id(ctrl), n))
                if g is None:
                    rec["grey"][n] = {"stable": False, **{k: v for k, v in self.cands._grey.get(
                        (id(ctrl), n, "info"), {}).items() if k in ("p", "cost", "one_step_rms")}}
                    continue
                p, model, K, Q, info = g
                try:
                    rho = GB.closed_loop_radius(model, K, GB.steady_gain(model, Q, V), t["A"], t["B"])
                except (ValueError, np.linalg.LinAlgError):
                    rho = None
                rec["grey"][n] = {"p": list(map(float, p)), "rho": rho,
                                  **{k: info[k] for k in ("cost", "one_step_rms", "fit_s", "starts") if k in info}}
        plant.restore(snap)
        plant.rng.bit_generator.state = rs
        self.branching = False
        rec["branch_s"] = time.perf_counter() - t0
        self.records.append((ctrl, tgt, rec))

    def finish(self, lim, steps: int, n_hold: int, tol: float) -> list:
        """The records with the factual outcome (``outcome`` of the controller's own theta and
        set-points after the switch; ``decided`` when it fell or ran ``steps``), whether the
        switch came after the episode's success (the kicks phase) and, for ``lqr``, the largest
        difference of its replayed theta from the factual one over the steps both ran."""
        out = []
        for ctrl, tgt, rec in self.records:
            k = rec["k"]
            f = outcome(np.asarray(ctrl.theta[k + 1:k + 1 + steps]), np.asarray(ctrl.sent[k:k + steps]),
                        ctrl.sent[k - 1] if k else 0.0, tgt, steps, lim)
            f["decided"] = f["fall"] is not None or f["n"] >= steps
            ss = _success_step(ctrl.theta, n_hold, tol)
            rec["after_success"] = ss is not None and k >= ss
            if "lqr" in rec["cands"]:
                rep = np.asarray(rec["cands"]["lqr"]["trace"])
                m = min(len(rep), len(f["trace"]))
                rec["replay_diff"] = float(np.abs(rep[:m] - np.asarray(f["trace"][:m])).max()) if m else 0.0
            rec["factual"] = f
            for c in [f, *rec["cands"].values()]:
                c.pop("trace", None)
            out.append(rec)
        return out


def run(args) -> None:
    import gymnasium as gym

    from dfsb import plant as _plant  # noqa: F401  (registers the env)
    from dfsb.cli import bound_threads

    names = [c for c in args.candidates.split(",") if c]
    restore_threads = bound_threads(1)
    # the loop as sessions 12-15 branched it: the history model's LQR balances (grey_balance off,
    # so that ``lqr`` replays the factual catch; ``--mpc grey_balance=True`` for today's default)
    s = LC._settings(args, base=L.LearnSettings(gif=False, mpc=replace(M.MPCSettings(), grey_balance=False)))
    s = replace(s, max_episodes=args.episodes)
    play_episode = L._play_episode
    try:
        for sd in LC._seeds(args.seeds):
            out = Path(args.out) / f"{args.label}_s{sd}"
            if (out / "learn.json").exists():
                continue
            env = gym.make("dfsb/FurutaWrist-v0", max_steps=10 ** 9)
            plant = env.unwrapped.plant
            br = Brancher(plant, Candidates(s, plant.params, args.mpc_iterations), names, args.steps, sd)

            def counting(*a, **kw):       # numbers the episodes for the records
                br.episode += 1
                return play_episode(*a, **kw)

            L._play_episode = counting
            fit = L._fit

            def keeping(model, trajs, *a, _c=br.cands, **kw):   # the loop's data for the learned candidates
                _c.trajs = list(trajs)
                return fit(model, trajs, *a, **kw)

            L._fit = keeping
            M.MPCController.on_switch = None if args.no_branch else (lambda c, k, x, prev: br(c, k, x, prev))
            t0 = time.perf_counter()
            try:
                r = L.learn(env, args.kind, out, settings=s, seed=sd, quiet=True)
            finally:
                L._play_episode = play_episode
                L._fit = fit
                M.MPCController.on_switch = None
                env.close()
            recs = br.finish(M.SetpointLimits.from_params(plant.params), args.steps,
                             int(round(s.hold_s / plant.params.dt)), s.success_tol)
            with open(out / "catches.jsonl", "w") as fh:
                for rec in recs:
                    fh.write(json.dumps(rec) + "\n")
            print(f"seed {sd}: {'success' if r['success'] else 'no success'} after {len(r['episodes']) - 1} "
                  f"episodes, interaction {r['interaction_s']}, {len(recs)} catches branched, "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
    finally:
        restore_threads()


# --------------------------------------------------------------------------- tables


def _bin(v: float) -> str:
    for lo, hi in zip(SPEED_BINS[:-1], SPEED_BINS[1:]):
        if lo <= v < hi:
            return f"{lo:g}-{hi:g}" if math.isfinite(hi) else f"{lo:g}+"
    return "?"


def summary(args) -> None:
    rows = []
    for d in map(Path, args.out):
        for f in sorted(d.glob("*/catches.jsonl")):
            recs = [json.loads(line) for line in f.read_text().splitlines() if line.strip()]
            _true_energy(recs, f.parent / "episodes.npz")
            rows += recs
    main = [r for r in rows if not r["after_success"]]
    print(f"{len(rows)} catches, {len(rows) - len(main)} after a success (kicks phase, left out); "
          f"{len(main)} in the learning episodes")
    names = list(main[0]["cands"]) if main else []
    if "lqr" in names:
        dec = [r for r in main if r["factual"]["decided"]]
        same = sum(r["cands"]["lqr"]["held"] == r["factual"]["held"] for r in dec)
        exact = sum(r["replay_diff"] == 0.0 for r in main)
        print(f"lqr replay: outcome as factual on {same} / {len(dec)} decided catches "
              f"({len(main) - len(dec)} undecided: the episode ended first); identical theta trace "
              f"on {exact} / {len(main)} (largest difference {max(r['replay_diff'] for r in main):.2e} rad)")
    print("\n| candidate | held / catches | median steps to fall | median max abs(u) | median steps at the rate limit | at the box | "
          "held by both (with lqr) | candidate only | lqr only | sign test p |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    fact = [r["factual"] for r in main]
    print(f"| factual (the loop) | {sum(f['held'] for f in fact)} / {len(fact)} "
          f"({sum(not f['decided'] for f in fact)} undecided) | "
          f"{_med([f['fall'] for f in fact if f['fall']])} | {_med([f['umax'] for f in fact])} | "
          f"{_med([f['at_rate'] for f in fact])} | {_med([f['at_box'] for f in fact])} | | | | |")
    for n in names:
        c = [r["cands"][n] for r in main]
        cell = ""
        if "lqr" in names and n != "lqr":
            a = [r["cands"][n]["held"] for r in main]
            b = [r["cands"]["lqr"]["held"] for r in main]
            both = sum(x and y for x, y in zip(a, b))
            only_c = sum(x and not y for x, y in zip(a, b))
            only_l = sum(y and not x for x, y in zip(a, b))
            p = scipy.stats.binomtest(only_c, only_c + only_l, 0.5).pvalue if only_c + only_l else 1.0
            cell = f"{both} | {only_c} | {only_l} | {p:.2g}"
        else:
            cell = " | | | "
        print(f"| {n} | {sum(x['held'] for x in c)} / {len(c)} | {_med([x['fall'] for x in c if x['fall']])} | "
              f"{_med([x['umax'] for x in c])} | {_med([x['at_rate'] for x in c])} | {_med([x['at_box'] for x in c])} | {cell} |")
    _binned(main, names, [_bin(abs(r["rate"])) for r in main], ("0-5", "5-8", "8-11", "11+"),
            "held / catches by switch speed (measured, rad/s)")
    _binned(main, names, [_ebin(r["E_momentum"]) for r in main], EBIN_LABELS,
            "held / catches by the true momentum energy at the switch")
    if "oracle" in names and "lqr" in names:
        drop = [r for r in main if not r["cands"]["lqr"]["held"]]
        o = sum(r["cands"]["oracle"]["held"] for r in drop)
        print(f"\noracle holds {o} of the {len(drop)} catches lqr drops ({o / max(len(drop), 1):.0%})")
    preds = [r["pred"] for r in main if r.get("pred")]
    if preds:
        print(f"\n| theta prediction on the oracle's branch ({len(preds)} catches) | median 1-step RMS (mrad) | "
              f"median {PRED_HORIZON}-step RMS (mrad) | DARE stabilising | median largest abs(eig A) |")
        print("| --- | --- | --- | --- | --- |")
        for n in names:
            v = [p[n] for p in preds if n in p]
            if v:
                st = [r["cands"][n]["fit"]["stable"] for r in main if "fit" in r["cands"].get(n, {})]
                eig = [r["eig"][n] for r in main if n in r.get("eig", {})]
                print(f"| {n} | {1e3 * np.median([a for a, _ in v]):.2f} | {1e3 * np.median([b for _, b in v]):.1f} | "
                      f"{f'{sum(st)} / {len(st)}' if st else ''} | {_med(eig)} |")
        eo = [r["eig"]["oracle"] for r in main if "eig" in r]
        rh = [r for r in main if "rho" in r]
        if rh:
            print(f"\n| gain on the simulator's linearised plant ({len(rh)} catches) | median spectral radius | "
                  f"share below 1 (stabilising) | held when below 1 | held when 1 or above |")
            print("| --- | --- | --- | --- | --- |")
            for n in names:
                v = [(r["rho"][n], r["cands"][n]["held"]) for r in rh if n in r["rho"]]
                if v:
                    lo, hi = [h for x, h in v if x < 1], [h for x, h in v if x >= 1]
                    print(f"| {n} | {np.median([x for x, _ in v]):.4f} | {len(lo)} / {len(v)} | "
                          f"{sum(lo)} / {len(lo)} | {sum(hi)} / {len(hi)} |")
        print(f"| oracle (the plant's sample map) | | | | {_med(eo)} |")
    _estimate_table(main, names)
    _grey_table(main, names)
    iv = np.asarray([r["ekf_innovation_var"] for r in main if r.get("ekf_innovation_var")])
    if iv.size:
        print(f"EKF normalised innovations over the {EKF_START} samples before the switch: variance theta median "
              f"{np.median(iv[:, 0]):.2f} (IQR {np.percentile(iv[:, 0], 25):.2f}-{np.percentile(iv[:, 0], 75):.2f}), "
              f"alpha {np.median(iv[:, 1]):.2f} ({np.percentile(iv[:, 1], 25):.2f}-{np.percentile(iv[:, 1], 75):.2f}); "
              f"{len(iv)} catches (1 where the filter's noise is right)")
    for n in names:
        ms = [v for r in main for v in r["cands"][n].get("ms", [])]
        if ms:
            print(f"{n} CPU per step: median {np.median(ms):.2f} ms, p99 {np.percentile(ms, 99):.2f} ms, "
                  f"max {max(ms):.2f} ms over {len(ms)} steps; {np.mean(np.asarray(ms) > 1e3 / 140):.1%} over 7.14 ms")


def _grey_table(main, names) -> None:
    """lqr-grey / oracle-grey: their LTI controller's spectral radius on the simulator's
    linearised plant (held split by it), the fitted parameters against the config's
    (``GB.plant_values``, a diagnostic), the arm's estimate error, and the alpha -> theta
    response at upright against the plant's (``GB.alpha_to_theta``)."""
    g = [n for n in names if _is_grey(n)]
    rg = [r for r in main if r.get("grey")]
    if not g or not rg:
        return
    from dfsb.plant.params import FurutaParams

    P = FurutaParams()
    print(f"\n| grey-box controller on the simulator's linearised plant ({len(rg)} catches) | median spectral radius | "
          f"share below 1 | held when below 1 | held when 1 or above | no stabilising gain (played lqr) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for n in g:
        v = [(r["grey"][n].get("rho"), r["cands"][n]["held"]) for r in rg if n in r["grey"]]
        ok = [(x, h) for x, h in v if x is not None]
        lo, hi = [h for x, h in ok if x < 1], [h for x, h in ok if x >= 1]
        print(f"| {n} | {np.median([x for x, _ in ok]):.4f} | {len(lo)} / {len(ok)} | {sum(lo)} / {len(lo)} | "
              f"{sum(hi)} / {len(hi)} | {len(v) - len(ok)} |")
    pp = np.asarray([r["grey"]["lqr-grey"]["p"] for r in rg if r["grey"].get("lqr-grey", {}).get("p")])
    if pp.size:
        ref = GB.plant_values(P)
        print(f"\n| lqr-grey's fitted parameter ({len(pp)} catches) | median | 25-75 % | the simulator's config (diagnostic) |")
        print("| --- | --- | --- | --- |")
        for i, nm in enumerate(GB.NAMES):
            print(f"| {nm} | {np.median(pp[:, i]):.3g} | {np.percentile(pp[:, i], 25):.3g}-{np.percentile(pp[:, i], 75):.3g} | {ref[i]:.3g} |")
        f = np.array([2.0, 4.0, 5.0, 6.0, 8.0, 12.0, 15.0, 20.0])
        A, B, _ = sample_jacobians(P)
        hp = GB.plant_alpha_to_theta(A, B, f, P.dt)
        hg = np.asarray([GB.alpha_to_theta(q, f, P.dt) for q in pp])
        hr = GB.alpha_to_theta(ref, f, P.dt)
        print("\n| alpha -> theta at upright | " + " | ".join(f"{x:g} Hz" for x in f) + " |")
        print("| --- |" + " --- |" * len(f))
        print("| plant: gain dB / phase deg | " + " | ".join(f"{20 * np.log10(abs(h)):.1f} / {np.degrees(np.angle(h)):.0f}" for h in hp) + " |")
        print("| config values in the structure | " + " | ".join(f"{20 * np.log10(abs(h)):.1f} / {np.degrees(np.angle(h)):.0f}" for h in hr) + " |")
        med = np.median(20 * np.log10(np.abs(hg)), 0)
        dph = np.degrees(np.angle(hg / hp[None]))
        print("| lqr-grey fits: median gain dB / median phase minus the plant's deg | " + " | ".join(
            f"{m:.1f} / {np.median(d):+.0f}" for m, d in zip(med, dph.T)) + " |")
    for n in g:
        a = np.asarray([r["cands"][n]["arm_rms"] for r in main if r["cands"][n].get("arm_rms")])
        if a.size:
            print(f"{n}: arm estimate error over the first {EST_STEPS} steps, median over catches: beta "
                  f"{1e3 * np.median(a[:, 0]):.1f} mrad, beta rate {np.median(a[:, 1]):.3f} rad/s ({len(a)} catches)")
    fs = [r["grey"]["lqr-grey"].get("fit_s") for r in rg if r["grey"].get("lqr-grey", {}).get("fit_s")]
    if fs:
        print(f"lqr-grey fit: median {np.median(fs):.2f} s CPU per episode (max {max(fs):.2f})")


def _estimate_table(main, names) -> None:
    """RMS error of each candidate's state estimate against the true state over the first
    EST_STEPS steps of its branch (pooled over catches; until the fall where earlier), beside the
    measured-difference state's on the same branch."""
    rows = [("measured (one-step differences), lqr's branch", [r["cands"]["lqr"]["sq_meas"] for r in main
                                                               if "sq_meas" in r["cands"].get("lqr", {})])]
    rows += [(n, [r["cands"][n]["sq_est"] for r in main if "sq_est" in r["cands"][n]]) for n in names]
    rows += [(f"measured, {n}'s branch", [r["cands"][n]["sq_meas"] for r in main]) for n in names
             if any("sq_est" in r["cands"][n] for r in main)]
    rows = [(n, v) for n, v in rows if v]
    if len(rows) < 2:
        return
    print(f"\n| estimate over the first {EST_STEPS} steps (pooled RMS) | theta (mrad) | theta rate (rad/s) | "
          f"alpha rate (rad/s) | steps |")
    print("| --- | --- | --- | --- | --- |")
    for n, v in rows:
        a = np.asarray(v, dtype=np.float64)
        tot = a[:, 0].sum()
        rms = np.sqrt(a[:, 1:].sum(0) / tot)
        print(f"| {n} | {1e3 * rms[0]:.2f} | {rms[1]:.3f} | {rms[2]:.3f} | {int(tot)} |")


EDGES = (0.0, 0.9, 1.2, math.inf)
EBIN_LABELS = ("< 0.9", "0.9-1.2", ">= 1.2")


def _ebin(e: float) -> str:
    return EBIN_LABELS[int(np.searchsorted(EDGES, e, side="right")) - 1]


def _true_energy(recs, npz: Path) -> None:
    """Adds ``E_momentum`` to each record: the pendulum's energy at the switch with its
    generalised momentum (``bench/catch_states.py``'s E_momentum, 1 = upright rest) from the
    simulator's true state that episodes.npz stores (diagnosis only)."""
    from catch_states import C12, W0, pendulum_energy

    d = np.load(npz)
    for r in recs:
        a, b, th, ad, bd, thd = d[f"ep{r['episode']}_truth"][r["k"] - 1]   # the state at sample k
        r["E_momentum"] = float(pendulum_energy(th, thd + C12 * math.cos(th) * bd, W0))


def _binned(main, names, bins, order, title) -> None:
    """One markdown table: held / catches per bin of ``bins`` (one label per catch), factual and
    each candidate."""
    labels = [b for b in order if b in bins]
    print(f"\n| {title} | " + " | ".join(labels) + " |")
    print("| --- |" + " --- |" * len(labels))
    for n in ["factual", *names]:
        cells = []
        for b in labels:
            sel = [r for r, bb in zip(main, bins) if bb == b]
            h = sum((r["factual"] if n == "factual" else r["cands"][n])["held"] for r in sel)
            cells.append(f"{h} / {len(sel)}")
        print(f"| {n} | " + " | ".join(cells) + " |")


def _med(v):
    v = [x for x in v if x is not None]
    return f"{np.median(v):.3g}" if v else "-"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("out")
    r.add_argument("seeds")
    r.add_argument("--label", default="cf")
    r.add_argument("--kind", default="sp")
    r.add_argument("--episodes", type=int, default=5)
    r.add_argument("--candidates", default="lqr,oracle,oracle-qp,oracle-lqg,oracle-measured,oracle-agile,oracle-qp-agile,mpc-physics,mpc-physics3,lqr-relin")
    r.add_argument("--steps", type=int, default=300)
    r.add_argument("--mpc-iterations", type=int, default=1)
    r.add_argument("--no-branch", action="store_true", help="the loop without the hook (the factual check)")
    r.add_argument("--mpc", action="append", default=[])
    r.add_argument("--swing", action="append", default=[])
    r.add_argument("--learn", action="append", default=[])
    sm = sub.add_parser("summary")
    sm.add_argument("out", nargs="+")
    a = ap.parse_args(argv)
    {"run": run, "summary": summary}[a.cmd](a)


if __name__ == "__main__":
    main()
