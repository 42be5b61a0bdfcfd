"""Rigid-body rotation of an object from air loads (§6, and a quasi-steady model beyond it).

Two load models, chosen by ``mode``:

``"paper"`` (§6, Eq. 5)
    Drag only: F_d = ½ c_d ρ v² A along −v̂, v the centre-of-mass velocity relative to still air,
    applied per pixel of the rasterised shadow on the plane perpendicular to v̂
    (:func:`~.raster.drag_torque`).  Defaults c_d = 1.2 (flat plate broadside, Hoerner),
    ρ = 1.2 kg/m³ (air at 20 °C).  A flat plate of uniform density has its shadow's centroid at
    the projection of its centre of mass, so its torque is zero at any attitude: leaves turn only
    through their asymmetry out of the plane (curl, cupping, petiole) — that is the paper's model.

``"quasi-steady"`` (beyond the paper; thin-plate strip theory in the spirit of Andersen,
Pesavento & Wang, *J. Fluid Mech.* 541, 2005)
    Per triangle k (centroid r_k about the centre of mass, unit normal n_k, area A_k) the plate
    moves through still air with w_k = v + ω × r_k.  With α_k its angle of attack
    (sin α_k = |w_k·n_k| / |w_k|):

    * normal force  C_N(α) = C_N,max sin α:   dF_N = −½ ρ A_k C_N,max |w_k| (w_k·n_k) n_k
      (its components are drag ∝ sin²α and lift ∝ sin α cos α);
    * tangential friction:                    dF_T = −½ ρ A_k C_T |w_k| (w_k − (w_k·n_k) n_k);
    * torque Σ r_k × (dF_N + dF_T) — this also gives the aerodynamic damping of rotation, since
      w_k includes ω × r_k.

    Two whole-plate terms use the plate normal N (the least principal axis of the area
    distribution), the centre-of-mass velocity v, α = asin(|v·N|/|v|), the chord direction ĉ
    (the in-plane part of v: towards the leading edge) and the chord c (the mesh's extent along
    ĉ):

    * centre-of-pressure shift toward the leading edge, s(α) = (c/4)(1 − 2α/π) (quarter chord at
      α = 0, mid-chord broadside: the classical flat-plate trend), adding the pitching moment
      s ĉ × ΣdF_N that turns a plate broadside and drives flutter and tumbling;
    * rotational (Magnus-like) lift ½ ρ C_R c A (ω_∥ × v), ω_∥ the in-plane part of ω
      (Andersen et al.'s rotational circulation ½ C_R c² ω per span); it acts at the centre of
      mass and matters only where translation is integrated (:func:`simulate_free_plate`).

    Defaults C_N,max = 1.2 (= c_d broadside, consistent with paper mode), C_T = 0.1, C_R = π
    (Andersen et al.).  No added mass, no buoyancy, no unsteady wake.

Rotation integrates I_world = R I_body Rᵀ, dω/dt = I⁻¹(τ − ω × Iω) − c ω with semi-implicit Euler
(the damping factor e^{−c dt} applied exactly), orientation by the exponential map
q ← exp(ω dt) ⊗ q, ``substeps`` steps per frame, loads re-evaluated every substep with the
velocity interpolated linearly between frames.  Angular damping c defaults to 2 1/s in paper mode
(the paper's "damping based on the object's angular velocity": a decay time of 0.5 s, which keeps
a leaf's weather-vane swings from ringing for seconds) and 0 in quasi-steady mode (whose strip
forces already damp rotation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numba as nb
import numpy as np

from ..models import Mesh
from .quat import IDENTITY
from .raster import C_D, PIXELS, RHO_AIR, drag_torque

MODES = ("paper", "quasi-steady")
GRAVITY = 9.81


@dataclass(frozen=True)
class RotationParams:
    """Parameters of the load models and the integrator (see the module docstring)."""

    mode: str = "paper"
    c_d: float = C_D
    rho: float = RHO_AIR
    pixels: int = PIXELS
    substeps: int = 8
    damping: float | None = None          # 1/s; None: 2.0 paper, 0.0 quasi-steady
    c_n: float = 1.2
    c_t: float = 0.1
    c_r: float = math.pi
    cop_shift: bool = True

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.substeps < 1 or self.pixels < 1:
            raise ValueError("substeps and pixels must be >= 1")

    @property
    def angular_damping(self) -> float:
        if self.damping is not None:
            return float(self.damping)
        return 2.0 if self.mode == "paper" else 0.0


def _qmat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _qstep(q: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """exp(rotvec) ⊗ q, normalised."""
    th = math.sqrt(rotvec @ rotvec)
    k = math.sin(0.5 * th) / th if th > 1e-8 else 0.5 - th * th / 48.0
    aw, ax, ay, az = math.cos(0.5 * th), k * rotvec[0], k * rotvec[1], k * rotvec[2]
    bw, bx, by, bz = q
    out = np.array([aw * bw - ax * bx - ay * by - az * bz,
                    aw * bx + ax * bw + ay * bz - az * by,
                    aw * by - ax * bz + ay * bw + az * bx,
                    aw * bz + ax * by - ay * bx + az * bw])
    return out / math.sqrt(out @ out)


@nb.njit(cache=True)
def _plate_loads(centroids, normals, areas, R, v, omega, rho, c_n, c_t):
    """The per-triangle normal and tangential drag of the quasi-steady mode, summed in one pass:
    (force (3,), torque (3,) about the centre of mass, normal force (3,)).  Triangle i at
    r = R cᵢ with normal n = R nᵢ meets the air at w = v + ω × r and feels
    −½ ρ Aᵢ |w| (c_n (w·n) n + c_t (w − (w·n) n))."""
    force = np.zeros(3)
    torque = np.zeros(3)
    fnorm = np.zeros(3)
    for i in range(centroids.shape[0]):
        r0 = R[0, 0] * centroids[i, 0] + R[0, 1] * centroids[i, 1] + R[0, 2] * centroids[i, 2]
        r1 = R[1, 0] * centroids[i, 0] + R[1, 1] * centroids[i, 1] + R[1, 2] * centroids[i, 2]
        r2 = R[2, 0] * centroids[i, 0] + R[2, 1] * centroids[i, 1] + R[2, 2] * centroids[i, 2]
        n0 = R[0, 0] * normals[i, 0] + R[0, 1] * normals[i, 1] + R[0, 2] * normals[i, 2]
        n1 = R[1, 0] * normals[i, 0] + R[1, 1] * normals[i, 1] + R[1, 2] * normals[i, 2]
        n2 = R[2, 0] * normals[i, 0] + R[2, 1] * normals[i, 1] + R[2, 2] * normals[i, 2]
        w0 = v[0] + omega[1] * r2 - omega[2] * r1
        w1 = v[1] + omega[2] * r0 - omega[0] * r2
        w2 = v[2] + omega[0] * r1 - omega[1] * r0
        speed = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        wn = w0 * n0 + w1 * n1 + w2 * n2
        k = -0.5 * rho * areas[i] * speed
        a = k * c_n * wn
        b = k * c_t
        fn0, fn1, fn2 = a * n0, a * n1, a * n2
        f0 = fn0 + b * (w0 - wn * n0)
        f1 = fn1 + b * (w1 - wn * n1)
        f2 = fn2 + b * (w2 - wn * n2)
        force[0] += f0
        force[1] += f1
        force[2] += f2
        torque[0] += r1 * f2 - r2 * f1
        torque[1] += r2 * f0 - r0 * f2
        torque[2] += r0 * f1 - r1 * f0
        fnorm[0] += fn0
        fnorm[1] += fn1
        fnorm[2] += fn2
    return force, torque, fnorm


def plate_loads_reference(centroids, normals, areas, R, v, omega, rho, c_n, c_t):
    """The loads of :func:`_plate_loads` written with NumPy arrays: the slow reference the tests
    check the kernel against and the benchmark times it against."""
    r, n = centroids @ R.T, normals @ R.T
    w = v + np.cross(omega, r)
    wn = np.einsum("ij,ij->i", w, n)
    k = -0.5 * rho * areas * np.sqrt(np.einsum("ij,ij->i", w, w))
    fn = (k * c_n * wn)[:, None] * n
    f = fn + (k * c_t)[:, None] * (w - wn[:, None] * n)
    return f.sum(axis=0), np.cross(r, f).sum(axis=0), fn.sum(axis=0)


class AirLoads:
    """Air loads on one mesh (body frame: vertices about the centre of mass) under ``params``."""

    def __init__(self, mesh: Mesh, params: RotationParams):
        self.params = params
        self.vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
        tri = self.vertices[self.faces]
        self.centroids = np.ascontiguousarray(tri.mean(axis=1))
        self.areas = np.ascontiguousarray(mesh.triangle_areas(), dtype=np.float64)
        self.normals = np.ascontiguousarray(mesh.face_normals(), dtype=np.float64)
        self.area = float(self.areas.sum())
        c = self.areas @ self.centroids / self.area
        d = self.centroids - c
        cov = np.einsum("m,mi,mj->ij", self.areas, d, d)
        w, vecs = np.linalg.eigh(cov)
        n = vecs[:, 0]
        mean_n = self.areas @ self.normals
        self.plate_normal = n if n @ mean_n >= 0 else -n

    def load(self, R: np.ndarray, v: np.ndarray, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(force (3,) N, torque (3,) N m about the centre of mass) at orientation R (3, 3),
        centre-of-mass velocity v and angular velocity omega (world, still air)."""
        p = self.params
        if p.mode == "paper":
            tau, force, _ = drag_torque(self.vertices, self.faces, v, R=R, c_d=p.c_d, rho=p.rho, pixels=p.pixels)
            return force, tau
        force, torque, fn_sum = _plate_loads(self.centroids, self.normals, self.areas,
                                             np.ascontiguousarray(R, dtype=np.float64),
                                             np.asarray(v, dtype=np.float64), np.asarray(omega, dtype=np.float64),
                                             float(p.rho), float(p.c_n), float(p.c_t))
        vs = math.sqrt(v @ v)
        if vs > 1e-9:
            N = R @ self.plate_normal
            vn = float(v @ N)
            wt = v - vn * N
            wts = math.sqrt(wt @ wt)
            if wts > 1e-9 * vs:
                chat = wt / wts
                ext = self.vertices @ (R.T @ chat)
                chord = float(ext.max() - ext.min())
                if p.cop_shift:
                    alpha = math.asin(min(1.0, abs(vn) / vs))
                    s = 0.25 * chord * (1.0 - 2.0 * alpha / math.pi)
                    torque = torque + np.cross(s * chat, fn_sum)
                if p.c_r:
                    om_par = omega - (omega @ N) * N
                    force = force + 0.5 * p.rho * p.c_r * chord * self.area * np.cross(om_par, v)
        return force, torque


class Rotor:
    """Rigid rotation state (q w,x,y,z; ω world, rad/s) of a body with inertia ``inertia_body``
    (kg m², about the centre of mass) and angular damping ``damping`` (1/s)."""

    def __init__(self, inertia_body: np.ndarray, damping: float, q0=IDENTITY, omega0=(0.0, 0.0, 0.0)):
        self.Ib = np.asarray(inertia_body, dtype=np.float64)
        self.damping = float(damping)
        self.q = np.asarray(q0, dtype=np.float64) / np.linalg.norm(q0)
        self.omega = np.asarray(omega0, dtype=np.float64).reshape(3).copy()

    @property
    def R(self) -> np.ndarray:
        return _qmat(self.q)

    def step(self, torque: np.ndarray, dt: float, R: np.ndarray | None = None) -> None:
        R = self.R if R is None else R
        I = R @ self.Ib @ R.T
        w = self.omega
        alpha = np.linalg.solve(I, torque - np.cross(w, I @ w))
        self.omega = (w + dt * alpha) * math.exp(-self.damping * dt)
        self.q = _qstep(self.q, self.omega * dt)


def rotate_object(mesh: Mesh, mass: float, velocities, fps: float, params: RotationParams | None = None, *,
                  q0=IDENTITY, omega0=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Orientations along a given centre-of-mass path (translation is not changed).

    velocities (F, 3) m/s of the centre of mass relative to still air, one per frame at ``fps``.
    Returns (orientations (F, 4) w,x,y,z unit, angular velocities (F, 3) rad/s world), frame 0
    being ``q0``/``omega0`` (default: identity, at rest: the model lies flat).
    """
    params = params or RotationParams()
    vel = np.asarray(velocities, dtype=np.float64).reshape(-1, 3)
    F = len(vel)
    loads = AirLoads(mesh, params)
    rotor = Rotor(mesh.inertia(mass), params.angular_damping, q0, omega0)
    qs = np.empty((F, 4))
    ws = np.empty((F, 3))
    qs[0], ws[0] = rotor.q, rotor.omega
    n = params.substeps
    dt = 1.0 / (fps * n)
    for f in range(F - 1):
        va, vb = vel[f], vel[f + 1]
        for s in range(n):
            u = s / n
            R = rotor.R
            _, tau = loads.load(R, (1.0 - u) * va + u * vb, rotor.omega)
            rotor.step(tau, dt, R)
        qs[f + 1], ws[f + 1] = rotor.q, rotor.omega
    qs[qs[:, 0] < 0] *= -1.0
    return qs, ws


def signed_tilt(normals: np.ndarray, axis) -> np.ndarray:
    """Signed angle (rad) of the normals from +Y about the horizontal ``axis``: for a rotation by θ
    about ``axis`` of a flat plate (normal +Y), θ."""
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    y = np.array([0.0, 1.0, 0.0])
    return np.arctan2(np.cross(y, normals) @ a, normals @ y)


def simulate_free_plate(mesh: Mesh, mass: float, mode: str = "quasi-steady", seconds: float = 3.0,
                        dt: float = 1e-3, initial_tilt: float = 20.0, *, tilt_axis=(0.0, 0.0, 1.0),
                        initial_velocity=(0.0, 0.0, 0.0), gravity: float = GRAVITY,
                        params: RotationParams | None = None, **overrides) -> dict:
    """A free plate falling under gravity in still air with the same load model (validation only).

    Integrates translation (m dv/dt = m g + F, semi-implicit Euler) and rotation (as
    :func:`rotate_object`) with step ``dt`` for ``seconds``, starting at rest at the origin with
    the mesh turned by ``initial_tilt`` degrees about ``tilt_axis``.  ``overrides`` replace
    fields of ``params`` (e.g. ``c_n=2.0``).  Returns a dict of arrays: times (T,), positions
    (T, 3), velocities (T, 3), orientations (T, 4), omegas (T, 3), normals (T, 3) (the plate
    normal, world), tilt (T,) the signed tilt about ``tilt_axis`` (rad, unwrapped), tilt_from_vertical
    (T,) the unsigned angle between the normal's line and the vertical (rad, in [0, π/2]),
    rotation (T,) ∫ ω·axis dt (rad).
    """
    params = replace(params or RotationParams(mode=mode), mode=mode, **overrides)
    loads = AirLoads(mesh, params)
    axis = np.asarray(tilt_axis, dtype=np.float64) / np.linalg.norm(tilt_axis)
    th = math.radians(initial_tilt)
    q0 = np.concatenate([[math.cos(th / 2)], math.sin(th / 2) * axis])
    rotor = Rotor(mesh.inertia(mass), params.angular_damping, q0)
    steps = int(round(seconds / dt))
    T = steps + 1
    out = {k: np.empty((T, d)) for k, d in (("positions", 3), ("velocities", 3), ("orientations", 4),
                                             ("omegas", 3), ("normals", 3))}
    x = np.zeros(3)
    v = np.asarray(initial_velocity, dtype=np.float64).reshape(3).copy()
    g = np.array([0.0, -gravity, 0.0])

    def record(i, R):
        out["positions"][i], out["velocities"][i] = x, v
        out["orientations"][i], out["omegas"][i] = rotor.q, rotor.omega
        out["normals"][i] = R @ loads.plate_normal

    record(0, rotor.R)
    for i in range(steps):
        R = rotor.R
        force, tau = loads.load(R, v, rotor.omega)
        v = v + dt * (g + force / mass)
        x = x + dt * v
        rotor.step(tau, dt, R)
        record(i + 1, rotor.R)
    out["times"] = np.arange(T) * dt
    out["tilt"] = np.unwrap(signed_tilt(out["normals"], axis))
    out["tilt_from_vertical"] = np.arccos(np.clip(np.abs(out["normals"][:, 1]), 0.0, 1.0))
    rate = out["omegas"] @ axis
    out["rotation"] = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * dt)])
    return out


__all__ = ["GRAVITY", "MODES", "AirLoads", "RotationParams", "Rotor", "rotate_object", "signed_tilt",
           "simulate_free_plate"]
