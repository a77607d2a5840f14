"""Frames as trackers and robot controllers export them, made the library's ``(..., 4, 4)``.

A laser tracker, a motion-capture system or a controller gives a tool frame as a position and
a quaternion, a position and three Euler angles, or the positions of three (or more) reflectors
on the tool; a CSV of such frames holds 6 decimals or so. Each function here makes homogeneous
frames of them, and :func:`orthonormalised` makes frames read as 16 rounded numbers exact
rotations: the fit's frame check (``R^T R = I`` within ``1e-6``) refuses what a 6-decimal file
holds, so it would refuse such a file rather than guess.

Positions stay in the unit they arrive in: the library works in metres (divide millimetres by
1000). Angles are radians unless ``degrees=True``.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from torch_psom._batch import flatten_batch, unflatten_batch
from torch_psom._checks import ROUNDED_TOLERANCE, check_tensor
from torch_psom.pose import nearest_rotation

QuaternionOrder = Literal["wxyz", "xyzw"]
EulerKind = Literal["intrinsic", "extrinsic"]


def _homogeneous(rotations: Tensor, positions: Tensor) -> Tensor:
    """Frames ``(N, 4, 4)`` of rotations ``(N, 3, 3)`` and positions ``(N, 3)``."""
    T = torch.eye(4, dtype=rotations.dtype, device=rotations.device).repeat(
        rotations.shape[0], 1, 1
    )
    T[:, :3, :3] = rotations
    T[:, :3, 3] = positions
    return T


def _batch_of(name: str, values: Tensor, positions: Tensor, width: int) -> tuple[Tensor, Tensor]:
    """``values (..., width)`` and ``positions (..., 3)`` of one batch shape, flattened."""
    check_tensor("positions", positions, ("...", 3))
    check_tensor(name, values, ("...", width))
    if values.shape[:-1] != positions.shape[:-1]:
        raise ValueError(
            f"{name}: expected the batch shape of positions {tuple(positions.shape[:-1])}, got "
            f"{tuple(values.shape[:-1])}"
        )
    if values.dtype != positions.dtype or values.device != positions.device:
        raise ValueError(
            f"{name}: expected dtype {positions.dtype} on {positions.device} (as positions), got "
            f"dtype {values.dtype} on {values.device}"
        )
    return values.reshape(-1, width), positions.reshape(-1, 3)


def frames_from_quaternions(
    positions: Tensor,
    quaternions: Tensor,
    *,
    order: QuaternionOrder,
    tolerance: float = ROUNDED_TOLERANCE,
) -> Tensor:
    """Frames of positions and unit quaternions.

    Args:
        positions: ``(..., 3)``.
        quaternions: ``(..., 4)`` in ``order``: ``"wxyz"`` (scalar first: ABB RAPID's
            ``q1..q4``, many trackers' exports) or ``"xyzw"`` (scalar last: ROS messages,
            scipy). No default: the two are a classic source of silent errors.
        tolerance: how far a quaternion's norm may be from 1 (rounding in the file) before it
            is refused; within it, each is normalised.

    Returns:
        ``(..., 4, 4)``; ``q`` and ``-q`` give the same frame.

    Raises:
        ValueError: an unknown order, mismatched shapes, or a quaternion whose norm is off 1 by
            more than ``tolerance`` (named by its index: a wrong column, or angles).
    """
    if order not in ("wxyz", "xyzw"):
        raise ValueError(f"order: expected 'wxyz' or 'xyzw', got {order!r}")
    q, p = _batch_of("quaternions", quaternions, positions, 4)
    if order == "xyzw":
        q = q[:, [3, 0, 1, 2]]
    norm = q.norm(dim=-1)
    off = (norm - 1).abs() > tolerance
    if bool(off.any()):
        i = int(torch.nonzero(off)[0, 0])
        raise ValueError(
            f"quaternions: expected unit quaternions (norm 1 within {tolerance:g}), got norm "
            f"{float(norm[i]):.6g} at index {i} ({int(off.sum())} such): a column missing or "
            "swapped, or not a quaternion"
        )
    w, x, y, z = (q / norm[:, None]).unbind(-1)
    R = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).unflatten(-1, (3, 3))  # fmt: skip
    return unflatten_batch(_homogeneous(R, p), tuple(positions.shape[:-1]))


def _about(axis: str, angle: Tensor) -> Tensor:
    """Rotations ``(N, 3, 3)`` by ``angle (N,)`` about the base axis ``"x"``, ``"y"`` or ``"z"``."""
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    rows = {
        "x": [one, zero, zero, zero, c, -s, zero, s, c],
        "y": [c, zero, s, zero, one, zero, -s, zero, c],
        "z": [c, -s, zero, s, c, zero, zero, zero, one],
    }[axis]
    return torch.stack(rows, -1).unflatten(-1, (3, 3))


def frames_from_euler(
    positions: Tensor,
    angles: Tensor,
    axes: str,
    *,
    kind: EulerKind,
    degrees: bool = False,
) -> Tensor:
    """Frames of positions and three Euler angles about ``axes``, in the order given.

    ``kind="extrinsic"``: the angles turn about the fixed axes in turn, ``R = R_c(gamma)
    R_b(beta) R_a(alpha)`` for ``axes = "abc"`` and angles ``(alpha, beta, gamma)``;
    ``"intrinsic"``: about the axes as turned so far, ``R = R_a(alpha) R_b(beta) R_c(gamma)``.
    Common names: URDF's ``rpy`` and FANUC's ``W, P, R`` are ``"xyz"`` extrinsic (``R =
    Rz(R) Ry(P) Rx(W)``); KUKA's ``A, B, C`` are ``"zyx"`` intrinsic (``R = Rz(A) Ry(B)
    Rx(C)``). Proper Euler axes (``"zyz"``, ``"zxz"``, ...) are taken too.

    Args:
        positions: ``(..., 3)``.
        angles: ``(..., 3)`` in the order of ``axes``.
        axes: three of ``"x"``, ``"y"``, ``"z"``, no two consecutive ones alike.
        kind: ``"intrinsic"`` or ``"extrinsic"``; no default, the classic source of errors.
        degrees: the angles are in degrees.

    Returns:
        ``(..., 4, 4)``.
    """
    valid = len(axes) == 3 and set(axes) <= set("xyz") and axes[0] != axes[1] and axes[1] != axes[2]
    if not valid:
        raise ValueError(
            f"axes: expected three of 'x', 'y', 'z' with no two consecutive alike ('xyz', "
            f"'zyx', 'zyz', ...), got {axes!r}"
        )
    if kind not in ("intrinsic", "extrinsic"):
        raise ValueError(f"kind: expected 'intrinsic' or 'extrinsic', got {kind!r}")
    a, p = _batch_of("angles", angles, positions, 3)
    if degrees:
        a = torch.deg2rad(a)
    turns = [_about(axis, angle) for axis, angle in zip(axes, a.unbind(-1), strict=True)]
    first, second, third = turns if kind == "intrinsic" else turns[::-1]
    return unflatten_batch(_homogeneous(first @ second @ third, p), tuple(positions.shape[:-1]))


def frames_from_points(points: Tensor, reference: Tensor, *, tolerance: float = 1e-3) -> Tensor:
    """The tool frames that carry reflectors from where they sit on the tool to where they were
    measured: the rigid motion (rotation and translation, no scale) that fits each set of points
    best in least squares (Kabsch's SVD, its reflection excluded).

    Args:
        points: ``(..., k, 3)`` the measured positions of ``k >= 3`` reflectors.
        reference: ``(k, 3)`` the same reflectors in the tool frame, in the same order and unit.
            Any frame fixed to the tool will do for learning (the learned chain's tool absorbs
            it): the points of one measurement, ``points[0]``, make that pose the tool frame.
        tolerance: the largest distance (the points' unit; 1 mm for metres) a measured point may
            lie from the fitted reference point: reflectors measure to hundredths of a
            millimetre, so a point farther off is a swapped or moved reflector, or a unit
            mismatch.

    Returns:
        ``(..., 4, 4)``: ``points[..., j, :] = R reference[j] + t``.

    Raises:
        ValueError: fewer than three points, collinear reference points (their rotation about
            the line is not determined), or a frame whose points do not fit the reference
            (named with its point and distance).
    """
    check_tensor("points", points, ("...", None, 3))
    k = points.shape[-2]
    check_tensor("reference", reference, (k, 3))
    if k < 3:
        raise ValueError(f"points: expected at least 3 points per frame, got {k}")
    if reference.dtype != points.dtype or reference.device != points.device:
        raise ValueError(
            f"reference: expected dtype {points.dtype} on {points.device} (as points), got "
            f"dtype {reference.dtype} on {reference.device}"
        )
    centred = reference - reference.mean(0)
    spread = torch.linalg.svdvals(centred)  # (3,)
    if float(spread[1]) <= 1e-6 * float(spread[0]):
        raise ValueError(
            "reference: expected points not on one line (the rotation about it is not "
            f"determined), got singular values {spread.tolist()}"
        )
    P, batch = flatten_batch(points, 2)  # (N, k, 3)
    P_mean = P.mean(1, keepdim=True)
    H = centred.mT @ (P - P_mean)  # (N, 3, 3): sum of r_j p_j^T
    R = nearest_rotation(H.mT)  # (N, 3, 3): Kabsch, a reflection excluded
    t = P_mean[:, 0] - (R @ reference.mean(0)[:, None])[..., 0]  # (N, 3)
    misfit = ((reference @ R.mT + t[:, None]) - P).norm(dim=-1)  # (N, k)
    bad = misfit.amax(-1) > tolerance
    if bool(bad.any()):
        i = int(torch.nonzero(bad)[0, 0])
        j = int(misfit[i].argmax())
        raise ValueError(
            f"points: frame {i}'s point {j} lies {float(misfit[i, j]):.4g} from the fitted "
            f"reference (tolerance {tolerance:g}; {int(bad.sum())} frame(s) beyond it): a "
            "reflector swapped or moved, or points and reference in different units"
        )
    return unflatten_batch(_homogeneous(R, t), batch)


def orthonormalised(frames: Tensor, tolerance: float = ROUNDED_TOLERANCE) -> Tensor:
    """Frames with their rotations made exact: the nearest rotation (the polar factor, by SVD)
    and the bottom row ``[0, 0, 0, 1]``, for frames read back from a file of few decimals.

    Args:
        frames: ``(..., 4, 4)``.
        tolerance: the largest change of an entry allowed; 6 decimals change entries by
            about ``1e-6``. A matrix farther from a rotation is not one rounded: refused.

    Returns:
        ``(..., 4, 4)`` that the library's frame checks take.

    Raises:
        ValueError: a frame whose rotation (or bottom row) is farther than ``tolerance`` from
            one, or a reflection (``det R < 0``): named by its (flattened) index.
    """
    check_tensor("frames", frames, ("...", 4, 4))
    T, batch = flatten_batch(frames, 2)
    reflection = torch.linalg.det(T[:, :3, :3]) < 0
    if bool(reflection.any()):
        i = int(torch.nonzero(reflection)[0, 0])
        raise ValueError(
            f"frames: frame {i} is a reflection (det R < 0), not a rotation "
            f"({int(reflection.sum())} such): a left-handed frame, or an axis negated"
        )
    R = nearest_rotation(T[:, :3, :3])
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=T.dtype, device=T.device)
    change = torch.maximum(
        (R - T[:, :3, :3]).abs().flatten(1).amax(-1), (T[:, 3] - bottom).abs().amax(-1)
    )
    bad = change > tolerance
    if bool(bad.any()):
        i = int(torch.nonzero(bad)[0, 0])
        raise ValueError(
            f"frames: frame {i} is {float(change[i]):.3g} from a rotation with bottom row "
            f"[0, 0, 0, 1] (tolerance {tolerance:g}; {int(bad.sum())} frame(s) beyond it): not "
            "a rounded frame (a transposed, scaled or garbled matrix?)"
        )
    out = T.clone()
    out[:, :3, :3] = R
    out[:, 3] = bottom
    return unflatten_batch(out, batch)
