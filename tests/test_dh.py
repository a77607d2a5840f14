"""DH tables of any serial arm, found from its joint axes (torch_psom.dh), and the axes
themselves (Robot.joint_axes)."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from torch_psom import robots
from torch_psom.dh import robot_dh
from torch_psom.pose import frame_errors
from torch_psom.robot import Robot


def largest_errors(T_a: torch.Tensor, T_b: torch.Tensor) -> tuple[float, float]:
    """The largest position (m) and orientation (rad) differences."""
    position_mm, orientation_deg = frame_errors(T_a, T_b)
    return float(position_mm.max()) / 1e3, math.radians(float(orientation_deg.max()))


@pytest.mark.parametrize("name", ["puma560", "stanford", "iiwa14", "panda"])
def test_joint_axes_are_the_lines_each_joint_moves_about(name: str) -> None:
    robot = robots.load(name)
    joints = robot.random_joints(8, torch.Generator().manual_seed(2))
    points, directions = robot.joint_axes(joints)
    end = robot.fk(joints)[:, :3, 3]
    for i, kind in enumerate(robot.joint_types):
        moved = joints.clone()
        moved[:, i] += 0.3
        after = robot.fk(moved)[:, :3, 3]
        p, u = points[:, i], directions[:, i]
        if kind == "prismatic":  # the end slides 0.3 m along the axis
            torch.testing.assert_close(after - end, 0.3 * u)
            continue
        # The end turns about the line, right-handed about u, by 0.3 rad: its part across the
        # line keeps its length and turns so (the wrist's centre on the axis aside).
        across = [v - p - ((v - p) * u).sum(-1, keepdim=True) * u for v in (end, after)]
        torch.testing.assert_close(across[0].norm(dim=-1), across[1].norm(dim=-1))
        turn = torch.atan2((torch.linalg.cross(across[0], across[1], dim=-1) * u).sum(-1),
                           (across[0] * across[1]).sum(-1))  # fmt: skip
        off = across[0].norm(dim=-1) > 1e-3
        torch.testing.assert_close(turn[off], torch.full_like(turn[off], 0.3))


@pytest.mark.parametrize("name", ["puma560", "ur5", "iiwa14"])
@pytest.mark.parametrize("perturbed", [False, True], ids=["nominal", "perturbed"])
def test_a_dh_table_of_any_arm_is_that_arm(name: str, perturbed: bool) -> None:
    """The PUMA's joints 2 and 3 and the UR5's 2, 3 and 4 are parallel: exactly in the nominal
    arms (the normal through the previous foot), tilted by tenths of a degree in the perturbed
    ones (their common normal found, metres away)."""
    robot = robots.load(name)
    robot = robot.perturbed(seed=1) if perturbed else robot
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning of a table that does not hold the arm
        table = robot_dh(robot)
    rebuilt = Robot.from_dh(table.rows, robot.joint_ranges, table.tool, "modified",
                            list(table.joint_types), base=table.base)  # fmt: skip
    joints = robot.random_joints(500, torch.Generator().manual_seed(6))
    assert max(largest_errors(rebuilt.fk(joints), robot.fk(joints))) < 1e-9
    d = table.rows[:, 2].abs().max()
    assert (float(d) > 10) == (perturbed and name != "iiwa14")  # far normals where tilted


def test_a_dh_table_that_cannot_hold_the_arm_to_the_tolerance_says_so() -> None:
    # Axes 1e-6 deg off parallel: their normal some 1e7 m away, held to a few 1e-9 m.
    robot = robots.load("puma560").perturbed(seed=1, angle_deg=1e-6)
    with pytest.warns(UserWarning, match=r"reproduces it to .* joints 2 and 3 are nearly parallel"):
        robot_dh(robot)
