"""Joint axes as lines: the common normal of two, and the DH frames of a chain of them.

A serial arm's joints are lines in space (a point and a direction each); Denavit and
Hartenberg put a frame on each, its ``z`` along the axis and its ``x`` along the common normal
to the next axis, at its foot. Where two consecutive axes are parallel the normal is not
unique and the one through the foot of the previous normal is taken (``d = 0``). Shared by the
DH tables of the robot side (:mod:`torch_psom.dh`, :mod:`torch_psom.calibration`) and the
learner's comparison of a learned chain with a nominal one (:mod:`torch_psom.ik.changes`).
"""

from __future__ import annotations

import torch
from torch import Tensor


def common_normal(p1: Tensor, u1: Tensor, p2: Tensor, u2: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The common normal of the lines ``p1 + s u1`` and ``p2 + t u2`` (unit directions
    ``(3,)``): the feet ``s`` and ``t`` (scalars) and ``u1 x u2`` (its length the sine of the
    angle between the lines; the feet are undefined where it is 0). ``s`` is the projection
    of the foot on the second line onto the first, not a second quotient by the squared sine:
    far normals of nearly parallel lines keep their digits."""
    normal = torch.linalg.cross(u1, u2)
    w = p1 - p2
    t = (u2 @ w - (u1 @ u2) * (u1 @ w)) / (normal @ normal)
    return u1 @ (p2 + t * u2 - p1), t, normal


def perpendicular(v: Tensor, u: Tensor) -> Tensor:
    """``v (..., 3)`` less its part along the unit ``u (..., 3)``."""
    return v - (v * u).sum(-1, keepdim=True) * u


def nearest(point: Tensor, origin: Tensor, direction: Tensor) -> Tensor:
    """The points ``(..., 3)`` of the lines ``origin + t direction`` (unit) nearest ``point``."""
    return origin + ((point - origin) * direction).sum(-1, keepdim=True) * direction


def parallel_pairs(directions: Tensor) -> Tensor:
    """``(n - 1,)`` bool: the consecutive axes of ``directions (n, 3)`` (unit) too near parallel
    for their common normal to be held in the dtype (its sine below ``sqrt(eps)``)."""
    sine = torch.linalg.cross(directions[:-1], directions[1:], dim=-1).norm(dim=-1)
    return sine < torch.finfo(directions.dtype).eps ** 0.5


def dh_frames(points: Tensor, directions: Tensor, parallel: Tensor | None = None) -> Tensor:
    """The DH frames ``(n, 4, 4)`` of the axes through ``points (n, 3)`` along the unit
    ``directions (n, 3)``: frame ``i``'s ``z`` along axis ``i``, its ``x`` along the common
    normal to axis ``i + 1`` (given the sense nearer the previous ``x``), its origin at the
    normal's foot; where the pair is ``parallel`` (``(n - 1,)`` bool, :func:`parallel_pairs` if
    None), the normal through the foot of the previous one (axis 1: through ``points[0]``),
    toward the next axis (or, on one line, the previous ``x``). The last frame sits at the foot
    of the last normal with the previous ``x``."""
    n = points.shape[0]
    u = directions
    parallel = parallel_pairs(u) if parallel is None else parallel
    eye = torch.eye(3, dtype=u.dtype, device=u.device)
    tiny = torch.finfo(u.dtype).eps ** 0.5
    foot = points[0]  # on axis i, of the normal from axis i - 1
    origins: list[Tensor] = []
    xs: list[Tensor] = []
    for i in range(n - 1):
        if not bool(parallel[i]):
            s, _, normal = common_normal(points[i], u[i], points[i + 1], u[i + 1])
            origin, x = points[i] + s * u[i], normal / normal.norm()
        else:
            origin = foot
            x = perpendicular(nearest(origin, points[i + 1], u[i + 1]) - origin, u[i])
            if float(x.norm()) < tiny * max(1.0, float(origin.norm())):  # one line: any x
                x = perpendicular(xs[-1] if xs else eye[int(u[i].abs().argmin())], u[i])
            x = x / x.norm()
        if xs and float(x @ xs[-1]) < 0:
            x = -x
        origins.append(origin)
        xs.append(x)
        foot = nearest(origin, points[i + 1], u[i + 1])
    previous = xs[-1] if xs else eye[int(u[-1].abs().argmin())]
    x = perpendicular(previous, u[-1])
    origins.append(foot)
    xs.append(x / x.norm())
    frames = torch.eye(4, dtype=u.dtype, device=u.device).repeat(n, 1, 1)
    frames[:, :3, 0] = torch.stack(xs)
    frames[:, :3, 2] = u
    frames[:, :3, 1] = torch.linalg.cross(u, frames[:, :3, 0], dim=-1)
    frames[:, :3, 3] = torch.stack(origins)
    return frames
