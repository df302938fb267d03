"""Predictions and pictures out: `dfsb predict`, `evaluate --plot`, `info`, `fit --json`."""

import json

import numpy as np
import pytest

from dfsb.cli import main
from dfsb.data import Trajectory, load_trajectory, save_trajectory
from dfsb.model import DynamicsModel

from test_cli import PHYSICS, mass_spring


def run(capsys, *args):
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    d = tmp_path_factory.mktemp("outputs")
    save_trajectory(mass_spring(seed=0), d / "train.csv")
    save_trajectory(mass_spring(seed=1), d / "test.csv")
    (d / "m.toml").write_text(PHYSICS)
    models = {}
    for task, target, positions, inputs in (("forward", "q", "q", "f"), ("inverse", "f", "q", None)):
        out = d / f"{task}.pt"
        args = ["fit", "--data", d / "train.csv", "--task", task, "--target", target,
                "--positions", positions, "--model", "sp", "--lags", 5, "--max-points", 150,
                "--max-iter", 15, "--quiet", "--json", "--out", out]
        if inputs:
            args += ["--input", inputs, "--physics", d / "m.toml"]
        else:
            (d / "inv.toml").write_text('target = "f"\n[[term]]\nfactors = [{var = "q", order = 2}]\n'
                                        '[[term]]\nfactors = [{var = "q", order = 1}]\n'
                                        '[[term]]\nfactors = [{var = "q"}]\n')
            args += ["--physics", d / "inv.toml"]
        assert main([str(a) for a in args]) == 0
        models[task] = out
    return d, models


def test_predict_csv_matches_the_python_api(fitted, capsys, tmp_path):
    d, models = fitted
    for task in ("forward", "inverse"):
        out = tmp_path / f"{task}.csv"
        code, _, err = run(capsys, "predict", "--model", models[task], "--data", d / "test.csv",
                           "--out", out)
        assert code == 0, err
        header = [line for line in out.read_text().splitlines() if not line.startswith("#")][0]
        target = "q" if task == "forward" else "f"
        assert header.split(",") == ["t", "mean", "std", target]
        got = load_trajectory(out)
        model = DynamicsModel.load(models[task])
        test = load_trajectory(d / "test.csv")
        w = model.windows([test])
        mean, var = model.predictive(w.X)   # calibrated: c and, for sp, the input-noise term
        k = w.origin[:, 1]
        np.testing.assert_allclose(got.column("std"), np.sqrt(var))
        if task == "forward":   # the next position: q_k + Delta at t_{k+1}
            np.testing.assert_allclose(got.t, test.t[k + 1])
            np.testing.assert_allclose(got.column("mean"), test.column("q")[k] + mean)
            np.testing.assert_array_equal(got.column("q"), test.column("q")[k + 1])
        else:
            np.testing.assert_allclose(got.t, test.t[k])
            np.testing.assert_allclose(got.column("mean"), mean)
            np.testing.assert_array_equal(got.column("f"), test.column("f")[k])
        resid = got.column(target) - got.column("mean")
        assert np.mean(np.abs(resid) <= 2 * got.column("std")) > 0.5


def test_predict_without_the_measured_target(fitted, capsys, tmp_path):
    d, models = fitted
    test = mass_spring(seed=1)
    only_q = tmp_path / "q.csv"
    save_trajectory(Trajectory(t=test.t, columns={"q": test.column("q")}), only_q)
    out = tmp_path / "p.csv"
    code, _, err = run(capsys, "predict", "--model", models["inverse"], "--data", only_q, "--out", out)
    assert code == 0, err
    assert list(load_trajectory(out).columns) == ["mean", "std"]
    code, _, err = run(capsys, "evaluate", "--model", models["inverse"], "--data", only_q)
    assert code == 2 and "missing column 'f'" in err


def test_evaluate_plot_writes_a_png(fitted, capsys, tmp_path):
    d, models = fitted
    png = tmp_path / "eval.png"
    code, out, err = run(capsys, "evaluate", "--model", models["forward"], "--data", d / "test.csv",
                         "--kstep", 20, "--plot", png, "--json")
    assert code == 0, err
    assert "kstep_rmse" in json.loads(out)
    import matplotlib.image
    img = matplotlib.image.imread(png)
    assert img.shape[0] > img.shape[1] * 0.8   # three panels stacked
    assert img[..., :3].std() > 0.05            # not blank


def test_info_and_fit_json_agree(fitted, capsys, tmp_path):
    d, models = fitted
    code, out, _ = run(capsys, "info", models["forward"], "--json")
    assert code == 0
    info = json.loads(out)
    model = DynamicsModel.load(models["forward"])
    assert info["kind"] == "sp" and info["task"] == "forward" and info["lags"] == 5
    assert info["windows"] == 150 == model.gp.X.shape[0]
    assert info["nll"] == pytest.approx(model.report.nll)
    assert info["fit_seconds"] == pytest.approx(model.report.seconds)
    assert info["physics"]["terms"] == [t.describe() for t in model.physics.terms]
    outscale = [v for k, v in info["hyperparameters"].items() if k.endswith("outputscale")]
    assert outscale == [pytest.approx(float(model.gp.kernel.parts[1].log_outputscale.exp()))]
    code, text, _ = run(capsys, "info", models["forward"])
    assert code == 0 and "NLL/n" in text and model.physics.terms[1].describe() in text
    # fit --json prints the same object (fitting again with the same seed gives the same model)
    again = tmp_path / "again.pt"
    code, out, err = run(capsys, "fit", "--data", d / "train.csv", "--task", "forward", "--target",
                         "q", "--positions", "q", "--input", "f", "--model", "sp", "--physics",
                         d / "m.toml", "--lags", 5, "--max-points", 150, "--max-iter", 15,
                         "--quiet", "--json", "--out", again)
    assert code == 0
    fit_info = json.loads(out)
    assert "trained sp on 150 windows" in err and "NLL/n" in err   # --quiet keeps the result
    assert fit_info == json.loads(run(capsys, "info", again, "--json")[1])
