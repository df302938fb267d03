"""The command line contracts of DESIGN.md: fit / evaluate on any system, one-line errors."""

import json

import numpy as np
import pytest

from dfsb.cli import main
from dfsb.data import Trajectory, save_trajectory

PHYSICS = """
target = "q"
[[term]]
factors = [{var = "q", order = 2}]
[[term]]
factors = [{var = "q", order = 1}]
[[term]]
factors = [{var = "q"}]
[[term]]
factors = [{var = "q", order = 1, fn = "sign"}]
[[term]]
factors = []
"""


def mass_spring(n=600, seed=0, dt=0.01):
    """A damped mass driven by a force f: q'' = (f - 2 q' - 5 q - 0.3 sign(q')) / 1.5."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    f = np.sin(1.3 * t + rng.uniform(0, 6)) + 0.5 * np.sin(4.1 * t + rng.uniform(0, 6))
    q, v = np.zeros(n), 0.0
    for k in range(n - 1):
        a = (f[k] - 2 * v - 5 * q[k] - 0.3 * np.sign(v)) / 1.5
        v += a * dt
        q[k + 1] = q[k] + v * dt
    q += 1e-5 * rng.normal(size=n)
    return Trajectory(t=t, columns={"q": q, "f": f}, source="toy")


@pytest.fixture()
def files(tmp_path):
    train, test = tmp_path / "train.csv", tmp_path / "test.npz"
    save_trajectory(mass_spring(seed=0), train)
    save_trajectory(mass_spring(seed=1), test)
    phys = tmp_path / "model.toml"
    phys.write_text(PHYSICS)
    return train, test, phys


def run(capsys, *args):
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("kind", ["der", "np", "sp"])
def test_fit_and_evaluate_forward_and_inverse(tmp_path, files, capsys, kind):
    train, test, phys = files
    model = tmp_path / f"{kind}.pt"
    code, _, err = run(capsys, "fit", "--data", train, "--task", "forward", "--target", "q",
                       "--positions", "q", "--input", "f", "--model", kind, "--physics", phys,
                       "--lags", 5, "--max-points", 150, "--max-iter", 20, "--quiet", "--out", model)
    assert code == 0, err
    code, out, err = run(capsys, "evaluate", "--model", model, "--data", test, "--kstep", 20, "--json")
    assert code == 0, err
    res = json.loads(out.strip().splitlines()[-1])
    assert set(res) == {"nrmse", "rmse", "n", "kstep_rmse", "nlpd", "coverage_2sigma",
                        "calibration_scale", "calibration_method", "input_noise", "low_speed",
                        "variance_floor", "high_speed", "reference", "outside_training"}
    # model.VARIANCE_FLOOR: the profile floor with the weights' sandwich for pi and sp, none
    # for der and np
    assert res["variance_floor"] == ("sandwich" if kind == "sp" else "none")
    assert res["reference"]["kind"] == "constant_velocity"
    assert len(res["kstep_rmse"]) == 20 and res["n"] > 500
    assert res["nrmse"] < 0.5
    # inverse dynamics: the force from the position history up to k+1
    inv = tmp_path / f"inv_{kind}.pt"
    phys_inv = tmp_path / "inv.toml"
    phys_inv.write_text(PHYSICS.replace('target = "q"', 'target = "f"'))
    code, _, err = run(capsys, "fit", "--data", train, "--task", "inverse", "--target", "f",
                       "--positions", "q", "--model", kind, "--physics", phys_inv, "--lags", 5,
                       "--max-points", 150, "--max-iter", 20, "--quiet", "--out", inv)
    assert code == 0, err
    code, out, _ = run(capsys, "evaluate", "--model", inv, "--data", test, "--json")
    res = json.loads(out)
    assert set(res) == {"nrmse", "rmse", "n", "nlpd", "coverage_2sigma", "calibration_scale",
                        "calibration_method", "input_noise", "low_speed", "variance_floor",
                        "high_speed", "reference", "outside_training"}
    assert res["reference"]["kind"] == "training_mean" and res["nrmse"] < 0.5


def test_bad_inputs_give_one_line_and_write_nothing(tmp_path, files, capsys):
    train, test, phys = files
    out = tmp_path / "never.pt"
    bad_csv = tmp_path / "bad.csv"
    bad_csv.write_text("t,q,f\n0,1,2\n0.01,nan,2\n0.02,1,2\n")
    bad_phys = tmp_path / "bad.toml"
    bad_phys.write_text('target = "q"\n[[term]]\nfactors = [{var = "z"}]\n')
    cases = [
        (["--data", tmp_path / "missing.csv"], "missing.csv"),
        (["--data", bad_csv], "NaN"),
        (["--data", train, "--physics", bad_phys], "'z'"),
        (["--data", train, "--positions", "nope"], "nope"),
    ]
    base = {"--data": None, "--task": "forward", "--target": "q", "--positions": "q",
            "--model": "sp", "--physics": phys, "--out": out, "--quiet": None}
    for extra, needle in cases:
        opts = dict(base)
        for k, v in zip(extra[::2], extra[1::2]):
            opts[k] = v
        args = ["fit"]
        for k, v in opts.items():
            args += [k] if v is None else [k, v]
        code, stdout, err = run(capsys, *args)
        assert code == 2, (extra, err)
        lines = [ln for ln in err.strip().splitlines() if ln]
        assert len(lines) == 1 and lines[0].startswith("dfsb: error:") and needle in lines[0], err
        assert "Traceback" not in err
        assert not out.exists()
    # a broken model file
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"\x00garbage")
    code, _, err = run(capsys, "evaluate", "--model", broken, "--data", test, "--json")
    assert code == 2 and "not a dfsb model file" in err


def test_debug_shows_the_traceback(tmp_path, capsys):
    with pytest.raises(Exception):
        main(["evaluate", "--model", str(tmp_path / "none.pt"), "--data", "x.csv", "--debug"])


def test_threads_option_sets_torch_threads(tmp_path, capsys):
    import torch
    before = torch.get_num_threads()
    try:
        out = tmp_path / "s.npz"
        assert main(["simulate", "--excitation", "sin", "--duration", "0.2", "--out", str(out),
                     "--quiet", "--threads", "1"]) == 0
        assert torch.get_num_threads() == 1
        with pytest.raises(SystemExit) as exc:
            main(["simulate", "--excitation", "sin", "--duration", "0.2", "--out", str(out), "--threads", "0"])
        assert exc.value.code == 2 and "positive integer" in capsys.readouterr().err
    finally:
        torch.set_num_threads(before)


def test_physics_floor_and_hyperprior_reach_the_fit(tmp_path, files, capsys):
    """`dfsb fit --physics-floor M --hyperprior W` trains what the Python API trains with
    ExactGP.hyperprior_floor / hyperprior_width set (the same hyperparameters), unlike ML-II."""
    import torch

    from dfsb.data import WindowSpec, load_trajectory
    from dfsb.model import DynamicsModel
    from dfsb.physics import PhysicalModel

    train, _, _ = files
    phys = tmp_path / "inv.toml"
    phys.write_text(PHYSICS.replace('target = "q"', 'target = "f"'))
    common = ["fit", "--data", train, "--task", "inverse", "--target", "f", "--positions", "q",
              "--model", "pi", "--physics", phys, "--lags", 5, "--max-points", 150,
              "--max-iter", 30, "--quiet"]
    vectors = {}
    for name, extra in (("ml2", []), ("floor", ["--physics-floor", 0.5, "--hyperprior", 1.0])):
        out = tmp_path / f"{name}.pt"
        code, _, err = run(capsys, *common, *extra, "--out", out)
        assert code == 0, err
        vectors[name] = DynamicsModel.load(out).gp._vector()
    spec = WindowSpec(task="inverse", target="f", positions=("q",), lags=5)
    tr = load_trajectory(train)
    model = DynamicsModel.create("pi", spec, tr.dt, physics=PhysicalModel.load(phys))
    model.gp.hyperprior_floor, model.gp.hyperprior_width = 0.5, 1.0
    torch.manual_seed(0)
    model.fit([tr], max_points=150, max_iter=30)
    assert np.allclose(model.gp._vector(), vectors["floor"], rtol=1e-8, atol=1e-10)
    assert not np.allclose(vectors["ml2"], vectors["floor"], rtol=1e-3, atol=1e-3)


def test_physics_floor_errors_are_one_line(tmp_path, files, capsys):
    train, _, phys = files
    base = ["fit", "--data", train, "--task", "forward", "--target", "q", "--positions", "q",
            "--input", "f", "--lags", 5, "--max-points", 100, "--quiet", "--out", tmp_path / "x.pt"]
    cases = [(["--model", "np", "--physics-floor", 2], "--physics"),
             (["--model", "sp", "--physics", phys, "--physics-floor", 0], "> 0"),
             (["--model", "sp", "--physics", phys, "--hyperprior", 2, "--sparse", 8], "sparse")]
    for extra, needle in cases:
        code, _, err = run(capsys, *base, *extra)
        assert code == 2 and len(err.strip().splitlines()) == 1 and needle in err, (extra, err)
        assert not (tmp_path / "x.pt").exists()
