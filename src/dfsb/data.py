"""Trajectories and history windows (eq. 5 of the paper).

A :class:`Trajectory` is one recording sampled at a uniform step: a time column ``t`` and
one float column per measured position and input. Files are NPZ, CSV (header row) or MAT
(column vectors as ``scipy.io.loadmat`` reads them); every problem with a file becomes a
:class:`~dfsb.errors.DataError` whose one-line message names the file and the problem.

The model inputs are *histories of positions*, never differentiated velocities. For a
position q and history length M (``lags``) the block of eq. 5 at step k is, newest first,

    q_{k-} = [q_k, q_{k-1}, ..., q_{k-M}]                       (M + 1 samples)

and the window x_{k-} stacks one such block per position, then one block per input
``u_{k-} = [u_k, ..., u_{k-input_lags}]`` (``input_lags`` = 0: just u_k).

* forward task:  x = [q_{k-} for each position, u_{k-} for each input],
  y_k = target_{k+1} - target_k (the target is one of the positions);
  valid k = max(M, input_lags) .. T-2.
* inverse task:  the position blocks end one step later, [q_{k+1}, q_k, ..., q_{k+1-M}]
  (inverse dynamics needs the acceleration at k, hence q_{k+1}), the input blocks are
  [u_k, ...], and y_k = target_k (an input such as a force, not among the positions nor
  the inputs); valid k = max(M-1, input_lags) .. T-2.

Irregular logs: ``load_trajectory(..., resample=HZ or "auto")`` interpolates every column
linearly onto a uniform grid (:func:`resample_columns`; the report goes to ``meta["resample"]``).
ROS 2 bags (a rosbag2 folder or a ``.mcap`` file) are read by :mod:`dfsb.bags`.

Windows never straddle two trajectories. :func:`make_windows` caps their number
(``max_points``) by taking evenly spaced windows over the concatenation of all files.
"""

from __future__ import annotations

import csv
import io
import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from .errors import DataError, DfsbError

__all__ = [
    "DataError",
    "DEFAULT_MAX_POINTS",
    "Trajectory",
    "WindowSpec",
    "Windows",
    "any_outside",
    "load_trajectory",
    "make_windows",
    "outside_ranges",
    "outside_windows",
    "resample_columns",
    "save_trajectory",
    "window_ranges",
]

#: Default cap on the number of training windows. Exact GP training on 2 cores costs
#: O(n^3) per L-BFGS evaluation (Cholesky ~0.5 s at n = 4000, the whole MLL + gradient a
#: few seconds); 2000 points keep one evaluation well under a second and a fit in minutes.
DEFAULT_MAX_POINTS = 2000

#: Relative tolerance on the sampling step (of the median step): float jitter of logged
#: time stamps is accepted, a missing or repeated sample is not.
TIME_RTOL = 1e-3

_META_KEY = "__meta__"
_META_PREFIX = "# meta:"
_EXTENSIONS = (".npz", ".csv", ".mat")


# --------------------------------------------------------------------------- helpers


def _one_line(text: Any) -> str:
    """Collapse an exception text onto one line."""
    return " ".join(str(text).split())


def _fmt(x: float) -> str:
    return f"{x:.10g}"


def _as_vector(values: Any, name: str, source: str) -> np.ndarray:
    """A 1-D float64 array from a 1-D array or an (n, 1) / (1, n) matrix."""
    arr = np.asarray(values)
    if arr.dtype.kind not in "biuf":
        kind = "complex" if arr.dtype.kind == "c" else f"non-numeric ({arr.dtype})"
        raise DataError(f"{source}: column '{name}' is {kind}, expected real numbers")
    if arr.ndim == 2 and 1 in arr.shape:
        arr = arr.reshape(-1)
    if arr.ndim != 1:
        raise DataError(
            f"{source}: column '{name}' has shape {tuple(arr.shape)}, expected a vector"
        )
    return np.asarray(arr, dtype=np.float64)


def _first_bad(values: np.ndarray) -> int | None:
    bad = ~np.isfinite(values)
    if not bad.any():
        return None
    return int(np.argmax(bad))


def _check_finite(traj: "Trajectory", names: Sequence[str]) -> None:
    """DataError for the first NaN/Inf in the named columns (row = 0-based sample index)."""
    for name in names:
        values = traj.column(name)
        i = _first_bad(values)
        if i is not None:
            what = "NaN" if np.isnan(values[i]) else "Inf"
            when = "" if name == "t" else f" (t={_fmt(traj.t[i])})"
            raise DataError(f"{traj.source}: column '{name}' has {what} at row {i}{when}")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _meta_json(meta: dict, source: str) -> str:
    if not isinstance(meta, dict):
        raise DataError(f"{source}: meta must be a dict, got {type(meta).__name__}")
    try:
        return json.dumps(meta, default=_json_default, allow_nan=True, separators=(",", ":"))
    except (TypeError, ValueError) as exc:
        raise DataError(f"{source}: meta is not JSON-serialisable ({_one_line(exc)})") from None


def _parse_meta(text: str, source: str) -> dict:
    try:
        meta = json.loads(text)
    except ValueError as exc:
        raise DataError(f"{source}: meta is not valid JSON ({_one_line(exc)})") from None
    if not isinstance(meta, dict):
        raise DataError(f"{source}: meta must be a JSON object, got {type(meta).__name__}")
    return meta


# --------------------------------------------------------------------------- Trajectory


@dataclass(eq=False)
class Trajectory:
    """One recording: uniform time ``t`` (T,) and named float columns (T,) each.

    Validated on construction: vectors only, equal lengths, at least 2 samples, ``t``
    finite, strictly increasing and uniform within ``TIME_RTOL`` of the median step.
    NaN/Inf in the other columns are checked where they are used (``load_trajectory``'s
    ``required``, ``make_windows``), so an unused bad column does not block a file.
    """

    t: np.ndarray
    columns: dict[str, np.ndarray]
    source: str = "<memory>"
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.source = str(self.source)
        src = self.source
        if not isinstance(self.columns, dict):
            raise DataError(f"{src}: columns must be a dict of name -> array")
        self.t = _as_vector(self.t, "t", src)
        cols: dict[str, np.ndarray] = {}
        for name, values in self.columns.items():
            if not isinstance(name, str) or not name:
                raise DataError(f"{src}: column names must be non-empty strings, got {name!r}")
            if name == "t":
                raise DataError(f"{src}: 't' is the time column; pass it as t, not in columns")
            cols[name] = _as_vector(values, name, src)
        self.columns = cols
        n = self.t.shape[0]
        for name, values in cols.items():
            if values.shape[0] != n:
                raise DataError(
                    f"{src}: ragged columns: 't' has {n} samples but '{name}' has {values.shape[0]}"
                )
        if self.meta is None:
            self.meta = {}
        if not isinstance(self.meta, dict):
            raise DataError(f"{src}: meta must be a dict, got {type(self.meta).__name__}")
        if n < 2:
            raise DataError(f"{src}: needs at least 2 samples, got {n}")
        _check_finite(self, ["t"])
        steps = np.diff(self.t)
        if not (steps > 0).all():
            i = int(np.argmax(~(steps > 0))) + 1
            raise DataError(
                f"{src}: time column 't' is not strictly increasing at row {i} "
                f"(t[{i - 1}]={_fmt(self.t[i - 1])}, t[{i}]={_fmt(self.t[i])})"
            )
        h = float(np.median(steps))
        off = np.abs(steps - h) > TIME_RTOL * h
        if off.any():
            i = int(np.argmax(off)) + 1
            raise DataError(
                f"{src}: uneven time step: t[{i}]-t[{i - 1}]={_fmt(steps[i - 1])} differs from "
                f"the median step {_fmt(h)} by more than {TIME_RTOL:g} relative; "
                f"resample it with --resample HZ (or auto: the median rate, {_fmt(1 / h)} Hz)"
            )

    @property
    def dt(self) -> float:
        """The sampling step: mean step (t[-1] - t[0]) / (T - 1)."""
        return float(self.t[-1] - self.t[0]) / (self.t.shape[0] - 1)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def names(self) -> list[str]:
        """All column names, ``t`` first."""
        return ["t", *self.columns]

    def segment(self, start: int, stop: int | None = None, tag: str | None = None) -> "Trajectory":
        """Samples start..stop-1 as a trajectory of their own (e.g. a validation split)."""
        sl = slice(start, stop)
        source = f"{self.source} [{tag}]" if tag else self.source
        return Trajectory(t=self.t[sl], columns={k: v[sl] for k, v in self.columns.items()},
                          source=source, meta=dict(self.meta))

    def column(self, name: str) -> np.ndarray:
        """The column ``name`` (``"t"`` gives the time); DataError listing the available ones."""
        if name == "t":
            return self.t
        try:
            return self.columns[name]
        except KeyError:
            raise DataError(
                f"{self.source}: no column '{name}' (available: {', '.join(self.names)})"
            ) from None


# --------------------------------------------------------------------------- loading


def load_trajectory(path: str | os.PathLike, required: Sequence[str] = (), *, time: str = "t",
                    resample: float | str | None = None, topics: Sequence[str] = (),
                    note: Any = None) -> Trajectory:
    """Read a trajectory from .npz, .csv (header row), .mat or a ROS 2 bag; never writes anything.

    ``required`` columns must exist and be finite (``t`` always is checked). ``time`` names the
    file's time column (seconds), which becomes ``t``. ``resample``: a rate in Hz or ``"auto"``
    (the median rate) puts an irregular log on a uniform grid by linear interpolation
    (:func:`resample_columns`); ``note(line)`` then receives one line saying so.
    Bags (a rosbag2 folder or a ``.mcap`` file): ``topics`` as in :func:`dfsb.bags.read_bag`.
    MAT files: column vectors become columns, 1x1 scalars and strings go to ``meta``.
    NPZ files: key ``__meta__`` holds the JSON metadata; 0-d / size-1 arrays go to ``meta``.
    CSV files: an optional first line ``# meta: {json}``, then a header row, comma separated.
    """
    if isinstance(required, str):
        required = (required,)
    p = Path(path)
    src = str(path)
    ext = p.suffix.lower()
    if not isinstance(time, str) or not time:
        raise DataError(f"{src}: the time column must be a column name, got {time!r}")
    from .bags import is_bag, read_bag
    if is_bag(p):
        if time != "t":
            raise DataError(f"{src}: a ROS 2 bag carries its own time stamps; --time names a "
                            "column of a data file")
        t, cols, meta = read_bag(p, topics, src)
        return _finish(t, cols, meta, src, required, resample, note)
    if topics:
        raise DataError(f"{src}: --topic applies to ROS 2 bags (a rosbag2 folder or a .mcap "
                        "file), not to this file")
    if ext not in _EXTENSIONS:
        raise DataError(
            f"{src}: unknown file type '{p.suffix}' (expected .npz, .csv, .mat, a rosbag2 "
            "folder or .mcap)"
        )
    if not p.exists():
        raise DataError(f"{src}: file not found")
    if p.is_dir():
        raise DataError(f"{src}: is a directory, not a file (nor a rosbag2 folder: no "
                        "metadata.yaml)")
    try:
        size = p.stat().st_size
        with open(p, "rb"):
            pass
    except OSError as exc:
        raise DataError(f"{src}: cannot read ({_one_line(exc.strerror or exc)})") from None
    if size == 0:
        raise DataError(f"{src}: file is empty")
    if ext == ".npz":
        t, cols, meta = _read_npz(p, src, time)
    elif ext == ".csv":
        t, cols, meta = _read_csv(p, src, time)
    else:
        t, cols, meta = _read_mat(p, src, time)
    if t is None:
        names = ", ".join(cols) or "none"
        hint = "; name it with --time COL" if time == "t" else ""
        raise DataError(f"{src}: no time column '{time}' (columns: {names}){hint}")
    if time != "t" and "t" in cols:
        raise DataError(f"{src}: has a column 't' besides the time column '{time}': 't' is "
                        "reserved for the time, rename that column")
    return _finish(t, cols, meta, src, required, resample, note)


def _finish(t, cols, meta, src, required, resample, note) -> Trajectory:
    """The Trajectory of read columns: resampled if asked, required columns checked."""
    if resample is not None:
        t, cols, info = resample_columns(t, cols, resample, src)
        meta = {**meta, "resample": info}
        if note is not None:
            note(f"dfsb: {src}: resampled by {info['method']} interpolation from "
                 f"{info['from_hz']:.6g} Hz (median step) to {info['to_hz']:.6g} Hz, "
                 f"{info['samples_in']} -> {info['samples_out']} samples; largest gap "
                 f"{info['largest_gap_s']:.4g} s at t={info['largest_gap_at_s']:.6g}")
    traj = Trajectory(t=t, columns=cols, source=src, meta=meta)
    missing = [name for name in required if name != "t" and name not in traj.columns]
    if missing:
        raise DataError(
            f"{src}: missing column{'s' if len(missing) > 1 else ''} "
            f"{', '.join(repr(m) for m in missing)} (available: {', '.join(traj.names)})"
        )
    _check_finite(traj, list(dict.fromkeys(required)))
    return traj


def _scalar_meta(name: str, arr: np.ndarray, src: str) -> Any:
    """A JSON-able Python value from a size-1 numeric or string array."""
    value = arr.reshape(-1)[0]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, complex):
        raise DataError(f"{src}: '{name}' is complex, expected real numbers")
    return value


def resample_columns(t, cols: dict, rate: float | str, src: str = "<memory>"):
    """Columns of an irregular log on the uniform grid t_0 + j / rate, j = 0 .. floor((t_end -
    t_0) rate): each column by linear interpolation between its neighbouring samples.

    ``rate``: Hz, or ``"auto"`` for the median rate 1 / median(t_{i+1} - t_i). Returns
    (t, cols, info), info = {method, from_hz, to_hz, samples_in, samples_out, largest_gap_s,
    largest_gap_at_s}; the largest gap is the longest step of the log, bridged by a straight line.
    """
    t = _as_vector(t, "t", src)
    if t.shape[0] < 2:
        raise DataError(f"{src}: needs at least 2 samples to resample, got {t.shape[0]}")
    i = _first_bad(t)
    if i is not None:
        raise DataError(f"{src}: time column has {'NaN' if np.isnan(t[i]) else 'Inf'} at row {i}")
    steps = np.diff(t)
    if not (steps > 0).all():
        i = int(np.argmax(~(steps > 0))) + 1
        raise DataError(f"{src}: time is not strictly increasing at row {i} (t[{i - 1}]="
                        f"{_fmt(t[i - 1])}, t[{i}]={_fmt(t[i])}): cannot resample repeated or "
                        "reordered stamps")
    median = float(np.median(steps))
    if isinstance(rate, str):
        if rate != "auto":
            raise DataError(f"{src}: resample rate must be a number of Hz or 'auto', got {rate!r}")
        rate = 1.0 / median
    rate = float(rate)
    if not np.isfinite(rate) or rate <= 0:
        raise DataError(f"{src}: resample rate must be a positive number of Hz, got {rate!r}")
    span = float(t[-1] - t[0])
    n = int(np.floor(span * rate * (1 + 1e-12))) + 1
    if n < 2:
        raise DataError(f"{src}: a {span:g} s log holds fewer than 2 samples at {rate:g} Hz")
    grid = t[0] + np.arange(n) / rate
    grid[-1] = min(grid[-1], t[-1])
    vectors = {name: _as_vector(v, name, src) for name, v in cols.items()}
    for name, v in vectors.items():
        if v.shape[0] != t.shape[0]:
            raise DataError(f"{src}: ragged columns: 't' has {t.shape[0]} samples but '{name}' "
                            f"has {v.shape[0]}")
    out = {name: np.interp(grid, t, v) for name, v in vectors.items()}
    g = int(np.argmax(steps))
    info = {"method": "linear", "from_hz": 1.0 / median, "to_hz": rate,
            "samples_in": int(t.shape[0]), "samples_out": n,
            "largest_gap_s": float(steps[g]), "largest_gap_at_s": float(t[g])}
    return grid, out, info


def _split_arrays(items: Sequence[tuple[str, np.ndarray]], src: str, what: str, time: str = "t"):
    """Sort named arrays into (t, columns, meta); shape errors name the variable."""
    t = None
    cols: dict[str, np.ndarray] = {}
    meta: dict[str, Any] = {}
    for name, arr in items:
        kind = arr.dtype.kind
        if kind in "US":
            if arr.size == 1:
                meta[name] = _scalar_meta(name, arr, src)
                continue
            if kind == "U" and arr.ndim == 1 and what == "variable":  # MATLAB char matrix
                meta[name] = [str(s) for s in arr]
                continue
            raise DataError(f"{src}: {what} '{name}' holds text, expected numbers")
        if kind not in "biuf":
            desc = {"O": "a cell/object array", "V": "a struct", "c": "complex"}.get(
                kind, f"of type {arr.dtype}"
            )
            raise DataError(f"{src}: {what} '{name}' is {desc}, expected a numeric vector")
        if name != time and arr.size == 1:
            meta[name] = _scalar_meta(name, arr, src)
            continue
        if arr.size == 0:
            raise DataError(f"{src}: {what} '{name}' is empty")
        if arr.ndim == 2 and 1 in arr.shape:
            arr = arr.reshape(-1)
        if arr.ndim != 1:
            raise DataError(
                f"{src}: {what} '{name}' has shape {tuple(arr.shape)}, expected a column vector"
            )
        if name == time:
            t = arr
        else:
            cols[name] = arr
    return t, cols, meta


def _read_npz(p: Path, src: str, time: str = "t"):
    with open(p, "rb") as fh:
        magic = fh.read(6)
    if magic.startswith(b"\x93NUMPY"):
        raise DataError(f"{src}: not a valid npz archive (a single .npy array)")
    if not zipfile.is_zipfile(p):
        raise DataError(f"{src}: not a valid npz archive (not a zip file)")
    try:
        archive = np.load(p, allow_pickle=False)
    except Exception as exc:  # zipfile/pickle/format errors: all mean "not an npz"
        raise DataError(f"{src}: not a valid npz archive ({_one_line(exc)})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise DataError(f"{src}: not a valid npz archive (a single .npy array)")
    items: list[tuple[str, np.ndarray]] = []
    meta_json: dict[str, Any] = {}
    try:
        with archive:
            for name in archive.files:
                arr = archive[name]
                if name == _META_KEY:
                    if arr.dtype.kind != "U" or arr.size != 1:
                        raise DataError(f"{src}: '{_META_KEY}' must hold one JSON string")
                    meta_json = _parse_meta(str(arr.reshape(-1)[0]), src)
                else:
                    items.append((name, arr))
    except DataError:
        raise
    except Exception as exc:
        raise DataError(f"{src}: not a valid npz archive ({_one_line(exc)})") from None
    if not items:
        raise DataError(f"{src}: npz archive contains no arrays")
    t, cols, meta = _split_arrays(items, src, "array", time)
    meta.update(meta_json)
    return t, cols, meta


def _read_mat(p: Path, src: str, time: str = "t"):
    import scipy.io

    try:
        data = scipy.io.loadmat(p)
    except NotImplementedError as exc:  # MATLAB v7.3 = HDF5
        raise DataError(
            f"{src}: unsupported MAT file ({_one_line(exc)}); save it with -v7"
        ) from None
    except Exception as exc:
        raise DataError(f"{src}: not a valid MAT file ({_one_line(exc)})") from None
    items = [(k, np.asarray(v)) for k, v in data.items() if not k.startswith("__")]
    if not items:
        raise DataError(f"{src}: MAT file contains no variables")
    return _split_arrays(items, src, "variable", time)


def _read_csv(p: Path, src: str, time: str = "t"):
    try:
        with open(p, newline="", encoding="utf-8-sig") as fh:
            text = fh.read()
    except UnicodeDecodeError:
        raise DataError(f"{src}: not a valid CSV file (not UTF-8 text)") from None
    try:
        return _parse_csv(text, src, time)
    except csv.Error as exc:
        raise DataError(f"{src}: not a valid CSV file ({_one_line(exc)})") from None


def _parse_csv(text: str, src: str, time: str = "t"):
    meta: dict[str, Any] = {}
    offset = 0  # lines consumed before the csv reader starts
    first, sep, rest = text.partition("\n")
    if first.lstrip().startswith(_META_PREFIX):
        meta = _parse_meta(first.lstrip()[len(_META_PREFIX):].strip(), src)
        text, offset = rest, 1
    reader = csv.reader(io.StringIO(text, newline=""))
    header = None
    header_line = 0
    for row in reader:
        if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
            continue  # blank or comment lines before the header
        header = [c.strip() for c in row]
        header_line = reader.line_num + offset
        break
    if header is None:
        raise DataError(f"{src}: CSV file has no header row")
    for j, name in enumerate(header):
        if not name:
            raise DataError(f"{src}: header (line {header_line}) has an empty name in field {j + 1}")
    dup = [n for i, n in enumerate(header) if n in header[:i]]
    if dup:
        raise DataError(f"{src}: header (line {header_line}) repeats column '{dup[0]}'")
    width = len(header)
    rows: list[list[float]] = []
    for row in reader:
        if not row or all(not c.strip() for c in row):
            continue
        line = reader.line_num + offset
        if len(row) != width:
            raise DataError(f"{src}: line {line} has {len(row)} fields, the header has {width}")
        try:
            rows.append([float(c) for c in row])
        except ValueError:
            for j, c in enumerate(row):
                try:
                    float(c)
                except ValueError:
                    shown = c.strip()[:40]
                    what = "an empty field" if not shown else f"{shown!r} is not a number"
                    raise DataError(f"{src}: line {line}, column '{header[j]}': {what}") from None
    if not rows:
        raise DataError(f"{src}: CSV file has a header but no data rows")
    table = np.array(rows, dtype=np.float64)
    cols = {name: table[:, j].copy() for j, name in enumerate(header)}
    t = cols.pop(time, None)
    return t, cols, meta


# --------------------------------------------------------------------------- saving


def save_trajectory(traj: Trajectory, path: str | os.PathLike) -> None:
    """Write ``traj`` to .npz or .csv (by extension), atomically.

    The data go to a temporary file in the target folder, which then replaces ``path``
    (``os.replace``); on any failure the temporary file is removed and ``path`` untouched.
    ``meta`` is stored as JSON: npz key ``__meta__``; CSV first line ``# meta: {json}``.
    """
    p = Path(path)
    src = str(path)
    ext = p.suffix.lower()
    if ext not in (".npz", ".csv"):
        raise DataError(f"{src}: cannot save as '{p.suffix}' (expected .npz or .csv)")
    if not isinstance(traj, Trajectory):
        raise DataError(f"{src}: expected a Trajectory, got {type(traj).__name__}")
    meta_text = _meta_json(traj.meta, src)
    folder = p.parent if str(p.parent) else Path(".")
    if not folder.is_dir():
        raise DataError(f"{src}: cannot write, folder '{folder}' does not exist")
    if p.is_dir():
        raise DataError(f"{src}: cannot write, is a directory")
    names = list(traj.columns)
    if ext == ".npz" and _META_KEY in names:
        raise DataError(f"{src}: column name '{_META_KEY}' is reserved in npz files")
    if ext == ".csv":
        for name in names:
            if any(ch in name for ch in ",\"\r\n") or name.lstrip().startswith("#"):
                raise DataError(f"{src}: column name {name!r} cannot be written to CSV")
            if name != name.strip():
                raise DataError(f"{src}: column name {name!r} has surrounding spaces")
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{p.name}.", suffix=".tmp")
    except OSError as exc:
        raise DataError(f"{src}: cannot write ({_one_line(exc.strerror or exc)})") from None
    try:
        with os.fdopen(fd, "wb") as fh:
            if ext == ".npz":
                _write_npz(fh, traj, meta_text)
            else:
                _write_csv(fh, traj, meta_text)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, p)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise DataError(f"{src}: cannot write ({_one_line(exc.strerror or exc)})") from None
        raise


def _write_npz(fh, traj: Trajectory, meta_text: str) -> None:
    # written by hand rather than np.savez(**arrays): column names such as 'file' or
    # 'allow_pickle' would collide with np.savez's own keyword arguments
    arrays = {"t": traj.t, **traj.columns, _META_KEY: np.array(meta_text)}
    with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
        for name, arr in arrays.items():
            with zf.open(name + ".npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(arr), allow_pickle=False)


def _write_csv(fh, traj: Trajectory, meta_text: str) -> None:
    text = io.TextIOWrapper(fh, encoding="utf-8", newline="")
    if traj.meta:
        text.write(f"{_META_PREFIX} {meta_text}\n")
    header = ["t", *traj.columns]
    text.write(",".join(header) + "\n")
    table = np.column_stack([traj.t, *traj.columns.values()])
    np.savetxt(text, table, fmt="%.17g", delimiter=",")
    text.flush()
    text.detach()


# --------------------------------------------------------------------------- windows


def _names(value: Any, what: str) -> tuple[str, ...]:
    if isinstance(value, str):
        value = (value,)
    try:
        names = tuple(value)
    except TypeError:
        raise DfsbError(f"window spec: {what} must be a list of column names") from None
    for name in names:
        if not isinstance(name, str) or not name:
            raise DfsbError(f"window spec: {what} must be non-empty column names, got {name!r}")
    return names


@dataclass(frozen=True)
class WindowSpec:
    """Which columns make the history windows x_{k-} of eq. 5 and the target y_k.

    ``lags`` = M: each position block holds M + 1 samples, newest first; each input block
    holds ``input_lags`` + 1 samples, newest first. Validated on construction
    (:meth:`validate`); lists given for ``positions``/``inputs`` are stored as tuples.
    """

    task: str
    target: str
    positions: tuple[str, ...]
    inputs: tuple[str, ...] = ()
    lags: int = 10
    input_lags: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "positions", _names(self.positions, "positions"))
        object.__setattr__(self, "inputs", _names(self.inputs, "inputs"))
        self.validate()

    def validate(self) -> None:
        """DfsbError (one line) for an inconsistent spec."""
        if self.task not in ("forward", "inverse"):
            raise DfsbError(
                f"window spec: unknown task {self.task!r} (expected 'forward' or 'inverse')"
            )
        for what, value, low in (("lags", self.lags, 1), ("input_lags", self.input_lags, 0)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise DfsbError(f"window spec: {what} must be an integer, got {value!r}")
            if value < low:
                raise DfsbError(f"window spec: {what} must be >= {low}, got {value}")
        if not isinstance(self.target, str) or not self.target:
            raise DfsbError(f"window spec: target must be a column name, got {self.target!r}")
        if not self.positions:
            raise DfsbError("window spec: at least one position column is needed")
        for what, names in (("positions", self.positions), ("inputs", self.inputs)):
            dup = [n for i, n in enumerate(names) if n in names[:i]]
            if dup:
                raise DfsbError(f"window spec: {what} list '{dup[0]}' twice")
        both = [n for n in self.inputs if n in self.positions]
        if both:
            raise DfsbError(f"window spec: '{both[0]}' is both a position and an input")
        used = (self.target, *self.positions, *self.inputs)
        if "t" in used:
            raise DfsbError("window spec: 't' is the time column, not a position, input or target")
        if self.task == "forward":
            if self.target not in self.positions:
                raise DfsbError(
                    f"window spec: forward target '{self.target}' must be one of the positions "
                    f"({', '.join(self.positions)})"
                )
        else:
            if self.target in self.positions:
                raise DfsbError(
                    f"window spec: inverse target '{self.target}' cannot be a position "
                    "(its history would contain the answer)"
                )
            if self.target in self.inputs:
                raise DfsbError(
                    f"window spec: inverse target '{self.target}' cannot also be an input "
                    "(the input block holds its value at k)"
                )

    @property
    def layout(self) -> dict[str, slice]:
        """Block name -> column slice of X: positions in the given order, then inputs."""
        out: dict[str, slice] = {}
        start = 0
        for name in self.positions:
            out[name] = slice(start, start + self.lags + 1)
            start += self.lags + 1
        for name in self.inputs:
            out[name] = slice(start, start + self.input_lags + 1)
            start += self.input_lags + 1
        return out

    @property
    def dim(self) -> int:
        """Number of columns of X: n_positions (M + 1) + n_inputs (input_lags + 1)."""
        return len(self.positions) * (self.lags + 1) + len(self.inputs) * (self.input_lags + 1)

    @property
    def first_step(self) -> int:
        """Smallest valid step k (the last valid one is T - 2)."""
        lag = self.lags if self.task == "forward" else self.lags - 1
        return max(lag, self.input_lags)

    @property
    def columns(self) -> tuple[str, ...]:
        """Every column the windows read: positions, inputs, then the target if new."""
        names = (*self.positions, *self.inputs)
        return names if self.target in names else (*names, self.target)


@dataclass(eq=False)
class Windows:
    """History windows (eq. 5) and targets: X (N, D), y (N,), origin (N, 2) = (file, k)."""

    X: np.ndarray
    y: np.ndarray
    spec: WindowSpec
    dt: float
    origin: np.ndarray

    def __len__(self) -> int:
        return int(self.y.shape[0])


def _even_indices(n: int, m: int) -> np.ndarray:
    """m strictly increasing indices in [0, n), evenly spread (centres of m equal bins)."""
    i = np.arange(m, dtype=np.int64)
    return ((2 * i + 1) * n) // (2 * m)


def make_windows(
    trajs: Sequence[Trajectory],
    spec: WindowSpec,
    max_points: int | None = DEFAULT_MAX_POINTS,
) -> Windows:
    """Cut trajectories into history windows x_{k-} (eq. 5) and targets y_k.

    forward: blocks [q_k .. q_{k-M}], [u_k .. u_{k-L}], y = target_{k+1} - target_k,
    k = max(M, L) .. T-2. inverse: blocks [q_{k+1} .. q_{k+1-M}], [u_k .. u_{k-L}],
    y = target_k, k = max(M-1, L) .. T-2. No window crosses two trajectories.
    ``max_points`` keeps that many windows, evenly spaced over the concatenation of all
    trajectories (deterministic); None keeps all. All trajectories share one sampling step.
    """
    if isinstance(trajs, Trajectory):
        trajs = [trajs]
    trajs = list(trajs)
    if not trajs:
        raise DataError("make_windows: no trajectories given")
    if not isinstance(spec, WindowSpec):
        raise DfsbError(f"make_windows: spec must be a WindowSpec, got {type(spec).__name__}")
    spec.validate()
    if max_points is not None:
        if isinstance(max_points, bool) or not isinstance(max_points, (int, np.integer)):
            raise DfsbError(f"make_windows: max_points must be an integer or None, got {max_points!r}")
        if max_points < 1:
            raise DfsbError(f"make_windows: max_points must be >= 1, got {max_points}")

    dt0 = trajs[0].dt
    k0 = spec.first_step
    counts = []
    for traj in trajs:
        if abs(traj.dt - dt0) > TIME_RTOL * dt0:
            raise DataError(
                f"{traj.source}: sampling step {_fmt(traj.dt)} s differs from "
                f"{_fmt(dt0)} s of {trajs[0].source}"
            )
        for name in spec.columns:
            traj.column(name)  # DataError listing the available columns
        _check_finite(traj, spec.columns)
        n = len(traj) - 1 - k0
        if n < 1:
            raise DataError(
                f"{traj.source}: too few samples for lags={spec.lags}, "
                f"input_lags={spec.input_lags}: {len(traj)} samples, the {spec.task} task "
                f"needs at least {k0 + 2}"
            )
        counts.append(n)

    total = int(sum(counts))
    if max_points is not None and total > max_points:
        chosen = _even_indices(total, int(max_points))
    else:
        chosen = np.arange(total, dtype=np.int64)
    bounds = np.concatenate([[0], np.cumsum(counts)])

    M, L = spec.lags, spec.input_lags
    shift = 0 if spec.task == "forward" else 1  # inverse: position blocks end at k + 1
    X = np.empty((chosen.shape[0], spec.dim), dtype=np.float64)
    y = np.empty(chosen.shape[0], dtype=np.float64)
    origin = np.empty((chosen.shape[0], 2), dtype=np.int64)
    layout = spec.layout
    for i, traj in enumerate(trajs):
        lo, hi = np.searchsorted(chosen, [bounds[i], bounds[i + 1]])
        if lo == hi:
            continue
        k = chosen[lo:hi] - bounds[i] + k0  # steps within this trajectory
        rows = slice(lo, hi)
        for name in spec.positions:
            # row j of the reversed view is [q_{j+M}, ..., q_j]: newest q_{k+shift} at j = k+shift-M
            view = sliding_window_view(traj.column(name), M + 1)[:, ::-1]
            X[rows, layout[name]] = view[k + shift - M]
        for name in spec.inputs:
            view = sliding_window_view(traj.column(name), L + 1)[:, ::-1]
            X[rows, layout[name]] = view[k - L]
        target = traj.column(spec.target)
        y[rows] = target[k + 1] - target[k] if spec.task == "forward" else target[k]
        origin[rows, 0] = i
        origin[rows, 1] = k
    return Windows(X=X, y=y, spec=spec, dt=dt0, origin=origin)


# ---------------------------------------------------------------------------- the training range
# A window "leaves the training range" where one of its quantities lies beyond the training
# windows' [min, max] by more than RANGE_MARGIN of that span (docs/decisions.md, "Where the
# windows leave the training range (session 13, lead)").
RANGE_MARGIN = 0.05


def window_quantities(X: np.ndarray, spec: WindowSpec, dt: float) -> dict[str, dict[str, np.ndarray]]:
    """The quantities a range check reads from windows X (eq. 5's layout, newest first): per
    position its newest sample q_k, velocity (q_k - q_{k-1}) / dt and acceleration (q_k - 2
    q_{k-1} + q_{k-2}) / dt^2 (backward differences; M >= 2 for the last); per input its
    newest value."""
    X = np.asarray(X, dtype=np.float64)
    out: dict[str, dict[str, np.ndarray]] = {}
    for name, sl in spec.layout.items():
        x = X[:, sl]
        if name in spec.inputs:
            out[name] = {"value": x[:, 0]}
            continue
        out[name] = {"position": x[:, 0], "velocity": (x[:, 0] - x[:, 1]) / dt}
        if x.shape[1] > 2:
            out[name]["acceleration"] = (x[:, 0] - 2 * x[:, 1] + x[:, 2]) / dt ** 2
    return out


def window_ranges(X: np.ndarray, spec: WindowSpec, dt: float) -> dict[str, dict[str, list[float]]]:
    """{block: {quantity: [min, max]}} of ``window_quantities`` over training windows X."""
    return {name: {q: [float(np.min(v)), float(np.max(v))] for q, v in qs.items()}
            for name, qs in window_quantities(X, spec, dt).items()}


def outside_windows(X: np.ndarray, spec: WindowSpec, dt: float, ranges: dict,
                    margin: float = RANGE_MARGIN) -> dict[str, dict[str, np.ndarray]]:
    """{block: {quantity: (n,) bool}}: where windows X leave ``ranges`` (``window_ranges`` of the
    training windows), a quantity outside [lo - margin (hi - lo), hi + margin (hi - lo)]."""
    qs = window_quantities(X, spec, dt)
    out: dict[str, dict[str, np.ndarray]] = {}
    for name, rng in ranges.items():
        for q, (lo, hi) in rng.items():
            if name in qs and q in qs[name]:
                pad = margin * (hi - lo)
                v = qs[name][q]
                out.setdefault(name, {})[q] = (v < lo - pad) | (v > hi + pad)
    return out


def any_outside(flags: dict[str, dict[str, np.ndarray]], n: int) -> np.ndarray:
    """(n,) bool: the windows with any quantity outside (``outside_windows``'s flags)."""
    out = np.zeros(n, dtype=bool)
    for qs in flags.values():
        for f in qs.values():
            out |= f
    return out


def outside_ranges(X: np.ndarray, spec: WindowSpec, dt: float, ranges: dict,
                   margin: float = RANGE_MARGIN) -> dict:
    """``outside_windows`` summarised: {"share": the share of windows with any quantity outside,
    "n", "margin", "by": {block: {quantity: share}}}."""
    flags = outside_windows(X, spec, dt, ranges, margin)
    n = int(np.asarray(X).shape[0])
    any_out = any_outside(flags, n)
    by = {name: {q: float(f.mean()) if n else 0.0 for q, f in qs.items()} for name, qs in flags.items()}
    return {"share": float(any_out.mean()) if n else 0.0, "n": n, "margin": margin, "by": by}


def describe_outside(outside: dict, top: int = 3) -> str:
    """The largest shares of ``outside_ranges``'s "by" as a clause: 'theta position 38 %, theta
    velocity 13 %'."""
    items = sorted(((s, f"{name} {q}") for name, qs in outside["by"].items()
                    for q, s in qs.items() if s > 0), reverse=True)[:top]
    return ", ".join(f"{what} {100 * s:.0f} %" for s, what in items)
