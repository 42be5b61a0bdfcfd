"""Regenerate docs/gallery/: every gallery scene (paper §7, Figs. 4–9) through `featherfall run`,
its contact sheet (downscaled) and a summary of its report.

    .venv/bin/python scripts/gallery.py [--out out/gallery] [SCENE ...]

Settings (stated in docs/gallery/README.md): the optimisation runs with a coarse gas
(`--gas-spacing 0.5`, 512 gas particles in a 4 m box) and one pass, so the whole gallery takes
minutes, not hours; everything else is each command's default.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
GALLERY = [
    ("two_constraints", "Fig. 4: a feather through two intermediate constraints"),
    ("helix", "Fig. 4: a feather along a helix partial trajectory"),
    ("maze", "Fig. 5: a feather through a maze"),
    ("letters", "Fig. 6: thirty leaves falling to spell HI on the ground"),
    ("shapes_air", "Fig. 7: thirty maple leaves forming a ring in the air"),
    ("gust", "Fig. 8: twenty leaves thrown by a gust, landing as a V"),
    ("picture", "Fig. 9: forty feathers landing as the picture of a tree"),
]
SETTINGS = ["--gas-spacing", "0.5", "--outer", "1", "--iterations", "3"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "gallery")
    ap.add_argument("--render-only", action="store_true",
                    help="only redo the previews of earlier runs in --out (featherfall render) and the pictures")
    ap.add_argument("scenes", nargs="*")
    args = ap.parse_args()
    todo = [g for g in GALLERY if not args.scenes or g[0] in args.scenes]
    dest = ROOT / "docs" / "gallery"
    dest.mkdir(parents=True, exist_ok=True)
    summary_path = dest / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    for name, caption in todo:
        out = args.out / name
        if args.render_only:
            r = subprocess.run([str(ROOT / ".venv" / "bin" / "featherfall"), "render", str(out)], cwd=ROOT,
                               capture_output=True, text=True)
            if r.returncode != 0:
                print(f"{name}: render failed: {r.stderr.strip()}")
                return 1
            im = Image.open(out / "contact_sheet.png").convert("RGB")
            im.thumbnail((720, 720))
            im.quantize(colors=128).save(dest / f"{name}.png", optimize=True)
            print(f"{name}: previews redone", flush=True)
            continue
        cmd = [str(ROOT / ".venv" / "bin" / "featherfall"), "run", f"scenes/{name}.toml", "--out", str(out), *SETTINGS]
        t0 = time.perf_counter()
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if r.returncode != 0:
            print(f"{name}: failed: {r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode}")
            return 1
        rep = json.loads((out / "report.json").read_text())
        im = Image.open(out / "contact_sheet.png").convert("RGB")
        im.thumbnail((720, 720))
        im.quantize(colors=128).save(dest / f"{name}.png", optimize=True)
        opt = rep["optimization"]
        summary[name] = {
            "caption": caption,
            "command": "featherfall run " + f"scenes/{name}.toml --out out/gallery/{name} " + " ".join(SETTINGS),
            "objects": len(rep["rotation"]["objects"]),
            "constraints_met": f"{sum(c['satisfied'] for c in opt['constraints'])}/{len(opt['constraints'])}",
            "max_constraint_error_m": opt["max_constraint_error"],
            "E": [opt["cost"][0], opt["cost"][-1]],
            "stage_seconds": {k: round(v["seconds"], 1) for k, v in rep["run"]["stages"].items()},
            "wall_seconds": round(wall, 1),
        }
        print(f"{name}: {summary[name]['constraints_met']} constraints, E {opt['cost'][0]:.4g} -> "
              f"{opt['cost'][-1]:.4g}, {wall:.0f} s", flush=True)
        summary_path.write_text(json.dumps(summary, indent=2))
    lines = ["# Gallery (paper §7, Figs. 4–9)", "",
             "Each scene in `scenes/` run end to end by `featherfall run` (plan, optimise, rotate, export,",
             "render); the pictures are the runs' contact sheets. Regenerate with",
             "`.venv/bin/python scripts/gallery.py` (all) or `... scripts/gallery.py maze` (one).",
             "The optimisation uses a coarse gas (`--gas-spacing 0.5`: 512 gas particles) and one pass so the",
             "gallery takes minutes; the paper-scale settings are the defaults (BENCHMARKS.md).", ""]
    for name, caption in GALLERY:
        s = summary.get(name)
        if not s:
            continue
        st = ", ".join(f"{k} {v} s" for k, v in s["stage_seconds"].items())
        lines += [f"## {caption}", "", f"![{name}]({name}.png)", "", f"`{s['command']}`", "",
                  f"{s['objects']} objects; constraints met {s['constraints_met']} (max error "
                  f"{s['max_constraint_error_m']:.1e} m); E {s['E'][0]:.4g} → {s['E'][1]:.4g}; {st}.", ""]
    (dest / "README.md").write_text("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
