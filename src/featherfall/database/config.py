"""Build configuration of the motion database and its presets (§3).

A simulation is defined by (config, index): the seeded generator
``numpy.random.default_rng([config.seed, index])`` draws its vortices, winds and
optional obstacles, so any simulation can be recomputed alone, on any machine.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ..fields import ForceField, SpacetimeVortex, Wind
from ..geometry import Box, Cylinder, Obstacle
from .trace import STYLES


class ConfigError(ValueError):
    """Bad build configuration; the message names the source, field and problem."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class VortexSpec(_Strict):
    """An explicit vortex added to every simulation (App. C parameters)."""

    p1: tuple[float, float, float]
    p2: tuple[float, float, float]
    strength: float
    t0: float = 0.0
    duration: float = Field(5.0, gt=0)
    core_radius: float = Field(0.15, ge=0)

    @model_validator(mode="after")
    def _poles_differ(self):
        if math.dist(self.p1, self.p2) < 1e-9:
            raise ValueError("p2: coincides with p1; a vortex needs two distinct poles")
        return self


class RandomForces(_Strict):
    """Ranges the seeded generator draws each simulation's force field from (§3.1)."""

    vortices: tuple[int, int] = (2, 5)  # inclusive count range
    vortex_half_length: tuple[float, float] = (0.3, 1.0)  # m
    vortex_peak_accel: tuple[float, float] = (0.8, 2.5)  # m/s^2 at one core radius from the axis
    vortex_core_radius: tuple[float, float] = (0.15, 0.4)  # m
    vortex_duration: tuple[float, float] = (3.0, 9.0)  # s, FWHM (the paper reports ~7 s on average)
    winds: tuple[int, int] = (1, 3)
    wind_strength: tuple[float, float] = (0.3, 1.2)  # m/s^2
    wind_radius: tuple[float, float] = (0.8, 2.0)  # m
    wind_decay: tuple[float, float] = (1.0, 4.0)  # s
    wind_vertical: float = Field(0.3, ge=0, le=1)  # max |y| component of the drawn direction
    obstacle_probability: float = Field(0.3, ge=0, le=1)
    max_obstacles: int = Field(2, ge=0)


class BuildConfig(_Strict):
    """Everything that defines a database build; stored verbatim in the file."""

    preset: str = "custom"
    style: str = "feather"
    res: int = Field(64, description="cells per axis")
    domain: tuple[tuple[float, float, float], tuple[float, float, float]] = ((0.0, 0.0, 0.0), (4.0, 4.0, 4.0))
    fps: float = Field(30.0, gt=0)
    frames: int = Field(300, ge=4)
    simulations: int = Field(12, ge=1)
    seed: int = 0
    seed_stride: int = Field(8, ge=1, description="trace from every n-th voxel per axis")
    advection: Literal["semi-lagrangian", "maccormack"] = "maccormack"
    confinement: float = Field(0.3, ge=0)
    air_damping: float = Field(0.15, ge=0, description="1/s, linear decay of the air velocity")
    tracer_substeps: int = Field(2, ge=1)
    warmup: float = Field(1.0, ge=0, description="s simulated before frame 0")
    release_interval: float = Field(3.0, ge=0, description="s between tracer waves; 0: one wave at frame 0")
    vortex_threshold: float = Field(0.3, ge=0, description="m/s^2, annotation rule")
    forces: RandomForces = RandomForces()
    extra_vortices: tuple[VortexSpec, ...] = ()
    min_segment: int = Field(20, ge=3, description="frames")
    max_segment: int = Field(60, ge=4, description="frames")
    n_groups: int = Field(5, ge=1)
    svd_energy: float = Field(0.999, gt=0, le=1)
    tree_initial_clusters: int = Field(16, ge=1)
    tree_branching: int = Field(2, ge=2)
    connection_window: int = Field(5, ge=2, description="frames of overlap between consecutive segments")
    connection_threshold_m: float = Field(0.05, gt=0, description="RMS cost above which pairs are not connectible")
    connection_vertical_only: bool | None = Field(None, description="None: on for styles with gravity")
    saturation_threshold_m: float = Field(0.08, gt=0, description="RMS distance that makes a segment new")
    saturation_fraction: float = Field(0.1, gt=0, lt=1)
    saturation_batch: int = Field(2, ge=1)
    max_simulations: int = Field(64, ge=1)

    @field_validator("res")
    @classmethod
    def _res_positive(cls, v):
        if v <= 0:
            raise ValueError(f"grid size must be positive, got {v}")
        if v < 8:
            raise ValueError(f"grid size {v} is too small; use at least 8 cells per axis")
        return v

    @field_validator("style")
    @classmethod
    def _style_known(cls, v):
        if v not in STYLES:
            raise ValueError(f"unknown style {v!r}; expected one of {', '.join(STYLES)}")
        return v

    @model_validator(mode="after")
    def _consistent(self):
        lo, hi = np.asarray(self.domain[0]), np.asarray(self.domain[1])
        ext = hi - lo
        if np.any(ext <= 0):
            raise ValueError("domain: max must exceed min on every axis")
        if not np.allclose(ext, ext[0]):
            raise ValueError("domain: must be a cube (the grid has cubic cells and equal resolution per axis)")
        if self.max_segment <= self.min_segment:
            raise ValueError("max_segment: must exceed min_segment")
        if self.connection_window >= self.min_segment:
            raise ValueError("connection_window: must be shorter than min_segment")
        return self

    @property
    def dt(self) -> float:
        return 1.0 / self.fps

    @property
    def dx(self) -> float:
        return (self.domain[1][0] - self.domain[0][0]) / self.res

    def digest(self) -> str:
        """Stable hash of the config, used to match partial results on resume."""
        return hashlib.sha256(json.dumps(self.model_dump(mode="json"), sort_keys=True).encode()).hexdigest()[:16]


PRESETS: dict[str, dict] = {
    # seconds on 2 cores: two short 16^3 simulations for tests and the first demo
    "tiny": dict(res=16, frames=60, simulations=2, seed_stride=2, min_segment=10, max_segment=30, n_groups=3,
                 tree_initial_clusters=4, saturation_batch=1, max_simulations=6),
    # the shipped database: 64^3 as in the paper
    "default": dict(res=64, frames=300, simulations=12, seed_stride=8),
    # more simulations, denser seeding, longer runs
    "large": dict(res=64, frames=450, simulations=40, seed_stride=4, max_simulations=160),
}


def _fmt_loc(loc) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _raise_config_error(source: str, err: ValidationError) -> None:
    e = err.errors()[0]
    loc = _fmt_loc(e.get("loc", ())).replace("extra_vortices", "vortex") or "config"
    msg = e.get("msg", "invalid").removeprefix("Value error, ")
    head, sep, rest = msg.partition(": ")
    if sep and head.isidentifier():  # a model validator naming its field: fold it into the location
        loc, msg = f"{loc}.{head}", rest
    raise ConfigError(f"{source}: {loc}: {msg}") from None


def make_config(preset: str = "default", *, style: str | None = None, config_file: str | Path | None = None,
                **overrides) -> BuildConfig:
    """Preset, then fields of an optional TOML file, then keyword overrides (None values ignored)."""
    if preset not in PRESETS:
        raise ConfigError(f"--preset {preset!r}: unknown preset; expected one of {', '.join(PRESETS)}")
    fields: dict = {"preset": preset, **PRESETS[preset]}
    source = f"preset {preset}"
    if config_file is not None:
        path = Path(config_file)
        source = str(path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: no such file") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: not valid TOML ({exc})") from None
        if "vortex" in data:
            data["extra_vortices"] = data.pop("vortex")
        fields.update(data)
    if style is not None:
        fields["style"] = style
    fields.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return BuildConfig(**fields)
    except ValidationError as err:
        if config_file is None:
            e = err.errors()[0]
            loc = _fmt_loc(e.get("loc", ()))
            msg = e.get("msg", "invalid").removeprefix("Value error, ")
            raise ConfigError(f"--{loc.replace('_', '-')}: {msg}") from None
        _raise_config_error(source, err)
        raise  # unreachable


def _uniform(rng: np.random.Generator, lo_hi) -> float:
    return float(rng.uniform(*lo_hi))


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def draw_simulation(config: BuildConfig, index: int) -> tuple[ForceField, list[Obstacle]]:
    """The seeded force field and obstacles of simulation ``index`` (§3.1)."""
    rng = np.random.default_rng([config.seed, index])
    f = config.forces
    lo, hi = np.asarray(config.domain[0], float), np.asarray(config.domain[1], float)
    ext = hi - lo
    duration_total = config.frames / config.fps
    vortices = []
    for _ in range(int(rng.integers(f.vortices[0], f.vortices[1] + 1))):
        centre = lo + ext * rng.uniform(0.2, 0.8, 3)
        axis = _unit(rng)
        half = _uniform(rng, f.vortex_half_length)
        rc = _uniform(rng, f.vortex_core_radius)
        peak = _uniform(rng, f.vortex_peak_accel) * rng.choice([-1.0, 1.0])
        # at distance rc from the middle of the axis, |f| = omega * (2 L / sqrt(L^2 + rc^2)) / (4 pi rc * 2)
        # (Eq. 13 with the core term); solve for omega so that |f| = peak there
        shape = (2 * half / math.sqrt(half * half + rc * rc)) / (4 * math.pi * rc * 2)
        vortices.append(SpacetimeVortex(tuple(centre - half * axis), tuple(centre + half * axis), peak / shape,
                                        t0=float(rng.uniform(0, duration_total)),
                                        duration=_uniform(rng, f.vortex_duration), core_radius=rc))
    for v in config.extra_vortices:
        vortices.append(SpacetimeVortex(v.p1, v.p2, v.strength, v.t0, v.duration, v.core_radius))
    winds = []
    for _ in range(int(rng.integers(f.winds[0], f.winds[1] + 1))):
        d = rng.normal(size=3)
        d[1] = 0.0
        d /= np.linalg.norm(d)
        d[1] = rng.uniform(-f.wind_vertical, f.wind_vertical)
        winds.append(Wind(tuple(d), _uniform(rng, f.wind_strength), tuple(lo + ext * rng.uniform(0.1, 0.9, 3)),
                          _uniform(rng, f.wind_radius), t0=float(rng.uniform(0, 0.7 * duration_total)),
                          decay=_uniform(rng, f.wind_decay)))
    obstacles: list[Obstacle] = []
    if f.max_obstacles and rng.uniform() < f.obstacle_probability:
        for _ in range(int(rng.integers(1, f.max_obstacles + 1))):
            c = lo + ext * rng.uniform(0.25, 0.75, 3)
            c[1] = lo[1]
            if rng.uniform() < 0.5:
                half = ext * rng.uniform(0.04, 0.1, 3)
                top = lo[1] + ext[1] * rng.uniform(0.2, 0.5)
                obstacles.append(Box((c[0] - half[0], lo[1], c[2] - half[2]), (c[0] + half[0], top, c[2] + half[2])))
            else:
                obstacles.append(Cylinder(tuple(c), (0.0, 1.0, 0.0), float(ext[0] * rng.uniform(0.04, 0.08)),
                                          float(ext[1] * rng.uniform(0.2, 0.5))))
    return ForceField(vortices, winds), obstacles
