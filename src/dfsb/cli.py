"""The `dfsb` command line (contracts in DESIGN.md).

Errors a user can fix print one line, `dfsb: error: ...`, and exit 2; `--debug` shows the traceback.
A closed output pipe (`dfsb ... --json | head`) ends the command quietly with status 141 (128 +
SIGPIPE, as a Unix tool killed by it). `--threads N` bounds torch's pools and, through
threadpoolctl, every BLAS/OpenMP pool loaded (scipy's OpenBLAS included).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from .errors import DfsbError

R_CHOICES = ("identity", "diagonal", "lowrank", "structured")
# One torch thread unless asked: the GP work here (n <= a few thousand) gains little from more on
# a quiet machine and loses badly when processes share the cores (OpenMP threads spin-wait).
# Measured, quick study on 2 cores: alone 51 s with 2 threads; two at once 475 s each with 2
# threads, 33 s each with 1 (docs/decisions.md).
DEFAULT_THREADS = 1
# Above this many training windows `fit` goes sparse unless --sparse says otherwise: the exact
# GP's O(n^3) passes a minute per fit there, the sparse one fits all of EMPS in seconds
# (docs/decisions.md, ## sparse).
AUTO_SPARSE_ABOVE = 4000
# The automatic sparse fit's inducing windows; and the kinds that keep every window without
# --max-points (sparse above DEFAULT_MAX_POINTS windows): over EMPS, the Furuta whirl bed and
# arm3 tau2 / tau3, every window with m = 128 (the RBF guard on) scored 0.1585 / 0.0216 / 0.0565 /
# 0.0377 nRMSE against 0.2157 / 0.0217 / 0.0594 / 0.1772 with m = 256 and, exact on 1000 windows,
# 0.154 / 0.021 / 0.067 / 0.042 (docs/decisions.md, "Every window by default, the RBF guard, a bound
# that lost its precision (session 8, lead)")
AUTO_INDUCING = 128
EVERY_WINDOW_KINDS = ("pi", "sp")
# dfsb fit --low-speed-noise: calibration.LOW_SPEED_VARIANTS and "off" (spelled out: the parser
# imports no torch; a test checks they agree)
LOW_SPEED_CHOICES = ("heldout-add", "heldout-mean", "heldout-keep", "train-add", "train-mean",
                     "train-keep", "off")
# dfsb fit --high-speed-noise: calibration.HIGH_SPEED_VARIANTS and "off"
HIGH_SPEED_CHOICES = ("bound", "ml", "beyond-bound", "beyond-ml", "typical-ml", "off")


def _names(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise argparse.ArgumentTypeError("expected COL[,COL...]")
    return names


def _positive_or(word: str, what: str):
    """An argparse type: ``word`` itself, or a finite number > 0 (``what`` names it)."""
    def parse(text: str):
        if text == word:
            return text
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {what} or '{word}', got {text!r}") from None
        if not v > 0 or v == float("inf"):
            raise argparse.ArgumentTypeError(f"expected a positive {what}, got {text!r}")
        return v
    return parse


_rate = _positive_or("auto", "rate in Hz")            # --resample
_floor_margin = _positive_or("off", "margin (log units)")


def _floor_arg(text: str):
    """--variance-floor: a margin, 'off', 'profile' (``gp.profile_scales``) or 'sandwich'
    (``gp.sandwich_excess`` on top of 'profile')."""
    return text if text in ("profile", "sandwich") else _floor_margin(text)


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


class Progress:
    """Training progress on stderr (evaluations and loss); silent with --quiet."""

    def __init__(self, label: str, quiet: bool):
        self.label, self.quiet, self.t0 = label, quiet, time.perf_counter()
        self._bar = None
        if not quiet:
            from tqdm import tqdm
            self._bar = tqdm(desc=label, unit="eval", file=sys.stderr, leave=True, mininterval=1.0,
                             dynamic_ncols=True)

    def __call__(self, evaluations: int, loss: float) -> None:
        if self._bar is not None:
            self._bar.update(evaluations - self._bar.n)
            self._bar.set_postfix(nll=f"{loss:.4f}", refresh=False)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def build_parser() -> argparse.ArgumentParser:
    from .data import DEFAULT_MAX_POINTS
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    common.add_argument("--quiet", action="store_true", help="no progress output")
    common.add_argument("--seed", type=int, default=0, help="seed of every random generator")
    common.add_argument("--threads", type=_positive_int, default=DEFAULT_THREADS,
                        help=f"threads of every pool: torch, BLAS, OpenMP (default "
                             f"{DEFAULT_THREADS}: see docs/decisions.md)")

    data = argparse.ArgumentParser(add_help=False)   # how a data file is read
    data.add_argument("--time", default="t", metavar="COL",
                      help="the time column, in seconds (default t)")
    data.add_argument("--resample", type=_rate, default=None, metavar="HZ",
                      help="put an irregular log on a uniform grid of HZ by linear "
                           "interpolation; auto: the median rate (evaluate/predict: the model's)")
    data.add_argument("--topic", action="append", default=[], metavar="TOPIC",
                      help="ROS 2 bags: a sensor_msgs/JointState topic (positions by joint "
                           "name); repeat for topics giving inputs (held to its stamps)")

    parser = argparse.ArgumentParser(
        prog="dfsb",
        description="Derivative-free semiparametric GP models of robot dynamics from positions.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("simulate", parents=[common], help="simulate an embedded plant")
    p.add_argument("--plant", choices=("furuta", "arm3"), default="furuta",
                   help="furuta (default): the pendulum on a robot wrist; arm3: a 3-joint arm")
    p.add_argument("--excitation", required=True,
                   help="furuta: sin, trw or whirl; arm3: sin or reach (docs/plant.md)")
    p.add_argument("--duration", type=float, required=True, help="seconds")
    p.add_argument("--out", required=True, help="data file to write (.npz or .csv)")
    p.add_argument("--plot", action="store_true", help="also write a PNG next to the data file")
    p.add_argument("--gif", help="also render a GIF of the run (headless rendering needed)")

    p = sub.add_parser("fit", parents=[common, data], help="train a model on data files")
    p.add_argument("--data", action="append", required=True, metavar="FILE",
                   help="training file (NPZ/CSV/MAT); repeat for several")
    p.add_argument("--task", choices=("forward", "inverse"), required=True)
    p.add_argument("--target", required=True, metavar="COL")
    p.add_argument("--positions", type=_names, required=True, metavar="COL[,COL...]")
    p.add_argument("--input", type=_names, default=(), metavar="COL[,COL...]")
    p.add_argument("--model", choices=("der", "np", "pi", "sp", "pi-der", "sp-der"), required=True)
    p.add_argument("--physics", metavar="FILE.toml", help="physical model (pi, sp, pi-der, sp-der)")
    p.add_argument("--lags", type=_positive_int, default=10, help="history length M (default 10)")
    p.add_argument("--input-lags", type=int, default=0, help="input history length (default 0)")
    p.add_argument("--periodic", type=_names, default=(), metavar="COL[,COL...]",
                   help="angle positions whose windows are shifted by 2 pi k into [-pi, pi)")
    p.add_argument("--r", dest="r_kind", choices=R_CHOICES, default="structured",
                   help="feature matrix R of the NP part (Appendix 4; default structured)")
    p.add_argument("--der-pole", type=float, default=None,
                   help="pole of the filtered differences of the derivative baselines")
    p.add_argument("--max-points", type=int, default=None,
                   help="cap on training windows, spread evenly over the files (default: every "
                        "window for pi and sp, sparse above 2000; 2000 for the other kinds; 0: none)")
    p.add_argument("--sparse", type=_positive_int, default=None, metavar="M",
                   help="the RBF part by M inducing windows, the PI part exact in weight space "
                        "(keeps every window unless --max-points; default: pi and sp exact up to "
                        f"{DEFAULT_MAX_POINTS} windows and sparse with {AUTO_INDUCING} above, the other "
                        f"kinds exact on {DEFAULT_MAX_POINTS} and sparse above {AUTO_SPARSE_ABOVE})")
    p.add_argument("--sparse-method", choices=("titsias", "fitc"), default="titsias",
                   help="--sparse objective: Titsias' variational bound (default) or FITC")
    p.add_argument("--device", default="cpu", metavar="DEV",
                   help="torch device of the sparse GP engine: cpu (default) or cuda")
    p.add_argument("--optimise-inducing", action="store_true",
                   help="--sparse: also optimise the inducing windows by the bound's gradient "
                        "(off by default: docs/decisions.md, ## Sparse on EMPS (session 4); "
                        "measured again in session 9)")
    p.add_argument("--inducing-rule", choices=("kmeans++", "greedy-variance"), default=None,
                   help="--sparse: how the fit re-chooses the inducing windows at the trained "
                        "hyperparameters (default kmeans++; greedy-variance: the largest Nystrom "
                        "residual first, docs/decisions.md, session 11, greedyz)")
    p.add_argument("--physics-floor", type=float, default=None, metavar="M",
                   help="exact pi/sp fits: a one-sided floor M log units below each physics scale's "
                        "data-based start, so ML-II cannot prune a term to certainty (2 measured; "
                        "default off: docs/decisions.md, ## Coverage by default (session 5, calib2))")
    p.add_argument("--hyperprior", type=float, default=None, metavar="W",
                   help="exact fits: MAP-II, a log-normal prior of std W (log units) on every kernel "
                        "scale around its data-based start (default off: ML-II)")
    p.add_argument("--variance-floor", type=_floor_arg, default=None, metavar="M|profile|sandwich|off",
                   help="pi/sp: the one-step predictive variance as if every physics scale ML-II "
                        "pruned (below its data-based start - M log units) were raised to start - M, "
                        "the mean unchanged, the calibration measured on that variance; 'profile': "
                        "each pruned scale raised to the largest value the training data cannot "
                        "reject (profile likelihood, 1.92 nats); 'sandwich': 'profile' plus the excess of the "
                        "physics weights' HAC sandwich covariance over the posterior's; 'off': none; "
                        "default: dfsb.model.VARIANCE_FLOOR, 'sandwich' for pi and sp (docs/decisions.md, "
                        "## The weights' sandwich (session 16, covgap))")
    p.add_argument("--no-calibration", action="store_true",
                   help="keep the model's own predictive std (default: scaled by c >= 1 measured "
                        "on held-out training windows, dfsb.calibration)")
    p.add_argument("--calibration", choices=("scale", "latent"), default=None,
                   help="how the held-out calibration scales the predictive std: 'scale', one c "
                        "for every window; 'latent', per window c(x) >= c, the noise and latent "
                        "variances scaled apart (grows where the GP's latent / noise ratio is "
                        "high); default: dfsb.calibration.DEFAULT_METHOD (docs/decisions.md, "
                        "## Distance-aware calibration (session 7, varcal))")
    p.add_argument("--input-noise", choices=("heldout", "resolution", "additive", "off"), default=None,
                   help="add the input-noise term g^T Sigma_x g (g: the mean's gradient in the "
                        "window, Sigma_x one variance per position) to the one-step predictive "
                        "variance, Sigma_x fitted on the held-out windows ('heldout') or the "
                        "positions' noise read from the data, the fitted noise reduced by the "
                        "term's training average ('resolution') or kept ('additive'); default: "
                        "dfsb.model.INPUT_NOISE ('resolution' for pi and sp, off for the other "
                        "kinds; docs/decisions.md, ## Noise on the inputs (session 12, nigp))")
    p.add_argument("--low-speed-noise", choices=LOW_SPEED_CHOICES, default=None,
                   help="multiply the one-step predictive's noise variance by f(x) = 1 + sum_p a_p "
                        "exp(-(v_p / s_p)^2), v_p the speed of position p at the window's newest "
                        "samples (a joint that sticks: its torque anywhere within the friction "
                        "band), a_p, s_p fitted on the held-out windows ('heldout-*') or the "
                        "training residuals ('train-*'), the fitted noise only added to ('*-add'; "
                        "'*-keep': and the std scale kept at least the calibration's) or kept as "
                        "the training windows' average ('*-mean'); default: "
                        "dfsb.model.LOW_SPEED ('heldout-keep' for sp, off for the other kinds; "
                        "docs/decisions.md, ## Noise that rises as a joint stops (session 13, "
                        "lowspeed))")
    p.add_argument("--high-speed-noise", choices=HIGH_SPEED_CHOICES, default=None,
                   help="add unit sum_p b_p (v_p / r_p)^2 to the calibrated one-step predictive "
                        "variance, v_p the speed of position p at the window's newest samples, r_p "
                        "its RMS over the training windows, b_p >= 0 from the held-out windows "
                        "(with the fastest 20 %%): the largest the data cannot reject at 1.92 nats "
                        "('bound') or the maximum likelihood ('ml'); 'beyond-*': (v_p - m_p) in place "
                        "of v_p above m_p, the training windows' largest speed, else 0; 'typical-ml': m_p their "
                        "RMS speed; default: dfsb.model.HIGH_SPEED "
                        "(pi and sp: typical-ml, the others off; docs/decisions.md, ## Noise that rises with speed "
                        "(session 17, speednoise) and ## The high-speed term for pi and sp (session 19))")
    p.add_argument("--range-guard", action=argparse.BooleanOptionalAction, default=None,
                   help="np: also refit with every RBF lengthscale bounded at its input's training "
                        "range and keep that fit where it predicts held-out training windows better "
                        "(geometric mean over the calibration's designs; default on, "
                        "dfsb.model.RANGE_GUARD: docs/decisions.md, ## The range guard on by default "
                        "(session 10, lead))")
    p.add_argument("--prior-mean", choices=("constant", "reference", "heldout"), default=None,
                   help="forward models: the GP's prior mean, 'constant' (the training targets' "
                        "mean; 0 for pi/sp) or 'reference', the constant-velocity guess "
                        "target_k - target_{k-1} that dfsb evaluate's reference makes (where the "
                        "data end the model falls back to it), or 'heldout': fit both and keep the "
                        "one that predicts held-out training windows better (the file holds the "
                        "one kept); default: dfsb.model.PRIOR_MEAN (docs/decisions.md, ## The "
                        "reference as prior mean (session 11, cvmean), ## The prior mean chosen on "
                        "held-out data (session 13, cvchoice))")
    p.add_argument("--max-iter", type=_positive_int, default=200, help="L-BFGS iterations")
    p.add_argument("--restarts", type=int, default=0, help="extra random restarts")
    p.add_argument("--arx", action="append", default=[], metavar="POS:INPUT",
                   help="also identify a linear ARX model of position POS driven by INPUT "
                        "(e.g. alpha:u, a servo-driven joint) and store it with the model")
    p.add_argument("--out", required=True, metavar="MODEL", help="model file to write")
    p.add_argument("--json", action="store_true",
                   help="print the model's summary (as `dfsb info --json`) on stdout")

    p = sub.add_parser("evaluate", parents=[common, data], help="evaluate a model on a data file")
    p.add_argument("--model", required=True)
    p.add_argument("--data", required=True, metavar="FILE")
    p.add_argument("--kstep", type=_positive_int, default=None, metavar="K",
                   help="also open-loop K-step rollouts (forward models)")
    p.add_argument("--known", type=_names, default=(), metavar="COL[,COL...]",
                   help="the positions other than the target, taken from the file during "
                        "rollouts (--kstep needs every one of them)")
    p.add_argument("--starts", type=_positive_int, default=50, help="rollout starting points")
    p.add_argument("--online", action="store_true",
                   help="also prequential online evaluation: predict each window of the file, "
                        "then learn it (rank-one GP updates from the trained model)")
    p.add_argument("--budget", type=_positive_int, default=None, metavar="N",
                   help="--online: samples kept (default: the model's training-set size)")
    p.add_argument("--policy", choices=("window", "information"), default="window",
                   help="--online: which sample leaves when the budget is full: the oldest "
                        "(window, default) or the least informative (information)")
    p.add_argument("--retrain-every", type=_positive_int, default=None, metavar="K",
                   help="--online: refit the hyperparameters on the kept samples every K "
                        "learned samples (default: never)")
    p.add_argument("--retrain-iter", type=_positive_int, default=None, metavar="I",
                   help="--online: L-BFGS iterations of each warm-started refit (default 30)")
    p.add_argument("--plot", metavar="P.png",
                   help="write a figure: measurement vs mean with the 2-sigma band, residuals "
                        "(and RMSE^k with --kstep)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")

    p = sub.add_parser("predict", parents=[common, data],
                       help="one-step predictions of a model on a data file, as CSV")
    p.add_argument("--model", required=True)
    p.add_argument("--data", required=True, metavar="FILE")
    p.add_argument("--out", required=True, metavar="P.csv",
                   help="columns t, mean, std (noise included) and the measured target where "
                        "the file has it; forward models: the next position")

    p = sub.add_parser("info", parents=[common], help="what a model file holds")
    p.add_argument("model", metavar="MODEL")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")

    p = sub.add_parser("swingup", parents=[common], help="iLQG swing-up on a learned model")
    p.add_argument("--model", required=True)
    p.add_argument("--out", required=True, metavar="DIR")

    p = sub.add_parser("learn", parents=[common],
                       help="model-based RL on the plant: explore, fit, MPC, until it swings up and balances")
    p.add_argument("--kind", choices=("der", "np", "pi", "sp", "pi-der", "sp-der"), default="sp")
    p.add_argument("--physics", metavar="FILE.toml", help="physical model (default: the Furuta model)")
    p.add_argument("--episodes", type=_positive_int, default=None, help="learning episodes (default 6)")
    p.add_argument("--excitation", choices=("chirp", "sin", "trw"), default=None,
                   help="episode 0 (default chirp: a resonance sweep)")
    p.add_argument("--excitation-s", type=float, default=None, metavar="S",
                   help="seconds of episode 0 (default 1.5, at most 10)")
    p.add_argument("--excitation-amplitude", type=float, default=None, metavar="A",
                   help="the chirp's amplitude, a share of the set-point box (default 0.8)")
    p.add_argument("--max-points", type=_positive_int, default=None, help="windows per fit (default 800)")
    p.add_argument("--balance", choices=("lqr", "mpc"), default=None,
                   help="near upright: LQR on the model linearised there (default) or the MPC's cost")
    p.add_argument("--switch", choices=("basin", "angle"), default=None,
                   help="to the LQR: once the model's LQR basin holds the state (default) or within 0.35 rad")
    p.add_argument("--balance-model", choices=("auto", "model", "physics"), default=None,
                   help="the LQR's linearisation (default auto: the SP model's physics part, else the model)")
    p.add_argument("--grey-balance", action=argparse.BooleanOptionalAction, default=None,
                   help="balance with the LQR on a grey-box upright model with the wrist's compliance as a "
                        "hidden state, fitted each episode, and its Kalman filter (default on; "
                        "--no-grey-balance: the LQR on the learned history model)")
    p.add_argument("--basin-model", choices=("linear", "nonlinear", "mean"), default=None,
                   help="the basin check's simulation: the LQR's linearisation (default), the model "
                        "it was linearised from in full (the SP's physics part), or the planner's mean")
    p.add_argument("--terminal-lqr", type=float, default=None, metavar="R",
                   help="add the balance LQR's cost-to-go to the replans' terminal cost, R x the "
                        "terminal angle term for a pure angle offset (0: off)")
    p.add_argument("--switch-jump", type=float, default=None, metavar="R",
                   help="defer a catch whose first LQR set-point is more than R rate steps from the "
                        "last one sent (0: off)")
    p.add_argument("--window-lqr", type=float, default=None, metavar="R",
                   help="swing-up replans pay the balance LQR's cost-to-go on the stage where the plan "
                        "enters the basin window, R x the terminal angle term for an angle offset (0: off)")
    p.add_argument("--disturbance-gain", type=float, default=None, metavar="G",
                   help="offset-free replans: an average (weight G per step) of the model's one-step "
                        "miss on the measured angle is added to every predicted step (0: off, the default)")
    p.add_argument("--plan-model", choices=("model", "physics", "robust"), default=None,
                   help="swing-up on the model (default), its physics part, or the plan of lower "
                        "worst-case cost on both")
    p.add_argument("--give-up", choices=("never", "late", "first"), default=None,
                   help="end a failed episode and refit: late (default: when a retry could not "
                        "arrive within it), never (retry to its end), first (at the first failed swing-up)")
    p.add_argument("--rescue-iter", type=int, default=None, metavar="N",
                   help="swing-up re-plan from the measured state (N iterations, both uprights) when the "
                        "plan's predicted arrival misses by 0.5 rad (0: off)")
    p.add_argument("--rescue-spread", type=int, default=None, metavar="STEPS",
                   help="run the rescue in the background over STEPS control steps, within each "
                        "step's budget, adopted when it halves the plan's cost (default 0: all at once)")
    p.add_argument("--risk", type=float, default=None, metavar="W",
                   help="weight of the GP-variance risk term in planning (default 0: off)")
    p.add_argument("--iterations", type=_positive_int, default=None, metavar="N",
                   help="iLQG iterations per replan (default 1; with --anytime: at least)")
    p.add_argument("--anytime", type=float, default=None, metavar="F",
                   help="more iterations per replan while the step's compute stays under F x the "
                        "budget (default 0: off)")
    p.add_argument("--anytime-max", type=_positive_int, default=None, metavar="N",
                   help="--anytime: iterations per replan at most (default 10)")
    p.add_argument("--alternate", action="store_true", default=None,
                   help="swing-up: also iterate a plan through the other upright from the measured state "
                        "in the time --anytime leaves; it takes over at under half the replan's model cost")
    p.add_argument("--precision", choices=("float64", "mixed"), default=None,
                   help="the replans' GP mean: float64 (default) or mixed (float32 RBF cross kernel)")
    p.add_argument("--budget-ms", type=float, default=None,
                   help="control budget per step (default 7.14 = 1/140 s; 0: compute counted as instant)")
    p.add_argument("--kicks", type=int, default=None, help="kicks after the success (default 5)")
    p.add_argument("--no-gif", action="store_true", help="no GIF of the final episode")
    p.add_argument("--out", required=True, metavar="DIR")

    p = sub.add_parser("reproduce", parents=[common], help="the whole study on the plant")
    p.add_argument("--quick", action="store_true", help="smaller study, under 10 minutes")
    p.add_argument("--out", required=True, metavar="DIR")
    return parser


# ----------------------------------------------------------------------------- commands
def _loader(args):
    """load(path, required, resample=...) with the command's --time/--resample/--topic."""
    from .data import load_trajectory

    def note(line):
        print(line, file=sys.stderr)

    def load(path, required, resample=args.resample):
        return load_trajectory(path, required=required, time=args.time, resample=resample,
                               topics=args.topic, note=note)
    return load


def _model_rate(model, resample):
    """--resample auto on evaluate/predict: the model's own sampling rate."""
    return 1.0 / model.config.dt if resample == "auto" else resample


def cmd_fit(args) -> int:
    from .data import DEFAULT_MAX_POINTS, WindowSpec
    from .model import DynamicsModel
    from .physics import DEFAULT_DER_POLE, PhysicalModel

    spec = WindowSpec(task=args.task, target=args.target, positions=args.positions,
                      inputs=args.input, lags=args.lags, input_lags=args.input_lags)
    spec.validate()
    physics = PhysicalModel.load(args.physics) if args.physics else None
    if physics is not None and physics.target != args.target:
        raise DfsbError(f"{args.physics}: target {physics.target!r} differs from --target {args.target!r}")
    needed = (*args.positions, *args.input, args.target)
    load = _loader(args)
    trajs = [load(args.data[0], needed)]
    rate = 1.0 / trajs[0].dt if args.resample == "auto" else args.resample   # one rate for all
    trajs += [load(f, needed, resample=rate) for f in args.data[1:]]
    if args.max_points is not None and args.max_points < 0:
        raise DfsbError(f"--max-points must be >= 0 (0: every window), got {args.max_points}")
    windows = sum(max(0, len(tr) - 1 - spec.first_step) for tr in trajs)
    sparse = args.sparse
    if sparse is None and args.max_points is None and args.model in EVERY_WINDOW_KINDS \
            and windows > DEFAULT_MAX_POINTS:
        sparse = AUTO_INDUCING       # every window by default where it was measured to pay
    if args.max_points is None:      # the exact GP keeps the cap, the sparse one every window
        max_points = None if sparse else DEFAULT_MAX_POINTS
    else:
        max_points = args.max_points or None
    if sparse is None and min(windows, max_points or windows) > AUTO_SPARSE_ABOVE:
        sparse = AUTO_INDUCING
    if args.device != "cpu":
        import torch
        if not args.device.startswith("cuda") or not torch.cuda.is_available():
            raise DfsbError(f"--device {args.device}: no such device here (torch "
                            f"{torch.__version__}, CUDA available: {torch.cuda.is_available()})")
        if not sparse:
            raise DfsbError("--device cuda runs the sparse engine only: add --sparse M")
    if args.optimise_inducing and not sparse:
        raise DfsbError("--optimise-inducing needs the sparse engine: add --sparse M")
    if args.inducing_rule and not sparse:
        raise DfsbError("--inducing-rule needs the sparse engine: add --sparse M")
    for flag, value in (("--physics-floor", args.physics_floor), ("--hyperprior", args.hyperprior)):
        if value is not None and not value > 0:
            raise DfsbError(f"{flag} must be > 0 (log units), got {value:g}")
        if value is not None and sparse:
            raise DfsbError(f"{flag} shapes the exact GP's marginal likelihood; the sparse engine "
                            f"(--sparse, or more than {AUTO_SPARSE_ABOVE} windows) does not use it")
    if args.physics_floor is not None and physics is None:
        raise DfsbError("--physics-floor acts on the physics terms' scales: give --physics FILE.toml")
    model = DynamicsModel.create(
        args.model, spec, trajs[0].dt, physics=physics, r_kind=args.r_kind,
        der_pole=DEFAULT_DER_POLE if args.der_pole is None else args.der_pole,
        periodic=args.periodic, sparse=sparse or 0, sparse_method=args.sparse_method,
        prior_mean=args.prior_mean)
    for item in args.arx:
        from .arx import ARXModel
        pos, _, inp = item.partition(":")
        if not pos or not inp:
            raise DfsbError(f"--arx expects POS:INPUT, got {item!r}")
        for tr in trajs:
            tr.column(pos), tr.column(inp)
        model.attach_arx(ARXModel.select(trajs, pos, inp))
    if args.physics_floor is not None:      # training settings only: prediction does not read them
        model.gp.hyperprior_floor = args.physics_floor
    if args.hyperprior is not None:
        model.gp.hyperprior_width = args.hyperprior
    progress = Progress(f"fit {args.model}", args.quiet)
    try:
        report = model.fit(trajs, max_points=max_points, max_iter=args.max_iter,
                           restarts=args.restarts, seed=args.seed, progress=progress,
                           device=args.device, optimise_inducing=args.optimise_inducing,
                           calibrate=False if args.no_calibration else None,
                           calibration_method=args.calibration,
                           range_guard=args.range_guard, inducing_rule=args.inducing_rule,
                           input_noise=args.input_noise, low_speed=args.low_speed_noise,
                           variance_floor=args.variance_floor, high_speed=args.high_speed_noise)
    finally:
        progress.close()
    model.save(args.out)
    # the result line stays under --quiet (which silences progress only): users asked for it
    how = f" ({sparse} inducing windows, {args.sparse_method})" if sparse else ""
    print(f"dfsb: trained {args.model}{how} on {model.gp.X.shape[0]} windows in "
          f"{report.seconds:.1f} s ({report.evaluations} evaluations, NLL/n {report.nll:.4f}); "
          f"wrote {args.out}", file=sys.stderr)
    guard = model.config.extra.get("rbf_guard")
    if guard and not guard["kept"]:
        from .reporting import guard_text
        print(f"dfsb: the RBF part is switched off: it predicted held-out training windows worse "
              f"than the physics part alone ({guard_text(guard)})", file=sys.stderr)
    if args.json:
        from .reporting import model_info
        print(json.dumps(model_info(model)))
    return 0


def cmd_evaluate(args) -> int:
    from .evaluation import DEFAULT_RETRAIN_ITER, evaluate_file

    online_only = [name for name, value in (("--budget", args.budget),
                                            ("--retrain-every", args.retrain_every),
                                            ("--retrain-iter", args.retrain_iter),
                                            ("--policy", args.policy != "window" or None))
                   if value is not None]
    if online_only and not args.online:
        raise DfsbError(f"{online_only[0]} needs --online")
    if args.retrain_iter is not None and args.retrain_every is None:
        raise DfsbError("--retrain-iter needs --retrain-every")
    from .model import DynamicsModel
    from .rollout import check_rollout

    model = DynamicsModel.load(args.model)
    if args.known and not args.kstep:
        raise DfsbError("--known needs --kstep (it names positions read from the file during "
                        "rollouts)")
    if args.kstep:   # before any computation: a bad rollout request must not cost the one-step
        check_rollout(model, args.known)
    spec = model.spec
    traj = _loader(args)(args.data, (*spec.positions, *spec.inputs, spec.target),
                         resample=_model_rate(model, args.resample))
    result = evaluate_file(model, traj, kstep=args.kstep, known=args.known,
                           starts=args.starts, seed=args.seed, online=args.online,
                           budget=args.budget, policy=args.policy,
                           retrain_every=args.retrain_every,
                           retrain_iter=args.retrain_iter or DEFAULT_RETRAIN_ITER)
    if args.plot:
        from .reporting import one_step, plot_evaluation
        plot_evaluation(one_step(model, traj), args.plot, result.get("kstep_rmse"),
                        title=f"{model.config.kind} on {Path(args.data).name}: ")
    if args.json:
        print(json.dumps(result))
    else:
        print(f"n = {result['n']}  nRMSE = {result['nrmse']:.4f}  RMSE = {result['rmse']:.4g}")
        ref = result["reference"]
        print(f"NLPD = {result['nlpd']:.4g}  2-sigma coverage = {result['coverage_2sigma']:.3f}  "
              f"reference ({ref['kind']}) nRMSE = "
              + ("n/a" if ref["nrmse"] is None else f"{ref['nrmse']:.4f}"))
        if "online_nrmse" in result:
            print(f"online ({result['online_policy']}, budget {result['online_budget']}, "
                  f"{result['online_retrains']} retrainings): nRMSE = "
                  f"{result['online_nrmse']:.4f}  RMSE = {result['online_rmse']:.4g}  "
                  f"update {result['online_update_us']:.0f} us/sample "
                  f"({result['online_step_us']:.0f} with retraining)")
        if "kstep_rmse" in result:
            ks = result["kstep_rmse"]
            for k in sorted({1, 10, 50, 100, len(ks)} & set(range(1, len(ks) + 1))):
                print(f"RMSE^{k} = {ks[k - 1]:.4g}")
    return 0


def cmd_predict(args) -> int:
    from .model import DynamicsModel
    from .reporting import one_step, write_predictions

    model = DynamicsModel.load(args.model)
    spec = model.spec
    traj = _loader(args)(args.data, (*spec.positions, *spec.inputs),
                         resample=_model_rate(model, args.resample))
    pred = one_step(model, traj)
    quantity = (f"{spec.target} at t_(k+1) from the window at t_k" if spec.task == "forward"
                else f"{spec.target} at t_k")
    write_predictions(pred, args.out, meta={"model": str(args.model), "data": str(args.data),
                                            "quantity": quantity, "std": "noise included, times the held-out "
                                            f"calibration scale {model.calibration.scale:.4g}"
                                            + (" (method latent: per window c(x) >= it)"
                                               if model.calibration.method == "latent" else "")})
    if not args.quiet:
        print(f"dfsb: wrote {len(pred.t)} predictions of {quantity} to {args.out}",
              file=sys.stderr)
    return 0


def cmd_info(args) -> int:
    from .model import DynamicsModel
    from .reporting import format_info, model_info

    info = model_info(DynamicsModel.load(args.model))
    print(json.dumps(info) if args.json else format_info(info))
    return 0


def cmd_simulate(args) -> int:
    from .plant import simulate_command

    simulate_command(args.excitation, args.duration, args.seed, args.out, plot=args.plot,
                     gif=args.gif, plant=args.plant)
    return 0


def cmd_swingup(args) -> int:
    from .tasks.furuta import swingup_command

    swingup_command(args.model, args.out, seed=args.seed, quiet=args.quiet)
    return 0


def cmd_learn(args) -> int:
    from dataclasses import replace

    from .learn import LearnSettings, learn_command

    s = LearnSettings()
    mpc = {k: v for k, v in (("balance", args.balance), ("risk", args.risk), ("switch", args.switch),
                             ("balance_model", args.balance_model), ("basin_model", args.basin_model),
                             ("terminal_lqr", args.terminal_lqr), ("window_lqr", args.window_lqr),
                             ("switch_jump", args.switch_jump), ("disturbance_gain", args.disturbance_gain),
                             ("rescue_iter", args.rescue_iter),
                             ("rescue_spread", args.rescue_spread), ("iterations", args.iterations),
                             ("anytime", args.anytime), ("anytime_max", args.anytime_max),
                             ("precision", args.precision), ("alternate", args.alternate),
                             ("grey_balance", args.grey_balance)) if v is not None}
    if args.budget_ms is not None:
        mpc["budget_ms"] = args.budget_ms or None
    top = {k: v for k, v in (("excitation", args.excitation), ("max_points", args.max_points),
                             ("kicks", args.kicks), ("plan_model", args.plan_model),
                             ("give_up", args.give_up),
                             ("excitation_s", args.excitation_s),
                             ("excitation_amplitude", args.excitation_amplitude)) if v is not None}
    s = replace(s, mpc=replace(s.mpc, **mpc), gif=not args.no_gif, **top)
    res = learn_command(args.kind, args.out, physics_path=args.physics, episodes=args.episodes,
                        seed=args.seed, quiet=args.quiet, settings=s)
    return 0 if res["limit_violations"] == 0 else 1


def cmd_reproduce(args) -> int:
    from .experiments import reproduce

    reproduce(Path(args.out), quick=args.quick, seed=args.seed, quiet=args.quiet)
    return 0


COMMANDS = {"fit": cmd_fit, "evaluate": cmd_evaluate, "predict": cmd_predict, "info": cmd_info,
            "simulate": cmd_simulate,
            "swingup": cmd_swingup, "learn": cmd_learn, "reproduce": cmd_reproduce}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    restore = bound_threads(args.threads)
    if not args.debug:   # warnings as one line each, like errors
        import warnings
        warnings.showwarning = lambda message, *_a, **_k: print(f"dfsb: warning: {message}",
                                                                file=sys.stderr)
    try:
        code = COMMANDS[args.command](args)
        sys.stdout.flush()   # a closed pipe shows here, not at interpreter exit
        return code
    except BrokenPipeError:
        # the reader (e.g. `head`) has gone: stop quietly; stdout to /dev/null so that the
        # interpreter's final flush does not report the same error again
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return 141
    except DfsbError as exc:
        if args.debug:
            raise
        print(f"dfsb: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dfsb: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug, not a user error: say so in one line
        if args.debug:
            raise
        print(f"dfsb: internal error: {type(exc).__name__}: {exc} (rerun with --debug for the "
              "traceback)", file=sys.stderr)
        return 1
    finally:
        restore()


def bound_threads(n: int):
    """Every thread pool at n threads: torch intra-op (and inter-op where still settable), the
    BLAS/OpenMP libraries loaded now (threadpoolctl; scipy's OpenBLAS is loaded first, as it
    would otherwise start later with one thread per core) and, through the environment, those
    loaded later or by child processes. Returns restore(): the previous limits and environment."""
    names = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
             "VECLIB_MAXIMUM_THREADS", "NUMBA_NUM_THREADS")
    saved = {var: os.environ.get(var) for var in names}
    for var in names:
        os.environ[var] = str(n)
    import numpy  # noqa: F401  (loads numpy's BLAS)
    import scipy.linalg  # noqa: F401  (loads scipy's OpenBLAS)
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(n)
    except RuntimeError:   # only settable before the first parallel work of the process
        pass
    limiter = threadpool_limits(limits=n)

    def restore():
        limiter.restore_original_limits()
        for var, value in saved.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value
    return restore


if __name__ == "__main__":
    sys.exit(main())
