"""The ``featherfall`` command.  Parses, calls one library function, prints.

Bad input gets one line on stderr (``error: <where>: <problem>``) and exit status 2.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Controllable motion of leaves and feathers in air (Shi et al. 2005 and beyond).")


def _fail(message: str, code: int = 2) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


class _RichProgress:
    """Progress display for long builds (a bar on a terminal, plain lines otherwise)."""

    def __init__(self, quiet: bool = False):
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.console = Console(stderr=True, quiet=quiet)
        self.bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                            TimeElapsedColumn(), console=self.console, transient=False)
        self.task = None

    def __enter__(self):
        self.bar.__enter__()
        return self

    def __exit__(self, *exc):
        self.bar.__exit__(*exc)

    def start(self, total, label=""):
        self.task = self.bar.add_task(label, total=total)

    def set_total(self, total):
        if self.task is not None:
            self.bar.update(self.task, total=total)

    def advance(self, n=1):
        if self.task is not None and n:
            self.bar.advance(self.task, n)

    def message(self, text):
        self.bar.console.log(text)


@app.command("build-db")
def build_db(
    out: Path = typer.Option(..., "--out", help="Output database file (.npz); written atomically."),
    preset: str = typer.Option("default", help="tiny | default | large"),
    style: Optional[str] = typer.Option(None, help="Motion style: streamline | feather | leaf (default feather)."),
    workers: int = typer.Option(2, help="Dask worker processes on a local cluster; 0 runs in this process."),
    scheduler: Optional[str] = typer.Option(None, help="Address of a running Dask scheduler (tcp://host:8786)."),
    until_saturated: bool = typer.Option(False, "--until-saturated",
                                         help="Add simulations until few new segments are novel."),
    config: Optional[Path] = typer.Option(None, help="TOML file overriding preset fields (and [[vortex]] tables)."),
    res: Optional[int] = typer.Option(None, help="Grid cells per axis (overrides the preset)."),
    simulations: Optional[int] = typer.Option(None, help="Number of simulations (overrides the preset)."),
    frames: Optional[int] = typer.Option(None, help="Frames per simulation (overrides the preset)."),
    seed: Optional[int] = typer.Option(None, help="Seed of the generator that draws force fields."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress display."),
) -> None:
    """Build a motion database: gas simulations, traced trajectories, segments, SVD, trees (§3)."""
    from .database.build import OutputError, build_database
    from .database.config import ConfigError, make_config

    if workers < 0:
        _fail(f"--workers: must be >= 0, got {workers}")
    try:
        cfg = make_config(preset, style=style, config_file=config, res=res, simulations=simulations,
                          frames=frames, seed=seed)
        from .database.build import check_output

        check_output(out)
    except (ConfigError, OutputError) as exc:
        _fail(str(exc))
    try:
        with _RichProgress(quiet) as prog:
            rep = build_database(cfg, out, workers=workers, scheduler=scheduler, until_saturated=until_saturated,
                                 progress=prog)
    except KeyboardInterrupt:
        typer.echo(f"interrupted: finished simulations are kept in {out}.partial; rerun the same command to "
                   "resume", err=True)
        raise typer.Exit(130)
    except (OutputError, OSError) as exc:
        _fail(str(exc))
    i = rep.info
    typer.echo(f"wrote {out}: {i['segments']} segments in {len(i['groups'])} groups from {i['trajectories']} "
               f"trajectories of {i['simulations']} simulations ({i['bytes'] / 1e6:.2f} MB, "
               f"{i['build_seconds']:.1f} s; resumed {rep.resumed}, simulated {rep.simulated})")


@app.command("db-info")
def db_info(
    path: Optional[Path] = typer.Argument(None, help="Database file; default: the shipped feather database."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Summarise a motion database (counts, groups, SVD ranks and errors, trees, saturation)."""
    from .database.store import DatabaseFormatError, MotionDatabase

    try:
        info = MotionDatabase.load(path).info()
    except DatabaseFormatError as exc:
        _fail(str(exc))
    if as_json:
        typer.echo(json.dumps(info, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    con = Console()
    con.print(f"[bold]{info['path']}[/bold]  format {info['format_version']}, style [bold]{info['style']}[/bold], "
              f"preset {info['preset']}, {info['res']}³ grid, {info['fps']:g} fps")
    con.print(f"{info['simulations']} simulations, {info['trajectories']} trajectories, {info['segments']} segments,"
              f" {info['bytes'] / 1e6:.2f} MB, built in {info['build_seconds']:.1f} s; "
              f"{100 * (info['annotation_share_vortex'] or 0):.1f}% of points annotated vortex")
    t = Table("length", "segments", "rank", "energy kept", "rms error (m)", "max error (m)", "tree depth")
    for g in info["groups"]:
        e = g["reconstruction_error_m"]
        t.add_row(str(g["length"]), str(g["segments"]), str(g["rank"]), f"{g['energy_kept']:.5f}",
                  f"{e['rms']:.4f}", f"{e['max']:.4f}", str(g["tree_depth"]))
    con.print(t)
    conn = info.get("connection")
    if conn:
        con.print(f"connection table: {conn['representatives']} top-level representatives, window {conn['window']} "
                  f"frames, {conn['method']} fit{' about the vertical only' if conn['vertical_only'] else ''}, "
                  f"{100 * conn['connectible_share']:.0f}% of pairs connectible (cost <= {conn['threshold_m']} m)")
    sat = info.get("saturation")
    if sat:
        con.print(f"saturation (novel = farther than {sat['threshold_m']} m RMS; stop below "
                  f"{100 * sat['fraction']:.0f}%): " + ", ".join(
                      f"{c['simulations']}: {100 * c['novel_fraction']:.0f}%" for c in sat["curve"])
                  + (" — saturated" if sat["saturated"] else " — not saturated (max_simulations reached)"))


@app.command("plot-db")
def plot_db(
    path: Optional[Path] = typer.Argument(None, help="Database file; default: the shipped feather database."),
    out: Path = typer.Option(Path("trajectories.png"), "--out", help="PNG to write."),
    max_segments: int = typer.Option(400, help="At most this many segments drawn."),
) -> None:
    """Draw database segments where they were traced, coloured by annotation (vortex / laminar)."""
    from .database.build import OutputError, check_output
    from .database.plot import plot_database
    from .database.store import DatabaseFormatError, MotionDatabase

    try:
        check_output(out)
        db = MotionDatabase.load(path)
    except (DatabaseFormatError, OutputError) as exc:
        _fail(str(exc))
    plot_database(db, out, max_segments=max_segments)
    typer.echo(f"wrote {out}")


@app.command("plan")
def plan(
    scene: Path = typer.Argument(..., help="Scene file (.toml); see docs/scenes.md."),
    out: Path = typer.Option(..., "--out", help="Output folder: plan.npz, report.json, plan.png."),
    db: Optional[Path] = typer.Option(None, "--db", help="Motion database; default: the shipped one of the "
                                                         "scene's style."),
    workers: int = typer.Option(1, help="Objects planned in parallel by this many processes."),
    time_limit: float = typer.Option(5.0, "--time-limit", help="Seconds per RRT attempt of one portion."),
    picture: bool = typer.Option(True, "--picture/--no-picture", help="Also write DIR/plan.png."),
) -> None:
    """Plan every object's path through its constraints with database segments (§4)."""
    from .database.store import DatabaseFormatError
    from .planning import PlanningError, plan_scene, write_plan
    from .scene import SceneError, load_scene

    if workers < 1:
        _fail(f"--workers: must be >= 1, got {workers}")
    if out.exists() and not out.is_dir():
        _fail(f"--out {out}: exists and is not a folder")
    try:
        sc = load_scene(scene)
    except SceneError as exc:
        _fail(str(exc))
    try:
        with _RichProgress() as prog:
            prog.start(len(sc.objects), "objects planned")
            result = plan_scene(sc, db, workers=workers, time_limit=time_limit,
                                progress=lambda i, n: prog.advance(1))
    except (DatabaseFormatError, PlanningError) as exc:
        _fail(str(exc))
    npz, rep = write_plan(result, out)
    if picture:
        from .planning.plot import plot_plan

        plot_plan(sc, result.positions, result.annotations, result.names, out / "plan.png")
    r = result.report
    typer.echo(f"wrote {npz} and {rep}: {r['objects']} objects, status {r['status']}, "
               f"{sum(c['satisfied'] for c in r['constraints'])}/{len(r['constraints'])} constraints met, "
               f"{r['timings']['total']:.1f} s")
    if r["status"] == "failed":
        bad = [q for q in r["rrt"] if q["status"] == "failed"]
        q = bad[0]
        _fail(f"{scene}: object {q['object']!r}, frames {q['frames'][0]}-{q['frames'][1]}: no collision-free path "
              f"found within the time limit (target walled in?); best effort written to {npz}, marked failed")


@app.command("optimize")
def optimize_cmd(
    scene: Path = typer.Argument(..., help="Scene file (.toml)."),
    plan: Path = typer.Option(..., "--plan", help="The plan to start from (DIR/plan.npz)."),
    out: Path = typer.Option(..., "--out", help="Output folder: optimized.npz, report.json (optimization)."),
    method: str = typer.Option("lbfgs", help="lbfgs | pgd"),
    outer: int = typer.Option(3, help="Alternations of vortex fitting and state optimisation."),
    iterations: int = typer.Option(10, help="Iterations per alternation."),
    window: int = typer.Option(30, help="Optimise disjoint windows of this many frames in turn (0: all at once)."),
    gas_spacing: float = typer.Option(4.0 / 14, help="Gas particle spacing, m (4/14 m: 2744 in a 4 m cube)."),
    particles_per_object: int = typer.Option(5, help="Particles in each object's rigid cluster."),
) -> None:
    """Make the planned motion physically coherent: SPH gas and object particles, hard constraints,
    alternating vortex fitting (§5).  Ctrl-C writes the best iterate; a rerun resumes."""
    from .planning import PlanFileError
    from .scene import SceneError, load_scene
    from .spacetime.run import run_optimisation
    from .spacetime.solver import OptimiseOptions

    try:
        sc = load_scene(scene)
        opts = OptimiseOptions(method=method, outer=outer, iterations=iterations, window=window or None)
    except (SceneError, ValueError) as exc:
        _fail(str(exc))
    if out.exists() and not out.is_dir():
        _fail(f"--out {out}: exists and is not a folder")
    from .planning import read_plan

    try:
        read_plan(plan, sc)  # refuse a plan of another scene before any work or display starts
    except PlanFileError as exc:
        _fail(str(exc))
    try:
        with _RichProgress() as prog:
            windows = -(-sc.frames // window) if window else 1
            prog.start(outer * (windows * (iterations + 1) + 1), "optimisation steps")

            def show(info):
                prog.advance(1)
                prog.message(f"iteration {info['iteration']}: E = {info['cost']:.6g} (E_x {info['E_x']:.3g}, "
                             f"E_v {info['E_v']:.3g}, E_c {info['E_c']:.3g}), constraint error "
                             f"{info['constraint_error']:.2e}")

            sec = run_optimisation(sc, plan, out, opts, gas_spacing=gas_spacing,
                                   particles_per_object=particles_per_object, progress=show,
                                   message=prog.message)
    except PlanFileError as exc:
        _fail(str(exc))
    for bad in sec["infeasible_constraints"]:
        typer.echo(f"warning: {scene}: object {bad['object']!r}: {bad['constraints'][0]} and {bad['constraints'][1]} "
                   f"(frames {bad['frames'][0]}-{bad['frames'][1]}) need {bad['required_speed']:.1f} m/s, more than "
                   f"{bad['v_max']:g} m/s: met exactly, but no physical motion can; best compromise written",
                   err=True)
    state = "interrupted (best iterate written; rerun to resume)" if sec["interrupted"] else "done"
    typer.echo(f"wrote {out / 'optimized.npz'}: {state}; E {sec['cost'][0]:.6g} -> {sec['cost'][-1]:.6g} in "
               f"{sec['iterations']} iterations, max constraint error {sec['max_constraint_error']:.2e}, "
               f"{sec['seconds']:.1f} s")
    if sec["interrupted"]:
        raise typer.Exit(130)


def main() -> None:  # pragma: no cover - entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
