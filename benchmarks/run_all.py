"""`make bench`: every benchmark, one JSON line per case on stdout."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

CASES = [
    [sys.executable, str(HERE / "gas_step.py"), "--res", "64", "--steps", "20"],
    [sys.executable, str(HERE / "tree_search.py")],
    [sys.executable, str(HERE / "sph_step.py")],
    [sys.executable, str(HERE / "sph_substep.py")],
    [sys.executable, str(HERE / "optimize_eval.py"), "--frames", "10"],
    [sys.executable, str(HERE / "optimize_kernels.py")],
    [sys.executable, str(HERE / "vortex_fit.py")],
    [sys.executable, str(HERE / "plan_scenes.py")],
    [sys.executable, str(HERE / "rotate_render.py")],
    [sys.executable, str(HERE / "render_preview.py")],
    [sys.executable, str(HERE / "build_db.py"), "--preset", "tiny", "--workers", "2", "--reference-workers", "0"],
    [sys.executable, str(HERE / "build_db.py"), "--preset", "default", "--workers", "2"],
    [sys.executable, str(HERE / "startup.py")],
    [sys.executable, str(HERE / "startup.py"), "--cold", "--repeats", "3"],
    [sys.executable, str(HERE / "core_sharing.py")],
    [sys.executable, str(HERE / "scaling.py"), "--counts", "25", "250"],
    [sys.executable, str(HERE / "falling_plates.py")],
]


def main() -> int:
    failed = 0
    for cmd in CASES:
        r = subprocess.run(cmd)
        failed += r.returncode != 0
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
