"""Sparse GP speed and accuracy against GPyTorch's SGPR (issue 14).

Data: the synthetic Furuta-like windows of bench/gp_speed.py (random-walk alpha/theta histories,
M = 10, 22 inputs), n training windows and 2000 test windows. Two models, m inducing windows
chosen by k-means++ seeding (dfsb.sparse.select_inducing), the same for both engines:

  RBF    an ARD RBF on all 22 inputs: dfsb.sparse.SparseGP (Titsias bound, analytic gradient)
         and GPyTorch SGPR (gpytorch.kernels.InducingPointKernel over ScaleKernel(RBFKernel)),
         the same hyperparameters and inducing points. Timed: one bound + gradient each (median
         of --reps interleaved calls; dfsb also with dF/dZ, as when Z is trained); checked: the
         two bounds agree. Then each is trained from the same start (dfsb, `--dfsb-train`:
         scipy L-BFGS-B with the inducing windows fixed, "fixed", or trained with the
         hyperparameters, "inducing", or the library's own SparseGP.fit with its defaults,
         "fit"; GPyTorch: torch's L-BFGS with strong-Wolfe line search and the same iteration
         cap, inducing points trained as GPyTorch does by default; `--gpytorch-optimizer adam`
         for its tutorial's Adam) and scored by the test RMSE of the posterior mean (the test
         windows continue the random walk: they leave the training region). GPyTorch's default
         predictive adds diag(K_ff - Q_ff) to the training covariance
         (gpytorch.settings.sgpr_diagonal_correction); "gpytorch_test_rmse_titsias" is its
         Titsias mean, the correction off. `--attribute`: each engine's hyperparameters at each
         engine's inducing windows, and dfsb trained from GPyTorch's (`_attribute`).
  SP     the Furuta SP (PI of src/dfsb/furuta.toml exact in weight space, 869 features, + RBF on
         structured-R features): one bound + gradient of dfsb's sparse engine only (GPyTorch
         has no weight-space PI part), and its dense-algebra bound.

bound_s: the dense algebra any implementation of the bound and its gradient must do: K_uf (one
exp of m x n), K_uf K_uf^T, the m x n product (dF/dK_uf = 2 G K_uf) of the gradient, and one
Cholesky of the (m + p) x (m + p) matrix B (for the SP also K_uf phi0 and its gradient product
G_xi phi0^T). gram_extra_over_dfsb: what the Gram route of T (V = L_uu^-1 K_uf, T = V V^T, PSD by
construction, in place of Psi = K_uf K_uf^T) would add to one evaluation (the library takes it
only where the Psi route fails: gram_fallbacks_fit counts those evaluations). One thread. The last stdout line
is one JSON object: {"n", "m", "dfsb_s", "gpytorch_sgpr_s", "dfsb_test_rmse",
"gpytorch_test_rmse", "dfsb_nll", "gpytorch_nll" (the trained bounds -F/n), ...}.

    .venv/bin/python bench/sparse_speed.py --n 20000 [--m 256] [--dfsb-train fit] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from importlib import resources
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from gp_speed import DT, LAYOUT, M, history_data  # noqa: E402

from dfsb.kernels import RBF, Block  # noqa: E402
from dfsb.physics import PhysicalModel, build_kernel  # noqa: E402
from dfsb import sparse  # noqa: E402
from dfsb.sparse import SparseGP, _rbf_cross, _WithInducing, select_inducing  # noqa: E402


def timed(fn, reps):
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def bound_ops(gp: SparseGP):
    """The dense algebra of one bound + gradient (module doc)."""
    r = gp.rbf
    with torch.no_grad():
        a = r.inputs(gp.Z) / r.log_lengthscale.exp()
        b = r.inputs(gp.X) / r.log_lengthscale.exp()
        st = gp.fixed_stats()
        Phi = st["Phi"]
        G = torch.randn(a.shape[0], a.shape[0], dtype=torch.float64)
        Gx = torch.randn(a.shape[0], Phi.shape[1], dtype=torch.float64)
        q = a.shape[0] + Phi.shape[1]
        R = torch.randn(q, q, dtype=torch.float64)
        B = R @ R.T + q * torch.eye(q, dtype=torch.float64)

    def run():
        with torch.no_grad():
            K = torch.cat([_rbf_cross(a, b[j:j + 8192], 0.0) for j in range(0, b.shape[0], 8192)], 1)
            K @ K.T
            G @ K
            if Phi.shape[1]:
                K @ Phi
                Gx @ Phi.T
            torch.linalg.cholesky(B)
    return run


def gram_ops(gp: SparseGP):
    """The Gram route of T = L_uu^-1 Psi L_uu^-T (PSD by construction): V = L_uu^-1 K_uf (a
    triangular solve, m x n) and V V^T, and the Psi = K_uf K_uf^T it would replace."""
    with torch.no_grad():
        Kuf = gp.rbf(gp.Z, gp.X)
        _, L = gp._kuu(gp.Z)

    def gram():
        with torch.no_grad():
            V = torch.linalg.solve_triangular(L, Kuf, upper=False)
            V @ V.T

    def psi():
        with torch.no_grad():
            Kuf @ Kuf.T
    return gram, psi


def gpytorch_sgpr(X, y, Z, gp: SparseGP):
    import gpytorch

    class SGPR(gpytorch.models.ExactGP):
        def __init__(self, x, t, likelihood):
            super().__init__(x, t, likelihood)
            self.mean = gpytorch.means.ZeroMean()
            base = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=X.shape[1]))
            base.outputscale = (2 * gp.rbf.log_outputscale).detach().exp()
            base.base_kernel.lengthscale = gp.rbf.log_lengthscale.detach().exp()[None, :]
            self.covar = gpytorch.kernels.InducingPointKernel(base, inducing_points=Z.clone(),
                                                              likelihood=likelihood)

        def forward(self, x):
            return gpytorch.distributions.MultivariateNormal(self.mean(x), self.covar(x))

    likelihood = gpytorch.likelihoods.GaussianLikelihood()
    likelihood.noise = gp.log_noise.detach().exp()
    model = SGPR(X, y, likelihood).double()
    likelihood.double()
    return model, likelihood, gpytorch


def bound_calls(gp: SparseGP, model, lik, X):
    """(GPyTorch's mll, ours(), theirs()): one bound + gradient of each engine at the current
    point, each returning its -F/n (dfsb's SparseGP on its data; GPyTorch's model on inputs X)."""
    import gpytorch
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, model)

    def ours():
        gp.zero_grad(set_to_none=True)
        return float(gp.nll_and_grad())

    def theirs():
        model.zero_grad(set_to_none=True)
        model.train(), lik.train()
        loss = -mll(model(X), gp.y)
        loss.backward()
        return float(loss)
    return mll, ours, theirs


def train_gpytorch(model, mll, X, y, optimizer="lbfgs", max_iter=100, adam_steps=100) -> int:
    """GPyTorch's training of `model` on (X, y) by maximising `mll`: torch L-BFGS with strong
    Wolfe line search, `max_iter` iterations (the optimiser dfsb uses, as many iterations), or
    Adam (lr 0.1, `adam_steps`, GPyTorch's tutorial). Returns the bound evaluations made."""
    calls = [0]

    def loss_and_grad():
        calls[0] += 1
        opt.zero_grad()
        loss = -mll(model(X), y)
        loss.backward()
        return loss
    if optimizer == "adam":
        opt = torch.optim.Adam(model.parameters(), lr=0.1)
        for _ in range(adam_steps):
            loss_and_grad()
            opt.step()
    else:
        opt = torch.optim.LBFGS(model.parameters(), max_iter=max_iter,
                                line_search_fn="strong_wolfe")
        opt.step(loss_and_grad)
    return calls[0]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--m", type=int, default=256)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--max-iter", type=int, default=100, help="dfsb L-BFGS iterations")
    ap.add_argument("--gpytorch-optimizer", choices=("lbfgs", "adam"), default="lbfgs",
                    help="GPyTorch training: torch L-BFGS (strong Wolfe, --max-iter) or Adam")
    ap.add_argument("--adam-steps", type=int, default=100, help="GPyTorch Adam steps (lr 0.1)")
    ap.add_argument("--dfsb-train", choices=("fixed", "inducing", "fit", "fit-inducing",
                                             "fit-first"),
                    default="fixed",
                    help="dfsb training: L-BFGS-B with the inducing windows fixed (fixed), or "
                         "trained with the hyperparameters as GPyTorch's are (inducing), or "
                         "SparseGP.fit, the library's own path from the same start (fit; "
                         "fit-inducing: with optimise_inducing; fit-first: with inducing_first)")
    ap.add_argument("--outputscale-cap", default="default", metavar="C",
                    help="dfsb's cap on s_f^2 / var(y) (SparseGP.max_outputscale): a number, "
                         "none, or default (sparse.OUTPUTSCALE_CAP)")
    ap.add_argument("--skip-gpytorch-train", action="store_true",
                    help="time GPyTorch's bound but do not train it (its test RMSE is null)")
    ap.add_argument("--attribute", action="store_true",
                    help="after both fits: test RMSE and bound of each engine's hyperparameters at "
                         "each engine's inducing windows, and dfsb's fixed-Z training from "
                         "GPyTorch's hyperparameters (the JSON's \"attribution\"; docs/decisions.md, "
                         "session 10, sgprseed)")
    ap.add_argument("--start-probe", type=int, default=None, metavar="N",
                    help="sparse.START_PROBE: L-BFGS iterations from each start before ranking")
    ap.add_argument("--inducing-rule", choices=sparse.INDUCING_RULES, default=None,
                    help="sparse.INDUCING_RULE: how SparseGP.fit re-chooses the inducing windows")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    if args.start_probe is not None:
        sparse.START_PROBE = args.start_probe
    if args.inducing_rule is not None:
        sparse.INDUCING_RULE = args.inducing_rule
    X, y, Xt = history_data(args.n, seed=args.seed, test=2000)
    _, yt_all, _ = history_data(args.n + 2000, seed=args.seed, test=0)
    yt = yt_all[args.n:]
    X, y, Xt = torch.tensor(X), torch.tensor(y), torch.tensor(Xt)
    load = os.getloadavg()[0]

    # ---- RBF: dfsb sparse vs GPyTorch SGPR at the same hyperparameters and inducing points
    k = RBF(Block("x", {"x": slice(0, X.shape[1])}))
    gp = SparseGP(k, m=args.m, center=True)
    if args.outputscale_cap != "default":
        gp.max_outputscale = None if args.outputscale_cap == "none" else float(args.outputscale_cap)
    gp.set_data(X, y)
    k.init_from_data(gp.X)
    gp.choose_inducing(args.seed)
    with torch.no_grad():
        gp.log_noise.fill_(math.log(0.01))
    model, lik, gpytorch = gpytorch_sgpr(gp.X, gp.y, gp.Z, gp)
    mll, ours, theirs = bound_calls(gp, model, lik, gp.X)

    def ours_z():                      # with dF/dZ too (the inducing windows trained)
        joint = _WithInducing(gp)
        try:
            joint.zero_grad()
            return float(gp.nll_and_grad())
        finally:
            joint.release()

    ours(), theirs(), ours_z()                             # warm-up
    t_ours, t_theirs, t_bound, t_ours_z, t_gram, t_psi = [], [], [], [], [], []
    ops, (gram, psi) = bound_ops(gp), gram_ops(gp)
    for _ in range(args.reps):                             # interleaved: the same load for all
        t_ours += timed(ours, 1)
        t_theirs += timed(theirs, 1)
        t_bound += timed(ops, 1)
        t_ours_z += timed(ours_z, 1)
        t_gram += timed(gram, 1)
        t_psi += timed(psi, 1)
    f_ours, f_theirs = ours(), theirs()

    # ---- train each its usual way, score on the test windows
    Z0 = gp.Z.clone()                                      # GPyTorch's start (dfsb may move Z)
    timing_fallbacks = dict(sparse.GRAM_FALLBACKS)         # the Gram route while timing (start point)
    t0 = time.perf_counter()
    if args.dfsb_train.startswith("fit"):
        rep = gp.fit(X, y, max_iter=args.max_iter, seed=args.seed,
                     optimise_inducing=args.dfsb_train == "fit-inducing",
                     inducing_first=args.dfsb_train == "fit-first")
    else:
        rep = gp._minimise(args.max_iter, 0, args.seed, None, with_z=args.dfsb_train == "inducing")
    dfsb_fit_s = time.perf_counter() - t0
    dfsb_hyper = _hyper(gp.rbf, gp.log_noise)
    mean, _ = gp.predict(Xt, with_var=False)
    dfsb_rmse = float(np.sqrt(np.mean((mean.numpy() - yt) ** 2)))
    ours_state = (gp._vector(), gp.Z.clone())
    fit_fallbacks = {k: v - timing_fallbacks[k] for k, v in sparse.GRAM_FALLBACKS.items()}
    k.init_from_data(gp.X)                                 # GPyTorch from the same start
    model, lik, gpytorch = gpytorch_sgpr(gp.X, gp.y, Z0, _start(gp))
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, model)
    t0 = time.perf_counter()
    model.train(), lik.train()
    if not args.skip_gpytorch_train:
        train_gpytorch(model, mll, gp.X, gp.y, args.gpytorch_optimizer, args.max_iter,
                       args.adam_steps)
    gpy_fit_s = time.perf_counter() - t0
    with torch.no_grad():
        gpy_nll = float(-mll(model(gp.X), gp.y))
    base = model.covar.base_kernel
    gpy_hyper = {"log_outputscale": 0.5 * math.log(float(base.outputscale)),
                 "log_noise": math.log(float(lik.noise)),
                 "log_lengthscale": [round(math.log(float(v)), 2)
                                     for v in base.base_kernel.lengthscale.reshape(-1)]}
    model.eval(), lik.eval()
    with torch.no_grad():
        pm = model(Xt).mean.numpy() * float(gp.y_scale) + float(gp.y_mean)
    gpy_rmse = None if args.skip_gpytorch_train else float(np.sqrt(np.mean((pm - yt) ** 2)))
    with torch.no_grad(), gpytorch.settings.sgpr_diagonal_correction(False):
        model.train(), lik.train()             # drops the cached predictive
        model.eval(), lik.eval()
        pm0 = model(Xt).mean.numpy() * float(gp.y_scale) + float(gp.y_mean)
    gpy_rmse_titsias = None if args.skip_gpytorch_train else float(np.sqrt(np.mean((pm0 - yt) ** 2)))
    attribution = (_attribute(gp, model, lik, ours_state, Z0, Xt, yt, pm, pm0, args)
                   if args.attribute else None)

    # ---- SP: the sparse engine with the Furuta PI part exact in weight space
    physics = PhysicalModel.from_toml(resources.files("dfsb").joinpath("furuta.toml").read_text())
    ksp = build_kernel("sp", LAYOUT, ["alpha", "theta"], [], DT, physics=physics, lags=M)
    sp = SparseGP(ksp, m=args.m, center=False)
    sp.set_data(X, y)
    ksp.init_from_data(sp.X)
    sp.choose_inducing(args.seed)
    t0 = time.perf_counter()
    sp.fixed_stats()
    sp_setup_s = time.perf_counter() - t0

    def ours_sp():
        sp.zero_grad(set_to_none=True)
        return float(sp.nll_and_grad())
    ours_sp()
    ops_sp = bound_ops(sp)
    t_sp, t_sp_bound = [], []
    for _ in range(args.reps):
        t_sp += timed(ours_sp, 1)
        t_sp_bound += timed(ops_sp, 1)

    med = statistics.median
    row = {"n": args.n, "m": args.m, "dfsb_s": med(t_ours), "gpytorch_sgpr_s": med(t_theirs),
           "dfsb_test_rmse": dfsb_rmse, "gpytorch_test_rmse": gpy_rmse,
           "gpytorch_test_rmse_titsias": gpy_rmse_titsias,
           "gpytorch_over_dfsb": med(t_theirs) / med(t_ours), "bound_s": med(t_bound),
           "dfsb_z_s": med(t_ours_z), "gpytorch_over_dfsb_z": med(t_theirs) / med(t_ours_z),
           "gram_s": med(t_gram), "psi_s": med(t_psi),
           "gram_extra_over_dfsb": (med(t_gram) - med(t_psi)) / med(t_ours),
           "dfsb_over_bound": med(t_ours) / med(t_bound), "bound_agree": abs(f_ours - f_theirs),
           "dfsb_fit_s": dfsb_fit_s, "dfsb_fit_evaluations": rep.evaluations,
           "dfsb_train": args.dfsb_train, "inducing_rule": sparse.INDUCING_RULE,
           "greedy_picks": getattr(gp, "greedy_picks", None), "dfsb_nll": rep.nll, "dfsb_hyper": dfsb_hyper,
           "gpytorch_nll": gpy_nll, "gpytorch_hyper": gpy_hyper,
           "gpytorch_fit_s": gpy_fit_s, "gpytorch_optimizer": args.gpytorch_optimizer,
           "sp_features": sp.primal.p, "dfsb_sp_s": med(t_sp), "sp_bound_s": med(t_sp_bound),
           "sp_over_bound": med(t_sp) / med(t_sp_bound), "sp_setup_s": sp_setup_s,
           "gram_fallbacks_timing": timing_fallbacks, "gram_fallbacks_fit": fit_fallbacks,
           "attribution": attribution, "threads": 1, "load": load, "torch": torch.__version__, "gpytorch": gpytorch.__version__}
    print(f"n={args.n} m={args.m}: one bound+grad dfsb {row['dfsb_s']:.3f} s, GPyTorch SGPR "
          f"{row['gpytorch_sgpr_s']:.3f} s ({row['gpytorch_over_dfsb']:.1f}x; with dF/dZ "
          f"{row['dfsb_z_s']:.3f} s, {row['gpytorch_over_dfsb_z']:.1f}x), bound "
          f"{row['bound_s']:.3f} s (dfsb/bound {row['dfsb_over_bound']:.2f}); bounds differ by "
          f"{row['bound_agree']:.1e}; test RMSE dfsb {dfsb_rmse:.5f} ({dfsb_fit_s:.1f} s fit, "
          f"NLL/n {rep.nll:.4f}), GPyTorch {gpy_rmse or math.nan:.5f} ({gpy_fit_s:.1f} s fit, "
          f"NLL/n {gpy_nll:.4f}); SP ({sp.primal.p} PI features) "
          f"{row['dfsb_sp_s']:.3f} s, its bound {row['sp_bound_s']:.3f} s; load {load:.1f}")
    if args.json:
        print(json.dumps(row))


def _hyper(rbf, log_noise):
    """The trained RBF's log output scale, log lengthscales and the log noise variance."""
    return {"log_outputscale": float(rbf.log_outputscale), "log_noise": float(log_noise),
            "log_lengthscale": [round(float(v), 2) for v in rbf.log_lengthscale]}


def _attribute(gp, model, lik, ours_state, Z0, Xt, yt, gpy_mean, gpy_titsias_mean, args):
    """Is dfsb's test-error gap the inducing windows or the hyperparameters? Each engine's
    trained hyperparameters (dfsb's fixed-Z fit, GPyTorch's) with each set of windows (dfsb's
    final k-means++ ones, GPyTorch's trained ones, the common start Z0, k-means++ re-chosen at
    GPyTorch's hyperparameters), the posterior re-solved (Titsias' mean, eq. 6 of Titsias
    2009) and the bound -F/n there; GPyTorch's own pair in SparseGP must predict as GPyTorch
    does (max |difference| of the test means; GPyTorch's default predictive adds
    diag(K_ff - Q_ff) to the training covariance, gpytorch.settings.sgpr_diagonal_correction, so
    its Titsias mean, the correction off, is compared too). Then dfsb trained from GPyTorch's
    hyperparameters: L-BFGS-B at its windows fixed ("fixed_at_gpy_z") and the library's fit
    with init=False ("fit_from_gpy": k-means++ there, L-BFGS, the re-selection)."""
    base = model.covar.base_kernel
    with torch.no_grad():
        gp.rbf.log_outputscale.fill_(0.5 * math.log(float(base.outputscale)))
        gp.rbf.log_lengthscale.copy_(base.base_kernel.lengthscale.detach().reshape(-1).log())
        gp.log_noise.fill_(math.log(float(lik.noise)))
    gpy_state = (gp._vector(), model.covar.inducing_points.detach().clone())
    gp.choose_inducing(args.seed)
    z_sets = {"dfsb": ours_state[1], "gpy": gpy_state[1], "start": Z0, "kmeans_at_gpy": gp.Z}
    out = {}

    def score(tag, rep=None):
        gp._cache = None
        gp.zero_grad(set_to_none=True)
        try:
            bound = float(gp.nll_and_grad())
            mean, _ = gp.predict(Xt, with_var=False)
        except (RuntimeError, np.linalg.LinAlgError) as e:
            out[tag] = {"error": str(e)[:80]}
            return None
        mean = mean.numpy()
        out[tag] = {"test_rmse": float(np.sqrt(np.mean((mean - yt) ** 2))), "nll": bound}
        if rep is not None:
            out[tag].update(evaluations=rep.evaluations, hyper=_hyper(gp.rbf, gp.log_noise))
        return mean

    for h, (v, _) in (("dfsb", ours_state), ("gpy", gpy_state)):
        for zn, Z in z_sets.items():
            gp._assign(v)
            gp.set_inducing(Z)
            mean = score(f"hyper_{h}_z_{zn}")
            if h == "gpy" and zn == "gpy" and mean is not None:
                out["gpy_in_dfsb_max_mean_diff"] = float(np.abs(mean - gpy_mean).max())
                out["gpy_in_dfsb_max_diff_to_titsias"] = float(np.abs(mean - gpy_titsias_mean).max())
                jitter = sparse.JITTER          # GPyTorch's K_uu jitter: 1e-8 absolute (float64)
                sparse.JITTER = 1e-8 / float(base.outputscale)
                try:
                    mean = score("hyper_gpy_z_gpy_jitter_1e-8")
                finally:
                    sparse.JITTER = jitter
                if mean is not None:
                    out["gpy_in_dfsb_jitter_1e-8_max_mean_diff"] = float(np.abs(mean - gpy_mean).max())
    draws = []                       # dfsb's hyperparameters, k-means++ windows of other seeds
    gp._assign(ours_state[0])
    for d in range(1, 11):
        gp.set_inducing(gp.X[select_inducing(gp.rbf, gp.X, args.m, args.seed + d)])
        if score("draw") is not None:
            draws.append([out["draw"]["test_rmse"], out["draw"]["nll"]])
    del out["draw"]
    out["dfsb_hyper_kmeans_draws"] = draws   # [test RMSE, -F/n] for seeds seed+1 .. seed+10
    gp._assign(gpy_state[0])
    gp.set_inducing(gpy_state[1])
    rep = gp._minimise(args.max_iter, 0, args.seed, None)
    score("fixed_at_gpy_z", rep)
    gp._assign(gpy_state[0])
    rep = gp.fit(gp.X, gp.y * gp.y_scale + gp.y_mean, max_iter=args.max_iter, seed=args.seed,
                 init=False)
    score("fit_from_gpy", rep)
    for tag, r in out.items():
        if isinstance(r, dict):
            r = " ".join(f"{k} {v:.4f}" for k, v in r.items() if isinstance(v, float))
        print(f"  {tag:28s} {r}")
    return out


def _start(gp):
    """gp's RBF at the data-based start again (GPyTorch trains from the same start as dfsb)."""
    with torch.no_grad():
        gp.log_noise.fill_(math.log(0.01))
    return gp


if __name__ == "__main__":
    main()
