"""Held-out calibration of the predictive std (dfsb.calibration, issue 11 item 5): on synthetic
data where the truth is known (a deliberately underestimated noise gets c ~ the true std ratio
and ~95 % coverage on fresh data; a well-specified GP gets c ~ 1), held-out windows that share no
sample with the conditioning set, conditioning against hand numpy GP algebra, the model file,
and `dfsb evaluate --json` / `dfsb info --json`."""

import copy
import json
import math

import numpy as np
import pytest
import torch

from dfsb import calibration as cal
from dfsb.cli import main
from dfsb.data import Trajectory, WindowSpec, make_windows, save_trajectory
from dfsb.evaluation import one_step_scores, scoring_first_step
from dfsb.gp import ExactGP
from dfsb.kernels import RBF, Block
from dfsb.metrics import coverage
from dfsb.model import DynamicsModel
from dfsb.physics import PhysicalModel, build_kernel

NOISE = 0.3


def sine_data(n, seed):
    """y = sin(3 x) + N(0, NOISE^2), x ~ U(-2, 2) iid in time order."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-2, 2, size=(n, 1))
    return x, np.sin(3 * x[:, 0]) + NOISE * rng.normal(size=n)


def fitted_gp(n=300, seed=0):
    X, y = sine_data(n, seed)
    gp = ExactGP(RBF(Block("x", {"x": slice(0, 1)})))
    gp.fit(X, y, max_iter=60)
    return gp, X, y


def one_recording(n):
    return np.stack([np.zeros(n, dtype=np.int64), np.arange(n)], 1)


@pytest.fixture(scope="module")
def gp1000():
    return fitted_gp(n=1000)[0]


def test_a_well_specified_gp_keeps_its_variance(gp1000):
    gp = gp1000
    c = cal.calibrate(gp, one_recording(1000), span=1)      # no columns: the recording design only
    f = c.by_fold["recording"]
    assert list(c.by_fold) == ["recording"] and c.n == 200 and c.folds.startswith("last 20%")
    assert 0.9 < f["z_rms"] < 1.1, c       # sd of rms(z) for 200 standard normals: 5 %
    assert 0.7 < c.raw < 1.3, c            # sd of their |z| 95 % quantile / 1.96: 13 %
    assert c.scale == max(1.0, c.raw) and c.scale < 1.3
    assert 0.9 < f["coverage_2sigma"] <= 1.0


@pytest.mark.parametrize("ratio", [2.0, 3.0])
def test_an_underestimated_noise_gets_the_true_std_ratio_and_honest_coverage(gp1000, ratio):
    gp = copy.deepcopy(gp1000)
    with torch.no_grad():   # the model believes the noise std is `ratio` times smaller than it is
        gp.log_noise.copy_(math.log(NOISE ** 2 / ratio ** 2) - 2 * torch.log(gp.y_scale))
    gp._cache = None
    c = cal.calibrate(gp, one_recording(1000), span=1)
    Xf, yf = sine_data(20000, seed=7)      # fresh data from the same process
    mean, latent = gp.predict(torch.as_tensor(Xf))
    var = latent.numpy() + gp.noise_var * float(gp.y_scale) ** 2
    z = (yf - mean.numpy()) / np.sqrt(var)
    # the true ratio: what the model's std must be multiplied by to hold 95 % of fresh errors
    # (about `ratio`: the mean of 1000 windows is precise; the smaller noise lets it follow
    # the training noise a little)
    true_ratio = np.quantile(np.abs(z), 0.95) / 1.96
    assert 0.95 * ratio < true_ratio < 1.2 * ratio
    assert abs(c.scale / true_ratio - 1) < 0.15, (c.scale, true_ratio)
    assert coverage(mean.numpy(), var, yf) < 0.7
    assert 0.92 <= coverage(mean.numpy(), c.scale ** 2 * var, yf) <= 0.98


def test_rules_quantile_and_rms_on_known_z():
    z = np.random.default_rng(0).normal(size=200_000) * 1.7
    assert cal.scale_from_z(z) == pytest.approx(1.7, rel=0.01)
    assert cal.scale_from_z(z, "rms") == pytest.approx(1.7, rel=0.01)
    z[:1000] = 1e3     # 0.5 % outliers: rms explodes, the 95 % quantile barely moves
    assert cal.scale_from_z(z) == pytest.approx(1.7, rel=0.03)
    assert cal.scale_from_z(z, "rms") > 40
    with pytest.raises(ValueError):
        cal.scale_from_z(z, "mean")


@pytest.mark.parametrize("task", ["forward", "inverse"])
def test_held_out_windows_share_no_sample_with_the_conditioning_windows(task):
    # every column holds its sample index, so a window's values say which samples it reads
    n = 400
    tr = [Trajectory(t=np.arange(n) * 0.01, columns={"q": np.arange(n, dtype=float) + 1000 * f,
                                                     "u": np.arange(n, dtype=float) + 1000 * f},
                     source=f"r{f}") for f in range(2)]
    spec = WindowSpec(task=task, target="u" if task == "inverse" else "q", positions=("q",),
                      inputs=("u",) if task == "forward" else (), lags=4, input_lags=2)
    for files in (tr[:1], tr):
        w = make_windows(files, spec, max_points=250)
        samples = [set(row) | {1000 * f + k + 1, 1000 * f + k}       # + the target's samples
                   for row, (f, k) in zip(w.X.tolist(), w.origin.tolist())]
        folds, how = cal.holdout_folds(w.origin, spec.first_step + 2)
        assert len(folds) == len(files), how
        held_all = np.concatenate([h for h, _ in folds])
        assert len(np.unique(held_all)) == len(held_all)      # each window held out once at most
        for held, cond in folds:
            read_held = set().union(*(samples[i] for i in held))
            read_cond = set().union(*(samples[i] for i in cond))
            assert not read_held & read_cond
            assert len(held) >= cal.MIN_WINDOWS and len(cond) >= cal.MIN_WINDOWS
        if len(files) == 1:   # the last fifth in time, and the gap is as small as allowed
            held, cond = folds[0]
            assert len(held) == math.ceil(0.2 * len(w.origin))
            assert w.origin[held, 1].min() - w.origin[cond, 1].max() <= spec.first_step + 2 + 2


def test_edge_fold_holds_out_the_most_outlying_windows_and_no_shared_sample():
    n = 600
    t = np.arange(n) * 0.01
    q = np.sin(2 * np.pi * 0.37 * t) + 0.3 * np.sin(2 * np.pi * 1.1 * t)
    tr = Trajectory(t=t, columns={"q": q, "idx": np.arange(n, dtype=float)}, source="r")
    spec = WindowSpec(task="forward", target="q", positions=("q", "idx"), lags=3)
    w = make_windows([tr], spec, max_points=None)
    span = spec.first_step + 2
    col = spec.layout["q"].start                       # the newest q of each window
    (held, cond), = cal.edge_folds(w.X, w.origin, [col], span)[0]
    assert len(held) == math.ceil(0.2 * len(w.X))
    dist = np.abs(np.argsort(np.argsort(w.X[:, col])) / (len(w.X) - 1) - 0.5)
    assert dist[held].min() >= dist[np.setdiff1d(np.arange(len(w.X)), held)].max()
    samples = [set(w.X[i, spec.layout["idx"]].astype(int)) | {int(k) + 1} for i, (_, k) in enumerate(w.origin)]
    read_held = set().union(*(samples[i] for i in held))
    assert not read_held & set().union(*(samples[i] for i in cond))
    # and cond keeps every window that shares no sample with a held-out one
    free = [i for i in range(len(w.X)) if i not in set(held) and not samples[i] & read_held]
    assert len(cond) == len(free)


def true_prior_draw(gp, rng, n: int = 200):
    """Set ``gp``'s data to a draw of its own prior (lengthscale 0.4, output scale 1, noise std
    0.1) at n sorted inputs on [-2, 2], the hyperparameters held at that prior in the standardised
    units of set_data: its posterior is then exact, extrapolation included. Returns the inputs."""
    x = np.sort(rng.uniform(-2, 2, size=(n, 1)), axis=0)
    with torch.no_grad():
        gp.kernel.log_lengthscale.fill_(math.log(0.4))
        gp.kernel.log_outputscale.fill_(0.0)
        K = gp.kernel(torch.as_tensor(x), torch.as_tensor(x)).numpy()
    y = np.linalg.cholesky(K + 1e-9 * np.eye(n)) @ rng.normal(size=n) + 0.1 * rng.normal(size=n)
    gp.set_data(x, y)
    with torch.no_grad():
        s = float(gp.y_scale)
        gp.kernel.log_outputscale.fill_(-math.log(s))
        gp.log_noise.fill_(math.log(0.01 / s ** 2))
        gp.y_mean.zero_()
        gp.y.copy_(torch.as_tensor(y) / s)
    gp._cache = None
    return x


def test_a_gp_with_the_true_prior_is_calibrated_at_the_region_edges_too():
    # f drawn from the GP prior the model uses: the posterior is exact, extrapolation included
    gp = ExactGP(RBF(Block("x", {"x": slice(0, 1)})))
    rng = np.random.default_rng(3)
    z = []
    for draw in range(100):
        x = true_prior_draw(gp, rng)
        folds, _ = cal.edge_folds(x, one_recording(200), [0], 1)
        z.append(cal.held_out_z(gp, folds))
    z = np.concatenate(z)
    assert 0.85 < cal.scale_from_z(z) < 1.15 and 0.85 < np.sqrt(np.mean(z * z)) < 1.15


def test_conditioning_is_the_gp_posterior_of_the_subset_with_the_fitted_hyperparameters():
    gp, X, _ = fitted_gp(n=120)
    idx = np.arange(0, 120, 3)
    sub = gp.conditioned_on(idx)
    Xs = torch.linspace(-2, 2, 25, dtype=torch.float64)[:, None]
    mean, var = sub.predict(Xs)
    with torch.no_grad():   # R&W 2.25-2.26 by hand, the fitted standardisation kept
        Xt = torch.as_tensor(X[idx])
        K = gp.kernel(Xt, Xt).numpy() + gp.noise_var * np.eye(len(idx))
        S = gp.kernel(Xs, Xt).numpy()
        d = gp.kernel.diag(Xs).numpy()
    ys = gp.y.numpy()[idx]
    m_np = S @ np.linalg.solve(K, ys) * float(gp.y_scale) + float(gp.y_mean)
    v_np = (d - np.einsum("ij,ji->i", S, np.linalg.solve(K, S.T))) * float(gp.y_scale) ** 2
    assert np.allclose(mean.numpy(), m_np, rtol=1e-8, atol=1e-10)
    assert np.allclose(var.numpy(), v_np, rtol=1e-6, atol=1e-12)
    full_mean, _ = gp.predict(Xs)          # the fitted GP itself is untouched
    again = gp.conditioned_on(np.arange(120)).predict(Xs)[0]
    assert torch.allclose(again, full_mean, rtol=1e-10, atol=1e-12)


PHYSICS = PhysicalModel.from_toml("""
target = "a"
[[term]]
factors = [{var = "b", fn = "sin"}]
[[term]]
factors = [{var = "a", order = 1}]
""")


@pytest.mark.parametrize("engine", ["two-stage", "sparse"])
def test_conditioning_on_every_window_reproduces_the_fitted_posterior(engine):
    layout = {"a": slice(0, 4), "b": slice(4, 8)}
    rng = np.random.default_rng(0)
    X = torch.as_tensor(rng.uniform(-1.5, 1.5, size=(150, 8)))
    y = 0.8 * torch.sin(X[:, 4]) + 0.4 * torch.cos(3 * X[:, 0]) + 0.02 * torch.randn(150, dtype=torch.float64)
    kernel = build_kernel("sp", layout, ["a", "b"], [], 1.0, physics=PHYSICS, lags=3)
    if engine == "sparse":
        from dfsb.sparse import SparseGP
        gp = SparseGP(kernel, m=30, center=False)
    else:
        gp = ExactGP(kernel, center=False)
        gp.sp_posterior = "residual"
    gp.fit(X, y, max_iter=30)
    assert engine == "sparse" or gp.two_stage
    Xs = X[:40] + 0.1
    m, v = gp.predict(Xs)
    m2, v2 = gp.conditioned_on(np.arange(150)).predict(Xs)
    assert torch.allclose(m, m2, rtol=1e-9, atol=1e-12) and torch.allclose(v, v2, rtol=1e-7, atol=1e-14)
    m3, _ = gp.conditioned_on(np.arange(100)).predict(Xs)   # fewer windows: another posterior
    assert not torch.allclose(m, m3)
    assert np.isfinite(cal.held_out_z(gp, [(np.arange(120, 150), np.arange(100))])).all()


def toy(n=500, seed=0, dt=0.01):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    f = np.sin(1.3 * t + rng.uniform(0, 6)) + 0.5 * np.sin(4.1 * t)
    q, v = np.zeros(n), 0.0
    for k in range(n - 1):
        v += (f[k] - 2 * v - 5 * q[k]) / 1.5 * dt
        q[k + 1] = q[k] + v * dt
    return Trajectory(t=t, columns={"q": q + 1e-4 * rng.normal(size=n), "f": f}, source=f"toy{seed}")


def test_fit_stores_the_scale_and_the_file_round_trips_it(tmp_path):
    spec = WindowSpec(task="inverse", target="f", positions=("q",), lags=4)
    model = DynamicsModel.create("np", spec, 0.01)
    model.fit([toy(seed=0), toy(seed=1)], max_points=200, max_iter=20)
    c = model.calibration
    assert c.by_fold["recording"]["how"] == "leave one recording out (2 of 2)"
    assert c.by_fold["recording"]["n"] == 200 and c.by_fold["edge"]["n"] == 40
    assert c.scale == max(1.0, c.by_fold["recording"]["raw"], c.by_fold["edge"]["raw"])
    model.config.extra["calibration"]["scale"] = 2.5      # a known c, as if measured
    model.save(tmp_path / "m.pt")
    back = DynamicsModel.load(tmp_path / "m.pt")
    assert back.calibration == model.calibration and back.calibration.scale == 2.5
    assert back.calibration.by_fold == model.calibration.by_fold
    X = model.windows([toy(seed=3)]).X
    m1, v1 = back.predictive(X)
    m0, v0 = back.predictive(X, calibrated=False)
    assert np.array_equal(m1, m0) and np.allclose(v1, 6.25 * v0, rtol=1e-12)
    del model.config.extra["calibration"]                 # a file written before calibration
    model.save(tmp_path / "old.pt")
    assert DynamicsModel.load(tmp_path / "old.pt").calibration.scale == 1.0
    cal_designs = cal.FOLD_DESIGNS
    try:      # the module setting chooses the designs at fit time
        cal.FOLD_DESIGNS = ("recording",)
        model.fit([toy(seed=0), toy(seed=1)], max_points=200, max_iter=20)
        assert list(model.calibration.by_fold) == ["recording"]
    finally:
        cal.FOLD_DESIGNS = cal_designs
    off = DynamicsModel.create("np", spec, 0.01)
    off.fit([toy(seed=0)], max_points=200, max_iter=20, calibrate=False)
    assert off.calibration.scale == 1.0 and off.calibration.n == 0


def test_evaluate_json_and_info_reflect_the_scale(tmp_path, capsys):
    train, test = tmp_path / "train.csv", tmp_path / "test.csv"
    save_trajectory(toy(seed=0), train)
    save_trajectory(toy(seed=5), test)
    path = tmp_path / "m.pt"
    assert main(["fit", "--data", str(train), "--task", "inverse", "--target", "f",
                 "--positions", "q", "--model", "np", "--lags", "4", "--max-points", "150",
                 "--max-iter", "15", "--quiet", "--out", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert info["calibration"]["by_fold"]["recording"]["how"].startswith("last 20%")
    assert info["calibration"]["by_fold"]["recording"]["n"] == 30
    model = DynamicsModel.load(path)
    model.config.extra["calibration"]["scale"] = 3.0
    model.save(path)
    assert main(["evaluate", "--model", str(path), "--data", str(test), "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    raw = one_step_scores(model, toy(seed=5), calibrated=False)
    assert res["calibration_scale"] == 3.0 and res["nrmse"] == raw["nrmse"]
    w = model.windows([toy(seed=5)], max_points=None)
    keep = w.origin[:, 1] >= scoring_first_step(model)
    mean, var = model.predictive(w.X[keep], calibrated=False)
    assert res["coverage_2sigma"] == pytest.approx(coverage(mean, 9.0 * var, w.y[keep]))
    assert res["coverage_2sigma"] >= raw["coverage_2sigma"]
    assert main(["info", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["calibration"]["scale"] == 3.0
    assert main(["predict", "--model", str(path), "--data", str(test), "--out", str(tmp_path / "p.csv")]) == 0
    capsys.readouterr()
    std = np.loadtxt(tmp_path / "p.csv", delimiter=",", skiprows=2)[:, 2]     # columns t, mean, std, f
    _, var_all = model.predictive(w.X, calibrated=False)
    assert np.allclose(std, 3.0 * np.sqrt(var_all), rtol=1e-6)
    assert main(["fit", "--data", str(train), "--task", "inverse", "--target", "f",
                 "--positions", "q", "--model", "np", "--lags", "4", "--max-points", "150",
                 "--max-iter", "15", "--quiet", "--out", str(path), "--no-calibration"]) == 0
    capsys.readouterr()
    assert main(["info", str(path)]) == 0
    assert "calibration none" in capsys.readouterr().out


# ------------------------------------------------------------------ the latent correction c(x)
def latent_z(n, alpha, rho, seed):
    """Held-out z whose true variance is alpha (1 + rho r) / (1 + r) at a latent / noise ratio r
    (log-uniform 0.01 .. 100): the noise part off by alpha, the latent part by alpha rho."""
    rng = np.random.default_rng(seed)
    r = np.exp(rng.uniform(np.log(0.01), np.log(100.0), size=n))
    return rng.normal(size=n) * np.sqrt(alpha * (1 + rho * r) / (1 + r)), r


@pytest.mark.parametrize("alpha, rho", [(1.0, 1.0), (1.0, 6.0), (2.0, 4.0), (1.5, 1.0)])
def test_latent_correction_recovers_the_two_parts_of_known_z(alpha, rho):
    z, r = latent_z(40_000, alpha, rho, seed=1)
    fit = cal.latent_correction(z, r)
    assert fit["n"] == 40_000
    assert fit["alpha"] == pytest.approx(alpha, rel=0.1)
    assert fit["rho"] == pytest.approx(rho, rel=0.25)
    # fresh z of the same law: 95 % within 1.96 c(r) in every decade of r, which no single scale
    # gives where rho != 1
    zf, rf = latent_z(40_000, alpha, rho, seed=2)
    c_lat = cal.Calibration(scale=1.0, raw=1.0, method="latent", latent=fit).scales(rf)
    c_one = max(1.0, cal.scale_from_z(z))
    for lo in (0.01, 1.0, 10.0):
        b = (rf >= lo) & (rf < 10 * lo)
        assert 0.93 < np.mean(np.abs(zf[b]) <= 1.96 * c_lat[b]) < 0.97
        if rho > 2:
            cov_one = np.mean(np.abs(zf[b]) <= 1.96 * c_one)
            assert cov_one > 0.975 if lo == 0.01 else (lo == 1.0 or cov_one < 0.93)


def test_latent_scales_never_go_below_the_single_scale_and_default_to_it():
    r = np.geomspace(1e-4, 1e4, 50)
    for latent in ({"alpha": 0.5, "rho": 1.0, "n": 100}, {"alpha": 1.2, "rho": 8.0, "n": 100}):
        c = cal.Calibration(scale=1.3, raw=1.3, method="latent", latent=latent)
        s = c.scales(r)
        assert s.shape == r.shape and np.all(s >= 1.3) and np.all(np.diff(s) >= -1e-12)
        want = np.maximum(1.3, np.sqrt(latent["alpha"] * (1 + latent["rho"] * r) / (1 + r)))
        assert np.allclose(s, want, rtol=1e-12)
        assert np.all(c.with_method("scale").scales(r) == 1.3)
    assert np.all(cal.Calibration(scale=1.3, method="latent", latent=None).scales(r) == 1.3)
    with pytest.raises(ValueError):
        cal.Calibration().with_method("distance")
    assert cal.latent_correction(np.ones(5), np.ones(5)) is None        # too few z
    assert cal.DEFAULT_METHOD in cal.METHODS


def test_a_well_specified_gp_gets_no_latent_correction(gp1000):
    c = cal.calibrate(gp1000, one_recording(1000), span=1, columns=[0], method="latent")
    assert c.method == "latent" and c.latent["n"] == c.n == 400
    Xf, _ = sine_data(5000, seed=8)
    mean, latent = gp1000.predict(torch.as_tensor(Xf))
    r = latent.numpy() / (gp1000.noise_var * float(gp1000.y_scale) ** 2)
    assert 0.8 < c.latent["alpha"] < 1.25, c.latent
    s = c.scales(r)
    assert np.all(s >= c.scale) and np.quantile(s, 0.99) < 1.3, (c.scale, np.quantile(s, 0.99))


def test_a_gp_with_the_true_prior_gets_no_latent_correction_at_the_edges_either():
    gp = ExactGP(RBF(Block("x", {"x": slice(0, 1)})))
    rng = np.random.default_rng(4)
    z, ratio = [], []
    for draw in range(60):
        x = true_prior_draw(gp, rng)
        folds, _ = cal.edge_folds(x, one_recording(200), [0], 1)
        zi, ri = cal.held_out_z(gp, folds, with_ratio=True)
        z.append(zi)
        ratio.append(ri)
    z, ratio = np.concatenate(z), np.concatenate(ratio)
    assert np.quantile(ratio, 0.9) > 1       # the edges reach where the latent part dominates
    fit = cal.latent_correction(z, ratio)
    c = np.sqrt(fit["alpha"] * (1 + fit["rho"] * ratio) / (1 + ratio))
    # (alpha alone, the r -> 0 end, is loosely fixed here: few edge windows have r < 1)
    assert 0.85 < np.median(c) < 1.15 and 0.8 < np.quantile(c, 0.1) and np.quantile(c, 0.9) < 1.3, fit


def test_an_underestimated_latent_variance_off_the_data_is_corrected_where_one_scale_is_not(gp1000):
    # the model's prior std (outputscale) 4 times too small, its noise right: in the data its std
    # is nearly right, off the data (x beyond the training range +-2) its mean falls back to 0
    # while its latent variance stops at the small prior: the error grows with the latent / noise
    # ratio. The edge design's single c covers the moderately outlying held-out windows, not
    # the fresh windows further out; c(x) extrapolates along r.
    gp = copy.deepcopy(gp1000)
    with torch.no_grad():
        gp.kernel.log_outputscale.sub_(math.log(4.0))
    gp._cache = None
    c = cal.calibrate(gp, one_recording(1000), span=1, columns=[0], method="latent")
    rng = np.random.default_rng(9)
    xf = rng.uniform(-2.5, 2.5, size=(20000, 1))
    yf = np.sin(3 * xf[:, 0]) + NOISE * rng.normal(size=20000)
    mean, latent = gp.predict(torch.as_tensor(xf))
    mean, latent = mean.numpy(), latent.numpy()
    noise = gp.noise_var * float(gp.y_scale) ** 2
    std = np.sqrt(latent + noise)
    off = np.abs(xf[:, 0]) > 2.0
    cov = {m: (np.abs(yf - mean) <= 2 * c.with_method(m).scales(latent / noise) * std)
           for m in cal.METHODS}
    assert c.latent["rho"] > 3 and c.scale > 1.1, (c.scale, c.latent)
    assert np.mean(np.abs(yf - mean)[off] <= 2 * std[off]) < 0.85         # c = 1
    assert cov["scale"][off].mean() < 0.93
    assert 0.935 < cov["latent"][off].mean() < 0.975
    assert cov["latent"][off].mean() > cov["scale"][off].mean() + 0.02
    # in the data both over-cover (c(x) >= c: the correction only widens)
    assert cov["latent"][~off].mean() == pytest.approx(cov["scale"][~off].mean(), abs=0.005)
    assert cov["scale"][~off].mean() > 0.98


def test_the_method_is_stored_switched_and_read_back(tmp_path):
    spec = WindowSpec(task="inverse", target="f", positions=("q",), lags=4)
    model = DynamicsModel.create("np", spec, 0.01)
    model.fit([toy(seed=0), toy(seed=1)], max_points=200, max_iter=20, calibration_method="latent")
    c = model.calibration
    assert c.method == "latent" and c.latent["n"] == c.n and c.latent["rho"] >= 1
    X = model.windows([toy(seed=3)]).X
    model.config.extra["calibration"]["latent"] = {"alpha": 1.0, "rho": 9.0, "n": 240}
    model.save(tmp_path / "m.pt")
    back = DynamicsModel.load(tmp_path / "m.pt")
    assert back.calibration == model.calibration and back.calibration.method == "latent"
    m1, v1 = back.predictive(X)
    m0, v0 = back.predictive(X, calibrated=False)
    _, lat = back.predict(X)
    noise = back.gp.noise_var * float(back.gp.y_scale) ** 2
    assert np.array_equal(m1, m0)
    assert np.allclose(v1, back.calibration.scales(lat.numpy() / noise) ** 2 * v0, rtol=1e-12)
    assert np.all(v1 >= c.scale ** 2 * v0 * (1 - 1e-12))
    # a file written before the method: read as "scale" (c everywhere)
    del model.config.extra["calibration"]["method"], model.config.extra["calibration"]["latent"]
    model.save(tmp_path / "old.pt")
    old = DynamicsModel.load(tmp_path / "old.pt")
    assert old.calibration.method == "scale" and old.calibration.latent is None
    assert np.allclose(old.predictive(X)[1], c.scale ** 2 * v0, rtol=1e-12)
    with pytest.raises(ValueError):
        model.fit([toy(seed=0)], max_points=100, max_iter=5, calibration_method="distance")


def test_fit_calibration_latent_and_evaluate_json_reflect_the_method(tmp_path, capsys):
    train, test = tmp_path / "train.csv", tmp_path / "test.csv"
    save_trajectory(toy(seed=0), train)
    save_trajectory(toy(seed=5), test)
    path = tmp_path / "m.pt"
    fit = ["fit", "--data", str(train), "--task", "inverse", "--target", "f", "--positions", "q",
           "--model", "np", "--lags", "4", "--max-points", "150", "--max-iter", "15", "--quiet",
           "--out", str(path)]
    assert main(fit + ["--calibration", "latent"]) == 0
    capsys.readouterr()
    model = DynamicsModel.load(path)
    assert model.calibration.method == "latent" and model.calibration.latent is not None
    model.config.extra["calibration"]["latent"] = {"alpha": 2.0, "rho": 5.0, "n": 30}
    model.save(path)
    assert main(["evaluate", "--model", str(path), "--data", str(test), "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["calibration_method"] == "latent"
    w = model.windows([toy(seed=5)], max_points=None)
    keep = w.origin[:, 1] >= scoring_first_step(model)
    mean, var = model.predictive(w.X[keep])
    assert res["coverage_2sigma"] == pytest.approx(coverage(mean, var, w.y[keep]))
    raw = one_step_scores(model, toy(seed=5), calibrated=False)
    assert res["coverage_2sigma"] >= raw["coverage_2sigma"] and raw["calibration_method"] == "none"
    assert main(["info", str(path)]) == 0
    assert "method latent" in capsys.readouterr().out
    assert main(fit) == 0
    capsys.readouterr()
    assert DynamicsModel.load(path).calibration.method == cal.DEFAULT_METHOD
    assert main(["evaluate", "--model", str(path), "--data", str(test), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["calibration_method"] == cal.DEFAULT_METHOD
    for method in cal.METHODS:     # the option offers exactly the module's methods
        assert main(fit + ["--calibration", method]) == 0
    with pytest.raises(SystemExit):
        main(fit + ["--calibration", "distance"])


def test_fold_with_gap_drops_only_same_file_windows_within_the_span():
    # windows (file, step): file 0 steps 0..99, file 1 steps 0..99; hold out file 0's steps 40..44
    origin = np.array([(f, k) for f in (0, 1) for k in range(100)])
    held = np.flatnonzero((origin[:, 0] == 0) & (origin[:, 1] >= 40) & (origin[:, 1] <= 44))
    h, cond = cal.fold_with_gap(held[::-1], origin, span=5)
    assert np.array_equal(h, np.sort(held))
    kept = {tuple(origin[i]) for i in cond}
    # file 0: steps 36..48 share a sample (|k - held| < 5), the rest is kept; file 1 untouched
    assert kept == {(0, k) for k in range(100) if k <= 35 or k >= 49} | {(1, k) for k in range(100)}
