"""Why der and np under-cover off the arm's training postures, and what the training data can
show of it (issue 11 item 5; docs/testbeds.md, "Posture-aware calibration (session 8, npcov)").

Per bed and kind, one fit (as ``examples/testbeds.py``), then:

* the test windows' error, predictive std (c = 1), latent / noise ratio r, distance to the
  nearest training window in the RBF's own lengthscale-scaled inputs (``d_kernel``) and in
  posture space (newest sample of each position, rad, ``d_posture``), binned in quintiles of
  each distance: coverage, RMS error / RMS std; the held-out windows of the calibration's designs
  (dfsb.calibration, "recording" and "edge") at their own ``d_kernel`` beside them;
* the 20 % of test windows with the smallest r: their nearest training window in the kernel's
  metric among *all* training windows (not only the fitted ones), how far it lies per RBF input in
  training standard deviations, the lengthscales in the same unit, and how much its target differs;
* the raw held-out scale q95(|z|) / 1.96 of posture-region designs (each built with
  ``calibration.fold_with_gap``), beside the existing two and the scale the test would need:
  "radial" (the 20 % of windows farthest from the posture centre, standardised), "sides" (per
  position its lowest and its highest 20 %, each held out in turn: one-sided extrapolation along
  each joint), "blocks" (5 k-means regions of the standardised postures, each in turn),
  "features" (``edge_folds`` on every RBF input, not only the positions);
* variance rules that keep the means: the latent variance of the same GP with every RBF
  lengthscale capped at ``cap`` x the training range of its input ("range cap", cap 1 and 2) or
  only the inputs that follow a position's level ("posture cap", correlation > 0.99 with a
  position's newest sample), calibrated on the same held-out windows (scale q95 / 1.96 of the
  capped z, which may be below 1) and never below the default calibrated variance; coverage on the
  test;
* ``--fit-cap C``: the same kind refitted with its RBF lengthscales bounded above by C x the
  training range in the fit (L-BFGS-B box; the means change): nRMSE and coverage with the default
  calibration;
* ``--inregion``: the posture designs joining the calibration's max on the study's quick data
  (fitted on D_sin, scored on D_sin and D_trw, as ``bench/recal_inregion.py``).

    python bench/recal_posture.py --out DIR [--seed S] [--quick] [--beds arm3-tau2,...] [--kinds der,np] [--fit-cap 1]
    python bench/recal_posture.py --out DIR --inregion --seeds 0-4 --kinds der,np,pi,sp > inregion.jsonl

Writes DIR/posture.jsonl (one line per bed and kind), DIR/posture_<bed>.png (coverage and RMS
error / RMS std against the kernel distance, test and held-out) and prints a markdown summary.
"""

from __future__ import annotations

import copy
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from recal_distance import bed_parser, nn_distance  # noqa: E402  (options; nearest-neighbour distance)
from recal_inregion import seeds_arg  # noqa: E402

from dfsb import calibration as cal  # noqa: E402
from dfsb.evaluation import scoring_first_step  # noqa: E402
from dfsb.model import DynamicsModel  # noqa: E402
from dfsb.physics import PHYSICS_KINDS  # noqa: E402

SHARE = cal.HOLDOUT_SHARE


def rbf_of(gp):
    """The first RBF in the GP's kernel (the nonparametric part), or None."""
    return next((m for m in gp.kernel.modules() if hasattr(m, "log_lengthscale")), None)


def kernel_distance(rbf, A, B) -> np.ndarray:
    """Per row of A the Euclidean distance to the nearest row of B in the RBF's scaled inputs."""
    with torch.no_grad():
        a, b = rbf._scaled(A).numpy(), rbf._scaled(B).numpy()
    return nn_distance(a, b, np.ones(a.shape[1])) * math.sqrt(a.shape[1])


def raw_scale(z) -> float:
    z = np.asarray(z)
    return cal.scale_from_z(z[np.isfinite(z)])


def coverage(err, var) -> float:
    return float(np.mean(np.abs(err) <= 2.0 * np.sqrt(var)))


def posture_designs(X: np.ndarray, origin, newest, span, features: np.ndarray | None) -> dict:
    """The posture-region fold designs (module docstring), each a list of (held, cond)."""
    Q = X[:, newest]
    Qs = (Q - Q.mean(0)) / np.where(Q.std(0) > 0, Q.std(0), 1.0)
    n, n_held = len(X), int(math.ceil(SHARE * len(X)))
    out = {"radial": [cal.fold_with_gap(np.argsort(-(Qs ** 2).sum(1), kind="stable")[:n_held], origin, span)]}
    sides = []
    for j in range(Q.shape[1]):
        order = np.argsort(Q[:, j], kind="stable")
        sides += [cal.fold_with_gap(order[:n_held], origin, span),
                  cal.fold_with_gap(order[-n_held:], origin, span)]
    out["sides"] = sides
    rng = np.random.default_rng(0)            # k-means (Lloyd, 50 sweeps), 5 regions
    centres = Qs[rng.choice(n, 5, replace=False)]
    for _ in range(50):
        label = np.argmin(((Qs[:, None] - centres[None]) ** 2).sum(-1), axis=1)
        centres = np.array([Qs[label == k].mean(0) if np.any(label == k) else centres[k] for k in range(5)])
    out["blocks"] = [cal.fold_with_gap(np.flatnonzero(label == k), origin, span) for k in range(5)]
    if features is not None:
        out["features"] = cal.edge_folds(features, origin, range(features.shape[1]), span)[0]
    return {k: [f for f in v if len(f[0]) >= cal.MIN_WINDOWS and len(f[1]) >= cal.MIN_WINDOWS]
            for k, v in out.items()}


def capped(gp, rbf, cap: float, dims) -> "object":
    """A copy of ``gp`` whose RBF lengthscales in ``dims`` are at most ``cap`` x the training
    range of their input (the same data, noise, output scale; the caller's means are kept)."""
    sub = copy.deepcopy(gp)
    r = rbf_of(sub)
    with torch.no_grad():
        F = rbf.inputs(gp.X)
        top = ((F.max(0).values - F.min(0).values).clamp(min=1e-12) * cap).log()
        ls = r.log_lengthscale.clone()
        ls[dims] = torch.minimum(ls[dims], top[dims])
        r.log_lengthscale.copy_(ls)
    sub._cache = None
    return sub


def held_latent(gp, folds) -> np.ndarray:
    """The latent variance at every held-out window of ``folds`` (pooled, in fold order)."""
    out = []
    with torch.no_grad():
        for held, cond in folds:
            _, lat = gp.conditioned_on(cond).predict(gp.X[torch.as_tensor(held, dtype=torch.long)])
            out.append(lat.numpy())
    return np.concatenate(out) if out else np.zeros(0)


def bins(d, err, var, k: int = 5) -> list[dict]:
    edges = np.quantile(d, np.linspace(0, 1, k + 1))
    rows = []
    for a, b in zip(edges[:-1], edges[1:]):
        s = (d >= a) & (d <= b)
        rows.append({"lo": float(a), "hi": float(b), "n": int(s.sum()), "coverage": coverage(err[s], var[s]),
                     "rms_ratio": float(np.sqrt(np.mean(err[s] ** 2) / np.mean(var[s])))})
    return rows


def fit_capped_bounds(model, cap: float) -> None:
    """Bound the RBF log-lengthscales of ``model.gp``'s next fit above by log(cap x range)."""
    gp = model.gp
    plain = type(gp)._bounds

    def bounds():
        b = plain(gp)
        i = 0
        for name, p in gp.named_parameters():
            if name.endswith("log_lengthscale"):
                mod = gp.get_submodule(name.rsplit(".", 1)[0])
                with torch.no_grad():
                    F = mod.inputs(gp.X)
                top = ((F.max(0).values - F.min(0).values).clamp(min=1e-12) * cap).log().numpy()
                for j in range(p.numel()):
                    b[i + j] = (b[i + j][0], min(b[i + j][1], float(top[j])))
            i += p.numel()
        return b
    gp._bounds = bounds


def design_scales(model, train, max_points) -> tuple[dict, dict, dict]:
    """The fitted ``model``'s held-out designs: {name: raw scale} of the calibration's two and the
    posture-region ones, the two base designs' folds, and per posture design (and "all") the
    scale c = max(the default c, design) it would give joining the calibration's max."""
    gp = model.gp
    w = model.windows(train, max_points=max_points)
    origin, span = w.origin, model.spec.first_step + 2
    newest = [model.layout[p].start for p in model.spec.positions]
    X, rbf = gp.X.numpy(), rbf_of(gp)
    base = {"recording": cal.holdout_folds(origin, span)[0],
            "edge": cal.edge_folds(X, origin, newest, span)[0]}
    with torch.no_grad():
        F = rbf.inputs(gp.X).numpy() if rbf is not None else None
        designs = {**base, **posture_designs(X, origin, newest, span, F)}
        scales = {k: raw_scale(cal.held_out_z(gp, f)) for k, f in designs.items() if f}
    c = model.calibration.scale
    joined = {k: max(c, v) for k, v in scales.items() if k not in base}
    joined["all"] = max([c, *joined.values()])
    return scales, base, joined


def test_errors(model, traj) -> tuple[np.ndarray, np.ndarray, np.ndarray, torch.Tensor, np.ndarray]:
    """(error, latent, noise-included variance with c = 1, windows X, targets) on ``traj``'s
    scored windows (as ``dfsb evaluate``)."""
    wt = model.windows([traj], max_points=None)
    keep = wt.origin[:, 1] >= scoring_first_step(model)
    Xt, yt = model.prepare(wt.X[keep]), wt.y[keep]
    with torch.no_grad():
        mean, lat = (a.numpy() for a in model.gp.predict(Xt))
    noise = model.gp.noise_var * float(model.gp.y_scale) ** 2
    return yt - mean, lat, lat + noise, Xt, yt


def study(bed, kind, max_points, max_iter, seed, fit_cap) -> tuple[dict, dict]:
    t0 = time.perf_counter()
    model = DynamicsModel.create(kind, bed.spec, bed.dt, physics=bed.physics if kind in PHYSICS_KINDS else None,
                                 periodic=bed.periodic)
    model.fit(bed.train, max_points=max_points, max_iter=max_iter, seed=seed)
    gp, rbf = model.gp, rbf_of(model.gp)
    newest = [model.layout[p].start for p in model.spec.positions]
    err, lat, var, Xt, yt = test_errors(model, bed.test)
    noise = gp.noise_var * float(gp.y_scale) ** 2
    c = model.calibration.scale
    X = gp.X.numpy()
    out = {"bed": bed.name, "kind": kind, "n": int(len(yt)), "c": c,
           "coverage_c1": coverage(err, var), "coverage_scale": coverage(err, c * c * var),
           "test_needs": raw_scale(err / np.sqrt(var))}
    out["designs"], base, joined = design_scales(model, bed.train, max_points)
    out["designs_joined"] = {k: {"c": v, "coverage": coverage(err, v * v * var)} for k, v in joined.items()}
    with torch.no_grad():
        F = rbf.inputs(gp.X).numpy() if rbf is not None else None
    figure = {}
    if rbf is not None:
        d_k = kernel_distance(rbf, Xt, gp.X)
        Qt = Xt.numpy()[:, newest]
        d_q = nn_distance(Qt, X[:, newest], np.ones(len(newest))) * math.sqrt(len(newest))
        folds = base["recording"] + base["edge"]
        with torch.no_grad():
            zh, rh = cal.held_out_z(gp, folds, with_ratio=True)
        dh = np.concatenate([kernel_distance(rbf, gp.X[torch.as_tensor(h)], gp.X[torch.as_tensor(cc)])
                             for h, cc in folds])
        out["by_d_kernel"] = bins(d_k, err, var)
        out["by_d_posture"] = bins(d_q, err, var)
        out["held_by_d_kernel"] = bins(dh, zh, np.ones_like(zh))
        out["d_kernel_median"] = {"test": float(np.median(d_k)), "held": float(np.median(dh))}
        out["r_median"] = {"test": float(np.median(lat / noise)), "held": float(np.median(rh))}
        figure = {"test": out["by_d_kernel"], "held": out["held_by_d_kernel"]}
        # the near windows (smallest r): their kernel-nearest training window among all windows
        wa = model.windows(bed.train, max_points=None)
        Xa = model.prepare(wa.X)
        low = np.flatnonzero(lat / noise <= np.quantile(lat / noise, 0.2))
        with torch.no_grad():
            a, b = rbf._scaled(Xt[low]), rbf._scaled(Xa)
            j = torch.cat([torch.cdist(q, b).min(1).indices for q in torch.split(a, 1024)]).numpy()
            Fl, Fa = rbf.inputs(Xt[low]).numpy(), rbf.inputs(Xa[j]).numpy()
            sd = np.where(F.std(0) > 0, F.std(0), 1.0)
            ls = rbf.log_lengthscale.exp().numpy()
        out["near"] = {"n": int(len(low)), "rms_err": float(np.sqrt(np.mean(err[low] ** 2))),
                       "noise_sd": math.sqrt(noise),
                       "rms_target_vs_nn": float(np.sqrt(np.mean((yt[low] - wa.y[j]) ** 2))),
                       "diff_in_sd": np.round(np.median(np.abs(Fl - Fa) / sd, axis=0), 3).tolist(),
                       "lengthscale_in_sd": np.round(ls / sd, 3).tolist()}
        posture = [d for d in range(F.shape[1])
                   if max(abs(np.corrcoef(F[:, d], X[:, q])[0, 1]) for q in newest) > 0.99]
        out["posture_dims"] = posture
        zh0, rh0 = zh, rh
        for name, cap, dims in (("range_cap1", 1.0, list(range(F.shape[1]))),
                                ("range_cap2", 2.0, list(range(F.shape[1]))),
                                ("posture_cap1", 1.0, posture)):
            if not dims:
                continue
            g = capped(gp, rbf, cap, dims)
            with torch.no_grad():
                _, lc = (v.numpy() for v in g.predict(Xt))
            zc = zh0 * np.sqrt((rh0 * noise + noise) / (held_latent(g, folds) + noise))
            cc = raw_scale(zc)
            out[name] = {"c": cc, "coverage": coverage(err, np.maximum(c * c * var, cc * cc * (lc + noise))),
                         "coverage_uncalibrated": coverage(err, lc + noise)}
    if fit_cap:
        m2 = DynamicsModel.create(kind, bed.spec, bed.dt, physics=bed.physics if kind in PHYSICS_KINDS else None,
                                  periodic=bed.periodic)
        fit_capped_bounds(m2, fit_cap)
        m2.fit(bed.train, max_points=max_points, max_iter=max_iter, seed=seed)
        e2, _, v2, _, _ = test_errors(m2, bed.test)
        c2 = m2.calibration.scale
        out["fit_cap"] = {"cap": fit_cap, "coverage": coverage(e2, c2 * c2 * v2), "c": c2,
                          "nrmse": float(np.sqrt(np.mean(e2 ** 2)) / np.std(yt)),
                          "nrmse_default": float(np.sqrt(np.mean(err ** 2)) / np.std(yt))}
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out, figure


def inregion_fits(seeds, kinds):
    """(seed, kind, the study's quick data of the seed, its settings, the kind fitted on D_sin as
    ``bench/recal_inregion.py`` fits it), per seed and kind (also ``bench/range_guard.py``)."""
    from dfsb import experiments as ex
    from dfsb.plant import standard_datasets
    settings = ex.StudySettings.for_mode(quick=True)
    for seed in seeds:
        data = standard_datasets(seed, quick=True)
        for kind in kinds:
            yield seed, kind, data, settings, ex.fit_model(kind, [data["train"]], data["train"].dt,
                                                           settings, seed, lags=10)


def inregion(seeds, kinds) -> list[dict]:
    """The in-region check of the posture designs joining the max: the study's quick data per
    seed, each kind fitted on D_sin (as ``bench/recal_inregion.py``), coverage on D_sin and D_trw
    with the default c and with each joined c."""
    rows = []
    for seed, kind, data, settings, model in inregion_fits(seeds, kinds):
        scales, _, joined = design_scales(model, [data["train"]], settings.max_points)
        c = model.calibration.scale
        for name in ("D_sin", "D_trw"):
            err, _, var, _, _ = test_errors(model, data[name])
            rows.append({"seed": seed, "kind": kind, "test": name, "c": c, "designs": scales,
                         "coverage_scale": coverage(err, c * c * var),
                         "designs_joined": {k: {"c": v, "coverage": coverage(err, v * v * var)}
                                            for k, v in joined.items()}})
            print(json.dumps(rows[-1]), flush=True)
    return rows


def plot(bed: str, figures: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for kind, f in figures.items():
        for key, style in (("test", "o-"), ("held", "s--")):
            d = [0.5 * (b["lo"] + b["hi"]) for b in f[key]]
            line, = axes[0].plot(d, [b["coverage"] for b in f[key]], style, ms=4, label=f"{kind} {key}")
            axes[1].plot(d, [b["rms_ratio"] for b in f[key]], style, ms=4, color=line.get_color())
    axes[0].axhspan(0.90, 0.98, color="0.9")
    axes[0].set_ylabel("2-sigma coverage (c = 1)")
    axes[1].axhline(1.0, color="k", lw=0.8)
    axes[1].set_ylabel("RMS error / RMS std")
    for ax in axes:
        ax.set_xscale("log")
        ax.set_xlabel("distance to the nearest training window\n(RBF lengthscale units), quintile bins")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{bed}: test windows vs the held-out designs' windows", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def summary(rows: list[dict]) -> str:
    names = ["recording", "edge", "radial", "sides", "blocks", "features"]
    lines = ["| bed | kind | scale: cov | test needs | " + " | ".join(names) + " | all joined: c · cov" +
             " | range cap 1: c · cov | cap 2: c · cov | posture cap 1: c · cov | fit cap: nRMSE (default) · cov |",
             "| --- " * (10 + len(names)) + "|"]
    for r in rows:
        def cell(k):
            return f"{r[k]['c']:.2f} · {r[k]['coverage']:.3f}" if k in r else ""
        fc = r.get("fit_cap")
        lines.append(f"| {r['bed']} | {r['kind']} | {r['coverage_scale']:.3f} | {r['test_needs']:.2f} | "
                     + " | ".join(f"{r['designs'][k]:.2f}" if k in r["designs"] else "" for k in names)
                     + f" | {r['designs_joined']['all']['c']:.2f} · {r['designs_joined']['all']['coverage']:.3f}"
                     + f" | {cell('range_cap1')} | {cell('range_cap2')} | {cell('posture_cap1')} | "
                     + (f"{fc['nrmse']:.3f} ({fc['nrmse_default']:.3f}) · {fc['coverage']:.3f}" if fc else "") + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = bed_parser(__doc__.splitlines()[0], "der,np")
    ap.add_argument("--fit-cap", type=float, default=None, metavar="C")
    ap.add_argument("--inregion", action="store_true",
                    help="the in-region check (study's quick data) of the joined designs; JSON lines")
    ap.add_argument("--seeds", type=seeds_arg, default=[0], help="with --inregion")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.inregion:
        inregion(args.seeds, args.kinds.split(","))
        return 0
    from dfsb.testbeds import make_bed
    args.out.mkdir(parents=True, exist_ok=True)
    max_points, max_iter = (500, 80) if args.quick else (1000, 200)
    rows = []
    with open(args.out / "posture.jsonl", "w") as fh:
        for name in args.beds.split(","):
            bed = make_bed(name, seed=args.seed, quick=args.quick)
            figures = {}
            for kind in args.kinds.split(","):
                row, fig = study(bed, kind, max_points, max_iter, args.seed, args.fit_cap)
                rows.append(row)
                if fig:
                    figures[kind] = fig
                fh.write(json.dumps(row) + "\n")
                fh.flush()
                print(f"{name} {kind}: {row['seconds']} s", file=sys.stderr, flush=True)
            if figures:
                plot(name, figures, args.out / f"posture_{name}.png")
    print(summary(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
