"""A peer on the same problem: the swing-up on the same learned model with CasADi + IPOPT.

The tool a control engineer would pick: direct multiple shooting (states and set-points are
decision variables, x_{k+1} = f(x_k, u_k) equality constraints, |u_k| <= u_max bounds), solved
by IPOPT.  The learned dynamics become one CasADi SX function, the compiled GP mean's algebra
written in CasADi symbols (``casadi_dynamics``: window, periodic wrap, features W P and their
transforms, the polynomial terms as Kronecker products with their weights, the RBF cross kernel
against the centres, the ARX row and the shifts); the cost is the swing-up cost of
``dfsb.tasks.furuta.swingup_costs`` term by term.  Both solvers start from the same initial
guess (the best resonant sinusoid and its rollout); the cost each reaches is re-evaluated by
rolling its set-points out on the model (so constraint violations cannot flatter IPOPT).

    python bench/mpc_casadi.py --model OUT/models/sp.pt [--horizon 150] [--json]

Prints a table: solver, time to solution, iterations, cost reached; with ``--json`` one JSON
object as the last line.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np
import torch


def casadi_dynamics(dyn):
    """f(x, u) of ``PlanningDynamics`` (compiled GP mean) as a CasADi SX function."""
    import casadi as ca

    cm = dyn._mean
    d = cm._np
    if d is None:
        raise SystemExit("the model's GP mean has generic kernel parts: no CasADi form")
    x = ca.SX.sym("x", dyn.n)
    u = ca.SX.sym("u", 1)
    W = [None] * dyn.window_dim
    for c, i in zip(dyn._state_cols, dyn._state_idx):
        W[c] = x[int(i)]
    for c in dyn._ctrl_col:
        W[c] = u[0]
    for name in dyn.model.config.periodic:
        sl = dyn.model.layout[name]
        shift = 2 * math.pi * ca.floor((W[sl.start] + math.pi) / (2 * math.pi))
        for j in range(sl.start, sl.stop):
            W[j] = W[j] - shift
    Wv = ca.vertcat(*W)
    P = d["P"]
    Z = []
    for c in range(P.shape[1]):
        rows = np.flatnonzero(P[:, c])
        Z.append(sum(float(P[r, c]) * Wv[int(r)] for r in rows) if rows.size else ca.SX(0))
    fn = {None: lambda z: z, "sin": ca.sin, "cos": ca.cos, "tanh": ca.tanh, "abs": ca.fabs,
          "sign": ca.sign}
    feats = []
    for _, sl, f, sc in cm._leaves:
        feats.append(ca.vertcat(*[fn[f](sc * Z[c]) if f else Z[c] for c in range(sl.start, sl.stop)]))
    out = ca.dot(Wv, ca.DM(d["w_lin"]))
    for t in d["terms"]:
        if t[0] == "poly":
            phi = None
            for leaf, power in t[1]:
                for _ in range(power):
                    phi = feats[leaf] if phi is None else ca.kron(phi, feats[leaf])
            out = out + ca.dot(phi, ca.DM(np.asarray(t[2]).ravel()))
        else:
            if t[2]:
                raise SystemExit("RBF x polynomial products have no CasADi form here")
            c = ca.DM(np.asarray(t[4]).ravel()).T
            for lf, inv_ls, Bt, cb, logs2 in t[1]:
                a = feats[lf] * ca.DM(np.asarray(inv_ls).ravel())
                q = ca.mtimes(a.T, ca.DM(np.asarray(Bt))) + ca.DM(np.asarray(cb).ravel()).T - 0.5 * ca.dot(a, a)
                c = c * ca.exp(ca.fmin(q, float(logs2)))
            out = out + ca.sum2(c)
    mean = out * cm.scale + cm.offset
    nxt = ca.mtimes(ca.DM(dyn.A), x) + ca.DM(dyn.B) @ u + ca.DM(dyn.offset)
    e = np.zeros(dyn.n)
    e[dyn.i_theta] = 1.0
    nxt = nxt + ca.DM(e) * mean
    return ca.Function("f", [x, u], [nxt])


def casadi_costs(rc, tc, n):
    """PenaltyCost and QuadraticTerminalCost as CasADi functions l(x, u), l_f(x)."""
    import casadi as ca

    x = ca.SX.sym("x", n)
    u = ca.SX.sym("u", 1)
    z = ca.vertcat(x, u)
    run = 0
    for C, r, w, gmax in zip(rc.C, rc.r, rc.w, rc.gmax):
        g = ca.dot(ca.DM(C), z)
        if r:
            run = run + 0.5 * float(r) * g * g
        if w and np.isfinite(gmax):
            over = ca.fmax(ca.fabs(g) - float(gmax), 0)
            run = run + 0.5 * float(w) * over * over
    dx = x - ca.DM(tc.x_ref)
    term = 0.5 * ca.mtimes([dx.T, ca.DM(tc.Qf), dx])
    return ca.Function("l", [x, u], [run]), ca.Function("lf", [x], [term])


def solve_casadi(f, l, lf, x0, X0, U0, u_max, exact_hessian, max_iter, tol, max_s):
    """Direct multiple shooting + IPOPT from (X0, U0); returns U, seconds, iterations, status."""
    import casadi as ca

    n, Hh = X0.shape[1], U0.shape[0]
    opti = ca.Opti()
    X = opti.variable(n, Hh + 1)
    U = opti.variable(1, Hh)
    F = f.map(Hh)
    L = l.map(Hh)
    opti.minimize(ca.sum2(L(X[:, :Hh], U)) + lf(X[:, Hh]))
    opti.subject_to(X[:, 0] == ca.DM(x0))
    opti.subject_to(X[:, 1:] == F(X[:, :Hh], U))
    opti.subject_to(opti.bounded(-u_max, U, u_max))
    opti.set_initial(X, X0.T)
    opti.set_initial(U, U0.reshape(1, -1))
    opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.max_iter": max_iter, "ipopt.tol": tol,
            "ipopt.sb": "yes", "ipopt.max_cpu_time": float(max_s)}
    if not exact_hessian:
        opts["ipopt.hessian_approximation"] = "limited-memory"
    opti.solver("ipopt", opts)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        sol = opti.solve()
        Us, status = np.asarray(sol.value(U)).ravel(), "solved"
    except RuntimeError:  # not converged: take the last iterate
        Us, status = np.asarray(opti.debug.value(U)).ravel(), opti.return_status()
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    stats = opti.stats()
    return Us, seconds, cpu, int(stats.get("iter_count", -1)), status


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, metavar="PATH")
    ap.add_argument("--horizon", type=int, default=150)
    ap.add_argument("--max-iter", type=int, default=150, help="iLQG iterations (the swing-up's default)")
    ap.add_argument("--ipopt-iter", type=int, default=1000, help="IPOPT iterations")
    ap.add_argument("--ipopt-max-s", type=float, default=120.0, help="IPOPT CPU-time limit per solve")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from dfsb.control import PlanningDynamics, ilqg
    from dfsb.control.compiled import CompiledPlanner
    from dfsb.model import DynamicsModel
    from dfsb.plant.params import FurutaParams
    from dfsb.tasks.furuta import SwingupSettings, initial_guesses, swingup_costs

    p = FurutaParams()
    model = DynamicsModel.load(args.model)
    arx = model.arx_predictors()["alpha"]
    Hh = args.horizon
    dyn = PlanningDynamics(model, arx)
    rc, tc = swingup_costs(dyn, SwingupSettings(horizon=Hh), p.dt, p.rate_max, math.pi)
    cp = CompiledPlanner(dyn, rc, tc)
    x0 = dyn.rest_state()
    G = initial_guesses(Hh, p.dt, p.u_max, p.rate_max, p.pendulum_period)
    XG = dyn.simulate(x0, G)
    g = int(np.argmin(cp.costs(XG, G)))
    U0, X0 = G[g], XG[g]
    cp.plan(x0, U0, -p.u_max, p.u_max, max_iter=2)       # numba compilation, not timed

    def model_cost(U):
        U = np.clip(U, -p.u_max, p.u_max)
        return float(cp.costs(dyn.simulate(x0, U), U[None])[0])

    rows = []

    def report(row):
        rows.append(row)
        print(f"  {row[0]}: {row[1]:.2f} s wall, {row[2]:.2f} s CPU, {row[3]} iterations, cost "
              f"{row[4]:.6g} ({row[5]})", flush=True)
    t0, c0 = time.perf_counter(), time.process_time()
    r = cp.plan(x0, U0, -p.u_max, p.u_max, max_iter=args.max_iter, tol=1e-7)
    report(("dfsb compiled iLQG", time.perf_counter() - t0, time.process_time() - c0, r.iterations,
            model_cost(r.U[:, 0]), r.message))
    t0, c0 = time.perf_counter(), time.process_time()
    r = ilqg(dyn, rc, tc, x0, U0[:, None], -p.u_max, p.u_max, max_iter=args.max_iter,
             dynamics_jac=dyn.jacobians, tol=1e-7)
    report(("dfsb ilqg (reference)", time.perf_counter() - t0, time.process_time() - c0, r.iterations,
            model_cost(r.U[:, 0]), r.message))
    t0 = time.perf_counter()
    f = casadi_dynamics(dyn)
    l, lf = casadi_costs(rc, tc, dyn.n)
    build = time.perf_counter() - t0
    xs = dyn.simulate(x0, U0)[0][::7]        # states along the guess, and perturbed ones
    xs = np.vstack([xs, xs + 0.3 * np.random.default_rng(0).standard_normal(xs.shape)])
    err = max(float(np.abs(np.asarray(f(xk, 0.2)).ravel() - dyn.step_numpy(xk[None], np.array([[0.2]]))[0]).max())
              for xk in xs)
    print(f"CasADi model built in {build:.2f} s (not counted), |f_casadi - f| = {err:.1e}", flush=True)
    for exact in (False, True):
        Us, sec, cpu, it, status = solve_casadi(f, l, lf, x0, X0, U0, p.u_max, exact, args.ipopt_iter,
                                                1e-8, args.ipopt_max_s)
        report((f"CasADi + IPOPT ({'exact Hessian' if exact else 'L-BFGS Hessian'})", sec, cpu, it,
                model_cost(Us), status))
    print(f"swing-up on {args.model}: {model.gp.X.shape[0]} training windows, {cp.centres} RBF centres, "
          f"n = {dyn.n}, H = {Hh}, one thread, load average {os.getloadavg()[0]:.1f}; initial guess cost "
          f"{model_cost(U0):.5g}")
    print("| solver | time to solution, wall [s] | CPU [s] | iterations | cost reached | status |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, sec, cpu, it, cost, status in rows:
        print(f"| {name} | {sec:.2f} | {cpu:.2f} | {it} | {cost:.6g} | {status} |")
    ours = rows[0]
    best_peer = min(rows[2:], key=lambda r: r[4])
    print(f"ours vs the best-cost CasADi run: {best_peer[2] / ours[2]:.1f}x less CPU time "
          f"({best_peer[1] / ours[1]:.1f}x wall), cost {ours[4]:.6g} vs {best_peer[4]:.6g} "
          f"({'equal or lower' if ours[4] <= best_peer[4] * (1 + 1e-6) else 'higher'})")
    if args.json:
        print(json.dumps({"horizon": Hh, "n_train": int(model.gp.X.shape[0]), "rbf_centres": cp.centres,
                          "threads": args.threads, "casadi_model_error": err, "casadi_build_s": build,
                          "rows": [dict(zip(("solver", "seconds", "cpu_seconds", "iterations", "cost", "status"), r))
                                   for r in rows],
                          "loadavg_1min": os.getloadavg()[0]}))


if __name__ == "__main__":
    main()
