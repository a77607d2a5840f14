"""Denavit–Hartenberg parameters of any serial arm, found from its joint axes.

A serial arm is its joint axes (lines, each with a sense) at joint values zero and its end
frame there: :func:`modified_dh` writes them as a DH table in Craig's modified convention
(:meth:`~torch_psom.robot.Robot.from_dh` with ``convention="modified"``), DH frame ``i`` on
axis ``i`` with its ``x`` axis along the common normal to axis ``i + 1``, the base and tool
frames holding what lies before the first axis and after the last.

Parallel consecutive axes have no single common normal: the one through the foot of the
previous normal is taken (``d = 0``), as DH does. Axes a little off parallel, as a real arm's
nominally parallel ones are, have one, far along them (``d`` of metres to kilometres for
tenths of a degree: DH's well-known singularity, which Hayati's tilt parameter avoids and DH
cannot); it is found exactly and the table reproduces the arm, its ``d`` unsightly. Below a
tilt of ``sqrt(eps)`` (1.5e-8 rad in float64) the normal is too far to be held in the dtype
(its ``d`` rounded would move the arm more than the tilt does) and the axes are taken as
parallel, as :mod:`torch_psom.calibration` does.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from torch_psom._checks import check_joint_types, check_tensor, warn
from torch_psom.axes import dh_frames
from torch_psom.pose import frame_errors
from torch_psom.robot import DHTable, Robot


def modified_dh(
    points: Tensor, directions: Tensor, home: Tensor, joint_types: Sequence[str] | None = None
) -> DHTable:
    """The modified (Craig) DH table of the arm whose joint axes at joint values zero pass
    through ``points (n, 3)`` along ``directions (n, 3)`` (each joint's sense) and whose end
    frame there is ``home (4, 4)``, all in one frame (the table's base is in it).

    The DH frames are those of :func:`~torch_psom.axes.dh_frames`. Row ``i`` holds ``(a_(i-1),
    alpha_(i-1), d_i, theta_i)``; the first row is zero (the base is DH frame 1), the last
    joint's ``x`` axis is the previous one's (``theta_n = 0``, ``d_n = 0``) and the tool holds
    the rest.

    Raises:
        ValueError: bad shapes or joint types.
    """
    n = points.shape[0]
    check_tensor("points", points, (n, 3))
    check_tensor("directions", directions, (n, 3))
    check_tensor("home", home, (4, 4))
    types = check_joint_types(joint_types, n)
    frames = dh_frames(points, torch.nn.functional.normalize(directions, dim=-1))  # (n, 4, 4)
    relative = torch.linalg.solve(frames[:-1], frames[1:])  # D_(i-1)^-1 D_i: (n - 1, 4, 4)
    R, p = relative[:, :3, :3], relative[:, :3, 3]
    alpha = torch.atan2(-R[:, 1, 2], R[:, 2, 2])
    theta = torch.atan2(-R[:, 0, 1], R[:, 0, 0])
    d = -torch.sin(alpha) * p[:, 1] + torch.cos(alpha) * p[:, 2]
    rows = torch.cat([frames.new_zeros(1, 4), torch.stack([p[:, 0], alpha, d, theta], -1)])
    tool = torch.linalg.solve(frames[-1], home)
    return DHTable(rows, "modified", tuple(types), frames[0], tool)


def robot_dh(robot: Robot, *, tolerance: float | None = None) -> DHTable:
    """The modified DH table of ``robot`` (any: a URDF's, a learned arm's,
    :func:`torch_psom.export.learned_robot`), in its base frame: :func:`modified_dh` of its
    axes and end frame at joint values zero. ``Robot.from_dh(table.rows, robot.joint_ranges,
    table.tool, "modified", list(table.joint_types), base=table.base)`` is the same arm.

    The table is checked against the arm at 64 joint vectors in its ranges: where its end
    frames differ by more than ``tolerance`` (metres, and radians; ``1e-9`` in float64,
    ``1e-4`` otherwise), as they do by up to ``5e-9`` for axes within ``1e-8``-``1e-6`` rad of
    parallel (see the module's docstring), a warning says how much and names the nearly
    parallel joints; the arm's URDF holds it exactly.
    """
    zero = robot.joint_ranges.new_zeros(1, robot.dof)
    points, directions = (v[0] for v in robot.joint_axes(zero))
    table = modified_dh(points, directions, robot.fk(zero)[0], robot.joint_types)
    rebuilt = Robot.from_dh(
        table.rows, robot.joint_ranges, table.tool, "modified", list(table.joint_types),
        base=table.base, dtype=robot.dtype, device=robot.device,
    )  # fmt: skip
    joints = robot.random_joints(64, torch.Generator().manual_seed(0))
    position_mm, orientation_deg = frame_errors(robot.fk(joints), rebuilt.fk(joints))
    off = max(float(position_mm.max()) / 1e3, math.radians(float(orientation_deg.max())))
    limit = tolerance if tolerance is not None else 1e-9 if robot.dtype == torch.float64 else 1e-4
    if off > limit:
        sine = torch.linalg.cross(directions[:-1], directions[1:], dim=-1).norm(dim=-1)
        near = ", ".join(f"{i + 1} and {i + 2}" for i in torch.nonzero(sine < 1e-3)[:, 0].tolist())
        warn(
            f"robot: its DH table reproduces it to {off:.2g} (m and rad), beyond {limit:g}"
            + (f": the axes of joints {near} are nearly parallel, where DH places their common "
               "normal far away" if near else "")
            + "; its URDF holds the arm exactly"
        )  # fmt: skip
    return table
