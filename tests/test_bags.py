"""ROS 2 bags in: bags written by rosbags' own writer (SQLite and MCAP), read back through the CLI."""

import json

import numpy as np
import pytest

from dfsb.cli import main
from dfsb.data import load_trajectory, save_trajectory
from dfsb.errors import DataError

from test_cli import PHYSICS, mass_spring

rosbags = pytest.importorskip("rosbags")
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

TS = get_typestore(Stores.ROS2_HUMBLE)
JointState = TS.types["sensor_msgs/msg/JointState"]
Float64 = TS.types["std_msgs/msg/Float64"]
Header = TS.types["std_msgs/msg/Header"]
Time = TS.types["builtin_interfaces/msg/Time"]
T0_NS = 1_700_000_000 * 10**9


def write_bag(path, traj, storage, stamps_ns=None, log_jitter_ns=0, seed=0):
    """/joint_states (joint 'slider': position q, effort f) and /force (Float64 f) per sample;
    header stamps `stamps_ns`, log times jittered after them, /force logged at the stamp."""
    rng = np.random.default_rng(seed)
    n = len(traj)
    if stamps_ns is None:
        stamps_ns = T0_NS + np.round(traj.t * 1e9).astype(np.int64)
    q, f = traj.column("q"), traj.column("f")
    v = np.gradient(q, traj.t)
    with Writer(path, version=9, storage_plugin=storage) as w:
        js = w.add_connection("/joint_states", JointState.__msgtype__, typestore=TS)
        force = w.add_connection("/force", Float64.__msgtype__, typestore=TS)
        for k in range(n):
            s = int(stamps_ns[k])
            stamp = Time(sec=s // 10**9, nanosec=s % 10**9)
            msg = JointState(header=Header(stamp=stamp, frame_id="base"), name=["slider"],
                             position=np.array([q[k]]), velocity=np.array([v[k]]),
                             effort=np.array([f[k]]))
            w.write(force, s, TS.serialize_cdr(Float64(data=float(f[k])), Float64.__msgtype__))
            log = s + int(rng.integers(0, log_jitter_ns + 1))
            w.write(js, log, TS.serialize_cdr(msg, JointState.__msgtype__))
    return path


def run(capsys, *args):
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("storage", [StoragePlugin.SQLITE3, StoragePlugin.MCAP])
def test_bag_columns_are_the_written_values(tmp_path, storage):
    traj = mass_spring(n=200, seed=0)
    bag = write_bag(tmp_path / "bag", traj, storage, log_jitter_ns=300_000)
    back = load_trajectory(bag, topics=["/joint_states", "/force"])
    assert set(back.columns) == {"slider", "slider_velocity", "slider_effort", "force"}
    np.testing.assert_allclose(back.t, traj.t - traj.t[0], atol=1e-9)
    np.testing.assert_array_equal(back.column("slider"), traj.column("q"))
    np.testing.assert_array_equal(back.column("slider_effort"), traj.column("f"))
    np.testing.assert_array_equal(back.column("slider_velocity"), np.gradient(traj.column("q"), traj.t))
    np.testing.assert_array_equal(back.column("force"), traj.column("f"))
    only = load_trajectory(bag)   # the bag's only JointState topic by default
    assert set(only.columns) == {"slider", "slider_velocity", "slider_effort"}


def test_fit_on_sqlite_bag_evaluate_on_mcap_equals_the_csv_path(tmp_path, capsys):
    train, test = mass_spring(seed=0), mass_spring(seed=1)
    bag = write_bag(tmp_path / "train_bag", train, StoragePlugin.SQLITE3, log_jitter_ns=500_000)
    mcap_dir = write_bag(tmp_path / "test_bag", test, StoragePlugin.MCAP)
    mcap_file = next(mcap_dir.glob("*.mcap"))
    csv = tmp_path / "test.csv"
    t = test.t - test.t[0]
    from dfsb.data import Trajectory
    save_trajectory(Trajectory(t=t, columns={"slider": test.column("q"),
                                             "force": test.column("f")}), csv)
    phys = tmp_path / "m.toml"
    phys.write_text(PHYSICS.replace('"q"', '"slider"'))
    model = tmp_path / "m.pt"
    topics = ("--topic", "/joint_states", "--topic", "/force")
    code, _, err = run(capsys, "fit", "--data", bag, *topics, "--task", "forward",
                       "--target", "slider", "--positions", "slider", "--input", "force",
                       "--model", "sp", "--physics", phys, "--lags", 5, "--max-points", 150,
                       "--max-iter", 20, "--quiet", "--out", model)
    assert code == 0, err
    scores = []
    for data, extra in ((mcap_dir, topics), (mcap_file, topics), (csv, ())):
        code, out, err = run(capsys, "evaluate", "--model", model, "--data", data, *extra,
                             "--kstep", 10, "--json")
        assert code == 0, err
        scores.append(json.loads(out))
    assert scores[0] == scores[1] == scores[2]
    assert scores[0]["nrmse"] < 0.2


def test_irregular_bag_needs_resample_and_gets_it(tmp_path, capsys):
    traj = mass_spring(n=400, seed=2)
    rng = np.random.default_rng(5)
    steps = rng.integers(7_000_000, 13_000_001, size=len(traj) - 1)
    stamps = T0_NS + np.concatenate([[0], np.cumsum(steps)])
    bag = write_bag(tmp_path / "bag", traj, StoragePlugin.MCAP, stamps_ns=stamps)
    with pytest.raises(DataError, match="uneven time step.*--resample"):
        load_trajectory(bag)
    notes = []
    back = load_trajectory(bag, resample=100.0, note=notes.append)
    t_raw = (stamps - stamps[0]) * 1e-9
    np.testing.assert_allclose(back.column("slider"), np.interp(back.t, t_raw, traj.column("q")))
    assert back.dt == pytest.approx(0.01)
    info = back.meta["resample"]
    assert info["largest_gap_s"] == pytest.approx(steps.max() * 1e-9)
    assert len(notes) == 1 and "linear" in notes[0] and "100 Hz" in notes[0]


def test_bag_errors_are_one_line(tmp_path):
    traj = mass_spring(n=50, seed=0)
    bag = write_bag(tmp_path / "bag", traj, StoragePlugin.SQLITE3)
    with pytest.raises(DataError, match=r"no topic /nope \(topics: /force \(std_msgs/msg/Float64\)"):
        load_trajectory(bag, topics=["/nope"])
    with pytest.raises(DataError, match="first --topic must be a sensor_msgs/msg/JointState"):
        load_trajectory(bag, topics=["/force"])
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(b"not an mcap file at all")
    with pytest.raises(DataError, match="cannot read the ROS 2 bag"):
        load_trajectory(broken)
    with pytest.raises(DataError, match="--topic applies to ROS 2 bags"):
        csv = tmp_path / "x.csv"
        save_trajectory(traj, csv)
        load_trajectory(csv, topics=["/joint_states"])


def test_joints_by_name_whatever_their_order_and_command_topics_apart(tmp_path):
    """Drivers may reorder JointState names; a JointState command topic gets its own columns."""
    path = tmp_path / "bag"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        js = w.add_connection("/joint_states", JointState.__msgtype__, typestore=TS)
        cmd = w.add_connection("/arm/cmd", JointState.__msgtype__, typestore=TS)
        arr_t = TS.types["std_msgs/msg/Float64MultiArray"]
        layout = TS.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
        arr = w.add_connection("/u", arr_t.__msgtype__, typestore=TS)
        for k in range(6):
            s = T0_NS + k * 5_000_000
            names = ["shoulder", "elbow"] if k % 2 == 0 else ["elbow", "shoulder"]
            pos = {"shoulder": 1.0 + k, "elbow": -2.0 * k}
            stamp = Time(sec=s // 10**9, nanosec=s % 10**9)
            if k < 5:   # the command stops early: held from then on
                c = JointState(header=Header(stamp=stamp, frame_id=""), name=["shoulder", "elbow"],
                               position=np.array([], dtype=np.float64),
                               velocity=np.array([], dtype=np.float64),
                               effort=np.array([0.1 * k, 0.2 * k]))
                w.write(cmd, s, TS.serialize_cdr(c, JointState.__msgtype__))
            w.write(arr, s, TS.serialize_cdr(arr_t(layout=layout, data=np.array([k, -k], float)),
                                             arr_t.__msgtype__))
            m = JointState(header=Header(stamp=stamp, frame_id=""), name=names,
                           position=np.array([pos[n] for n in names]),
                           velocity=np.array([], dtype=np.float64),
                           effort=np.array([10.0 * pos[n] for n in names]))
            w.write(js, s + 1000, TS.serialize_cdr(m, JointState.__msgtype__))
    tr = load_trajectory(path, topics=["/joint_states", "/arm/cmd", "/u"])
    assert list(tr.columns) == ["shoulder", "elbow", "shoulder_effort", "elbow_effort",
                                "arm/cmd/shoulder_effort", "arm/cmd/elbow_effort", "u/0", "u/1"]
    np.testing.assert_array_equal(tr.column("u/1"), -np.arange(6.0))
    np.testing.assert_array_equal(tr.column("shoulder"), 1.0 + np.arange(6))
    np.testing.assert_array_equal(tr.column("elbow_effort"), -20.0 * np.arange(6))
    np.testing.assert_allclose(tr.column("arm/cmd/elbow_effort"), 0.2 * np.array([0, 1, 2, 3, 4, 4]))
    np.testing.assert_allclose(tr.t, 0.005 * np.arange(6))
    with pytest.raises(DataError, match="carries its own time stamps"):
        load_trajectory(path, time="stamp")
