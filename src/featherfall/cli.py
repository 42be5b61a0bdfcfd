"""The ``featherfall`` command.  Parses, calls one library function, prints.

Bad input gets one line on stderr (``error: <where>: <problem>``) and exit status 2.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

# the optimisation's defaults as the commands show them, kept equal to OptimiseOptions' by a test
# (the solver module is imported only when a command runs: the CLI starts without NumPy/SciPy)
_OPT_DEFAULTS = type("OptimiseDefaults", (), {"outer": 3, "tol": 0.01, "object_rounds": 1})

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Controllable motion of leaves and feathers in air (Shi et al. 2005 and beyond).")


def _scene_warnings(sc) -> None:
    """Print the scene's warnings (one line each) to standard error."""
    for w in getattr(sc, "warnings", ()):
        print(f"warning: {w}", file=sys.stderr)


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
        # one line, as written: never wrapped at the console's width (a long path stays whole for
        # whoever reads or greps the log)
        self.bar.console.print(text, soft_wrap=True, markup=False, highlight=False)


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


@app.command("build-reference")
def build_reference_cmd(
    out: Path = typer.Option(..., "--out", help="Folder for the reference files (one per --object)."),
    objects: list[str] = typer.Option(..., "--object", help="MODEL:SIZE:MASS (metres, kilograms), e.g. "
                                                             "leaf:0.12:0.0008; repeat for more."),
    db: Optional[Path] = typer.Option(None, "--db", help="Motion database whose flows to fly through "
                                                         "(default: the shipped feather database)."),
    stride: int = typer.Option(16, help="Release a plate from every n-th voxel per axis."),
    simulations: Optional[int] = typer.Option(None, help="Only the database's first N simulations."),
) -> None:
    """Build flight references: each object model flown freely through a database's own flows (the
    final animation's plausibility reference; the shipped ones are in featherfall/data/flight)."""
    from .database.store import DatabaseFormatError, MotionDatabase, shipped_database
    from .rotation.reference import build_flight_reference

    specs = []
    for spec in objects:
        parts = spec.split(":")
        try:
            model, size, mass = parts[0], float(parts[1]), float(parts[2])
            if len(parts) != 3 or not (size > 0 and mass > 0):
                raise ValueError
        except (ValueError, IndexError):
            _fail(f"--object {spec!r}: expected MODEL:SIZE:MASS with size (m) and mass (kg) > 0, e.g. leaf:0.12:0.0008")
        if model not in ("leaf", "maple", "feather") and not Path(model).is_file():
            _fail(f"--object {spec!r}: model {model!r} is neither leaf, maple, feather nor an .obj file")
        specs.append((model, size, mass))
    if stride < 1:
        _fail(f"--stride: must be >= 1, got {stride}")
    if out.exists() and not out.is_dir():
        _fail(f"--out {out}: exists and is not a folder")
    path = db or shipped_database("feather")
    try:
        MotionDatabase.load(path)
    except DatabaseFormatError as exc:
        _fail(str(exc))
    with _RichProgress() as prog:
        prog.start(simulations or 0, "simulations flown")

        def show(i, n):
            prog.set_total(n)
            prog.advance(1)

        paths = build_flight_reference(path, specs, out, stride=stride, simulations=simulations, progress=show)
    typer.echo("wrote " + ", ".join(str(p) for p in paths))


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
    workers: int = typer.Option(0, help="Objects planned in parallel by this many processes (0: one per core, "
                                        "none for a single object)."),
    scheduler: Optional[str] = typer.Option(None, help="Plan on the Dask cluster of this scheduler "
                                                       "(tcp://host:8786) instead of local processes."),
    time_limit: float = typer.Option(5.0, "--time-limit", help="Seconds per RRT attempt of one portion."),
    picture: bool = typer.Option(True, "--picture/--no-picture", help="Also write DIR/plan.png."),
) -> None:
    """Plan every object's path through its constraints with database segments (§4)."""
    from .database.store import DatabaseFormatError
    from .planning import PlanningError, plan_scene, write_plan
    from .scene import SceneError, load_scene

    if workers < 0:
        _fail(f"--workers: must be >= 0, got {workers}")
    if out.exists() and not out.is_dir():
        _fail(f"--out {out}: exists and is not a folder")
    try:
        sc = load_scene(scene)
    except SceneError as exc:
        _fail(str(exc))
    _scene_warnings(sc)
    _check_scheduler(scheduler)
    from contextlib import nullcontext

    from .workers import BackgroundPictures

    # the picture processes load matplotlib while the objects are planned
    with BackgroundPictures() if picture else nullcontext() as pictures:
        try:
            with _RichProgress() as prog:
                prog.start(len(sc.objects), "objects planned")
                result = plan_scene(sc, db, workers=workers, time_limit=time_limit,
                                    progress=lambda i, n: prog.advance(1), scheduler=scheduler)
        except (DatabaseFormatError, PlanningError) as exc:
            _fail(str(exc))
        result.report["scene_path"] = str(scene.resolve())
        if picture:
            out.mkdir(parents=True, exist_ok=True)
            pictures.start("featherfall.motion.plot:plot_plan",
                           (sc, result.positions, result.annotations, result.names, out / "plan.png"))
        npz, rep = write_plan(result, out)
        if picture:  # the plausibility picture reads the plan file just written
            pictures.draw([("featherfall.motion.plausibility:write_picture", (out, sc, result.report["database"]))])
    r = result.report
    _warn_timing(scene, r)
    _warn_contact(scene, r)
    for e in r.get("shared_air") or []:
        if e["planned"]:
            side = e.get("sideways") or {}
            added = (f", which adds {side['added_rms_m_s']['median']:.2f} m/s sideways (rms, median; the flow's own "
                     f"{side['flow_rms_m_s']['median']:.2f} m/s: ratio {side['ratio']['median']:.2f}, at most "
                     f"{side['ratio']['max']:.2f})") if side else ""
            typer.echo(f"group {e['group']!r}: carried by one air, the database's simulation {e['simulation']} "
                       f"(symmetry {e['symmetry']}, {e['shift_frames']} frames later), moved onto the landings by "
                       f"{e['offset_rms_m']:.2f} m rms{added}")
        else:
            typer.echo(f"warning: {scene}: group {e['group']!r}: {e['reason']}; planned object by object", err=True)
    typer.echo(f"wrote {npz} and {rep}: {r['objects']} objects, status {r['status']}, "
               f"{sum(c['satisfied'] for c in r['constraints'])}/{len(r['constraints'])} constraints met, "
               f"{r['timings']['total']:.1f} s")
    if r["status"] == "failed":
        bad = [q for q in r["rrt"] if q["status"] == "failed"]
        q = bad[0]
        _fail(f"{scene}: object {q['object']!r}, frames {q['frames'][0]}-{q['frames'][1]}: no collision-free path "
              f"found within the time limit (target walled in?); best effort written to {npz}, marked failed")


def _check_scheduler(address: str | None) -> None:
    """One-line error and exit 2, before any work or display, if the Dask scheduler at
    ``address`` cannot be reached (within 5 s)."""
    if not address:
        return
    from .workers import SchedulerError, connect_scheduler

    try:
        connect_scheduler(address).close()
    except SchedulerError as exc:
        _fail(str(exc))


def _warn_contact(scene: Path, report: dict, shown: int = 5) -> None:
    """One warning line per position target whose mesh, as the plan lays it, reaches into the ground
    or an obstacle (at most ``shown``)."""
    bad = report.get("keyframe_contact") or []
    for b in bad[:shown]:
        into = " and ".join(x for x in (f"{b['obstacle_mm']:.1f} mm into {b['obstacle']}" if b["obstacle_mm"] > 0 else "",
                                        f"{b['ground_mm']:.1f} mm into the ground" if b["ground_mm"] > 0 else "") if x)
        typer.echo(f"warning: {scene}: {b['source']}: the mesh of {b['object']!r} at frame {b['frame']} "
                   f"({'lying flat' if b['landing'] else 'as planned'}) reaches {into}", err=True)
    if len(bad) > shown:
        typer.echo(f"warning: {scene}: {len(bad) - shown} more targets whose mesh reaches in "
                   f"(report.json: keyframe_contact)", err=True)


def _warn_timing(scene: Path, report: dict, shown: int = 5) -> None:
    """One warning line per constraint pair whose timing the style cannot follow (at most ``shown``)."""
    bad = report.get("implausible_constraints") or []
    for b in bad[:shown]:
        typer.echo(f"warning: {scene}: object {b['object']!r}: {b['constraints'][0]} and {b['constraints'][1]} "
                   f"(frames {b['frames'][0]}-{b['frames'][1]}) {b['problem']}", err=True)
    if len(bad) > shown:
        typer.echo(f"warning: {scene}: {len(bad) - shown} more constraint pairs the style cannot follow "
                   f"(report.json: implausible_constraints)", err=True)


@app.command("optimize")
def optimize_cmd(
    scene: Path = typer.Argument(..., help="Scene file (.toml)."),
    plan: Path = typer.Option(..., "--plan", help="The plan to start from (DIR/plan.npz)."),
    out: Path = typer.Option(..., "--out", help="Output folder: optimized.npz, report.json (optimization)."),
    method: str = typer.Option("lbfgs", help="lbfgs | pgd"),
    outer: int = typer.Option(_OPT_DEFAULTS.outer, help="Alternations of vortex fitting and state optimisation, at most."),
    tol: float = typer.Option(_OPT_DEFAULTS.tol, help="Converged once a pass without the path's balls lowers E by less "
                              "than this share."),
    iterations: int = typer.Option(0, help="Steps per window and alternation (0: no window sweeps)."),
    window: int = typer.Option(30, help="Optimise disjoint windows of this many frames in turn (0: all at once)."),
    gas_spacing: float = typer.Option(4.0 / 14, help="Gas particle spacing, m (4/14 m: 2744 in a 4 m cube)."),
    particles_per_object: int = typer.Option(5, help="Particles in each object's rigid cluster."),
    object_rounds: int = typer.Option(_OPT_DEFAULTS.object_rounds,
                                      help="Gauss-Newton candidates on the objects' paths per alternation (0: off)."),
    air_stage: Optional[bool] = typer.Option(None, "--air-stage/--no-air-stage",
                                             help="In every pass, try setting the gas moving to carry the "
                                                  "objects (kept only if E falls; pays where nearby objects move like "
                                                  "one air). Default: on where a group has air = \"shared\"."),
) -> None:
    """Make the planned motion physically coherent: SPH gas and object particles, hard constraints,
    alternating vortex fitting (§5).  Ctrl-C writes the best iterate; a rerun resumes."""
    from .planning import PlanFileError
    from .scene import SceneError, load_scene
    from .spacetime.run import run_optimisation
    from .spacetime.solver import OptimiseOptions

    try:
        sc = load_scene(scene)
        if object_rounds < 0:
            raise ValueError(f"--object-rounds must be >= 0, got {object_rounds}")
        opts = OptimiseOptions(method=method, outer=outer, iterations=iterations, window=window or None,
                               object_rounds=object_rounds, tol=tol, air_stage=air_stage)
    except (SceneError, ValueError) as exc:
        _fail(str(exc))
    _scene_warnings(sc)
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
            # at most, per pass: the pass start, a force field, the object candidates, the window steps
            prog.start(outer * (2 + object_rounds + windows * iterations), "optimisation steps")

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
    except KeyboardInterrupt:  # before the first iterate or while writing: what is on disk stays as it was
        typer.echo(f"interrupted outside the optimisation steps; earlier outputs in {out} are kept; rerun to "
                   "optimise", err=True)
        raise typer.Exit(130)
    for bad in sec["infeasible_constraints"]:
        typer.echo(f"warning: {scene}: object {bad['object']!r}: {bad['constraints'][0]} and {bad['constraints'][1]} "
                   f"(frames {bad['frames'][0]}-{bad['frames'][1]}) need {bad['required_speed']:.1f} m/s, more than "
                   f"{bad['v_max']:g} m/s: met exactly, but no physical motion can; best compromise written",
                   err=True)
    g = sec.get("style_guard")
    if g and (g["cut_candidates"] or g["refused_candidates"] or g["refused_window_steps"]):
        typer.echo(f"style guard: kept the paths' style score at {g['final']:.3g} (limit {g['limit']:.3g}; the "
                   f"plan's {g['plan']:.3g}): {g['cut_candidates']} object steps shortened, {g['refused_candidates']} "
                   f"refused, {g['refused_window_steps']} window steps refused")
    for a in sec.get("air") or []:
        typer.echo(f"air stage, pass {a['pass']}: {'kept' if a['kept'] else 'not kept'} (gas at "
                   f"{a['gas_speed_rms_m_s']:.2f} m/s rms; E {a['E_before']:.6g} -> "
                   f"{'-' if a['E_after'] is None else format(a['E_after'], '.6g')})")
    state = "interrupted (best iterate written; rerun to resume)" if sec["interrupted"] else "done"
    typer.echo(f"wrote {out / 'optimized.npz'}: {state}; E {sec['cost'][0]:.6g} -> {sec['cost'][-1]:.6g} in "
               f"{sec['iterations']} iterations, max constraint error {sec['max_constraint_error']:.2e}, "
               f"{sec['seconds']:.1f} s")
    if sec["interrupted"]:
        raise typer.Exit(130)


def _scene_and_out(scene: Path, out: Path | None = None):
    """Load a scene (one-line error and exit 2 if bad) and check ``out`` can be a folder."""
    from .scene import SceneError, load_scene

    try:
        sc = load_scene(scene)
    except SceneError as exc:
        _fail(str(exc))
    _scene_warnings(sc)
    if out is not None and out.exists() and not out.is_dir():
        _fail(f"--out {out}: exists and is not a folder")
    return sc


@app.command("rotate")
def rotate_cmd(
    scene: Path = typer.Argument(..., help="Scene file (.toml)."),
    in_path: Path = typer.Option(..., "--in", help="The path to rotate along (DIR/optimized.npz, plan layout)."),
    out: Path = typer.Option(..., "--out", help="Output folder: animation.npz, report.json (rotation)."),
    mode: str = typer.Option("flight", help="flight (the plate flies along its path: flutter, tumble, sway; "
                                            "the default) | paper (§6 rasterised drag torque) | quasi-steady (thin-plate "
                                            "load model), for objects without a rotation key in the scene file"),
    seed: Optional[int] = typer.Option(None, help="Seed of the built-in models (default: the scene's)."),
    workers: int = typer.Option(0, help="Objects rotated in parallel by this many processes (0: one per core "
                                        "for many objects, none for a few)."),
    scheduler: Optional[str] = typer.Option(None, help="Rotate on the Dask cluster of this scheduler "
                                                       "(tcp://host:8786)."),
) -> None:
    """Rotate every object along its path (§6): by default fly it as a plate, so it flutters and sways
    about the path (exactly on it at every constraint); paper / quasi-steady keep the path as it is."""
    from .motion.file import PlanFileError, read_plan
    from .rotation import MODES
    from .rotation.run import describe_modes, rotate_animation

    if mode not in MODES:
        _fail(f"--mode: must be one of {' | '.join(MODES)}, got {mode!r}")
    if workers < 0:
        _fail(f"--workers: must be >= 0, got {workers}")
    sc = _scene_and_out(scene, out)
    try:
        read_plan(in_path, sc)
    except (PlanFileError, ValueError) as exc:
        _fail(" ".join(str(exc).split()))
    _check_scheduler(scheduler)
    try:
        with _RichProgress() as prog:
            prog.start(len(sc.objects), "objects rotated")
            sec = rotate_animation(sc, in_path, out, mode=mode, seed=seed, workers=workers, scheduler=scheduler,
                                   progress=lambda i, n: prog.advance(1))
    except (PlanFileError, ValueError) as exc:
        _fail(" ".join(str(exc).split()))
    fastest = max(sec["objects"], key=lambda o: o["max_angular_speed_rad_s"])
    typer.echo(f"wrote {out / 'animation.npz'}: {len(sec['objects'])} objects, mode {describe_modes(sec)}, "
               f"fastest turn "
               f"{fastest['max_angular_speed_rad_s']:.2f} rad/s ({fastest['object']}), max constraint error "
               f"{sec['max_constraint_error']:.1e} m, {sec['seconds']:.1f} s")
    from .motion.contact import short
    from .motion.report import read_report

    contact = ((read_report(out).get("plausibility") or {}).get("animation.npz") or {}).get("contact")
    if contact:
        typer.echo(f"contact: {short(contact)} (goal {contact['goal_mm']:g} mm: "
                   f"{'met' if contact['passed'] else 'not met'})")


@app.command("export")
def export_cmd(
    scene: Path = typer.Argument(..., help="Scene file (.toml)."),
    in_path: Optional[Path] = typer.Option(None, "--in", help="Animation to export (plan layout; default: the first "
                                                              "of DIR/animation.npz, optimized.npz, plan.npz)."),
    out: Path = typer.Option(..., "--out", help="Output folder: animation.usdc (+ textures), animation.glb."),
    blender_script: bool = typer.Option(False, "--blender-script",
                                        help="Also write DIR/blender_import.py: sets a Blender scene to the "
                                             "animation's frame rate and range and imports animation.usdc."),
) -> None:
    """Write the animation as USD (animation.usdc) and glTF binary (animation.glb) with textured models."""
    from .export import write_exports
    from .planning import PlanFileError

    sc = _scene_and_out(scene, out)
    try:
        paths = write_exports(out, sc, in_path, blender_script=blender_script)
    except (PlanFileError, ValueError) as exc:
        _fail(" ".join(str(exc).split()))
    extra = f"; in Blender: blender --python {paths['blender_script']}" if "blender_script" in paths else ""
    typer.echo(f"wrote {paths['usd']} and {paths['glb']}{extra}")


@app.command("scene-from-usd")
def scene_from_usd_cmd(
    stage: Path = typer.Argument(..., help="A USD stage (.usd, .usda, .usdc, .usdz; featherfall's animation.usdc "
                                           "or Blender's export of it) or a Blender file (.blend, needs Blender)."),
    out: Path = typer.Option(..., "--out", help="The scene file to write (.toml)."),
    scene: Optional[Path] = typer.Option(None, "--scene", help="The scene the stage belongs to (its objects and "
                                                               "settings; default: the record in the stage)."),
) -> None:
    """Take a scene's constraints back from a USD stage or a Blender file: empties as position (or
    velocity) constraints, curves as paths, static meshes' bounding boxes as obstacles."""
    import tempfile

    from .export.scene_stage import StageError, write_scene_from_stage

    base = _scene_and_out(scene) if scene is not None else None
    if out.exists() and out.is_dir():
        _fail(f"--out {out}: is a folder, expected a scene file path")
    try:
        if stage.suffix.lower() == ".blend":
            if not stage.is_file():
                _fail(f"{stage}: no such file")
            from .export.blender import blend_to_usd

            with tempfile.TemporaryDirectory() as tmp:
                usd = blend_to_usd(stage, Path(tmp) / (stage.stem + ".usda"))
                sc = write_scene_from_stage(usd, out, base)
        else:
            sc = write_scene_from_stage(stage, out, base)
    except (StageError, ValueError) as exc:
        _fail(" ".join(str(exc).split()))
    starts = sum(c.is_start for c in sc.constraints)
    typer.echo(f"wrote {out}: scene {sc.name!r}, {len(sc.objects)} objects, {len(sc.constraints) - starts} "
               f"constraints, {len(sc.obstacles)} obstacles")


@app.command("render")
def render_cmd(
    out: Path = typer.Argument(..., help="A run's output folder (preview.mp4, contact_sheet.png, trajectories.png)."),
    scene: Optional[Path] = typer.Option(None, "--scene", help="Scene file (default: the one DIR/run.json records)."),
    in_path: Optional[Path] = typer.Option(None, "--in", help="Animation (default: DIR/animation.npz, else "
                                                              "optimized.npz, else plan.npz)."),
    width: int = typer.Option(1280, help="Pixels."),
    height: int = typer.Option(720, help="Pixels."),
    follow: Optional[str] = typer.Option(None, "--follow", help="Add an inset view that follows this object (default: "
                                                                "on for a scene of one object)."),
    no_follow: bool = typer.Option(False, "--no-follow", help="No follow inset, even for one object."),
    trails: bool = typer.Option(False, "--trails", help="Draw each object's last second of path as a fading trail."),
    pattern_view: bool = typer.Option(True, "--pattern-view/--no-pattern-view",
                                      help="End on a view square to the last pattern keyframe (text or image)."),
    compare: bool = typer.Option(False, "--compare", help="Instead of the previews, write DIR/compare.mp4: the plan "
                                                          "(plan.npz) and the final animation side by side."),
    stills: bool = typer.Option(False, "--stills", help="Also path-trace stills with Mitsuba 3 (optional: "
                                                        "pip install mitsuba) into DIR/stills/frame_NNNN.png, "
                                                        "at the preview's width and height."),
    stills_frames: Optional[str] = typer.Option(None, "--stills-frames", help="Frames of the stills, e.g. 0,150,299 "
                                                                              "(default: the contact sheet's)."),
    spp: int = typer.Option(64, "--spp", help="Stills: samples per pixel."),
) -> None:
    """Redo the previews of a run: the video, the contact sheet and the trajectories picture
    (--stills: and high-quality stills with Mitsuba 3; --compare: the plan beside the result)."""
    from .pipeline import recorded_scene
    from .planning import PlanFileError
    from .render import render_outputs

    if not out.is_dir():
        _fail(f"{out}: not a folder")
    for name, value in (("--width", width), ("--height", height)):
        if not 16 <= value <= 8192:
            _fail(f"{name}: must be 16 .. 8192 pixels, got {value}")
    if follow is not None and no_follow:
        _fail("--follow: cannot be given with --no-follow")
    if compare and (stills or follow is not None or in_path is not None):
        other = "--stills" if stills else "--follow" if follow is not None else "--in"
        _fail(f"--compare: compares DIR/plan.npz with DIR's final animation and writes only DIR/compare.mp4; "
              f"leave out {other}")
    frames = None
    if stills_frames is not None:
        if not stills:
            _fail("--stills-frames: needs --stills")
        try:
            frames = [int(x) for x in stills_frames.split(",") if x.strip()]
        except ValueError:
            _fail(f"--stills-frames: expected frame numbers separated by commas, e.g. 0,150,299; got {stills_frames!r}")
        if not frames:
            _fail(f"--stills-frames: no frame numbers in {stills_frames!r}")
    if spp < 1:
        _fail(f"--spp: must be >= 1, got {spp}")
    scene = scene or recorded_scene(out)
    if scene is None:
        _fail(f"{out / 'run.json'}: no scene recorded; give --scene SCENE.toml")
    sc = _scene_and_out(scene)
    if compare:
        from .render import render_compare

        try:
            info = render_compare(out, sc, width=width, height=height, trails=trails, pattern=pattern_view)
        except (PlanFileError, ValueError) as exc:
            _fail(" ".join(str(exc).split()))
        typer.echo(f"wrote {info['path']} ({info['frames']} frames: {Path(info['plan']).name} | "
                   f"{Path(info['final']).name})")
        return
    from .render.outputs import check_follow

    try:
        check_follow(sc, follow)
    except ValueError as exc:
        _fail(" ".join(str(exc).split()))
    if stills:  # fail before the previews when Mitsuba is missing or a frame is out of range
        from .render.stills import check_stills

        try:
            check_stills(out, sc, in_path, frames)
        except (PlanFileError, ValueError) as exc:
            _fail(" ".join(str(exc).split()))
    try:
        info = render_outputs(out, sc, in_path, width=width, height=height, follow=False if no_follow else follow,
                              trails=trails, pattern=pattern_view)
    except (PlanFileError, ValueError) as exc:
        _fail(" ".join(str(exc).split()))
    typer.echo(f"wrote {out / 'preview.mp4'} ({info['frames']} frames, {info['backend']} backend, "
               f"{info['fps_rendered']:.0f} frames/s{', following ' + info['follow'] if info['follow'] else ''}), "
               f"{out / 'contact_sheet.png'}, {out / 'trajectories.png'}")
    if stills:
        from .render.stills import render_stills

        try:
            st = render_stills(out, sc, in_path, frames, width=width, height=height, spp=spp)
        except (PlanFileError, ValueError) as exc:
            _fail(" ".join(str(exc).split()))
        typer.echo(f"wrote {len(st['paths'])} stills in {out / 'stills'} ({st['width']}x{st['height']}, {spp} spp, "
                   f"Mitsuba {st['variant']}, {st['seconds_per_still']:.1f} s each): "
                   + ", ".join(Path(p).name for p in st["paths"]))


@app.command("run")
def run_cmd(
    scene: Path = typer.Argument(..., help="Scene file (.toml)."),
    out: Path = typer.Option(..., "--out", help="Output folder: every stage's files and report.json."),
    from_stage: Optional[str] = typer.Option(None, "--from", help="Rerun from this stage: plan | optimize | rotate | "
                                                                   "export | render."),
    until: Optional[str] = typer.Option(None, "--until", help="Stop after this stage."),
    db: Optional[Path] = typer.Option(None, "--db", help="Motion database (default: the shipped one of the style)."),
    workers: int = typer.Option(0, help="Objects planned in parallel by this many processes (0: one per core, "
                                        "none for a single object)."),
    scheduler: Optional[str] = typer.Option(None, help="Plan on the Dask cluster of this scheduler "
                                                       "(tcp://host:8786) instead of local processes."),
    outer: int = typer.Option(_OPT_DEFAULTS.outer, help="Optimisation: alternations of force fitting and state "
                              "optimisation, at most."),
    tol: float = typer.Option(_OPT_DEFAULTS.tol, help="Optimisation: converged once a pass without the path's balls "
                              "lowers E by less than this share."),
    iterations: int = typer.Option(0, help="Optimisation: steps per window and pass (0: no window sweeps)."),
    window: int = typer.Option(30, help="Optimisation: frames per window (0: all at once)."),
    gas_spacing: float = typer.Option(4.0 / 14, help="Optimisation: gas particle spacing, m."),
    particles_per_object: int = typer.Option(5, help="Optimisation: particles per object."),
    object_rounds: int = typer.Option(_OPT_DEFAULTS.object_rounds,
                                      help="Optimisation: Gauss-Newton candidates on the objects' paths per pass."),
    air_stage: Optional[bool] = typer.Option(None, "--air-stage/--no-air-stage",
                                             help="Optimisation: in every pass, try setting the gas moving "
                                                  "to carry the objects (kept only if E falls). Default: on where a "
                                                  "group has air = \"shared\"."),
    mode: str = typer.Option("flight", help="Rotation: flight | paper | quasi-steady, for objects without a rotation key."),
    width: int = typer.Option(1280, help="Preview width, pixels."),
    height: int = typer.Option(720, help="Preview height, pixels."),
) -> None:
    """Run every stage in order — plan, optimize, rotate, export, render — keeping each stage's output;
    a rerun resumes after the last finished stage (docs: featherfall.pipeline)."""
    from .pipeline import STAGES, PipelineError, RunOptions, StageUI, run_pipeline
    from .rotation import MODES

    if mode not in MODES:
        _fail(f"--mode: must be one of {' | '.join(MODES)}, got {mode!r}")
    if workers < 0:
        _fail(f"--workers: must be >= 0, got {workers}")
    if object_rounds < 0:
        _fail(f"--object-rounds: must be >= 0, got {object_rounds}")
    if not 0.0 <= tol < 1.0:
        _fail(f"--tol: must be in [0, 1), got {tol}")
    _check_scheduler(scheduler)
    opts = RunOptions(db=str(db) if db else None, workers=workers, scheduler=scheduler, outer=outer, iterations=iterations,
                      window=window, gas_spacing=gas_spacing, particles_per_object=particles_per_object,
                      object_rounds=object_rounds, tol=tol, air_stage=air_stage, rotation_mode=mode, width=width,
                      height=height)
    try:
        with _RichProgress() as prog:
            def start(name, i, n):
                prog.message(f"stage {i}/{n}: {name}")

            def done(name, seconds, skipped):
                prog.message(f"  {name}: {'up to date, skipped' if skipped else f'done in {seconds:.1f} s'}")

            def show(info):
                prog.message(f"  optimize: pass {info.get('outer', 0) + 1}, iteration {info['iteration']}: "
                             f"E = {info['cost']:.6g} (E_x {info['E_x']:.3g}, E_v {info['E_v']:.3g}, "
                             f"E_c {info['E_c']:.3g}), constraint error {info['constraint_error']:.2e}")

            results = run_pipeline(scene, out, opts, start=from_stage, until=until,
                                   ui=StageUI(start=start, message=prog.message, progress=show, done=done))
    except PipelineError as exc:
        _fail(" ".join(str(exc).split()))
    except KeyboardInterrupt:
        typer.echo(f"interrupted: finished stages are kept in {out}; rerun the same command to resume", err=True)
        raise typer.Exit(130)
    for stage in STAGES:
        if stage in results:
            r = results[stage]
            typer.echo(f"{stage:9s} {r['status']:8s} {r['seconds']:7.1f} s  {r['summary']}")
    typer.echo(f"outputs in {out}: " + ", ".join(f for f in ("plan.png", "preview.mp4", "animation.usdc",
                                                               "animation.glb", "report.json")
                                                 if (out / f).exists()))


def _fmt(x, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, list):
        return "–".join(_fmt(v, digits) for v in x)
    return f"{x:.{digits}g}"


@app.command("inspect")
def inspect_cmd(
    target: Path = typer.Argument(..., help="A run's folder (plan.npz, optimized.npz, animation.npz) or one motion file."),
    scene: Optional[Path] = typer.Option(None, "--scene", help="Scene file (default: the one DIR/run.json records)."),
    db: Optional[Path] = typer.Option(None, "--db", help="Reference database (default: the plan's, else the shipped "
                                                         "one of the scene's style)."),
    as_json: bool = typer.Option(False, "--json", help="Print the plausibility sections as JSON."),
    picture: Optional[Path] = typer.Option(None, "--picture", help="Also draw the plausibility picture (PNG) here."),
) -> None:
    """Plausibility of a run's motion at every stage: climbing, speed, curvature, acceleration, flutter,
    the optimised field, each against the style's reference, with the project's goals checked; and the
    meshes' contact: how deep they go below the ground, into an obstacle or through each other."""
    from .motion.plausibility import InspectError, inspect

    try:
        result = inspect(target, scene, db, picture)
    except InspectError as exc:
        _fail(" ".join(str(exc).split()))
    if as_json:
        typer.echo(json.dumps(result, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    con = Console()
    names = list(result)
    first = result[names[0]]
    ref = first["reference"]
    t = Table("figure", f"reference ({ref['kind']})", *names, title=f"plausibility: {target}")

    def row(label, get):
        vals = [get(ref)] + [get(result[n]["overall"]) for n in names]
        t.add_row(label, *[_fmt(v) for v in vals])

    row("airborne frames", lambda d: d.get("airborne_frames"))
    row("climbing share", lambda d: d.get("climbing_share"))
    for k in ("p10", "median", "p90"):
        row(f"speed {k} (m/s)", lambda d, k=k: (d.get("speed") or {}).get(k))
    for k in ("p10", "median", "p90"):
        row(f"descent {k} (m/s)", lambda d, k=k: (d.get("descent") or {}).get(k))
    row("curvature median (1/m)", lambda d: d.get("curvature_median"))
    row("acceleration p99 (m/s²)", lambda d: d.get("acceleration_p99"))
    row("largest acceleration (m/s²)", lambda d: d.get("max_acceleration_m_s2"))
    row("KS D speed", lambda d: (d.get("ks") or {}).get("speed"))
    row("KS D curvature", lambda d: (d.get("ks") or {}).get("curvature"))
    row("angular speed median (rad/s)", lambda d: (d.get("orientation") or {}).get("angular_speed_median"))
    row("tilt frequency (Hz)", lambda d: (d.get("orientation") or {}).get("tilt_frequency_hz"))
    row("sway rms (m)", lambda d: (d.get("orientation") or {}).get("sway_rms_m", d.get("sway_rms_m")))
    con.print(t)
    if any(result[n]["reference"]["kind"] != ref["kind"] for n in names):
        for n in names:
            con.print(f"{n}: reference {result[n]['reference']['description']}")
    else:
        con.print(f"reference ({ref['kind']}): {ref['description']}")
    for n in names:
        turn = result[n].get("orientation_reference")
        if turn:
            lo, hi = turn["tilt_frequency_hz"]
            con.print(f"{n}: tilt frequency judged against measured falls: {lo:.2f}-{hi:.2f} Hz for "
                      f"{turn['description']} ({turn['source']})")
        so = result[n].get("second_opinion")
        if so and so.get("unavailable"):
            for line in so["unavailable"]:
                con.print(f"{n}: {so['label']}: {line}")
        elif so:
            for line in so.get("problems") or []:
                con.print(f"{n}: second opinion: {line}")
            ks = so.get("ks") or {}
            orient = (so.get("orientation") or {}).get("reference") or {}
            con.print(f"{n}: {so['label']}: {so['reference']['description']}: KS D speed {_fmt(ks.get('speed'))}, "
                      f"curvature {_fmt(ks.get('curvature'))}; its tilt frequency {_fmt(orient.get('tilt_frequency_hz'))} "
                      f"Hz, median angular speed {_fmt(orient.get('angular_speed_median'))} rad/s")
    for n in names:
        sec = result[n]
        field = sec.get("field")
        if field:
            o = field["objects"]
            con.print(f"{n}: field at the objects rms {o['total']['rms']:.3g}, p99 {o['total']['p99']:.3g}, max "
                      f"{o['total']['max']:.3g} m/s² (vortices' share {100 * o['vortex_share']:.0f} %, "
                      f"{field['vortices']} vortices; the plan's vortex stretches of 1 s or more: "
                      f"{field.get('plan_vortex_stretches_1s', '?')}); at the gas p99 {field['gas']['total']['p99']:.3g} m/s²")
        peak = sec.get("max_acceleration")
        if peak and peak.get("value_m_s2") is not None:
            con.print(f"{n}: largest acceleration {peak['value_m_s2']:.3g} m/s² at frame {peak['frame']} of "
                      f"{peak['object']} (limit {peak['limit_m_s2']:.3g} m/s², 3 g; touchdowns left out: "
                      f"{peak['exempt_frames']} frames)")
        for e in sec.get("shared_air") or []:
            side = e.get("sideways")
            if e.get("planned") and side:
                con.print(f"{n}: group {e['group']!r} carried by one air (simulation {e['simulation']}): moved onto its "
                          f"landings by {e['offset_rms_m']:.2f} m rms (at most {e['offset_max_m']:.2f} m), adding "
                          f"{side['added_rms_m_s']['median']:.2f} m/s sideways (rms, median; at most "
                          f"{side['added_rms_m_s']['max']:.2f}, peak {side['added_peak_m_s']:.2f}) to the flow's own "
                          f"{side['flow_rms_m_s']['median']:.2f} m/s: ratio {side['ratio']['median']:.2f} (at most "
                          f"{side['ratio']['max']:.2f})")
        contact = sec.get("contact")
        if contact:
            from .motion.contact import describe

            con.print(f"{n}: contact: {describe(contact)}")
        marks = ", ".join(f"{'✓' if c['passed'] else '✗'} {c['name']} {_fmt(c['value'])} (limit {_fmt(c['limit'])}; "
                          f"{c.get('reference', ref['kind'])})" for c in sec["checks"])
        con.print(f"{n}: {'all goals met' if sec['passed'] else 'goals not met'}: {marks}")
    if picture is not None:
        con.print(f"wrote {picture}")


def main() -> None:  # pragma: no cover - entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
