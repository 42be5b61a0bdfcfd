"""Benchmark: the 64³ gas step of this checkout against an older one, alternating, in one run.

Each round runs ``benchmarks/gas_step.py --no-peer`` once with the installed package and once
with the package (and its own benchmark script) under ``--then`` (a worktree of an older commit,
e.g. ``git worktree add /tmp/base 72bdb42``), so that both see the same machine.  Prints one JSON
line per case (semi-Lagrangian step, MacCormack step, advection against its floor) with both
medians over the rounds' medians and their ratio.

Usage: python benchmarks/compare_gas_step.py --then /tmp/base [--rounds 4] [--steps 30]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _run(script: Path, src: Path | None, steps: int) -> dict:
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = str(src) + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, str(script), "--no-peer", "--steps", str(steps)], env=env,
                         check=True, capture_output=True, text=True).stdout
    cases = {}
    for line in out.splitlines():
        d = json.loads(line)
        cases[d["case"]] = d
    return cases


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--then", type=Path, required=True, help="root of the older checkout")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=30)
    a = ap.parse_args()
    then_root = a.then.resolve()
    runs = {"now": [], "then": []}
    for _ in range(a.rounds):
        runs["now"].append(_run(HERE / "gas_step.py", None, a.steps))
        runs["then"].append(_run(then_root / "benchmarks" / "gas_step.py", then_root / "src", a.steps))
    for case, key in (("featherfall_gas_step", "seconds_median"), ("featherfall_gas_step_maccormack", "seconds_median"),
                      ("featherfall_gas_step_obstacles", "seconds_median"),
                      ("advection_vs_floor", "advection_seconds_median"), ("advection_vs_floor", "floor_seconds_median")):
        now = [r[case][key] for r in runs["now"] if case in r]
        then = [r[case][key] for r in runs["then"] if case in r]
        if not now or not then:
            continue
        row = {"case": case, "figure": key, "now_median": statistics.median(now), "then_median": statistics.median(then),
               "ratio_now_to_then": statistics.median(now) / statistics.median(then), "rounds": a.rounds,
               "now_per_round": now, "then_per_round": then}
        if "breakdown_ms_median" in runs["now"][0].get(case, {}):
            row["now_breakdown_ms"] = {k: statistics.median(r[case]["breakdown_ms_median"][k] for r in runs["now"])
                                       for k in runs["now"][0][case]["breakdown_ms_median"]}
            row["then_breakdown_ms"] = {k: statistics.median(r[case]["breakdown_ms_median"][k] for r in runs["then"])
                                        for k in runs["then"][0][case]["breakdown_ms_median"]}
        print(json.dumps(row), flush=True)
    ratios = [r["advection_vs_floor"]["ratio_to_floor"] for r in runs["now"]]
    issue = [r["advection_vs_floor"]["ratio_to_issue_floor"] for r in runs["now"]
             if "ratio_to_issue_floor" in r["advection_vs_floor"]]
    print(json.dumps({"case": "advection_to_floor_now", "ratio_median": statistics.median(ratios),
                      "floor": "one gather per face, the same gather the advection uses (interp_flat)",
                      "ratio_to_issue_floor_median": statistics.median(issue) if issue else None,
                      "issue_floor": "per face: a gather of u, v, w and of the component"}))


if __name__ == "__main__":
    main()
