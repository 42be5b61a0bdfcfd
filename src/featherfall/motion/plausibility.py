"""Plausibility of a motion: does it move like the real thing, measured against a reference?

Every motion file (``plan.npz``, ``optimized.npz``, ``animation.npz``) is measured the same way
and compared with a **reference** of the same style:

* ``database`` — the style database's own trajectories (its segments, put back where they were
  traced): the reference of every stage's path figures (climbing, speed, curvature), the
  animation's included;
* ``measured`` — measured falls of real plates (:mod:`featherfall.motion.measured`): the reference
  of the animation's turning (tilt frequency) — the band of frequencies that paper plates of each
  leaf's loading and width turn at, by the drops' own scaling (f D / U), so nothing of the flight
  model that makes the animation enters it;
* ``goal`` — the project's own rule, where no measurement speaks (a leaf turns at all: median
  angular speed of at least :data:`MIN_ANGULAR_SPEED`);
* a **second opinion**, labelled as such: the scene's object model flying freely through the
  database's own flows (:mod:`featherfall.motion.flightref`, made by the flight model under test),
  reported beside the animation's figures where such a reference exists, never deciding a goal.

Every check names the reference it is judged against (its ``reference`` key).

**Frames measured.** A frame of an object is *airborne* when the object is at least
:data:`AIRBORNE_HEIGHT` above the ground and moves at :data:`MOVING_SPEED` or faster: a leaf held
at its start before release, or lying where it landed, is not falling and is not counted.  Nor are
the frames of a partial trajectory: the animator drew them, the system meets them exactly; the
figures measure the motion the system made (the planner names a partial trajectory whose own
speeds the style cannot follow).
Velocities and accelerations are central differences of the positions (the same for every file
and for the reference, whatever velocities a file stores).

**Figures** (per object and over all objects):

* ``climbing_share`` — share of airborne frames moving up faster than :data:`CLIMB_SPEED`;
* ``speed`` and ``descent`` (−v_y) — 10th percentile, median, 90th percentile, m/s;
* ``ks`` — two-sample Kolmogorov–Smirnov D of speed and of curvature against the reference
  (0: the same distribution, 1: disjoint); curvature is §3.2's turning-angle curvature
  (:func:`featherfall.database.segment.curvature`) at airborne frames between airborne frames;
* ``acceleration_p99`` — 99th percentile of |a|, m/s²;
* with orientations (not all identity): ``angular_speed_median`` (rad/s, the angle between
  consecutive orientations × fps), ``tilt_frequency_hz`` (the largest peak above
  :data:`MIN_FREQUENCY` of the power spectrum of the horizontal components of the body's up axis,
  Hann-windowed, over airborne runs of at least :data:`MIN_RUN_SECONDS`; a leaf rocking side to
  side swings its up axis once per period, so this is the flutter frequency, and the tumbling
  frequency for a tumbling leaf; None when the up axis barely moves, ``tilt_motion`` below
  :data:`MIN_TILT_MOTION`), ``turning_rate_hz`` (turns or swings per second counted as the paper
  drops were, :func:`turning_rate`: what the measured band is compared with), ``tilt_motion``
  (rms of those components about their mean: the sine of
  a typical swing) and ``sway_rms_m`` (rms horizontal distance of the path from its own low-pass,
  a Gaussian of σ = :data:`SWAY_SIGMA` s after removing each run's linear trend: the side-to-side
  motion faster than ~0.5 Hz).

**The largest acceleration** (``max_acceleration``, :func:`largest_acceleration`): unlike the
figures above it is taken over *every* frame of every object, airborne or not, prescribed or not —
|x(f+1) − 2 x(f) + x(f−1)| × fps² at each inner frame f — except where a landing object touches the
ground (:func:`touchdown_frames`: the two last frames it moves and the first it lies still, for
every run of its ``resting`` frames), since there the ground, not the air, stops it.  Its value, frame and
object, against :data:`ACCELERATION_LIMIT` (3 g): a snap that air cannot give shows here even
where it lasts one frame, which the 99th percentile hides.

**Checks** (the project's goals; each with its value, limit, result and reference): climbing share
at most the database's plus :data:`CLIMB_MARGIN`; KS D of speed and of curvature at most
:data:`KS_LIMIT`; median speed within :data:`SPEED_TOLERANCE` of the database's; for the
animation of leaves, a turning rate within the measured band (:func:`orientation_reference`) and
a median angular speed of at least :data:`MIN_ANGULAR_SPEED` rad/s (goal); the largest acceleration
at most :data:`ACCELERATION_LIMIT` (``largest acceleration (m/s²)``; the style checks alone are
:data:`STYLE_CHECKS`, which :class:`StyleScore` folds into one number).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from .curves import gaussian_smooth
from .measures import ks_statistic

CLIMB_SPEED = 0.05          # m/s: moving up faster than this is climbing
AIRBORNE_HEIGHT = 0.05      # m above the ground
MOVING_SPEED = 0.02         # m/s
SWAY_SIGMA = 0.3            # s: the low-pass the sway is measured from
MIN_RUN_SECONDS = 1.0       # s: shortest airborne run whose tilt spectrum counts
MIN_FREQUENCY = 0.1         # Hz: slower changes of tilt are drift, not flutter
MIN_TILT_MOTION = 0.02      # std of the up axis' horizontal components below which nothing rocks
CLIMB_MARGIN = 0.03
KS_LIMIT = 0.25
SPEED_TOLERANCE = 0.25
MIN_ANGULAR_SPEED = 1.0     # rad/s
#: m/s²: the largest acceleration air gives a falling leaf or feather, 3 g — the goal at every frame
#: of every motion file but a landing's touchdown (:func:`largest_acceleration`)
ACCELERATION_LIMIT = 3.0 * 9.81
ACCELERATION_CHECK = "largest acceleration (m/s²)"
CONSTRAINT_ACCELERATION_CHECK = "largest acceleration at a constraint (m/s²)"
FLIGHT_ACCELERATION_CHECK = "acceleration p99, all airborne frames (m/s²)"
#: the checks :class:`StyleScore` folds into one number (the others: the flutter goals of leaves'
#: animations and :data:`ACCELERATION_CHECK`)
STYLE_CHECKS = ("climbing share", "KS D of speed", "KS D of curvature", "median speed / reference's")
LEAF_MODELS = ("leaf", "maple")
_NFFT = 2048


def airborne_mask(positions: np.ndarray, fps: float, ground: float) -> np.ndarray:
    """(frames, 3) centre of mass -> (frames,) bool: falling frames (see the module docstring)."""
    v = np.gradient(positions, axis=0) * fps if len(positions) > 1 else np.zeros_like(positions)
    return (positions[:, 1] - ground >= AIRBORNE_HEIGHT) & (np.linalg.norm(v, axis=1) >= MOVING_SPEED)


def frame_accelerations(positions: np.ndarray, fps: float) -> np.ndarray:
    """(frames, ..., 3) positions (m) -> (frames, ...) m/s²: |x(f+1) − 2 x(f) + x(f−1)| × fps² at the
    inner frames, NaN at the first and the last (no central second difference there)."""
    P = np.asarray(positions, float)
    out = np.full(P.shape[:-1], np.nan)
    if len(P) >= 3:
        out[1:-1] = np.linalg.norm(P[2:] - 2.0 * P[1:-1] + P[:-2], axis=-1) * float(fps) ** 2
    return out


def touchdown_frames(resting: np.ndarray) -> np.ndarray:
    """(frames, ...) bool ``resting`` (lying still where it landed, the motion files' mask: still
    since the frame before) -> (frames, ...) bool: the frames at which an object touches the ground.
    For every run of resting frames that starts at a frame r ≥ 1 the object arrives at frame r − 1
    and reaches the ground during the frame interval before it, r − 2 → r − 1 (falling at 1.2 m/s,
    a leaf covers 4 cm a frame: it comes down at some instant within that interval), so its stop
    from the approach speed to rest is split between the second differences at r − 2 and r − 1;
    frame r carries it when a later stage moved the arrival frame (the optimisation pins the
    resting frames only).  Touchdown frames: r − 2, r − 1 and r; nothing else (a release, a lift-off,
    a stop in the air count as any frame)."""
    r = np.asarray(resting, bool)
    out = np.zeros_like(r)
    if len(r) >= 2:
        starts = np.zeros_like(r)
        starts[1:] = r[1:] & ~r[:-1]
        out |= starts
        out[:-1] |= starts[1:]
        out[:-2] |= starts[2:]
    return out


def largest_acceleration(positions: np.ndarray, fps: float, names: list[str],
                         resting: np.ndarray | None = None, only: np.ndarray | None = None) -> dict:
    """The largest acceleration of any object at any frame but a touchdown (:func:`touchdown_frames`
    of ``resting``, (frames, n) bool, optional): positions (frames, n, 3) m.  Returns {value_m_s2,
    frame, object, limit_m_s2 (:data:`ACCELERATION_LIMIT`), passed, exempt_frames (how many
    object-frames were left out as touchdowns), per_object ({name: [value, frame]})}; value None,
    and passed True, when no frame has a second difference (fewer than 3 frames).  ``only``
    (frames, n) bool: judge these frames alone (e.g. :func:`constrained_frames`)."""
    a = frame_accelerations(positions, fps)
    exempt = touchdown_frames(resting) if resting is not None else np.zeros(a.shape, bool)
    a = np.where(exempt, np.nan, a)
    if only is not None:
        a = np.where(np.asarray(only, bool), a, np.nan)
    per = {}
    best = (None, None, None)
    for i, name in enumerate(names):
        col = a[:, i]
        if not np.any(np.isfinite(col)):
            per[name] = [None, None]
            continue
        f = int(np.nanargmax(col))
        per[name] = [float(col[f]), f]
        if best[0] is None or col[f] > best[0]:
            best = (float(col[f]), f, name)
    value, frame, obj = best
    return {"value_m_s2": value, "frame": frame, "object": obj, "limit_m_s2": ACCELERATION_LIMIT,
            "passed": bool(value is None or value <= ACCELERATION_LIMIT), "exempt_frames": int(np.sum(exempt)),
            "per_object": per}


def acceleration_percentile(positions: np.ndarray, fps: float, resting: np.ndarray | None, q: float,
                            airborne: list[np.ndarray] | None = None) -> float | None:
    """The q-th percentile (m/s²) of every object's frame accelerations (:func:`frame_accelerations`)
    over its airborne frames (``airborne``: one (frames,) mask per object; default every frame),
    touchdowns left out (:func:`touchdown_frames`); None without any."""
    a = frame_accelerations(positions, fps)
    keep = ~np.isnan(a)
    if resting is not None:
        keep &= ~touchdown_frames(resting)
    if airborne is not None:
        keep &= np.stack(airborne, axis=1)
    return float(np.percentile(a[keep], q)) if np.any(keep) else None


def constrained_frames(scene, names: list[str], reach: int = 1) -> np.ndarray:
    """(frames, n) bool: every frame the scene prescribes for each object (its start, position and
    velocity constraints, every frame of a partial trajectory) and the ``reach`` frames either side
    — where a constraint met by force would snap."""
    out = np.zeros((scene.frames, len(names)), bool)
    for i, name in enumerate(names):
        for c in scene.constraints_for(name):
            f0, f1 = c.frames
            out[max(0, f0 - reach):min(scene.frames, f1 + reach + 1), i] = True
    return out


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[(first, last + 1)] of the runs of True in a 1-D mask."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def up_axes(orientations: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3): the body's +Y axis in the world."""
    w, x, y, z = np.moveaxis(orientations, -1, 0)
    return np.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], axis=-1)


def angular_speeds(orientations: np.ndarray, fps: float) -> np.ndarray:
    """(frames, 4) -> (frames − 1,) rad/s: the rotation angle between consecutive orientations × fps."""
    dots = np.abs(np.einsum("fi,fi->f", orientations[1:], orientations[:-1]))
    return 2.0 * np.arccos(np.clip(dots, 0.0, 1.0)) * fps


def tilt_spectrum(orientations: np.ndarray, fps: float, runs: list[tuple[int, int]]):
    """Power spectrum of the horizontal components of the up axis over the given runs (each
    mean-removed, Hann-windowed, zero-padded to a common length; powers added, weighted by run
    length).  Returns (frequencies Hz, power normalised to sum 1, std of the components) or None
    when no run is long enough."""
    n = up_axes(orientations)
    keep = [(a, b) for a, b in runs if b - a >= MIN_RUN_SECONDS * fps]
    if not keep:
        return None
    nfft = max(_NFFT, 1 << int(np.ceil(np.log2(8 * max(b - a for a, b in keep)))))
    freqs = np.fft.rfftfreq(nfft, 1.0 / fps)
    power = np.zeros(len(freqs))
    comps = []
    for a, b in keep:
        h = n[a:b][:, [0, 2]]
        h = h - h.mean(axis=0)
        comps.append(h)
        win = np.hanning(b - a)[:, None]
        spec = np.fft.rfft(h * win, n=nfft, axis=0)
        power += np.sum(np.abs(spec) ** 2, axis=1)
    total = float(power.sum())
    motion = float(np.sqrt(np.mean(np.sum(np.concatenate(comps) ** 2, axis=1))))
    return freqs, (power / total if total > 0 else power), motion


SILHOUETTE_SMOOTHING = 0.05   # s: the drops' silhouette areas were smoothed over 5 frames at 98 fps


VIEWS = 8                     # horizontal view directions the silhouette is counted from


def turning_rate(orientations: np.ndarray, fps: float, runs: list[tuple[int, int]] | None = None) -> float | None:
    """Turns or swings per second, counted as the paper drops were (Howison et al. 2020: peaks per
    second of the silhouette area two side cameras saw, averaged over the cameras): the plate's
    silhouette seen from a horizontal direction ĉ has an area ∝ |n · ĉ| (n its up axis), smoothed
    over :data:`SILHOUETTE_SMOOTHING` as the drops' were; its peaks are counted for :data:`VIEWS`
    directions evenly spread round the vertical (the drops' two cameras stood at one arbitrary
    angle to each fall; a count from every side does not depend on that angle, nor miss a swing in
    a plane that one view sees edge-on), the median taken and halved (the silhouette peaks twice
    per turn or swing).  Over ``runs`` of at least :data:`MIN_RUN_SECONDS` (default: all frames);
    None when none is long enough."""
    from scipy.signal import find_peaks

    n = up_axes(np.asarray(orientations, float))
    runs = [(0, len(n))] if runs is None else runs
    k = max(1, int(round(SILHOUETTE_SMOOTHING * fps)))
    ang = np.pi * np.arange(VIEWS) / VIEWS           # directions and their opposites see the same
    views = np.stack([np.cos(ang), np.zeros(VIEWS), np.sin(ang)], axis=1)
    peaks, seconds = np.zeros(VIEWS), 0.0
    for a, b in runs:
        if b - a < MIN_RUN_SECONDS * fps:
            continue
        area = np.abs(n[a:b] @ views.T)               # (frames, views)
        if k > 1:
            pad = np.pad(area, ((k // 2, k - 1 - k // 2), (0, 0)), mode="edge")
            area = np.stack([np.convolve(pad[:, j], np.ones(k) / k, mode="valid") for j in range(VIEWS)], axis=1)
        peaks += [len(find_peaks(area[:, j])[0]) for j in range(VIEWS)]
        seconds += (b - a) / fps
    if seconds == 0.0:
        return None
    return 0.5 * float(np.median(peaks)) / seconds


def dominant_frequency(freqs: np.ndarray, power: np.ndarray) -> float | None:
    """The frequency of the largest spectral peak at or above MIN_FREQUENCY (None if flat zero)."""
    sel = freqs >= MIN_FREQUENCY
    if not np.any(power[sel] > 0):
        return None
    return float(freqs[sel][int(np.argmax(power[sel]))])


def sway_rms(positions: np.ndarray, fps: float, runs: list[tuple[int, int]]) -> float | None:
    """rms horizontal distance (m) of the path from its low-pass over runs of at least
    MIN_RUN_SECONDS (each run's linear trend removed first, then a Gaussian of SWAY_SIGMA)."""
    sq, count = 0.0, 0
    for a, b in runs:
        if b - a < MIN_RUN_SECONDS * fps:
            continue
        p = positions[a:b][:, [0, 2]]
        t = np.arange(b - a, dtype=float)
        A = np.stack([np.ones_like(t), t], axis=1)
        coef, *_ = np.linalg.lstsq(A, p, rcond=None)
        r = p - A @ coef
        d = r - gaussian_smooth(r, SWAY_SIGMA * fps, axis=0)
        sq += float(np.sum(d * d))
        count += b - a
    return float(np.sqrt(sq / count)) if count else None


@dataclass
class Samples:
    """Per-frame samples of one or many objects' airborne motion (pooled by :meth:`pooled`)."""

    speed: np.ndarray
    descent: np.ndarray
    climbing: np.ndarray            # bool, one per airborne frame
    curvature: np.ndarray
    acceleration: np.ndarray
    angular_speed: np.ndarray | None = None
    spectrum: tuple | None = None   # (freqs, power, motion) or None
    sway: float | None = None
    climbing_by_frame: np.ndarray | None = None   # (frames,) 1 climbing, 0 airborne not climbing, nan not airborne
    parts: list["Samples"] = field(default_factory=list)
    turning: tuple | None = None    # (silhouette peaks counted, seconds) for turning_rate, or None

    @classmethod
    def pooled(cls, items: list["Samples"]) -> "Samples":
        cat = (lambda k: np.concatenate([getattr(s, k) for s in items]) if items else np.zeros(0))
        ang = [s.angular_speed for s in items if s.angular_speed is not None]
        return cls(cat("speed"), cat("descent"), cat("climbing").astype(bool), cat("curvature"),
                   cat("acceleration"), np.concatenate(ang) if ang else None, None, None, None, list(items))


def object_samples(positions: np.ndarray, fps: float, ground: float, orientations: np.ndarray | None = None,
                   prescribed: np.ndarray | None = None) -> Samples:
    """Samples of one object's motion: positions (frames, 3) m, orientations (frames, 4) or None;
    ``prescribed`` (frames,) bool: frames the scene draws itself (a partial trajectory), left out."""
    from ..database.segment import curvature

    F = len(positions)
    air = airborne_mask(positions, fps, ground)
    if prescribed is not None:
        air &= ~np.asarray(prescribed, bool)
    v = np.gradient(positions, axis=0) * fps if F > 1 else np.zeros_like(positions)
    speed = np.linalg.norm(v, axis=1)
    inner = np.zeros(F, bool)
    if F >= 3:
        inner[1:-1] = air[1:-1] & air[:-2] & air[2:]
    kappa = curvature(positions)[inner] if F >= 3 else np.zeros(0)
    acc = np.zeros(0)
    if F >= 3:
        a = (positions[2:] - 2 * positions[1:-1] + positions[:-2]) * fps * fps
        acc = np.linalg.norm(a, axis=1)[inner[1:-1]]
    climbing = v[:, 1] > CLIMB_SPEED
    by_frame = np.where(air, climbing.astype(float), np.nan)
    s = Samples(speed[air], -v[air, 1], climbing[air], kappa, acc, climbing_by_frame=by_frame)
    runs = _runs(air)
    if orientations is not None and F > 1:
        both = air[1:] & air[:-1]
        s.angular_speed = angular_speeds(orientations, fps)[both]
        s.spectrum = tilt_spectrum(orientations, fps, runs)
        long_runs = [(a, b) for a, b in runs if b - a >= MIN_RUN_SECONDS * fps]
        rate = turning_rate(orientations, fps, long_runs)
        if rate is not None:
            secs = sum(b - a for a, b in long_runs) / fps
            s.turning = (rate * secs, secs)
    s.sway = sway_rms(positions, fps, runs)
    return s


def _pct(x: np.ndarray) -> dict | None:
    if len(x) == 0:
        return None
    p10, p50, p90 = np.percentile(x, [10, 50, 90])
    return {"p10": float(p10), "median": float(p50), "p90": float(p90)}


def pooled_spectrum(items: list[Samples]):
    """The items' spectra added on a common grid (weighted alike), or None."""
    specs = [s.spectrum for s in items if s.spectrum is not None]
    if not specs:
        return None
    freqs = specs[0][0]
    power = np.zeros_like(freqs)
    for f, p, _ in specs:
        power += np.interp(freqs, f, p)
    return freqs, power / max(float(power.sum()), 1e-300), float(np.median([m for _, _, m in specs]))


def figures(s: Samples, reference: Samples | None = None) -> dict:
    """The figures of the module docstring for the samples ``s`` (per object, or pooled with the
    objects as ``s.parts``), with KS D against ``reference`` when given."""
    out = {"airborne_frames": int(len(s.speed)),
           "climbing_share": float(np.mean(s.climbing)) if len(s.climbing) else None,
           "speed": _pct(s.speed), "descent": _pct(s.descent),
           "curvature_median": float(np.median(s.curvature)) if len(s.curvature) else None,
           "acceleration_p99": float(np.percentile(s.acceleration, 99)) if len(s.acceleration) else None}
    if reference is not None:
        out["ks"] = {"speed": ks_statistic(s.speed, reference.speed),
                     "curvature": ks_statistic(s.curvature, reference.curvature)}
    parts = s.parts or [s]
    if s.angular_speed is not None or any(p.angular_speed is not None for p in parts):
        ang = s.angular_speed if s.angular_speed is not None else np.zeros(0)
        spec = s.spectrum if not s.parts else pooled_spectrum(parts)
        freq = None
        if spec is not None and spec[2] >= MIN_TILT_MOTION:
            freq = dominant_frequency(spec[0], spec[1])
        sways = [p.sway for p in parts if p.sway is not None]
        turns = [p.turning for p in parts if p.turning is not None]
        rate = (sum(t[0] for t in turns) / sum(t[1] for t in turns)) if turns else None
        out["orientation"] = {"angular_speed_median": float(np.median(ang)) if len(ang) else None,
                              "tilt_frequency_hz": freq, "turning_rate_hz": rate,
                              "tilt_motion": None if spec is None else float(spec[2]),
                              "sway_rms_m": float(np.median(sways)) if sways else None}
    else:
        sways = [p.sway for p in parts if p.sway is not None]
        out["sway_rms_m"] = float(np.median(sways)) if sways else None
    return out


@dataclass
class Reference:
    """What a motion is compared with: its kind (``database`` or ``flight``), a description, the
    pooled samples and their figures."""

    kind: str
    description: str
    samples: Samples
    source: str = ""

    def to_dict(self) -> dict:
        return {"kind": self.kind, "description": self.description, "source": self.source,
                **figures(self.samples)}


def database_samples(db, max_segments: int = 2000, seed: int = 0) -> Samples:
    """Samples of the database's trajectories: up to ``max_segments`` segments, drawn without
    replacement from every length group in proportion to its size (seeded, so the reference is
    the same on every run), put back where they were traced; the ground is the database
    domain's floor."""
    rng = np.random.default_rng(seed)
    total = sum(g.n for g in db.groups)
    ground = float(np.asarray(db.meta["config"]["domain"][0], float)[1])
    items = []
    for g in db.groups:
        k = min(g.n, max(1, int(round(max_segments * g.n / max(total, 1)))))
        idx = np.sort(rng.choice(g.n, size=k, replace=False))
        for seg in g.world(idx):
            items.append(object_samples(seg, db.fps, ground))
    return Samples.pooled(items)


_PART_ARRAYS = ("speed", "descent", "climbing", "curvature", "acceleration")


def reference_cache_dir() -> Path:
    """Where database references are kept between runs (:func:`featherfall.cache.cache_dir`)."""
    from ..cache import cache_dir

    return cache_dir()


def _reference_key(path: str) -> str:
    """Changes with the database file (path, size, modification time) and with the code that
    measures it (this module and the curvature's), so a stale entry is never read."""
    import hashlib

    from ..database import segment

    st = os.stat(path)
    h = hashlib.sha256(f"{os.path.realpath(path)}|{st.st_size}|{st.st_mtime_ns}".encode())
    for mod in (__file__, segment.__file__):
        with open(mod, "rb") as fh:
            h.update(fh.read())
    return h.hexdigest()[:32]


def _save_samples(file: Path, s: Samples, style: str) -> None:
    """The parts of database samples (no orientations) as flat arrays with offsets, atomically."""
    parts = s.parts
    arrays = {k: np.concatenate([getattr(p, k) for p in parts]) if parts else np.zeros(0)
              for k in _PART_ARRAYS}
    arrays["climbing"] = arrays["climbing"].astype(np.uint8)
    for k in _PART_ARRAYS:
        arrays["n_" + k] = np.array([len(getattr(p, k)) for p in parts], np.int64)
    arrays["by_frame"] = np.concatenate([p.climbing_by_frame for p in parts]) if parts else np.zeros(0)
    arrays["n_by_frame"] = np.array([len(p.climbing_by_frame) for p in parts], np.int64)
    arrays["sway"] = np.array([np.nan if p.sway is None else p.sway for p in parts])
    arrays["style"] = np.array(style)
    file.parent.mkdir(parents=True, exist_ok=True)
    tmp = file.with_name(f".{file.name}.{os.getpid()}.tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, file)


def _load_samples(file: Path) -> tuple[Samples, str]:
    with np.load(file) as z:
        cols = {k: np.split(z[k], np.cumsum(z["n_" + k])[:-1]) for k in _PART_ARRAYS}
        by_frame = np.split(z["by_frame"], np.cumsum(z["n_by_frame"])[:-1])
        sway, style = z["sway"], str(z["style"])
    parts = []
    for i in range(len(sway)):
        p = Samples(cols["speed"][i], cols["descent"][i], cols["climbing"][i].astype(bool),
                    cols["curvature"][i], cols["acceleration"][i], climbing_by_frame=by_frame[i])
        p.sway = None if np.isnan(sway[i]) else float(sway[i])
        parts.append(p)
    return Samples.pooled(parts), style


@lru_cache(maxsize=4)
def database_reference(path: str) -> Reference:
    """The database at ``path`` as a reference: cached per process, and on disk between runs
    (:func:`reference_cache_dir`; an unwritable or damaged cache is passed over)."""
    import sys
    import zipfile

    s = style = None
    file = None
    try:
        file = reference_cache_dir() / f"reference-{_reference_key(path)}.npz"
        if file.exists():
            s, style = _load_samples(file)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        if file is not None and file.exists():  # a damaged entry: measured again below and replaced
            print(f"featherfall: {file}: damaged reference cache entry ({type(e).__name__}); measuring the "
                  f"database again and replacing it", file=sys.stderr)
        s = None
    if s is None:
        from ..database.store import MotionDatabase

        db = MotionDatabase.load(path)
        s, style = database_samples(db), db.style
        if file is not None:
            try:
                _save_samples(file, s, style)
            except OSError:
                pass
    return Reference("database", f"the {style} database's trajectories ({len(s.parts)} segments)", s,
                     str(path))


def checks(section: dict, reference: dict, *, orientation: bool = False, tilt_band=None) -> list[dict]:
    """The goals as (name, value, limit, passed, reference); ``orientation``: also the leaves'
    turning goals, the tilt frequency within ``tilt_band`` (Hz, low and high: the measured band of
    :func:`orientation_reference`; required with ``orientation``)."""
    out = []
    kind = reference.get("kind", "database")

    def add(name, value, limit, ok, ref=kind):
        out.append({"name": name, "value": value, "limit": limit, "passed": bool(ok) if value is not None else False,
                    "reference": ref})

    ref_climb = reference.get("climbing_share") or 0.0
    c = section.get("climbing_share")
    add("climbing share", c, ref_climb + CLIMB_MARGIN, c is not None and c <= ref_climb + CLIMB_MARGIN)
    for k in ("speed", "curvature"):
        d = (section.get("ks") or {}).get(k)
        add(f"KS D of {k}", d, KS_LIMIT, d is not None and d <= KS_LIMIT)
    ms = (section.get("speed") or {}).get("median")
    mr = (reference.get("speed") or {}).get("median")
    ratio = ms / mr if ms is not None and mr else None
    add("median speed / reference's", ratio, [1 - SPEED_TOLERANCE, 1 + SPEED_TOLERANCE],
        ratio is not None and abs(ratio - 1) <= SPEED_TOLERANCE)
    if orientation:
        if tilt_band is None:
            raise ValueError("the leaves' turning goals need the measured tilt band")
        o = section.get("orientation") or {}
        f = o.get("turning_rate_hz")
        lo, hi = float(tilt_band[0]), float(tilt_band[1])
        add("turning rate (Hz)", f, [lo, hi], f is not None and lo <= f <= hi, "measured")
        w = o.get("angular_speed_median")
        add("median angular speed (rad/s)", w, MIN_ANGULAR_SPEED, w is not None and w >= MIN_ANGULAR_SPEED, "goal")
    return out


@lru_cache(maxsize=64)
def _leaf_band(model: str, size: float, mass: float, seed: int) -> tuple:
    from ..models import model_mesh
    from .measured import broadside_drag, expected_tilt_frequency, plate_figures

    mesh = model_mesh(model, size, seed)
    f = plate_figures(mesh.vertices, mesh.faces)
    return expected_tilt_frequency(mass / f["area"], broadside_drag(f["aspect_ratio"]), f["width"]), f


def orientation_reference(scene, models: list[str] | None = None) -> dict | None:
    """The measured reference of the leaves' turning: for each kind of leaf in ``scene`` (model,
    size, mass; its mesh as the rotate stage builds it, seeded by the scene), the 10th–90th
    percentile band of the frequency paper plates of its loading σ and width D turn at
    (:func:`featherfall.motion.measured.expected_tilt_frequency`: f = (f D / U) U / D with U the
    plates' measured descent law for σ); ``tilt_frequency_hz`` is the band that holds every kind's.
    None without leaves."""
    from .measured import HOWISON_2020, TILT_STROUHAL

    kinds = sorted({(o.model, float(o.size), float(o.mass)) for o in scene.objects if o.model in LEAF_MODELS})
    if not kinds:
        return None
    entries = []
    for model, size, mass in kinds:
        band, f = _leaf_band(model, size, mass, int(scene.seed))
        entries.append({"model": model, "size_m": size, "mass_kg": mass, "areal_density": mass / f["area"],
                        "width_m": f["width"], "tilt_frequency_hz": [float(b) for b in band]})
    lo = min(e["tilt_frequency_hz"][0] for e in entries)
    hi = max(e["tilt_frequency_hz"][2] for e in entries)
    return {"kind": "measured", "tilt_frequency_hz": [lo, hi], "kinds": entries, "source": HOWISON_2020,
            "description": (f"paper plates of the leaves' loading and width falling in still air (f D / U "
                            f"{TILT_STROUHAL[0]:.3f}-{TILT_STROUHAL[2]:.3f}, 10th-90th percentile of 383 drops)")}


class StyleScore:
    """The plausibility goals of a motion folded into one number against a reference's samples:
    the largest of the KS D of speed and of curvature over :data:`KS_LIMIT`, the climbing share's
    excess over the reference's by :data:`CLIMB_MARGIN`, and the median speed's departure from the
    reference's by :data:`SPEED_TOLERANCE`.  At most 1 exactly where :func:`checks` passes every
    translation goal, and then the largest shortfall; a D that cannot be measured counts as 1 (a
    failed goal, as :func:`checks` has it); 0 without an airborne frame (nothing to judge: the
    planner and the optimiser only score paths that move).  The planner's
    style rounds score candidate paths with it, the optimiser's style guard its iterates."""

    def __init__(self, reference: Samples, speed_share: float = 1.0):
        """``speed_share``: the share of the speed goals' tolerances (KS D of speed, median speed)
        the score allows before 1 (the optimiser's guard keeps room for the flight's speeds)."""
        self.speed = np.sort(np.asarray(reference.speed, float))
        self.curvature = np.sort(np.asarray(reference.curvature, float))
        self.climbing = float(np.mean(reference.climbing)) if len(reference.climbing) else 0.0
        self.median = float(np.median(self.speed)) if len(self.speed) else 0.0
        self.speed_share = float(speed_share)

    def of_samples(self, s: Samples) -> float:
        from .measures import ks_sorted

        if len(s.speed) < 2:
            return 0.0
        k = self.speed_share
        ds = ks_sorted(np.sort(s.speed), self.speed)
        dc = ks_sorted(np.sort(s.curvature), self.curvature)
        # a D that cannot be measured (fewer than two values) counts as the worst, 1, as in checks()
        ds = 1.0 if ds is None else ds
        dc = 1.0 if dc is None else dc
        out = max(0.0, ds / (KS_LIMIT * k), dc / KS_LIMIT)
        out = max(out, (float(np.mean(s.climbing)) - self.climbing) / CLIMB_MARGIN)
        m = float(np.median(s.speed))
        if m > 0 and self.median > 0:
            out = max(out, abs(m / self.median - 1) / (SPEED_TOLERANCE * k))
        return float(out)

    def of_paths(self, positions: np.ndarray, fps: float, ground: float,
                 prescribed: np.ndarray | None = None) -> float:
        """Score of objects' paths (frames, n, 3) m pooled, ``prescribed`` (frames, n) bool left out
        (:func:`prescribed_frames`), as :func:`measure` samples them."""
        P = np.asarray(positions, float)
        items = [object_samples(P[:, i], fps, ground, None, None if prescribed is None else prescribed[:, i])
                 for i in range(P.shape[1])]
        return self.of_samples(Samples.pooled(items))


def _has_orientations(orientations: np.ndarray | None) -> bool:
    if orientations is None:
        return False
    return not np.allclose(orientations, np.array([1.0, 0.0, 0.0, 0.0]), atol=1e-12)


def prescribed_frames(scene, names: list[str]) -> np.ndarray:
    """(frames, n) bool: the frames of each object's partial trajectories — the animator's own
    drawing, met exactly by construction, which the plausibility figures leave out (the planner's
    timing check names a partial trajectory the style cannot follow)."""
    out = np.zeros((scene.frames, len(names)), bool)
    for i, name in enumerate(names):
        for c in scene.constraints_for(name):
            if c.kind == "path":
                out[c.frames[0]:c.frames[1] + 1, i] = True
    return out


def measure(positions: np.ndarray, fps: float, ground: float, names: list[str], reference: Reference, *,
            orientations: np.ndarray | None = None, models: list[str] | None = None,
            prescribed: np.ndarray | None = None, turning: dict | None = None,
            resting: np.ndarray | None = None, constrained: np.ndarray | None = None) -> tuple[dict, Samples]:
    """The ``plausibility`` section of one motion (positions (frames, n, 3), orientations
    (frames, n, 4) or None) against ``reference``: {reference, overall, objects, checks, passed,
    max_acceleration}.  Orientation figures appear when the orientations are not all identity; the
    flutter checks apply to leaves (``models`` names each object's model).  ``prescribed``
    (frames, n) bool: frames left out (:func:`prescribed_frames`); the section counts them.
    ``turning``: the measured reference of the leaves' turning (:func:`orientation_reference`),
    needed where leaves carry orientations; the section holds it as ``orientation_reference``.
    ``resting`` (frames, n) bool: the file's resting frames, whose touchdowns the largest
    acceleration leaves out (:func:`largest_acceleration`).  ``constrained`` (frames, n) bool: the
    frames the scene prescribes (:func:`constrained_frames`) — with orientations (a flown
    animation) the 3 g goal applies at and beside them, and elsewhere the accelerations are held
    to measured falls (:data:`~featherfall.motion.measured.FRAME_ACCELERATION`).  Returns (section,
    pooled samples)."""
    rot = _has_orientations(orientations)
    items = []
    objects = []
    for i, name in enumerate(names):
        s = object_samples(positions[:, i], fps, ground, orientations[:, i] if rot else None,
                           None if prescribed is None else prescribed[:, i])
        items.append(s)
        objects.append({"object": name, **(({"model": models[i]}) if models else {}),
                        **figures(s, reference.samples)})
    pooled = Samples.pooled(items)
    overall = figures(pooled, reference.samples)
    ref = reference.to_dict()
    leaves = bool(models) and rot and all(m in LEAF_MODELS for m in models)
    some_leaves = bool(models) and rot and any(m in LEAF_MODELS for m in models)
    if some_leaves and turning is None:
        raise ValueError("leaves with orientations are judged against a measured turning reference: pass turning")
    band = turning["tilt_frequency_hz"] if some_leaves else None
    cks = checks(overall, ref, orientation=leaves, tilt_band=band)
    if some_leaves and not leaves:
        leaf_idx = [i for i, m in enumerate(models) if m in LEAF_MODELS]
        sub = figures(Samples.pooled([items[i] for i in leaf_idx]), reference.samples)
        cks += [c for c in checks(sub, ref, orientation=True, tilt_band=band)
                if c["name"].startswith(("turning", "median angular"))]
    overall["prescribed_frames"] = int(np.sum(prescribed)) if prescribed is not None else 0
    peak = largest_acceleration(positions, fps, names, resting)
    for entry in objects:
        entry["max_acceleration_m_s2"], entry["max_acceleration_frame"] = peak["per_object"][entry["object"]]
    del peak["per_object"]
    overall["max_acceleration_m_s2"] = peak["value_m_s2"]
    if rot:
        # a flown animation: the plate's own flight accelerates it as real falls do (paper drops
        # exceed 3 g on 3 % of their frames): 3 g at the constrained frames, measured falls elsewhere
        from .measured import FRAME_ACCELERATION

        at = largest_acceleration(positions, fps, names, resting, only=constrained)
        del at["per_object"]
        peak["at_constraints"] = at
        cks.append({"name": CONSTRAINT_ACCELERATION_CHECK, "value": at["value_m_s2"], "limit": ACCELERATION_LIMIT,
                    "passed": at["passed"], "reference": "goal"})
        p99 = acceleration_percentile(positions, fps, resting, 99.0, airborne=[airborne_mask(positions[:, i], fps, ground)
                                                                             for i in range(len(names))])
        overall["acceleration_p99_all_frames"] = p99
        lim = FRAME_ACCELERATION["p99"]
        cks.append({"name": FLIGHT_ACCELERATION_CHECK, "value": p99, "limit": lim,
                    "passed": bool(p99 is None or p99 <= lim), "reference": "measured"})
    else:
        cks.append({"name": ACCELERATION_CHECK, "value": peak["value_m_s2"], "limit": ACCELERATION_LIMIT,
                    "passed": peak["passed"], "reference": "goal"})
    section = {"reference": ref, "overall": overall, "objects": objects, "checks": cks,
               "passed": all(c["passed"] for c in cks), "max_acceleration": peak}
    if some_leaves:
        section["orientation_reference"] = turning
    return section, pooled


def ground_of(scene) -> float:
    return float(np.asarray(scene.domain[0], float)[1])


def reference_database(scene, near: str | Path | None = None) -> Path:
    """The database a run's motion is compared with: the one the plan recorded in its folder's
    report (``near``: a file or folder of the run), else the shipped one of the scene's style."""
    from ..database.store import shipped_database
    from .report import read_report

    if near is not None:
        p = Path(near)
        rep = read_report(p if p.is_dir() else p.parent)
        db = rep.get("database")
        if db and Path(db).exists():
            return Path(db)
    return shipped_database(scene.style if scene.style in ("feather", "leaf") else "feather")


def measure_file(path: str | Path, scene, *, reference: Reference | None = None,
                 db_path: str | Path | None = None) -> tuple[dict, Samples]:
    """Measure one motion file of ``scene`` (checked with read_plan); the reference is the given
    one, else the database's (``db_path`` or :func:`reference_database`).  Returns (section,
    pooled samples); the section names the file and its stage."""
    from .file import read_plan, resting_of

    d = read_plan(path, scene)
    if reference is None:
        reference = database_reference(str(db_path or reference_database(scene, path)))
    names = [str(x) for x in d["names"]]
    models = [o.model for o in scene.objects]
    turning = orientation_reference(scene) if _has_orientations(d["orientations"]) else None
    section, pooled = measure(d["positions"], float(d["fps"]), ground_of(scene), names, reference,
                              orientations=d["orientations"], models=models,
                              prescribed=prescribed_frames(scene, names), turning=turning, resting=resting_of(d),
                              constrained=constrained_frames(scene, names))
    return {"file": Path(path).name, **section}, pooled


__all__ = ["ACCELERATION_CHECK", "ACCELERATION_LIMIT", "AIRBORNE_HEIGHT", "CLIMB_MARGIN", "CLIMB_SPEED",
           "CONSTRAINT_ACCELERATION_CHECK", "FLIGHT_ACCELERATION_CHECK", "KS_LIMIT", "MIN_ANGULAR_SPEED", "Reference",
           "STYLE_CHECKS", "Samples", "SPEED_TOLERANCE", "acceleration_percentile", "airborne_mask", "angular_speeds",
           "checks", "constrained_frames", "database_reference", "database_samples", "dominant_frequency", "figures",
           "frame_accelerations", "ground_of", "ks_statistic", "largest_acceleration", "measure", "measure_file",
           "object_samples", "orientation_reference", "prescribed_frames", "reference_database", "second_opinion",
           "sway_rms", "tilt_spectrum", "touchdown_frames", "turning_rate", "up_axes"]


PICTURE = "plausibility.png"


def reference_for(scene, file_name: str, db_path: str | Path) -> Reference:
    """The reference of a motion file's path figures: the database, for every stage (the
    animation's turning is judged against measured falls, :func:`orientation_reference`)."""
    return database_reference(str(db_path))


def second_opinion(path: str | Path, scene, db_path: str | Path) -> dict | None:
    """The animation measured against the flight reference (:mod:`.flightref`: the object model
    flown freely through the database's flows — made by the flight model under test, so a second
    opinion only, deciding no goal): {reference, label, ks, speed_median_ratio, orientation, checks}
    or None where no flight reference exists for the scene's models."""
    from .flightref import flight_reference

    problems: list[str] = []
    ref = flight_reference(scene, db_path, problems=problems)
    if ref is None:
        return {"label": "second opinion: none", "unavailable": problems or ["no flight reference of the scene's models"]} \
            if problems else None
    sec, _ = measure_file(path, scene, reference=ref)
    o = sec["overall"]
    rmed = ((ref.to_dict().get("speed") or {}).get("median"))
    return {"label": "second opinion: made by the flight model under test, decides no goal",
            "reference": {"kind": ref.kind, "description": ref.description, "source": ref.source},
            "ks": o.get("ks"), "speed_median_ratio": (o["speed"]["median"] / rmed) if o.get("speed") and rmed else None,
            "orientation": {"reference": (figures(ref.samples).get("orientation") or {}),
                            "animation": o.get("orientation")},
            "checks": [c for c in sec["checks"] if c["reference"] != "measured" and c["reference"] != "goal"],
            "problems": problems}


def record_plausibility(out_dir: str | Path, scene, file_name: str, *, db_path: str | Path | None = None,
                        extra: dict | None = None, picture: bool = True) -> dict:
    """Measure DIR/``file_name``, write its entry of report.json's ``plausibility`` section
    (with ``extra`` keys, e.g. the optimised field's figures, and ``contact``: how deep the meshes
    go into the ground, the obstacles and each other, :mod:`.contact`) and redraw DIR/plausibility.png from
    every motion file in DIR.  Returns the entry."""
    from .report import update_report

    out = Path(out_dir)
    db_path = Path(db_path) if db_path is not None else reference_database(scene, out)
    ref = reference_for(scene, file_name, db_path)
    entry, _ = measure_file(out / file_name, scene, reference=ref)
    entry["database"] = str(db_path)
    if file_name == "animation.npz":
        entry["second_opinion"] = second_opinion(out / file_name, scene, db_path)
    from .contact import measure_contact_file

    entry["contact"] = measure_contact_file(out / file_name, scene)
    if extra:
        entry.update(extra)
    update_report(out, {"plausibility": {file_name: entry}})
    if picture:
        write_picture(out, scene, db_path)
    return entry


def write_picture(out_dir: str | Path, scene, db_path: str | Path | None = None, path: str | Path | None = None
                  ) -> Path | None:
    """DIR/plausibility.png (or ``path``) from every motion file present in DIR."""
    from .file import STAGE_FILES, PlanFileError, read_plan
    from .plot import plot_plausibility

    out = Path(out_dir)
    db_path = Path(db_path) if db_path is not None else reference_database(scene, out)
    measured = {}
    for name in STAGE_FILES:
        p = out / name
        if not p.exists():
            continue
        try:
            read_plan(p, scene)
        except PlanFileError:
            continue
        _, pooled = measure_file(p, scene, reference=database_reference(str(db_path)))
        measured[name] = pooled
    if not measured:
        return None
    db_ref = database_reference(str(db_path))
    second = None
    if "animation.npz" in measured:
        from .flightref import flight_reference

        second = flight_reference(scene, db_path)
    fps = float(scene.fps)
    return plot_plausibility(Path(path) if path else out / PICTURE, measured, db_ref, fps,
                             title=f"{scene.name}: paths against the {db_ref.kind}, turning against measured falls",
                             animation_reference=second, turning=orientation_reference(scene))


class InspectError(ValueError):
    """A folder or file ``featherfall inspect`` cannot measure (one line naming it and why)."""


def inspect(target: str | Path, scene_path: str | Path | None = None, db_path: str | Path | None = None,
            picture: str | Path | None = None) -> dict:
    """Measure a run's folder (every motion file in it) or one motion file: {file name: section}.

    The scene is ``scene_path``, else the one the folder records (run.json, or a plan's
    report.json); the reference database is ``db_path``, else the one the plan recorded, else the
    shipped one of the scene's style.  The optimised field's figures are taken from the folder's
    report (``optimization.field``); every section carries ``contact`` (:mod:`.contact`: the meshes'
    depth in the ground, the obstacles and each other at every frame).  ``picture``: also draw the
    plausibility picture there.  Raises InspectError."""

    from ..scene import SceneError, load_scene
    from .file import STAGE_FILES, PlanFileError
    from .report import read_report

    target = Path(target)
    if not target.exists():
        raise InspectError(f"{target}: no such file or folder")
    folder = target if target.is_dir() else target.parent
    files = [folder / n for n in STAGE_FILES if (folder / n).exists()] if target.is_dir() else [target]
    if not files:
        raise InspectError(f"{target}: no motion file here ({', '.join(STAGE_FILES)})")
    if scene_path is None:
        from ..pipeline import recorded_scene

        scene_path = recorded_scene(folder)
        if not scene_path:
            raise InspectError(f"{folder / 'run.json'}: no scene recorded; give --scene SCENE.toml")
    try:
        scene = load_scene(scene_path)
    except SceneError as exc:
        raise InspectError(str(exc)) from None
    if db_path is not None and not Path(db_path).exists():
        raise InspectError(f"--db {db_path}: no such file")
    db = Path(db_path) if db_path is not None else reference_database(scene, folder)
    report = read_report(folder)
    out = {}
    for f in files:
        try:
            entry, _ = measure_file(f, scene, reference=reference_for(scene, f.name, db))
        except PlanFileError as exc:
            raise InspectError(str(exc)) from None
        entry["database"] = str(db)
        if f.name == "animation.npz":
            entry["second_opinion"] = second_opinion(f, scene, db)
        from .contact import measure_contact_file

        entry["contact"] = measure_contact_file(f, scene)
        if f.name == "plan.npz" and report.get("shared_air"):
            entry["shared_air"] = report["shared_air"]  # groups carried by one air: the move onto the landings
        if f.name == "optimized.npz" and (report.get("optimization") or {}).get("field"):
            entry["field"] = report["optimization"]["field"]
        out[f.name] = entry
    if picture is not None:
        if target.is_dir():
            write_picture(folder, scene, db, picture)
        else:
            from .plot import plot_plausibility

            _, pooled = measure_file(target, scene, reference=database_reference(str(db)))
            plot_plausibility(Path(picture), {target.name: pooled}, database_reference(str(db)), float(scene.fps),
                              title=f"{scene.name}: {target.name}")
    return out
