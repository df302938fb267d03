"""Speed of the box-constrained iLQG (``dfsb.control.ilqg``) at horizon 150.

Test problem: a 33-dimensional shift-register ("history") state, 3 channels x 11 lags,
newest first, one control.  The newest entry of each channel is a lightly damped AR(2)
prediction plus an RBF-kernel weighted sum over 2000 centres, ``sum_i w_i exp(-|z - c_i|^2
/ 2 l^2)`` with z = (x, u), i.e. the cost of a GP mean over 2000 training points; the
older entries shift down.  The cost tracks 1.0 on channel 0 under |u| <= 1.

Configurations:
  autodiff   Jacobians and cost derivatives by torch.func (jac_chunk=1: one direction
             at a time is faster than vmapping all 33 through the 2000-wide kernel);
  sparse     autodiff with ``jac_sparsity``: the shifted rows share one reverse pass;
  analytic   user Jacobian (``dynamics_jac``) exploiting the shift structure, QuadraticCost;
  mpc        analytic + 4 step sizes; one iteration per replan warm-started from the
             shifted previous plan (the cost of one 140 Hz MPC replan);
  mpc_prerolled  the same, passing the shifted predicted trajectory as x0 (H+1, n),
             which skips the initial rollout.

Prints milliseconds per iteration (split into dynamics, Jacobians, backward pass, line
search) and per full solve; ``--json`` adds one JSON object as the last line.

    .venv/bin/python bench/ilqg_speed.py [--json] [--horizon 150] [--centres 2000]

``--model PATH`` benchmarks the swing-up of ``dfsb.tasks.furuta`` instead, on a trained model
(e.g. ``OUT/models/sp.pt`` of ``dfsb reproduce``, which stores the alpha ARX): the history
state of the SP model + ARX, the swing-up costs, at ``--horizon`` (150 by default):
one dynamics call (numpy compiled GP mean vs the model's torch ``mean_function``), the
Jacobians along the trajectory (exact: constant shift matrix + one reverse pass of the GP
mean; central finite differences, as the paper linearised; ``torch.func`` with
``jac_sparsity``), ms per iLQG iteration split into model evaluation (line-search rollouts),
Jacobians, backward pass and the rest, ms per full solve, and one warm-started MPC replan.

    .venv/bin/python bench/ilqg_speed.py --model OUT/models/sp.pt [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

from dfsb.control import QuadraticCost, QuadraticTerminalCost, ilqg
from dfsb.control.ilqg import _backward_pass

CH, LAGS = 3, 11
N = CH * LAGS  # 33
M = 1


class HistoryRBF:
    """x+ = shift(x); newest entries = AR(2) + b u + 0.02 * sum_i w_i exp(-|z - c_i|^2 / 2 l^2)."""

    def __init__(self, centres=2000, lengthscale=2.0, seed=0):
        rng = np.random.default_rng(seed)
        C = rng.uniform(-1.5, 1.5, (centres, N + M))
        W = rng.standard_normal((centres, CH))
        self.ls2 = lengthscale**2
        self.new = [c * LAGS for c in range(CH)]  # indices of the newest entries
        lin = np.zeros((N, N + M))  # the linear part: shift, AR(2), input gain
        for c, i in enumerate(self.new):
            lin[i + 1:i + LAGS, i:i + LAGS - 1] = np.eye(LAGS - 1)
            lin[i, i], lin[i, i + 1], lin[i, N] = 1.95, -0.955, (0.02, 0.01, -0.01)[c]
        scatter = np.zeros((CH, N))
        scatter[range(CH), self.new] = 0.02
        self.lin, self.C, self.W = lin, C, W
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a))  # noqa: E731
        self.linT, self.Cm2T, self.C2 = t(lin.T), t(-2.0 * C.T), t((C**2).sum(1))
        self.Wt, self.scatter = t(W), t(scatter)
        self.WC = t((W[:, :, None] * C[:, None, :]).reshape(centres, CH * (N + M)))

    def kernel(self, z):
        d2 = torch.addmm(self.C2, z, self.Cm2T) + (z * z).sum(1, keepdim=True)
        return torch.exp(d2 * (-0.5 / self.ls2))  # (B, centres)

    def __call__(self, x, u):
        z = torch.cat([x, u], 1)
        g = self.kernel(z) @ self.Wt  # (B, 3): the "GP mean" over the centres
        return torch.addmm(z @ self.linT, g, self.scatter)

    def jac(self, X, U):
        """Analytic (fx, fu): the constant linear part plus 3 dense rows from the RBF sum."""
        with torch.no_grad():
            Z = torch.cat([X, U], 1)
            k = self.kernel(Z)  # (H, P)
            Hh = Z.shape[0]
            dg = ((k @ self.WC).reshape(Hh, CH, N + M) - (k @ self.Wt)[:, :, None] * Z[:, None, :])
        J = np.repeat(self.lin[None], Hh, axis=0)
        J[:, self.new, :] += (0.02 / self.ls2) * dg.numpy()
        return J[:, :, :N], J[:, :, N:]

    def sparsity(self):
        """Structural pattern of [f_x f_u]: shifted entries depend on one input each."""
        S = self.lin != 0
        S[self.new, :] = True
        return S


def costs(Hh):
    q = np.zeros(N)
    q[0] = 1.0
    Q = np.diag(q)
    Qf = np.zeros((N, N))
    Qf[0, 0] = 100.0
    Qf[1, 1] = 100.0  # previous sample also at the target: arrive at rest
    x_ref = np.zeros(N)
    x_ref[:2] = 1.0
    return QuadraticCost(Q, 0.01 * np.eye(M), x_ref=x_ref), QuadraticTerminalCost(Qf, x_ref)


def torch_costs():
    """The same costs as plain torch functions (their derivatives then come from torch.func)."""

    def running(x, u, k):
        return 0.5 * (x[:, 0] - 1.0) ** 2 + 0.005 * u[:, 0] ** 2

    def terminal(x):
        return 50.0 * ((x[:, 0] - 1.0) ** 2 + (x[:, 1] - 1.0) ** 2)

    return running, terminal


def split(history):
    """Mean milliseconds per iteration of each part of ilqg's time split."""
    hs = history
    keys = ["dynamics_s", "jacobians_s", "backward_s", "forward_s"]
    tot = {k: sum(h["time"][k] for h in hs) for k in keys}
    it = len(hs)
    per = {k.replace("_s", "_ms"): 1e3 * v / it for k, v in tot.items()}
    per["iteration_ms"] = sum(per.values())
    return per


def solve(dyn, rc, tc, Hh, **kw):
    x0 = np.zeros(N)
    U0 = np.zeros((Hh, M))
    t0 = time.perf_counter()
    r = ilqg(dyn, rc, tc, x0, U0, -1.0, 1.0, **kw)
    return r, time.perf_counter() - t0


def bench_backward(model, Hh):
    """numpy backward pass (the one ilqg uses) against a line-by-line torch port."""
    rc, tc = costs(Hh)
    X = np.zeros((Hh, N))
    U = np.zeros((Hh, M))
    fx, fu = model.jac(torch.from_numpy(X), torch.from_numpy(U))
    lx, lu, lxx, luu, lux = rc.derivatives(X, U)
    vx, vxx = tc.derivatives(np.zeros(N))
    fz = np.concatenate([fx, fu], 2)
    lz = np.concatenate([lx, lu], 1)
    lzz = np.concatenate([np.concatenate([lxx, np.swapaxes(lux, 1, 2)], 2),
                          np.concatenate([lux, luu], 2)], 1)
    lo, hi = -np.ones((Hh, M)), np.ones((Hh, M))
    mu = 1e-3

    def run_np():
        return _backward_pass(fz, lz, lzz, vx, vxx, U, lo, hi, mu, "control")

    tz, tl, tll, tvx, tvxx = (torch.from_numpy(np.ascontiguousarray(a)) for a in (fz, lz, lzz, vx, vxx))

    def run_torch():  # same recursion; for m = 1 the box QP is the clamped Newton point
        Vx, Vxx = tvx, tvxx
        kff = torch.zeros(Hh, M, dtype=torch.float64)
        Kfb = torch.zeros(Hh, M, N, dtype=torch.float64)
        for i in range(Hh - 1, -1, -1):
            F = tz[i]
            Qz = tl[i] + Vx @ F
            Qzz = tll[i] + F.T @ (Vxx @ F)
            Qx, Qu = Qz[:N], Qz[N:]
            Qxx, Qux, Quu = Qzz[:N, :N], Qzz[N:, :N], Qzz[N:, N:]
            h = Quu[0, 0] + mu
            kk = torch.clamp(-Qu / h, -1.0, 1.0)
            Kk = -(kk.abs() < 1.0).to(torch.float64) * Qux / h
            kff[i], Kfb[i] = kk, Kk
            P = Kk.T @ Qux
            Vx = Qx + Kk.T @ (Quu @ kk + Qu) + Qux.T @ kk
            Vxx = Qxx + P + P.T + Kk.T @ (Quu @ Kk)
            Vxx = 0.5 * (Vxx + Vxx.T)
        return kff, Kfb

    out = {}
    for name, fn in (("numpy", run_np), ("torch", run_torch)):
        fn()
        t0 = time.perf_counter()
        for _ in range(10):
            fn()
        out[name + "_ms"] = 1e3 * (time.perf_counter() - t0) / 10
    out["max_abs_diff_k"] = float(np.abs(run_np()[0] - run_torch()[0].numpy()).max())
    return out


def best_of(repeat, fn):
    """Run fn() repeat times, keep the fastest (the machine may be shared)."""
    best = None
    for _ in range(repeat):
        out = fn()
        if best is None or out[1] < best[1]:
            best = out
    return best


def _best_ms(fn, repeat=5, number=1):
    fn()
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return 1e3 * best


def bench_model(path, Hh, max_iter, repeat, replans):
    """The swing-up problem of dfsb.tasks.furuta on a trained SP model (see the module docstring)."""
    from dfsb.control import (PlanningDynamics, dynamics_jacobians, finite_difference_jacobians,
                              trajectory_costs)
    from dfsb.model import DynamicsModel
    from dfsb.plant.params import FurutaParams
    from dfsb.tasks.furuta import SwingupSettings, initial_guesses, swingup_costs

    model = DynamicsModel.load(path)
    arx = model.arx_predictors().get("alpha")
    if arx is None:
        raise SystemExit(f"{path}: no alpha ARX model stored with the model")
    p = FurutaParams()
    dyn = PlanningDynamics(model, arx)
    ref = PlanningDynamics(model, arx, fast=False)
    s = SwingupSettings(horizon=Hh)
    rc, tc = swingup_costs(dyn, s, p.dt, p.rate_max, np.pi)
    G = initial_guesses(Hh, p.dt, p.u_max, p.rate_max, p.pendulum_period)
    XG = dyn.simulate(dyn.rest_state(), G)
    g = int(np.argmin(trajectory_costs(rc, tc, XG, G[:, :, None])))
    U0 = G[g][:, None]
    X0 = XG[g]
    out = {"model": str(path), "training_points": int(model.gp.X.shape[0]), "state_dim": dyn.n,
           "horizon": Hh, "mean_terms": [t[0] for t in dyn._mean.terms]}
    print(f"swing-up iLQG on {path}: {out['training_points']} training windows, state n = {dyn.n}, "
          f"m = 1, H = {Hh}; compiled GP mean terms {out['mean_terms']}")

    calls = {}
    with torch.no_grad():
        for B in (1, 11):
            xb, ub = torch.from_numpy(X0[:B].copy()), torch.from_numpy(U0[:B].copy())
            calls[f"compiled_B{B}_us"] = 1e3 * _best_ms(lambda: dyn(xb, ub), repeat, 200)
            calls[f"mean_function_B{B}_us"] = 1e3 * _best_ms(lambda: ref(xb, ub), repeat, 50)
    out["dynamics_call_us"] = calls
    print("one dynamics call: " + ", ".join(f"{k[:-3].replace('_', ' ')} {v:.0f} us" for k, v in calls.items()))

    Xt, Ut = torch.from_numpy(X0[:-1].copy()), torch.from_numpy(U0.copy())
    S = np.zeros((dyn.n, dyn.n + 1), dtype=bool)
    S[:, :dyn.n] = dyn.A != 0
    S[:, dyn.n] = dyn.B[:, 0] != 0
    S[dyn.i_theta, :] = True
    jac = {"exact_ms": _best_ms(lambda: dyn.jacobians(Xt, Ut), repeat),
           "exact_mean_function_ms": _best_ms(lambda: ref.jacobians(Xt, Ut), repeat),
           "finite_differences_ms": _best_ms(lambda: finite_difference_jacobians(dyn, Xt, Ut), max(1, repeat // 2)),
           "torch_func_sparse_ms": _best_ms(lambda: dynamics_jacobians(dyn, Xt, Ut, "rev", S), max(1, repeat // 2))}
    fx, _ = dyn.jacobians(Xt, Ut)
    gx, _ = finite_difference_jacobians(dyn, Xt, Ut)
    jac["max_abs_diff_fd"] = float(np.abs(fx - gx).max())
    out["jacobians"] = jac
    print(f"Jacobians along H = {Hh}: exact {jac['exact_ms']:.1f} ms (with the torch mean_function "
          f"{jac['exact_mean_function_ms']:.1f} ms), central differences {jac['finite_differences_ms']:.1f} ms, "
          f"torch.func + sparsity {jac['torch_func_sparse_ms']:.1f} ms; |exact - FD| <= {jac['max_abs_diff_fd']:.1e}")

    def one():
        t0 = time.perf_counter()
        r = ilqg(dyn, rc, tc, dyn.rest_state(), U0, -p.u_max, p.u_max, max_iter=max_iter,
                 dynamics_jac=dyn.jacobians, tol=1e-7)
        return r, time.perf_counter() - t0
    r, wall = best_of(repeat, one)
    per = split(r.history)
    out["solve"] = dict(per, solve_ms=1e3 * wall, iterations=r.iterations, converged=r.converged,
                        cost=r.cost, message=r.message)
    print(f"full solve {1e3 * wall:8.1f} ms, {r.iterations} iterations, cost {r.cost:.4g} ({r.message})")
    print(f"  per iteration {per['iteration_ms']:6.2f} ms = model evaluation (line-search rollouts, "
          f"11 step sizes batched) {per['dynamics_ms']:.2f} + Jacobians {per['jacobians_ms']:.2f} + "
          f"backward {per['backward_ms']:.2f} + line search rest {per['forward_ms']:.2f}")

    # one MPC replan: shifted plan as a pre-rolled x0, one iteration, 4 step sizes
    U, X = np.vstack([r.U[1:], r.U[-1:]]), r.X
    times, splits = [], []
    for _ in range(replans):
        t0 = time.perf_counter()
        with torch.no_grad():
            last = dyn(torch.from_numpy(X[-1:]), torch.from_numpy(U[-1:])).numpy()
        xs = np.vstack([X[1:], last])
        rr = ilqg(dyn, rc, tc, xs, U, -p.u_max, p.u_max, max_iter=1, mu_init=1e-6,
                  alphas=[1.0, 0.5, 0.25, 0.1], dynamics_jac=dyn.jacobians)
        times.append(time.perf_counter() - t0)
        splits.append(split(rr.history))
        U, X = np.vstack([rr.U[1:], rr.U[-1:]]), rr.X
    b = int(np.argmin(times))
    out["mpc_replan"] = dict(splits[b], replan_ms=1e3 * times[b], replan_median_ms=1e3 * float(np.median(times)))
    m = out["mpc_replan"]
    print(f"MPC replan (1 iteration, 4 step sizes, pre-rolled) {m['replan_ms']:.1f} ms (median "
          f"{m['replan_median_ms']:.1f}) = Jacobians {m['jacobians_ms']:.1f} + backward {m['backward_ms']:.1f} "
          f"+ rollouts {m['dynamics_ms']:.1f} + rest {m['forward_ms']:.1f}; a 140 Hz replan needs < 7.1 ms")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    ap.add_argument("--model", default=None, metavar="PATH",
                    help="benchmark the swing-up on this trained model (with its stored alpha ARX)")
    ap.add_argument("--horizon", type=int, default=150)
    ap.add_argument("--centres", type=int, default=2000)
    ap.add_argument("--max-iter", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3, help="solves per configuration; the fastest is shown")
    ap.add_argument("--replans", type=int, default=30)
    ap.add_argument("--skip-dense", action="store_true", help="skip the slow dense-autodiff configuration")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads (default 1: these ops are small, and a second "
                         "thread on a busy core costs far more than it gives)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    Hh = args.horizon
    if args.model:
        res = bench_model(args.model, Hh, args.max_iter, args.repeat, args.replans)
        res.update(torch=torch.__version__, threads=torch.get_num_threads(), cpus=os.cpu_count(),
                   loadavg_1min=os.getloadavg()[0])
        print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), load average "
              f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
        if args.json:
            print(json.dumps(res))
        return
    model = HistoryRBF(args.centres)
    rc_q, tc_q = costs(Hh)
    rc_t, tc_t = torch_costs()
    results = {"horizon": Hh, "state_dim": N, "control_dim": M, "centres": args.centres,
               "torch": torch.__version__, "threads": torch.get_num_threads(),
               "cpus": os.cpu_count(), "loadavg_1min": os.getloadavg()[0]}
    print(f"iLQG, H = {Hh}, n = {N}, m = {M}, {args.centres} RBF centres, torch {torch.__version__}, "
          f"{torch.get_num_threads()} thread(s), load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")

    configs = {
        "autodiff": dict(dyn=model, rc=rc_t, tc=tc_t, kw={"jac_chunk": 1}),
        "sparse": dict(dyn=model, rc=rc_t, tc=tc_t, kw={"jac_sparsity": model.sparsity(), "jac_chunk": 1}),
        "analytic": dict(dyn=model, rc=rc_q, tc=tc_q, kw={"dynamics_jac": model.jac}),
    }
    if args.skip_dense:
        del configs["autodiff"]
    for name, c in configs.items():
        solve(c["dyn"], c["rc"], c["tc"], Hh, max_iter=2, **c["kw"])  # warm up torch.func
        r, wall = best_of(args.repeat, lambda c=c: solve(c["dyn"], c["rc"], c["tc"], Hh,
                                                          max_iter=args.max_iter, **c["kw"]))
        per = split(r.history)
        results[name] = dict(per, solve_ms=1e3 * wall, iterations=r.iterations,
                             converged=r.converged, cost=r.cost, message=r.message)
        print(f"{name:9s} solve {1e3 * wall:8.1f} ms  {r.iterations:3d} it  cost {r.cost:.6g}  "
              f"({r.message})")
        print(f"          per iteration {per['iteration_ms']:6.2f} ms = dynamics {per['dynamics_ms']:.2f}"
              f" + Jacobians {per['jacobians_ms']:.2f} + backward {per['backward_ms']:.2f}"
              f" + line search rest {per['forward_ms']:.2f}")
        if name == "analytic":
            plan = r

    # MPC: shift the previous plan by one step, one iteration, 4 step sizes; "mpc" rolls the
    # shifted controls out from the new state, "mpc_prerolled" reuses the shifted predicted
    # trajectory (x0 given as (H+1, n); one dynamics call appends the last state).
    for name in ("mpc", "mpc_prerolled"):
        x, U, X = plan.X[1], np.vstack([plan.U[1:], plan.U[-1:]]), plan.X
        times, splits = [], []
        for _ in range(args.replans):
            t0 = time.perf_counter()
            if name == "mpc_prerolled":
                with torch.no_grad():
                    last = model(torch.from_numpy(X[-1:]), torch.from_numpy(U[-1:])).numpy()
                x = np.vstack([X[1:], last])
            r = ilqg(model, rc_q, tc_q, x, U, -1.0, 1.0, max_iter=1, mu_init=1e-6,
                     alphas=[1.0, 0.5, 0.25, 0.1], dynamics_jac=model.jac)
            times.append(time.perf_counter() - t0)
            sp = split(r.history)
            sp["initial_rollout_ms"] = 1e3 * r.history[0]["time"]["initial_rollout_s"]
            splits.append(sp)
            x, U, X = r.X[1], np.vstack([r.U[1:], r.U[-1:]]), r.X
        best = int(np.argmin(times))
        mpc = dict(splits[best], replan_ms=1e3 * times[best], replan_median_ms=1e3 * float(np.median(times)))
        results[name] = mpc
        print(f"{name:13s} replan {mpc['replan_ms']:6.2f} ms (best of {args.replans}; median "
              f"{mpc['replan_median_ms']:.2f}) = initial rollout {mpc['initial_rollout_ms']:.2f} + "
              f"Jacobians {mpc['jacobians_ms']:.2f} + backward {mpc['backward_ms']:.2f} + line search: "
              f"dynamics {mpc['dynamics_ms']:.2f} + rest {mpc['forward_ms']:.2f}")

    # one call of the dynamics, the unit of every rollout (H sequential calls)
    calls = {}
    with torch.no_grad():
        for B in (1, 4, 11):
            xb, ub = torch.zeros(B, N, dtype=torch.float64), torch.zeros(B, M, dtype=torch.float64)
            model(xb, ub)
            ts = []
            for _ in range(200):
                t0 = time.perf_counter()
                model(xb, ub)
                ts.append(time.perf_counter() - t0)
            calls[f"B{B}_us"] = 1e6 * float(np.min(ts))
    results["dynamics_call_us"] = calls
    print("one dynamics call: " + ", ".join(f"batch {k[1:-3]} {v:.0f} us" for k, v in calls.items())
          + f"  (x {Hh} sequential calls per rollout)")

    bw = best_of(args.repeat, lambda: (lambda b: (b, b["numpy_ms"]))(bench_backward(model, Hh)))[0]
    results["backward_numpy_vs_torch"] = bw
    print(f"backward pass alone: numpy {bw['numpy_ms']:.2f} ms, torch {bw['torch_ms']:.2f} ms "
          f"(same k to {bw['max_abs_diff_k']:.1e})")
    if args.json:
        print(json.dumps(results))


if __name__ == "__main__":
    main()
