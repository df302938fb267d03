"""Time of one warm-started MPC replan on a learned model, against the 7.14 ms of a 140 Hz plant.

The replan that closed-loop MPC does at every control step: shift the previous plan by one step
(the last set-point repeated), rebuild the history state from the *measured* angles and the
set-points sent, run one iLQG iteration from there (``max_iter=1``, ``mu_init=1e-6``).  The
problems are real: the plant (MuJoCo, encoder noise on) runs in closed loop on the baseline's
plans from rest, after an initial swing-up plan; at every step each implementation solves the
same problem (same measured state, same warm start):

  baseline   today's implementation: ``dfsb.control.ilqg`` with ``PlanningDynamics.jacobians``
             and 4 step sizes (1, 0.5, 0.25, 0.1), as ``bench/ilqg_speed.py`` times it;
  same       ``CompiledPlanner.plan`` with the baseline's settings, float64, every candidate
             rolled out in full (``prune=False``: the compiled planner before session 4; its plan
             must equal the baseline's to rounding: the cost difference is printed);
  fast       ``CompiledPlanner.plan`` with ``--precision`` (default mixed: the RBF cross kernel
             in float32), pruned line-search candidates (unless ``--no-prune``), ``--line-search`` (default batched, the baseline's) and ``--alphas``
             (default: the baseline's 4) on ``--sparse-model`` if given (the same model fitted as
             a sparse GP, its RBF part on a few hundred inducing windows: ``fit --sparse M``),
             else on the model itself; the configuration the JSON line reports.  Its plan is
             costed on ``--model`` in float64 (rolled out there from the same measured state), so
             "cost within 1 %" is on today's problem.

The cost's own sensitivity is printed next to it: the baseline's plan with its set-points
multiplied by (1 + 1e-6 N(0, 1)) (seeded), costed the same way; a replan whose cost moves by
more than 1 % under such a perturbation cannot be told apart from the baseline's by that test.

Prints the profile of each (initial rollout + Jacobians, backward pass, line search, the rest),
the fast replan's line-search model steps (pruned candidates stop early) with the fit CPU ms =
fixed + per step, and the profile of its slowest 5 %; ``--analyse-search`` also (not timed) rolls
each replan's candidates out in full and counts the steps that other pruning orders and an early
stop would take (``search_orders``).  With ``--json``, one JSON object as the last line:
{"replan_ms_median", "replan_ms_p99", "budget_ms", "horizon", "n_train", "rbf_centres",
"threads", "baseline_ms_median", ...}.

    python bench/mpc_speed.py --model OUT/models/sp.pt [--sparse-model SPARSE.pt] [--horizon 100]
        [--replans 150] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np
import torch

BUDGET_MS = 1e3 / 140.0


def search_orders(cp, running, x, U0, lo, hi, alphas, prev, mu=1e-6, mu_factor=1.6, tol_z=0.2):
    """Not timed: one replan's line-search candidates rolled out in full (``cp``'s own parts), their
    running cost per step (``running``, the cost object itself), and the model steps that each
    pruning rule would take: the planner's (step sizes in the given order, each candidate stopped
    once its running cost passes the plan's cost or the cheapest finished candidate's), the same
    with the cheapest candidate first (an oracle: the best any ordering can do), with the
    previous replan's accepted step size first, and the planner's order with an early stop once a
    finished acceptable candidate's actual / expected reduction is within ``tol_z`` of 1 (the
    cost along the line follows the quadratic model).  Returns a dict (None: no backward pass)."""
    import torch
    Xa, Ua, Gz = cp.rollout(x, np.clip(U0, lo, hi), u_min=lo, u_max=hi, gradients=True)
    X, U = Xa[0], Ua[0]
    cost = float(cp.costs(Xa, Ua)[0])
    dmu, bp = 1.0, None
    while mu <= 1e10:
        bp = cp.backward(X, U, Gz, lo, hi, mu)
        if bp is not None:
            break
        dmu = max(dmu * mu_factor, mu_factor)
        mu = mu * dmu
    if bp is None:
        return None
    k, K, dV, _ = bp
    al = np.asarray(alphas, dtype=float)
    Xc, Uc, cc = cp.search(x, U, X, k, K, al, lo, hi, np.inf)
    H = U.shape[0]
    with torch.no_grad():
        stage = np.stack([running(torch.from_numpy(Xc[a, :H]), torch.from_numpy(Uc[a][:, None]), 0).numpy()
                          for a in range(al.size)])
    cum = np.cumsum(stage, 1)
    expected = -al * (dV[0] + al * dV[1])

    def run(order, early=False):
        thr, steps, best = cost, 0, None
        for a in order:
            over = np.nonzero(cum[a] > thr)[0]
            s = int(over[0]) if over.size else H
            steps += s
            if s == H and cc[a] < thr:
                thr, best = cc[a], a
                z = (cost - cc[a]) / expected[a] if expected[a] > 0 else np.nan
                if early and abs(z - 1.0) < tol_z:
                    break
        return steps, best
    plain = list(range(al.size))
    best = int(np.argmin(cc))
    rules = {"planner": run(plain), "cheapest_first": run([best] + [a for a in plain if a != best]),
             "previous_first": run([prev] + [a for a in plain if a != prev]),
             "early_stop": run(plain, early=True)}
    opt = min(cost, float(cc.min()))
    out = {name: {"steps": st, "cost_rel_above_best": float(((cost if b is None else cc[b]) - opt) / abs(opt))}
           for name, (st, b) in rules.items()}
    # where the candidates that the planner stops lose: their stop step, and the share of their
    # cost that is running cost (the rest: terminal)
    stops = [int(np.nonzero(cum[a] > cost)[0][0]) for a in plain if (cum[a] > cost).any()]
    out["stop_steps"] = stops
    fin = np.isfinite(cc)
    out["running_share"] = [float(cum[a, -1] / cc[a]) for a in plain if fin[a] and cc[a] > 0]
    out["accepted_alpha_index"] = best if cc[best] < cost else None
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, metavar="PATH",
                    help="a trained forward model with its alpha ARX (dfsb reproduce: OUT/models/sp.pt)")
    ap.add_argument("--sparse-model", default=None, metavar="PATH",
                    help="the fast replan plans on this model (e.g. the same fit with --sparse 300)")
    ap.add_argument("--horizon", type=int, default=100,
                    help="planning horizon in steps (the budget asks for >= 100; H = 150 costs 1.4x)")
    ap.add_argument("--replans", type=int, default=150, help="closed-loop steps timed")
    ap.add_argument("--alphas", default="1,0.5,0.25,0.1", help="step sizes of the fast replan")
    ap.add_argument("--line-search", choices=("batched", "backtracking"), default="batched",
                    help="the fast replan's line search: all step sizes, best kept (the baseline's), "
                         "or the first acceptable one")
    ap.add_argument("--precision", choices=("float64", "mixed"), default="mixed",
                    help="the fast replan's RBF cross kernel: float64, or float32 products and exp (mixed)")
    ap.add_argument("--no-prune", action="store_true",
                    help="the fast replan rolls every line-search candidate out in full (default: "
                         "a candidate stops once it costs more than the plan; the same plans)")
    ap.add_argument("--z-min", type=float, default=0.0,
                    help="the fast replan's acceptance ratio (actual / expected reduction)")
    ap.add_argument("--analyse-search", action="store_true",
                    help="also (not timed) roll every fast line-search candidate out in full and "
                         "count the model steps of other pruning orders and an early stop "
                         "(search_orders)")
    ap.add_argument("--seed", type=int, default=0, help="plant noise seed")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    args = ap.parse_args(argv)
    os.environ.setdefault("NUMBA_NUM_THREADS", str(args.threads))
    torch.set_num_threads(args.threads)

    from dfsb.control import PlanningDynamics, ilqg
    from dfsb.control.compiled import CompiledPlanner
    from dfsb.model import DynamicsModel
    from dfsb.plant.params import FurutaParams
    from dfsb.plant.sim import FurutaPlant
    from dfsb.tasks.furuta import SwingupSettings, initial_guesses, swingup_costs

    p = FurutaParams()
    model = DynamicsModel.load(args.model)
    arx = model.arx_predictors().get("alpha")
    if arx is None:
        raise SystemExit(f"{args.model}: no alpha ARX model stored with the model")
    Hh = args.horizon
    dyn = PlanningDynamics(model, arx)
    rc, tc = swingup_costs(dyn, SwingupSettings(horizon=Hh), p.dt, p.rate_max, math.pi)
    cp = CompiledPlanner(dyn, rc, tc)
    fast_cp = CompiledPlanner(dyn, rc, tc, precision=args.precision)
    if args.sparse_model:
        sm = DynamicsModel.load(args.sparse_model)
        sdyn = PlanningDynamics(sm, arx)        # the same ARX: only the GP differs
        if sdyn.n != dyn.n:
            raise SystemExit(f"{args.sparse_model}: another history layout than {args.model}")
        fast_cp = CompiledPlanner(sdyn, rc, tc, precision=args.precision)
    base_alphas = [1.0, 0.5, 0.25, 0.1]
    fast_alphas = [float(a) for a in args.alphas.split(",")]
    lo, hi = -p.u_max, p.u_max

    def baseline(x, U):
        return ilqg(dyn, rc, tc, x, U[:, None], lo, hi, max_iter=1, mu_init=1e-6,
                    alphas=base_alphas, dynamics_jac=dyn.jacobians)

    def same(x, U):
        return cp.plan(x, U, lo, hi, max_iter=1, mu_init=1e-6, alphas=base_alphas, prune=False)

    def fast(x, U):
        return fast_cp.plan(x, U, lo, hi, max_iter=1, mu_init=1e-6, alphas=fast_alphas,
                            line_search=args.line_search, z_min=args.z_min, prune=not args.no_prune)

    # the initial plan (the swing-up from rest; compiles the kernels on the way)
    t0 = time.perf_counter()
    G = initial_guesses(Hh, p.dt, p.u_max, p.rate_max, p.pendulum_period)
    x0 = dyn.rest_state()
    g = int(np.argmin(cp.costs(dyn.simulate(x0, G), G)))
    plan = cp.plan(x0, G[g], lo, hi, max_iter=60, tol=1e-7)
    fast_cp.plan(x0, G[g], lo, hi, max_iter=2)
    print(f"model {args.model}: {model.gp.X.shape[0]} training windows, {cp.centres} RBF centres "
          f"(fast replan: {fast_cp.centres}), "
          f"state n = {dyn.n}, H = {Hh}; initial plan cost {plan.cost:.4g} in {plan.iterations} "
          f"iterations ({time.perf_counter() - t0:.1f} s including numba compilation)")

    plant = FurutaPlant(p, seed=args.seed)
    m0 = plant.reset(0.0)
    theta, alpha, sent = [m0[1]], [m0[0]], []
    U = plan.U[:, 0].copy()
    rec = {name: {"ms": [], "cpu_ms": [], "cost": [], "split": [], "rollouts": [], "steps": []}
           for name in ("baseline", "same", "fast")}
    pert_rng = np.random.default_rng(args.seed)
    pert_cost = []
    load0 = os.getloadavg()[0]
    analysis, prev_alpha = [], 0
    for k in range(args.replans):
        x = dyn.state_from_history(theta, alpha, sent)
        Us = np.concatenate([U[1:], U[-1:]]) if k > 0 else U
        res = {}
        for name, fn in (("baseline", baseline), ("same", same), ("fast", fast)):
            t1, c1 = time.perf_counter(), time.thread_time()
            r = fn(x, Us)
            ms = 1e3 * (time.perf_counter() - t1)
            res[name] = r
            rec[name]["ms"].append(ms)
            rec[name]["cpu_ms"].append(1e3 * (time.thread_time() - c1))
            if name == "fast":   # its plan costed on today's model (float64) from the same state
                Xe, Ue = cp.rollout(x, r.U[:, 0])
                rec[name]["cost"].append(float(cp.costs(Xe, Ue)[0]))
            else:
                rec[name]["cost"].append(r.cost)
            tm = r.history[0]["time"]
            rec[name]["rollouts"].append(tm.get("rollouts", len(base_alphas)))
            rec[name]["steps"].append(tm.get("rollout_steps", Hh * rec[name]["rollouts"][-1]))
            rec[name]["split"].append([1e3 * tm.get("initial_rollout_s", 0.0) + 1e3 * tm["jacobians_s"],
                                       1e3 * tm["backward_s"], 1e3 * (tm["dynamics_s"] + tm["forward_s"]), ms])
        if args.analyse_search:
            a = search_orders(fast_cp, rc, x, Us, lo, hi, fast_alphas, prev_alpha)
            if a is not None:
                analysis.append(a)
                if a["accepted_alpha_index"] is not None:
                    prev_alpha = a["accepted_alpha_index"]
        U = res["baseline"].U[:, 0].copy()          # the loop follows today's plans
        Up = np.clip(U * (1.0 + 1e-6 * pert_rng.standard_normal(U.shape)), lo, hi)
        pert_cost.append(float(cp.costs(*cp.rollout(x, Up))[0]))
        meas = plant.step(U[0])
        sent.append(plant.last_u)
        alpha.append(meas[0])
        theta.append(meas[1])
    load1 = os.getloadavg()[0]

    out = {}
    for name, r in rec.items():
        ms = np.asarray(r["ms"])
        sp = np.median(np.asarray(r["split"]), axis=0)
        cpu = np.asarray(r["cpu_ms"])
        out[name] = {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)),
                     "min": float(ms.min()), "cpu_median": float(np.median(cpu)),
                     "cpu_p99": float(np.percentile(cpu, 99)), "rollout_jacobians_ms": float(sp[0]),
                     "backward_ms": float(sp[1]), "line_search_ms": float(sp[2]),
                     "rest_ms": float(sp[3] - sp[0] - sp[1] - sp[2]),
                     "line_search_rollouts_mean": float(np.mean(r["rollouts"])),
                     "line_search_rollouts_max": int(np.max(r["rollouts"]))}
    # where the slow replans spend their time: CPU ms = a + b * (line-search model steps), and
    # the profile of the replans at or above the fast replan's 95th CPU percentile
    f_cpu, f_steps = np.asarray(rec["fast"]["cpu_ms"]), np.asarray(rec["fast"]["steps"], dtype=float)
    fit = np.polyfit(f_steps, f_cpu, 1) if np.ptp(f_steps) > 0 else np.array([0.0, float(np.median(f_cpu))])
    tail = f_cpu >= np.percentile(f_cpu, 95)
    tsp = np.median(np.asarray(rec["fast"]["split"])[tail], axis=0)
    tail_profile = {"replans": int(tail.sum()), "cpu_ms": float(np.median(f_cpu[tail])),
                    "rollout_jacobians_ms": float(tsp[0]), "backward_ms": float(tsp[1]),
                    "line_search_ms": float(tsp[2]), "line_search_steps": float(np.median(f_steps[tail])),
                    "rest_ms": float(tsp[3] - tsp[0] - tsp[1] - tsp[2])}
    search_summary = None
    if analysis:
        search_summary = {}
        for rule in ("planner", "cheapest_first", "previous_first", "early_stop"):
            st = np.array([a[rule]["steps"] for a in analysis], dtype=float)
            rel = np.array([a[rule]["cost_rel_above_best"] for a in analysis])
            search_summary[rule] = {"steps_mean": float(st.mean()), "steps_p99": float(np.percentile(st, 99)),
                                    "steps_max": int(st.max()),
                                    "replans_at_least_95pct_of_full": int((st >= 0.95 * len(fast_alphas) * Hh).sum()),
                                    "plans_above_best_by_1pct": int((rel > 0.01).sum())}
        stops = np.concatenate([a["stop_steps"] for a in analysis if a["stop_steps"]] or [np.zeros(0)])
        share = np.concatenate([a["running_share"] for a in analysis if a["running_share"]] or [np.zeros(0)])
        search_summary["stopped_candidates"] = {
            "count": int(stops.size), "stop_step_median": float(np.median(stops)) if stops.size else None,
            "stopped_in_last_5_steps": int((stops >= Hh - 5).sum())}
        search_summary["finished_candidates_running_share_median"] = float(np.median(share)) if share.size else None
        search_summary["replans"] = len(analysis)
        print(f"line-search orders over {len(analysis)} replans (model steps, mean / p99 / max of "
              f"{len(fast_alphas) * Hh}; plans > 1 % above the best of the candidates):")
        for rule in ("planner", "cheapest_first", "previous_first", "early_stop"):
            r = search_summary[rule]
            print(f"  {rule:15s} {r['steps_mean']:6.1f} / {r['steps_p99']:5.0f} / {r['steps_max']:3d}, "
                  f"{r['replans_at_least_95pct_of_full']} replans >= 95 % of full, {r['plans_above_best_by_1pct']} plans worse")
        sc = search_summary["stopped_candidates"]
        print(f"  stopped candidates: {sc['count']}, stop step median {sc['stop_step_median']}, "
              f"{sc['stopped_in_last_5_steps']} in the last 5 steps; finished candidates' running-cost "
              f"share median {search_summary['finished_candidates_running_share_median']:.3f}")
    cb, cs, cf = (np.asarray(rec[n]["cost"]) for n in ("baseline", "same", "fast"))
    rel_same = np.abs(cs - cb) / np.abs(cb)
    rel_fast = (cf - cb) / np.abs(cb)
    rel_pert = np.abs(np.asarray(pert_cost) - cb) / np.abs(cb)
    print(f"{args.replans} closed-loop replans (1 iteration, warm start = shifted plan, measured "
          f"history), one thread, load average {load0:.1f} -> {load1:.1f} on {os.cpu_count()} CPUs")
    print(f"{'':9s} {'median':>8s} {'p99':>8s} {'min':>8s} {'cpu med':>8s} {'cpu p99':>8s}   rollout+Jac  "
          "backward  line search  rest   [ms; wall clock unless 'cpu': this thread's CPU time]")
    for name in ("baseline", "same", "fast"):
        o = out[name]
        print(f"{name:9s} {o['median']:8.2f} {o['p99']:8.2f} {o['min']:8.2f} {o['cpu_median']:8.2f} "
              f"{o['cpu_p99']:8.2f}   {o['rollout_jacobians_ms']:10.2f}"
              f" {o['backward_ms']:9.2f} {o['line_search_ms']:12.2f} {o['rest_ms']:6.2f}")
    print(f"fast line search: {f_steps.mean():.0f} model steps per replan on average, max "
          f"{int(f_steps.max())} of {len(fast_alphas) * Hh} (pruned candidates stop early); CPU ms = "
          f"{fit[1]:.2f} + {1e3 * fit[0]:.2f} us x steps; the slowest 5 % ({tail_profile['replans']} "
          f"replans, CPU median {tail_profile['cpu_ms']:.2f} ms): rollout+Jac "
          f"{tail_profile['rollout_jacobians_ms']:.2f}, backward {tail_profile['backward_ms']:.2f}, line "
          f"search {tail_profile['line_search_ms']:.2f} ({tail_profile['line_search_steps']:.0f} steps), rest "
          f"{tail_profile['rest_ms']:.2f} ms (wall)")
    print(f"same vs baseline: cost relative difference max {rel_same.max():.1e}; fast ({args.precision}, "
          f"{args.line_search} line search, step sizes "
          f"{fast_alphas}{', sparse model' if args.sparse_model else ''}) vs baseline: cost (fast - baseline) / "
          f"baseline median {np.median(rel_fast):+.2e}, max {rel_fast.max():+.2e}, above +1 % in "
          f"{int((rel_fast > 0.01).sum())} of {rel_fast.size} (the baseline's plan perturbed by 1e-6: "
          f"|change| above 1 % in {int((rel_pert > 0.01).sum())}, max {rel_pert.max():.2e}); speed-up median {out['baseline']['median'] / out['fast']['median']:.1f}x; "
          f"budget {BUDGET_MS:.2f} ms: p99 {'met' if out['fast']['p99'] <= BUDGET_MS else 'missed'} (wall), "
          f"{'met' if out['fast']['cpu_p99'] <= BUDGET_MS else 'missed'} (CPU)")
    if args.json:
        print(json.dumps({
            "replan_ms_median": out["fast"]["median"], "replan_ms_p99": out["fast"]["p99"],
            "budget_ms": round(BUDGET_MS, 2), "horizon": Hh, "n_train": int(model.gp.X.shape[0]),
            "rbf_centres": fast_cp.centres, "threads": args.threads,
            "baseline_ms_median": out["baseline"]["median"], "baseline_ms_p99": out["baseline"]["p99"],
            "replan_cpu_ms_median": out["fast"]["cpu_median"], "replan_cpu_ms_p99": out["fast"]["cpu_p99"],
            "baseline_cpu_ms_median": out["baseline"]["cpu_median"],
            "baseline_cpu_ms_p99": out["baseline"]["cpu_p99"],
            "speedup_cpu_median": out["baseline"]["cpu_median"] / out["fast"]["cpu_median"],
            "speedup_cpu_p99": out["baseline"]["cpu_p99"] / out["fast"]["cpu_p99"],
            "fast_over_same_cpu_median": out["fast"]["cpu_median"] / out["same"]["cpu_median"],
            "same_cpu_ms_median": out["same"]["cpu_median"], "same_cpu_ms_p99": out["same"]["cpu_p99"],
            "same_ms_p99": out["same"]["p99"], "fast_line_search": args.line_search, "fast_z_min": args.z_min,
            "fast_precision": args.precision, "fast_prune": not args.no_prune,
            "fast_rollouts_mean": out["fast"]["line_search_rollouts_mean"],
            "fast_rollouts_max": out["fast"]["line_search_rollouts_max"],
            "fast_line_search_steps_mean": float(f_steps.mean()), "fast_line_search_steps_max": int(f_steps.max()),
            "fast_cpu_ms_fixed": float(fit[1]), "fast_cpu_us_per_step": float(1e3 * fit[0]),
            "fast_slowest_5pct_profile_ms": tail_profile,
            "speedup_median": out["baseline"]["median"] / out["fast"]["median"],
            "same_ms_median": out["same"]["median"], "same_cost_rel_diff_max": float(rel_same.max()),
            "fast_cost_rel_diff_median": float(np.median(rel_fast)),
            "fast_cost_rel_diff_max": float(rel_fast.max()), "fast_alphas": fast_alphas,
            "fast_model": args.sparse_model or str(args.model), "fast_cost_above_1pct": int((rel_fast > 0.01).sum()),
            "baseline_perturbed_1e-6_above_1pct": int((rel_pert > 0.01).sum()),
            "baseline_perturbed_1e-6_rel_max": float(rel_pert.max()),
            "replans": args.replans, "profile_ms": out, "search_analysis": search_summary, "loadavg_1min": [load0, load1],
            "cpus": os.cpu_count(), "model": str(args.model)}))


if __name__ == "__main__":
    main()
