"""Pictures drawn beside the command's work (featherfall.workers.BackgroundPictures)."""

from pathlib import Path

import numpy as np
import pytest

from featherfall import workers


def _write(path, value):
    Path(path).write_text(str(value))


def _fail(message):
    raise ValueError(message)


def test_pictures_in_processes_are_the_same_files_as_drawn_here(tmp_path):
    from featherfall.motion.plot import plot_plan
    from featherfall.scene import load_scene

    from conftest import ROOT

    sc = load_scene(ROOT / "scenes" / "maze.toml")
    t = np.linspace(0, 1, 40)[:, None, None]
    positions = np.asarray(sc.objects[0].start_position)[None, None] * (1 - t) + np.array([3.4, 0.05, 3.2]) * t
    annotations = np.zeros((40, 1), np.uint8)
    plot_plan(sc, positions, annotations, ["f1"], tmp_path / "here.png")
    with workers.BackgroundPictures() as pictures:
        pictures.draw([("featherfall.motion.plot:plot_plan", (sc, positions, annotations, ["f1"], tmp_path / "there.png")),
                       ("test_workers:_write", (tmp_path / "note.txt", 42))])
    assert (tmp_path / "there.png").read_bytes() == (tmp_path / "here.png").read_bytes()
    assert (tmp_path / "note.txt").read_text() == "42"


def test_a_drawing_error_reaches_the_command(tmp_path):
    with workers.BackgroundPictures() as pictures:
        with pytest.raises(ValueError, match="broken picture"):
            pictures.draw([("test_workers:_fail", ("broken picture",))])


def test_without_processes_the_pictures_are_drawn_here(tmp_path, monkeypatch):
    def no_pool(*a, **k):
        raise OSError("no processes here")

    monkeypatch.setattr(workers, "spawn_pool", no_pool)
    with workers.BackgroundPictures() as pictures:
        assert pictures._pool is None
        pictures.draw([("test_workers:_write", (tmp_path / "a.txt", "here"))])
    assert (tmp_path / "a.txt").read_text() == "here"


def test_leaving_on_an_error_stops_the_processes_at_once():
    import time

    pictures = workers.BackgroundPictures()
    t = time.perf_counter()
    while not pictures._pool._processes and time.perf_counter() - t < 10:
        time.sleep(0.01)
    procs = list(pictures._pool._processes.values())
    assert procs, "no picture process started"
    with pytest.raises(KeyboardInterrupt):
        with pictures:
            raise KeyboardInterrupt
    def running(pid):  # not gone and not a zombie awaiting its parent (the pool reaps them)
        try:
            with open(f"/proc/{pid}/stat") as fh:
                return fh.read().split(")")[-1].split()[0] != "Z"
        except (FileNotFoundError, ProcessLookupError):  # gone (perhaps while being read)
            return False

    t = time.perf_counter()
    while any(running(p.pid) for p in procs) and time.perf_counter() - t < 10:
        time.sleep(0.05)
    assert not any(running(p.pid) for p in procs), "a picture process is still running"
