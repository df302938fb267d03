"""ROS 2 bags as trajectories: a rosbag2 folder (SQLite or MCAP storage) or a bare `.mcap` file.

Read with the `rosbags` library (`rosbags.highlevel.AnyReader`), no ROS installation needed.
`topics` names the topics to read; the first must be a `sensor_msgs/msg/JointState` topic (when
none is named, the bag's only JointState topic). Its messages give the time base and the columns

    <joint>            position     (JointState.position, by joint name)
    <joint>_velocity   velocity     (only where the messages carry velocities)
    <joint>_effort     effort       (only where the messages carry efforts)

Each further topic (e.g. the commanded input) adds columns named after the topic, leading slash
dropped: a numeric `data` field (std_msgs Float64, Int32, ...) gives `<topic>`, an array `data`
(Float64MultiArray, ...) gives `<topic>/0`, `<topic>/1`, ...; a JointState topic gives
`<topic>/<joint>`, `<topic>/<joint>_velocity`, `<topic>/<joint>_effort`. Their values are held
(zero-order hold: the latest message at or before each time stamp of the first topic, as a
command is held until the next one); time stamps of the first topic before every further topic
has spoken are dropped.

Time: a message's `header.stamp` where every message of the topic has a nonzero one (the
measurement time), else the bag's log time (reception); `t` starts at 0 at the first sample.
Logged stamps jitter: such bags need `--resample` (dfsb.data.resample_columns).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import DataError

JOINT_STATE = "sensor_msgs/msg/JointState"


def is_bag(path: Path) -> bool:
    """A `.mcap` file, or a folder holding a rosbag2 `metadata.yaml`."""
    path = Path(path)
    return path.suffix.lower() == ".mcap" or (path.is_dir() and (path / "metadata.yaml").is_file())


def _one_line(text) -> str:
    return " ".join(str(text).split())


def _stamp_ns(msg) -> int:
    header = getattr(msg, "header", None)
    if header is None:
        return 0
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _numbers(value, what: str, src: str) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.kind not in "biuf":
        raise DataError(f"{src}: {what} is not numeric ({arr.dtype})")
    return arr.astype(np.float64).reshape(-1)


def _topic_rows(reader, connections, topic: str, src: str):
    """(stamps_ns, {column: values}) of one topic, in time order; column names unprefixed."""
    msgtype = connections[0].msgtype
    log, head, rows = [], [], []
    for _, timestamp, raw in reader.messages(connections=connections):
        msg = reader.deserialize(raw, msgtype)
        log.append(int(timestamp))
        head.append(_stamp_ns(msg))
        rows.append(msg)
    if not rows:
        raise DataError(f"{src}: topic {topic} has no messages")
    stamps = np.asarray(head if all(head) else log, dtype=np.int64)
    if msgtype == JOINT_STATE:
        names = list(rows[0].name)
        if not names:
            raise DataError(f"{src}: topic {topic}: the first JointState message names no joints")
        cols = {}
        for field, suffix in (("position", ""), ("velocity", "_velocity"), ("effort", "_effort")):
            if len(getattr(rows[0], field)) == 0:
                continue
            table = np.empty((len(rows), len(names)))
            for i, msg in enumerate(rows):
                values = _numbers(getattr(msg, field), f"topic {topic} {field}", src)
                index = {n: j for j, n in enumerate(msg.name)}
                missing = [n for n in names if n not in index]
                if missing or len(values) != len(msg.name):
                    why = (f"lacks joint {missing[0]!r}" if missing else
                           f"has {len(values)} {field} values for {len(msg.name)} joints")
                    raise DataError(f"{src}: topic {topic}: message {i} {why}")
                table[i] = [values[index[n]] for n in names]
            for j, n in enumerate(names):
                cols[n + suffix] = table[:, j]
    elif hasattr(rows[0], "data"):
        values = [_numbers(m.data, f"topic {topic} data", src) for m in rows]
        if len({v.size for v in values}) != 1:
            raise DataError(f"{src}: topic {topic}: the `data` arrays change length between "
                            "messages")
        table = np.stack(values)
        cols = ({"": table[:, 0]} if np.ndim(rows[0].data) == 0 else
                {str(j): table[:, j] for j in range(table.shape[1])})
    else:
        raise DataError(f"{src}: topic {topic} is a {msgtype}: dfsb reads {JOINT_STATE} and "
                        "messages with a numeric `data` field (std_msgs Float64, "
                        "Float64MultiArray, ...)")
    order = np.argsort(stamps, kind="stable")
    return stamps[order], {k: v[order] for k, v in cols.items()}


def read_bag(path, topics: Sequence[str] = (), src: str | None = None):
    """(t, columns, meta) of a ROS 2 bag, columns as in the module docstring."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    src = str(path) if src is None else src
    if not path.exists():
        raise DataError(f"{src}: file not found")
    topics = tuple(topics)
    try:
        with AnyReader([path], default_typestore=get_typestore(Stores.LATEST)) as reader:
            by_topic: dict[str, list] = {}
            for c in reader.connections:
                by_topic.setdefault(c.topic, []).append(c)
            listing = ", ".join(f"{t} ({cs[0].msgtype})" for t, cs in sorted(by_topic.items()))
            if not topics:
                js = sorted(t for t, cs in by_topic.items() if cs[0].msgtype == JOINT_STATE)
                if len(js) != 1:
                    raise DataError(f"{src}: {'no' if not js else 'several'} {JOINT_STATE} "
                                    f"topics: name one with --topic (topics: {listing or 'none'})")
                topics = (js[0],)
            for t in topics:
                if t not in by_topic:
                    raise DataError(f"{src}: no topic {t} (topics: {listing or 'none'})")
            if by_topic[topics[0]][0].msgtype != JOINT_STATE:
                raise DataError(f"{src}: the first --topic must be a {JOINT_STATE} topic; "
                                f"{topics[0]} is a {by_topic[topics[0]][0].msgtype}")
            series = [_topic_rows(reader, by_topic[t], t, src) for t in topics]
    except DataError:
        raise
    except Exception as exc:  # rosbags' own errors: a broken or foreign bag
        raise DataError(f"{src}: cannot read the ROS 2 bag ({type(exc).__name__}: "
                        f"{_one_line(exc)})") from None
    stamps, cols = series[0]
    keep = np.ones(len(stamps), dtype=bool)
    held = []
    for topic, (s, c) in zip(topics[1:], series[1:]):
        index = np.searchsorted(s, stamps, side="right") - 1   # latest message at or before
        keep &= index >= 0
        held.append((topic.lstrip("/"), c, np.maximum(index, 0)))
    if not keep.any():
        raise DataError(f"{src}: no sample of {topics[0]} comes after the first message of "
                        f"every other topic ({', '.join(topics[1:])})")
    out = {k: v[keep] for k, v in cols.items()}
    for prefix, c, index in held:
        for name, values in c.items():
            column = f"{prefix}/{name}" if name else prefix
            if column in out:
                raise DataError(f"{src}: column {column!r} comes from two topics")
            out[column] = values[index[keep]]
    kept = stamps[keep]
    t = (kept - kept[0]).astype(np.float64) * 1e-9
    meta = {"bag": src, "topics": list(topics), "start_ns": int(kept[0]),
            "dropped_before_inputs": int((~keep).sum())}
    return t, out, meta
