"""Frames as trackers export them (torch_psom.tracker), each checked against an independent
formula: rotations composed from Rodrigues' elementary turns, and scipy where it is installed."""

from __future__ import annotations

import math

import pytest
import torch

from torch_psom._checks import check_frames
from torch_psom.pose import rotation_matrix
from torch_psom.tracker import (
    frames_from_euler,
    frames_from_points,
    frames_from_quaternions,
    orthonormalised,
)

AXES = {"x": 0, "y": 1, "z": 2}


def turn(axis: str, angle: torch.Tensor) -> torch.Tensor:
    """Rotations ``(N, 3, 3)`` about a base axis by Rodrigues' formula (not the module's)."""
    unit = torch.zeros(angle.shape[0], 3, dtype=angle.dtype)
    unit[:, AXES[axis]] = 1.0
    return rotation_matrix(unit * angle[:, None])


def random_frames(count: int, generator: torch.Generator) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64).repeat(count, 1, 1)
    T[:, :3, :3] = rotation_matrix(torch.randn(count, 3, generator=generator, dtype=torch.float64))
    T[:, :3, 3] = torch.randn(count, 3, generator=generator, dtype=torch.float64)
    return T


@pytest.mark.parametrize("order", ["wxyz", "xyzw"])
def test_a_quaternion_is_the_turn_about_its_axis_by_twice_its_angle(
    order: str, generator: torch.Generator
) -> None:
    axis = torch.nn.functional.normalize(
        torch.randn(20, 3, generator=generator, dtype=torch.float64)
    )
    angle = (torch.rand(20, generator=generator, dtype=torch.float64) * 2 - 1) * math.pi
    q = torch.cat([torch.cos(angle / 2)[:, None], torch.sin(angle / 2)[:, None] * axis], -1)
    if order == "xyzw":
        q = q[:, [1, 2, 3, 0]]
    positions = torch.randn(20, 3, generator=generator, dtype=torch.float64)
    T = frames_from_quaternions(positions, q, order=order)  # type: ignore[arg-type]
    torch.testing.assert_close(T[:, :3, :3], rotation_matrix(angle[:, None] * axis))
    torch.testing.assert_close(T[:, :3, 3], positions)
    torch.testing.assert_close(frames_from_quaternions(positions, -q, order=order), T)  # type: ignore[arg-type]


def test_quaternions_agree_with_scipy(generator: torch.Generator) -> None:
    rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    q = torch.randn(10, 4, generator=generator, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    T = frames_from_quaternions(torch.zeros(10, 3, dtype=torch.float64), q, order="xyzw")
    expected = torch.as_tensor(rotation.from_quat(q.numpy()).as_matrix())  # scalar last
    torch.testing.assert_close(T[:, :3, :3], expected)


def test_rounded_quaternions_are_taken_and_others_refused(generator: torch.Generator) -> None:
    q = torch.randn(50, 4, generator=generator, dtype=torch.float64)
    q = torch.round(q / q.norm(dim=-1, keepdim=True), decimals=6)
    T = frames_from_quaternions(torch.zeros(50, 3, dtype=torch.float64), q, order="wxyz")
    check_frames("T", T)  # exact rotations
    q[7] *= 1.01
    with pytest.raises(ValueError, match=r"quaternions: expected unit quaternions .*index 7"):
        frames_from_quaternions(torch.zeros(50, 3, dtype=torch.float64), q, order="wxyz")
    with pytest.raises(ValueError, match=r"order: expected 'wxyz' or 'xyzw', got 'xyz'"):
        frames_from_quaternions(torch.zeros(1, 3), torch.ones(1, 4) / 2, order="xyz")  # type: ignore[arg-type]


@pytest.mark.parametrize("axes", ["xyz", "zyx", "zyz", "xzx", "yxz"])
@pytest.mark.parametrize("kind", ["intrinsic", "extrinsic"])
def test_euler_angles_compose_elementary_turns(
    axes: str, kind: str, generator: torch.Generator
) -> None:
    angles = (torch.rand(12, 3, generator=generator, dtype=torch.float64) * 2 - 1) * math.pi
    positions = torch.randn(12, 3, generator=generator, dtype=torch.float64)
    T = frames_from_euler(positions, angles, axes, kind=kind)  # type: ignore[arg-type]
    a, b, c = (turn(axis, angles[:, i]) for i, axis in enumerate(axes))
    # Intrinsic: about the turned axes, each turn on the right; extrinsic: about the fixed axes,
    # each on the left.
    expected = a @ b @ c if kind == "intrinsic" else c @ b @ a
    torch.testing.assert_close(T[:, :3, :3], expected)
    torch.testing.assert_close(T[:, :3, 3], positions)
    degrees = frames_from_euler(positions, torch.rad2deg(angles), axes, kind=kind, degrees=True)  # type: ignore[arg-type]
    torch.testing.assert_close(degrees, T)


@pytest.mark.parametrize("axes", ["xyz", "zxz"])
def test_euler_angles_agree_with_scipy(axes: str, generator: torch.Generator) -> None:
    rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    angles = (torch.rand(8, 3, generator=generator, dtype=torch.float64) * 2 - 1) * 3
    zeros = torch.zeros(8, 3, dtype=torch.float64)
    # scipy: lower case extrinsic, upper case intrinsic.
    for kind, seq in (("extrinsic", axes), ("intrinsic", axes.upper())):
        expected = torch.as_tensor(rotation.from_euler(seq, angles.numpy()).as_matrix())
        T = frames_from_euler(zeros, angles, axes, kind=kind)  # type: ignore[arg-type]
        torch.testing.assert_close(T[:, :3, :3], expected)


def test_the_named_controller_conventions() -> None:
    # KUKA's A, B, C (intrinsic zyx) are URDF's rpy / FANUC's W, P, R (extrinsic xyz) reversed.
    angles = torch.tensor([[0.3, -0.7, 1.1]], dtype=torch.float64)
    zeros = torch.zeros(1, 3, dtype=torch.float64)
    kuka = frames_from_euler(zeros, angles, "zyx", kind="intrinsic")
    fanuc = frames_from_euler(zeros, angles.flip(-1), "xyz", kind="extrinsic")
    torch.testing.assert_close(kuka, fanuc)


def test_euler_refusals() -> None:
    zeros = torch.zeros(2, 3)
    with pytest.raises(ValueError, match=r"axes: expected three of 'x', 'y', 'z'.*got 'xxy'"):
        frames_from_euler(zeros, zeros, "xxy", kind="intrinsic")
    with pytest.raises(ValueError, match=r"kind: expected 'intrinsic' or 'extrinsic', got 'fixed'"):
        frames_from_euler(zeros, zeros, "xyz", kind="fixed")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"angles: expected the batch shape of positions \(2,\)"):
        frames_from_euler(zeros, torch.zeros(3, 3), "xyz", kind="intrinsic")


def test_points_give_the_rigid_motion_of_their_reference(generator: torch.Generator) -> None:
    reference = torch.tensor(
        [[0.05, 0.0, 0.0], [0.0, 0.07, 0.0], [-0.04, -0.03, 0.01], [0.0, 0.0, 0.06]],
        dtype=torch.float64,
    )
    T = random_frames(30, generator)
    points = reference @ T[:, :3, :3].mT + T[:, None, :3, 3]  # (30, 4, 3)
    torch.testing.assert_close(frames_from_points(points, reference), T)
    # Three points suffice; noise of a tracker (20 micrometres) moves the frame by about as much.
    noisy = points[:, :3] + 2e-5 * torch.randn(30, 3, 3, generator=generator, dtype=torch.float64)
    fitted = frames_from_points(noisy, reference[:3])
    assert float((fitted[:, :3, 3] - T[:, :3, 3]).norm(dim=-1).max()) < 2e-4
    check_frames("fitted", fitted)


def test_points_that_do_not_fit_are_refused(generator: torch.Generator) -> None:
    reference = torch.tensor([[0.05, 0.0, 0.0], [0.0, 0.07, 0.0], [0.0, 0.0, 0.06]],
                             dtype=torch.float64)  # fmt: skip
    T = random_frames(5, generator)
    points = reference @ T[:, :3, :3].mT + T[:, None, :3, 3]
    swapped = points.clone()
    swapped[3] = points[3, [1, 0, 2]]
    with pytest.raises(ValueError, match=r"points: frame 3's point \d lies .* a reflector swapped"):
        frames_from_points(swapped, reference)
    # The mirror image of points off one plane is no rigid motion of them: refused, not
    # reflected (three points are always in a plane, where a mirror image is a half turn).
    solid = torch.cat([reference, torch.tensor([[0.01, 0.02, 0.05]], dtype=torch.float64)])
    with pytest.raises(ValueError, match=r"points: frame 0's point"):
        frames_from_points(-solid[None], solid)
    with pytest.raises(ValueError, match=r"reference: expected points not on one line"):
        frames_from_points(points, reference[:, :1] * torch.ones(1, 3, dtype=torch.float64))


def test_six_decimal_frames_are_orthonormalised_and_garbage_refused(
    generator: torch.Generator,
) -> None:
    T = random_frames(200, generator)
    read = torch.round(T, decimals=6)  # what a CSV of 6 decimals gives back
    with pytest.raises(ValueError, match=r"T: expected rotations .*torch_psom.tracker.orthonormal"):
        check_frames("T", read)
    exact = orthonormalised(read)
    check_frames("exact", exact)
    assert float((exact - T).abs().max()) < 2e-6
    assert float((exact - read).abs().max()) < 2e-6
    batch = orthonormalised(read.reshape(20, 10, 4, 4))  # any leading dims
    torch.testing.assert_close(batch.reshape(200, 4, 4), exact)
    scaled = read.clone()
    scaled[17, :3, :3] *= 1.01
    with pytest.raises(ValueError, match=r"frames: frame 17 is 0.0\d+ from a rotation"):
        orthonormalised(scaled)
    scaled = exact.clone()
    scaled[17, :3, :3] *= 1.01
    with pytest.raises(ValueError, match=r"T: expected rotations .*in frame 17$"):
        check_frames("T", scaled)  # no hint to orthonormalise what is not a rotation
    mirrored = read.clone()
    mirrored[4, :3, 0] *= -1
    with pytest.raises(ValueError, match=r"frames: frame 4 is a reflection"):
        orthonormalised(mirrored)
