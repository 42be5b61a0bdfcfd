"""The optimisation's whole state at a stage boundary, and its file form.

The solver (:func:`featherfall.spacetime.solver.optimise`) takes a :class:`SolverState` at each
boundary between the stages of a pass (the pass's start, after the air stage, after the force
stage, after the object stage, after each window of frames).  A run given such a state goes on
from that boundary exactly as the run that took it: the motion, the force field with the motion it
was fitted at (the objective's external field and neighbour sets are functions of it), the warm
starts of the vortex fits, the object stage's trust region, the style guard's limit and counters,
E's terms as the run kept them, and the history the report shows.  Nothing is recomputed that the
run had not recomputed itself, so the resumed run's floats are the uninterrupted run's floats.

The file is a plain ``.npz`` (no pickles): arrays for the states and the field, and one JSON
string for the scalars and the history (Python's JSON writes floats so that they read back bit for
bit; infinities and NaNs as ``Infinity``/``NaN``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from ..fields import SpacetimeVortex
from .windfit import WindGrid

#: the stage boundaries of one pass, in order: ``phase`` p is the boundary before stage p (the
#: pass's start and its air stage, the force stage, the object stage, then the windows of frames:
#: ``WINDOWS + w`` once w windows are done)
PHASES = ("start", "after the air stage", "after the force stage", "after the object stage")
WINDOWS = len(PHASES) - 1

#: the file layout's version (a checkpoint of another layout is not resumed from)
VERSION = 2


def phase_name(phase: int) -> str:
    return PHASES[phase] if phase < len(PHASES) else f"after window {phase - WINDOWS}"


@dataclass
class SolverState:
    """Everything :func:`~featherfall.spacetime.solver.optimise` carries from one stage to the next.

    ``outer``, ``phase``: the boundary (the next stage to run is ``phase`` of pass ``outer``);
    ``rounds``: the object candidates left to the pass (phase 3's stage); ``X``, ``V``: the
    iterate; ``field_at``: the positions the current objective was built at (None before the
    first); ``vortices``, ``wind``: its field; ``totals``: E's terms as kept; ``base_fresh``:
    whether the object predictions at X, V were current (they are then evaluated again, a pure
    function of the above); ``predicted_v``: the kept predicted velocities where they were not;
    ``trust``: the object stage's trust region; ``fits``: the vortex fits' warm starts by stretch;
    ``guard``: the style guard's limit and counters; ``rejected``: the objective's rejected
    trials not yet counted; ``history``: cost, terms, constraint errors, pass starts, counters,
    notes and the air stage's log."""

    outer: int
    phase: int
    rounds: int
    X: np.ndarray
    V: np.ndarray
    field_at: np.ndarray | None
    vortices: list[SpacetimeVortex]
    wind: WindGrid | None
    totals: dict | None
    base_fresh: bool
    predicted_v: np.ndarray | None
    trust: float
    fits: dict = field(default_factory=dict)
    guard: dict | None = None
    rejected: int = 0
    history: dict = field(default_factory=dict)

    @property
    def where(self) -> str:
        return f"pass {self.outer + 1}, {phase_name(self.phase)}"

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The state as named arrays (``np.savez``'s keywords)."""
        out = {"X": self.X, "V": self.V, "vortices": _pack_vortices(self.vortices)}
        if self.field_at is not None:
            out["field_at"] = self.field_at
        if self.predicted_v is not None:
            out["predicted_v"] = self.predicted_v
        if self.wind is not None:
            w = self.wind
            out.update(wind_lower=np.asarray(w.lower), wind_upper=np.asarray(w.upper),
                       wind_t_nodes=np.asarray(w.t_nodes), wind_values=np.asarray(w.values))
        keys = sorted(self.fits)
        out["fit_keys"] = np.array(keys, np.int64).reshape(-1, 3)
        out["fit_vortices"] = _pack_vortices([self.fits[k] for k in keys])
        meta = {"version": VERSION, "outer": self.outer, "phase": self.phase, "rounds": self.rounds,
                "totals": self.totals, "base_fresh": self.base_fresh, "trust": self.trust,
                "guard": self.guard, "rejected": self.rejected, "history": self.history}
        out["state"] = np.array(json.dumps(meta, default=_plain))
        return out

    @classmethod
    def from_arrays(cls, z) -> "SolverState":
        """The state from :meth:`to_arrays`' arrays (an open ``np.load`` or a dict); ValueError
        if they are of another layout."""
        if "state" not in z:
            raise ValueError("a checkpoint of an older layout (positions only)")
        meta = json.loads(str(z["state"]))
        if meta.get("version") != VERSION:
            raise ValueError(f"a checkpoint of layout {meta.get('version')}, not {VERSION}")
        wind = None
        if "wind_values" in z:
            wind = WindGrid(np.asarray(z["wind_lower"]), np.asarray(z["wind_upper"]), np.asarray(z["wind_t_nodes"]),
                            np.asarray(z["wind_values"]))
        keys = [tuple(int(i) for i in k) for k in np.asarray(z["fit_keys"])]
        fits = dict(zip(keys, _unpack_vortices(z["fit_vortices"])))
        return cls(outer=int(meta["outer"]), phase=int(meta["phase"]), rounds=int(meta["rounds"]),
                   X=np.array(z["X"]), V=np.array(z["V"]),
                   field_at=np.array(z["field_at"]) if "field_at" in z else None,
                   vortices=_unpack_vortices(z["vortices"]), wind=wind, totals=meta["totals"],
                   base_fresh=bool(meta["base_fresh"]),
                   predicted_v=np.array(z["predicted_v"]) if "predicted_v" in z else None,
                   trust=float(meta["trust"]), fits=fits, guard=meta["guard"], rejected=int(meta["rejected"]),
                   history=meta["history"])


def _pack_vortices(vortices: list[SpacetimeVortex]) -> np.ndarray:
    return np.array([v.params() for v in vortices], np.float64).reshape(-1, 10)


def _unpack_vortices(a) -> list[SpacetimeVortex]:
    out = []
    for p in np.asarray(a, np.float64).reshape(-1, 10):
        out.append(SpacetimeVortex(tuple(float(x) for x in p[0:3]), tuple(float(x) for x in p[3:6]), float(p[6]),
                                   float(p[7]), float(p[8]), float(p[9])))
    return out


def _plain(o):
    """JSON for the NumPy scalars and arrays of the history (the air stage's log)."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON: {type(o).__name__}")


__all__ = ["PHASES", "SolverState", "phase_name"]
