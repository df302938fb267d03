"""Speed of one marginal-likelihood + gradient evaluation of the exact GP (issue 7).

Model: the Furuta SP kernel (derivative-free PI kernel of src/dfsb/furuta.toml + RBF on the
structured-R features of both histories), M = 10 lags, 22 inputs, on synthetic random-walk
alpha/theta histories; hyperparameters at the data-based start. Timed in one process, medians:

  dfsb_s       ExactGP.nll_and_grad (the training path: trace formula, closed-form gradients)
  bound_s      Cholesky + cholesky_inverse of an n x n SPD matrix (the dense-algebra bound)
  autograd_s   ExactGP.nll().backward() (autograd through K and the Cholesky; the old path)
  gpytorch_s   GPyTorch exact GP, the same kernel as GPyTorch kernels, Cholesky forced
               (max_cholesky_size(10**9)): -mll(model(X), y) and backward
  predict_s    ExactGP.predict mean + variance at 1000 test points (factor cached), and
  predict_cold_s  the same from scratch (kernel matrix + Cholesky included)
  *_peak_mb    peak resident memory above the start of one call (freed heap trimmed first)

The timed calls are interleaved (one of each per round) so that all see the same load on a shared
machine. Both GP engines are checked to give the same NLL at the same hyperparameters. The last
stdout line is one JSON object. `--table FILE` adds this run's row to a Markdown table (rows with the same n and
threads are replaced).

    .venv/bin/python bench/gp_speed.py --n 2000 [--threads 1] [--json] [--table bench/gp_speed.md]
    .venv/bin/python bench/gp_speed.py --n 2000 --fit      # end-to-end ExactGP.fit instead
"""

from __future__ import annotations

import argparse
import copy
import ctypes
import functools
import gc
import json
import operator
import os
import platform
import re
import resource
import statistics
import sys
import time
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from dfsb.gp import ExactGP
from dfsb.physics import PhysicalModel, build_kernel

M = 10
LAYOUT = {"alpha": slice(0, M + 1), "theta": slice(M + 1, 2 * M + 2)}
DT = 0.01


# ----------------------------------------------------------------------------- data and model
def history_data(n: int, seed: int = 0, test: int = 1000):
    """Random-walk alpha/theta histories, newest first, and a Furuta-like target."""
    rng = np.random.default_rng(seed)
    T = n + test + M
    alpha = np.cumsum(rng.normal(0.0, 0.05, T))
    theta = np.cumsum(rng.normal(0.0, 0.05, T))
    idx = np.arange(M, T)[:, None] - np.arange(M + 1)[None, :]
    X = np.concatenate([alpha[idx], theta[idx]], 1)
    a, th = X[:, :M + 1], X[:, M + 1:]
    ad = (a[:, 0] - a[:, 1]) / DT
    add = (a[:, 0] - 2 * a[:, 1] + a[:, 2]) / DT**2
    y = (-1e-3 * add * np.cos(th[:, 0]) + 1e-3 * ad**2 * np.sin(2 * th[:, 0])
         + 0.05 * np.sin(th[:, 0]) + 0.02 * np.tanh(ad) + 0.01 * rng.normal(size=len(X)))
    return X[:n], y[:n], X[n:]


def dfsb_gp(X, y) -> ExactGP:
    physics = PhysicalModel.from_toml(resources.files("dfsb").joinpath("furuta.toml").read_text())
    kernel = build_kernel("sp", LAYOUT, ["alpha", "theta"], [], DT, physics=physics, lags=M)
    gp = ExactGP(kernel)
    gp.set_data(X, y)
    kernel.init_from_data(gp.X)
    return gp


def gpytorch_model(gp: ExactGP):
    """The same kernel as GPyTorch kernels, with the hyperparameters of `gp` copied in.

    Sum/Product -> GPyTorch sums/products, Poly -> a custom diagonal-Sigma polynomial kernel,
    RBF -> ScaleKernel(RBFKernel(ARD)). Each kernel reads its own columns of z, the features of
    (copies of) dfsb's input maps, computed in `forward` (the structured R has trainable
    parameters, so it belongs to the model and is differentiated by GPyTorch's backward too).
    """
    import gpytorch

    from dfsb.kernels import RBF, Poly, Product, Sum

    class DiagPoly(gpytorch.kernels.Kernel):
        """(x^T diag(sigma) x')^p, sigma = exp(log_sigma)."""

        def __init__(self, dims, degree, log_sigma):
            super().__init__(active_dims=torch.as_tensor(dims))
            self.degree = degree
            self.register_parameter("log_sigma", torch.nn.Parameter(log_sigma.detach().clone()))

        def forward(self, x1, x2, diag=False, **params):
            s = self.log_sigma.exp()
            if diag:
                return ((x1 * x2) * s).sum(-1) ** self.degree
            return ((x1 * s) @ x2.transpose(-1, -2)) ** self.degree

    maps: list[torch.nn.Module] = []

    def columns(inputs):
        start = sum(m.out_dim for m in maps)
        maps.append(copy.deepcopy(inputs))
        return list(range(start, start + inputs.out_dim))

    def convert(k):
        if isinstance(k, Sum):
            return functools.reduce(operator.add, [convert(p) for p in k.parts])
        if isinstance(k, Product):
            return functools.reduce(operator.mul, [convert(p) for p in k.parts])
        if isinstance(k, Poly):
            return DiagPoly(columns(k.inputs), k.degree, k.log_sigma)
        if isinstance(k, RBF):
            r = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(
                ard_num_dims=k.inputs.out_dim, active_dims=torch.as_tensor(columns(k.inputs))))
            r.outputscale = (2 * k.log_outputscale).detach().exp()
            r.base_kernel.lengthscale = k.log_lengthscale.detach().exp()[None, :]
            return r
        raise TypeError(f"no GPyTorch counterpart for {type(k).__name__}")

    covar = convert(gp.kernel)

    class Model(gpytorch.models.ExactGP):
        def __init__(self, x, y, likelihood):
            super().__init__(x, y, likelihood)
            self.mean = gpytorch.means.ZeroMean()
            self.covar = covar
            self.maps = torch.nn.ModuleList(maps)

        def forward(self, x):
            z = torch.cat([m(x) for m in self.maps], 1)
            return gpytorch.distributions.MultivariateNormal(self.mean(z), self.covar(z))

    likelihood = gpytorch.likelihoods.GaussianLikelihood()
    likelihood.noise = gp.log_noise.detach().exp()
    model = Model(gp.X, gp.y, likelihood).double()
    return model, likelihood, gpytorch


# ----------------------------------------------------------------------------- measurement
def _hwm_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024
    return 0.0


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _trim() -> None:
    """Return freed heap memory to the OS (glibc), so that RSS peaks measure the next section."""
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def peak_mb(fn) -> float | None:
    """Peak resident memory above the start of one call of fn (None where it cannot be read)."""
    _trim()
    start = _rss_mb()
    if not _reset_peak():
        fn()
        return None
    fn()
    return max(0.0, _hwm_mb() - start)


def interleaved(fns: dict, rounds: dict) -> dict:
    """Median wall seconds of each function, timed round-robin (one call of each per round, for
    `rounds[name]` rounds), so that all see the same load on a shared machine."""
    times = {name: [] for name in fns}
    for r in range(max(rounds.values())):
        for name, fn in fns.items():
            if r < rounds[name]:
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(t) for name, t in times.items()}


def run(n: int, repeats: int, slow_repeats: int, with_gpytorch: bool, with_autograd: bool):
    X, y, Xs = history_data(n)
    gp = dfsb_gp(X, y)
    out = {"n": n, "threads": torch.get_num_threads(), "torch": torch.__version__,
           "cpu": _cpu_name(), "cores": os.cpu_count(), "load": os.getloadavg()[0]}
    buffer = torch.empty(n, n, dtype=torch.float64)
    fns, rounds = {}, {}

    def dfsb_eval():
        gp.zero_grad(set_to_none=True)
        return gp.nll_and_grad(buffer)
    gc.collect()
    nll = float(dfsb_eval())
    grad = torch.cat([p.grad.reshape(-1) for p in gp.parameters()])
    out["nll"] = nll
    out["dfsb_peak_mb"] = peak_mb(lambda: gp.nll_and_grad())     # its n x n buffer included
    fns["dfsb"], rounds["dfsb"] = dfsb_eval, repeats

    S = torch.randn(n, n, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    S = S @ S.T / n + torch.eye(n, dtype=torch.float64)

    def bound():
        torch.cholesky_inverse(torch.linalg.cholesky(S))
    out["bound_peak_mb"] = peak_mb(bound)
    fns["bound"], rounds["bound"] = bound, repeats

    out["autograd_s"] = None
    if with_autograd:
        def autograd_eval():
            gp.zero_grad(set_to_none=True)
            loss = gp.nll()
            loss.backward()
            return loss
        out["autograd_peak_mb"] = peak_mb(autograd_eval)
        ref_grad = torch.cat([p.grad.reshape(-1) for p in gp.parameters()])
        out["autograd_nll_diff"] = abs(float(gp.nll().detach()) - nll)
        out["autograd_grad_rel"] = float((ref_grad - grad).norm() / ref_grad.norm())
        fns["autograd"], rounds["autograd"] = autograd_eval, slow_repeats

    out["gpytorch_s"] = None
    gpytorch_predict = None
    if with_gpytorch:
        try:
            model, likelihood, gpytorch = gpytorch_model(gp)
        except ImportError:
            print("GPyTorch is not installed (pip install -e '.[bench]'): gpytorch_s is null")
        else:
            out["gpytorch"] = gpytorch.__version__
            mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
            Zs = torch.as_tensor(Xs)

            def gpytorch_eval():
                model.train()
                likelihood.train()
                model.zero_grad(set_to_none=True)
                with gpytorch.settings.max_cholesky_size(10**9):
                    loss = -mll(model(gp.X), gp.y)
                loss.backward()
                return loss

            def gpytorch_predict():
                model.train()
                model.eval()                      # drops the cached prediction strategy
                likelihood.eval()
                with torch.no_grad(), gpytorch.settings.max_cholesky_size(10**9), \
                        gpytorch.settings.skip_posterior_variances(False):
                    f = model(Zs)
                    f.mean, f.variance
            out["gpytorch_peak_mb"] = peak_mb(gpytorch_eval)
            out["gpytorch_nll_diff"] = abs(float(gpytorch_eval().detach()) - nll)
            fns["gpytorch"], rounds["gpytorch"] = gpytorch_eval, slow_repeats

    medians = interleaved(fns, rounds)
    out.update({f"{name}_s": t for name, t in medians.items()})
    del S

    # prediction: mean + variance at 1000 test points, with the factor cached, and from scratch
    gp.predict(Xs)
    out["predict_peak_mb"] = peak_mb(lambda: gp.predict(Xs))

    def predict_cold():
        gp._cache = None
        gp.predict(Xs)
    pred = {"predict": lambda: gp.predict(Xs), "predict_cold": predict_cold}
    pred_rounds = {"predict": repeats, "predict_cold": max(1, slow_repeats)}
    if gpytorch_predict is not None:
        pred["gpytorch_predict_cold"] = gpytorch_predict
        pred_rounds["gpytorch_predict_cold"] = max(1, slow_repeats)
    out.update({f"{name}_s": t for name, t in interleaved(pred, pred_rounds).items()})
    gp._cache = None

    out["dfsb_over_bound"] = out["dfsb_s"] / out["bound_s"]
    out["gpytorch_over_dfsb"] = out["gpytorch_s"] / out["dfsb_s"] if out["gpytorch_s"] else None
    out["autograd_over_dfsb"] = out["autograd_s"] / out["dfsb_s"] if out["autograd_s"] else None
    return out


def run_fit(n: int, max_iter: int):
    """End-to-end ExactGP.fit (L-BFGS-B from the data-based start) on the same data and model.

    Uses only `fit`, so the same script times older dfsb versions too (PYTHONPATH=old/src)."""
    X, y, _ = history_data(n)
    gp = dfsb_gp(X, y)
    t0 = time.perf_counter()
    report = gp.fit(X, y, max_iter=max_iter)
    seconds = time.perf_counter() - t0
    return {"n": n, "threads": torch.get_num_threads(), "fit_s": seconds,
            "fit_evals": report.evaluations, "fit_nll": report.nll,
            "fit_s_per_eval": seconds / max(1, report.evaluations), "fit_message": report.message}


# ----------------------------------------------------------------------------- report
COLUMNS = [("n", "n", "{}"), ("threads", "threads", "{}"), ("load", "load", "{:.1f}"),
           ("dfsb_s", "dfsb s", "{:.3f}"),
           ("bound_s", "bound s", "{:.3f}"), ("dfsb_over_bound", "dfsb/bound", "{:.2f}"),
           ("gpytorch_s", "GPyTorch s", "{:.3f}"), ("gpytorch_over_dfsb", "GPyTorch/dfsb", "{:.1f}"),
           ("autograd_s", "autograd s", "{:.3f}"), ("autograd_over_dfsb", "autograd/dfsb", "{:.1f}"),
           ("predict_s", "predict s", "{:.3f}"), ("predict_cold_s", "predict cold s", "{:.3f}"),
           ("gpytorch_predict_cold_s", "GPyTorch predict cold s", "{:.3f}"),
           ("dfsb_peak_mb", "dfsb peak MB", "{:.0f}"), ("autograd_peak_mb", "autograd peak MB", "{:.0f}"),
           ("gpytorch_peak_mb", "GPyTorch peak MB", "{:.0f}")]


def write_table(path: Path, row: dict) -> None:
    rows = []
    if path.exists():
        m = re.search(r"<!-- rows: (.*) -->", path.read_text())
        if m:
            rows = json.loads(m.group(1))
    rows = [r for r in rows if (r["n"], r["threads"]) != (row["n"], row["threads"])] + [row]
    rows.sort(key=lambda r: (r["threads"], r["n"]))

    def cell(r, key, fmt):
        v = r.get(key)
        return "-" if v is None else fmt.format(v)
    lines = [
        "# Exact GP: one marginal likelihood + gradient (bench/gp_speed.py)",
        "",
        "Furuta SP kernel (derivative-free PI + RBF on structured-R features), M = 10, 22 inputs,",
        "synthetic random-walk histories, float64. Median wall seconds; `bound` = Cholesky +",
        "cholesky_inverse of an n x n SPD matrix; GPyTorch with Cholesky forced; `autograd` = the",
        "old path (autograd through K and the Cholesky); predict = mean + variance at 1000 points.",
        f"Machine: {row.get('cpu')}, {row.get('cores')} cores, torch {row.get('torch')}"
        + (f", GPyTorch {row['gpytorch']}" if row.get("gpytorch") else "") + ".",
        "`load`: the 1-minute load average when the run started (other processes on the machine;",
        "with load above the core count, 2-thread timings suffer most). Peak MB: resident memory",
        "above the start of one call. Regenerate with `make bench`.",
        "",
        "| " + " | ".join(h for _, h, _ in COLUMNS) + " |",
        "|" + "|".join("---:" for _ in COLUMNS) + "|",
    ]
    lines += ["| " + " | ".join(cell(r, k, f) for k, _, f in COLUMNS) + " |" for r in rows]
    lines += ["", f"<!-- rows: {json.dumps(rows)} -->", ""]
    path.write_text("\n".join(lines))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls of the fast paths")
    ap.add_argument("--slow-repeats", type=int, default=3, help="timed calls of GPyTorch/autograd")
    ap.add_argument("--no-gpytorch", action="store_true")
    ap.add_argument("--no-autograd", action="store_true")
    ap.add_argument("--json", action="store_true", help="print the JSON result only")
    ap.add_argument("--table", type=Path, default=None, help="add this run to a Markdown table")
    ap.add_argument("--fit", action="store_true", help="time ExactGP.fit end to end instead")
    ap.add_argument("--max-iter", type=int, default=200, help="L-BFGS iterations of --fit")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.fit:
        out = run_fit(args.n, args.max_iter)
        print(json.dumps(out))
        return 0
    out = run(args.n, args.repeats, args.slow_repeats, not args.no_gpytorch, not args.no_autograd)
    if not args.json:
        for k, v in out.items():
            print(f"{k:26s} {v:.4g}" if isinstance(v, float) else f"{k:26s} {v}")
    if args.table:
        write_table(args.table, out)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
