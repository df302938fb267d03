"""Run `dfsb learn` over kinds x seeds (one at a time) and tabulate the learn.json files.

    python examples/learn_seeds.py OUT KIND[,KIND...] SEED[,SEED...] [-- extra dfsb learn options]
    python examples/learn_seeds.py OUT --table        (only the table of what OUT holds)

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


def main(argv):
    root = Path(argv[0])
    root.mkdir(parents=True, exist_ok=True)
    if argv[1:2] == ["--table"]:
        text = table(root)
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
