from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torch_psom import (
    frame_to_vector,
    orientation_error_deg,
    position_error_mm,
    transform_vectors,
    vector_to_frame,
)
from torch_psom.pose import interpolate_frames, rotation_matrix, rotation_vector


def random_frames(n: int, generator: torch.Generator) -> torch.Tensor:
    """Random rigid frames (n, 4, 4), rotations from QR of Gaussian matrices."""
    Q, R = torch.linalg.qr(torch.randn(n, 3, 3, generator=generator, dtype=torch.float64))
    Q = Q * torch.sign(torch.diagonal(R, dim1=-2, dim2=-1))[:, None, :]
    Q[:, :, 0] *= torch.det(Q)[:, None]  # proper rotations
    T = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    T[:, :3, :3] = Q
    T[:, :3, 3] = torch.randn(n, 3, generator=generator, dtype=torch.float64)
    return T


def rot_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    T = torch.eye(4, dtype=torch.float64)
    T[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    return T


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 16))
def test_pose_vector_round_trip(seed: int, n: int) -> None:
    T = random_frames(n, torch.Generator().manual_seed(seed))
    v = frame_to_vector(T)
    assert v.shape == (n, 9)
    torch.testing.assert_close(vector_to_frame(v), T, atol=1e-12, rtol=0)


def test_vector_layout_is_position_then_last_two_columns() -> None:
    T = random_frames(1, torch.Generator().manual_seed(3))[0]
    v = frame_to_vector(T)
    torch.testing.assert_close(v, torch.cat([T[:3, 3], T[:3, 1], T[:3, 2]]))


def test_vector_to_frame_reorthonormalises_interpolated_vectors(generator: torch.Generator) -> None:
    T = random_frames(32, generator)
    v = frame_to_vector(T) + 1e-3 * torch.randn(32, 9, generator=generator, dtype=torch.float64)
    F = vector_to_frame(v)
    R = F[:, :3, :3]
    torch.testing.assert_close(R.mT @ R, torch.eye(3, dtype=torch.float64).expand(32, 3, 3))
    torch.testing.assert_close(torch.det(R), torch.ones(32, dtype=torch.float64))
    assert orientation_error_deg(F, T).max() < 0.2


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_transform_vectors_is_the_frame_product(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    A, F = random_frames(5, g), random_frames(5, g)
    torch.testing.assert_close(
        transform_vectors(A, frame_to_vector(F)), frame_to_vector(A @ F), atol=1e-12, rtol=0
    )


def test_transform_vectors_broadcasts_one_frame_over_many(generator: torch.Generator) -> None:
    A, F = random_frames(1, generator)[0], random_frames(7, generator)
    torch.testing.assert_close(transform_vectors(A, frame_to_vector(F)), frame_to_vector(A @ F))


def test_transform_without_translation_acts_on_derivatives(generator: torch.Generator) -> None:
    # d/dt of the pose vector of A @ F(t) is the rotated derivative of F's pose vector.
    A = random_frames(1, generator)[0]
    F0, F1 = random_frames(2, generator)
    h = 1e-6
    dv = (frame_to_vector(F0 + h * (F1 - F0)) - frame_to_vector(F0)) / h
    d_moved = (frame_to_vector(A @ (F0 + h * (F1 - F0))) - frame_to_vector(A @ F0)) / h
    torch.testing.assert_close(
        transform_vectors(A, dv, translate=False), d_moved, atol=1e-8, rtol=0
    )


@pytest.mark.parametrize("angle_deg", [1e-7, 0.5, 45.0, 179.0])
def test_orientation_error_of_a_known_rotation(angle_deg: float) -> None:
    T = random_frames(1, torch.Generator().manual_seed(0))[0]
    err = orientation_error_deg(T, T @ rot_z(math.radians(angle_deg)))
    assert err.item() == pytest.approx(angle_deg, rel=1e-8)


def test_position_error_in_mm() -> None:
    a, b = torch.eye(4, dtype=torch.float64), torch.eye(4, dtype=torch.float64)
    b[:3, 3] = torch.tensor([0.003, 0.0, 0.004], dtype=torch.float64)
    assert position_error_mm(a, b).item() == pytest.approx(5.0)


def test_bad_shapes() -> None:
    with pytest.raises(ValueError, match=r"T: expected shape \(\.\.\., 4, 4\), got \(3, 3\)"):
        frame_to_vector(torch.eye(3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"v: expected shape \(\.\.\., 9\)"):
        vector_to_frame(torch.zeros(2, 6, dtype=torch.float64))


def test_composing_pose_vectors_is_the_frame_product_and_its_jacobian_is_exact(
    generator: torch.Generator,
) -> None:
    from torch_psom.pose import compose_vectors

    A, B = random_frames(6, generator), random_frames(6, generator)
    w, _, _ = compose_vectors(frame_to_vector(A), frame_to_vector(B))
    torch.testing.assert_close(w, frame_to_vector(A @ B), atol=1e-12, rtol=0)
    # Interpolated vectors are not rotations; the derivatives hold for any vectors.
    u = torch.randn(6, 9, generator=generator, dtype=torch.float64)
    v = torch.randn(6, 9, generator=generator, dtype=torch.float64)
    du = torch.randn(6, 2, 9, generator=generator, dtype=torch.float64)  # two directions of u
    dv = torch.randn(6, 3, 9, generator=generator, dtype=torch.float64)
    _, dw_u, dw_v = compose_vectors(u, v, du, dv)
    for i in range(6):
        J_u = torch.autograd.functional.jacobian(lambda a, b=v[i]: compose_vectors(a, b)[0], u[i])
        J_v = torch.autograd.functional.jacobian(lambda b, a=u[i]: compose_vectors(a, b)[0], v[i])
        torch.testing.assert_close(dw_u[i], du[i] @ J_u.T, atol=1e-12, rtol=0)
        torch.testing.assert_close(dw_v[i], dv[i] @ J_v.T, atol=1e-12, rtol=0)


def test_rotation_vector_inverts_rodrigues_up_to_a_half_turn(generator: torch.Generator) -> None:
    axes = torch.randn(500, 3, generator=generator, dtype=torch.float64)
    axes = axes / axes.norm(dim=-1, keepdim=True)
    angles = torch.rand(500, 1, generator=generator, dtype=torch.float64) * math.pi
    angles[:3] = torch.tensor([[0.0], [1e-10], [math.pi - 1e-9]], dtype=torch.float64)
    w = axes * angles
    torch.testing.assert_close(rotation_vector(rotation_matrix(w)), w, atol=1e-8, rtol=0)
    far = rotation_vector(rotation_matrix(w[:100]))  # away from a half turn: to rounding
    torch.testing.assert_close(far[3:], w[3:100], atol=1e-12, rtol=0)


def test_interpolated_frames_go_from_start_to_end_on_one_arc(generator: torch.Generator) -> None:
    start, end = torch.eye(4, dtype=torch.float64), torch.eye(4, dtype=torch.float64)
    end[:3, :3] = rotation_matrix(torch.tensor([0.0, 0.0, 1.2], dtype=torch.float64))
    end[:3, 3] = torch.tensor([0.3, -0.1, 0.2], dtype=torch.float64)
    t = torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64)
    frames = interpolate_frames(start, end, t)
    torch.testing.assert_close(frames[0], start)
    torch.testing.assert_close(frames[2], end)
    half = rotation_matrix(torch.tensor([0.0, 0.0, 0.6], dtype=torch.float64))
    torch.testing.assert_close(frames[1, :3, :3], half)
    torch.testing.assert_close(frames[1, :3, 3], end[:3, 3] / 2)
