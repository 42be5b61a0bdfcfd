"""A resumed optimisation is the run that was interrupted (issue 26, item 6): from the whole state
at any boundary between stages, written to a checkpoint file and read back, the solver ends with
the uninterrupted run's iterate, field and report history, bit for bit."""

import numpy as np
import pytest

from featherfall.planning import plan_scene, write_plan
from featherfall.scene import parse_scene
from featherfall.spacetime.checkpoint import SolverState
from featherfall.spacetime.problem import OptimisationProblem
from featherfall.spacetime.run import style_score
from featherfall.spacetime.solver import OptimiseOptions, optimise

from test_solver import SMALL


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    d = tmp_path_factory.mktemp("resume")
    scene = parse_scene(SMALL)
    npz, _ = write_plan(plan_scene(scene), d)
    return scene, npz, d


def _through_a_file(st: SolverState, path) -> SolverState:
    np.savez(path, **st.to_arrays())
    with np.load(path, allow_pickle=False) as z:
        return SolverState.from_arrays(z)


def _same(a, b):
    assert np.array_equal(a.X, b.X) and np.array_equal(a.V, b.V)
    assert a.cost == b.cost and a.terms == b.terms and a.pass_starts == b.pass_starts
    assert [v.params().tolist() for v in a.vortices] == [v.params().tolist() for v in b.vortices]
    assert (a.wind is None) == (b.wind is None)
    if a.wind is not None:
        assert np.array_equal(a.wind.values, b.wind.values)
    assert (a.iterations, a.accepted_fields, a.accepted_object_steps, a.rejected_steps, a.notes) == \
        (b.iterations, b.accepted_fields, b.accepted_object_steps, b.rejected_steps, b.notes)
    assert a.style_guard == b.style_guard and a.converged == b.converged


@pytest.mark.parametrize("windows, air", [(False, False), (False, True), (True, False)],
                         ids=["default stages", "with the air stage", "with window sweeps"])
def test_resuming_from_every_stage_boundary_gives_the_uninterrupted_run(small, tmp_path, windows, air):
    scene, npz, _ = small
    problem = OptimisationProblem.from_plan(scene, npz, gas_spacing=1.0, particles_per_object=3)
    # the window sweeps (off by default) keep E's terms by increments: their own boundaries; the air
    # stage (on for groups carried by one air) moves the gas before the force stage
    opts = OptimiseOptions(outer=2 if windows else 3, iterations=2 if windows else 0, window=12, air_stage=air)
    style = style_score(scene, npz, problem.names, opts.style_guard_speed)
    states: list[SolverState] = []
    whole = optimise(problem, opts, on_state=states.append, style=style)
    where = [(s.outer, s.phase) for s in states]
    assert where == sorted(set(where)) and len(where) == opts.outer * (4 + (2 if windows else 0)), where
    assert whole.state is states[-1]
    # the field changes along the run: states taken before and after a field was fitted
    assert any(s.field_at is None for s in states) and any(s.vortices or s.wind for s in states)
    # every boundary of the default stages; those of the last pass with the (slower) window sweeps
    for i, st in enumerate(s for s in states if not windows or s.outer == 1):
        back = _through_a_file(st, tmp_path / f"s{i}.npz")
        again = optimise(problem, opts, resume=back, style=style)
        _same(whole, again)
    if air:
        assert whole.air and len(whole.air) == 3 and whole.air == again.air


def test_a_state_of_another_layout_is_refused(tmp_path):
    np.savez(tmp_path / "old.npz", X=np.zeros((2, 1, 3)), V=np.zeros((2, 1, 3)), outer=np.int64(1))
    with np.load(tmp_path / "old.npz") as z, pytest.raises(ValueError, match="older layout"):
        SolverState.from_arrays(z)
