"""Benchmark: a whole database build, wall time and peak memory of the process tree.

    python benchmarks/build_db.py --preset default --workers 2 [--reference-workers 1]

Prints one JSON line per case.  With --reference-workers the same build runs again with
that many workers and a ratio line compares the two (parallel speed-up of the Dask path).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil


def _tree_rss(proc: psutil.Process) -> int:
    total = 0
    for p in [proc, *proc.children(recursive=True)]:
        try:
            total += p.memory_info().rss
        except psutil.Error:
            pass
    return total


def run_build(preset: str, style: str, workers: int, extra: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "db.npz"
        cmd = [sys.executable, "-m", "featherfall.cli", "build-db", "--preset", preset, "--style", style,
               "--out", str(out), "--workers", str(workers), "--quiet", *extra]
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ps = psutil.Process(proc.pid)
        peak = 0
        stop = threading.Event()

        def sample():
            nonlocal peak
            while not stop.is_set():
                peak = max(peak, _tree_rss(ps))
                time.sleep(0.2)

        th = threading.Thread(target=sample, daemon=True)
        th.start()
        stdout, stderr = proc.communicate()
        stop.set()
        th.join()
        seconds = time.perf_counter() - t0
        if proc.returncode != 0:
            raise SystemExit(f"build failed: {stderr.strip()}")
        info = json.loads(subprocess.run([sys.executable, "-m", "featherfall.cli", "db-info", str(out), "--json"],
                                         capture_output=True, text=True, check=True).stdout)
    return {"case": f"build_db_{preset}_{style}", "workers": workers, "seconds": round(seconds, 2),
            "build_seconds": round(info["build_seconds"], 2), "peak_memory_bytes": peak,
            "segments": info["segments"], "simulations": info["simulations"], "bytes": info["bytes"],
            "cpu": platform.processor() or platform.machine(), "nproc": os.cpu_count()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--style", default="feather")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--reference-workers", type=int, default=None)
    ap.add_argument("--simulations", type=int, default=None)
    args = ap.parse_args()
    extra = [] if args.simulations is None else ["--simulations", str(args.simulations)]
    main_case = run_build(args.preset, args.style, args.workers, extra)
    print(json.dumps(main_case), flush=True)
    if args.reference_workers is not None:
        ref = run_build(args.preset, args.style, args.reference_workers, extra)
        print(json.dumps(ref), flush=True)
        print(json.dumps({"case": f"build_db_{args.preset}_speedup", "workers": args.workers,
                          "reference_workers": args.reference_workers,
                          "ratio": round(ref["seconds"] / main_case["seconds"], 3)}), flush=True)


if __name__ == "__main__":
    main()
