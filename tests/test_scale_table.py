"""bench/scale_table.py (issue 14's scale table): a tiny plant row pair gives every column, the
GPyTorch row scores the same test windows as `dfsb evaluate` (the same reference nRMSE) and
starts from the same model as dfsb's (the same bound at the start), and without the bench extra
the GPyTorch row is skipped with a message, not a crash."""

import importlib.util
import sys
from pathlib import Path

import pytest

from dfsb import cli

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("scale_table", ROOT / "bench" / "scale_table.py")
st = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(st)

COLUMNS = ("n", "m", "fit_s", "peak_mb", "nrmse", "reference_nrmse", "nlpd", "coverage_2sigma")


@pytest.fixture(scope="module")
def plant(tmp_path_factory):
    out = tmp_path_factory.mktemp("scale")
    for duration, seed in ((3, 0), (2, 1)):
        assert cli.main(["simulate", "--excitation", "sin", "--duration", str(duration), "--seed",
                         str(seed), "--out", str(out / f"s{seed}.npz")]) == 0
    return out


def test_np_and_gpytorch_rows_give_every_column(plant):
    pytest.importorskip("gpytorch")
    np_row, gpy_row, *_ = st.np_rows("plant", "tiny", [str(plant / "s0.npz")], str(plant / "s1.npz"),
                                    st.PLANT_TASK, ["--max-points", "0"], 8, None, plant)
    ours = st.run_row(np_row)
    theirs = st.run_row(gpy_row)
    for r in (ours, theirs):
        assert all(r[c] is not None for c in COLUMNS), r
        assert r["m"] == 8 and r["n"] == ours["n"] > 300
    assert theirs["reference_nrmse"] == pytest.approx(ours["reference_nrmse"], rel=1e-12)
    assert theirs["evaluations"] > 1 and theirs["eval_ratio"] > 0
    # GPyTorch's fit time counts its start and inducing draw, as dfsb's does (session 16)
    assert theirs["fit_s"] == pytest.approx(theirs["start_s"] + theirs["train_s"], rel=1e-12)
    assert theirs["start_s"] > 0 and theirs["cpu_s"] > 0
    start_only = st.run_row({**gpy_row, "iter": 0})
    assert start_only["start_s"] > 0 and "train_s" not in start_only
    # one model in two engines: their bounds at the common start differ only by K_uu's jitter
    # (dfsb 1e-6 s_f^2, GPyTorch none; docs/decisions.md, session 10, sgprseed: 0.03-0.08 per
    # window)
    assert abs(theirs["start_nll_dfsb"] - theirs["start_nll_gpytorch"]) < 0.1
    line = st.table([{**ours, "load_before": [0.0]}, {**theirs, "load_before": [0.0]}])
    assert line.count("\n") == 4 and "x, " in line.splitlines()[-1]


def test_gpytorch_row_is_skipped_without_the_bench_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "gpytorch", None)       # import gpytorch -> ImportError
    r = st.run_row({"bed": "plant", "label": "GPyTorch SGPR", "engine": "gpytorch"})
    assert "gpytorch not installed" in r["skipped"]
    assert "gpytorch not installed" in st.table([{**r, "load_before": [0.0]}])


def test_rows_are_what_dfsb_fit_runs_by_default(tmp_path):
    rows = st.emps_rows(tmp_path, cli.AUTO_INDUCING, [2000, 8400, 0], exact=True)
    assert [r["label"] for r in rows[:6]] == ["exact SP", "sparse SP", "sparse np", "GPyTorch SGPR",
                                             "sparse np (R structured)", "sparse np (Z trained)"]
    assert rows[5]["fit"] == [*rows[2]["fit"], "--optimise-inducing"]   # the same fit, Z trained
    parser = cli.build_parser()
    for r in rows:
        if r["engine"] == "dfsb":       # every row is a valid `dfsb fit` command line
            parser.parse_args(["fit", *r["fit"], "--out", r["model"]])
    every = [r for r in rows if r["label"] == "sparse SP"][-1]
    assert "--sparse" not in every["fit"] and "--max-points" not in every["fit"]
