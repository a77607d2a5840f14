"""Solving a path of targets one after another, each from the last answer, with the steps
kept continuous: a step larger than ``max_step`` is solved again through targets between the
two poses (continuation), and flagged where it stays larger.

A warm start converges to the solution whose basin holds the last answer; where the path
passes near a fold of the arm's reach (or, on a revolute joint over a full turn, where the
range ends: the arm cannot pass through its limit), that basin can hold a far solution. Sub-
steps follow the branch the arm is on; a step still larger is what the arm must really move
(or a branch that ends), and ``jumped`` says so.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from torch_psom._checks import check_like, check_tensor
from torch_psom.ik.results import IKResult
from torch_psom.pose import interpolate_frames

# The model's solve and its learned forward kinematics, as the methods of
# :class:`~torch_psom.ik.learned.LearnedIK` take them.
Solve = Callable[..., IKResult]
Frames = Callable[[Tensor, "float | Tensor | None"], Tensor]

# A step too large is solved again through 2, 4, ... up to this many targets between.
MAX_SUBSTEPS = 16


@dataclass
class PathResult:
    """A path solved target by target.

    Attributes:
        result: the :class:`~torch_psom.ik.results.IKResult` of each target, ``(T, ...)``.
        steps: ``(T,)`` the largest joint change of each answer from the one before (the
            first: from ``initial``), radians (metres for prismatic joints).
        jumped: ``(T,)`` bool: ``steps > max_step`` even through targets between.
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
    dof: int,
) -> PathResult:
    """Solve ``targets (T, 4, 4)`` in order from ``initial (n,)`` (``n = dof``), each from the
    last answer with the model's ``solve``, the targets between two poses from its
    ``forward_frames`` (see :meth:`~torch_psom.ik.learned.LearnedIK.solve_path`)."""
    check_tensor("targets", targets, (None, 4, 4))
    check_tensor("initial", initial, (dof,))
    check_like("initial", initial, targets, "targets")
    if isinstance(max_step, bool) or not isinstance(max_step, (int, float)) or not max_step > 0:
        raise ValueError(f"max_step: expected a positive number, got {max_step!r}")
    per_target = (
        isinstance(context, Tensor) and context.ndim >= 1 and context.shape[0] == len(targets)
    )
    answers: list[IKResult] = []
    steps: list[float] = []
    x = initial
    for i, target in enumerate(targets):
        value = context[i] if per_target else context  # type: ignore[index]
        answer = solve(target[None], initial=x[None], context=value)
        step = _step(answer, x)
        count = 2
        while step > max_step and count <= MAX_SUBSTEPS:
            through = _through(solve, forward_frames, x, target, count, value)
            if through is not None and _step(through, x) < step:
                answer, step = through, _step(through, x)
            count *= 2
        answers.append(answer)
        steps.append(step)
        x = answer.joints[0]
    moved = targets.new_tensor(steps)
    return PathResult(IKResult.cat(answers), moved, moved > max_step, float(max_step))


def _step(answer: IKResult, x: Tensor) -> float:
    """The largest joint change of a batch-of-one ``answer`` from ``x (n,)``."""
    return float((answer.joints[0] - x).abs().max())


def _through(
    solve: Solve,
    forward_frames: Frames,
    x: Tensor,
    target: Tensor,
    count: int,
    context: float | Tensor | None,
) -> IKResult | None:
    """``target`` solved from ``x (n,)`` through ``count - 1`` targets between the model's
    pose at ``x`` and it, each from the last: the last answer (a batch of one), or None where
    a sub-step was not reached."""
    here = forward_frames(x, context)
    fractions = torch.arange(1, count + 1, dtype=target.dtype, device=target.device) / count
    answer = None
    for sub in interpolate_frames(here, target, fractions):
        answer = solve(sub[None], initial=x[None], context=context)
        if not bool(answer.converged[0]):
            return None
        x = answer.joints[0]
    return answer
