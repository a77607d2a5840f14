"""Solving a path of targets one after another, each from the last answer, with the steps
kept continuous: a step larger than ``max_step`` is followed through the poses between the two
(continuation), and flagged where the arm would have to jump.

A warm start converges to the solution whose basin holds the last answer; where the path
passes near a fold of the arm's reach (or, on a revolute joint over a full turn, where the
range ends: the arm cannot pass through its limit), that basin can hold a far solution. Sub-
steps follow the branch the arm is on. A step larger than ``max_step`` is then one of two
things. A long continuous step: the path itself moves that far between two targets, and a
sub-step shrinks as its part of the way is halved, so the step is kept as soon as its
sub-steps are within ``max_step``. Or a jump: a sub-step stays large however short its part
of the way (a joint turning back from its range limit, a branch that ends at a fold); the arm
must move that far at once, and ``jumped`` says so.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from torch_psom._checks import check_like, check_tensor
from torch_psom.ik.context import check_context
from torch_psom.ik.results import IKResult
from torch_psom.pose import interpolate_frames

# The model's solve and its learned forward kinematics, as the methods of
# :class:`~torch_psom.ik.learned.LearnedIK` take them.
Solve = Callable[..., IKResult]
Frames = Callable[[Tensor, "float | Tensor | None"], Tensor]

# A step too large is followed through the poses between, its sub-steps too large halved
# again, down to this fraction of the way.
MAX_SUBSTEPS = 16
# A joint's sub-step halves with its interval where the joint moves continuously (about
# 1/sqrt(2) where it turns at a fold) and stays where it jumps.
SHRINK = 0.75


@dataclass
class PathResult:
    """A path solved target by target.

    Attributes:
        result: the :class:`~torch_psom.ik.results.IKResult` of each target, ``(T, ...)``.
        steps: ``(T,)`` the largest joint change of each answer from the one before (the
            first: from ``initial``), radians (metres for prismatic joints).
        jumped: ``(T,)`` bool: the arm cannot follow the poses between the answer before and
            this one in sub-steps within ``max_step``: a sub-step stays larger down to 1/16 of
            the way, where it did not shrink as its part of the way was halved. A step above
            ``max_step`` that is not ``jumped`` is a long continuous one, the path's own: the
            targets are that far apart. A step whose poses between the model does not reach
            is ``jumped`` too.
        max_step: the largest step asked for.
    """

    result: IKResult
    steps: Tensor
    jumped: Tensor
    max_step: float


def solve_path(
    solve: Solve,
    forward_frames: Frames,
    targets: Tensor,
    initial: Tensor,
    max_step: float,
    context: float | Tensor | None,
    context_ranges: Tensor,
    dof: int,
) -> PathResult:
    """Solve ``targets (T, 4, 4)`` in order from ``initial (n,)`` (``n = dof``), each from the
    last answer with the model's ``solve``, the poses between two from its ``forward_frames``,
    at ``context`` as ``solve`` takes it for ``T`` targets (``(p,)``: one value for all, also
    where ``T = p``), checked against the model's ``context_ranges (p, 2)``; see
    :meth:`~torch_psom.ik.learned.LearnedIK.solve_path`."""
    check_tensor("targets", targets, (None, 4, 4))
    check_tensor("initial", initial, (dof,))
    check_like("initial", initial, targets, "targets")
    if isinstance(max_step, bool) or not isinstance(max_step, (int, float)) or not max_step > 0:
        raise ValueError(f"max_step: expected a positive number, got {max_step!r}")
    # (T, p), one row per target: (p,) is one value for all, whatever T is.
    values = check_context(context, (len(targets),), context_ranges, context_ranges)
    answers: list[IKResult] = []
    jumps: list[bool] = []
    x = initial
    for i, target in enumerate(targets):
        value = None if values is None else values[i]
        answer, jumped = _reach(solve, forward_frames, x, target, float(max_step), value)
        answers.append(answer)
        jumps.append(jumped)
        x = answer.joints[0]
    result = IKResult.cat(answers)
    before = torch.cat([initial[None], result.joints[:-1]])  # (T, n)
    steps = (result.joints - before).abs().amax(-1)  # (T,)
    return PathResult(result, steps, torch.tensor(jumps, device=steps.device), float(max_step))


def _reach(
    solve: Solve,
    forward_frames: Frames,
    x: Tensor,
    target: Tensor,
    max_step: float,
    context: Tensor | None,
) -> tuple[IKResult, bool]:
    """``target`` solved from ``x (n,)`` and whether it jumped: a step within ``max_step`` as
    it is, a larger one followed through the poses between (:func:`_follow`); where that
    jumps too (or a pose between is not reached), the answer of the smaller step."""
    direct = solve(target[None], initial=x[None], context=context)
    change = (direct.joints[0] - x).abs()  # (n,)
    if float(change.max()) <= max_step:
        return direct, False
    followed = _follow(solve, forward_frames, x, target, max_step, context, change)
    if followed is None:
        return direct, True
    answer, jumped = followed
    if jumped and _step(direct, x) < _step(answer, x):
        return direct, True
    return answer, jumped


def _step(answer: IKResult, x: Tensor) -> float:
    """The largest joint change of a batch-of-one ``answer`` from ``x (n,)``."""
    return float((answer.joints[0] - x).abs().max())


def _follow(
    solve: Solve,
    forward_frames: Frames,
    x: Tensor,
    target: Tensor,
    max_step: float,
    context: Tensor | None,
    change: Tensor,
) -> tuple[IKResult, bool] | None:
    """``target`` reached from ``x (n,)`` through the poses between the model's pose at ``x``
    and it, each from the last, where the direct step changed the joints by ``change (n,)``:
    a sub-step larger than ``max_step`` is tried again through the pose halfway, down to
    ``1 / MAX_SUBSTEPS`` of the way. There, one still larger is a jump unless each joint's
    change shrank to at most ``SHRINK`` of that of the try it halves. The last answer (a batch
    of one) and whether it jumped, or None where a pose between was not reached."""
    fractions = torch.arange(1, MAX_SUBSTEPS + 1, dtype=target.dtype, device=target.device)
    poses = interpolate_frames(forward_frames(x, context), target, fractions / MAX_SUBSTEPS)
    # The ends still to reach, in 1 / MAX_SUBSTEPS of the way, the next last, each with the
    # joint change (n,) of the try its interval halves.
    ends = [(MAX_SUBSTEPS, change), (MAX_SUBSTEPS // 2, change)]
    at, jumped = 0, False
    while True:
        end, halved = ends.pop()
        answer = solve(poses[end - 1][None], initial=x[None], context=context)
        if not bool(answer.converged[0]):
            return None
        change = (answer.joints[0] - x).abs()  # (n,)
        if float(change.max()) > max_step and end - at > 1:
            ends += [(end, change), ((at + end) // 2, change)]
            continue
        jumped |= bool(((change > max_step) & (change > SHRINK * halved)).any())
        if not ends:
            return answer, jumped
        at, x = end, answer.joints[0]
