import os
import subprocess
import sys
from pathlib import Path

import pytest

if int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) > 1:
    # several test processes share the cores: one Numba thread each (two processes of two
    # spinning threads on two cores ran the CLI tests 10x slower than alone).  The pool keeps its
    # size, so the tests that compare thread counts still set two threads themselves.  (Setting
    # NUMBA_NUM_THREADS here instead clashes with the pool once a kernel compiles in this process.)
    import numba

    numba.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args, timeout=600, **kw):
    """Run the real `featherfall` command in a subprocess; returns CompletedProcess."""
    return subprocess.run([sys.executable, "-m", "featherfall.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, **kw)


def constraint(obj, frame, position=None, velocity=None, radius=None):
    """One [[constraint]] table of a scene, as TOML text."""
    lines = ["[[constraint]]", f"object = '{obj}'", f"frame = {frame}"]
    if position is not None:
        lines.append(f"position = {[float(c) for c in position]}")
    if velocity is not None:
        lines.append(f"velocity = {[float(c) for c in velocity]}")
    if radius is not None:
        lines.append(f"radius = {float(radius)}")
    return "\n".join(lines) + "\n"


def feather_scene(name, frames, starts, constraints="", obstacles="", seed=1):
    """TOML text of a feather scene in the 4 m cube: ``starts`` maps object name -> start position."""
    objs = "".join(f"[[object]]\nname = '{n}'\nmodel = 'feather'\nmass = 0.003\nsize = 0.2\n"
                   f"start = {{ frame = 0, position = {[float(c) for c in p]} }}\n" for n, p in starts.items())
    return (f"[scene]\nname = '{name}'\nframes = {frames}\ndomain = [[0, 0, 0], [4, 4, 4]]\nseed = {seed}\n"
            + objs + constraints + obstacles)


@pytest.fixture(scope="session", autouse=True)
def _private_cache(tmp_path_factory):
    """Database references measured by the tests are kept in the session's own folder, not in
    the user's cache (subprocesses inherit the variable)."""
    import os

    old = os.environ.get("FEATHERFALL_CACHE_DIR")
    os.environ["FEATHERFALL_CACHE_DIR"] = str(tmp_path_factory.mktemp("cache"))
    yield
    if old is None:
        os.environ.pop("FEATHERFALL_CACHE_DIR", None)
    else:
        os.environ["FEATHERFALL_CACHE_DIR"] = old


@pytest.fixture(scope="session")
def tiny_db(tmp_path_factory):
    """A tiny database built once per test session, in process."""
    from featherfall.database.build import build_database
    from featherfall.database.config import make_config

    out = tmp_path_factory.mktemp("db") / "tiny.npz"
    build_database(make_config("tiny"), out, workers=0)
    return out


def free_fall_path(frames, start=(2.0, 3.5, 2.0), size=0.2, mass=0.003, particles=5):
    """Centres and velocities (frames, 3) of a rigid cluster falling from rest under gravity
    alone, by the optimisation problem's own SPH predictor (open space, no gas)."""
    import numpy as np

    from featherfall.sph import SPHParams, frame_step, make_object_cluster
    from featherfall.spacetime.problem import SOUND_MACH

    p = SPHParams.for_spacing(4.0 / 14, mach=SOUND_MACH, dt_frame=1 / 30)
    c = make_object_cluster(start, size, mass, particles, 0)
    x, v = c.x.copy(), np.zeros_like(c.x)
    centres, vels = [x.mean(0)], [v.mean(0)]
    for _ in range(frames - 1):
        x, v = frame_step(x, v, c.m, c.kind, p)
        centres.append(x.mean(0))
        vels.append(v.mean(0))
    return np.array(centres), np.array(vels)


def _gl_available() -> bool:
    try:
        from featherfall.render.gl import create_context

        create_context().release()
        return True
    except Exception:  # noqa: BLE001
        return False


GL = _gl_available()
needs_gl = pytest.mark.skipif(not GL, reason="no OpenGL (EGL) context on this machine")
