"""Pose vectors: the paper's 9-number code of a frame, and pose errors.

A frame ``T = [[R, t], [0, 1]]`` is coded as ``(t, R[:, 1], R[:, 2])``: the position in metres,
then the last two columns of the rotation. Six rotation entries are continuous and determine
``R`` everywhere (Section VII); metres balance position and orientation in the cost.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torch_psom._checks import check_tensor

POSE_DIM = 9
# The weight of squared metres against the six squared rotation entries in every pose-vector
# distance the library minimises or judges (fits, solves, calibration). 1 balances them
# (Section III); 4 favours position where a model cannot match both: at 64-4096 PUMA movements
# it halves the largest position error for 3 % more orientation error.
POSITION_WEIGHT = 4.0


def pose_weights(
    position_weight: float = POSITION_WEIGHT,
    *,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> Tensor:
    """``(9,)`` the weights of a pose vector's squared components: ``position_weight`` on the
    position (metres), 1 on the six rotation entries."""
    p = torch.ones(POSE_DIM, dtype=dtype, device=device)
    p[:3] = position_weight
    return p


def frame_to_vector(T: Tensor) -> Tensor:
    """``T: (..., 4, 4)`` -> pose vectors ``(..., 9)``: ``(t, R[:, 1], R[:, 2])``."""
    check_tensor("T", T, ("...", 4, 4))
    return pose_vectors(T)


def pose_vectors(T: Tensor) -> Tensor:
    """:func:`frame_to_vector` without the input check (no host sync: for compiled code)."""
    return torch.cat([T[..., :3, 3], T[..., :3, 1], T[..., :3, 2]], -1)


def vector_to_frame(v: Tensor) -> Tensor:
    """Pose vectors ``(..., 9)`` -> frames ``(..., 4, 4)``.

    Interpolated vectors need not hold orthonormal columns: ``z`` is normalised, ``x = y x z``
    (the first column by cross product) is normalised, and ``y = z x x`` restores orthogonality.
    """
    check_tensor("v", v, ("...", POSE_DIM))
    return pose_frames(v)


def pose_frames(v: Tensor) -> Tensor:
    """:func:`vector_to_frame` without the input check (no host sync: for compiled code)."""
    t, y, z = v[..., :3], v[..., 3:6], v[..., 6:9]
    z = torch.nn.functional.normalize(z, dim=-1)
    x = torch.nn.functional.normalize(torch.linalg.cross(y, z, dim=-1), dim=-1)
    y = torch.linalg.cross(z, x, dim=-1)
    T = v.new_zeros(*v.shape[:-1], 4, 4)
    T[..., :3, 0], T[..., :3, 1], T[..., :3, 2], T[..., :3, 3] = x, y, z, t
    T[..., 3, 3] = 1.0
    return T


def rotate_vectors(R: Tensor, v: Tensor) -> Tensor:
    """Each 3-vector of pose vectors ``v (..., 9)`` (position, y and z columns) turned by the
    rotations ``R (..., 3, 3)``: how a frame ``T`` acts on derivatives of pose vectors, and on
    pose vectors but for the translation. Shapes broadcast."""
    return (v.unflatten(-1, (3, 3)) @ R.mT).flatten(-2)


def transform_vectors(T: Tensor, v: Tensor, translate: bool = True) -> Tensor:
    """Pose vectors of ``T @ F`` for frames ``F`` coded by ``v``: ``T (..., 4, 4)``, ``v (..., 9)``.

    This is the map ``TR(X, Omega)`` of Eq. (3) that turns NB into NB'. It is affine in ``v``,
    so it commutes with Lagrange interpolation. With ``translate=False`` only the rotation acts
    (:func:`rotate_vectors`), which is how the same map acts on derivatives of pose vectors
    (columns of a Jacobian). Shapes broadcast.
    """
    out = rotate_vectors(T[..., :3, :3], v)
    if translate:  # the position moves by t; the columns only turn
        out = out + torch.nn.functional.pad(T[..., :3, 3], (0, 6))
    return out


def invert_frames(T: Tensor) -> Tensor:
    """Inverse of rigid frames ``T: (..., 4, 4)``: ``[[R^T, -R^T t], [0, 1]]``, exact where a
    general matrix inverse rounds."""
    R, t = T[..., :3, :3], T[..., :3, 3:]
    out = torch.zeros_like(T)
    out[..., :3, :3] = R.mT
    out[..., :3, 3:] = -(R.mT @ t)
    out[..., 3, 3] = 1.0
    return out


def position_error_mm(T_a: Tensor, T_b: Tensor) -> Tensor:
    """Euclidean distance between the origins of frames ``(..., 4, 4)``, in mm: ``(...)``."""
    return 1000.0 * (T_a[..., :3, 3] - T_b[..., :3, 3]).norm(dim=-1)


def orientation_error_deg(T_a: Tensor, T_b: Tensor) -> Tensor:
    """Rotation angle of ``R_a^T R_b`` in degrees, for frames ``(..., 4, 4)``: ``(...)``.

    Computed as ``atan2(sin, cos)`` from the skew part and the trace, accurate for tiny angles
    (``acos`` of the trace loses half the digits there).
    """
    R = T_a[..., :3, :3].mT @ T_b[..., :3, :3]
    cos = (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    skew = torch.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    sin = skew.norm(dim=-1) / 2
    return torch.atan2(sin, cos) * (180.0 / math.pi)


def compose_vectors(
    u: Tensor, v: Tensor, du: Tensor | None = None, dv: Tensor | None = None
) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """Pose vector of ``F_u F_v`` for frames coded by ``u, v: (..., 9)``, and its derivatives.

    ``R_u = [y_u x z_u, y_u, z_u]`` takes its first column by cross product, unnormalised: exact
    for rotations, a polynomial (hence smooth) in interpolated vectors. The result is
    ``(t_u + R_u t_v, R_u y_v, R_u z_v)``: linear in ``v``, quadratic in ``u``.

    Args:
        u, v: ``(..., 9)`` pose vectors.
        du: ``(..., k, 9)`` derivatives of ``u`` along ``k`` directions, or None.
        dv: ``(..., l, 9)`` derivatives of ``v`` along ``l`` directions, or None.

    Returns:
        ``(w (..., 9), dw along du (..., k, 9) | None, dw along dv (..., l, 9) | None)``.
    """
    t, y, z = u[..., :3], u[..., 3:6], u[..., 6:9]
    R = torch.stack([torch.linalg.cross(y, z, dim=-1), y, z], -1)  # (..., 3, 3), columns
    blocks = v.unflatten(-1, (3, 3))  # (..., 3, 3): rows t_v, y_v, z_v
    moved = (blocks @ R.mT).flatten(-2)  # rows times R^T: R applied to each block
    w = moved + torch.cat([t, torch.zeros_like(u[..., 3:])], -1)
    dw_v = None if dv is None else (dv.unflatten(-1, (3, 3)) @ R.mT[..., None, :, :]).flatten(-2)
    dw_u = None
    if du is not None:
        dt, dy, dz = du[..., :3], du[..., 3:6], du[..., 6:9]  # (..., k, 3) each
        y_, z_ = y[..., None, :], z[..., None, :]
        dx = torch.linalg.cross(dy, z_.expand_as(dy), dim=-1) + torch.linalg.cross(
            y_.expand_as(dz), dz, dim=-1
        )
        dR = torch.stack([dx, dy, dz], -1)  # (..., k, 3, 3): derivative of R's columns
        dw_u = (blocks[..., None, :, :] @ dR.mT).flatten(-2)
        dw_u = dw_u + torch.cat([dt, torch.zeros_like(du[..., 3:])], -1)
    return w, dw_u, dw_v


def frame_errors(T_a: Tensor, T_b: Tensor) -> tuple[Tensor, Tensor]:
    """Position (mm) and orientation (degrees) errors between frames ``(..., 4, 4)``."""
    return position_error_mm(T_a, T_b), orientation_error_deg(T_a, T_b)


def skew(w: Tensor) -> Tensor:
    """The cross-product matrices ``[w]_x (..., 3, 3)`` of vectors ``w (..., 3)``."""
    x, y, z = w.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).unflatten(-1, (3, 3))


def _exp_coefficients(t2: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``sin t / t``, ``(1 - cos t) / t^2`` and ``(t - sin t) / t^3`` of ``t = sqrt(t2)``, with
    their Taylor series for tiny angles (a zero rotation divides by nothing)."""
    small = t2 < 1e-8
    t = torch.where(small, torch.ones_like(t2), t2).sqrt()
    a = torch.where(small, 1 - t2 / 6, torch.sin(t) / t)
    b = torch.where(small, 0.5 - t2 / 24, (1 - torch.cos(t)) / t.square())
    c = torch.where(small, 1 / 6 - t2 / 120, (t - torch.sin(t)) / (t * t.square()))
    return a, b, c


def rotation_matrix(rotvec: Tensor) -> Tensor:
    """Rodrigues' formula: rotation vectors ``(..., 3)`` (radians) -> matrices ``(..., 3, 3)``."""
    a, b, _ = _exp_coefficients(rotvec.square().sum(-1)[..., None, None])
    K = skew(rotvec)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye + a * K + b * (K @ K)


def so3_right_jacobian(rotvec: Tensor) -> Tensor:
    """The right Jacobian of ``SO(3)``, ``(..., 3, 3)`` at rotation vectors ``(..., 3)``:
    ``d Exp(w + dw) = Exp(w) [J_r(w) dw]_x``, ``J_r = I - (1 - cos t) / t^2 [w]_x + (t - sin t)
    / t^3 [w]_x^2``."""
    _, b, c = _exp_coefficients(rotvec.square().sum(-1)[..., None, None])
    K = skew(rotvec)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye - b * K + c * (K @ K)


def rotation_vector(R: Tensor) -> Tensor:
    """The inverse of :func:`rotation_matrix`: rotation matrices ``(..., 3, 3)`` -> their
    rotation vectors ``(..., 3)`` (angle at most pi), through the unit quaternion (Shepperd's
    choice of its largest component, exact near a half turn too)."""
    trace = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    r21, r12 = R[..., 2, 1], R[..., 1, 2]
    r02, r20 = R[..., 0, 2], R[..., 2, 0]
    r10, r01 = R[..., 1, 0], R[..., 0, 1]
    # Row k is 4 q_k q (w, x, y, z), its diagonal entry 4 q_k^2: the largest is best conditioned.
    candidates = torch.stack([
        torch.stack([1 + trace, r21 - r12, r02 - r20, r10 - r01], -1),
        torch.stack([r21 - r12, 1 + 2 * R[..., 0, 0] - trace, r01 + r10, r02 + r20], -1),
        torch.stack([r02 - r20, r01 + r10, 1 + 2 * R[..., 1, 1] - trace, r12 + r21], -1),
        torch.stack([r10 - r01, r02 + r20, r12 + r21, 1 + 2 * R[..., 2, 2] - trace], -1),
    ], -2)  # fmt: skip
    which = candidates.diagonal(dim1=-2, dim2=-1).argmax(-1)
    q = torch.gather(candidates, -2, which[..., None, None].expand(*which.shape, 1, 4))[..., 0, :]
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[..., :1] < 0, -q, q)  # w >= 0: the angle at most pi
    sine = q[..., 1:].norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(sine, q[..., :1])
    # angle / sin(angle / 2), with its series for tiny angles.
    scale = torch.where(
        sine < 1e-8, 2 / q[..., :1].clamp_min(1e-300), angle / sine.clamp_min(1e-300)
    )
    return scale * q[..., 1:]


def nearest_rotation(M: Tensor) -> Tensor:
    """The rotation nearest ``M (..., 3, 3)`` in the Frobenius norm, a reflection excluded: ``U
    diag(1, 1, det(U V^T)) V^T`` of ``M = U S V^T`` (the polar factor where ``det M > 0``).
    Kabsch's rotation carrying points ``a_j`` to ``b_j`` is that of ``sum_j b_j a_j^T``."""
    U, _, Vh = torch.linalg.svd(M)
    sign = torch.linalg.det(U @ Vh).sign()
    D = torch.ones_like(U[..., 0])
    D[..., 2] = sign
    return (U * D[..., None, :]) @ Vh


def interpolate_frames(start: Tensor, end: Tensor, t: Tensor) -> Tensor:
    """Frames between ``start`` and ``end`` ``(4, 4)`` at fractions ``t (k,)``: positions on the
    line, rotations on the shortest arc (``R_0 exp(t log(R_0^T R_1))``): ``(k, 4, 4)``."""
    relative = rotation_vector(start[:3, :3].mT @ end[:3, :3])  # (3,)
    frames = start.expand(t.shape[0], 4, 4).clone()
    frames[:, :3, :3] = start[:3, :3] @ rotation_matrix(t[:, None] * relative)
    frames[:, :3, 3] = start[:3, 3] + t[:, None] * (end[:3, 3] - start[:3, 3])
    return frames


def twist_frames(twists: Tensor, theta: Tensor) -> Tensor:
    """``exp([xi] theta)``: the rigid motions ``(..., 4, 4)`` of twists ``xi = (w, v) (..., 6)``
    (rotation about ``w``, velocity ``v`` of the origin) turned through ``theta (...)``; shapes
    broadcast. A revolute joint's twist has ``|w| = 1`` and ``v = -w x q`` for a point ``q`` on
    its axis, a prismatic joint's ``w = 0`` and ``|v| = 1``; any twist is a screw motion.
    Differentiable."""
    w = twists[..., :3] * theta[..., None]
    v = twists[..., 3:] * theta[..., None]
    a, b, c = _exp_coefficients(w.square().sum(-1)[..., None, None])
    K = skew(w)
    eye = torch.eye(3, dtype=twists.dtype, device=twists.device)
    KK = K @ K
    R = eye + a * K + b * KK
    V = eye + b * K + c * KK
    top = torch.cat([R, V @ v[..., None]], -1)  # (..., 3, 4)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)
