"""The compiled small-batch solve (``compile_solver``): the eager solve's answers to rounding,
its flags exactly; unsettled targets handed to the eager multistart; targets checked inside the
graph; a clean fallback when compiling fails."""

from __future__ import annotations

import copy
import warnings

import pytest
import torch

import torch_psom.ik.compiled
from torch_psom import CompositeIK, plan
from torch_psom.experiments import draw_targets, learn
from torch_psom.ik import IKResult, IKStatus
from torch_psom.ik.compiled import Steps
from torch_psom.solve import default_tolerances, levenberg_marquardt
from torch_psom.virtual import VirtualSplit

FLAGS = ("converged", "status", "restarted")


def has_cpp_compiler() -> bool:
    """Whether inductor finds the C++ compiler its CPU kernels need."""
    try:
        from torch._inductor.cpp_builder import get_cpp_compiler

        get_cpp_compiler()
    except Exception:  # whatever it raises, there is none
        return False
    return True


def near(joints: torch.Tensor, seed: int, step: float = 0.01) -> torch.Tensor:
    """``joints`` moved by ``+-step`` per joint."""
    g = torch.Generator().manual_seed(seed)
    return joints + step * (2 * torch.randint(0, 2, joints.shape, generator=g) - 1)


def assert_same(
    compiled: IKResult, eager: IKResult, iterations: bool = True, atol: float = 1e-12
) -> None:
    """The same answers to rounding, the same flags, and the same iteration counts; or (not
    ``iterations``) at least as many: a target the compiled first start leaves unsettled is
    solved again eagerly, and its count includes the compiled start's."""
    torch.testing.assert_close(compiled.joints, eager.joints, rtol=0, atol=atol)
    torch.testing.assert_close(compiled.residual, eager.residual, rtol=0, atol=1e-14)
    torch.testing.assert_close(compiled.position_mm, eager.position_mm, rtol=0, atol=1e-10)
    torch.testing.assert_close(compiled.tolerance, eager.tolerance, rtol=1e-12, atol=0)
    for name in FLAGS:
        assert torch.equal(getattr(compiled, name), getattr(eager, name)), name
    if iterations:
        assert torch.equal(compiled.iterations, eager.iterations)
    else:
        assert bool((compiled.iterations >= eager.iterations).all())


@pytest.fixture(scope="module")
def puma_64(puma) -> CompositeIK:
    return learn("composite", puma, 4)


def eager(model: torch_psom.ik.LearnedIK, *args: object, **kwargs: object) -> IKResult:
    """``model.solve`` with the compiled solve switched off for the call."""
    kept, model._compiled = model._compiled, None
    try:
        return model.solve(*args, **kwargs)  # type: ignore[arg-type]
    finally:
        model._compiled = kept


@pytest.mark.slow
@pytest.mark.skipif(not has_cpp_compiler(), reason="no C++ compiler for inductor")
def test_compiled_solves_match_eager_ones_warm_and_cold(puma, puma_64) -> None:
    """The real thing: inductor's C++ kernel at batch 1, one target at a time."""
    model = copy.deepcopy(puma_64)
    joints, targets = draw_targets(puma, 12, seed=21)
    starts = near(joints, seed=22)
    eager_warm = [model.solve(t, initial=x) for t, x in zip(targets, starts, strict=True)]
    eager_cold = [model.solve(t) for t in targets]
    eager_posture = [
        model.solve(t, initial=x, posture=x) for t, x in zip(targets, starts, strict=True)
    ]
    assert (
        model.compile_solver(posture=True, keep_slower=True) is model
        and model._compiled is not None
    )
    for t, x, e in zip(targets, starts, eager_warm, strict=True):
        assert_same(model.solve(t, initial=x), e)
    for t, e in zip(targets, eager_cold, strict=True):
        assert_same(model.solve(t), e, iterations=False)
    for t, x, e in zip(targets, starts, eager_posture, strict=True):
        assert_same(model.solve(t, initial=x, posture=x), e)
    # An update changes the tensors the graph reads, not the graph.
    moves = plan.paired_grid(puma.joint_ranges, 4, 3)
    end, mid = VirtualSplit(puma.perturbed(seed=2), 3).measure(moves)
    model.update(moves, end, mid, forget=0.0)
    for t, x in zip(targets[:4], starts[:4], strict=True):  # now far: most need restarts
        assert_same(model.solve(t, initial=x), eager(model, t, initial=x), iterations=False)
    assert model._compiled is not None  # nothing failed on the way


@pytest.mark.slow
def test_a_small_batch_is_padded_and_its_hard_targets_solved_eagerly(puma, puma_64, graphs) -> None:
    model = copy.deepcopy(puma_64).compile_solver(max_batch=3, keep_slower=True)
    assert len(graphs) == 3  # batch sizes 1, 2 and 4
    joints, targets = draw_targets(puma, 3, seed=23)
    far = targets.clone()
    far[0, :3, 3] *= 3.0  # out of reach: proven by the start search, a short eager solve
    starts = near(joints, seed=24)
    starts[1] = joints[1] + 1.0  # far from its solution: the block cannot settle it
    for batch, initial in (
        (far, None),
        (targets, starts),
        (targets[:2], starts[:2]),
        (targets[:1], starts[0]),  # one (n,) start for all: an expanded, strided tensor
        (targets.transpose(-1, -2).contiguous().transpose(-1, -2), None),  # another layout
    ):
        assert_same(model.solve(batch, initial=initial), eager(model, batch, initial=initial),
                    iterations=False)  # fmt: skip
    assert model.solve(far).status[0] == IKStatus.BEYOND_COVER
    assert len(graphs) == 3 and model._compiled is not None  # no size or layout compiled again
    # Larger batches than max_batch are solved eagerly.
    assert_same(model.solve(targets.repeat(2, 1, 1)), eager(model, targets.repeat(2, 1, 1)))
    assert len(graphs) == 3


@pytest.mark.slow
def test_a_seven_joint_arm_compiles_its_cold_and_warm_solves(graphs) -> None:
    from torch_psom import robots

    arm = robots.load("iiwa14")
    grid = plan.paired_grid(arm.joint_ranges, 3, cuts=(2, 4))
    end, mid = VirtualSplit(arm, cuts=(2, 4)).measure(grid)
    model = CompositeIK.fit(grid, end, mid, cuts=(2, 4), starts=128).compile_solver(
        keep_slower=True
    )
    # A warm start of a redundant arm seeks the solution nearest it: a posture solve's graph.
    assert len(graphs) == 2 and model._compiled is not None
    joints, targets = draw_targets(arm, 4, seed=28)
    for target, start in zip(targets, near(joints, seed=31), strict=True):
        # Along the self-motion rounding moves the answer more: 1.6e-12 rad seen cold, 4e-12
        # warm (the end pose agrees to 1e-10 mm, assert_same's position check).
        assert_same(model.solve(target), eager(model, target), iterations=False, atol=1e-10)
        warm = model.solve(target, initial=start)
        assert_same(warm, eager(model, target, initial=start), atol=1e-10)
    assert len(graphs) == 2 and model._compiled is not None


def test_the_graph_checks_the_targets_as_the_eager_solve_does(puma, puma_64, graphs) -> None:
    model = copy.deepcopy(puma_64).compile_solver(keep_slower=True)
    assert len(graphs) == 1
    joints, targets = draw_targets(puma, 1, seed=25)
    nan = targets.clone()
    nan[0, 0, 3] = float("nan")
    skewed = targets.clone()
    skewed[0, :3, 0] *= 1.01
    bottom = targets.clone()
    bottom[0, 3, 0] = 0.5
    for bad, message in ((nan, "finite"), (skewed, "rotations"), (bottom, "bottom rows")):
        for initial in (None, joints):
            with pytest.raises(ValueError, match=f"targets: expected {message}"):
                model.solve(bad, initial=initial)
    assert model._compiled is not None and len(graphs) == 1  # checked in the graph


def test_the_graph_checks_starts_and_postures_as_the_eager_solve(puma, puma_64, graphs) -> None:
    model = copy.deepcopy(puma_64).compile_solver(keep_slower=True)
    joints, targets = draw_targets(puma, 2, seed=26)
    outside = joints.clone()
    outside[1, 2] = model.joint_ranges[2, 1] + 0.05
    message = r"(initial|posture): row 0 has joint 3 = .* outside the learned range"
    for name in ("initial", "posture"):
        for solve in (model.solve, lambda *a, **k: eager(model, *a, **k)):
            with pytest.warns(UserWarning, match=message.replace("(initial|posture)", name)):
                found = solve(targets[1], **{name: outside[1]})
            assert found.joints.shape == (6,)
            with warnings.catch_warnings():
                warnings.simplefilter("error")  # inside the ranges: no warning
                solve(targets[0], **{name: joints[0]})
            nan = joints[0].clone()
            nan[4] = float("nan")
            with pytest.raises(ValueError, match=f"{name}: expected finite values"):
                solve(targets[0], **{name: nan})
    assert model._compiled is not None and len(graphs) == 2  # checked in the graphs


def test_targets_and_starts_that_ask_for_gradients_are_solved_eagerly(
    puma, puma_64, graphs
) -> None:
    """The graph is compiled for inference: a solve whose targets or start require grad is the
    eager solve, which records autograd's graph; under ``no_grad`` the graph takes it."""
    model = copy.deepcopy(puma_64).compile_solver(keep_slower=True, steps=False)
    assert len(graphs) == 1
    joints, targets = draw_targets(puma, 1, seed=35)
    start = near(joints, seed=36)
    for wanted, initial in ((targets.clone().requires_grad_(), start),
                            (targets, start.clone().requires_grad_())):  # fmt: skip
        compiled = model.solve(wanted, initial=initial)
        assert compiled.joints.requires_grad
        assert_same(compiled, eager(model, wanted, initial=initial))
        assert not model._compiled.takes(1, (True, False), wanted, initial)
        with torch.no_grad():
            assert model._compiled.takes(1, (True, False), wanted, initial)
            assert_same(model.solve(wanted, initial=initial), compiled)
    assert len(graphs) == 1 and model._compiled is not None


def test_a_graph_first_traced_with_its_start_the_posture_takes_other_starts(
    puma, puma_64, graphs
) -> None:
    """``make_fx`` makes one input of a tensor given twice: a posture solve's graph first
    traced where the start is the posture itself (no ``initial``) must still read a start
    given apart from the posture (both solves settle in the graph)."""
    model = copy.deepcopy(puma_64).compile_solver(keep_slower=True, steps=False, posture=False)
    joints, targets = draw_targets(puma, 1, seed=37)
    posture = joints.clone()  # (1, 6), dense: a solve from it passes it as start and posture
    assert_same(model.solve(targets, posture=posture), eager(model, targets, posture=posture))
    start = near(joints, seed=38)
    compiled = model.solve(targets, initial=start, posture=posture)
    assert_same(compiled, eager(model, targets, initial=start, posture=posture))
    assert len(graphs) == 2 and model._compiled is not None  # cold, then the posture's


@pytest.mark.parametrize(
    ("max_batch", "steps"), [(4, None), (0, None), (4, False)], ids=["both", "steps", "graphs"]
)
@pytest.mark.parametrize("when", ["at the first call", "at once"])
def test_a_failing_compiler_warns_once_and_the_model_solves_eagerly(
    puma, puma_64, monkeypatch: pytest.MonkeyPatch, when: str, max_batch: int, steps: bool | None
) -> None:
    def no_toolchain(*args: object, **kwargs: object) -> object:
        def fail(*args: object) -> None:
            raise RuntimeError("Compiler: cc is not found\nmore detail")

        if when == "at once":
            fail()
        return fail

    monkeypatch.setattr(torch, "compile", no_toolchain)  # the steps' compiler
    monkeypatch.setattr(torch._inductor, "compile", no_toolchain)  # the graphs'
    model = copy.deepcopy(puma_64)
    _, targets = draw_targets(puma, 2, seed=26)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.compile_solver(max_batch=max_batch, keep_slower=True, steps=steps)
        results = [model.solve(targets), model.solve(targets[0])]
    assert [str(w.message) for w in caught] == [
        "compile_solver: the compiled solve failed (RuntimeError: Compiler: cc is not found); "
        "this model solves eagerly from now on"
    ]
    assert caught[0].category is RuntimeWarning and model._compiled is None
    assert_same(results[0], puma_64.solve(targets))
    assert_same(results[1], puma_64.solve(targets[0]))


def test_a_changed_model_is_compiled_again(puma, graphs, step_graphs) -> None:
    model = learn("composite", puma, 3).compile_solver(keep_slower=True)
    joints, targets = draw_targets(puma, 1, seed=27)
    deformed = puma.perturbed(seed=2)
    moves = plan.paired_grid(puma.joint_ranges, 3, 3)
    end, mid = VirtualSplit(deformed, 3).measure(moves)
    model.update(moves, end, mid, forget=0.0)
    compiled = model.solve(targets, initial=joints)
    # The graphs read the model's tensors as inputs: the update needs no new one.
    assert len(graphs) == 1 and len(step_graphs) == 2 and model._compiled is not None
    assert_same(compiled, eager(model, targets, initial=joints))
    assert float(compiled.position_mm.max()) < 1e-6  # the deformed arm's model, not the old one
    assert float(eager(model, targets).position_mm.max()) < 1e-6


def test_compile_solver_checks_its_arguments(puma, puma_64, graphs) -> None:
    model = copy.deepcopy(puma_64)
    with pytest.raises(TypeError, match="max_batch: expected an int"):
        model.compile_solver(max_batch=1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="iterations: expected an int >= 1"):
        model.compile_solver(iterations=0)
    with pytest.raises(TypeError, match="posture: expected a bool or None"):
        model.compile_solver(posture=1)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="steps: expected a bool or None"):
        model.compile_solver(steps=1)  # type: ignore[arg-type]
    assert model.compile_solver(max_batch=0, steps=False)._compiled is None
    grid = plan.paired_grid(puma.joint_ranges, 3, 3)
    end, mid = VirtualSplit(puma, 3).measure(grid)
    payload = torch.cat([torch.zeros(27), torch.ones(27)]).double()  # the grid twice
    with_context = CompositeIK.fit(
        grid.repeat(2, 1), end.repeat(2, 1, 1), mid.repeat(2, 1, 1), k=3, context=payload
    )
    for options in ({}, {"max_batch": 0, "steps": True}):
        with pytest.raises(ValueError, match="context inputs solves eagerly"):
            with_context.compile_solver(**options)
    assert with_context.compile_solver(max_batch=0)._compiled is None  # steps: not for it


def test_the_compiled_solve_follows_the_models_device(puma, puma_64, graphs, device) -> None:
    model = copy.deepcopy(puma_64).to(device).compile_solver(keep_slower=True)
    joints, targets = draw_targets(puma, 3, seed=29)
    joints, targets = joints.to(device), targets.to(device)
    for target, start in zip(targets, near(joints, seed=30), strict=True):
        compiled = model.solve(target, initial=start)
        assert compiled.joints.device == target.device
        assert_same(compiled, eager(model, target, initial=start))
    assert len(graphs) == 1 and model._compiled is not None


@pytest.mark.slow
def test_a_posture_solve_compiles_a_graph_of_its_own(puma, puma_64, graphs) -> None:
    model = copy.deepcopy(puma_64).compile_solver(max_batch=2, keep_slower=True)
    assert len(graphs) == 2  # sizes 1 and 2, no posture
    joints, targets = draw_targets(puma, 2, seed=32)
    home = torch.zeros(6, dtype=torch.float64)
    for weight in (1e-3, 1e-2):
        for batch, posture, settles in ((targets, home, False), (targets[0], joints[0], True)):
            compiled = model.solve(batch, posture=posture, posture_weight=weight)
            solved = eager(model, batch, posture=posture, posture_weight=weight)
            assert_same(compiled, solved, iterations=settles)  # 8 iterations do not reach home
    assert len(graphs) == 4 and model._compiled is not None  # one per size; the weight an input


@pytest.mark.slow
def test_first_starts_that_stop_unsettled_go_on_to_the_eager_further_starts(puma, graphs) -> None:
    """With the block as long as the iteration limit every first start ends in it: the targets
    it leaves unreached get the eager solve's further starts from its result, as eagerly."""
    model = learn("composite", puma, 4, max_iterations=10).compile_solver(
        keep_slower=True, max_batch=8, iterations=10, posture=True
    )
    joints, targets = draw_targets(puma, 8, seed=33)
    far = joints + 2.0  # some of these first starts end in a false minimum or at the limit
    for options in ({"initial": far}, {"posture": far}, {"initial": far, "posture": joints}, {}):
        compiled = model.solve(targets, **options)
        assert_same(compiled, eager(model, targets, **options))
        assert bool(compiled.restarted.any()) or not options
    assert model._compiled is not None and len(graphs) == 8  # sizes 1-8; with a posture


def test_compiled_steps_solve_every_batch_as_the_eager_steps_do(puma, puma_64, step_graphs) -> None:
    """``max_batch=0``: no small-batch graph, the solver's iteration compiled for every solve,
    first starts and further ones alike: the eager answers, flags and iteration counts, from
    two graphs (one row; two or more, of any count) whatever the batch."""
    model = copy.deepcopy(puma_64).compile_solver(max_batch=0)
    assert model._compiled is not None and model._compiled.steps is not None
    assert len(step_graphs) == 2  # compiled by compile_solver
    joints, targets = draw_targets(puma, 24, seed=34)
    far = draw_targets(puma, 24, seed=35)[0]  # others' joints: false minima, further starts
    for batch, options in (
        (targets, {}), (targets, {"initial": far}), (targets[:3], {"initial": far[:3]}),
        (targets[0], {}), (targets[:5], {"posture": joints[:5]}),
    ):  # fmt: skip
        compiled = model.solve(batch, **options)
        assert_same(compiled, eager(model, batch, **options))
        assert bool(compiled.restarted.any()) or "initial" not in options
    assert len(step_graphs) == 2 and not model._compiled.failed


def test_working_sets_larger_than_a_psom_product_step_eagerly(puma_64, step_graphs) -> None:
    """A working set above the rows a PSOM evaluates in one product stays eager (a chunked
    evaluation would compile per size); the same solve's smaller working sets are compiled."""
    relation = puma_64._setup().relation
    limit = min(p.terms.rows_at_once(True, p.weights.shape[-1]) for p in relation.parts)
    steps = Steps()
    mid = (relation.lower + relation.upper) / 2
    for rows, compiled in ((limit + 1, 0), (limit, 1), (1, 2)):
        targets = puma_64.forward_frames(mid.expand(rows, -1) + 0.1)
        levenberg_marquardt(
            lambda x, index, t=targets: relation.residual(x, t[index]), mid.expand(rows, -1),
            relation.lower, relation.upper, max_iterations=2, step=steps.on(relation, targets),
            **default_tolerances(targets.dtype),
        )  # fmt: skip
        assert len(step_graphs) == compiled, rows
