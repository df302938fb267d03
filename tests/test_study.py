"""`dfsb reproduce` end to end at toy size: the files and the results.json contract of DESIGN.md."""

import json
import math

import pytest

from dfsb.experiments import StudySettings, reproduce


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    settings = StudySettings(max_points=120, select_points=100, lags_grid=(6,), max_iter=8,
                             starts=4, particles=2, swingup_iters=5, swingup_gif=False)
    reproduce(out, quick=True, seed=0, quiet=True, settings=settings)
    return out


def test_reproduce_writes_the_contracted_files(study):
    for name in ("results.json", "report.md", "fig1_nrmse.png", "fig2_kstep.png", "fig5_swingup.png"):
        assert (study / name).stat().st_size > 0, name
    assert (study / "models" / "sp.pt").exists()


def test_results_json_keys(study):
    r = json.loads((study / "results.json").read_text())
    for test_set in ("D_sin", "D_trw"):
        for kind in ("der", "np", "pi", "sp"):
            v = r["nrmse"][test_set][kind]
            assert isinstance(v, float) and math.isfinite(v) and v > 0
    for kind in ("np", "pi", "sp"):
        ks = r["kstep_rmse"]["D_trw"][kind]
        assert len(ks) == 100 and all(isinstance(x, float) for x in ks)
    sw = r["swingup"]
    assert isinstance(sw["success"], bool)
    assert isinstance(sw["final_theta_error"], (float, type(None)))
    assert isinstance(sw["predicted_vs_plant_rmse"], (float, type(None)))
    report = (study / "report.md").read_text()
    assert "0.305" in report and "fig1_nrmse.png" in report   # the paper's numbers beside ours


def test_known_alpha_rollouts_and_noise_floor(study):
    r = json.loads((study / "results.json").read_text())
    for test_set in ("D_sin", "D_trw"):
        ks = r["kstep_rmse_known_alpha"][test_set]
        assert set(ks) == {"der", "np", "pi", "sp", "pi-der", "sp-der"}
        assert all(len(v) == 100 for v in ks.values())
        f = r["test_signal"][test_set]
        # 4096 counts/rev and 2e-4 rad noise: sqrt(q^2/12 + 2e-4^2), q = 2 pi / 4096
        assert f["encoder_noise_rmse"] == pytest.approx(math.hypot(2 * math.pi / 4096 / math.sqrt(12), 2e-4))
        assert 0 < f["nrmse_floor"] < r["nrmse"][test_set]["sp"]
