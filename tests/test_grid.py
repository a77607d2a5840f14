"""Finding the grid in raw joint values: nodes, repeats, stray and missing samples, and logs
that are no grid at all."""

from __future__ import annotations

import re

import torch

from torch_psom.grid import find_grid, grid_mean

JOINTS = ["joint 1", "joint 2", "joint 3"]


def grid(*axes: list[float]) -> torch.Tensor:
    tensors = [torch.tensor(a, dtype=torch.float64) for a in axes]
    return torch.stack(torch.meshgrid(*tensors, indexing="ij"), -1).reshape(-1, len(axes))


def test_nodes_of_shuffled_rows_with_jitter_below_the_tolerance(generator) -> None:
    joints = grid([0.0, 0.5, 1.5], [-1.0, 2.0])
    rows = torch.randperm(6, generator=generator)
    jitter = 1e-8 * torch.randn(6, 2, generator=generator, dtype=torch.float64)
    found, reason = find_grid(joints[rows] + jitter, 1e-6, ["joint 1", "joint 2"], "the grid")
    assert found is not None and reason == "" and not found.exact
    torch.testing.assert_close(found.nodes[0], torch.tensor([0.0, 0.5, 1.5], dtype=torch.float64))
    torch.testing.assert_close(found.nodes[1], torch.tensor([-1.0, 2.0], dtype=torch.float64))
    for j in range(2):
        at_nodes = found.nodes[j][found.index[:, j]]
        torch.testing.assert_close(at_nodes, joints[rows][:, j], rtol=0, atol=1e-7)
    exact, _ = find_grid(joints[rows], 1e-6, ["joint 1", "joint 2"], "the grid")
    assert exact is not None and exact.exact


def test_grid_mean_averages_repeated_nodes_in_any_order() -> None:
    joints = torch.tensor([[0.0, 1.0], [1.0, 0.0], [0.0, 0.0], [1.0, 1.0], [0.0, 1.0]]).double()
    found, _ = find_grid(joints, 1e-6, ["joint 1", "joint 2"], "the grid")
    assert found is not None
    values = torch.tensor([[1.0], [2.0], [3.0], [4.0], [5.0]], dtype=torch.float64)
    mean = grid_mean(found, values)
    assert mean.shape == (2, 2, 1)
    assert mean[0, 1, 0] == 3.0 and mean[1, 0, 0] == 2.0 and mean[0, 0, 0] == 3.0
    assert found.counts().tolist() == [1, 2, 1, 1]


def test_a_missing_node_is_named_by_its_joints() -> None:
    joints = grid([0.0, 1.0, 2.0], [5.0, 6.0])
    names = ["joint 3", "joint 4"]
    found, reason = find_grid(joints[[0, 1, 2, 3, 5]], 1e-6, names, "robot B's grid")
    assert found is None
    assert "robot B's grid of 3x2 nodes lacks 1 node(s), e.g. (joint 3=2, joint 4=5)" in reason


def test_stray_samples_are_named_with_their_values_and_rows() -> None:
    cube = grid([0.0, 1.0], [0.0, 1.0], [0.0, 1.0])
    joints = torch.cat([cube, cube, torch.tensor([[0.0, 0.3, 1.0]], dtype=torch.float64)])
    found, reason = find_grid(joints, 1e-6, JOINTS, "the grid")
    assert found is None
    assert "joint 2: stray samples: value(s) 0.3 in 1 row(s) [16]" in reason


def test_a_joint_with_one_value_and_chained_values_are_no_grid() -> None:
    found, reason = find_grid(grid([0.0, 1.0], [2.0]), 1e-6, ["joint 1", "joint 2"], "the grid")
    assert found is None and reason == "joint 2 takes one value only, 2"
    joints = grid([0.0, 1.0], [0.0, 1.0, 2.0])  # rows 0-2 have joint 1 at 0
    joints[1, 0], joints[2, 0] = 0.9e-6, 1.8e-6
    found, reason = find_grid(joints, 1e-6, ["joint 1", "joint 2"], "the grid")
    assert found is None and "joint 1: values from 0 to 1.8e-06" in reason and "spread" in reason


def test_scattered_movements_are_no_grid_at_once(generator) -> None:
    # 2048 random movements of 3 joints: a "grid" of their values would have 2048^3 nodes.
    joints = torch.rand(2048, 3, generator=generator, dtype=torch.float64)
    found, reason = find_grid(joints, 1e-6, JOINTS, "robot A's grid")
    assert found is None
    assert re.fullmatch(
        r"robot A's grid of 20\d\dx20\d\dx20\d\d nodes needs at least \d+ movements, got 2048",
        reason,
    )


def test_too_few_rows_for_the_grid_of_their_values() -> None:
    # Every value is seen twice, but the 4x4 grid of them lacks 12 of its nodes.
    joints = torch.tensor([[a, b] for a, b in zip(range(4), [0, 1, 2, 3], strict=True)] * 2)
    found, reason = find_grid(joints.double(), 1e-6, ["joint 1", "joint 2"], "the grid")
    assert found is None and reason.startswith("the grid of 4x4 nodes lacks 12 node(s), e.g.")
