"""What a solve and a validation return: :class:`IKStatus`, :class:`IKResult`,
:class:`Validation`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from enum import IntEnum

import torch
from torch import Tensor

from torch_psom._batch import unflatten_batch
from torch_psom.ik.stats import Errors, Stats
from torch_psom.pose import frame_errors


class IKStatus(IntEnum):
    """Why a target's solve ended (``IKResult.status`` holds these as ``long``)."""

    CONVERGED = 0  # the model reaches the target (residual within IKResult.tolerance)
    STALLED = 1  # a stationary point above the tolerance that no further start escaped
    ITERATION_LIMIT = 2  # the best start ran out of iterations above the tolerance
    # Farther from every pair of stored poses than 1.25 times the distance within which they
    # come to the model's poses (measured at the anchor cells' centres and the joint limits):
    # judged out of reach without further starts, not proven (see criteria.cover).
    BEYOND_COVER = 3
    UNREACHABLE = 3  # the name of BEYOND_COVER before it said what it is; kept for old code
    OUT_OF_RANGE = 4  # the closest solution found presses on the learned ranges: the target
    # needs joints outside them, or (rarely) lies in a basin no start reached
    UNFIT = 5  # the model reaches the target, but its own fit says it is not the arm (a
    # residual at its movements no rigid chain of its joints leaves), kept with
    # unexplained="keep": never converged


@dataclass
class IKResult:
    """Solutions for targets of leading shape ``(...)``.

    Attributes:
        joints: ``(..., n)`` joint values (radians; metres for prismatic joints), inside the
            learned ranges.
        converged: ``(...)`` bool: the learned model reaches the target, its residual within
            ``tolerance``, and its fit did not say it is not the arm (``UNFIT``). It says
            nothing of how far the model is from the real arm: that is
            :meth:`~torch_psom.ik.learned.LearnedIK.validate`'s measure.
        status: ``(...)`` long, an :class:`IKStatus` per target.
        position_mm: ``(...)`` distance between the model's end frame at ``joints`` and the
            target (mm), as pytorch-kinematics' ``err_pos``.
        orientation_deg: ``(...)`` rotation angle between them (degrees), as its ``err_rot``.
        residual: ``(...)`` weighted pose-vector distance left, ``sqrt(sum p_j r_j^2)`` (metres
            for position, unitless rotation entries).
        tolerance: ``(...)`` the residual below which ``converged`` is True for each target.
        iterations: ``(...)`` long, solver iterations used, summed over the starts tried
            (and, for a target whose compiled first start
            (:meth:`~torch_psom.ik.learned.LearnedIK.compile_solver`) ran out of its fixed
            count, that start's too: the eager solve starts it again).
        restarted: ``(...)`` bool: the first start left the target unreached and further
            starts were tried.
    """

    joints: Tensor
    converged: Tensor
    status: Tensor
    position_mm: Tensor
    orientation_deg: Tensor
    residual: Tensor
    tolerance: Tensor
    iterations: Tensor
    restarted: Tensor

    def measured(self, reached: Tensor, targets: Tensor) -> IKResult:
        """This result with its errors those of ``reached (..., 4, 4)`` (the model's end frame
        at :attr:`joints` as another frame measures it: a session's) against ``targets``."""
        position_mm, orientation_deg = frame_errors(reached, targets)
        return dataclasses.replace(self, position_mm=position_mm, orientation_deg=orientation_deg)

    def unfit(self) -> IKResult:
        """This result from a model whose fit says it is not the arm: the targets it reaches
        not converged, status ``UNFIT``."""
        reached = self.status == int(IKStatus.CONVERGED)
        return dataclasses.replace(
            self,
            converged=torch.zeros_like(self.converged),
            status=torch.where(reached, int(IKStatus.UNFIT), self.status),
        )

    def rows(self, index: Tensor) -> IKResult:
        """The results of the targets ``index (r,)`` of a flat ``(B, ...)`` result."""
        return IKResult(*(getattr(self, f.name)[index] for f in fields(self)))

    def put(self, index: Tensor, other: IKResult) -> IKResult:
        """This flat result with the targets ``index (r,)`` replaced by ``other``'s."""
        return IKResult(
            *(
                getattr(self, f.name).index_put((index,), getattr(other, f.name))
                for f in fields(self)
            )
        )

    def reshaped(self, batch: tuple[int, ...]) -> IKResult:
        """A flat ``(B, ...)`` result with its leading dimension unflattened to ``batch``."""
        if batch == (self.joints.shape[0],):  # already so (and a solve's latency counts)
            return self
        return IKResult(*(unflatten_batch(getattr(self, f.name), batch) for f in fields(self)))

    @staticmethod
    def cat(parts: list[IKResult], order: Tensor | None = None) -> IKResult:
        """Flat results one after another, then (``order (B,)``, if given) rows taken in that
        order."""
        out = [torch.cat([getattr(p, f.name) for p in parts]) for f in fields(IKResult)]
        return IKResult(*(t if order is None else t[order] for t in out))


@dataclass
class Validation(Errors):
    """The learned forward map against measured movements
    (:meth:`~torch_psom.ik.learned.LearnedIK.validate`).

    Attributes:
        position_mm: ``(M,)`` distance between the model's end frame and the measured ``F``.
        orientation_deg: ``(M,)`` rotation angle between them.
        parts: per virtual robot, ``(position_mm (M,), orientation_deg (M,))`` of its output
            against the measured one, when the frames ``F_I`` were given; else empty.
        outside: ``(k,)`` long, the movements outside the learned ranges, not judged (their
            errors NaN, left out of the statistics).
    """

    position_mm: Tensor
    orientation_deg: Tensor
    parts: list[tuple[Tensor, Tensor]]
    outside: Tensor

    def summary(self) -> str:
        """The statistics as text, one line each."""
        judged = self.position_mm.shape[0] - self.outside.numel()
        lines = [
            f"{judged} movements, end frame: position (mm) {self.position}",
            f"{'':>{len(str(judged)) + 22}}orientation (deg) {self.orientation}",
        ]
        for j, (position, orientation) in enumerate(self.parts):
            p, o = Stats.of(position), Stats.of(orientation)
            lines.append(
                f"virtual robot {j + 1}: position (mm) mean {p.mean:.3g}, max {p.max:.3g}; "
                f"orientation (deg) mean {o.mean:.3g}, max {o.max:.3g}"
            )
        if self.outside.numel():
            lines.append(
                f"{self.outside.numel()} movement(s) outside the learned ranges: not judged"
            )
        return "\n".join(lines)
