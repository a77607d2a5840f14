"""What a log says changed: the learned rigid chain against the arm's nominal model.

:func:`place` registers the learned chain on the nominal (:func:`~torch_psom.ik.nominal.
register` at joints spread over the learned ranges); :func:`what_changed` then compares joint by
joint at the learned ranges' centre, each axis in the DH frame of the one before it: its angle
to the nominal's, how far it passes from where the nominal's meets the previous normal, and the
joint's zero (its DH ``theta``): one link's change shows at one joint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from torch_psom.axes import dh_frames, nearest
from torch_psom.ik.learned import LearnedIK
from torch_psom.ik.nominal import NOT_PARALLEL, Nominal, Placement, register
from torch_psom.ik.rigid import RigidChain, joint_motions
from torch_psom.ik.urdf import rigid_chain
from torch_psom.pose import (
    frame_errors,
    invert_frames,
)

# Joints at which the chains are compared (drawn uniformly in the learned ranges, seed 0).
SAMPLES = 64


@dataclass(frozen=True)
class Changes:
    """What changed against the nominal model, joint by joint at the learned ranges' centre,
    each joint's axis in the DH frame of the previous axis (:func:`what_changed`); joint 1's in
    the robot's base frame, where it shows what the base's registration left.

    Attributes:
        joint_names: ``n`` names, the nominal's.
        axis_angle_deg: ``(n,)`` the angle between each learned axis and the nominal's.
        axis_offset_mm: ``(n,)`` how far each learned axis passes from the point where the
            nominal's meets the previous axis' normal (nan for a prismatic joint: a direction
            only).
        zero_offset_deg: ``(n,)`` the change of each revolute joint's DH ``theta``, the turn
            about its axis from the previous normal to its own (to the next axis, or toward it
            where the two are parallel): the joint's zero. Nan where not separable: the last
            joint's (it is the tool's turn) and a prismatic joint's. Joint 1's zero and the
            base's turn about it are one motion; the registration puts it in the base.
        placement: the base, tool, reading and what the placed nominal leaves.
        nominal: the nominal model's name.
    """

    joint_names: tuple[str, ...]
    axis_angle_deg: Tensor
    axis_offset_mm: Tensor
    zero_offset_deg: Tensor
    placement: Placement
    nominal: str

    def table(self) -> str:
        """The changes as a plain-text table, base, tool and reading below it."""
        name = max(len("joint"), *(len(n) for n in self.joint_names))
        lines = [
            f"what changed against {self.nominal} (at the learned ranges' centre)",
            f"{'joint':<{name}}  axis angle (deg)  axis offset (mm)  zero offset (deg)",
        ]
        last = len(self.joint_names) - 1
        for i, joint in enumerate(self.joint_names):
            zero = float(self.zero_offset_deg[i])
            shown = f"{zero:17.4f}" if not math.isnan(zero) else (
                f"{'(in the tool)':>17}" if i == last else f"{'-':>17}"
            )  # fmt: skip
            offset = float(self.axis_offset_mm[i])
            lines.append(
                f"{joint:<{name}}  {float(self.axis_angle_deg[i]):16.4f}  "
                + (f"{offset:16.4f}" if not math.isnan(offset) else f"{'-':>16}")
                + f"  {shown}"
            )
        p = self.placement
        lines += [
            f"base (the robot's in the tracker's frame): {_described(p.base)}",
            f"tool (the probe's in the flange's frame): {_described(p.tool)}",
            f"the nominal so placed is {_rms(p.position_mm):.4g} mm, {_rms(p.orientation_deg):.4g}"
            f" deg RMS from the learned chain (max {float(p.position_mm.max()):.4g} mm, "
            f"{float(p.orientation_deg.max()):.4g} deg)",
            f"joints read: {p.reading.label or 'as the nominal'}",
        ]
        return "\n".join(lines)

    def log(self, writer: Any, tag: str = "what_changed", global_step: int = 0) -> None:
        """Write the changes to a TensorBoard ``SummaryWriter``: per joint ``{tag}/{joint}/
        axis_angle_deg``, ``axis_offset_mm``, ``zero_offset_deg`` (where defined); ``{tag}/
        base/position_mm`` and ``angle_deg``, the same for the tool; ``{tag}/residual/
        position_mm_rms`` and ``orientation_deg_rms``; and :meth:`table` as text."""

        def scalar(name: str, value: float) -> None:
            if not math.isnan(value):
                writer.add_scalar(f"{tag}/{name}", value, global_step)

        for i, joint in enumerate(self.joint_names):
            scalar(f"{joint}/axis_angle_deg", float(self.axis_angle_deg[i]))
            scalar(f"{joint}/axis_offset_mm", float(self.axis_offset_mm[i]))
            scalar(f"{joint}/zero_offset_deg", float(self.zero_offset_deg[i]))
        for label, T in (("base", self.placement.base), ("tool", self.placement.tool)):
            scalar(f"{label}/position_mm", float(T[:3, 3].norm()) * 1e3)
            scalar(f"{label}/angle_deg", _angle_deg(T))
        scalar("residual/position_mm_rms", _rms(self.placement.position_mm))
        scalar("residual/orientation_deg_rms", _rms(self.placement.orientation_deg))
        writer.add_text(f"{tag}/table", "    " + self.table().replace("\n", "\n    "), global_step)


def _rms(values: Tensor) -> float:
    return float(values.square().mean().sqrt())


def _angle_deg(T: Tensor) -> float:
    eye = torch.eye(4, dtype=T.dtype, device=T.device)
    return float(frame_errors(eye, T)[1])


def _described(T: Tensor) -> str:
    x, y, z = (1e3 * T[:3, 3]).tolist()
    return f"at ({x:.4f}, {y:.4f}, {z:.4f}) mm, turned {_angle_deg(T):.4f} deg"


def _chain_and_ranges(
    model: LearnedIK | RigidChain, ranges: Tensor | None
) -> tuple[RigidChain, Tensor]:
    if isinstance(model, RigidChain):
        if ranges is None:
            raise ValueError("ranges: expected the learned ranges (n, 2) with a chain, got None")
        return model, ranges
    return rigid_chain(model), model.joint_ranges if ranges is None else ranges


def _sample(ranges: Tensor) -> Tensor:
    """``(SAMPLES, n)`` joints drawn uniformly in ``ranges (n, 2)`` (seed 0)."""
    u = torch.rand(SAMPLES, ranges.shape[0], generator=torch.Generator().manual_seed(0),
                   dtype=ranges.dtype).to(ranges.device)  # fmt: skip
    return ranges[:, 0] + u * (ranges[:, 1] - ranges[:, 0])


def place(
    model: LearnedIK | RigidChain, nominal: Nominal, ranges: Tensor | None = None
) -> Placement:
    """:func:`register` the learned chain on ``nominal`` at 64 joint vectors spread over the
    learned ranges (seed 0).

    Args:
        model: a model learned from end frames (its rigid chain), or the chain itself.
        nominal: the arm's nominal model (a :class:`~torch_psom.robot.Robot`), its end frame
            the flange (or whichever frame ``tool`` is to be in).
        ranges: ``(n, 2)`` the learned ranges, with a chain (a model's own otherwise).

    Raises:
        ValueError: a model without a rigid chain, or a nominal model of another joint count.
    """
    chain, ranges = _chain_and_ranges(model, ranges)
    n = chain.centre.shape[0]
    if nominal.dof != n:
        raise ValueError(
            f"nominal: expected a robot of {n} joints, got {nominal.dof} ({nominal.name})"
        )
    joints = _sample(ranges)
    return register(nominal, joints, chain.frames(joints))


def learned_axes(chain: RigidChain, joints: Tensor) -> tuple[Tensor, Tensor]:
    """The learned chain's joint axes at ``joints (n,)``: points ``(n, 3)`` on them and their
    directions ``(n, 3)``, in the chain's (the tracker's) frame."""
    Z = joint_motions(joints - chain.centre, chain.revolute)  # (n, 4, 4)
    frame, frames = chain.links[0], []
    for i in range(Z.shape[0]):
        frames.append(frame)
        frame = frame @ Z[i] @ chain.links[i + 1]
    axes = torch.stack(frames)  # (n, 4, 4): each joint's frame, its z the axis
    return axes[:, :3, 3], axes[:, :3, 2]


def what_changed(
    model: LearnedIK | RigidChain, nominal: Nominal, ranges: Tensor | None = None
) -> Changes:
    """What the log says changed against ``nominal``: :func:`place`, then joint by joint at the
    learned ranges' centre, each joint against the one before it (see :class:`Changes`).

    Both chains' axes get DH frames (:func:`~torch_psom.axes.dh_frames`; the pairs the
    nominal has parallel taken as parallel in both, so that a small tilt between them is a
    tilt, not a common normal kilometres away), the learned one's through the points of its
    axes nearest the nominal joint origins. Axis ``i`` is compared in the DH frame of axis ``i
    - 1`` (axis 1 in the base frame): so one link's change shows at one joint, not spread over
    the base registration.

    Args:
        model: a model learned from end frames (its rigid chain), or the chain itself.
        nominal: the arm's nominal model (a :class:`~torch_psom.robot.Robot`).
        ranges: ``(n, 2)`` the learned ranges, with a chain (a model's own otherwise).

    Raises:
        ValueError: as :func:`place`.
    """
    chain, ranges = _chain_and_ranges(model, ranges)
    placement = place(chain, nominal, ranges)
    centre = ranges.mean(-1)
    A = placement.reading.matrix
    points, directions = learned_axes(chain, centre)
    base_T_tracker = invert_frames(placement.base[None])[0]
    u_L = directions @ base_T_tracker[:3, :3].mT
    p_N, u_N = nominal.joint_axes(A @ centre)
    u_N = u_N * A.diagonal()[:, None]  # the sense a reversed reading turns in
    p_L = nearest(p_N, points @ base_T_tracker[:3, :3].mT + base_T_tracker[:3, 3], u_L)
    parallel = torch.linalg.cross(u_N[:-1], u_N[1:], dim=-1).norm(dim=-1) < NOT_PARALLEL
    D_L, D_N = dh_frames(p_L, u_L, parallel), dh_frames(p_N, u_N, parallel)  # (n, 4, 4)
    eye = torch.eye(4, dtype=D_L.dtype, device=D_L.device)[None]
    # Axis i in the frame of axis i - 1 (axis 1 in the base frame): (n, 4, 4) each.
    local_L = invert_frames(torch.cat([eye, D_L[:-1]])) @ D_L
    local_N = invert_frames(torch.cat([eye, D_N[:-1]])) @ D_N
    w_L, w_N = local_L[:, :3, 2], local_N[:, :3, 2]
    angle = torch.rad2deg(torch.atan2(torch.linalg.cross(w_L, w_N, dim=-1).norm(dim=-1),
                                      (w_L * w_N).sum(-1)))  # fmt: skip
    # Where the nominal axis meets the previous axis' normal, from the learned axis.
    meets = nearest(torch.zeros_like(w_N), local_N[:, :3, 3], w_N)
    offset = 1e3 * (meets - nearest(meets, local_L[:, :3, 3], w_L)).norm(dim=-1)
    revolute = torch.tensor([t == "revolute" for t in nominal.joint_types], device=angle.device)
    offset = torch.where(revolute, offset, torch.nan)
    # The joint's zero: the turn about it from the previous normal (the base's x axis for
    # joint 1) to its own.
    turn_L = torch.atan2(-local_L[:, 0, 1], local_L[:, 0, 0])
    turn_N = torch.atan2(-local_N[:, 0, 1], local_N[:, 0, 0])
    zero = torch.rad2deg(torch.remainder(turn_L - turn_N + math.pi, 2 * math.pi) - math.pi)
    last = torch.arange(zero.shape[0], device=zero.device) == zero.shape[0] - 1
    zero = torch.where(revolute & ~last, zero, torch.nan)
    return Changes(
        tuple(nominal.joint_names), angle, offset, zero, placement, nominal.name,
    )  # fmt: skip
