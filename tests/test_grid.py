"""Finding the grid in raw joint values: nodes, repeats, stray and missing samples."""

from __future__ import annotations

import pytest
import torch

from torch_psom.grid import find_nodes, grid_mean


def grid(*axes: list[float]) -> torch.Tensor:
    tensors = [torch.tensor(a, dtype=torch.float64) for a in axes]
    return torch.stack(torch.meshgrid(*tensors, indexing="ij"), -1).reshape(-1, len(axes))


def test_nodes_of_shuffled_rows_with_jitter_below_the_tolerance(generator) -> None:
    joints = grid([0.0, 0.5, 1.5], [-1.0, 2.0])
    rows = torch.randperm(6, generator=generator)
    jitter = 1e-8 * torch.randn(6, 2, generator=generator, dtype=torch.float64)
    nodes, index = find_nodes(joints[rows] + jitter, tolerance=1e-6)
    torch.testing.assert_close(nodes[0], torch.tensor([0.0, 0.5, 1.5], dtype=torch.float64))
    torch.testing.assert_close(nodes[1], torch.tensor([-1.0, 2.0], dtype=torch.float64))
    torch.testing.assert_close(nodes[0][index[:, 0]], joints[rows][:, 0], rtol=0, atol=1e-7)
    torch.testing.assert_close(nodes[1][index[:, 1]], joints[rows][:, 1], rtol=0, atol=1e-7)


def test_grid_mean_averages_repeated_nodes_in_any_order() -> None:
    index = torch.tensor([[0, 1], [1, 0], [0, 0], [1, 1], [0, 1]])
    values = torch.tensor([[1.0], [2.0], [3.0], [4.0], [5.0]], dtype=torch.float64)
    nodes = [torch.tensor([0.0, 1.0], dtype=torch.float64)] * 2
    mean = grid_mean(index, nodes, values, [1, 2], "the grid")
    assert mean.shape == (2, 2, 1)
    assert mean[0, 1, 0] == 3.0 and mean[1, 0, 0] == 2.0 and mean[0, 0, 0] == 3.0


def test_a_missing_node_is_named_by_its_joints() -> None:
    joints = grid([0.0, 1.0, 2.0], [5.0, 6.0])
    nodes, index = find_nodes(joints[[0, 1, 2, 3, 5]], 1e-6)  # (2.0, 5.0) never visited
    with pytest.raises(ValueError, match=r"lacks 1 node.*joint 3=2.*joint 4=5"):
        grid_mean(index, nodes, joints[:5, :1], [3, 4], "robot B's grid")


def test_stray_sample_is_refused_with_its_joint_value_and_row() -> None:
    joints = torch.cat([grid([0.0, 1.0], [0.0, 1.0], [0.0, 1.0]), torch.tensor([[0.0, 0.3, 1.0]])])
    with pytest.raises(ValueError, match=r"joints\[:, 1\] \(joint 2\): stray samples.*0\.3.*\[8\]"):
        find_nodes(joints.double(), 1e-6)


def test_a_joint_with_one_value_is_refused() -> None:
    joints = grid([0.0, 1.0], [2.0])
    with pytest.raises(ValueError, match=r"joint 2\).*at least 2 grid nodes"):
        find_nodes(joints, 1e-6)


def test_values_chained_wider_than_the_tolerance_are_refused() -> None:
    joints = grid([0.0, 1.0], [0.0, 1.0, 2.0])  # rows 0-2 have joint 1 at 0
    joints[1, 0] = 0.9e-6
    joints[2, 0] = 1.8e-6
    with pytest.raises(ValueError, match=r"joint 1\).*spread over"):
        find_nodes(joints, 1e-6)
