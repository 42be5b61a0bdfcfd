"""Where per-object work runs: this process, a pool of local processes, or a Dask cluster.

Planning and rotation treat objects independently, each from its own seeded stream, so they
give the same result wherever an object runs; these helpers are the part they share.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor


class SchedulerError(ValueError):
    """A Dask scheduler address that cannot be reached; the message is one line naming it."""


def auto_workers(n_objects: int) -> int:
    """Worker processes for ``workers=0``: one per core, no more than objects; 1 (in this
    process, no pool to start) for a single object or a single core."""
    return max(1, min(os.cpu_count() or 1, n_objects))


def connect_scheduler(address: str, timeout: float = 5.0):
    """A Dask client of the scheduler at ``address``; SchedulerError naming it if it cannot be
    reached within ``timeout`` seconds."""
    try:
        from distributed import Client
    except ImportError as exc:  # pragma: no cover - a dependency of the package
        raise SchedulerError(f"--scheduler {address}: the Dask distributed package is not installed") from exc
    try:
        return Client(address, timeout=f"{timeout}s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise SchedulerError(f"--scheduler {address}: cannot reach a Dask scheduler there within {timeout:g} s "
                             f"({reason})") from None


def spawn_pool(workers: int, **kwargs) -> ProcessPoolExecutor:
    """A pool of ``workers`` spawned (not forked) processes: a fork of a process whose OpenMP
    threads have started can hang in the child."""
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"), **kwargs)


def _load_picture_modules() -> None:
    """Initializer of a picture process: the drawing modules, imported before any task, at a
    lower priority than the command's own work, which they must not slow."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the command's to handle; it ends us
    try:
        os.nice(10)
    except OSError:  # pragma: no cover - not permitted here
        pass
    import io

    import matplotlib.figure
    import mpl_toolkits.mplot3d  # noqa: F401

    from .motion import plausibility, plot  # noqa: F401

    # a first drawing of the kinds of artist the pictures use (3D lines, histograms, a log axis,
    # legends, titles) loads the fonts, renderer and caches the first real picture would pay for
    from matplotlib.collections import LineCollection
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    fig = matplotlib.figure.Figure(figsize=(4, 2), dpi=60)
    ax = fig.add_subplot(1, 3, 1, projection="3d")
    ax.add_collection3d(Line3DCollection([[(0, 0, 0), (1, 1, 1)]], colors="0.3"))
    ax.scatter([0], [0], [0], s=10)
    flat = fig.add_subplot(1, 3, 2)
    flat.add_collection(LineCollection([[(0, 0), (1, 1)]]))
    flat.hist([0.1, 0.2, 0.5], bins=4, label="a")
    flat.hist([0.1, 0.3], bins=4, histtype="step", label="b")
    flat.legend(fontsize=7, loc="upper right")
    log = fig.add_subplot(1, 3, 3)
    log.set_xscale("log")
    log.plot([1e-3, 1e2], [0, 1])
    log.set_title("t", fontsize=11)
    fig.suptitle("s")
    fig.savefig(io.BytesIO(), format="png")


def _ready() -> None:
    """A task that only makes its process start (and run the initializer) now."""


def _call(target: str, args: tuple) -> None:
    """Call ``module:function`` with ``args``; the module is imported where this runs, so the
    command's own process need not import the drawing modules to hand the work over."""
    import importlib

    module, name = target.split(":")
    getattr(importlib.import_module(module), name)(*args)


class BackgroundPictures:
    """Pictures drawn by spawned processes that load matplotlib while the command works.

    Made at a command's start, the processes import the drawing modules (about half a second)
    at a lower priority, on the cores the command's own work leaves free; :meth:`start` hands a
    picture over as soon as its data exist, :meth:`draw` hands over the rest and returns when all
    are written (one process on two cores, one per picture on more).  Where processes cannot be
    started (or one dies), the pictures are drawn here instead: the same files either way."""

    def __init__(self, processes: int | None = None):
        if processes is None:
            # on two cores one process (two pictures one after the other beat two processes
            # loading matplotlib on the one core the command leaves: 2.4 against 2.7 s for the
            # maze's plan); more cores, one per picture
            processes = 1 if (os.cpu_count() or 1) <= 2 else 2
        self._pool = None
        self._started = []
        try:
            self._pool = spawn_pool(max(1, processes), initializer=_load_picture_modules)
            for _ in range(max(1, processes)):
                self._pool.submit(_ready)
        except (OSError, RuntimeError):
            self.close()

    def start(self, target: str, args: tuple) -> None:
        """Begin drawing ``module:function(*args)`` now; :meth:`draw` waits for it."""
        if self._pool is not None:
            try:
                self._started.append((target, args, self._pool.submit(_call, target, args)))
                return
            except RuntimeError:  # the pool broke (BrokenProcessPool is one)
                self.close()
        self._started.append((target, args, None))

    def draw(self, calls=()) -> None:
        """Draw every ``("module:function", args)`` of ``calls``, wait for those started, then end
        the processes; re-raises a drawing's own error."""
        from concurrent.futures.process import BrokenProcessPool

        for target, args in calls:
            self.start(target, args)
        started, self._started = self._started, []
        for target, args, future in started:
            if future is not None:
                try:
                    future.result()
                    continue
                except BrokenProcessPool:
                    self.close()
            _call(target, args)
        # every picture is written (files closed, renamed into place): the processes need not
        # wind down their interpreters before the command may exit
        self.close(abandon=True)

    def close(self, abandon: bool = False) -> None:
        """Stop the processes: after their work, or at once (``abandon``: nothing more will be
        drawn -- the pictures are written, or the command is failing or interrupted)."""
        if self._pool is None:
            return
        pool, self._pool = self._pool, None
        if abandon:
            for proc in list(getattr(pool, "_processes", {}).values()):
                proc.terminate()
        pool.shutdown(wait=not abandon, cancel_futures=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(abandon=exc_type is not None)


__all__ = ["BackgroundPictures", "SchedulerError", "auto_workers", "connect_scheduler", "spawn_pool"]
