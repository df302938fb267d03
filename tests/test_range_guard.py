"""The range guard (``DynamicsModel.guard_range``): an RBF-only model's ML-II fit against the
same kind refitted with its lengthscales bounded at the training range, decided on held-out
windows of the training data (docs/decisions.md, "The range guard (session 10, npguard)")."""

import math

import numpy as np
import torch

from dfsb import calibration as cal
from dfsb.data import Trajectory, WindowSpec
from dfsb.gp import ExactGP
from dfsb.kernels import RBF, Block
from dfsb.model import DynamicsModel
from dfsb.reporting import model_info

SPEC = WindowSpec(task="inverse", target="u", positions=("q",), lags=4)
DT = 0.03


def _recordings(truth, n: int = 200, count: int = 2):
    """``count`` recordings of u = truth(q) + noise (sd 0.02) on q = sin(f1 t) + 0.5 sin(f2 t + 1)."""
    out = []
    for k, (f1, f2) in enumerate(((1.3, 3.1), (1.7, 2.3))[:count]):
        rng = np.random.default_rng(k)
        t = np.arange(n) * DT
        q = np.sin(f1 * t) + 0.5 * np.sin(f2 * t + 1)
        out.append(Trajectory(t=t, columns={"q": q, "u": truth(q) + 0.02 * rng.normal(size=n)},
                              source=f"rec{k}"))
    return out


def _fitted(trajs):
    model = DynamicsModel.create("np", SPEC, DT)
    model.fit(trajs, max_points=None, max_iter=30, calibrate=False, range_guard=False)
    return model, model.windows(trajs, max_points=None)


def test_lengthscale_cap_bounds_each_rbf_lengthscale_at_its_inputs_range():
    rng = np.random.default_rng(0)
    X = torch.as_tensor(rng.uniform(-1, 1, size=(80, 2)) * np.array([1.0, 5.0]))
    y = torch.as_tensor(X[:, 0].numpy() + 0.01 * rng.normal(size=80))   # x2 irrelevant: ML-II prunes it
    gp = ExactGP(RBF(Block("x", {"x": slice(0, 2)})))
    gp.lengthscale_cap = 0.5
    gp.fit(X, y, max_iter=40)
    span = (X.max(0).values - X.min(0).values).numpy()
    assert np.all(gp.kernel.log_lengthscale.detach().exp().numpy() <= 0.5 * span * (1 + 1e-9))


def test_guard_keeps_ml_ii_where_the_held_out_edges_follow_its_trend():
    """The truth continues its trend to the range edges: ML-II's long lengthscale predicts the
    held-out edges better than a fit bounded far inside the range (cap 0.05), and is kept."""
    model, w = _fitted(_recordings(lambda q: q + 0.3 * q ** 2))
    before = model.predict(w.X)[0]
    import dfsb.model as dm
    cap, dm.RANGE_CAP = dm.RANGE_CAP, 0.05
    try:
        rec = model.guard_range(w.X, w.y, w.origin, max_iter=30)
    finally:
        dm.RANGE_CAP = cap
    assert set(rec["held_out"]) == {"recording", "edge"}
    assert not rec["capped"] and rec["held_out"]["edge"]["ml"] < rec["held_out"]["edge"]["capped"]
    assert rec["log_ratio"] == np.mean([math.log(r["capped"] / r["ml"]) for r in rec["held_out"].values()]) > 0
    assert model.config.extra["range_guard"] == rec
    assert torch.equal(model.predict(w.X)[0], before)


def test_guard_takes_the_capped_fit_where_ml_ii_extrapolates_a_trend_the_edges_do_not_show(tmp_path):
    """The truth is flat beyond |q| = 0.8; an ML-II fit that extrapolates a trend (lengthscales
    10x, output scale 1000x its own) predicts the held-out edges worse than the range-bounded
    refit on both designs, and the model becomes that refit (the fit ``lengthscale_cap`` gives)."""
    trajs = _recordings(lambda q: np.clip(q, -0.8, 0.8))
    model, w = _fitted(trajs)
    with torch.no_grad():
        model.gp.kernel.log_lengthscale.add_(math.log(10.0))
        model.gp.kernel.log_outputscale.add_(math.log(1000.0))
    model.gp._cache = None
    rec = model.guard_range(w.X, w.y, w.origin, max_iter=30)
    assert rec["capped"] and all(r["capped"] < r["ml"] for r in rec["held_out"].values())
    assert rec["log_ratio"] < 0
    ref = DynamicsModel.create("np", SPEC, DT)
    ref.gp.lengthscale_cap = 1.0
    ref.fit_windows(w.X, w.y, max_iter=30)
    assert torch.allclose(model.predict(w.X)[0], ref.predict(w.X)[0], rtol=1e-10, atol=1e-12)
    # the position level (structured R's first row, no trainable scale) is bounded at its range
    span = float(model.gp.X[:, 0].max() - model.gp.X[:, 0].min())
    assert float(model.gp.kernel.log_lengthscale.detach()[0].exp()) <= span * (1 + 1e-9)
    # the held-out RMSE it decided on is calibration's (the same folds, the same conditioning)
    folds = cal.design_folds(model.gp, w.origin, *model._fold_span_columns())
    assert math.isclose(rec["held_out"]["edge"]["capped"], cal.held_out_rmse(model.gp, folds["edge"][0]))
    # the bound travels with the model file: a warm refit of the loaded model stays inside it
    model.save(tmp_path / "capped.pt")
    back = DynamicsModel.load(tmp_path / "capped.pt")
    assert back.gp.lengthscale_cap == 1.0
    with torch.no_grad():
        back.gp.kernel.log_lengthscale.fill_(math.log(100 * span))
    back.gp.fit(back.gp.X, back.gp.y * back.gp.y_scale + back.gp.y_mean, init=False, max_iter=10)
    assert float(back.gp.kernel.log_lengthscale.detach()[0].exp()) <= span * (1 + 1e-9)


def test_guard_changes_nothing_without_a_fold_design_or_for_another_kind():
    trajs = _recordings(lambda q: q, n=60, count=1)          # 56 windows: no design has 20 held out
    model, w = _fitted(trajs)
    before = model.predict(w.X)[0]
    assert model.guard_range(w.X, w.y, w.origin, max_iter=30) is None
    assert "range_guard" not in model.config.extra
    assert torch.equal(model.predict(w.X)[0], before)
    from dfsb.physics import PhysicalModel
    phys = PhysicalModel.from_toml('target = "u"\n[[term]]\nfactors = [{var = "q"}]\n')
    pi = DynamicsModel.create("pi", SPEC, DT, physics=phys)
    assert pi.guard_range(w.X, w.y, w.origin) is None


def test_guarded_model_file_round_trips_and_info_shows_the_decision(tmp_path, capsys):
    """``dfsb fit`` runs the guard (on by default; ``--no-range-guard`` off), the file keeps its record and
    its predictions, and ``dfsb info`` says what was decided."""
    import dfsb.cli as cli
    from dfsb.data import save_trajectory
    trajs = _recordings(lambda q: q + 0.3 * q ** 2)
    files = []
    for k, tr in enumerate(trajs):
        save_trajectory(tr, tmp_path / f"d{k}.npz")
        files += ["--data", str(tmp_path / f"d{k}.npz")]
    base = ["fit", *files, "--task", "inverse", "--target", "u", "--positions", "q", "--lags", "4",
            "--model", "np", "--max-iter", "30", "--quiet"]
    assert cli.main(base + ["--no-range-guard", "--out", str(tmp_path / "plain.pt")]) == 0
    assert "range_guard" not in DynamicsModel.load(tmp_path / "plain.pt").config.extra
    assert cli.main(base + ["--out", str(tmp_path / "m.pt")]) == 0
    model = DynamicsModel.load(tmp_path / "m.pt")
    rec = model.config.extra["range_guard"]
    assert set(rec["held_out"]) == {"recording", "edge"}
    model.save(tmp_path / "again.pt")
    back = DynamicsModel.load(tmp_path / "again.pt")
    w = model.windows(trajs, max_points=None)
    assert back.config.extra["range_guard"] == rec
    assert torch.equal(back.predict(w.X)[0], model.predict(w.X)[0])
    capsys.readouterr()
    assert cli.main(["info", str(tmp_path / "m.pt")]) == 0
    text = capsys.readouterr().out
    assert "range guard" in text and ("ML-II kept" in text or "range-bounded" in text)
    assert model_info(back)["range_guard"] == rec


def test_refitting_a_guarded_model_decides_again_from_an_unbounded_ml_ii_fit(tmp_path, monkeypatch):
    """``fit`` with the guard on drops a loaded model's saved bound before its ML-II fit (else
    the guard would compare two bounded fits); without the guard the bound stays."""
    trajs = _recordings(lambda q: np.clip(q, -0.8, 0.8))
    model, _ = _fitted(trajs)
    model.gp.lengthscale_cap = 1.0
    model.config.extra["lengthscale_cap"] = 1.0
    model.save(tmp_path / "capped.pt")
    caps = []
    real = DynamicsModel.fit_windows

    def spy(self, *args, **kwargs):
        caps.append(self.gp.lengthscale_cap)
        return real(self, *args, **kwargs)

    monkeypatch.setattr(DynamicsModel, "fit_windows", spy)
    back = DynamicsModel.load(tmp_path / "capped.pt")
    back.fit(trajs, max_points=None, max_iter=20, calibrate=False, range_guard=False)
    assert caps == [1.0] and back.gp.lengthscale_cap == 1.0
    caps.clear()
    back = DynamicsModel.load(tmp_path / "capped.pt")
    back.fit(trajs, max_points=None, max_iter=20, calibrate=False, range_guard=True)
    assert caps == [None, 1.0]                       # ML-II unbounded, then the bounded refit
    rec = back.config.extra["range_guard"]
    assert (back.config.extra.get("lengthscale_cap") == 1.0) == rec["capped"]
