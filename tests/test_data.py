"""Tests of the data layer: files, validation at the boundary, history windows (eq. 5)."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from hypothesis import given, settings, strategies as st

from dfsb import data as D
from dfsb.data import (
    DEFAULT_MAX_POINTS,
    Trajectory,
    WindowSpec,
    Windows,
    load_trajectory,
    make_windows,
    save_trajectory,
)
from dfsb.errors import DataError, DfsbError

REPO = Path(__file__).resolve().parents[1]


def _emps_file() -> Path | None:
    candidates = []
    if os.environ.get("DFSB_EMPS"):
        candidates.append(Path(os.environ["DFSB_EMPS"]))
    for root in (REPO / "data" / "emps", REPO / "shared" / "data" / "emps",
                 REPO.parent / "shared" / "data" / "emps"):
        candidates.append(root / "DATA_EMPS.mat")
    return next((p for p in candidates if p.is_file()), None)


def ramp(i: int, T: int, dt: float = 0.1) -> Trajectory:
    """Tiny hand-checkable trajectory number i: values encode (file, step k)."""
    k = np.arange(T, dtype=float)
    return Trajectory(
        t=dt * k,
        columns={
            "a": 1000.0 * i + k**2,     # forward target: a_{k+1} - a_k = 2k + 1
            "b": 1000.0 * i + 10 * k,
            "u": -(1000.0 * i + k),
            "f": 1000.0 * i + 7 * k,    # inverse target
        },
        source=f"ramp{i}",
    )


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: (p.read_bytes() if p.is_file() else None) for p in sorted(folder.iterdir())}


def raises_data_error(path, *args, match=None) -> str:
    """Load `path`, expect a one-line DataError naming the file; return the message."""
    with pytest.raises(DataError) as info:
        load_trajectory(path, *args)
    msg = str(info.value)
    assert str(path) in msg
    assert "\n" not in msg
    if match is not None:
        assert match in msg, msg
    return msg


# --------------------------------------------------------------------------- round trips


def random_traj(rng, T=57) -> Trajectory:
    return Trajectory(
        t=0.01 * np.arange(T) + 3.0,
        columns={
            "theta": rng.normal(size=T),
            "alpha": rng.normal(size=T) * 1e-300,
            "file": rng.normal(size=T) * 1e12,     # collides with np.savez(file=...)
            "u": np.round(rng.normal(size=T), 3),
        },
        source="mem",
        meta={"plant": {"L1": 0.2, "name": "furuta"}, "seed": 3, "ok": True,
              "list": [1, 2.5, "x"], "np": np.float64(1.5)},
    )


@pytest.mark.parametrize("ext", [".npz", ".csv"])
def test_round_trip(tmp_path, ext):
    tr = random_traj(np.random.default_rng(0))
    path = tmp_path / f"traj{ext}"
    save_trajectory(tr, path)
    assert sorted(os.listdir(tmp_path)) == [path.name]   # no temp file left
    back = load_trajectory(path, required=["theta", "u"])
    assert back.source == str(path)
    np.testing.assert_array_equal(back.t, tr.t)
    assert list(back.columns) == list(tr.columns)         # order kept
    for name in tr.columns:
        np.testing.assert_array_equal(back.columns[name], tr.columns[name])
        assert back.columns[name].dtype == np.float64
    expected_meta = dict(tr.meta, np=1.5)
    assert back.meta == expected_meta
    assert back.dt == pytest.approx(0.01)


@pytest.mark.parametrize("ext", [".npz", ".csv"])
def test_round_trip_empty_meta_and_overwrite(tmp_path, ext):
    rng = np.random.default_rng(1)
    path = tmp_path / f"x{ext}"
    first = random_traj(rng)
    save_trajectory(first, path)
    second = Trajectory(t=np.arange(4.0), columns={"q": np.arange(4.0) ** 2})
    save_trajectory(second, path)                          # replaces atomically
    back = load_trajectory(path)
    assert back.meta == {}
    assert list(back.columns) == ["q"]
    np.testing.assert_array_equal(back.column("q"), [0, 1, 4, 9])
    assert sorted(os.listdir(tmp_path)) == [path.name]


def test_csv_hand_written(tmp_path):
    path = tmp_path / "hand.csv"
    path.write_text('# meta: {"gain": 2.0, "note": "a, b"}\n'
                    "t , q,u\n0,1.5,2\n0.5, 2.5 ,3\n\n1.0,3.5,4\n")
    tr = load_trajectory(path, required=["q", "u"])
    assert tr.meta == {"gain": 2.0, "note": "a, b"}
    np.testing.assert_array_equal(tr.t, [0, 0.5, 1.0])
    np.testing.assert_array_equal(tr.column("q"), [1.5, 2.5, 3.5])
    assert tr.dt == 0.5 and len(tr) == 3


def test_mat_and_npz_scalars_go_to_meta(tmp_path):
    T = 20
    mat = tmp_path / "x.mat"
    scipy.io.savemat(mat, {"t": np.arange(T)[:, None] * 0.1, "q": np.ones((1, T)),
                           "gain": 2.5, "label": "hello"})
    tr = load_trajectory(mat, required=["q"])
    assert tr.meta == {"gain": 2.5, "label": "hello"}
    assert list(tr.columns) == ["q"]
    npz = tmp_path / "x.npz"
    np.savez(npz, t=np.arange(T) * 0.1, q=np.ones((T, 1)), gain=np.float64(3.0))
    tr = load_trajectory(npz)
    assert tr.meta == {"gain": 3.0} and tr.column("q").shape == (T,)


def test_emps_mat_loads():
    path = _emps_file()
    if path is None:
        pytest.skip("DATA_EMPS.mat not found (set DFSB_EMPS)")
    tr = load_trajectory(path, required=["qm", "vir"])
    assert set(tr.columns) == {"qm", "qg", "vir"}
    assert len(tr) == 24841
    assert tr.dt == pytest.approx(1e-3, rel=1e-4)          # uneven by ~4e-5: tolerated
    assert tr.meta["gtau"] == pytest.approx(35.15065188)
    assert set(tr.meta) == {"gtau", "kp", "kv"}
    assert -1e-3 < tr.column("qm").min() and tr.column("qm").max() < 0.25   # metres
    spec = WindowSpec("inverse", "vir", ("qm",), lags=10)
    w = make_windows([tr], spec)
    assert w.X.shape == (DEFAULT_MAX_POINTS, 11)


def test_column_error_lists_available():
    tr = ramp(0, 5)
    assert tr.column("t") is tr.t
    with pytest.raises(DataError, match=r"ramp0: no column 'z' \(available: t, a, b, u, f\)"):
        tr.column("z")


# --------------------------------------------------------------------------- windows


def test_spec_layout_and_dim():
    spec = WindowSpec("forward", "a", ["a", "b"], ["u"], lags=2, input_lags=1)
    assert spec.positions == ("a", "b") and spec.inputs == ("u",)
    assert spec.layout == {"a": slice(0, 3), "b": slice(3, 6), "u": slice(6, 8)}
    assert spec.dim == 8
    assert hash(spec) == hash(WindowSpec(**dataclasses.asdict(spec)))
    assert WindowSpec("inverse", "f", ("a",)).dim == 11


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(task="sideways", target="a", positions=("a",)), "unknown task"),
        (dict(task="forward", target="a", positions=("a",), lags=0), "lags must be >= 1"),
        (dict(task="forward", target="a", positions=("a",), input_lags=-1), "input_lags"),
        (dict(task="forward", target="a", positions=("a",), lags=2.0), "integer"),
        (dict(task="forward", target="u", positions=("a",), inputs=("u",)), "one of the positions"),
        (dict(task="inverse", target="a", positions=("a",)), "cannot be a position"),
        (dict(task="inverse", target="f", positions=("a",), inputs=("f",)), "cannot also be an input"),
        (dict(task="forward", target="a", positions=()), "at least one position"),
        (dict(task="forward", target="a", positions=("a", "a")), "twice"),
        (dict(task="forward", target="a", positions=("a",), inputs=("a",)), "both a position"),
        (dict(task="forward", target="t", positions=("t",)), "time column"),
    ],
)
def test_spec_validation(kwargs, match):
    with pytest.raises(DfsbError, match=match):
        WindowSpec(**kwargs)


def test_forward_windows_by_hand():
    spec = WindowSpec("forward", "a", ("a", "b"), ("u",), lags=2, input_lags=1)
    w = make_windows([ramp(0, 6), ramp(1, 5)], spec, max_points=None)
    assert isinstance(w, Windows) and w.dt == pytest.approx(0.1)
    # file 0: k = 2, 3, 4 (max(M, L) .. T-2); file 1: k = 2, 3
    np.testing.assert_array_equal(w.origin, [[0, 2], [0, 3], [0, 4], [1, 2], [1, 3]])
    np.testing.assert_array_equal(
        w.X[:3],
        [
            # a_k, a_{k-1}, a_{k-2} | b_k, b_{k-1}, b_{k-2} | u_k, u_{k-1}
            [4, 1, 0, 20, 10, 0, -2, -1],
            [9, 4, 1, 30, 20, 10, -3, -2],
            [16, 9, 4, 40, 30, 20, -4, -3],
        ],
    )
    np.testing.assert_array_equal(w.X[3], [1004, 1001, 1000, 1020, 1010, 1000, -1002, -1001])
    np.testing.assert_array_equal(w.y, [5, 7, 9, 5, 7])    # a_{k+1} - a_k = 2k + 1
    # no window mixes the two files: every entry carries its file's thousand
    for row, (i, _) in zip(w.X, w.origin):
        assert np.all(np.abs(row) // 1000 == i)


def test_inverse_windows_by_hand():
    spec = WindowSpec("inverse", "f", ("a", "b"), ("u",), lags=2, input_lags=1)
    w = make_windows([ramp(0, 6), ramp(1, 5)], spec, max_points=None)
    # k = max(M-1, L) = 1 .. T-2
    np.testing.assert_array_equal(
        w.origin, [[0, 1], [0, 2], [0, 3], [0, 4], [1, 1], [1, 2], [1, 3]]
    )
    np.testing.assert_array_equal(
        w.X[:4],
        [
            # a_{k+1}, a_k, a_{k-1} | b_{k+1}, b_k, b_{k-1} | u_k, u_{k-1}
            [4, 1, 0, 20, 10, 0, -1, 0],
            [9, 4, 1, 30, 20, 10, -2, -1],
            [16, 9, 4, 40, 30, 20, -3, -2],
            [25, 16, 9, 50, 40, 30, -4, -3],
        ],
    )
    np.testing.assert_array_equal(w.X[-1], [1016, 1009, 1004, 1040, 1030, 1020, -1003, -1002])
    np.testing.assert_array_equal(w.y, [7, 14, 21, 28, 1007, 1014, 1021])  # f_k
    for row, (i, _) in zip(w.X, w.origin):
        assert np.all(np.abs(row) // 1000 == i)


def test_inverse_input_lags_bound_first_step():
    spec = WindowSpec("inverse", "f", ("a",), ("u",), lags=1, input_lags=3)
    w = make_windows([ramp(0, 7)], spec, max_points=None)
    np.testing.assert_array_equal(w.origin[:, 1], [3, 4, 5])
    np.testing.assert_array_equal(w.X[0], [16, 9, -3, -2, -1, 0])


def test_windows_match_a_naive_loop():
    rng = np.random.default_rng(2)
    trajs = [Trajectory(t=np.arange(T) * 0.02,
                        columns={"p": rng.normal(size=T), "r": rng.normal(size=T),
                                 "u": rng.normal(size=T), "f": rng.normal(size=T)})
             for T in (40, 31)]
    for task, target, M, L in (("forward", "r", 4, 2), ("inverse", "f", 3, 5)):
        spec = WindowSpec(task, target, ("p", "r"), ("u",), lags=M, input_lags=L)
        w = make_windows(trajs, spec, max_points=None)
        rows, ys = [], []
        for tr in trajs:
            s = 0 if task == "forward" else 1
            for k in range(spec.first_step, len(tr) - 1):
                x = [tr.column(q)[k + s - j] for q in ("p", "r") for j in range(M + 1)]
                x += [tr.column("u")[k - j] for j in range(L + 1)]
                rows.append(x)
                tgt = tr.column(target)
                ys.append(tgt[k + 1] - tgt[k] if task == "forward" else tgt[k])
        np.testing.assert_array_equal(w.X, np.array(rows))
        np.testing.assert_array_equal(w.y, ys)


def test_max_points_exact_and_even():
    trajs = [ramp(i, T) for i, T in enumerate((100, 200, 300))]
    spec = WindowSpec("forward", "a", ("a",), lags=2)
    full = make_windows(trajs, spec, max_points=None)
    counts = np.array([97, 197, 297])
    assert len(full) == counts.sum() == 591
    w = make_windows(trajs, spec, max_points=100)
    assert w.X.shape == (100, 3) and w.y.shape == (100,) and w.origin.shape == (100, 2)
    # positions in the concatenation: strictly increasing, gaps of 5 or 6 (591/100)
    offsets = np.concatenate([[0], np.cumsum(counts)])[:-1]
    glob = offsets[w.origin[:, 0]] + w.origin[:, 1] - spec.first_step
    gaps = np.diff(glob)
    assert gaps.min() >= 5 and gaps.max() <= 6
    assert glob[0] <= 6 and glob[-1] >= 591 - 7
    # each file gets its share, within one window
    share = np.bincount(w.origin[:, 0], minlength=3)
    assert np.all(np.abs(share - 100 * counts / counts.sum()) <= 1)
    # the kept windows are the full set's rows, deterministic
    np.testing.assert_array_equal(w.X, full.X[glob])
    np.testing.assert_array_equal(make_windows(trajs, spec, max_points=100).X, w.X)
    assert len(make_windows(trajs, spec, max_points=591)) == 591
    assert len(make_windows(trajs, spec, max_points=10_000)) == 591
    assert len(make_windows(trajs, spec)) == 591 < DEFAULT_MAX_POINTS
    with pytest.raises(DfsbError, match="max_points"):
        make_windows(trajs, spec, max_points=0)


def test_windows_never_cross_files_under_cap():
    trajs = [ramp(i, 30) for i in range(4)]
    spec = WindowSpec("inverse", "f", ("a", "b"), ("u",), lags=3, input_lags=2)
    w = make_windows(trajs, spec, max_points=17)
    assert len(w) == 17
    for row, (i, k) in zip(w.X, w.origin):
        assert np.all(np.abs(row) // 1000 == i)
        assert row[0] == 1000 * i + (k + 1) ** 2               # newest a is a_{k+1}


# --------------------------------------------------------------------------- bad inputs


def write_csv(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_bad_files(tmp_path):
    good = "t,q\n0,1\n1,2\n2,3\n"
    cases = {
        "missing.csv": (None, "file not found"),
        "folder.csv": ("DIR", "is a directory"),
        "data.txt": (good, "unknown file type '.txt'"),
        "empty.csv": ("", "file is empty"),
        "empty.npz": (b"", "file is empty"),
        "empty.mat": (b"", "file is empty"),
        "junk.npz": (b"this is not a zip", "not a valid npz archive (not a zip file)"),
        "junk.mat": (b"this is not a mat file at all" * 10, "not a valid MAT file"),
        "binary.csv": (b"\xff\xfe\x00\x81t,q\n", "not a valid CSV file"),
        "notime.csv": ("x,q\n0,1\n1,2\n", "no time column 't' (columns: x, q)"),
        "headeronly.csv": ("t,q\n", "header but no data rows"),
        "commentonly.csv": ("# nothing here\n", "no header row"),
        "ragged.csv": ("t,q\n0,1\n1,2,3\n", "line 3 has 3 fields, the header has 2"),
        "text.csv": ("t,q\n0,1\n1,abc\n", "line 3, column 'q': 'abc' is not a number"),
        "hole.csv": ("t,q\n0,1\n1,\n", "line 3, column 'q': an empty field"),
        "dupe.csv": ("t,q,q\n0,1,1\n1,2,2\n", "repeats column 'q'"),
        "badmeta.csv": ("# meta: {oops\nt,q\n0,1\n1,2\n", "meta is not valid JSON"),
        "unsorted.csv": ("t,q\n0,1\n1,2\n0.5,3\n", "not strictly increasing at row 2"),
        "repeated.csv": ("t,q\n0,1\n1,2\n1,3\n", "not strictly increasing at row 2"),
        "uneven.csv": ("t,q\n0,1\n1,2\n2,3\n4,4\n5,5\n", "uneven time step: t[3]-t[2]=2"),
        "nant.csv": ("t,q\n0,1\nnan,2\n2,3\n", "nant.csv: column 't' has NaN at row 1"),
        "inft.csv": ("t,q\n0,1\n1,2\ninf,3\n", "column 't' has Inf at row 2"),
        "truncated.npz": (b"PK\x03\x04" + b"\x00" * 40, "not a valid npz archive"),
        "onesample.csv": ("t,q\n0,1\n", "needs at least 2 samples, got 1"),
    }
    for name, (content, match) in cases.items():
        path = tmp_path / name
        if content == "DIR":
            path.mkdir()
        elif isinstance(content, bytes):
            path.write_bytes(content)
        elif content is not None:
            path.write_text(content)
        before = snapshot(tmp_path)
        raises_data_error(path, match=match)
        assert snapshot(tmp_path) == before                      # loading writes nothing


def test_bad_npz(tmp_path):
    T = 10
    t = np.arange(T) * 0.1
    cases = {
        "notime.npz": (dict(q=np.ones(T)), "no time column 't' (columns: q)"),
        "ragged.npz": (dict(t=t, q=np.ones(T - 1)), "ragged columns: 't' has 10 samples but 'q' has 9"),
        "matrix.npz": (dict(t=t, q=np.ones((T, 3))), "array 'q' has shape (10, 3), expected a column vector"),
        "cube.npz": (dict(t=t, q=np.ones((T, 1, 1))), "array 'q' has shape (10, 1, 1)"),
        "text.npz": (dict(t=t, q=np.array(["a"] * T)), "array 'q' holds text"),
        "complex.npz": (dict(t=t, q=np.ones(T) * 1j), "array 'q' is complex"),
        "inf.npz": (dict(t=t, q=np.r_[np.ones(5), np.inf, np.ones(4)]), "column 'q' has Inf at row 5 (t=0.5)"),
        "nan.npz": (dict(t=t, q=np.r_[np.ones(3), np.nan, np.ones(6)]), "column 'q' has NaN at row 3 (t=0.3)"),
        "nothing.npz": (dict(), "contains no arrays"),
    }
    for name, (arrays, match) in cases.items():
        path = tmp_path / name
        np.savez(path, **arrays)
        raises_data_error(path, ["q"], match=match)
    # pickled object arrays are refused, a bare .npy renamed .npz is not an archive
    path = tmp_path / "pickle.npz"
    np.savez(path, t=t, q=np.array([{"a": 1}] * T, dtype=object))
    raises_data_error(path, match="not a valid npz archive")
    path = tmp_path / "single.npz"
    with open(path, "wb") as fh:
        np.save(fh, t)
    raises_data_error(path, match="not a valid npz archive (a single .npy array)")
    # a NaN in a column that is not required does not block the file
    path = tmp_path / "nan_unused.npz"
    np.savez(path, t=t, q=np.ones(T), junk=np.full(T, np.nan))
    assert load_trajectory(path, ["q"]).column("q").shape == (T,)


def test_bad_mat(tmp_path):
    T = 10
    t = np.arange(T)[:, None] * 0.1
    cases = {
        "notime.mat": (dict(q=np.ones((T, 1))), "no time column 't' (columns: q)"),
        "ragged.mat": (dict(t=t, q=np.ones((T + 2, 1))), "ragged columns"),
        "matrix.mat": (dict(t=t, q=np.ones((T, 2))), "variable 'q' has shape (10, 2), expected a column vector"),
        "cell.mat": (dict(t=t, q=np.array([[1, "a"]], dtype=object)), "variable 'q' is a cell/object array"),
        "missing.mat": (dict(t=t, r=np.ones((T, 1))), "missing column 'q' (available: t, r)"),
        "nan.mat": (dict(t=t, q=np.r_[np.ones(8), np.nan, 1.0][:, None]), "column 'q' has NaN at row 8"),
    }
    for name, (arrays, match) in cases.items():
        path = tmp_path / name
        scipy.io.savemat(path, arrays)
        raises_data_error(path, ["q"], match=match)


def test_time_jitter_tolerated(tmp_path):
    rng = np.random.default_rng(3)
    T = 500
    t = 0.001 * np.arange(T) + 1e-7 * rng.uniform(-1, 1, T)   # 1e-4 relative
    tr = Trajectory(t=t, columns={"q": np.ones(T)}, source="jitter")
    assert tr.dt == pytest.approx(0.001, rel=1e-6)
    t[250] += 5e-6                                            # 5e-3 relative: refused
    with pytest.raises(DataError, match="jitter: uneven time step: t\\[250\\]-t\\[249\\]"):
        Trajectory(t=t, columns={"q": np.ones(T)}, source="jitter")


def test_missing_required_columns_listed(tmp_path):
    path = write_csv(tmp_path / "few.csv", "t,q,u\n0,1,2\n1,2,3\n")
    msg = raises_data_error(path, ["q", "theta", "alpha"])
    assert msg == f"{path}: missing columns 'theta', 'alpha' (available: t, q, u)"


def test_make_windows_errors_name_the_file(tmp_path):
    spec = WindowSpec("forward", "a", ("a",), ("u",), lags=5)
    short = ramp(0, 6)
    short.source = "short.csv"
    with pytest.raises(DataError) as info:
        make_windows([ramp(1, 50), short], spec)
    assert str(info.value) == (
        "short.csv: too few samples for lags=5, input_lags=0: 6 samples, "
        "the forward task needs at least 7"
    )
    assert len(make_windows([ramp(0, 7)], spec)) == 1
    inv = WindowSpec("inverse", "f", ("a",), lags=5)
    assert len(make_windows([ramp(0, 6)], inv)) == 1         # k = 4 only
    with pytest.raises(DataError, match="ramp0: too few samples .* needs at least 6"):
        make_windows([ramp(0, 5)], inv)

    with pytest.raises(DataError, match=r"ramp0: no column 'x' \(available: t, a, b, u, f\)"):
        make_windows([ramp(0, 20)], WindowSpec("forward", "a", ("a",), ("x",)))

    bad = ramp(0, 20)
    bad.columns["u"][13] = np.nan
    bad.source = "bad.npz"
    with pytest.raises(DataError, match=r"bad.npz: column 'u' has NaN at row 13 \(t=1.3\)"):
        make_windows([bad], spec)
    make_windows([bad], WindowSpec("forward", "a", ("a", "b"), lags=2))   # u unused: fine

    slow = ramp(1, 20, dt=0.2)
    slow.source = "slow.csv"
    with pytest.raises(DataError, match=r"slow.csv: sampling step 0.2 s differs from 0.1 s of ramp0"):
        make_windows([ramp(0, 20), slow], spec)

    with pytest.raises(DataError, match="no trajectories"):
        make_windows([], spec)


def test_in_memory_validation():
    with pytest.raises(DataError, match="sim: ragged columns: 't' has 5 samples but 'q' has 4"):
        Trajectory(t=np.arange(5.0), columns={"q": np.ones(4)}, source="sim")
    with pytest.raises(DataError, match=r"sim: column 'q' has shape \(5, 2\), expected a vector"):
        Trajectory(t=np.arange(5.0), columns={"q": np.ones((5, 2))}, source="sim")
    with pytest.raises(DataError, match="sim: 't' is the time column"):
        Trajectory(t=np.arange(5.0), columns={"t": np.ones(5)}, source="sim")
    tr = Trajectory(t=np.arange(5), columns={"q": np.arange(5)[:, None]}, source="sim")
    assert tr.t.dtype == np.float64 and tr.column("q").shape == (5,)


# --------------------------------------------------------------------------- saving


def test_save_errors_and_atomicity(tmp_path, monkeypatch):
    tr = ramp(0, 10)
    with pytest.raises(DataError, match=r"x\.txt: cannot save as '\.txt'"):
        save_trajectory(tr, tmp_path / "x.txt")
    with pytest.raises(DataError, match="nowhere/x.npz: cannot write, folder .* does not exist"):
        save_trajectory(tr, tmp_path / "nowhere" / "x.npz")
    bad_meta = Trajectory(t=tr.t, columns=tr.columns, meta={"f": object()}, source="m")
    with pytest.raises(DataError, match="y.csv: meta is not JSON-serialisable"):
        save_trajectory(bad_meta, tmp_path / "y.csv")
    assert list(tmp_path.iterdir()) == []

    # a failure half-way through writing leaves the old file intact and no temp file
    def boom(*args, **kwargs):
        raise OSError(28, "No space left on device")

    kept = set()
    for ext, module, func in ((".npz", D.np.lib.format, "write_array"), (".csv", D.np, "savetxt")):
        path = tmp_path / f"keep{ext}"
        save_trajectory(tr, path)
        kept.add(path.name)
        before = path.read_bytes()
        with monkeypatch.context() as m:
            m.setattr(module, func, boom)
            with pytest.raises(DataError, match=f"keep{ext}: cannot write \\(No space left"):
                save_trajectory(ramp(1, 30), path)
        assert path.read_bytes() == before
        assert {p.name for p in tmp_path.iterdir()} == kept
        np.testing.assert_array_equal(load_trajectory(path).column("a"), tr.column("a"))


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 3), st.integers(0, 2), st.integers(2, 6), st.integers(0, 2 ** 31 - 1))
def test_training_windows_never_leave_their_own_range(n_pos, n_inp, lags, seed):
    """Property: any training windows lie inside their own range; a window moved beyond a
    quantity's max by more than the margin is outside for that quantity, and in the share."""
    rng = np.random.default_rng(seed)
    positions = tuple(f"q{i}" for i in range(n_pos))
    spec = WindowSpec(task="forward", target="q0", positions=positions,
                      inputs=tuple(f"u{i}" for i in range(n_inp)), lags=lags)
    X = rng.normal(size=(50, spec.dim)) * rng.uniform(0.1, 10.0, size=spec.dim)
    ranges = D.window_ranges(X, spec, dt=0.01)
    assert D.outside_ranges(X, spec, 0.01, ranges)["share"] == 0.0
    lo, hi = ranges["q0"]["position"]
    moved = X[:5].copy()
    moved[:, 0] += (hi - lo) * 1.2 + (hi - moved[:, 0])   # q0 newest, velocity grows as well
    out = D.outside_ranges(np.vstack([X, moved]), spec, 0.01, ranges)
    assert out["by"]["q0"]["position"] == pytest.approx(5 / 55)
    assert out["share"] >= 5 / 55 and set(out["by"]) == set(spec.layout)
