"""Benchmark: whole-process wall time of commands from a cold process (kernels already cached).

Each case is a fresh ``python -m featherfall.cli ...`` process, timed from launch to exit: the
interpreter's start, the imports, loading cached compiled kernels, the work and the writes.
One untimed run first fills the kernel cache; the median of ``--repeats`` runs follows.

``--src DIR`` runs the package found in DIR (e.g. a checkout of an older commit) instead of the
installed one.  ``--compare DIR`` times the installed package and the one in DIR alternately, run
by run, and prints both medians and their ratio (the fair way on a noisy machine).  ``--cold``
times the first ``plan scenes/maze.toml`` of a new checkout: with empty kernel and model caches (no
set-up warm-up), then after the set-up's warm-up run (scripts/setup.sh), in fresh cache folders.
Prints one JSON line per case.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _cases(out: Path) -> dict[str, list[str]]:
    maze = str(ROOT / "scenes" / "maze.toml")
    return {
        "help": ["--help"],
        "plan_maze_no_picture": ["plan", maze, "--out", str(out / "a"), "--no-picture"],
        "plan_maze": ["plan", maze, "--out", str(out / "b")],
    }


def _run(args: list[str], env: dict) -> float:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "featherfall.cli", *args], env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--src", type=Path, default=None, help="run the featherfall package under this folder")
    ap.add_argument("--label", default="current")
    ap.add_argument("--compare", type=Path, default=None,
                    help="also time the package under this folder, alternating run by run")
    ap.add_argument("--cold", action="store_true", help="the first plan before and after the set-up's warm-up")
    a = ap.parse_args()
    if a.cold:
        return cold(a.repeats)
    if a.compare is not None:
        return compare(a.compare, a.repeats)
    env = dict(os.environ)
    if a.src is not None:
        env["PYTHONPATH"] = str(a.src.resolve()) + os.pathsep + env.get("PYTHONPATH", "")
    with tempfile.TemporaryDirectory() as tmp:
        t_import = []
        for name, args in _cases(Path(tmp)).items():
            _run(args, env)  # fills the kernel cache
            times = [_run(args, env) for _ in range(a.repeats)]
            print(json.dumps({"case": f"startup_{name}", "label": a.label, "seconds_median": statistics.median(times),
                              "seconds_min": min(times), "repeats": a.repeats}), flush=True)
        code = "import time; t = time.perf_counter(); import featherfall.cli; print(time.perf_counter() - t)"
        for _ in range(a.repeats):
            r = subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, text=True)
            t_import.append(float(r.stdout.strip()))
        code = ("import time; t = time.perf_counter(); import featherfall.planning, featherfall.scene; "
                "print(time.perf_counter() - t)")
        t_plan = []
        for _ in range(a.repeats):
            r = subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, text=True)
            t_plan.append(float(r.stdout.strip()))
        print(json.dumps({"case": "startup_import_cli", "label": a.label, "seconds_median": statistics.median(t_import)}))
        print(json.dumps({"case": "startup_import_planning", "label": a.label,
                          "seconds_median": statistics.median(t_plan)}))


def compare(src: Path, repeats: int) -> None:
    """Each case run by the installed package and by the one under ``src``, alternately."""
    env_now = dict(os.environ)
    env_then = dict(os.environ)
    env_then["PYTHONPATH"] = str(src.resolve()) + os.pathsep + env_then.get("PYTHONPATH", "")
    with tempfile.TemporaryDirectory() as tmp:
        for name, args in _cases(Path(tmp)).items():
            _run(args, env_now)   # fill both kernel caches (and the reference cache)
            _run(args, env_then)
            now, then = [], []
            for _ in range(repeats):
                now.append(_run(args, env_now))
                then.append(_run(args, env_then))
            m_now, m_then = statistics.median(now), statistics.median(then)
            print(json.dumps({"case": f"startup_{name}", "now_median": m_now, "then_median": m_then,
                              "now_min": min(now), "then_min": min(then), "ratio_now_to_then": m_now / m_then,
                              "repeats": repeats, "then_src": str(src)}), flush=True)


WARM_UP = ["run", str(ROOT / "scenes" / "maze.toml"), "--gas-spacing", "1.0", "--outer", "1", "--iterations", "1",
           "--width", "320", "--height", "180"]  # the set-up's (scripts/setup.sh)


def cold(repeats: int) -> None:
    """``repeats`` rounds, each in new cache folders: the first plan of the maze with nothing cached,
    its second, then (new folders again) the set-up's warm-up and the first plan after it."""
    firsts, seconds, warmed, warm_up = [], [], [], []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            t = Path(tmp)
            env = dict(os.environ, NUMBA_CACHE_DIR=str(t / "numba"), FEATHERFALL_CACHE_DIR=str(t / "cache"))
            args = _cases(t)["plan_maze"]
            firsts.append(_run(args, env))
            seconds.append(_run(args, env))
        with tempfile.TemporaryDirectory() as tmp:
            t = Path(tmp)
            env = dict(os.environ, NUMBA_CACHE_DIR=str(t / "numba"), FEATHERFALL_CACHE_DIR=str(t / "cache"))
            warm_up.append(_run(WARM_UP + ["--out", str(t / "warm")], env))
            warmed.append(_run(_cases(t)["plan_maze"], env))
    med = statistics.median
    print(json.dumps({"case": "startup_plan_maze_cold", "first_without_warm_up_median": med(firsts),
                      "second_median": med(seconds), "first_after_warm_up_median": med(warmed),
                      "first_after_warm_up_min": min(warmed), "warm_up_seconds_median": med(warm_up),
                      "repeats": repeats}), flush=True)


if __name__ == "__main__":
    main()
