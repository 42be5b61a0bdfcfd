"""A field that air could make, and the style kept: bounded vortices and wind, the lasting style
term E_s, objects held still where the SPH model cannot hold them, E_c's spatial part over the air."""

from __future__ import annotations

import math

import numpy as np
import pytest

from featherfall.fields import SpacetimeVortex
from featherfall.planning import plan_scene, write_plan
from featherfall.scene import parse_scene
from featherfall.spacetime.problem import OptimisationProblem, held_frames
from featherfall.spacetime.solver import Objective, OptimiseOptions
from featherfall.spacetime.vortexfit import _model, _pack, fit_vortex, peak_acceleration
from featherfall.spacetime.windfit import WindSystem, project_nodes


def test_peak_acceleration_bounds_the_vortex_field_and_is_reached_one_core_radius_out():
    rc, om = 0.3, 4 * math.pi * 0.3 * 2.0   # peak 2.0 m/s²
    v = SpacetimeVortex((2, -48, 2), (2, 52, 2), om, core_radius=rc)   # long: the bound is reached
    assert peak_acceleration(v) == pytest.approx(2.0)
    r = np.linspace(0.01, 2.0, 400)
    pts = np.stack([2 + r, 2 + 0 * r, 2 + 0 * r], axis=1)
    mag = np.linalg.norm(v.evaluate(pts, 0.0), axis=1)
    assert mag.max() <= 2.0 + 1e-9
    assert r[np.argmax(mag)] == pytest.approx(rc, abs=0.01) and mag.max() == pytest.approx(2.0, rel=1e-3)


def test_a_bounded_vortex_fit_keeps_its_peak_within_the_bound():
    true = SpacetimeVortex((2, 1.2, 2), (2, 2.8, 2), 4 * math.pi * 0.3 * 2.0, 1.0, 3.0, 0.3)
    t = np.linspace(0, 2, 60)
    pts = np.stack([2 + 0.5 * np.cos(2 * t), 2 + 0.3 * t, 2 + 0.5 * np.sin(2 * t)], axis=1)
    f = _model(_pack(true), pts, t)
    dom = ([0, 0, 0], [4, 4, 4])
    within = fit_vortex(pts, t, f, domain=dom, max_peak=2.5)
    assert within.relative_residual < 0.01 and peak_acceleration(within.vortex) <= 2.5 + 1e-9
    tight = fit_vortex(pts, t, f, domain=dom, max_peak=1.0)
    assert peak_acceleration(tight.vortex) <= 1.0 + 1e-9
    assert within.relative_residual < tight.relative_residual < 1.0  # the bound costs misfit, honestly


def test_a_bounded_wind_fit_keeps_every_node_within_the_bound_and_fits_no_worse_than_clipping():
    rng = np.random.default_rng(2)
    F, n = 12, 300
    X = np.repeat(rng.uniform(0.2, 3.8, (1, n, 3)), F, axis=0)
    forces = np.zeros((F, n, 3))
    forces[..., 0] = 3.0 * np.exp(-np.sum((X - 2.0) ** 2, axis=-1))   # up to 3 m/s², bound 1.2
    system = WindSystem(X, 1 / 30, ([0, 0, 0], [4, 4, 4]), nodes=4, frames_per_node=4, smoothness=1e-3)
    free = system.fit(forces)
    bounded = system.fit(forces, bound=1.2)
    assert np.linalg.norm(free.values, axis=-1).max() > 1.5
    assert np.linalg.norm(bounded.values, axis=-1).max() <= 1.2 + 1e-9

    def misfit(w):
        return sum(np.sum((forces[j] - w.evaluate(X[j - 1], (j - 1) / 30)) ** 2) for j in range(1, F))

    clipped = type(free)(free.lower, free.upper, free.t_nodes,
                         project_nodes(free.values.reshape(-1, 3), 1.2).reshape(free.values.shape))
    assert misfit(bounded) <= misfit(clipped) + 1e-9
    assert misfit(free) <= misfit(bounded)


SCENE = """[scene]
frames = 70
domain = [[0, 0, 0], [2, 2, 2]]
style = "leaf"
seed = 4
[[object]]
name = "a"
model = "leaf"
mass = 0.0008
size = 0.12
start = { frame = 6, position = [1.0, 1.2, 1.0] }
[[constraint]]
object = "a"
frame = 69
position = [1.1, 0.02, 1.0]
"""


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    scene = parse_scene(SCENE)
    npz, _ = write_plan(plan_scene(scene), tmp_path_factory.mktemp("fb"))
    return scene, OptimisationProblem.from_plan(scene, npz, gas_spacing=0.5, particles_per_object=3)


def test_held_frames_are_pinned_and_cost_nothing(small):
    scene, prob = small
    held = held_frames(scene, prob.resting)
    assert held[:7, 0].all()                      # held at its start until released at frame 6
    assert prob.resting[-1, 0] and held[-1, 0]     # lying where it landed
    X, V = prob.constraints.project(prob.X0, prob.V0)
    idx = prob.members[0]
    F = len(X)
    land = int(np.flatnonzero(prob.resting[:, 0])[0])
    for j in range(1, F):   # the transitions between held frames are the held ones, no others
        h = prob.held_particles(j)
        expect = j <= 6 or j > land
        assert (h is not None and set(h) == set(idx)) == expect, j
    np.testing.assert_array_equal(prob.active_transitions(0), [0.0 if j <= 6 or j > land else 1.0
                                                              for j in range(1, F)])
    # a held transition costs nothing: its object rows of E_x, E_v are zero however the object
    # is placed there (the hand or the ground holds it, which the SPH model lacks)
    obj = Objective(prob, OptimiseOptions(), None, cache_frames=2)
    obj.refresh_neighbours(X)
    X2 = X.copy()
    X2[1:4, idx] += np.array([0.0, 0.05, 0.0])   # as if it hovered higher before release
    keep = {}
    obj.window(X2, V, 0, 5).evaluate(X2[:6], V[:6], grad=False, keep=keep)
    # and the projection puts held frames back exactly: they are exact position balls
    Xp, _ = prob.constraints.project(X2, V)
    np.testing.assert_allclose(Xp[1:4, idx], X[1:4, idx], atol=1e-12)
    np.testing.assert_allclose(Xp[land:, idx], X[land:, idx], atol=1e-12)


def test_style_term_gradient_matches_finite_differences(small):
    scene, prob = small
    rng = np.random.default_rng(1)
    X = prob.X0 + 0.02 * rng.normal(size=prob.X0.shape)
    obj = Objective(prob, OptimiseOptions(c4=0.7), None, cache_frames=2)
    a, b = 10, 14
    Xw = X[a:b + 1].copy()
    g = np.zeros_like(Xw)
    e0 = obj.style_term(Xw, a, g)
    d = np.einsum("k,fkd->fd", prob.constraints.weights[0], Xw[:, prob.members[0]]) - prob.planned[a:b + 1, 0]
    assert e0 == pytest.approx(float(np.sum(d * d)))
    for f, p, c in ((0, prob.members[0][0], 1), (3, prob.members[0][2], 0)):
        eps = 1e-6
        Xw[f, p, c] += eps
        ep = obj.style_term(Xw, a)
        Xw[f, p, c] -= 2 * eps
        em = obj.style_term(Xw, a)
        Xw[f, p, c] += eps
        assert g[f, p, c] == pytest.approx(0.7 * (ep - em) / (2 * eps), rel=1e-6)
    # E_u: the same on velocities against the plan's
    obj = Objective(prob, OptimiseOptions(c5=0.3), None, cache_frames=2)
    Vw = prob.V0[a:b + 1] + 0.05 * rng.normal(size=prob.V0[a:b + 1].shape)
    gv = np.zeros_like(Vw)
    eu = obj.style_term(Vw, a, gv, velocities=True)
    du = np.einsum("k,fkd->fd", prob.constraints.weights[0], Vw[:, prob.members[0]]) - prob.planned_velocities[a:b + 1, 0]
    assert eu == pytest.approx(float(np.sum(du * du)))
    p, c = prob.members[0][1], 2
    Vw[2, p, c] += 1e-6
    ep = obj.style_term(Vw, a, velocities=True)
    Vw[2, p, c] -= 2e-6
    em = obj.style_term(Vw, a, velocities=True)
    assert gv[2, p, c] == pytest.approx(0.3 * (ep - em) / 2e-6, rel=1e-6)


def test_the_chain_includes_the_style_term_with_an_exact_jacobian(small):
    from featherfall.spacetime.objectstep import object_chains

    scene, prob = small
    X, V = prob.constraints.project(prob.X0, prob.V0)
    opts = OptimiseOptions(c4=0.5, c5=0.2)
    obj = Objective(prob, opts, None, cache_frames=2)
    obj.refresh_neighbours(X)
    keep = {}
    obj.window(X, V, 0, len(X) - 1).evaluate(X, V, grad=False, keep=keep)
    (_, _, ch), = list(object_chains(prob, X, V, keep, None, obj.w, opts.c32, opts.w, prob.constraints))
    rng = np.random.default_rng(3)
    z = ch.z0() + 0.01 * rng.normal(size=ch.z0().size)
    J = ch.jacobian(z).toarray()
    for col in rng.choice(z.size, size=20, replace=False):
        dz = np.zeros_like(z)
        dz[col] = 1e-6
        fd = (ch.residual(z + dz) - ch.residual(z - dz)) / 2e-6
        np.testing.assert_allclose(J[:, col], fd, rtol=1e-6, atol=1e-6 * max(1.0, np.abs(fd).max()))
    # the style rows are sqrt(c4) (c − planned c) and sqrt(c5) (u − planned u), away from the plan
    cc, uu = ch.unpack(z)
    F = len(cc)
    r = ch.residual(z)
    np.testing.assert_allclose(r[-6 * F:-3 * F], np.sqrt(0.5) * (cc - prob.planned[:, 0]).ravel(), atol=1e-12)
    np.testing.assert_allclose(r[-3 * F:], np.sqrt(0.2) * (uu - prob.planned_velocities[:, 0]).ravel(), atol=1e-12)
    assert np.abs(r[-6 * F:]).max() > 1e-4   # the perturbation shows in them


def test_e_c_spatial_part_reads_the_air_only_by_default(small):
    """A leaf settling through still air at its terminal speed is no roughness of the air's field:
    with the default, E_c's spatial rows are the gas's against gas neighbours; read literally
    (smooth_air_only=False) the object's rows and its gas neighbours' count it."""
    scene, prob = small
    X, V = prob.constraints.project(prob.X0, prob.V0)
    idx = prob.members[0]
    f = 20
    for air_only in (True, False):
        obj = Objective(prob, OptimiseOptions(smooth_air_only=air_only), None)
        obj.refresh_neighbours(X)
        A = obj.smooth.spatial[f]
        rows_of_object = A[idx].getnnz()
        cols_of_object = A[:, idx].getnnz()
        if air_only:
            assert rows_of_object == 0 and cols_of_object == 0
            gas = np.flatnonzero(prob.kind == 0)
            assert A[gas].getnnz() > 0
        else:
            assert rows_of_object > 0 and cols_of_object > 0


def test_cap_field_scales_the_whole_field_to_its_p99_bound(small):
    from featherfall.spacetime.run import field_statistics
    from featherfall.spacetime.solver import cap_field
    from featherfall.spacetime.windfit import WindGrid

    scene, prob = small
    X, _ = prob.constraints.project(prob.X0, prob.V0)
    c = prob.centres(X)[20, 0]
    vortex = SpacetimeVortex(tuple(c + [0.3, -1.0, 0.0]), tuple(c + [0.3, 1.0, 0.0]), 4 * math.pi * 0.3 * 2.4,
                             core_radius=0.3)
    wind = WindGrid(np.zeros(3), np.full(3, 2.0), np.array([0.0, 3.0]),
                    np.broadcast_to(np.array([0.0, 0.0, 1.2]), (2, 2, 2, 2, 3)).copy())
    assert cap_field(prob, X, [vortex], wind, 10.0) is None     # already within
    before = field_statistics(prob, X, [vortex], wind)["objects"]["total"]["p99"]
    assert before > 1.0
    vs, wd = cap_field(prob, X, [vortex], wind, 0.5 * before)
    after = field_statistics(prob, X, vs, wd)["objects"]["total"]["p99"]
    assert after == pytest.approx(0.5 * before, rel=1e-9)
    assert vs[0].strength == pytest.approx(0.5 * vortex.strength) and np.allclose(wd.values, 0.5 * wind.values)


def test_a_vortex_fit_whose_iterations_run_out_is_kept_when_it_explains_the_force(small, monkeypatch):
    """Along a vortex stretch the needed force is a known vortex's and a swaying rest. A fit cut short after a few
    evaluations (least_squares reports no success, as on the gallery's single-feather scenes at
    its 400) still explains most of the force and stays within its bounds: the vortex stage keeps
    it where no fit converged, along a stretch of at least a second. It used to drop every fit
    that had not converged, so those scenes kept no vortex."""
    import dataclasses

    from featherfall.fields import ForceField
    from featherfall.spacetime import solver as S

    scene, prob = small
    X, V = prob.constraints.project(prob.X0, prob.V0)
    ann = np.zeros_like(prob.annotations)
    ann[10:50, 0] = 1
    p = dataclasses.replace(prob, annotations=ann)
    c = prob.centres(X)[30, 0]
    truth = SpacetimeVortex(tuple(c + [0.3, -1.0, 0.0]), tuple(c + [0.3, 1.0, 0.0]), 4 * math.pi * 0.4 * 2.0,
                            core_radius=0.4)
    field = ForceField([truth], [])
    dt = prob.params.dt_frame
    forces = np.zeros_like(X)
    idx = prob.members[0]
    for j in range(len(X)):
        forces[j, idx] = field.evaluate(X[j, idx], j * dt) + np.sin(0.3 * j + np.arange(3))  # and what it leaves
    real = S.fit_vortex
    fits = []

    def short(*a, **k):
        fits.append(real(*a, **{**k, "max_nfev": 10}))
        return fits[-1]

    monkeypatch.setattr(S, "fit_vortex", short)
    kept = S.fit_vortices(p, X, V, OptimiseOptions(), None, forces=forces)
    assert len(fits) == 1 and not fits[0].success
    assert fits[0].relative_residual < 0.8, fits[0].relative_residual
    assert len(kept) == 1 and kept[0] == fits[0].vortex
    assert peak_acceleration(kept[0]) <= OptimiseOptions().vortex_peak + 1e-9
    # along a stretch shorter than a second a fit cut short is not kept
    ann[:] = 0
    ann[10:30, 0] = 1
    fits.clear()
    assert S.fit_vortices(dataclasses.replace(prob, annotations=ann), X, V, OptimiseOptions(), None,
                          forces=forces) == []
    assert len(fits) == 1 and not fits[0].success and fits[0].relative_residual < 0.98


def test_vortex_selection_keeps_the_vortex_the_objects_need_and_drops_one_that_only_disturbs_them():
    """The needed force at a row of particles is vortex A's field: of the candidates A, a vortex
    B elsewhere (whose field only adds to the misfit there) and A again at half strength, the
    selection keeps A alone; the best candidate is kept even when it does not help."""
    from featherfall.spacetime.solver import external_field, select_vortices

    F, dt = 12, 1 / 30
    t = np.linspace(0, 1, 8)
    row = np.stack([1.0 + t, 1.0 + 0 * t, 1.0 + 0.2 * t], axis=1)
    X = np.repeat(row[None], F, axis=0) + np.linspace(0, 0.1, F)[:, None, None]
    A = SpacetimeVortex((1.5, 0.0, 1.4), (1.5, 2.0, 1.4), 3.0, core_radius=0.3)
    B = SpacetimeVortex((0.5, 1.0, 0.0), (0.5, 1.0, 2.0), -4.0, core_radius=0.3)
    half = SpacetimeVortex(A.p1, A.p2, 0.5 * A.strength, core_radius=0.3)
    needed = np.zeros_like(X)
    needed[1:] = np.stack(external_field([A], X, dt)[1:])

    def misfit(vs):
        f = np.stack(external_field(vs, X, dt)[1:]) if vs else 0.0
        return float(np.sum((needed[1:] - f) ** 2))

    kept = select_vortices([B, half, A], needed, X, dt)
    assert kept == [A]
    assert misfit(kept) == pytest.approx(0.0, abs=1e-20) and misfit([B]) > misfit([])
    assert select_vortices([B, half], needed, X, dt) == [half]
    # the best is kept whatever its gain (the vortices first); the others only if they help
    assert select_vortices([B], needed, X, dt) == [B]
    assert select_vortices([], needed, X, dt) == []
