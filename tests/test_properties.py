"""Property tests: pose vectors, frame transforms, the PSOM on random grids, and fit refusing
any plan with a movement missing."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torch_psom import PSOM, ClassicIK, CompositeIK, frame_to_vector, plan, transform_vectors
from torch_psom import vector_to_frame as to_frame

F64 = torch.float64
finite = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False)


@st.composite
def frames(draw: st.DrawFn, count: int = 3) -> torch.Tensor:
    """``(count, 4, 4)`` rigid frames from unit quaternions and translations."""
    q = torch.tensor(draw(st.lists(finite, min_size=4 * count, max_size=4 * count)), dtype=F64)
    q = q.reshape(count, 4)
    q = q + torch.tensor([1e-3, 0.0, 0.0, 0.0], dtype=F64)  # never the zero quaternion
    w, x, y, z = torch.nn.functional.normalize(q, dim=-1).unbind(-1)
    R = torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
    t = torch.tensor(draw(st.lists(finite, min_size=3 * count, max_size=3 * count)), dtype=F64)
    T = torch.eye(4, dtype=F64).repeat(count, 1, 1)
    T[:, :3, :3], T[:, :3, 3] = R, t.reshape(count, 3)
    return T


@settings(max_examples=60, deadline=None)
@given(frames())
def test_pose_vector_round_trip(T: torch.Tensor) -> None:
    torch.testing.assert_close(to_frame(frame_to_vector(T)), T, rtol=0, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(frames(), frames())
def test_transforming_pose_vectors_is_composing_frames(A: torch.Tensor, B: torch.Tensor) -> None:
    moved = transform_vectors(A, frame_to_vector(B))
    torch.testing.assert_close(moved, frame_to_vector(A @ B), rtol=0, atol=1e-12)
    rotated = transform_vectors(A, frame_to_vector(B), translate=False)
    expected = frame_to_vector(A @ B) - torch.cat([A[:, :3, 3], torch.zeros(3, 6, dtype=F64)], -1)
    torch.testing.assert_close(rotated, expected, rtol=0, atol=1e-12)


@st.composite
def grids(draw: st.DrawFn) -> list[torch.Tensor]:
    """1 to 3 axes of 2 to 6 strictly increasing nodes with random gaps."""
    axes = []
    for _ in range(draw(st.integers(1, 3))):
        gaps = draw(st.lists(st.floats(0.05, 2.0), min_size=1, max_size=5))
        start = draw(st.floats(-2.0, 2.0))
        axes.append(torch.tensor([start, *gaps], dtype=F64).cumsum(0))
    return axes


@settings(max_examples=60, deadline=None)
@given(grids(), st.integers(0, 2**31 - 1), st.sampled_from([None, 2, 3]))
def test_psom_partition_of_unity_and_node_exactness(
    axes: list[torch.Tensor], seed: int, local: int | None
) -> None:
    generator = torch.Generator().manual_seed(seed)
    shape = tuple(a.shape[0] for a in axes)
    lower = torch.stack([a[0] for a in axes])
    upper = torch.stack([a[-1] for a in axes])
    s = lower + (upper - lower) * torch.rand(50, len(axes), generator=generator, dtype=F64)
    ones = PSOM(axes, torch.ones(*shape, 1, dtype=F64), local)
    value, slope = ones.value_and_jacobian(s)
    torch.testing.assert_close(value, torch.ones_like(value), rtol=0, atol=1e-9)
    torch.testing.assert_close(slope, torch.zeros_like(slope), rtol=0, atol=1e-8)
    weights = torch.randn(*shape, 4, generator=generator, dtype=F64)
    psom = PSOM(axes, weights, local)
    at_nodes = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes))
    assert torch.equal(psom(at_nodes), weights.reshape(-1, 4))  # exactly, not approximately


@pytest.fixture(scope="module")
def measured(puma):
    from torch_psom.virtual import VirtualSplit

    joints = plan.paired_grid(puma.joint_ranges, 3, 3)  # 27 movements, each node once
    return (joints, *VirtualSplit(puma, 3).measure(joints))


@pytest.mark.parametrize("row", range(27))  # every row, not a sample of them
def test_fit_refuses_a_plan_with_any_one_movement_missing(puma, measured, row: int) -> None:
    joints, end, mid = measured
    keep = torch.arange(27) != row
    # The paper's PSOM needs the grid: the missing node is named.
    with pytest.raises(ValueError, match=r"lacks 1 node\(s\), e\.g\. \(joint \d="):
        CompositeIK.fit(joints[keep], end[keep], mid[keep], k=3, basis="lagrange")
    # The smallest trigonometric basis needs as many movements as it has functions.
    with pytest.raises(ValueError, match=r"fourier degree 1 \(27 functions\) needs at least 27"):
        CompositeIK.fit(joints[keep], end[keep], mid[keep], k=3)
    full = plan.full_grid(puma.joint_ranges, 2)  # 64 movements
    keep = torch.arange(64) != row
    with pytest.raises(ValueError, match=r"the arm's grid of 2x2x2x2x2x2 nodes lacks 1 node"):
        ClassicIK.fit(full[keep], puma.fk(full[keep]), basis="lagrange")
