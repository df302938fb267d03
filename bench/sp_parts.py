"""SP against its parts on the study's quick seeds, one SP variant at a time (issue 11 item 4).

    python bench/sp_parts.py --seeds 0-9 --variant auto --cache /tmp/sp_cache --out v.jsonl
    python bench/sp_parts.py --seeds 0,1 --variant joint --drop-term 3 --cache /tmp/drop3 ...

Per seed, the quick study's data, alpha ARX model, choice of R (and M) for f_NP, and its pi and np
models (`dfsb reproduce --quick` does the same, so its figures are the same); pi and np, their
rollouts and the choice are cached in --cache (they do not depend on the SP variant). Then SP
with `ExactGP.sp_posterior = variant` ("auto", "residual" two-stage or "joint"; "residual-loo":
the RBF stage on PI's leave-one-out residuals, measured, not adopted). One line of JSON per seed:
one-step nRMSE on D_sin and D_trw, RMSE^k (alpha from the ARX model, the study's starts), the
claims SP <= 1.02 min(PI, NP) one step and at every k <= 100, and a bootstrap over the rollout
starts of SP / min(PI, NP) at each k (the same resampled starts for all three models).
Per-start errors go to --cache/seedS/<variant>.npz (and pi/np.npz).

Missing physics (issue 11 item 4: SP should recover half of what PI loses; docs/decisions.md,
"Physics that misses an effect: why SP recovers little (session 9, furutamiss)"):
    python bench/sp_parts.py --seeds 0-2 --drop-term 0 --sp-r-kind structured --every-window ...
--sp-r-kind: SP's RBF on another R than f_NP's choice; --every-window: pi and sp as `dfsb fit`
fits them by default (every window, sparse engine, RBF guard; --no-guard: the guard off);
--max-points N: the exact pi and sp on N windows. Each route caches its own pi (pi_every, pi_N).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from dfsb import experiments as ex
from dfsb.arx import ARXModel
from dfsb.cli import AUTO_INDUCING
from dfsb.features import R_KINDS
from dfsb.gp import ExactGP
from dfsb.metrics import kstep_rmse
import dfsb.model as dm
from dfsb.model import DynamicsModel
from dfsb.plant import standard_datasets
from dfsb.rollout import default_starts, history_needed, rollout

TESTS = ("D_sin", "D_trw")
CLI_MAX_ITER = 200    # dfsb fit --max-iter default


def seeds_arg(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def errors_of(model, tests, starts, arx, horizon) -> dict:
    return {name: rollout(model, tr, horizon, starts=starts[name], predictors={"alpha": arx}).errors
            for name, tr in tests.items()}


def fit_every_window(kind, train, dt, seed, *, lags, r_kind):
    """pi / sp as `dfsb fit` fits them by default: every window on the sparse engine
    (cli.AUTO_INDUCING inducing windows), the RBF guard on, the CLI's 200 L-BFGS iterations."""
    model = DynamicsModel.create(kind, ex.furuta_spec(lags), dt, physics=ex.furuta_physics(),
                                 r_kind=r_kind, periodic=("theta",), sparse=AUTO_INDUCING)
    model.fit([train], max_points=None, max_iter=CLI_MAX_ITER, seed=seed)
    return model


def run_seed(seed: int, variant: str, cache: Path, settings, sp_r_kind: str | None = None,
             every_window: bool = False) -> dict:
    d = cache / f"seed{seed}"
    d.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    data = standard_datasets(seed, True)
    train, tests = data["train"], {n: data[n] for n in TESTS}
    dt = train.dt
    arx = ARXModel.select([train], "alpha", "u", horizon=settings.horizon)
    cf = d / "choice.json"
    if cf.exists():
        choice = json.loads(cf.read_text())
    else:
        choice = ex.select_np(train, dt, settings, seed, quiet=True)
        cf.write_text(json.dumps({"lags": choice["lags"], "r_kind": choice["r_kind"]}))
    lags, r_kind = choice["lags"], choice["r_kind"]
    # the study's starts: after every model's history (der's filters are the longest)
    need = max(history_needed(ex.make_model(k, lags, dt, r_kind), {"alpha": arx})
               for k in ex.MAIN_KINDS + ex.EXTRA_KINDS)
    models, errs, one = {}, {}, {}
    more = settings.max_points != ex.StudySettings.for_mode(True).max_points
    pi_name = "pi_every" if every_window else f"pi_{settings.max_points}" if more else "pi"
    fit = {"pi": pi_name, "np": "np"}   # cache names
    for kind in ("pi", "np"):
        path = d / f"{fit[kind]}.pt"
        if path.exists():
            models[kind] = DynamicsModel.load(path)
        elif fit[kind] == "pi_every":
            models[kind] = fit_every_window(kind, train, dt, seed, lags=lags, r_kind=r_kind)
            models[kind].save(path)
        else:   # np always on the study's windows (--max-points moves pi and sp only)
            how = settings if kind == "pi" else ex.StudySettings.for_mode(True)
            models[kind] = ex.fit_model(kind, [train], dt, how, seed, lags=lags, r_kind=r_kind)
            models[kind].save(path)
    t0 = time.perf_counter()
    ExactGP.sp_posterior = "residual" if variant == "residual-loo" else variant
    if variant == "residual-loo":   # screening only: the RBF stage fitted to PI's LOO residuals
        def loo(gp):
            L, a = gp._physics_factor()
            return a / torch.cholesky_inverse(L).diagonal()
        ExactGP.residuals = loo
    sp_r = sp_r_kind or r_kind
    if every_window:
        models["sp"] = fit_every_window("sp", train, dt, seed, lags=lags, r_kind=sp_r)
    else:
        models["sp"] = ex.fit_model("sp", [train], dt, settings, seed, lags=lags, r_kind=sp_r)
    fit_s = time.perf_counter() - t0
    starts = {}
    for name, tr in tests.items():
        s = default_starts(tr, models["sp"], settings.horizon, settings.starts)
        starts[name] = s[s >= need]
    for kind, m in models.items():
        one[kind] = {name: ex.one_step_nrmse(m, tr) for name, tr in tests.items()}
        sp_name = (variant + ("@" + sp_r_kind if sp_r_kind else "") + ("_every" if every_window else "")
                   + ("" if dm.RBF_GUARD else "_noguard")
                   + (f"_{settings.max_points}" if more and not every_window else ""))
        path = d / f"{fit.get(kind, sp_name)}.npz"
        if kind != "sp" and path.exists():
            errs[kind] = dict(np.load(path))
        else:
            errs[kind] = errors_of(m, tests, starts, arx, settings.horizon)
            np.savez(path, **errs[kind])
    out = {"seed": seed, "variant": variant, "sp_r_kind": sp_r, "np_r_kind": r_kind,
           "max_points": None if every_window else settings.max_points,
           "sp_fit_s": round(fit_s, 1), "one_step": one,
           "sp_message": models["sp"].report.message[:160], "every_window": every_window,
           "rbf_guard": models["sp"].config.extra.get("rbf_guard"),
           "rmse_100": {}, "one_step_ratio": {}, "worst_k_ratio": {}, "worst_k_at": {},
           "bootstrap": {}}
    for name in TESTS:
        k = {kind: kstep_rmse(errs[kind][name]) for kind in models}
        ratio = k["sp"] / np.minimum(k["pi"], k["np"])
        out["rmse_100"][name] = {kind: float(v[-1]) for kind, v in k.items()}
        out["one_step_ratio"][name] = one["sp"][name] / min(one["pi"][name], one["np"][name])
        out["worst_k_ratio"][name] = float(ratio.max())
        out["worst_k_at"][name] = int(ratio.argmax()) + 1
        out["bootstrap"][name] = ex.parts_ratio_band(errs["sp"][name], errs["pi"][name],
                                                     errs["np"][name], seed=seed)
    out["claim_one_step"] = max(out["one_step_ratio"].values()) <= 1.02
    out["claim_every_k"] = max(out["worst_k_ratio"].values()) <= 1.02
    return out


def drop_term(i: int) -> None:
    """The study's physics without its i-th term (PI and SP both use ex.furuta_physics)."""
    from dfsb.physics import PhysicalModel
    text = ex.furuta_physics().text
    head, *terms = text.split("[[term]]")
    kept = "[[term]]".join([head] + [t for j, t in enumerate(terms) if j != i])
    physics = PhysicalModel.from_toml(kept, f"furuta.toml without term {i}")
    ex.furuta_physics = lambda: physics


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--variant", default="residual", choices=("auto", "residual", "joint", "residual-loo"))
    ap.add_argument("--cache", type=Path, default=Path("/tmp/sp_parts_cache"))
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--drop-term", type=int, default=None, metavar="I",
                    help="remove the I-th [[term]] (0-based) of furuta.toml: physics that misses an "
                         "effect (use its own --cache)")
    ap.add_argument("--sp-r-kind", default=None, choices=R_KINDS,
                    help="R of SP's RBF part (default: the one chosen for f_NP, as the study does)")
    ap.add_argument("--every-window", action="store_true",
                    help="pi and sp as `dfsb fit` does by default: every window, sparse engine, "
                         "RBF guard (np stays the study's exact fit); cached as pi_every")
    ap.add_argument("--max-points", type=int, default=None,
                    help="training windows of the exact pi and sp fits (default: the quick "
                         "study's 800; np and the choice of R / M stay the study's); cached as pi_N")
    ap.add_argument("--no-guard", action="store_true",
                    help="with --every-window: the RBF guard off (dfsb.model.RBF_GUARD), to see "
                         "what it decided; the sp rollouts are cached as ..._every_noguard")
    a = ap.parse_args(argv)
    if a.no_guard:
        dm.RBF_GUARD = False
    if a.drop_term is not None:
        drop_term(a.drop_term)
    torch.set_num_threads(1)
    settings = ex.StudySettings.for_mode(True)
    if a.max_points:
        settings = replace(settings, max_points=a.max_points)
    for seed in seeds_arg(a.seeds):
        row = run_seed(seed, a.variant, a.cache, settings, a.sp_r_kind, a.every_window)
        line = json.dumps(row)
        print(f"seed {seed} {a.variant}: one step {row['one_step_ratio']}, worst k "
              f"{row['worst_k_ratio']}", file=sys.stderr, flush=True)
        if a.out:
            with a.out.open("a") as f:
                f.write(line + "\n")
        else:
            print(line, flush=True)


if __name__ == "__main__":
    main()
