"""Groups carried by one air (planning.oneair, ``[[group]] air = "shared"``)."""

import json

import numpy as np
import pytest

from conftest import run_cli

LEAVES = """[scene]
name = "shared"
fps = 30
frames = {frames}
domain = [[0, 0, 0], [4, 4, 4]]
style = "leaf"
seed = 3

[[group]]
name = "leaves"
count = {count}
model = "leaf"
mass = 0.0008
size = 0.12
region = {{ min = [1.2, 3.2, 1.2], max = [2.8, 3.6, 2.8] }}
start_frame = [0, 20]
velocity = [0, 0, 0]
air = "{air}"

[[keyframe]]
frame = {land}
text = "O"
objects = "leaves"
on = "ground"
offset = 0.02
width = 1.2
{extra}"""


def leaves_scene(frames=150, count=6, land=149, air="shared", extra=""):
    return LEAVES.format(frames=frames, count=count, land=land, air=air, extra=extra)


@pytest.fixture(scope="module")
def leaf_db():
    from featherfall.database.store import MotionDatabase, shipped_database

    return MotionDatabase.load(shipped_database("leaf"))


@pytest.fixture(scope="module")
def lib(leaf_db):
    from featherfall.planning.library import SegmentLibrary

    return SegmentLibrary.from_database(leaf_db)


def _scene(text):
    from featherfall.scene import parse_scene

    return parse_scene(text, source="shared.toml")


def test_the_symmetries_are_the_square_floor_plans_eight():
    from featherfall.planning.oneair import symmetries

    M = symmetries()
    assert M.shape == (8, 3, 3)
    keys = {tuple(m.astype(int).ravel()) for m in M}
    assert len(keys) == 8
    for m in M:
        assert np.allclose(m @ m.T, np.eye(3)) and np.allclose(m[1], [0, 1, 0])
        for m2 in M:  # closed under composition: a group
            assert tuple((m @ m2).astype(int).ravel()) in keys


class _Still:
    """A flow stand-in: a uniform wind ``u`` on a MAC grid over the 4 m box, no vortex forces."""

    def __init__(self, u, frames=120, res=8):
        from types import SimpleNamespace

        self.lower, self.upper = np.zeros(3), np.full(3, 4.0)
        self.dx = 4.0 / res
        self.config = SimpleNamespace(frames=frames)
        self.frames = frames
        n = res
        self.faces = (np.full((n + 1, n, n), u[0]), np.full((n, n + 1, n), u[1]), np.full((n, n, n + 1), u[2]))

        class Forces:
            def vortex_part(self, p, t):
                return np.zeros((len(p), 3))

            wind_part = vortex_part

        self.forces = Forces()

    def steps(self):
        for frame in range(1, self.frames + 1):
            yield frame, (frame - 1) / 30.0, self.faces, self.faces


def test_leaves_in_a_uniform_wind_drift_along_the_turned_wind(leaf_db):
    """Analytic truth: in a uniform wind w a leaf tracer settles to w − V_t ŷ; turned by symmetry R,
    the scene sees R w."""
    from featherfall.database.trace import TracerModel
    from featherfall.planning.oneair import GroupTask, symmetries, trace_in_flow

    # 2.4 m at the leaf's terminal speed (0.75 m/s) takes 3.2 s: 100 frames hold the landing
    flow = _Still(np.array([0.4, 0.0, 0.0]), frames=100)
    task = GroupTask("g", "g", [0, 1], np.array([0, 10]), np.array([[2.0, 2.4, 2.0], [1.5, 2.4, 2.5]]),
                     np.zeros((2, 3)), np.array([99, 99]), np.array([[2.0, 0.02, 2.0], [1.5, 0.02, 2.5]]))
    M = symmetries()
    P, L, A, variants = trace_in_flow(flow, TracerModel.for_style("leaf"), task, 100, 30.0, M, (0,),
                                      np.full(3, -10.0), np.full(3, 10.0), 0.3)
    assert len(variants) == 8 and not A.any()
    Vt = TracerModel.for_style("leaf").terminal_speed
    for vi, (g, _) in enumerate(variants):
        want = M[g] @ np.array([0.4, -Vt, 0.0])
        v = (P[41, vi, 0] - P[40, vi, 0]) * 30.0  # a second after release: settled
        assert np.allclose(v, want, atol=1e-3)
        assert np.all(P[:11, vi, 1, 1] == 2.4) and P[12, vi, 1, 1] < 2.4  # the second leaf is held until its release
        assert 0 < L[vi, 0] < 100 and np.allclose(P[L[vi, 0]:, vi, 0, 1], 0.02)
        # it lands when the settled descent says, within the second it takes to settle
        assert abs(L[vi, 0] / 30.0 - 2.38 / Vt) < 1.0


def test_paths_are_moved_onto_their_landings_by_a_smoothstep():
    from featherfall.planning.oneair import GroupTask, onto_landings

    F = 50
    P = np.zeros((F, 1, 3))
    P[:, 0, 1] = np.linspace(3, 0.02, F)
    task = GroupTask("g", "g", [0], np.array([10]), P[10, :], np.zeros((1, 3)), np.array([49]),
                     np.array([[0.5, 0.02, -0.3]]))
    Q, D = onto_landings(P, np.array([40]), task)
    assert np.allclose(D, [[0.5, 0.02 - P[40, 0, 1], -0.3]])
    assert np.allclose(Q[:11], P[:11])  # untouched up to the release
    assert np.allclose(Q[40:, 0], [0.5, 0.02, -0.3])  # landed exactly, then lies there
    assert np.allclose(Q[25, 0] - P[25, 0], 0.5 * D[0])  # half the offset half way (smoothstep)


def test_the_sideways_speed_the_move_onto_a_landing_adds_is_measured_against_the_flows():
    """A leaf carried sideways at 0.2 m/s while it falls, moved 0.5 m along x and 0.3 m along z onto
    its landing over T = 30 frames (1 s): the smoothstep 3u^2 - 2u^3 adds |D_h| s'(u) / T sideways,
    whose rms over the move is sqrt(6/5) |D_h| / T and whose peak is 1.5 |D_h| / T (analytic)."""
    from featherfall.planning.oneair import GroupTask, landing_drift, onto_landings

    F, fps, a, land = 60, 30.0, 10, 40
    t = np.arange(F) / fps
    P = np.zeros((F, 1, 3))
    P[:, 0, 0] = 1.0 + 0.2 * t  # the flow's own sideways motion: 0.2 m/s along +x
    P[:, 0, 1] = np.linspace(3, 0.02, F)
    target = P[land, 0] + np.array([0.5, 0.0, -0.3])
    task = GroupTask("g", "g", [0], np.array([a]), P[a, :], np.zeros((1, 3)), np.array([59]), target[None])
    Q, _ = onto_landings(P, np.array([land]), task)
    d = landing_drift(P, Q, np.array([land]), task, fps)
    dh, T = np.hypot(0.5, 0.3), (land - a) / fps
    assert abs(d["flow_rms_m_s"][0] - 0.2) < 1e-9
    assert abs(d["added_rms_m_s"][0] - np.sqrt(1.2) * dh / T) < 0.02 * dh / T
    assert abs(d["added_peak_m_s"][0] - 1.5 * dh / T) < 0.02 * dh / T
    assert abs(d["ratio"][0] - d["added_rms_m_s"][0] / 0.2) < 1e-12


def test_a_shared_group_is_one_flows_tracers_landed_exactly(leaf_db, lib):
    """The planned paths are the leaves traced through the chosen flow (an independent loop over
    Flow.steps with the tracer model, one leaf at a time) plus the smoothstep onto the landing."""
    from featherfall.database.config import BuildConfig
    from featherfall.database.simulate import Flow
    from featherfall.database.trace import TracerModel
    from featherfall.gas import sample_velocity
    from featherfall.planning.assemble import smoothstep
    from featherfall.planning.oneair import plan_shared_group, symmetries

    sc = _scene(leaves_scene())
    plans, entry = plan_shared_group(sc, sc.groups[0], leaf_db, lib, simulations=[10])
    assert entry["planned"] and entry["simulation"] == 10 and len(plans) == 6
    R = symmetries()[entry["symmetry"]]
    shift = entry["shift_frames"]
    cfg = BuildConfig(**leaf_db.meta["config"])
    c = np.array([2.0, 0.0, 2.0])
    tracer = TracerModel.for_style("leaf")
    for k in (0, 4):
        obj, p = sc.objects[k], plans[k]
        land = p.portions[0]["landed_frame"]
        target = [q for q in sc.constraints_for(obj.name) if q.landing][0].target
        assert np.array_equal(p.positions[:obj.start_frame + 1], np.repeat(obj.start_position[None], obj.start_frame + 1, 0))
        assert np.allclose(p.positions[land:], target, atol=1e-12)
        assert p.resting[land + 1:].all() and not p.resting[obj.start_frame:land].any()
        x, v = obj.start_position[None].copy(), obj.start_velocity[None].copy()
        ref = [x[0].copy()]
        for frame, t0, prev, cur in Flow(cfg, 10).steps():
            f = frame - shift
            if f <= obj.start_frame:
                continue
            if f > land:
                break

            def air(q, s, prev=prev, cur=cur):
                qf = np.ascontiguousarray((R.T @ (q - c).T).T + c)
                a = sample_velocity(*prev, 4.0 / cfg.res, np.zeros(3), qf)
                b = sample_velocity(*cur, 4.0 / cfg.res, np.zeros(3), qf)
                return (R @ ((1 - s) * a + s * b).T).T

            x, v = tracer.advance(x, v, air, 1 / 30)
            ref.append(x[0].copy())
        ref = np.array(ref)[: land - obj.start_frame]  # up to the frame before the landing
        u = (np.arange(obj.start_frame, land) - obj.start_frame) / (land - obj.start_frame)
        off = p.portions[0]["offset_m"]
        corr = p.positions[obj.start_frame:land] - ref
        s = smoothstep(u)
        assert np.allclose(corr[1:] / s[1:, None], corr[-1] / s[-1], atol=1e-6)  # one offset, smoothstep-shaped
        assert abs(np.linalg.norm(corr[-1] / s[-1]) - off) < 1e-6


def test_the_group_moves_like_one_air(leaf_db, lib, monkeypatch):
    """Nearby leaves of a shared group differ in velocity by far less than leaves planned one by
    one; the report says which flow carried them."""
    from featherfall.motion.coherence import pair_velocity_differences
    from featherfall.planning import oneair, plan_scene

    monkeypatch.setattr(oneair, "free_simulations", lambda cfg, n: [10, 11])
    shared = plan_scene(_scene(leaves_scene(count=8)), None, workers=1, time_limit=2.0)
    e = shared.report["shared_air"][0]
    assert e["planned"] and e["objects"] == 8 and e["simulations"] == [10, 11] and e["simulation"] in (10, 11)
    assert 0 <= e["symmetry"] < 8 and e["variants_tried"] == 2 * 8 * 4 and e["style_deficit"] <= e["style_accept"]
    # the sideways speed the move onto the landings adds, against the flow's own, per leaf and over the group
    added = [q["added_sideways_rms_m_s"] for q in shared.report["rrt"]]
    flow = [q["flow_sideways_rms_m_s"] for q in shared.report["rrt"]]
    side = e["sideways"]
    assert side["added_rms_m_s"]["max"] == max(added) and side["flow_rms_m_s"]["median"] == np.median(flow)
    assert side["ratio"]["max"] == max(a / f for a, f in zip(added, flow)) and side["added_peak_m_s"] >= max(added)
    json.dumps(shared.report)  # report.json holds it as it is
    assert all(q["planner"] == "shared_air" for q in shared.report["rrt"])
    own = plan_scene(_scene(leaves_scene(count=8, air="own")), None, workers=1, time_limit=2.0)
    assert own.report["shared_air"] == []

    def near(plan):
        live = ~plan.resting & (np.arange(plan.positions.shape[0])[:, None] > 20)
        return pair_velocity_differences(plan.positions, plan.velocities, live, edges=(0.0, 0.6))["rms_m_s"][0]

    print("pairs within 0.6 m, rms |dv| (m/s): shared", near(shared), "own", near(own))
    assert near(shared) < 0.7 * near(own)
    assert shared.report["constraints_satisfied"] and shared.report["max_constraint_error"] < 1e-9


def test_no_flow_that_lands_in_time_falls_back_to_planning_each_leaf(leaf_db, lib, monkeypatch):
    from featherfall.planning import oneair, plan_scene

    monkeypatch.setattr(oneair, "free_simulations", lambda cfg, n: [10])
    sc = _scene(leaves_scene(frames=40, count=2, land=39))  # 3.5 m in 1.3 s: no leaf's flow lands in time
    plan = plan_scene(sc, None, workers=1, time_limit=0.2)
    entry = plan.report["shared_air"][0]
    assert entry["planned"] is False and "lands" in entry["reason"]
    assert all(q.get("planner") != "shared_air" for q in plan.report["rrt"])


def test_the_air_stage_follows_the_scene_unless_told():
    from featherfall.spacetime.solver import OptimiseOptions, air_stage_on

    shared, own = _scene(leaves_scene()), _scene(leaves_scene(air="own"))
    assert air_stage_on(OptimiseOptions(), shared) and not air_stage_on(OptimiseOptions(), own)
    assert not air_stage_on(OptimiseOptions(air_stage=False), shared)
    assert air_stage_on(OptimiseOptions(air_stage=True), own)


def test_a_scene_without_the_key_digests_as_before():
    """Scenes recorded before the key existed stay up to date in their run folders."""
    own = _scene(leaves_scene(air="own")).to_dict()
    assert "air" not in own["groups"][0]
    assert _scene(leaves_scene()).to_dict()["groups"][0]["air"] == "shared"


@pytest.mark.parametrize("extra, problem", [
    ("[[keyframe]]\nframe = 60\npositions = { leaves_000 = [2, 2, 2] }\n", "also keyframe[1]"),
])
def test_a_shared_group_with_more_constraints_is_refused(tmp_path, extra, problem):
    scene = tmp_path / "s.toml"
    scene.write_text(leaves_scene(extra=extra))
    out = tmp_path / "out"
    r = run_cli("plan", str(scene), "--out", str(out))
    assert r.returncode == 2
    line = r.stderr.strip().splitlines()[-1]
    assert "group[0].air" in line and problem in line and "leaves_000" in line
    assert not out.exists()


def test_an_unknown_air_is_refused(tmp_path):
    scene = tmp_path / "s.toml"
    scene.write_text(leaves_scene(air="mine"))
    r = run_cli("plan", str(scene), "--out", str(tmp_path / "out"))
    assert r.returncode == 2 and "group[0].air" in r.stderr and "shared" in r.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("change, problem", [
    (("fps = 30", "fps = 24"), "24 frames/s"),
    (("domain = [[0, 0, 0], [4, 4, 4]]", "domain = [[0, 0, 0], [6, 4, 4]]"), "does not fit"),
])
def test_a_scene_the_database_flows_cannot_hold_is_refused(tmp_path, change, problem):
    """Before any flow is run: the frame rate must be the database's, the domain fit in its box."""
    scene = tmp_path / "s.toml"
    scene.write_text(leaves_scene().replace(*change))
    out = tmp_path / "out"
    r = run_cli("plan", str(scene), "--out", str(out))
    assert r.returncode == 2
    line = r.stderr.strip().splitlines()[-1]
    assert "group[0].air = 'shared'" in line and problem in line and str(scene) in line
    assert not out.exists()
