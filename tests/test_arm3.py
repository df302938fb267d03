"""The arm3 plant: MJCF from the parameters, the textbook rigid-body terms against MuJoCo, the
shipped physics files against MuJoCo's torques, sampling, quantisation, noise, the CLI."""

import math
import tomllib

import mujoco
import numpy as np
import pytest

from dfsb.cli import main
from dfsb.data import load_trajectory
from dfsb.errors import DfsbError
from dfsb.plant.arm3 import (ARM3_EXCITATIONS, DEFAULT_XML, JOINTS, TORQUES, Arm3Params,
                             arm3_physics_text, build_model, gravity_torque, mass_matrix,
                             reference, run_arm3, simulate, to_mjcf)

P = Arm3Params()


def toml_basis(text: str, q, qd, qdd) -> np.ndarray:
    """phi (T, terms) of a physics file at true positions, velocities, accelerations (T, 3),
    read from the TOML by DESIGN.md's contract alone (a factor's var list is the sum of the
    positions, weighted by coef; order picks the derivative; fn(scale x)^power)."""
    idx = {n: i for i, n in enumerate(JOINTS)}
    fns = {"sin": np.sin, "cos": np.cos, "sign": np.sign}
    cols = []
    for term in tomllib.loads(text)["term"]:
        v = np.ones(len(q))
        for f in term.get("factors", []):
            names = f["var"] if isinstance(f["var"], list) else [f["var"]]
            coef = f.get("coef", [1] * len(names))
            src = (q, qd, qdd)[f.get("order", 0)]
            x = sum(c * src[:, idx[n]] for c, n in zip(coef, names))
            if "fn" in f:
                x = fns[f["fn"]](f.get("scale", 1.0) * x)
            v = v * x ** f.get("power", 1)
        cols.append(v)
    return np.stack(cols, axis=1)


def test_mjcf_is_valid_and_the_shipped_file_is_the_generators_output():
    model = build_model(P)
    assert model.nq == model.nv == 3 and model.nu == 3
    assert [model.joint(i).name for i in range(3)] == list(JOINTS)
    assert [model.actuator(i).name for i in range(3)] == list(TORQUES)
    np.testing.assert_allclose(model.dof_armature, [g * g * j for g, j in zip(P.gear, P.rotor_inertia)])
    np.testing.assert_allclose(model.dof_damping, P.damping)
    np.testing.assert_allclose(model.dof_frictionloss, P.frictionloss)
    assert model.opt.timestep == pytest.approx(1 / 2000)
    assert DEFAULT_XML.read_text() == to_mjcf(P)


@pytest.mark.parametrize("q", [(0.0, 0.0, 0.0), (0.4, 0.7, 1.2), (-1.0, -0.5, 2.6), (2.0, 1.4, -0.8)])
def test_mass_matrix_and_gravity_are_the_textbook_equations(q):
    model = build_model(P)
    data = mujoco.MjData(model)
    data.qpos[:] = q
    mujoco.mj_forward(model, data)
    M = np.zeros((3, 3))
    mujoco.mj_fullM(model, data, M)
    np.testing.assert_allclose(M, mass_matrix(P, q), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(data.qfrc_bias, gravity_torque(P, q), rtol=1e-12, atol=1e-10)


def test_mj_inverse_on_noise_free_data_equals_the_logged_torque():
    p = P.ideal()  # friction on, no noise, no quantisation
    traj, truth = run_arm3("reach", 4.0, 3, p)
    model = build_model(p)
    data = mujoco.MjData(model)
    logged = np.stack([traj.column(n) for n in TORQUES], axis=1)
    np.testing.assert_array_equal(logged, truth["tau"])
    for k in range(0, len(traj), 37):
        data.qpos[:], data.qvel[:], data.qacc[:] = truth["q"][k], truth["qd"][k], truth["qacc"][k]
        mujoco.mj_inverse(model, data)
        np.testing.assert_allclose(data.qfrc_inverse, logged[k], rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("target", TORQUES)
def test_the_shipped_physics_file_spans_the_rigid_body_torque(target):
    """Without Coulomb friction (MuJoCo's is a soft constraint, not sign(qd)) the file's basis
    fits MuJoCo's torque to rounding error on both excitations."""
    p = P.ideal(friction=False)
    for exc in ARM3_EXCITATIONS:
        _, truth = run_arm3(exc, 6.0, 5, p)
        A = toml_basis(arm3_physics_text(target), truth["q"], truth["qd"], truth["qacc"])
        y = truth["tau"][:, TORQUES.index(target)]
        w, *_ = np.linalg.lstsq(A, y, rcond=None)
        assert np.abs(A @ w - y).max() < 1e-9 * y.std()
    # and one term short it does not: the check can fail
    A = toml_basis(arm3_physics_text(target), truth["q"], truth["qd"], truth["qacc"])[:, 1:]
    w, *_ = np.linalg.lstsq(A, y, rcond=None)
    assert np.abs(A @ w - y).max() > 1e-3 * y.std()


def test_columns_sampling_and_determinism():
    traj, truth = run_arm3("sin", 2.0, 0)
    assert list(traj.columns) == [*JOINTS, *TORQUES]
    assert len(traj) == 500 and traj.dt == pytest.approx(1 / 250)
    assert traj.meta["plant"] == "arm3" and Arm3Params.from_dict(traj.meta["params"]) == P
    again, _ = run_arm3("sin", 2.0, 0)
    other, _ = run_arm3("sin", 2.0, 1)
    for n in traj.columns:
        np.testing.assert_array_equal(traj.column(n), again.column(n))
    assert not np.allclose(traj.column("q2"), other.column("q2"))


def test_encoders_are_quantised_and_torque_noise_has_its_std():
    p = P.replace(noise_std=0.0, counts_per_rev=4096)
    traj, truth = run_arm3("sin", 8.0, 2, p)
    step = 2 * math.pi / 4096
    for i, n in enumerate(JOINTS):
        q = traj.column(n)
        np.testing.assert_allclose(q / step, np.round(q / step), atol=1e-9)
        assert np.abs(q - truth["q"][:, i]).max() <= 0.5 * step + 1e-12
    for i, n in enumerate(TORQUES):
        noise = traj.column(n) - truth["tau"][:, i]
        assert noise.std() == pytest.approx(P.torque_noise_std[i], rel=0.05)


def test_reference_stays_in_its_posture_range_and_tracking_follows():
    ranges = ARM3_EXCITATIONS["sin"]
    ref = reference(30.0, 4, ranges)
    for j, (lo, hi) in enumerate(ranges):
        assert ref[:, j].min() >= lo - 1e-12 and ref[:, j].max() <= hi + 1e-12
        assert ref[:, j].max() - ref[:, j].min() > 0.6 * (hi - lo)
    res = simulate(P, ref, 0)
    assert np.abs(res.truth["q"] - ref).max() < 0.1
    assert (np.abs(res.truth["tau"]) < np.asarray(P.tau_max)).all()   # the limits never act


def test_bad_parameters_and_inputs_give_one_line():
    for changes, word in (({"m2": -1.0}, "m2"), ({"gear": (1.0, 2.0)}, "gear"),
                          ({"damping": (1.0, -1.0, 0.0)}, "damping"), ({"c2": 0.9}, "c2"),
                          ({"I3": (1.0, 0.1, 0.1)}, "triangle"), ({"counts_per_rev": 1.5}, "counts")):
        with pytest.raises(DfsbError, match=word) as info:
            P.replace(**changes)
        assert "\n" not in str(info.value) and "Arm3Params" in str(info.value)
    with pytest.raises(DfsbError, match="posture ranges"):
        reference(1.0, 0, ((0, 1), (1, 0), (0, 1)))
    with pytest.raises(DfsbError, match="unknown arm3 excitation"):
        run_arm3("whirl", 1.0, 0)
    with pytest.raises(DfsbError, match="torques"):
        arm3_physics_text("tau4")


def test_cli_simulate_arm3(tmp_path, capsys):
    out = tmp_path / "arm.csv"
    assert main(["simulate", "--plant", "arm3", "--excitation", "reach", "--duration", "0.4",
                 "--seed", "2", "--out", str(out), "--plot"]) == 0
    traj = load_trajectory(out)
    assert list(traj.columns) == [*JOINTS, *TORQUES] and len(traj) == 100
    assert out.with_suffix(".png").stat().st_size > 1000
    assert main(["simulate", "--plant", "arm3", "--excitation", "trw", "--duration", "1",
                 "--out", str(tmp_path / "x.csv")]) == 2
    assert "unknown arm3 excitation" in capsys.readouterr().err
