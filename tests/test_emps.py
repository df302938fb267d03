"""The EMPS real-data example (examples/emps/, docs/emps.md): fast checks on slices of the data.

The data folder is looked for at $DFSB_EMPS, then ../shared/data/emps relative to the repository
root; without it every test here is skipped.
"""

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from dfsb.cli import main
from dfsb.data import Trajectory, WindowSpec, load_trajectory, save_trajectory
from dfsb.evaluation import online_predictions
from dfsb.metrics import nrmse
from dfsb.model import DynamicsModel
from dfsb.physics import PhysicalModel

REPO = Path(__file__).resolve().parents[1]
TOML = REPO / "examples" / "emps" / "emps.toml"
ONLINE_KEYS = {"nrmse", "rmse", "n", "online_nrmse", "online_rmse", "online_update_us"}


def _data_dir():
    for cand in (os.environ.get("DFSB_EMPS"), REPO.parent / "shared" / "data" / "emps"):
        if cand and (Path(cand) / "DATA_EMPS.mat").is_file() \
                and (Path(cand) / "DATA_EMPS_PULSES.mat").is_file():
            return Path(cand)
    return None


DATA = _data_dir()
pytestmark = pytest.mark.skipif(DATA is None, reason="EMPS data not found ($DFSB_EMPS or "
                                                     "../shared/data/emps)")


def _slice(name, lo, hi):
    tr = load_trajectory(DATA / name, required=("qm", "vir"))
    return Trajectory(t=tr.t[lo:hi], columns={c: tr.column(c)[lo:hi] for c in ("qm", "vir")},
                      source=f"{name}[{lo}:{hi}]", meta=dict(tr.meta))


@pytest.fixture(scope="module")
def train():
    return _slice("DATA_EMPS.mat", 0, 8000)          # 8 s: several moves both ways


@pytest.fixture(scope="module")
def valid():
    return _slice("DATA_EMPS_PULSES.mat", 3000, 7000)


@pytest.fixture(scope="module")
def sp_model(train):
    spec = WindowSpec(task="inverse", target="vir", positions=("qm",), lags=10)
    model = DynamicsModel.create("sp", spec, train.dt, physics=PhysicalModel.load(TOML))
    model.fit([train], max_points=200, max_iter=15)
    return model


@pytest.fixture(scope="module")
def files(tmp_path_factory, train, valid, sp_model):
    d = tmp_path_factory.mktemp("emps")
    save_trajectory(train, d / "train.npz")
    save_trajectory(_slice("DATA_EMPS_PULSES.mat", 3000, 3400), d / "valid.npz")
    sp_model.save(d / "sp.pt")
    return d


def test_sp_fits_real_joint(sp_model, valid):
    w = sp_model.windows([valid])
    mean, var = sp_model.predict(w.X)
    score = nrmse(mean.numpy(), w.y)
    # this slice: ~0.15; the published rigid model on the whole file: 0.124 (docs/emps.md)
    assert score < 0.35, score
    assert np.isfinite(var.numpy()).all() and (var.numpy() >= 0).all()


def test_online_first_prediction_is_the_fixed_models(sp_model, valid):
    res = online_predictions(sp_model, valid, max_samples=30)
    w = sp_model.windows([valid])
    fixed, _ = sp_model.predict(w.X[:1], with_var=False)
    scale = float(np.std(w.y))
    assert res.budget == sp_model.gp.X.shape[0]                  # default: the training set
    # equal up to round-off of the two factorisations (a missing prepare() or a mismatched
    # standardisation would be off by O(scale))
    assert abs(res.online_mean[0] - float(fixed[0])) < 1e-6 * scale
    assert abs(res.fixed_mean[0] - float(fixed[0])) < 1e-6 * scale
    assert abs(res.online_var[0] - res.fixed_var[0]) < 1e-6 * scale ** 2
    assert np.allclose(res.y, w.y[:30]) and np.array_equal(res.step, w.origin[:30, 1])
    later = np.abs(res.online_mean[1:] - res.fixed_mean[1:]).max()
    assert later > 0                                               # it did learn something
    s = res.summary()
    assert ONLINE_KEYS <= set(s) and s["n"] == 30 and math.isfinite(s["online_nrmse"])


def test_cli_evaluate_online(files, capsys):
    code = main(["evaluate", "--model", str(files / "sp.pt"), "--data", str(files / "valid.npz"),
                 "--online", "--budget", "200", "--retrain-every", "150", "--retrain-iter", "3",
                 "--json"])
    out = capsys.readouterr()
    assert code == 0, out.err
    result = json.loads(out.out)
    assert ONLINE_KEYS <= set(result)
    # inverse windows scored from step 13, as der's 14-lag filters need, whatever the kind
    assert result["n"] == 400 - 1 - 13
    assert math.isfinite(result["online_nrmse"]) and math.isfinite(result["online_rmse"])
    assert result["online_budget"] == 200 and result["online_retrains"] == 2
    assert result["online_update_us"] > 0
    plain = main(["evaluate", "--model", str(files / "sp.pt"), "--data",
                  str(files / "valid.npz"), "--json"])
    fixed = json.loads(capsys.readouterr().out)
    assert plain == 0 and fixed["nrmse"] == pytest.approx(result["nrmse"], rel=1e-6)


def test_cli_online_options_need_online(files, capsys):
    code = main(["evaluate", "--model", str(files / "sp.pt"), "--data", str(files / "valid.npz"),
                 "--budget", "100"])
    assert code == 2 and "--budget needs --online" in capsys.readouterr().err


def test_cli_fit_on_emps_slice(files, capsys, tmp_path):
    model = tmp_path / "pi.pt"
    code = main(["fit", "--data", str(files / "train.npz"), "--task", "inverse", "--target", "vir",
                 "--positions", "qm", "--model", "pi", "--physics", str(TOML),
                 "--max-points", "200", "--max-iter", "10", "--quiet", "--out", str(model)])
    assert code == 0, capsys.readouterr().err
    code = main(["evaluate", "--model", str(model), "--data", str(files / "valid.npz"), "--json"])
    result = json.loads(capsys.readouterr().out)
    assert code == 0 and result["n"] == 386 and result["nrmse"] < 1.0


@pytest.mark.parametrize("variant", ["emps_no_coulomb.toml", "emps_tanh.toml"])
def test_physics_variants_parse_and_build(variant, train):
    phys = PhysicalModel.load(REPO / "examples" / "emps" / variant)
    spec = WindowSpec(task="inverse", target="vir", positions=("qm",), lags=10)
    model = DynamicsModel.create("pi", spec, train.dt, physics=phys)
    w = model.windows([train], max_points=50)
    K = model.gp.kernel(model.prepare(w.X), model.prepare(w.X))
    assert K.shape == (50, 50) and np.isfinite(K.detach().numpy()).all()
