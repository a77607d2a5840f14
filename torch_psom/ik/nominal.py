"""A nominal model (a URDF's or DH table's arm) against a log of the probe in the tracker's
frame: :func:`register` fits ``frames(J) = B nominal(A J) T`` (``B`` the robot's base in the
tracker's frame, ``T`` the probe in the flange's, ``A`` how the joints are read against the
nominal's convention: as the nominal's, one joint's sense reversed, or a joint read against the
horizon as a FANUC's J3 is, the one of these that fits best); :func:`nominal_start` turns the
registered nominal into the rigid chain a fit from it starts from, with the prior that holds it
there. The :class:`Placement` answers in the robot's frames: targets given in the base frame,
for another tool.

Any nominal model with the :class:`Nominal` methods does (:class:`torch_psom.robot.Robot` has
them): this module, on the learner's side, imports none.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from torch_psom._checks import check_frames, check_tensor
from torch_psom.ik.chain_fit import Start
from torch_psom.ik.rigid import RigidChain, moved_links
from torch_psom.ik.sessions import hand_eye
from torch_psom.pose import (
    POSITION_WEIGHT,
    frame_errors,
    invert_frames,
    pose_vectors,
    pose_weights,
)
from torch_psom.solve import default_tolerances, levenberg_marquardt, rounding_floor

# A reading convention other than the nominal's is named where it fits this many times better.
BETTER = 10.0
# Consecutive nominal axes less than this sine apart are compared as parallel (their DH normal
# through the previous foot, in both chains): a small tilt of the learned pair is then a tilt.
NOT_PARALLEL = 0.1
# The prior of a fit from a nominal model (fit(..., nominal=)): each link frame of the arm is
# taken to differ from the nominal's by about this much (one sigma, per axis), against
# movements measured to SENSOR_MM and SENSOR_DEG.
LINK_MM, LINK_DEG = 1.0, 0.1
SENSOR_MM, SENSOR_DEG = 0.001, 0.0001


class Nominal(Protocol):
    """What :func:`register`, a fit from a nominal model and :func:`~torch_psom.ik.changes.
    what_changed` read of one (as :class:`torch_psom.robot.Robot` gives it)."""

    name: str
    joint_names: list[str]
    joint_types: list[str]
    joint_ranges: Tensor

    @property
    def dof(self) -> int:
        """``n``."""

    def fk(self, joints: Tensor) -> Tensor:
        """``(..., 4, 4)`` the end frames at ``joints (..., n)``."""

    def joint_axes(self, joints: Tensor) -> tuple[Tensor, Tensor]:
        """Points ``(..., n, 3)`` on the axes and their directions at ``joints (..., n)``."""


@dataclass(frozen=True)
class Reading:
    """How the model's joint values read against the nominal's: ``nominal joints = matrix @
    model joints``.

    Attributes:
        matrix: ``(n, n)``.
        label: what it means, e.g. ``"joint 3 reads opposite to the nominal's"``; empty for
            the nominal's own reading.
    """

    matrix: Tensor
    label: str


@dataclass(frozen=True)
class Placement:
    """The learned chain registered on the nominal one: ``learned(J) = base @ nominal(A J) @
    tool`` in least squares over the learned ranges.

    Attributes:
        base: ``(4, 4)`` the robot's base frame in the tracker's frame.
        tool: ``(4, 4)`` the probe's frame in the nominal's end (flange) frame.
        reading: how the joints read against the nominal's (``A``).
        position_mm, orientation_deg: ``(S,)`` how far the nominal, so placed, is from the
            learned chain at the compared joints: what changed beyond the base and tool.
    """

    base: Tensor
    tool: Tensor
    reading: Reading
    position_mm: Tensor
    orientation_deg: Tensor

    def tcp_in_probe(self, tcp: Tensor) -> Tensor:
        """A tool given in the flange frame (a gripper's TCP, ``tcp (4, 4)`` as the nominal
        model's tool would be) in the probe's frame, ``tool^-1 @ tcp``: what
        :meth:`CompositeIK.urdf <torch_psom.ik.models.CompositeIK.urdf>`'s ``tool=`` and
        :meth:`probe_targets` take."""
        tcp = _frame("tcp", tcp, self.tool)
        return invert_frames(self.tool[None])[0] @ tcp

    def probe_targets(self, targets: Tensor, tool: Tensor | None = None) -> Tensor:
        """Targets given in the robot's base frame, of the probe or of ``tool`` (``(4, 4)`` in
        the probe's frame, :meth:`tcp_in_probe`), as the model solves them: the probe's
        frames in the tracker's, ``base @ targets @ tool^-1``, ``(..., 4, 4)``."""
        check_tensor("targets", targets, ("...", 4, 4))
        frames = self.base.to(targets) @ targets
        if tool is not None:
            frames = frames @ invert_frames(_frame("tool", tool, targets)[None])[0]
        return frames


def _frame(name: str, T: object, like: Tensor) -> Tensor:
    return check_frames(name, check_tensor(name, T, (4, 4))[None].to(like))[0]


def _readings(nominal: Nominal, like: Tensor) -> list[Reading]:
    """The conventions tried: the nominal's, each joint's sense reversed, and each joint after
    a parallel one read against the horizon (its nominal value the reading plus or minus the
    previous joint's)."""
    n = nominal.dof
    eye = torch.eye(n, dtype=like.dtype, device=like.device)
    readings = [Reading(eye, "")]
    for j in range(n):
        A = eye.clone()
        A[j, j] = -1.0
        readings.append(Reading(A, f"joint {j + 1} reads opposite to the nominal's"))
    _, directions = nominal.joint_axes(like.new_zeros(n))
    sine = torch.linalg.cross(directions[:-1], directions[1:], dim=-1).norm(dim=-1)
    for j in torch.nonzero(sine < NOT_PARALLEL)[:, 0].tolist():
        for sign, word in ((1.0, "+"), (-1.0, "-")):
            A = eye.clone()
            A[j + 1, j] = sign
            readings.append(Reading(A, (
                f"joint {j + 2} is read against the horizon: the nominal's joint {j + 2} is "
                f"J{j + 2} {word} J{j + 1} (as a FANUC reports J3)"
            )))  # fmt: skip
    return readings


def _moved(T: Tensor, x: Tensor) -> Tensor:
    """``T (4, 4)`` moved by ``x (6,)`` (:func:`~torch_psom.ik.rigid.moved_links`)."""
    return moved_links(T[None], x[None])[0]


def _polished(A: Tensor, C: Tensor, B: Tensor, T: Tensor) -> tuple[Tensor, Tensor]:
    """``B``, ``T`` refined to the least squares of ``A ≈ B C T`` in the fit's metric (pose
    vectors, squared metres weighted ``POSITION_WEIGHT``), by Levenberg–Marquardt."""
    p = pose_weights(POSITION_WEIGHT, dtype=A.dtype, device=A.device).sqrt()
    target = pose_vectors(A) * p

    def residual_of(x: Tensor) -> Tensor:
        return (pose_vectors(_moved(B, x[:6]) @ C @ _moved(T, x[6:])) * p - target).flatten()

    def residual(x: Tensor, index: Tensor) -> tuple[Tensor, Tensor]:
        J, r = torch.func.jacfwd(lambda v: (residual_of(v),) * 2, has_aux=True)(x[0])
        return r[None], J[None]

    floor = rounding_floor(pose_vectors(A).reshape(1, -1), p.square().repeat(A.shape[0]))
    result = levenberg_marquardt(
        residual, A.new_zeros(1, 12), cost_tolerance=floor, **default_tolerances(A.dtype)
    )
    x = result.x[0]
    return _moved(B, x[:6]), _moved(T, x[6:])


def register(nominal: Nominal, joints: Tensor, frames: Tensor) -> Placement:
    """Register the probe's frames ``frames (M, 4, 4)`` (in the tracker's frame) at ``joints
    (M, n)`` on ``nominal``: ``frames = B nominal(A joints) T`` in least squares, for the
    reading ``A`` (the nominal's; each joint's sense reversed; each joint after a parallel one
    read against the horizon, its nominal value the reading plus or minus the previous one's)
    that fits best, named where it fits ten times better than the nominal's own.

    A tracker log itself will do, before any fit: a log read in another convention than the
    nominal's (which no rigid chain of the readings holds, so that the fit refuses it) is
    named here, and ``joints @ placement.reading.matrix.mT`` are the joints to fit.

    Raises:
        ValueError: a nominal model of another joint count, or bad shapes or frames.
    """
    check_tensor("joints", joints, (None, nominal.dof))
    frames = check_frames("frames", frames, joints.shape[0])

    def fitted(reading: Reading) -> tuple[Reading, Tensor, Tensor, float]:
        seen = nominal.fk(joints @ reading.matrix.mT)
        B, T = hand_eye(seen, frames)
        cost = (pose_vectors(B @ seen @ T) - pose_vectors(frames)).square().sum(-1).mean()
        return reading, B, T, float(cost)

    candidates = [fitted(reading) for reading in _readings(nominal, joints)]
    best = min(candidates, key=lambda c: c[3])
    reading, B, T, _ = best if best[3] * BETTER**2 < candidates[0][3] else candidates[0]
    seen = nominal.fk(joints @ reading.matrix.mT)
    B, T = _polished(frames, seen, B, T)
    position_mm, orientation_deg = frame_errors(B @ seen @ T, frames)
    return Placement(B, T, reading, position_mm, orientation_deg)


def registered(nominal: Nominal, joints: Tensor, frames: Tensor) -> Placement:
    """:func:`register` for a fit from ``nominal``: its joints ``(M, n)`` the log's, its
    reading one a rigid chain of the log's joints holds (the nominal's, or joints reversed).

    Raises:
        ValueError: a nominal robot of another joint count, or a log whose joints are read
            against the horizon (a coupled reading), saying what to fit instead.
    """
    n = joints.shape[1]
    if nominal.dof != n:
        raise ValueError(
            f"nominal: expected a robot of the log's {n} joints, got {nominal.dof} ({nominal.name})"
        )
    placement = register(nominal, joints, frames)
    A = placement.reading.matrix
    if bool((A - torch.diag(A.diagonal())).abs().max() > 0):
        raise ValueError(
            f"joints: {placement.reading.label}, a reading no rigid chain of the log's joints "
            "holds; fit joints @ register(nominal, joints, F).reading.matrix.mT"
        )
    return placement


def read_ranges(nominal: Nominal, reading: Reading) -> Tensor:
    """``(n, 2)`` the nominal's joint ranges as the log reads its joints (a reversed joint's
    range reversed)."""
    sign = reading.matrix.diagonal().to(nominal.joint_ranges)[:, None]
    ranges = nominal.joint_ranges * sign
    return torch.sort(ranges, -1).values


def nominal_start(
    nominal: Nominal, placement: Placement, centre: Tensor, position_weight: float
) -> Start:
    """Where a fit from ``nominal``, registered on its log (``placement``, :func:`registered`),
    starts: the rigid chain ``B nominal(A J) T`` about the learned ranges' ``centre (n,)``, and
    its prior: each interior link frame's motion from the nominal's weighed as a movement
    measured to ``SENSOR_MM``/``SENSOR_DEG`` would weigh a link off by ``LINK_MM``/``LINK_DEG``;
    the first frame (the base with joint 1) and the last (the tool) free."""
    n = centre.shape[0]
    A, B, T = placement.reading.matrix.to(centre), placement.base, placement.tool
    points, directions = nominal.joint_axes(A @ centre)  # (n, 3) each, in the base frame
    u = directions @ B[:3, :3].mT * A.diagonal()[:, None]
    p = points @ B[:3, :3].mT + B[:3, 3]
    revolute = torch.tensor([t == "revolute" for t in nominal.joint_types], device=u.device)
    twists = torch.cat([
        torch.where(revolute[:, None], u, 0.0),
        torch.where(revolute[:, None], torch.linalg.cross(p, u, dim=-1), u),
    ], -1)  # fmt: skip
    home = B @ nominal.fk(A @ centre) @ T
    chain = RigidChain.from_twists(
        twists, home, centre, nominal.joint_types, position_weight, centre.new_zeros(0, 0)
    )
    turn = math.sqrt(2) * SENSOR_DEG / LINK_DEG  # a turn w moves the rotation sqrt(2) |w|
    shift = position_weight**0.5 * SENSOR_MM / LINK_MM
    link = centre.new_tensor([turn] * 3 + [shift] * 3)
    prior = torch.cat([link.new_zeros(6), link.repeat(n - 1), link.new_zeros(6)])
    return Start(chain, prior)


def started_from(nominal: Nominal) -> str:
    """What a fit from ``nominal`` says of its start and prior (in its report's source)."""
    return (
        f"started from the nominal model {nominal.name} and held toward it (each link within "
        f"about {LINK_MM:g} mm and {LINK_DEG:g} deg of the nominal's, against movements "
        f"measured to {SENSOR_MM:g} mm and {SENSOR_DEG:g} deg)"
    )
