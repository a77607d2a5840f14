"""The relation a solve minimises: ``N_1 ... N_c = T N_(c+1)`` (Eq. 4), or ``N_1 ... N_c = T``.

A :class:`~torch_psom.ik.models.CompositeIK` cuts the arm into ``c + 1`` virtual robots: the
first PSOM maps joints ``1..k_1`` to ``F_I1``, each middle one ``k_j+1..k_(j+1)`` to
``F_Ij^-1 F_I(j+1)``, the last ``k_c+1..n`` to ``F^-1 F_Ic``, so a target ``T`` is reached where
the composed left side equals the last PSOM's poses moved by ``T`` (``c = 1``: the paper's
``NA = T NB``). A :class:`~torch_psom.ik.models.ClassicIK` has nothing on the right: ``N_1 = T``.
:class:`Relation` holds what a solve reads of the model (the PSOMs, their joints, the pose
weights and the learned ranges) as a tuple that compiled graphs take as an input (reading its
tensors only), and evaluates both sides, their Jacobian and the model's end frame.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from torch_psom.pose import (
    POSE_DIM,
    compose_vectors,
    invert_frames,
    pose_frames,
    pose_vectors,
    pose_weights,
    rotate_vectors,
)
from torch_psom.psom import PSOM, Terms


class Part(NamedTuple):
    """One PSOM of the relation: the module, the joints it takes (``columns`` of ``x``), a
    contiguous copy of its reference vectors' pose components ``(P_1, ..., P_m, 9)`` and its
    design matrix's constants (:attr:`PSOM.terms <torch_psom.psom.PSOM.terms>`). Solves
    evaluate it through ``terms`` and ``weights`` only: compiled graphs, which take the
    relation as an input, then guard its tensors, not the module (the set-up code reads
    ``psom``)."""

    psom: PSOM
    columns: slice
    weights: Tensor
    terms: Terms


class Poses(NamedTuple):
    """The relation's two sides at joints ``x (b, n)`` for targets ``(b, 4, 4)``: the pose
    vectors ``left, right (b, 9)`` whose weighted difference is the residual, ``d(left -
    right)/dx`` with rows scaled by the weights' roots ``(b, 9, n)`` (None if not asked), and
    the last PSOM's pose vector before the target moves it ``(b, 9)`` (None without a right
    side)."""

    left: Tensor
    right: Tensor
    jacobian: Tensor | None
    end: Tensor | None


class Relation(NamedTuple):
    """``N_1 ... N_c = T N_(c+1)`` (``right``) or ``N_1 ... N_c = T``.

    Attributes:
        parts: the PSOMs in joint order (:class:`Part`).
        root_p: ``(9,)`` square roots of the pose components' weights
            (:func:`~torch_psom.pose.pose_weights`).
        lower, upper: ``(n,)`` the learned ranges of the joints.
        right: whether the last part is on the right-hand side (moved by the target).

    Pure tensor code throughout: compiled solves run it.
    """

    parts: tuple[Part, ...]
    root_p: Tensor
    lower: Tensor
    upper: Tensor
    right: bool

    @property
    def left_parts(self) -> int:
        """How many parts compose the left-hand side."""
        return len(self.parts) - 1 if self.right else len(self.parts)

    def outputs(self, x: Tensor, jacobian: bool, context: Tensor | None = None) -> list[Tensor]:
        """Each part's pose vector at joints ``x (b, n)`` and, with ``jacobian``, its
        derivatives along its joints: ``(b, 1 + m_j, 9)`` or ``(b, 1, 9)`` per part.
        ``context (b, p)``: the values of context axes the parts take after their joints
        (values only, not with ``jacobian``)."""
        return [p.terms.evaluate(part_inputs(x, p.columns, context), p.weights, jacobian)
                for p in self.parts]  # fmt: skip

    def compose(self, outs: Sequence[Tensor]) -> tuple[Tensor, Tensor | None]:
        """The left side ``N_1 ... N_c`` from the parts' :meth:`outputs`: its pose vector
        ``(b, 9)`` and, where the outputs carry derivatives, those along the left side's
        joints ``(b, n_left, 9)``."""
        jacobian = outs[0].shape[1] > 1
        left = outs[0][:, 0]
        slopes = [outs[0][:, 1:]] if jacobian else []
        for out in outs[1 : self.left_parts]:  # N_1 ... N_c, composed left to right
            before = torch.cat(slopes, 1) if jacobian else None
            left, d_before, d_part = compose_vectors(
                left, out[:, 0], before, out[:, 1:] if jacobian else None
            )
            slopes = [d for d in (d_before, d_part) if d is not None]  # none without jacobian
        return left, torch.cat(slopes, 1) if jacobian else None

    def poses(self, x: Tensor, targets: Tensor, jacobian: bool) -> Poses:
        """Both sides at joints ``x (b, n)`` for ``targets (b, 4, 4)`` (see :class:`Poses`)."""
        outs = self.outputs(x, jacobian)  # (b, 1 + m_j, 9) each
        left, slopes = self.compose(outs)
        root_p = self.root_p[:, None]  # (9, 1): scales the Jacobian's rows
        if not self.right:
            J = slopes.mT * root_p if slopes is not None else None
            return Poses(left, pose_vectors(targets), J, None)
        # The last PSOM moved by the target, value and derivative channels at once: the
        # rotation turns every 3-vector of a pose vector, the translation only the value's.
        end = outs[-1]
        moved = rotate_vectors(targets[:, None, :3, :3], end)  # (b, 1 + m, 9)
        right = moved[:, 0] + torch.nn.functional.pad(targets[:, :3, 3], (0, 6))
        J = None
        if slopes is not None:
            J = torch.cat([slopes, -moved[:, 1:]], 1).mT * root_p
        return Poses(left, right, J, end[:, 0])

    def residual(self, x: Tensor, targets: Tensor) -> tuple[Tensor, Tensor]:
        """The weighted residual ``(b, 9)`` at ``x (b, n)`` for ``targets (b, 4, 4)`` and its
        Jacobian ``(b, 9, n)``."""
        left, right, J, _ = self.poses(x, targets, True)
        return self.root_p * (left - right), J  # type: ignore[return-value]

    def frame(self, left: Tensor, end: Tensor | None) -> Tensor:
        """The model's end frame ``(b, 4, 4)`` from the left side's pose vector and the last
        PSOM's (:class:`Poses`): ``N_1 ... N_c N_(c+1)^-1``, rotations orthonormalised."""
        model = pose_frames(left)
        return model if end is None else model @ invert_frames(pose_frames(end))

    def end_frames(self, x: Tensor, context: Tensor | None = None) -> Tensor:
        """The learned forward kinematics: the model's end frame ``(b, 4, 4)`` at joints
        ``x (b, n)`` (and context values ``(b, p)``)."""
        outs = self.outputs(x, False, context)
        left, _ = self.compose(outs)
        return self.frame(left, outs[-1][:, 0] if self.right else None)

    def part_frames(self, x: Tensor, context: Tensor | None = None) -> list[Tensor]:
        """Each PSOM's output as a frame ``(b, 4, 4)`` (rotation orthonormalised)."""
        return [pose_frames(out[:, 0]) for out in self.outputs(x, False, context)]


def part_inputs(joints: Tensor, columns: slice, context: Tensor | None) -> Tensor:
    """A PSOM's inputs: its joints ``joints[:, columns] (M, m)``, then the context ``(M, p)``
    if any."""
    own = joints[:, columns]
    return own if context is None else torch.cat([own, context], -1)


def columns(psoms: Sequence[PSOM], contexts: int) -> list[slice]:
    """The joints of each PSOM, whose last ``contexts`` axes are context inputs."""
    sizes = [p.dim - contexts for p in psoms]
    starts = [0, *itertools.accumulate(sizes)]
    return [slice(a, a + m) for a, m in zip(starts, sizes, strict=False)]


def build(psoms: Sequence[PSOM], contexts: int, position_weight: float, right: bool) -> Relation:
    """The relation of PSOMs in joint order (the last ``contexts`` axes of each are context
    inputs, outside the relation's joints), weighing position by ``position_weight``."""
    ref = psoms[0].weights
    parts = tuple(
        Part(p, c, p.weights[..., :POSE_DIM].contiguous(), p.terms)
        for p, c in zip(psoms, columns(psoms, contexts), strict=True)
    )
    bounds = [[b[: p.dim - contexts] for b in p.bounds()] for p in psoms]
    lower = torch.cat([b[0] for b in bounds])
    upper = torch.cat([b[1] for b in bounds])
    p = pose_weights(position_weight, dtype=ref.dtype, device=ref.device)
    return Relation(parts, p.sqrt(), lower, upper, right)


def virtual_outputs(F: Tensor, F_I: Tensor) -> list[Tensor]:
    """What each virtual robot of a split outputs, from measured end frames ``F (M, 4, 4)`` and
    cut-point frames ``F_I (M, c, 4, 4)``: ``F_I1``, ``F_Ij^-1 F_I(j+1)``, ..., ``F^-1 F_Ic``."""
    outs = [F_I[:, 0]]
    outs += [invert_frames(F_I[:, j]) @ F_I[:, j + 1] for j in range(F_I.shape[1] - 1)]
    outs.append(invert_frames(F) @ F_I[:, -1])
    return outs


def product_points(psoms: Sequence[PSOM]) -> Tensor:
    """The joints of every combination of the PSOMs' anchors, first PSOM slowest:
    ``(A_1 ... A_k, m_1 + ... + m_k)``."""
    points = psoms[0].anchor_points()
    for p in psoms[1:]:
        more = p.anchor_points()
        points = torch.cat(
            [points.repeat_interleave(more.shape[0], 0), more.repeat(points.shape[0], 1)], 1
        )
    return points


def composed_vectors(psoms: Sequence[PSOM], points: Sequence[Tensor]) -> Tensor:
    """The pose vectors of ``N_1 ... N_k`` over every combination of the points ``(S_j, m_j)``
    of each PSOM, first PSOM slowest: ``(S_1 ... S_k, 9)``."""
    out = psoms[0](points[0])[:, :POSE_DIM]
    for p, s in zip(psoms[1:], points[1:], strict=True):
        more = p(s)[:, :POSE_DIM]
        out = compose_vectors(
            out.repeat_interleave(more.shape[0], 0), more.repeat(out.shape[0], 1)
        )[0]
    return out
