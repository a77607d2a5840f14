"""Geometric calibration: what a robotics engineer would do instead of learning the IK.

Identify the arm's kinematic parameters from measured poses (as pybotics, robotkinecal or RoboDK
do), then solve IK on the calibrated model. Here every DH parameter of every link (``a``,
``alpha``, ``d`` and the joint offset ``theta``), the base frame (the four parameters a base
adds to the first joint's ``d`` and ``theta``) and the tool frame (six) are fitted by
Levenberg–Marquardt least squares on the same pose-vector residual the learner fits: position
(m) times the square root of ``position_weight``, then the last two rotation columns. The
Jacobian is forward-mode autograd through the DH product; the calibrated model is a
pytorch-kinematics chain again (:meth:`~torch_psom.robot.Robot.from_dh`), for any IK solver.

Nominally parallel axes (the PUMA's joints 2 and 3, the UR5's 2, 3 and 4) are where DH is
singular: a tilt of a tenth of a degree between them moves their common normal metres away
along the axes, so the table that fits lies far from the nominal one (``d`` of hundreds of
metres, the joint offsets turned by tenths of a radian) and at the nominal table DH has no
parameter for the tilt at all. Least squares in the DH parameters alone crawls there, hundreds
of iterations, or stops at the parallel table as if converged. So the fit adds Hayati's
parameter to each such pair, a tilt about the y axis of the frame between the two axes,
starts from zero tilt and converges in a few iterations; the tilted table is then written
exactly as a DH table, each tilted pair's common normal found from the fitted geometry.

The parameters are not minimal: the last link's against the tool are redundant, and so are the
``d`` of parallel axes. The damped solver fits the end pose all the same, but the table it
returns is one of many equivalent ones. Nor does it identify joint compliances (elastostatic
calibration): it is the rigid-model baseline.

A rigid model cannot represent joints that yield under a load that changes with the pose: what
calibration leaves on a flexible arm is what learning can remove (``scripts/flexible.py``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from torch_psom._checks import check_frames, check_like, warn
from torch_psom.axes import common_normal
from torch_psom.pose import (
    POSITION_WEIGHT,
    frame_errors,
    frame_to_vector,
    pose_weights,
    rotation_matrix,
)
from torch_psom.robot import DHTable, Robot, chain_product
from torch_psom.solve import (
    LMResult,
    Status,
    default_tolerances,
    levenberg_marquardt,
    rounding_floor,
)

# The base's parameters: translation along x and y, rotation about x and y (translation along
# and rotation about z are the first joint's d and theta).
_BASE = 4
_TOOL = 6
# A twist whose sine is below this joins nominally parallel axes: a tilt of the size of
# manufacturing errors (tenths of a degree) is then no longer small beside it.
_PARALLEL = 1e-2


@dataclass
class Calibration:
    """A calibrated rigid model and how well it fits the movements it came from.

    Attributes:
        robot: the calibrated arm, a pytorch-kinematics chain built from :attr:`table`.
        table: the identified DH table, base and tool. Nominally parallel axes that the
            movements show tilted have their common normal far away (``d`` of metres or more).
        position_mm: ``(M,)`` position residual at each movement.
        orientation_deg: ``(M,)`` orientation residual at each movement.
        result: the least-squares solver's result (iterations, status), its ``x`` ``(1, P)``
            the fit's parameters: the DH table's, base's and tool's deltas, then the tilts of
            the nominally parallel axes (before they are written as DH rows).
    """

    robot: Robot
    table: DHTable
    position_mm: Tensor
    orientation_deg: Tensor
    result: LMResult

    @property
    def converged(self) -> bool:
        """Whether the fit stopped on a tolerance (cost, gradient or step), not on its iteration
        limit or a stall: the table is then a least-squares solution of the movements."""
        return bool(self.result.converged[0])


def calibrate(
    robot: Robot,
    joints: Tensor,
    end_poses: Tensor,
    *,
    position_weight: float = POSITION_WEIGHT,
    max_iterations: int = 100,
) -> Calibration:
    """Identify the DH parameters, joint offsets, base and tool of ``robot`` from movements.

    Args:
        robot: the nominal arm, built from a DH table (:attr:`~torch_psom.robot.Robot.dh`):
            the starting point and the structure identified.
        joints: ``(M, n)`` the commanded joints of the movements.
        end_poses: ``(M, 4, 4)`` the measured end frames.
        position_weight: the weight of squared metres against the squared rotation columns.
        max_iterations: Levenberg–Marquardt iterations. A fit that stops on this limit (or
            stalls) warns, naming its status and residual: :attr:`Calibration.converged` is then
            False.

    Raises:
        ValueError: a robot without a DH table, or bad shapes, frames, dtypes or devices.
    """
    nominal = robot.dh
    if nominal is None:
        raise ValueError(
            f"robot: {robot.name} was not built from a DH table (Robot.from_dh); calibration "
            "identifies a DH table's parameters"
        )
    joints = robot.check_joints(joints)
    M, n = joints.shape
    F = check_frames("end_poses", end_poses, M)
    check_like("end_poses", F, joints, "joints")
    p = pose_weights(position_weight, dtype=joints.dtype, device=joints.device)
    root_p = p.sqrt()
    measured = frame_to_vector(F) * root_p  # (M, 9)
    tilted = _parallel_rows(nominal)
    size = 4 * n + _BASE + _TOOL + len(tilted)

    def table_of(x: Tensor) -> DHTable:
        rows = nominal.rows + x[: 4 * n].reshape(n, 4)
        b = x[4 * n : 4 * n + _BASE]
        t = x[4 * n + _BASE : 4 * n + _BASE + _TOOL]
        base = _motion(torch.stack([b[0], b[1], torch.zeros_like(b[0])]),
                       torch.stack([b[2], b[3], torch.zeros_like(b[0])]))  # fmt: skip
        return DHTable(
            rows, nominal.convention, nominal.joint_types, nominal.base @ base,
            nominal.tool @ _motion(t[:3], t[3:]),
        )  # fmt: skip

    def residual_of(x: Tensor) -> Tensor:
        table = table_of(x)
        links = list(table.links(joints).unbind(1))  # n x (M, 4, 4)
        for i, beta in zip(tilted, x[size - len(tilted) :].unbind(), strict=True):
            links[i] = _tilt(links[i], beta, table.convention)
        T = chain_product(table.base, links, table.tool)
        return (frame_to_vector(T) * root_p - measured).flatten()

    def residual(x: Tensor, index: Tensor) -> tuple[Tensor, Tensor]:
        J, r = torch.func.jacfwd(lambda v: (residual_of(v),) * 2, has_aux=True)(x[0])
        return r[None], J[None]  # (1, 9 M), (1, 9 M, P)

    x0 = joints.new_zeros(1, size)
    floor = rounding_floor(frame_to_vector(F).reshape(1, -1), p.repeat(M))  # all 9 M entries
    result = levenberg_marquardt(
        residual, x0, max_iterations=max_iterations, damping_range=(1e-12, 1e15),
        cost_tolerance=floor, **default_tolerances(joints.dtype),
    )  # fmt: skip
    table = _written_in_dh(table_of(result.x[0]), result.x[0, size - len(tilted) :], tilted)
    calibrated = Robot.from_dh(
        table.rows, robot.joint_ranges, table.tool, table.convention, list(table.joint_types),
        base=table.base, name=f"{robot.name} (calibrated)", dtype=robot.dtype,
        device=robot.device,
    )  # fmt: skip
    position_mm, orientation_deg = frame_errors(calibrated.fk(joints), F)
    calibration = Calibration(calibrated, table, position_mm, orientation_deg, result)
    if not calibration.converged:
        status = Status(int(result.status[0]))
        advice = (
            f"pass max_iterations above {max_iterations}"
            if status == Status.MAX_ITERATIONS
            else "no step lowers the cost: check the log for outliers"
        )
        warn(
            f"calibrate: not converged after {int(result.iterations[0])} iterations (status "
            f"{status.name}), {float(position_mm.mean()):.3g} mm mean position residual at the "
            f"movements: the table is not a least-squares solution; {advice}"
        )
    return calibration


def _parallel_rows(table: DHTable) -> list[int]:
    """The rows of ``table`` whose twist joins two nominally parallel joint axes, as the fit
    tilts them: rows ``0..n-2`` in the standard convention (row ``i`` twists joint ``i+1``'s
    axis into joint ``i+2``'s), ``1..n-1`` in the modified one (row ``i`` twists joint ``i``'s
    into joint ``i+1``'s); the base and the tool have tilts of their own."""
    n = table.rows.shape[0]
    candidates = range(n - 1) if table.convention == "standard" else range(1, n)
    twist = table.rows[:, 1]
    return [i for i in candidates if abs(math.sin(float(twist[i]))) < _PARALLEL]


def _tilt(link: Tensor, beta: Tensor, convention: str) -> Tensor:
    """``link (..., 4, 4)`` with the next joint's axis tilted by ``beta`` about the y axis of the
    frame between the two joints (Hayati's parameter): after the link in the standard
    convention, before it in the modified one."""
    zero = torch.zeros_like(beta)
    T_tilt = _motion(torch.stack([zero, zero, zero]), torch.stack([zero, beta, zero]))
    return link @ T_tilt if convention == "standard" else T_tilt @ link


def _written_in_dh(table: DHTable, tilts: Tensor, tilted: Sequence[int]) -> DHTable:
    """The arm of ``table`` with ``tilts (k,)`` on the rows ``tilted`` (:func:`_tilt`), as a DH
    table: a tilted row becomes the DH row of its common normal, which lies far along nearly
    parallel axes (``d`` grows as one over the tilt), and its neighbour takes the turn and shift
    about and along the joint axis between them (standard: the next row, modified: the previous
    one), which commute with that joint's motion. Every normal is found from the rows as
    fitted, near the arm, before any neighbour is shifted far along it: a row that both tilts
    and takes a shift (three parallel axes) is found as precisely as the others. A tilt too
    small for the far normal to be held in the dtype (its sine below ``sqrt(eps)``, where the
    rounding of ``d`` would move the arm more than the tilt does) is dropped, as DH's parallel
    axes."""
    rows = table.rows.clone()
    moved = rows.new_zeros(rows.shape[0], 2)  # (d, theta) a row gains from its neighbour's turn
    standard = table.convention == "standard"
    eye = torch.eye(4, dtype=rows.dtype, device=rows.device)
    e_x, e_z = eye[:3, 0], eye[:3, 2]
    tiny = torch.finfo(rows.dtype).eps ** 0.5
    links = table.links(rows.new_zeros(1, rows.shape[0]))[0]  # (n, 4, 4), the joints at zero
    for i, beta in zip(tilted, tilts.unbind(), strict=True):
        T = _tilt(links[i], beta, table.convention)  # (4, 4)
        u, p, x_old = T[:3, 2], T[:3, 3], T[:3, 0]
        c = u[2]
        # The common normal of the z axis (through the origin) and the line p + t u, from
        # height * e_z to p + t u; |normal| = sin(tilt).
        height, t, normal = common_normal(torch.zeros_like(p), e_z, p, u)
        sin = normal.norm()
        if float(sin) < tiny:
            continue
        # Of the normal's two directions, the one nearer the x axis it replaces.
        toward = x_old if standard else e_x
        x = normal / sin * torch.where(normal @ toward < 0, -1.0, 1.0)
        a = (p + t * u - height * e_z) @ x
        alpha = torch.atan2(x @ normal, c)
        if standard:  # T Rz(turn) Tz(t) = Rz(theta) Tz(height) Tx(a) Rx(alpha)
            turn = torch.atan2(u @ torch.linalg.cross(x_old, x), x_old @ x)
            theta = torch.atan2(x[1], x[0])
            rows[i] = torch.stack([a, alpha, height, theta])
            moved[i + 1] -= torch.stack([t, turn])
        else:  # T = Rz(turn) Tz(height) Rx(alpha) Tx(a) Rz(theta) Tz(-t)
            theta = torch.atan2(u @ torch.linalg.cross(x, x_old), x @ x_old)
            rows[i] = torch.stack([a, alpha, -t, theta])
            moved[i - 1] += torch.stack([height, torch.atan2(x[1], x[0])])
    rows[:, 2:] += moved
    return DHTable(rows, table.convention, table.joint_types, table.base, table.tool)


def _motion(translation: Tensor, rotvec: Tensor) -> Tensor:
    """The rigid motion ``(4, 4)`` of a translation ``(3,)`` (m) and a rotation vector ``(3,)``."""
    top = torch.cat([rotation_matrix(rotvec), translation[:, None]], 1)
    bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=top.dtype, device=top.device)
    return torch.cat([top, bottom])
