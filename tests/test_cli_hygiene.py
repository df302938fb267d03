"""CLI hygiene: README vs argparse, rollout options checked first, broken pipes, thread pools,
--time / --resample on CSV logs."""

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import dfsb
from dfsb.cli import build_parser, main
from dfsb.data import Trajectory, load_trajectory, save_trajectory

from test_cli import PHYSICS, mass_spring

ROOT = Path(__file__).resolve().parents[1]
SRC = Path(dfsb.__file__).resolve().parents[1]


def run(capsys, *args):
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


# ----------------------------------------------------------------------------- README vs argparse
def _readme_commands():
    """{command: {option or positional: required?}} from README's command summary block."""
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Command line"):]
    block = section[section.index("```") + 3:]
    block = block[:block.index("```")]
    entries, current = {}, None
    for line in block.splitlines():
        if line.startswith("dfsb "):
            current = line.split()[1]
            entries[current] = ""
            line = line[len("dfsb " + current):]
        if current is not None:
            entries[current] += " " + line
    out = {}
    for command, body in entries.items():
        found, depth = {}, 0
        for token in re.finditer(r"\[|\]|--[a-z][a-z0-9-]*|\b[A-Z][A-Z0-9._]*\b", body):
            tok = token.group()
            if tok == "[":
                depth += 1
            elif tok == "]":
                depth -= 1
            else:
                found.setdefault(tok, depth == 0)
        out[command] = found
    return out, section[section.index("```", section.index("```") + 3):]


def _parser_commands():
    subs = build_parser()._subparsers._group_actions[0].choices
    per = {}
    for name, sp in subs.items():
        per[name] = {}
        for a in sp._actions:
            if "-h" in a.option_strings:
                continue
            key = max(a.option_strings, key=len) if a.option_strings else a.metavar
            per[name][key] = bool(a.required) or not a.option_strings
    common = set.intersection(*(set(v) for v in per.values()))
    return per, common


def test_readme_lists_every_command_and_option_as_argparse_has_them():
    readme, after = _readme_commands()
    parser, common = _parser_commands()
    assert common >= {"--seed", "--threads", "--quiet", "--debug"}
    assert set(readme) == set(parser), "README's command summary and the parser's commands differ"
    for command, options in parser.items():
        for name, required in options.items():
            if name in common:
                continue
            assert name in readme[command], f"README: `dfsb {command}` lacks {name}"
            shown = "required" if readme[command][name] else "optional ([...])"
            assert readme[command][name] == required, f"README shows {command} {name} as {shown}"
        listed = {k for k in readme[command] if k.startswith("--")}
        stale = listed - set(options)
        assert not stale, f"README lists options `dfsb {command}` does not have: {sorted(stale)}"
    paragraph = after[:after.index("\n\n", 4)]
    for name in common:
        assert f"[{name}" in paragraph, f"README's 'Every command takes' line lacks [{name} ...]"


# ----------------------------------------------------------------------------- evaluate --kstep
@pytest.fixture(scope="module")
def two_position_model(tmp_path_factory):
    d = tmp_path_factory.mktemp("hygiene")
    base = mass_spring(seed=0)
    q = base.column("q")
    tr = Trajectory(t=base.t, columns={"q": q, "p": np.roll(q, 3), "f": base.column("f")})
    save_trajectory(tr, d / "data.csv")
    model = d / "np.pt"
    assert main([str(a) for a in ("fit", "--data", d / "data.csv", "--task", "forward",
                                  "--target", "q", "--positions", "q,p", "--input", "f",
                                  "--model", "np", "--lags", 4, "--max-points", 100,
                                  "--max-iter", 5, "--quiet", "--out", model)]) == 0
    return d, model


@pytest.mark.parametrize("extra, message", [
    ((), "position 'p' is neither the target nor --known: cannot roll it out (add --known p)"),
    (("--known", "q"), "--known q: 'q' is the target"),
    (("--known", "p,z"), "--known z: not one of the model's positions (q, p)"),
])
def test_kstep_requests_are_checked_before_computing(two_position_model, capsys, monkeypatch,
                                                     extra, message):
    d, model = two_position_model
    import dfsb.evaluation

    def never(*a, **k):
        raise AssertionError("evaluate_file ran before the rollout options were checked")
    monkeypatch.setattr(dfsb.evaluation, "evaluate_file", never)
    code, out, err = run(capsys, "evaluate", "--model", model, "--data", d / "data.csv",
                         "--kstep", 5, *extra)
    assert code == 2 and out == ""
    assert err.startswith(f"dfsb: error: {message}") and err.count("\n") == 1


def test_kstep_with_known_and_known_without_kstep(two_position_model, capsys):
    d, model = two_position_model
    code, out, err = run(capsys, "evaluate", "--model", model, "--data", d / "data.csv",
                         "--kstep", 5, "--known", "p", "--json")
    assert code == 0, err
    result = json.loads(out)
    assert len(result["kstep_rmse"]) == 5 and result["n"] > 0
    code, _, err = run(capsys, "evaluate", "--model", model, "--data", d / "data.csv",
                       "--known", "p")
    assert code == 2 and "--known needs --kstep" in err


# ----------------------------------------------------------------------------- broken pipe
def test_json_into_a_closed_pipe_exits_quietly(two_position_model):
    d, model = two_position_model
    read, write = os.pipe()
    os.close(read)   # the reader is gone before dfsb writes, as `| head` after its lines
    env = {**os.environ, "PYTHONPATH": str(SRC), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "dfsb.cli", "info", str(model), "--json"],
                          stdout=write, stderr=subprocess.PIPE, env=env, text=True, timeout=120)
    os.close(write)
    assert proc.stderr == ""
    assert proc.returncode == 141


# ----------------------------------------------------------------------------- thread pools
THREAD_PROBE = textwrap.dedent("""
    import os, sys, threading, time
    sys.path.insert(0, {tests!r})
    from test_cli import PHYSICS, mass_spring
    from dfsb.cli import main
    from dfsb.data import save_trajectory
    d = {tmp!r}
    save_trajectory(mass_spring(n=1200, seed=0), d + "/train.csv")
    open(d + "/m.toml", "w").write(PHYSICS)
    t0, c0 = time.perf_counter(), time.process_time()
    code = main(["fit", "--data", d + "/train.csv", "--task", "forward", "--target", "q",
                 "--positions", "q", "--input", "f", "--model", "pi", "--physics", d + "/m.toml",
                 "--lags", "5", "--max-points", "700", "--max-iter", "25", "--threads", "1",
                 "--quiet", "--out", d + "/m.pt"])
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    tick, others = os.sysconf("SC_CLK_TCK"), 0.0
    me = threading.get_native_id()
    for tid in os.listdir("/proc/self/task"):
        if int(tid) != me:
            f = open("/proc/self/task/%s/stat" % tid).read().rsplit(")", 1)[1].split()
            others += (int(f[11]) + int(f[12])) / tick
    print(code, wall, cpu, others)
""")


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="per-thread CPU needs Linux /proc")
def test_one_thread_fit_uses_one_thread(tmp_path):
    """--threads 1: CPU time within wall time, and no other thread of the process burns CPU
    (before threadpoolctl, numpy's and scipy's OpenBLAS threads spun: 171 % CPU in issue 15)."""
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    env["PYTHONPATH"] = str(SRC)
    script = THREAD_PROBE.format(tests=str(Path(__file__).parent), tmp=str(tmp_path))
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    code, wall, cpu, others = map(float, proc.stdout.split()[-4:])
    assert code == 0
    print(f"CPU/wall {cpu / wall:.2f}, other threads' CPU {others:.2f} s of {cpu:.2f} s")
    assert cpu <= 1.15 * wall + 0.1
    assert others <= 0.05 * cpu + 0.05


# ----------------------------------------------------------------------------- --time, --resample
from test_evaluation import FORWARD_PHYSICS  # noqa: E402  (the toy mass's forward physics file)


def _irregular_csv(path, seed=0, n=900):
    fine = mass_spring(n=4 * n, seed=seed, dt=0.0025)
    rng = np.random.default_rng(seed + 10)
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.007, 0.013, size=n))])
    t = t[t <= fine.t[-1]]
    with open(path, "w") as fh:
        fh.write("time,q,f\n")
        for row in zip(t, np.interp(t, fine.t, fine.column("q")), np.interp(t, fine.t, fine.column("f"))):
            fh.write(",".join(f"{x:.17g}" for x in row) + "\n")
    return t


def test_time_column_and_resample_on_a_csv_log(tmp_path, capsys):
    log = tmp_path / "log.csv"
    t = _irregular_csv(log)
    phys = tmp_path / "m.toml"
    phys.write_text(FORWARD_PHYSICS)
    fit = ["fit", "--data", log, "--task", "forward", "--target", "q", "--positions", "q",
           "--input", "f", "--model", "pi", "--physics", phys, "--lags", 5, "--max-points", 150,
           "--max-iter", 10, "--quiet", "--out", tmp_path / "m.pt"]
    code, _, err = run(capsys, *fit)
    assert code == 2 and "no time column 't' (columns: time, q, f); name it with --time COL" in err
    code, _, err = run(capsys, *fit, "--time", "time")
    assert code == 2 and "uneven time step" in err and "--resample HZ (or auto" in err
    assert len(err.strip().splitlines()) == 1
    code, _, err = run(capsys, *fit, "--time", "time", "--resample", "auto")
    assert code == 0, err
    note = [line for line in err.splitlines() if "resampled" in line]
    median = 1 / np.median(np.diff(t))
    assert len(note) == 1 and "linear interpolation" in note[0]
    assert f"from {median:.6g} Hz (median step) to {median:.6g} Hz" in note[0]
    assert f"largest gap {np.diff(t).max():.4g} s" in note[0]
    # evaluate/predict: auto means the model's rate, so another log of other jitter fits it
    other = tmp_path / "other.csv"
    _irregular_csv(other, seed=1)
    code, out, err = run(capsys, "evaluate", "--model", tmp_path / "m.pt", "--data", other,
                         "--time", "time", "--resample", "auto", "--json")
    assert code == 0, err
    assert f"to {median:.6g} Hz" in err and json.loads(out)["nrmse"] < 0.5
    back = load_trajectory(log, time="time", resample=50.0)
    assert back.dt == pytest.approx(0.02)
    with pytest.raises(SystemExit) as exc:   # argparse's own usage error, exit 2
        run(capsys, *fit, "--time", "time", "--resample", "-3")
    assert exc.value.code == 2 and "expected a positive rate in Hz" in capsys.readouterr().err


# ----------------------------------------------------------------------------- property: resample
from hypothesis import given, settings, strategies as st  # noqa: E402

from dfsb.data import resample_columns  # noqa: E402
from dfsb.errors import DataError  # noqa: E402


@settings(max_examples=80, deadline=None)
@given(steps=st.lists(st.floats(1e-3, 5e-2), min_size=2, max_size=60),
       values=st.lists(st.floats(-1e3, 1e3), min_size=61, max_size=61),
       rate=st.one_of(st.just("auto"), st.floats(10.0, 2000.0)))
def test_resample_is_linear_interpolation_on_a_uniform_grid(steps, values, rate):
    t = np.concatenate([[0.5], 0.5 + np.cumsum(steps)])
    q = np.asarray(values[:len(t)])
    hz = 1 / np.median(np.diff(t)) if rate == "auto" else rate
    if (t[-1] - t[0]) * hz < 1 - 1e-9:
        with pytest.raises(DataError, match="fewer than 2 samples"):
            resample_columns(t, {"q": q}, rate)
        return
    grid, cols, info = resample_columns(t, {"q": q}, rate)
    assert info["to_hz"] == pytest.approx(hz) and info["method"] == "linear"
    assert info["largest_gap_s"] == pytest.approx(max(np.diff(t)))
    assert grid[0] == t[0] and grid[-1] <= t[-1] and t[-1] - grid[-1] < 1 / hz + 1e-9
    np.testing.assert_allclose(np.diff(grid), 1 / hz, rtol=1e-6, atol=1e-12)
    # between neighbouring samples the value is their convex combination
    j = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, len(t) - 2)
    w = (grid - t[j]) / (t[j + 1] - t[j])
    np.testing.assert_allclose(cols["q"], (1 - w) * q[j] + w * q[j + 1], atol=1e-9 * (1 + abs(q).max()))
    Trajectory(t=grid, columns=cols)   # and it is a valid uniform trajectory
