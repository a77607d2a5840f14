"""Context inputs (payload, temperature, ...): extra PSOM axes that are not joints. A known
polynomial dependence is learned exactly, values outside the learned range are refused, units
do not matter, and the context travels through solve, validate, update and saving."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
import torch

from torch_psom import ClassicIK, CompositeIK, plan
from torch_psom.robot import Robot
from torch_psom.virtual import VirtualSplit

CONTEXTS = (0.0, 0.5, 1.0, 1.5)  # distinct values measured: degree up to 3 is determined
DEG = math.pi / 180


def arm_at(c: float) -> Robot:
    """A 6R arm whose upper arm stretches and shoulder offset grows quadratically with the
    context ``c`` (as a link would with temperature): rigid in the joints at every ``c``."""
    dh = [
        [0.0, -90 * DEG, 0.3, 0.0],
        [0.43 + 0.02 * c - 0.01 * c * c, 0.0, 0.15 + 0.005 * c * c, 0.0],
        [-0.02, 90 * DEG, 0.0, 0.0],
        [0.0, -90 * DEG, 0.43, 0.0],
        [0.0, 90 * DEG, 0.0, 0.0],
        [0.0, 0.0, 0.06 + 0.01 * c, 0.0],
    ]
    ranges = torch.tensor([[-150, -35], [-215, -100], [-35, 80], [-110, 5], [-100, 15],
                           [-100, 15]], dtype=torch.float64) * DEG  # fmt: skip
    return Robot.from_dh(dh, ranges)


def movements(q: int = 3) -> tuple[torch.Tensor, ...]:
    """A paired grid measured at each context value: joints, F, F_I, context."""
    grid = plan.paired_grid(arm_at(0.0).joint_ranges, q, 3)
    rows = []
    for c in CONTEXTS:
        F, F_I = VirtualSplit(arm_at(c), 3).measure(grid)
        rows.append((grid, F, F_I, torch.full((grid.shape[0],), c, dtype=torch.float64)))
    return tuple(torch.cat(column) for column in zip(*rows, strict=True))


@pytest.fixture(scope="module")
def model() -> CompositeIK:
    joints, F, F_I, context = movements()
    return CompositeIK.fit(joints, F, F_I, 3, context=context)


def test_a_polynomial_dependence_is_learned_exactly(model: CompositeIK) -> None:
    # Robot A's links depend on c quadratically, robot B's (the tool) linearly: the degree of
    # each is found from the data.
    labels = [r.label for r in model.fit_reports]
    assert labels == ["fourier degree 1, context degree 2", "fourier degree 1, context degree 1"]
    assert model.contexts == 1 and model.dof == 6
    torch.testing.assert_close(model.context_ranges, torch.tensor([[0.0, 1.5]]).double())
    generator = torch.Generator().manual_seed(0)
    for c in (0.2, 0.75, 1.5):  # between the measured values too
        arm = arm_at(c)
        joints = arm.random_joints(200, generator)
        frames = model.forward_frames(joints, context=c)
        assert float((frames - arm.fk(joints)).abs().max()) < 1e-10
        result = model.solve(arm.fk(joints[:50]), context=c)
        assert bool(result.converged.all())
        reached = arm.fk(result.joints)[:, :3, 3]
        assert float((reached - arm.fk(joints[:50])[:, :3, 3]).norm(dim=-1).max()) < 1e-9


def test_the_classic_algorithm_takes_context_too() -> None:
    grid = plan.full_grid(arm_at(0.0).joint_ranges[:3], 3)
    arm3 = [Robot.from_dh(arm_at(c).dh.rows[:3], arm_at(0.0).joint_ranges[:3]) for c in CONTEXTS]
    joints = grid.repeat(len(CONTEXTS), 1)
    F = torch.cat([a.fk(grid) for a in arm3])
    context = torch.tensor(CONTEXTS, dtype=torch.float64).repeat_interleave(grid.shape[0])
    model = ClassicIK.fit(joints, F, context=context)
    assert model.fit_report is not None and "context degree 2" in model.fit_report.label
    check = arm3[0].random_joints(100, torch.Generator().manual_seed(1))
    truth = Robot.from_dh(arm_at(1.2).dh.rows[:3], arm_at(0.0).joint_ranges[:3]).fk(check)
    assert float((model.forward_frames(check, context=1.2) - truth).abs().max()) < 1e-10


def test_context_outside_the_learned_range_is_refused(model: CompositeIK) -> None:
    targets = arm_at(1.0).fk(arm_at(1.0).random_joints(4, torch.Generator().manual_seed(2)))
    message = "context: row 0 has context input 1 = 1.6, outside the learned range [0, 1.5]"
    with pytest.raises(ValueError, match=re.escape(message)):
        model.solve(targets, context=1.6)
    per_target = torch.tensor([0.0, 1.0, -0.1, 1.0], dtype=torch.float64)
    with pytest.raises(ValueError, match=r"row 2 has context input 1 = -0.1, .*1 row\(s\)"):
        model.solve(targets, context=per_target)
    with pytest.raises(ValueError, match="outside the learned range"):
        model.validate(arm_at(0.0).joint_ranges[:, :1].T, targets[:1], context=2.0)
    with pytest.raises(ValueError, match="context: this model was learned with 1 context"):
        model.solve(targets)
    with pytest.raises(
        ValueError, match=re.escape("context: expected one of a number, (1,), (4,), (4, 1)")
    ):
        model.solve(targets, context=torch.zeros(3, dtype=torch.float64))
    with pytest.raises(TypeError, match="context: expected a number or a tensor"):
        model.solve(targets, context="heavy")  # type: ignore[arg-type]


def test_a_model_without_context_refuses_one() -> None:
    joints, F, F_I, _ = movements()
    rigid = CompositeIK.fit(joints[:27], F[:27], F_I[:27], 3)
    with pytest.raises(ValueError, match="learned without context inputs"):
        rigid.solve(F[:2], context=1.0)
    with pytest.raises(ValueError, match="context: input 1 takes one value only"):
        CompositeIK.fit(joints[:27], F[:27], F_I[:27], 3, context=torch.ones(27).double())


def test_targets_with_their_own_context_match_one_context_at_a_time(model: CompositeIK) -> None:
    generator = torch.Generator().manual_seed(3)
    values = torch.tensor([0.3, 1.1, 0.3, 1.4, 1.1, 0.3], dtype=torch.float64)
    joints = arm_at(0.0).random_joints(6, generator)
    targets = torch.stack([arm_at(float(c)).fk(j) for c, j in zip(values, joints, strict=True)])
    together = model.solve(targets, context=values)
    for i in range(6):
        alone = model.solve(targets[i], context=float(values[i]))
        assert torch.equal(together.joints[i], alone.joints)
    # Leading batch dims, and (..., p) for p = 1.
    shaped = model.solve(targets.reshape(2, 3, 4, 4), context=values.reshape(2, 3, 1))
    assert torch.equal(shaped.joints.reshape(6, 6), together.joints)


def test_the_context_unit_does_not_matter() -> None:
    # The same measurements with the context in other units (grams for kilograms): the basis
    # maps each axis onto [-1, 1] and the solve runs over the joints alone, so the solutions
    # agree to rounding.
    joints, F, F_I, context = movements()
    base = CompositeIK.fit(joints, F, F_I, 3, context=context)
    grams = CompositeIK.fit(joints, F, F_I, 3, context=1000 * context)
    targets = arm_at(0.9).fk(arm_at(0.9).random_joints(20, torch.Generator().manual_seed(4)))
    a = base.solve(targets, context=0.9)
    b = grams.solve(targets, context=900.0)
    assert float((a.joints - b.joints).abs().max()) < 1e-9


def test_validate_update_and_saving_carry_the_context(model: CompositeIK, tmp_path: Path) -> None:
    joints, F, F_I, context = movements()
    # Fit on half the contexts' movements, update with the rest: one fit on all.
    first = context <= 0.5
    part = CompositeIK.fit(joints[first], F[first], F_I[first], 3, context=context[first],
                           basis="fourier", degree=1)  # fmt: skip
    with pytest.raises(ValueError, match="outside the learned range"):
        part.update(joints[~first], F[~first], F_I[~first], context=context[~first])
    check = arm_at(0.4).random_joints(50, torch.Generator().manual_seed(5))
    validation = model.validate(check, arm_at(0.4).fk(check), context=0.4)
    assert float(validation.position_mm.max()) < 1e-7
    path = model.save(tmp_path / "context.pt")
    loaded = CompositeIK.load(path)
    assert loaded.contexts == 1
    targets = arm_at(0.4).fk(check[:10])
    assert torch.equal(loaded.solve(targets, context=0.4).joints,
                       model.solve(targets, context=0.4).joints)  # fmt: skip
    rigid = CompositeIK.fit(joints[:27], F[:27], F_I[:27], 3)
    with pytest.raises(ValueError, match="holds a model of 1 context input"):
        rigid.load_state_dict(model.state_dict())


def test_update_with_context_equals_one_fit() -> None:
    joints, F, F_I, context = movements()
    head, tail = context != 1.0, context == 1.0  # the update brings a context value between
    options = {"basis": "fourier", "degree": 1, "context_degree": 2}
    whole = CompositeIK.fit(joints, F, F_I, 3, context=context, **options)
    grown = CompositeIK.fit(joints[head], F[head], F_I[head], 3, context=context[head], **options)
    grown.update(joints[tail], F[tail], F_I[tail], context=context[tail])
    check = arm_at(0.7).random_joints(30, torch.Generator().manual_seed(7))
    difference = grown.forward_frames(check, context=0.7) - whole.forward_frames(check, 0.7)
    assert float(difference.abs().max()) < 1e-10


def arm_at_two(c1: float, c2: float) -> Robot:
    """``arm_at(c1)`` whose tool also stretches with ``c2``: p = 2 context axes."""
    rows = arm_at(c1).dh.rows.clone()
    rows[5, 2] += 0.02 * c2
    return Robot.from_dh(rows, arm_at(0.0).joint_ranges)


@pytest.fixture(scope="module")
def model_two() -> CompositeIK:
    grid = plan.paired_grid(arm_at(0.0).joint_ranges, 4, 3)  # more movements than functions
    rows = []
    for c1 in (0.0, 0.75, 1.5):
        for c2 in (-1.0, 1.0):
            F, F_I = VirtualSplit(arm_at_two(c1, c2), 3).measure(grid)
            context = torch.tensor([c1, c2], dtype=torch.float64).expand(grid.shape[0], 2)
            rows.append((grid, F, F_I, context))
    joints, F, F_I, context = (torch.cat(column) for column in zip(*rows, strict=True))
    return CompositeIK.fit(joints, F, F_I, 3, context=context)


def test_two_context_inputs_through_fit_and_solve(model_two: CompositeIK) -> None:
    # Each context axis gets its own degree: quadratic in c1 and linear in c2 for robot A,
    # linear in both for robot B.
    labels = [r.label for r in model_two.fit_reports]
    assert labels == [
        "fourier degree 1, context degree (2, 1)",
        "fourier degree 1, context degree 1",
    ]
    assert model_two.contexts == 2
    check = arm_at(0.0).random_joints(20, torch.Generator().manual_seed(8))
    truth = arm_at_two(0.6, 0.3)
    result = model_two.solve(truth.fk(check), context=torch.tensor([0.6, 0.3], dtype=torch.float64))
    assert bool(result.converged.all())
    error = (truth.fk(result.joints) - truth.fk(check))[:, :3, 3].norm(dim=-1)
    assert float(error.max()) < 1e-12
    with pytest.raises(ValueError, match=re.escape("context: expected one of (2,), (20, 2)")):
        model_two.solve(truth.fk(check), context=0.6)  # one value for two inputs


def test_a_paths_context_for_all_is_not_read_per_target(model_two: CompositeIK) -> None:
    """A path of 2 targets with ``(p,)`` context, p = 2: one value for both targets, as
    :meth:`solve` reads it (it was read as one value per target: ``0.6`` for the first, and
    refused)."""
    truth = arm_at_two(0.6, 0.3)
    context = torch.tensor([0.6, 0.3], dtype=torch.float64)
    joints = torch.tensor([-1.6, -2.8, 0.3, -0.5, -0.7, -0.4], dtype=torch.float64)
    path = joints + torch.tensor([[0.0], [0.1]], dtype=torch.float64)  # (2, 6)
    targets = truth.fk(path)
    solved = model_two.solve_path(targets, path[0], context=context)
    x = path[0]
    for i in range(2):
        alone = model_two.solve(targets[i], initial=x, context=context)
        assert torch.equal(solved.result.joints[i], alone.joints)
        x = alone.joints
    assert float((solved.result.joints - path).abs().max()) < 1e-9
    per_target = model_two.solve_path(targets, path[0], context=context.expand(2, 2))
    assert torch.equal(per_target.result.joints, solved.result.joints)
    with pytest.raises(ValueError, match=re.escape("context: expected one of (2,), (2, 2)")):
        model_two.solve_path(targets, path[0], context=0.6)  # one value for two inputs


def test_the_models_kept_per_context_follow_the_settings_and_stay_right() -> None:
    joints, F, F_I, context = movements()
    model = CompositeIK.fit(joints, F, F_I, 3, context=context)
    targets = arm_at(0.9).fk(arm_at(0.9).random_joints(8, torch.Generator().manual_seed(9)))
    before = model.solve(targets, context=0.9)
    model.max_iterations = 1
    limited = model.solve(targets, context=0.9)
    assert int(limited.iterations.max()) <= model.starts  # one iteration per start
    assert not bool(limited.converged.all())
    model.max_iterations = 100

    # More context values than are kept: the least recently used are dropped (0.9, asked
    # between the others, stays), and the answers do not change.
    def at(c: float) -> object:
        return model._contexts().at(torch.tensor([c], dtype=torch.float64))

    kept, oldest = at(0.9), at(0.0)
    for c in torch.linspace(0.0, 1.5, 20).tolist():
        model.solve(targets[:1], context=c)
        model.solve(targets[:1], context=0.9)
    assert at(0.9) is kept
    assert at(0.0) is not oldest  # dropped and built again
    assert torch.equal(model.solve(targets, context=0.9).joints, before.joints)


def test_a_given_context_degree_is_kept_and_checked() -> None:
    joints, F, F_I, context = movements()
    model = CompositeIK.fit(joints, F, F_I, 3, context=context, context_degree=3)
    # The grid's Lagrange basis (its context nodes the measured values) cannot honour it.
    for report in model.fit_reports:
        assert report.label.endswith("context degree 3")
        assert not any(c.label.startswith("lagrange") for c in report.candidates)
    with pytest.raises(TypeError, match="context_degree: expected an int or 1 of them, got float"):
        CompositeIK.fit(joints, F, F_I, 3, context=context, context_degree=2.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"context_degree: expected an int >= 1 or 1 of them"):
        CompositeIK.fit(joints, F, F_I, 3, context=context, context_degree=[1, 2])
