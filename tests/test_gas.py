"""Tests of the grid gas simulator against independent references.

Every check compares with a property that holds independently of this code:
exact discrete divergence, sparse direct solves, exactness of trilinear
interpolation on linear data, steady Euler solutions and vector identities.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from featherfall.gas import GasSimulator, GridSpec, sample_velocity
from featherfall.gas.advect import advect_component
from featherfall.gas.project import DCTPoisson, face_open_masks, pcg_solve


# ----------------------------------------------------------------- helpers
def smooth_field(points):
    """A smooth, non-divergence-free, rotational test velocity (m/s)."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    return np.stack([
        np.sin(1.3 * y + 0.2) * np.cos(0.7 * z) + 0.3 * np.sin(0.9 * x),
        np.sin(1.1 * z) * np.cos(0.9 * x + 1.0) - 0.2 * np.cos(1.7 * y),
        np.sin(0.8 * x) * np.cos(1.2 * y) + 0.25 * np.sin(1.4 * z + 0.5),
    ], axis=1)


def divergence_rel(sim):
    """max|div u| * dx / max|u| -- dimensionless post-projection divergence."""
    vmax = max(np.abs(q).max() for q in (sim.u, sim.v, sim.w))
    return np.abs(sim.divergence()).max() * sim.grid.dx / vmax


def reference_divergence(u, v, w, dx):
    """Divergence written out directly from the MAC definition."""
    return (np.diff(u, axis=0) + np.diff(v, axis=1) + np.diff(w, axis=2)) / dx


def box_mask(grid):
    c = grid.cell_centres()
    lo, hi = np.asarray(grid.lower), np.asarray(grid.upper)
    mid = 0.5 * (lo + hi)
    ext = hi - lo
    return ((np.abs(c[..., 0] - mid[0]) < 0.15 * ext[0])
            & (np.abs(c[..., 1] - mid[1] + 0.1 * ext[1]) < 0.12 * ext[1])
            & (np.abs(c[..., 2] - mid[2]) < 0.2 * ext[2]))


def cylinder_mask(grid):
    # a cylinder along y, spanning the whole height of the box
    c = grid.cell_centres()
    lo, hi = np.asarray(grid.lower), np.asarray(grid.upper)
    ext = hi - lo
    cx, cz = lo[0] + 0.35 * ext[0], lo[2] + 0.6 * ext[2]
    return (c[..., 0] - cx) ** 2 + (c[..., 2] - cz) ** 2 < (0.15 * ext[0]) ** 2


def neumann_laplacian_1d(n):
    """Graph Laplacian of a path of n cells (positive semidefinite)."""
    main = np.full(n, 2.0)
    main[0] = main[-1] = 1.0
    if n == 1:
        main[0] = 0.0
    off = -np.ones(n - 1)
    return sp.diags([off, main, off], [-1, 0, 1], format="csr")


def masked_laplacian(fluid):
    """Sparse graph Laplacian over fluid cells, built directly from cell adjacency."""
    idx = -np.ones(fluid.shape, dtype=np.int64)
    idx[fluid] = np.arange(int(fluid.sum()))
    rows, cols, vals = [], [], []
    for axis in range(3):
        a = [slice(None)] * 3
        b = [slice(None)] * 3
        a[axis] = slice(0, -1)
        b[axis] = slice(1, None)
        both = fluid[tuple(a)] & fluid[tuple(b)]
        ia = idx[tuple(a)][both]
        ib = idx[tuple(b)][both]
        rows += [ia, ib, ia, ib]
        cols += [ia, ib, ib, ia]
        vals += [np.ones(ia.size), np.ones(ia.size), -np.ones(ia.size), -np.ones(ia.size)]
    n = int(fluid.sum())
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(n, n)), idx


def solve_pinned(A, b):
    """Solve the singular, consistent system A x = b by pinning x[0] = 0; returns mean-free x."""
    x = np.zeros(A.shape[0])
    x[1:] = spla.spsolve(A[1:, 1:].tocsc(), b[1:])
    return x - x.mean()


# ------------------------------------------------------------ 7. bad input
def test_grid_rejects_non_cubic_cells():
    with pytest.raises(ValueError, match="cubic"):
        GridSpec(res=(16, 16, 16), lower=(0, 0, 0), upper=(1.0, 2.0, 1.0))


@pytest.mark.parametrize("res", [(0, 8, 8), (8, -1, 8), (8, 8, 0)])
def test_grid_rejects_non_positive_size(res):
    with pytest.raises(ValueError, match="grid size must be positive"):
        GridSpec(res=res, lower=(0, 0, 0), upper=(1, 1, 1))


def test_unknown_advection_scheme_is_named():
    g = GridSpec((8, 8, 8), (0, 0, 0), (1, 1, 1))
    with pytest.raises(ValueError, match="advection") as err:
        GasSimulator(g, advection="upwind")
    assert "upwind" in str(err.value) and "maccormack" in str(err.value)


def test_bad_solid_and_force_shapes():
    g = GridSpec((8, 8, 8), (0, 0, 0), (1, 1, 1))
    with pytest.raises(ValueError, match="solid"):
        GasSimulator(g, solid=np.zeros((8, 8, 7), bool))
    sim = GasSimulator(g)
    with pytest.raises(ValueError, match="force"):
        sim.step(np.zeros((8, 8, 8, 2)))


def test_grid_basics():
    g = GridSpec(res=(8, 4, 2), lower=(1.0, 0.0, -1.0), upper=(5.0, 2.0, 0.0))
    assert g.dx == pytest.approx(0.5)
    c = g.cell_centres()
    assert c.shape == (8, 4, 2, 3)
    np.testing.assert_allclose(c[0, 0, 0], [1.25, 0.25, -0.75])
    np.testing.assert_allclose(c[-1, -1, -1], [4.75, 1.75, -0.25])


# ------------------------------------------------------ 1. divergence-free
def test_projection_dct_is_divergence_free():
    g = GridSpec((24, 20, 16), (0, 0, 0), (3.0, 2.5, 2.0))
    sim = GasSimulator(g, dt=1 / 30, confinement=0.3)
    sim.set_velocity_from_function(smooth_field)
    assert divergence_rel(sim) > 1e-2          # genuinely divergent before
    sim.project()
    assert sim.last_projection["method"] == "dct"
    assert divergence_rel(sim) < 1e-8
    # the same figure from the divergence written out here
    d = reference_divergence(sim.u, sim.v, sim.w, g.dx)
    vmax = max(np.abs(q).max() for q in (sim.u, sim.v, sim.w))
    assert np.abs(d).max() * g.dx / vmax < 1e-8
    # and after full steps with a force
    f = np.zeros(g.res + (3,))
    f[..., 1] = 3.0 * np.sin(g.cell_centres()[..., 0])
    for _ in range(3):
        sim.step(f)
    assert divergence_rel(sim) < 1e-8


@pytest.mark.parametrize("maskfn", [box_mask, cylinder_mask], ids=["box", "cylinder"])
def test_projection_pcg_with_obstacles_is_divergence_free(maskfn):
    g = GridSpec((24, 24, 24), (0, 0, 0), (2.0, 2.0, 2.0))
    solid = maskfn(g)
    assert solid.any() and not solid.all()
    sim = GasSimulator(g, dt=1 / 30, solid=solid, pressure_tol=1e-8)
    sim.set_velocity_from_function(smooth_field)
    sim.project()
    assert sim.last_projection["method"] == "pcg"
    assert sim.last_projection["iterations"] > 0
    assert divergence_rel(sim) < 1e-5
    f = np.zeros(g.res + (3,))
    f[..., 0] = 2.0
    for _ in range(2):
        sim.step(f)
        assert divergence_rel(sim) < 1e-5
    # solid cells report zero divergence, fluid cells match the direct definition
    d = sim.divergence()
    assert np.all(d[solid] == 0.0)
    ref = reference_divergence(sim.u, sim.v, sim.w, g.dx)
    np.testing.assert_allclose(d[~solid], ref[~solid], atol=1e-12)


# ----------------------------------------------- 2. no flux into obstacles
def test_no_flux_through_solid_faces():
    g = GridSpec((20, 16, 16), (0, 0, 0), (2.5, 2.0, 2.0))
    solid = box_mask(g)
    sim = GasSimulator(g, dt=1 / 30, solid=solid, confinement=0.3)
    sim.set_velocity_from_function(smooth_field)
    f = np.zeros(g.res + (3,))
    f[..., 0] = 5.0          # pushes straight into the box
    f[..., 2] = -2.0
    for _ in range(2):
        sim.step(f)
    # faces touching a solid cell, listed here from the mask directly
    su = np.zeros(sim.u.shape, bool)
    su[1:] |= solid
    su[:-1] |= solid
    sv = np.zeros(sim.v.shape, bool)
    sv[:, 1:] |= solid
    sv[:, :-1] |= solid
    sw = np.zeros(sim.w.shape, bool)
    sw[:, :, 1:] |= solid
    sw[:, :, :-1] |= solid
    assert np.all(sim.u[su] == 0.0)
    assert np.all(sim.v[sv] == 0.0)
    assert np.all(sim.w[sw] == 0.0)
    # closed box walls too
    assert np.all(sim.u[[0, -1]] == 0.0)
    assert np.all(sim.v[:, [0, -1]] == 0.0)
    assert np.all(sim.w[:, :, [0, -1]] == 0.0)
    # and the flow is not trivially zero
    assert np.abs(sim.u[~su]).max() > 0.1


# ------------------------------------------------ 3. advection of uniform data
def test_advection_preserves_constant_field():
    # A uniform *velocity* cannot satisfy no-penetration at the walls, so the
    # honest check is on the advection operator alone: advecting a constant
    # quantity by any (here arbitrary, non-uniform) carrying field must return
    # the same constant on every face it computes, because trilinear weights
    # sum to one.  With q constant the interpolation is exact in floating point.
    rng = np.random.default_rng(1)
    n = (12, 10, 9)
    shapes = [(n[0] + 1, n[1], n[2]), (n[0], n[1] + 1, n[2]), (n[0], n[1], n[2] + 1)]
    u0, v0, w0 = (rng.normal(size=s) for s in shapes)
    dummy = np.zeros((1, 1, 1))
    for axis, s in enumerate(shapes):
        for scheme_c in (0.4, 1.7):      # sub-cell and multi-cell displacements
            q = np.full(s, 2.75)
            out = np.empty(s)
            advect_component(axis, q, u0, v0, w0, scheme_c, out, dummy, dummy, False)
            inner = [slice(None)] * 3
            inner[axis] = slice(1, -1)  # wall faces of the normal component are set to 0
            assert np.all(out[tuple(inner)] == 2.75)


def test_advection_shifts_linear_field_exactly():
    # By a uniform carrying velocity the RK2 backtrace is exact, and trilinear
    # interpolation reproduces a linear field, so the advected field must equal
    # the initial one evaluated at x - U dt wherever the departure point lies
    # inside the sampled region.
    n = (16, 14, 12)
    shapes = [(n[0] + 1, n[1], n[2]), (n[0], n[1] + 1, n[2]), (n[0], n[1], n[2] + 1)]
    U = np.array([0.7, -0.4, 0.25])       # index units per unit c
    u0, v0, w0 = (np.full(s, U[a]) for a, s in enumerate(shapes))
    c = 1.3
    grad = np.array([0.3, -1.1, 0.6])
    dummy = np.zeros((1, 1, 1))
    for axis, s in enumerate(shapes):
        off = np.full(3, 0.5)
        off[axis] = 0.0
        idx = np.stack(np.meshgrid(*[np.arange(m) for m in s], indexing="ij"), -1) + off
        q = 1.0 + idx @ grad
        out = np.empty(s)
        advect_component(axis, q, u0, v0, w0, c, out, dummy, dummy, False)
        dep = idx - c * U
        lo = off
        hi = np.array(s) - 1 + off
        ok = np.all((dep >= lo + 1e-9) & (dep <= hi - 1e-9), axis=-1)
        inner = np.ones(s, bool)
        sl = [slice(None)] * 3
        sl[axis] = [0, -1]
        inner[tuple(sl)] = False
        ok &= inner
        assert ok.sum() > 0.5 * ok.size
        np.testing.assert_allclose(out[ok], 1.0 + dep[ok] @ grad, rtol=0, atol=1e-12)


# ------------------------------------------------------------ 4. Taylor-Green
def taylor_green_energy_loss(scheme, steps=30):
    # u = sin(kx) cos(ky), v = -cos(kx) sin(ky), w = 0 with k = pi/L: the walls
    # are symmetry planes (zero normal velocity, free slip), so this is a steady
    # solution of the inviscid Euler equations in the closed box, and it is
    # exactly discretely divergence-free on the MAC grid.  All energy lost is
    # numerical dissipation.
    L = 2.0
    g = GridSpec((32, 32, 4), (0, 0, 0), (L, L, L / 8))
    k = np.pi / L
    sim = GasSimulator(g, dt=1 / 30, advection=scheme, confinement=0.0)
    sim.set_velocity_from_function(lambda p: np.stack([
        np.sin(k * p[:, 0]) * np.cos(k * p[:, 1]),
        -np.cos(k * p[:, 0]) * np.sin(k * p[:, 1]),
        np.zeros(len(p))], 1))
    assert divergence_rel(sim) < 1e-12
    e0 = sim.kinetic_energy()
    for _ in range(steps):
        sim.step()
    e1 = sim.kinetic_energy()
    return (e0 - e1) / e0 / sim.t


def test_taylor_green_energy_loss():
    sl = taylor_green_energy_loss("semi-lagrangian")
    mc = taylor_green_energy_loss("maccormack")
    # Observed when this test was written (32 cells across the vortex pair
    # box, dt = 1/30 s, peak CFL ~ 0.53, 1 s simulated): semi-Lagrangian loses
    # about 11.7 % of the kinetic energy per second, MacCormack about 3.9 %.
    # The bounds leave room for platform rounding, not for a change of scheme.
    assert 0.0 <= sl < 0.2
    assert 0.0 <= mc < 0.08
    assert mc < 0.5 * sl


# ---------------------------------------------------- 5. pressure solvers
def test_dct_solve_matches_sparse_direct_solve():
    rng = np.random.default_rng(3)
    shape = (6, 5, 4)
    b = rng.normal(size=shape)
    b -= b.mean()                     # a closed box only admits zero-mean sources
    L = [neumann_laplacian_1d(n) for n in shape]
    I = [sp.identity(n, format="csr") for n in shape]
    A = (sp.kron(sp.kron(L[0], I[1]), I[2]) + sp.kron(sp.kron(I[0], L[1]), I[2])
         + sp.kron(sp.kron(I[0], I[1]), L[2])).tocsr()
    ref = solve_pinned(A, b.ravel()).reshape(shape)
    x = DCTPoisson(shape).solve(b)
    np.testing.assert_allclose(x, ref, rtol=0, atol=1e-11 * np.abs(ref).max())


def test_pcg_matches_dct_without_obstacles():
    rng = np.random.default_rng(4)
    shape = (16, 12, 10)
    b = rng.normal(size=shape)
    b -= b.mean()
    fluid = np.ones(shape, bool)
    ou, ov, ow = face_open_masks(~fluid)
    dct = DCTPoisson(shape)
    x, iters, res = pcg_solve(b, ou, ov, ow, fluid, dct, tol=1e-12)
    ref = dct.solve(b)
    np.testing.assert_allclose(x - x.mean(), ref, atol=1e-9 * np.abs(ref).max())
    assert iters <= 3     # the preconditioner is the exact inverse here


def test_pcg_matches_sparse_solve_with_obstacle():
    rng = np.random.default_rng(5)
    g = GridSpec((10, 9, 8), (0, 0, 0), (1.0, 0.9, 0.8))
    solid = box_mask(g)
    fluid = ~solid
    A, idx = masked_laplacian(fluid)
    b = np.zeros(g.res)
    b[fluid] = rng.normal(size=int(fluid.sum()))
    b[fluid] -= b[fluid].mean()
    ref = solve_pinned(A, b[fluid])
    ou, ov, ow = face_open_masks(solid)
    x, iters, res = pcg_solve(b, ou, ov, ow, fluid, DCTPoisson(g.res), tol=1e-12)
    xf = x[fluid] - x[fluid].mean()
    np.testing.assert_allclose(xf, ref, atol=1e-8 * np.abs(ref).max())
    assert res <= 1e-12 and 1 < iters < 200


def test_pcg_path_of_simulator_matches_dct_path():
    g = GridSpec((16, 16, 12), (0, 0, 0), (2.0, 2.0, 1.5))
    a = GasSimulator(g, pressure_solver="dct")
    b = GasSimulator(g, pressure_solver="pcg", pressure_tol=1e-12)
    for s in (a, b):
        s.set_velocity_from_function(smooth_field)
        s.project()
    assert b.last_projection["method"] == "pcg"
    for qa, qb in zip((a.u, a.v, a.w), (b.u, b.v, b.w)):
        np.testing.assert_allclose(qb, qa, atol=1e-9)


# -------------------------------------------------- 6. trilinear sampling
def test_sample_velocity_exact_for_linear_field():
    g = GridSpec((10, 8, 6), (-1.0, 0.5, 2.0), (1.5, 2.5, 3.5))
    rng = np.random.default_rng(6)
    M = rng.normal(size=(3, 3))
    c0 = rng.normal(size=3)
    lin = lambda p: c0 + p @ M.T
    sim = GasSimulator(g)
    # fill all faces (walls included) so the field is linear everywhere
    for axis, q in enumerate((sim.u, sim.v, sim.w)):
        pts = g.face_centres(axis).reshape(-1, 3)
        q[...] = lin(pts)[:, axis].reshape(q.shape)
    lo = np.array(g.lower) + g.dx
    hi = np.array(g.upper) - g.dx
    pts = lo + (hi - lo) * rng.random((500, 3))
    got = sample_velocity(sim.u, sim.v, sim.w, g.dx, np.array(g.lower), pts)
    np.testing.assert_allclose(got, lin(pts), rtol=0, atol=1e-12)
    np.testing.assert_allclose(sim.velocity_at(pts), got, rtol=0, atol=0)
    # tuple corner works too, and points outside the box give zero
    outside = np.array([[g.lower[0] - 0.01, 1.0, 3.0], [0.0, g.upper[1] + 1e-6, 3.0]])
    assert np.all(sample_velocity(sim.u, sim.v, sim.w, g.dx, g.lower, outside) == 0.0)


def test_set_velocity_from_function_zeroes_walls():
    g = GridSpec((8, 8, 8), (0, 0, 0), (1, 1, 1))
    sim = GasSimulator(g)
    sim.set_velocity_from_function(lambda p: np.ones_like(p))
    assert np.all(sim.u[[0, -1]] == 0) and np.all(sim.u[1:-1] == 1.0)
    assert sim.kinetic_energy() == pytest.approx(
        0.5 * g.dx ** 3 * (sim.u ** 2).sum() * 3)


# ------------------------------------------------ 8. vorticity confinement
def test_confinement_vanishes_for_irrotational_field():
    g = GridSpec((16, 14, 12), (0, 0, 0), (2.0, 1.75, 1.5))
    sim = GasSimulator(g, confinement=0.5)
    # faces set to the discrete gradient of a potential on an extended cell
    # grid: the discrete curl (central differences of face averages) of such a
    # field is zero in every cell with two-sided differences.
    nx, ny, nz = g.res
    I, J, K = np.meshgrid(np.arange(-1, nx + 1), np.arange(-1, ny + 1),
                          np.arange(-1, nz + 1), indexing="ij")
    x, y, z = [(a + 0.5) * g.dx for a in (I, J, K)]
    phi = np.sin(1.3 * x) * np.cosh(0.7 * y) + x * z ** 2 - np.cos(y + z)
    sim.u[...] = (phi[1:, 1:-1, 1:-1] - phi[:-1, 1:-1, 1:-1])[:, :, :] / g.dx
    sim.v[...] = (phi[1:-1, 1:, 1:-1] - phi[1:-1, :-1, 1:-1]) / g.dx
    sim.w[...] = (phi[1:-1, 1:-1, 1:] - phi[1:-1, 1:-1, :-1]) / g.dx
    f = sim.confinement_force()
    vmax = max(np.abs(q).max() for q in (sim.u, sim.v, sim.w))
    assert np.abs(f[1:-1, 1:-1, 1:-1]).max() < 1e-10 * vmax


def vortex_blob(g, strength=2.0):
    mid = 0.5 * (np.array(g.lower) + np.array(g.upper))

    def fn(p):
        r = p - mid
        s = strength * np.exp(-(r ** 2).sum(1) / 0.15)
        return np.stack([-r[:, 1] * s, r[:, 0] * s, 0.2 * r[:, 2] * s], 1)
    return fn


def test_confinement_force_is_perpendicular_to_vorticity_and_adds_energy():
    g = GridSpec((24, 24, 24), (0, 0, 0), (2.0, 2.0, 2.0))
    sims = {}
    for eps in (0.0, 0.4):
        s = GasSimulator(g, dt=1 / 30, confinement=eps)
        s.set_velocity_from_function(vortex_blob(g))
        s.project()
        sims[eps] = s
    s = sims[0.4]
    f = s.confinement_force()
    # vorticity from an independent numpy evaluation of the cell-centred curl
    uc = np.stack([0.5 * (s.u[1:] + s.u[:-1]), 0.5 * (s.v[:, 1:] + s.v[:, :-1]),
                   0.5 * (s.w[:, :, 1:] + s.w[:, :, :-1])], -1)
    d = [np.gradient(uc[..., a], g.dx, axis=(0, 1, 2), edge_order=1) for a in range(3)]
    omega = np.stack([d[2][1] - d[1][2], d[0][2] - d[2][0], d[1][0] - d[0][1]], -1)
    fn = np.linalg.norm(f, axis=-1)
    on = np.linalg.norm(omega, axis=-1)
    assert fn.max() > 1e-3
    dot = np.abs((f * omega).sum(-1))
    assert np.all(dot <= 1e-10 * fn * on + 1e-300)
    # magnitude bound |f| <= eps * dx * |omega| (N is a unit vector)
    assert np.all(fn <= 0.4 * g.dx * on * (1 + 1e-12) + 1e-300)
    e_before = sims[0.0].kinetic_energy()
    for sim in sims.values():
        for _ in range(3):
            sim.step()
    assert sims[0.4].kinetic_energy() > sims[0.0].kinetic_energy()
    assert sims[0.0].kinetic_energy() <= e_before


def test_time_advances_and_projection_record():
    g = GridSpec((8, 8, 8), (0, 0, 0), (1, 1, 1))
    sim = GasSimulator(g, dt=0.05)
    sim.step()
    sim.step()
    assert sim.t == pytest.approx(0.1)
    assert set(sim.last_projection) == {"method", "iterations", "residual"}


# ------------------------------------------- 9. the backtrace's collocated velocity
def _mac_faces_of(fn, res):
    """MAC components of fn at face centres (index units), walls included."""
    out = []
    for axis in range(3):
        shape = [r for r in res]
        shape[axis] += 1
        off = np.full(3, 0.5)
        off[axis] = 0.0
        idx = np.stack(np.meshgrid(*[np.arange(m) for m in shape], indexing="ij"), -1) + off
        out.append(np.ascontiguousarray(fn(idx.reshape(-1, 3))[:, axis].reshape(shape)))
    return out


def test_collocated_velocity_is_exact_inside_and_reflects_the_normal_component_at_walls():
    from featherfall.gas.advect import collocate_velocity

    rng = np.random.default_rng(11)
    res = (7, 6, 5)
    M, c0 = rng.normal(size=(3, 3)), rng.normal(size=3)
    lin = lambda p: c0 + p @ M.T
    u, v, w = _mac_faces_of(lin, res)
    vel = np.empty((3,) + tuple(r + 2 for r in res))
    collocate_velocity(u, v, w, vel)
    centres = np.stack(np.meshgrid(*[np.arange(r) + 0.5 for r in res], indexing="ij"), -1)
    exact = lin(centres.reshape(-1, 3)).reshape(centres.shape)
    for a in range(3):
        np.testing.assert_allclose(vel[a, 1:-1, 1:-1, 1:-1], exact[..., a], rtol=0, atol=1e-12)
    # the normal component in a ghost cell continues the field linearly through the wall face
    # (so a linear field stays exact across the wall) ...
    ghost_lo = lin(centres[0].reshape(-1, 3) - [1.0, 0, 0]).reshape(centres[0].shape)
    np.testing.assert_allclose(vel[0, 0, 1:-1, 1:-1], ghost_lo[..., 0], rtol=0, atol=1e-12)
    # ... and the tangential ones copy the cell beside the wall
    np.testing.assert_array_equal(vel[1, 0, 1:-1, 1:-1], vel[1, 1, 1:-1, 1:-1])
    np.testing.assert_array_equal(vel[2, -1, 1:-1, 1:-1], vel[2, -2, 1:-1, 1:-1])
    # with the wall faces at rest, the normal velocity sampled on the wall is zero
    u[0] = 0.0
    collocate_velocity(u, v, w, vel)
    np.testing.assert_allclose(0.5 * (vel[0, 0] + vel[0, 1]), 0.0, atol=1e-15)


def _trilinear_clamped(q, f):
    """Slow reference: trilinear value of q at fractional index f (3,), clamped to the array."""
    f = np.clip(np.asarray(f, float), 0, np.array(q.shape) - 1)
    i0 = np.minimum(np.floor(f).astype(int), np.maximum(np.array(q.shape) - 2, 0))
    t = f - i0
    val = 0.0
    for corner in np.ndindex(2, 2, 2):
        idx = np.minimum(i0 + corner, np.array(q.shape) - 1)
        wgt = np.prod([t[a] if corner[a] else 1 - t[a] for a in range(3)])
        val += wgt * q[tuple(idx)]
    return val


def _reference_advection(u, v, w, c, scheme):
    """The documented scheme written out face by face with NumPy (slow, independent of the
    kernels): the face's velocity (own component, others averaged over its two cells), an RK2
    midpoint sampled from the cell-centred field with reflected/copied ghosts, the departure
    point clamped to the box, and a clamped trilinear sample; MacCormack on top."""
    nx, ny, nz = u.shape[0] - 1, v.shape[1] - 1, w.shape[2] - 1
    n = np.array([nx, ny, nz])
    comps = (u, v, w)
    cells = [0.5 * (u[1:] + u[:-1]), 0.5 * (v[:, 1:] + v[:, :-1]), 0.5 * (w[:, :, 1:] + w[:, :, :-1])]
    ghosted = []
    for a in range(3):
        # tangential neighbours copied (edge padding); across the component's own walls the
        # cell value reflected through the wall face: 2 u_wall - u_cell
        g = np.pad(cells[a], 1, mode="edge")
        for side, face in ((0, 0), (-1, -1)):
            wall = np.take(comps[a], face, axis=a)
            ghost = np.pad(2 * wall - np.take(cells[a], side, axis=a), 1, mode="edge")
            idx = [slice(None)] * 3
            idx[a] = side
            g[tuple(idx)] = ghost
        ghosted.append(g)

    def sample(p):
        p = np.clip(p, 0, n) + 0.5
        return np.array([_trilinear_clamped(ghosted[a], p) for a in range(3)])

    def departure(idx, axis, cc):
        # the departure point of face idx of the component normal to ``axis``, in that
        # component's own fractional indices
        off = np.full(3, 0.5)
        off[axis] = 0.0
        vel = np.empty(3)
        for b in range(3):
            if b == axis:
                vel[b] = comps[b][idx]
            else:
                hi = np.array(idx) + 1
                lo = hi.copy()
                lo[axis] -= 1
                vel[b] = 0.5 * (ghosted[b][tuple(lo)] + ghosted[b][tuple(hi)])
        p = np.array(idx) + off
        return np.clip(p - cc * sample(p - 0.5 * cc * vel), 0, n) - off

    def inner_faces(shape, axis):
        return [idx for idx in np.ndindex(*shape) if 0 < idx[axis] < shape[axis] - 1]

    def advect(q, axis, cc):
        out = np.zeros_like(q)
        for idx in inner_faces(q.shape, axis):
            out[idx] = _trilinear_clamped(q, departure(idx, axis, cc))
        return out

    def stencil_range(q, f):
        f = np.clip(f, 0, np.array(q.shape) - 1)
        i0 = np.minimum(np.floor(f).astype(int), np.array(q.shape) - 2)
        st = [q[tuple(np.minimum(i0 + k, np.array(q.shape) - 1))] for k in np.ndindex(2, 2, 2)]
        return min(st), max(st)

    outs = []
    for axis in range(3):
        hat = advect(comps[axis], axis, c)
        if scheme == "maccormack":
            back = advect(hat, axis, -c)
            out = np.zeros_like(hat)
            for idx in inner_faces(hat.shape, axis):
                cor = hat[idx] + 0.5 * (comps[axis][idx] - back[idx])
                # fall back where the correction leaves the forward sample's stencil range
                lo, hi = stencil_range(comps[axis], departure(idx, axis, c))
                out[idx] = hat[idx] if (cor < lo or cor > hi) else cor
            hat = out
        outs.append(hat)
    return outs


@pytest.mark.parametrize("scheme", ["semi-lagrangian", "maccormack"])
def test_advection_matches_a_slow_reference(scheme):
    from featherfall.gas.advect import AdvectionWorkspace, advect_velocity

    res = (7, 6, 5)
    g = GridSpec(res, (0, 0, 0), (0.7, 0.6, 0.5))
    sim = GasSimulator(g)
    sim.set_velocity_from_function(lambda p: 1.5 * smooth_field(p * 9.0))
    u, v, w = sim.u, sim.v, sim.w
    c = 1.4  # departures of more than a cell, some clamped at the walls
    outs = [np.zeros_like(q) for q in (u, v, w)]
    advect_velocity(u, v, w, c * g.dx, g.dx, outs, AdvectionWorkspace([q.shape for q in (u, v, w)], scheme))
    ref = _reference_advection(u, v, w, c, scheme)
    for got, want in zip(outs, ref):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_trilinear_sampling_of_a_one_cell_axis_and_of_nan():
    from featherfall.gas.interp import interp_component

    q = np.arange(12.0).reshape(1, 3, 4)
    assert interp_component(q, 0.7, 1.5, 2.25) == pytest.approx(q[0, 1, 2] + 0.5 * 4 + 0.25)
    # a NaN position gives NaN (its index is clamped into the array, not read from anywhere)
    assert np.isnan(interp_component(np.ones((3, 3, 3)), np.nan, 1.0, 1.0))


def test_fft_threads_follow_the_kernels_unless_set(monkeypatch):
    import numba

    from featherfall.gas import project

    monkeypatch.setattr(project, "FFT_WORKERS", None)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        assert project.fft_workers() == 1
    finally:
        numba.set_num_threads(before)
    assert project.fft_workers() == before
    monkeypatch.setattr(project, "FFT_WORKERS", 3)
    assert project.fft_workers() == 3
    # the solve is the same whatever the thread count
    b = np.random.default_rng(2).normal(size=(12, 10, 8))
    b -= b.mean()
    x1 = DCTPoisson(b.shape, workers=1).solve(b)
    x2 = DCTPoisson(b.shape, workers=2).solve(b.copy(), overwrite_b=True)
    np.testing.assert_allclose(x2, x1, rtol=0, atol=1e-13)
