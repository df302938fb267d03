"""Run `dfsb learn` over kinds x seeds (one at a time) and tabulate the learn.json files.

    python examples/learn_seeds.py OUT KIND[,KIND...] SEED[,SEED...] [-- extra dfsb learn options]
    python examples/learn_seeds.py OUT --table        (only the table of what OUT holds)
    python examples/learn_seeds.py OUT --summary      (one aggregate row: per 10 seeds and all)

Each run writes OUT/<kind>[<tag>]_s<seed>/; the table (markdown) goes to stdout and OUT/table.md.
"""

import json
import subprocess
import sys
from pathlib import Path


def table(root: Path) -> str:
    """One row per run: success, learning episodes to the success, interaction to it (and whether
    it is within 15 s), the longest balance, kicks, the worst episode's replan median / p99 (CPU),
    deadline misses over replans, set-points outside the limits."""
    rows = ["| run | success | episodes to success | interaction s | <= 15 s | balance s (best) | kicks "
            "| replan ms median / p99 | deadline misses / replans | limit violations |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for f in sorted(root.glob("*/learn.json")):
        r = json.loads(f.read_text())
        eps = [e for e in r["episodes"] if e["episode"] > 0]
        med = [e["replan_ms_median"] for e in eps if e["replan_ms_median"] is not None]
        p99 = [e["replan_ms_p99"] for e in eps if e["replan_ms_p99"] is not None]
        miss = sum(e["deadline_misses"] for e in eps)
        reps = sum(e.get("replans", 0) for e in eps)
        t = r["interaction_s"]
        inter = "-" if t is None else f"{t:.1f}"
        within = "yes" if t is not None and t <= 15.0 else "no"
        n = len(eps) if r["success"] else "-"
        rows.append(f"| {f.parent.name} | {r['success']} | {n} | {inter} | {within} | "
                    f"{max([e['balance_s'] for e in eps] or [0]):.2f} | {r['kicks']['recovered']}/{r['kicks']['tried']} | "
                    f"{max(med or [0]):.1f} / {max(p99 or [0]):.1f} | {miss} / {reps} | {r['limit_violations']} |")
    return "\n".join(rows)


def summary(root: Path) -> str:
    """One row over the runs in OUT: success / within 15 s for seeds 0-9, 10-19, 20-29 and all,
    the median interaction to a success, deadline misses / replans, stale steps, the worst
    episode's replan p99 (CPU ms), limit violations, kicks recovered / tried, the mean iLQG
    iterations per replan (and of the alternate plan, where it ran), and the MPC episodes that
    succeeded out of those played (a run stops at its first success)."""
    import re
    import statistics

    runs = {}
    for f in sorted(root.glob("*/learn.json")):
        m = re.search(r"_s(\d+)$", f.parent.name)
        runs[int(m.group(1)) if m else f.parent.name] = json.loads(f.read_text())
    groups = []
    for lo in (0, 10, 20):
        rs = [r for s, r in runs.items() if isinstance(s, int) and lo <= s < lo + 10]
        ok = sum(r["success"] for r in rs)
        fast = sum(r["interaction_s"] is not None and r["interaction_s"] <= 15.0 for r in rs)
        groups.append(f"{ok} / {fast} of {len(rs)}" if rs else "-")
    rs = list(runs.values())
    eps = [e for r in rs for e in r["episodes"] if e["episode"] > 0]
    t = [r["interaction_s"] for r in rs if r["interaction_s"] is not None]
    miss, reps = sum(e["deadline_misses"] for e in eps), sum(e.get("replans", 0) for e in eps)
    p99 = max([e["replan_ms_p99"] for e in eps if e["replan_ms_p99"] is not None] or [0.0])

    def mean_of(key):
        w = [(e[key], e.get("replans", 0)) for e in eps if e.get(key) is not None]
        return f"{sum(a * b for a, b in w) / max(sum(b for _, b in w), 1):.2f}" if w else "-"

    ok = sum(r["success"] for r in rs)
    fast = sum(x <= 15.0 for x in t)
    return ("| seeds 0-9 | 10-19 | 20-29 | all: success / within 15 s | median s to success "
            "| misses / replans | stale steps | worst p99 ms | limit violations | kicks | iterations / replan "
            "| alternate iterations / step | MPC episodes succeeded / played |\n"
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n"
            f"| {' | '.join(groups)} | {ok} / {fast} of {len(rs)} | "
            f"{statistics.median(t) if t else float('nan'):.1f} | {miss} / {reps} ({100 * miss / max(reps, 1):.2f} %) | "
            f"{sum(e.get('stale_steps', 0) for e in eps)} | {p99:.1f} | {sum(r['limit_violations'] for r in rs)} | "
            f"{sum(r['kicks']['recovered'] for r in rs)}/{sum(r['kicks']['tried'] for r in rs)} | "
            f"{mean_of('replan_iterations_mean')} | {mean_of('alternate_iterations_mean')} | "
            f"{sum(e['success'] for e in eps)} / {len(eps)} |")


def main(argv):
    modes = argv[1:2] in (["--table"], ["--summary"])
    if not argv or argv[0].startswith("-") or not (modes or len(argv) >= 3):
        sys.exit(__doc__.strip())   # usage: --help or too few arguments (nothing created)
    root = Path(argv[0])
    root.mkdir(parents=True, exist_ok=True)
    if argv[1:2] == ["--table"]:
        text = table(root)
    elif argv[1:2] == ["--summary"]:
        print(summary(root))
        return
    else:
        kinds, seeds = argv[1].split(","), [int(s) for s in argv[2].split(",")]
        extra = argv[4:] if argv[3:4] == ["--"] else []
        tag = "".join(a.lstrip("-") for a in extra).replace("-", "")
        for kind in kinds:
            for seed in seeds:
                out = root / f"{kind}{('_' + tag) if tag else ''}_s{seed}"
                if (out / "learn.json").exists():
                    continue
                cmd = [sys.executable, "-m", "dfsb.cli", "learn", "--kind", kind, "--seed", str(seed),
                       "--out", str(out), *extra]
                print(" ".join(cmd), flush=True)
                subprocess.run(cmd, check=False)
                print(table(root).splitlines()[-1], flush=True)
        text = table(root)
    (root / "table.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main(sys.argv[1:])
