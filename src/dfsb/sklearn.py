"""dfsb's models as a scikit-learn estimator: ``DFSBRegressor``.

X holds **history windows** (eq. 5), one row per step k, in dfsb's layout: one block per
position, newest first, ``[q_k, q_{k-1}, ..., q_{k-W}]`` (W + 1 columns each, in the order of
``positions``), then one block per input ``[u_k, ..., u_{k-input_lags}]``. The window length W
is read from the number of columns; ``lags`` = M <= W chooses how much of it the model uses
(the newest M + 1 samples of every position block), so one window array cut with the largest M
of a grid lets ``GridSearchCV`` choose M (and ``r``, ``kind``, ...). y is the target of each
window (forward task: Delta target_{k+1}). :func:`trajectory_windows` cuts trajectories into
exactly this (X, y).

The defaults read X as one position ``q`` with W = n_features - 1 and fit an NP model (eq. 6);
name the blocks (``positions``, ``inputs``, ``input_lags``) for anything else, and give the
sampling step ``dt`` of the windows when the kernel has physical units (structured R,
derivative baselines, physics kernels).

    est = DFSBRegressor(kind="sp", physics="furuta.toml", positions=("alpha", "theta"),
                        inputs=("u",), target="theta", periodic=("theta",), dt=1 / 140)
    est.fit(X, y); mean, std = est.predict(X_test, return_std=True)

``predict(return_std=True)`` gives the predictive std of a new measurement of y: the GP's
latent variance plus the learned noise variance (the band that ``dfsb evaluate``'s NLPD and
2-sigma coverage score).
"""

from __future__ import annotations

import numbers
from typing import Sequence

import numpy as np

try:
    from sklearn.base import BaseEstimator, RegressorMixin
    from sklearn.utils.validation import check_is_fitted, validate_data
except ImportError as exc:  # pragma: no cover - depends on the installation
    raise ImportError("dfsb.sklearn needs scikit-learn >= 1.6 (pip install 'dfsb[sklearn]')") from exc

from .data import DEFAULT_MAX_POINTS, Trajectory, WindowSpec, _even_indices, make_windows
from .errors import DfsbError
from .physics import DEFAULT_DER_POLE, MODEL_KINDS, PhysicalModel

__all__ = ["DFSBRegressor", "trajectory_windows"]


def trajectory_windows(trajs: Trajectory | Sequence[Trajectory], *, target: str,
                       positions: Sequence[str], inputs: Sequence[str] = (), lags: int = 10,
                       input_lags: int = 0, task: str = "forward"):
    """(X, y) of every history window of the trajectories (eq. 5), in the layout that
    ``DFSBRegressor(positions=..., inputs=..., input_lags=...)`` reads; windows in time order."""
    spec = WindowSpec(task=task, target=target, positions=tuple(positions), inputs=tuple(inputs),
                      lags=lags, input_lags=input_lags)
    w = make_windows(trajs, spec, max_points=None)
    return w.X, w.y


def _names(value, what: str) -> tuple[str, ...]:
    if isinstance(value, str):
        return (value,)
    try:
        names = tuple(value)
    except TypeError:
        raise ValueError(f"{what} must be a column name or a sequence of names, got {value!r}") from None
    if not all(isinstance(n, str) and n for n in names):
        raise ValueError(f"{what} must be non-empty column names, got {value!r}")
    return names


class DFSBRegressor(RegressorMixin, BaseEstimator):
    """A dfsb GP model (der, np, pi, sp, pi-der, sp-der) of y on history windows X.

    Parameters (nothing is learned in ``__init__``; everything is checked in ``fit``):

    kind        model kind (``dfsb fit --model``): np (eq. 6), pi (eq. 8), sp (eq. 9), der, ...
    lags        M, the history the model reads (None: all W of the windows)
    r           feature matrix R of the NP part (Appendix 4): structured, lowrank, diagonal, identity
    rank        rows of the low-rank R
    physics     the physical model (pi, sp, pi-der, sp-der): a TOML file path, TOML text (a string
                with a newline), or a ``PhysicalModel``
    positions   names of the position blocks of X, in order (physics factors read them by name)
    inputs      names of the input blocks, after the positions
    input_lags  length of each input block minus one
    target      the modelled quantity (forward: one of the positions; default the physics file's
                target, else the first position)
    task        forward (y = Delta target_{k+1}) or inverse (y = an input such as a force)
    periodic    angle positions whose windows are shifted by 2 pi k into [-pi, pi)
    dt          sampling step of the windows (s)
    der_pole    pole of the filtered differences of the derivative baselines
    max_iter    L-BFGS iterations of the marginal-likelihood fit; ``restarts`` extra random starts
    max_points  cap on training windows, evenly spaced (None: all); exact GP cost is O(n^3)
    sparse      inducing points of the RBF part (0: the exact GP; ``dfsb fit --sparse M``)
    prior_mean  forward task: "constant" or "reference" (the constant-velocity guess
                target_k - target_{k-1}; ``dfsb fit --prior-mean``); None: the kind's default
    seed        seed of every random generator of the fit
    """

    def __init__(self, kind: str = "np", lags: int | None = None, r: str = "structured",
                 rank: int = 3, physics=None, positions=("q",), inputs=(), input_lags: int = 0,
                 target: str | None = None, task: str = "forward", periodic=(), dt: float = 1.0,
                 der_pole: float = DEFAULT_DER_POLE, max_iter: int = 200, restarts: int = 0,
                 max_points: int | None = DEFAULT_MAX_POINTS, sparse: int = 0, seed: int = 0,
                 prior_mean: str | None = None):
        self.kind = kind
        self.lags = lags
        self.r = r
        self.rank = rank
        self.physics = physics
        self.positions = positions
        self.inputs = inputs
        self.input_lags = input_lags
        self.target = target
        self.task = task
        self.periodic = periodic
        self.dt = dt
        self.der_pole = der_pole
        self.max_iter = max_iter
        self.restarts = restarts
        self.max_points = max_points
        self.sparse = sparse
        self.seed = seed
        self.prior_mean = prior_mean

    # ------------------------------------------------------------------ parameters -> model
    def _physical_model(self) -> PhysicalModel | None:
        p = self.physics
        if p is None or isinstance(p, PhysicalModel):
            return p
        if isinstance(p, str) and "\n" in p:
            return PhysicalModel.from_toml(p, "physics text")
        if isinstance(p, (str, bytes)) or hasattr(p, "__fspath__"):
            return PhysicalModel.load(p)
        raise ValueError(f"physics must be a TOML file path, TOML text or a PhysicalModel, got {type(p).__name__}")

    def _build(self, n_features: int):
        """The DynamicsModel of these parameters for windows of ``n_features`` columns, and the
        window columns it reads."""
        from .model import DynamicsModel

        if self.kind not in MODEL_KINDS:
            raise ValueError(f"kind must be one of {', '.join(MODEL_KINDS)}, got {self.kind!r}")
        positions, inputs = _names(self.positions, "positions"), _names(self.inputs, "inputs")
        if not positions:
            raise ValueError("positions must name at least one position block")
        for what, v, low in (("input_lags", self.input_lags, 0), ("max_iter", self.max_iter, 1),
                             ("restarts", self.restarts, 0), ("rank", self.rank, 1),
                             ("sparse", self.sparse, 0)):
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < low:
                raise ValueError(f"{what} must be an integer >= {low}, got {v!r}")
        if self.max_points is not None and (isinstance(self.max_points, bool) or
                                            not isinstance(self.max_points, numbers.Integral) or
                                            self.max_points < 1):
            raise ValueError(f"max_points must be an integer >= 1 or None, got {self.max_points!r}")
        if not (isinstance(self.dt, numbers.Real) and np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a positive number of seconds, got {self.dt!r}")
        in_cols = len(inputs) * (self.input_lags + 1)
        per = (n_features - in_cols) / len(positions)
        if per != int(per) or per < 2:
            raise ValueError(
                f"X has {n_features} feature(s), which is not {len(positions)} position block(s) of "
                f"W + 1 >= 2 columns plus {in_cols} input column(s) (positions={positions}, "
                f"inputs={inputs}, input_lags={self.input_lags})")
        window_lags = int(per) - 1
        lags = window_lags if self.lags is None else self.lags
        if isinstance(lags, bool) or not isinstance(lags, numbers.Integral) or not 1 <= lags <= window_lags:
            raise ValueError(f"lags must be an integer in [1, {window_lags}] (the windows of X hold "
                             f"{window_lags} lags), got {self.lags!r}")
        try:
            physics = self._physical_model()
            target = self.target or (physics.target if physics is not None else
                                     positions[0] if self.task == "forward" else "y")
            if physics is not None and physics.target != target:
                raise ValueError(f"the physical model's target {physics.target!r} differs from "
                                 f"target={target!r}")
            spec = WindowSpec(task=self.task, target=target, positions=positions, inputs=inputs,
                              lags=int(lags), input_lags=int(self.input_lags))
            if self.prior_mean == "heldout":   # the choice needs the recordings' fold designs
                raise ValueError('prior_mean="heldout" chooses on held-out recordings: use dfsb '
                                 'fit (DynamicsModel.fit); here "constant" or "reference"')
            model = DynamicsModel.create(self.kind, spec, float(self.dt), physics=physics,
                                         r_kind=self.r, rank=int(self.rank),
                                         der_pole=float(self.der_pole),
                                         periodic=_names(self.periodic, "periodic"),
                                         sparse=int(self.sparse), prior_mean=self.prior_mean)
        except DfsbError as exc:
            raise ValueError(str(exc)) from None
        used = model.spec.lags  # the derivative baselines may need more than `lags`
        if used > window_lags:
            raise ValueError(f"kind {self.kind!r} needs windows of {used} lags; X holds {window_lags}")
        cols = [np.arange(i * (window_lags + 1), i * (window_lags + 1) + used + 1)
                for i in range(len(positions))]
        cols.append(np.arange(len(positions) * (window_lags + 1), n_features))
        return model, np.concatenate(cols), window_lags

    # ------------------------------------------------------------------ estimator API
    def fit(self, X, y):
        """Maximise the marginal likelihood on windows X (n, D) and targets y (n,); returns self."""
        X, y = validate_data(self, X, y, dtype=np.float64, y_numeric=True)
        model, cols, window_lags = self._build(X.shape[1])
        if self.max_points is not None and X.shape[0] > self.max_points:
            keep = _even_indices(X.shape[0], int(self.max_points))
            X, y = X[keep], y[keep]
        report = model.fit_windows(np.array(X[:, cols]), np.array(y), max_iter=int(self.max_iter),
                                   restarts=int(self.restarts), seed=int(self.seed), _caller_depth=2)
        self.model_ = model
        self.columns_ = cols
        self.window_lags_ = window_lags
        self.n_iter_ = report.evaluations
        self.nll_ = report.nll
        return self

    def predict(self, X, return_std: bool = False):
        """Posterior mean of y at windows X; with ``return_std`` also the predictive std of a
        measurement (latent variance + noise variance, square-rooted)."""
        check_is_fitted(self)
        X = validate_data(self, X, dtype=np.float64, reset=False)
        model = self.model_
        mean, var = model.predict(np.ascontiguousarray(X[:, self.columns_]), with_var=return_std)
        mean = mean.numpy().astype(np.float64, copy=False)
        if not return_std:
            return mean
        noise = model.gp.noise_var * float(model.gp.y_scale) ** 2
        return mean, np.sqrt(var.numpy() + noise)
