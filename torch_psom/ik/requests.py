"""A solve's arguments checked and put in the model's own terms: the targets flattened and
moved into the frames the chain was learned in (the first session's), the starts and postures
per target, the context values, in the model's dtype and on its device."""

from __future__ import annotations

from typing import NamedTuple

from torch import Tensor

from torch_psom._batch import flatten_batch
from torch_psom._checks import check_like, check_tensor
from torch_psom.ik.chain import LatentChain
from torch_psom.ik.context import check_context
from torch_psom.ik.driver import target_joints
from torch_psom.ik.sessions import session_frames
from torch_psom.pose import invert_frames


class Request(NamedTuple):
    """What :meth:`~torch_psom.ik.learned.LearnedIK.solve` was asked, checked.

    Attributes:
        targets: ``(N, 4, 4)`` the targets in the chain's own frames (the first session's).
        given: ``(N, 4, 4)`` the targets as given (in ``session``'s frames).
        batch: the targets' batch dims (``N`` their product).
        context: ``(N, p)`` the context values, or None.
        placed: the base and tool frames ``(N, 4, 4)`` of the session asked for, or None.
        begin: ``(N, n)`` where each solve starts (``initial``, else ``posture``), or None.
        weighted: ``(posture (N, n), weight)``, the solution preferred, or None.
        joints: the joints given by name (``initial``, ``posture``: ``(N, n)``), whose values
            (finite, in the learned ranges) are checked where they are solved
            (:func:`~torch_psom.ik.driver.check_joints`: a compiled solve checks in its graph).
    """

    targets: Tensor
    given: Tensor
    batch: tuple[int, ...]
    context: Tensor | None
    placed: tuple[Tensor, Tensor] | None
    begin: Tensor | None
    weighted: tuple[Tensor, float] | None
    joints: dict[str, Tensor]


def solve_request(
    targets: Tensor,
    initial: Tensor | None,
    posture: Tensor | None,
    posture_weight: float,
    context: float | Tensor | None,
    session: int | None,
    *,
    ref: Tensor,
    n: int,
    context_ranges: Tensor,
    chain: LatentChain | None,
) -> Request:
    """The :class:`Request` of a solve's arguments (as
    :meth:`~torch_psom.ik.learned.LearnedIK.solve` takes them) for a model of ``n`` joints
    whose buffers are like ``ref``, of learned ``context_ranges (p, 2)`` and ``chain``. The
    targets' finiteness and rotations, and whether the joints given are finite and lie in the
    learned ranges, are checked where they are solved (eager or compiled).

    Raises:
        ValueError: bad shapes, a non-positive ``posture_weight``, context outside its ranges,
            a session the model did not learn.
        TypeError: dtype or device unlike the model's.
    """
    check_tensor("targets", targets, ("...", 4, 4), finite=False)
    flat, batch = flatten_batch(targets, 2)
    check_like("targets", flat, ref, "the model's buffers")
    joints = {
        name: target_joints(name, value, batch, n, ref)
        for name, value in (("initial", initial), ("posture", posture))
        if value is not None
    }
    if not (isinstance(posture_weight, (int, float)) and posture_weight > 0):
        raise ValueError(f"posture_weight: expected a positive number, got {posture_weight!r}")
    values = check_context(context, batch, context_ranges, ref)  # (N, p) or None
    placed = session_frames(chain, session, flat.shape[0], ref)
    moved = flat if placed is None else invert_frames(placed[0]) @ flat @ invert_frames(placed[1])
    # A redundant arm's solutions come in families: from initial, seek its nearest. A 6-joint
    # arm's are isolated: the solver's steps (damped least squares) keep to the one whose basin
    # holds the start, so no regulariser is needed.
    prefer = joints.get("posture", joints.get("initial") if n > 6 else None)
    begin = joints.get("initial", joints.get("posture"))  # a posture is a start too
    weighted = None if prefer is None else (prefer, float(posture_weight))
    return Request(moved, flat, batch, values, placed, begin, weighted, joints)
