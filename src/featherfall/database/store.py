"""The motion database file: a versioned NPZ of plain arrays (never pickles).

Layout (format version 1)::

    featherfall_motion_database   uint8  UTF-8 JSON: format_version, style, fps, config, counts,
                                         per-group summaries, simulations (force fields, obstacles),
                                         saturation curve, build_seconds, connection (room for §4)
    group{k}/mean                 (3L,)        float64  SVD mean of canonical segments
    group{k}/basis                (r, 3L)      float64  orthonormal SVD basis rows
    group{k}/coeffs               (n, r)       float32  per-segment coefficients
    group{k}/source               (n, 3)       int32    simulation, trajectory (within it), first frame
    group{k}/origin               (n, 3)       float32  world position of the segment's first point
    group{k}/yaw                  (n,)         float32  canonical heading (compress.canonicalize)
    group{k}/annotation           (n, L)       uint8    0 laminar, 1 vortex per point
    group{k}/tree/<name>          arrays of tsvq.SegmentTree.to_arrays()
    connect/...                   reserved for the connection-cost table (planning, Eq. 1)

A reader refuses anything else with a one-line ``DatabaseFormatError`` naming the file.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from .compress import uncanonicalize
from .tsvq import SegmentTree

FORMAT_VERSION = 1
META_KEY = "featherfall_motion_database"
STYLE_FILES = {"feather": "feather-default.npz", "leaf": "leaf-default.npz"}


class DatabaseFormatError(ValueError):
    """A file that is not a readable featherfall motion database of a known version."""


def shipped_database(style: str = "feather") -> Path:
    """Path of the default database shipped inside the package for ``style``."""
    if style not in STYLE_FILES:
        raise DatabaseFormatError(f"no shipped database for style {style!r}; shipped: {', '.join(STYLE_FILES)}")
    return Path(__file__).resolve().parent.parent / "data" / STYLE_FILES[style]


def yaw_matrix(yaw: np.ndarray) -> np.ndarray:
    """Rotations about +Y used by compress.canonicalize: (n,) radians -> (n, 3, 3)."""
    yaw = np.atleast_1d(np.asarray(yaw, float))
    c, s = np.cos(yaw), np.sin(yaw)
    r = np.zeros((len(yaw), 3, 3))
    r[:, 0, 0], r[:, 0, 2], r[:, 2, 0], r[:, 2, 2], r[:, 1, 1] = c, s, -s, c, 1.0
    return r


@dataclass
class SegmentGroup:
    """All segments of one length (§3.2): compressed shapes, sources and their tree."""

    length: int
    mean: np.ndarray
    basis: np.ndarray
    coeffs: np.ndarray
    source: np.ndarray
    origin: np.ndarray
    yaw: np.ndarray
    annotation: np.ndarray
    tree: SegmentTree

    @property
    def n(self) -> int:
        return len(self.coeffs)

    @property
    def rank(self) -> int:
        return self.basis.shape[0]

    def canonical(self, idx=None) -> np.ndarray:
        """Reconstructed canonical segments: (k, L, 3) metres (all if idx is None)."""
        c = self.coeffs if idx is None else self.coeffs[np.atleast_1d(idx)]
        return (c.astype(float) @ self.basis + self.mean).reshape(len(c), self.length, 3)

    def world(self, idx=None) -> np.ndarray:
        """Segments placed back where they were traced: (k, L, 3) metres."""
        idx = np.arange(self.n) if idx is None else np.atleast_1d(idx)
        can = self.canonical(idx)
        rots = yaw_matrix(self.yaw[idx])
        return np.stack([uncanonicalize(can[i], rots[i], self.origin[j]) for i, j in enumerate(idx)])


def save_database(path: Path, meta: dict, groups: list[SegmentGroup], extra: dict[str, np.ndarray] | None = None
                  ) -> int:
    """Write atomically (temp file in the same folder, then rename).  Returns the size in bytes."""
    path = Path(path)
    arrays: dict[str, np.ndarray] = {}
    for k, g in enumerate(groups):
        p = f"group{k}/"
        arrays.update({p + "mean": g.mean, p + "basis": g.basis, p + "coeffs": g.coeffs.astype(np.float32),
                       p + "source": g.source.astype(np.int32), p + "origin": g.origin.astype(np.float32),
                       p + "yaw": g.yaw.astype(np.float32), p + "annotation": g.annotation.astype(np.uint8)})
        for name, arr in g.tree.to_arrays().items():
            arrays[p + "tree/" + name] = np.asarray(arr)
    arrays.update(extra or {})
    meta = {**meta, "format_version": FORMAT_VERSION}
    arrays[META_KEY] = np.frombuffer(json.dumps(meta, sort_keys=True).encode(), np.uint8)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez_compressed(fh, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path.stat().st_size


class MotionDatabase:
    """A loaded motion database (read-only)."""

    def __init__(self, path: Path, meta: dict, arrays: dict[str, np.ndarray]):
        self.path = Path(path)
        self.meta = meta
        self._arrays = arrays

    @classmethod
    def load(cls, path: str | Path | None = None) -> "MotionDatabase":
        path = shipped_database() if path is None else Path(path)
        if not path.exists():
            raise DatabaseFormatError(f"{path}: no such file")
        if path.is_dir():
            raise DatabaseFormatError(f"{path}: is a folder, not a database file")
        try:
            with np.load(path, allow_pickle=False) as z:
                if META_KEY not in z.files:
                    raise DatabaseFormatError(f"{path}: not a featherfall motion database (no {META_KEY} entry)")
                arrays = {k: z[k] for k in z.files}
        except DatabaseFormatError:
            raise
        except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
            raise DatabaseFormatError(f"{path}: not a readable featherfall motion database "
                                      f"(truncated or foreign file: {exc})") from None
        try:
            meta = json.loads(bytes(arrays.pop(META_KEY)).decode())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DatabaseFormatError(f"{path}: corrupt header ({exc})") from None
        version = meta.get("format_version")
        if version != FORMAT_VERSION:
            raise DatabaseFormatError(f"{path}: format_version {version!r} is not supported "
                                      f"(this featherfall reads version {FORMAT_VERSION})")
        for k in range(len(meta.get("groups", []))):
            for name in ("mean", "basis", "coeffs", "source", "origin", "yaw", "annotation"):
                if f"group{k}/{name}" not in arrays:
                    raise DatabaseFormatError(f"{path}: group{k}/{name} is missing")
        return cls(path, meta, arrays)

    @property
    def style(self) -> str:
        return self.meta["style"]

    @property
    def fps(self) -> float:
        return float(self.meta["fps"])

    @cached_property
    def groups(self) -> list[SegmentGroup]:
        out = []
        for k, gm in enumerate(self.meta["groups"]):
            p = f"group{k}/"
            a = self._arrays
            tree = SegmentTree.from_arrays({n[len(p) + 5:]: v for n, v in a.items() if n.startswith(p + "tree/")})
            out.append(SegmentGroup(gm["length"], a[p + "mean"], a[p + "basis"], a[p + "coeffs"], a[p + "source"],
                                    a[p + "origin"], a[p + "yaw"], a[p + "annotation"], tree))
        return out

    def array(self, name: str) -> np.ndarray:
        return self._arrays[name]

    def info(self) -> dict:
        """The summary printed by ``featherfall db-info --json``."""
        m = self.meta
        return {
            "path": str(self.path),
            "format_version": m["format_version"],
            "style": m["style"],
            "preset": m["config"].get("preset"),
            "res": m["config"]["res"],
            "fps": m["fps"],
            "simulations": m["simulations"],
            "trajectories": m["trajectories"],
            "segments": m["segments"],
            "groups": m["groups"],
            "bytes": self.path.stat().st_size,
            "build_seconds": m["build_seconds"],
            "peak_memory_bytes": m.get("peak_memory_bytes"),
            "saturation": m.get("saturation"),
            "annotation_share_vortex": m.get("annotation_share_vortex"),
            "connection": m.get("connection"),
        }
