"""Geometric calibration: the DH chain it differentiates is the pytorch-kinematics chain, it
recovers a rigid arm's parameters exactly, and what it cannot represent is left over."""

from __future__ import annotations

import math

import pytest
import torch

from torch_psom import plan, robots
from torch_psom.calibration import calibrate
from torch_psom.pose import POSITION_WEIGHT, frame_errors, frame_to_vector, pose_weights
from torch_psom.robot import Robot, rotation_matrix
from torch_psom.solve import Status
from torch_psom.virtual import add_sensor_noise


def frame(translation: tuple[float, float, float], rotvec: tuple[float, float, float]):
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = rotation_matrix(torch.tensor(rotvec, dtype=torch.float64))
    T[:3, 3] = torch.tensor(translation, dtype=torch.float64)
    return T


@pytest.mark.parametrize("convention", ["standard", "modified"])
@pytest.mark.parametrize("prismatic", [False, True])
def test_the_dh_product_is_the_chain(convention: str, prismatic: bool) -> None:
    g = torch.Generator().manual_seed(0)
    dh = torch.rand(5, 4, generator=g, dtype=torch.float64) * torch.tensor([0.4, 3, 0.3, 3])
    types = ["revolute", "prismatic" if prismatic else "revolute", *["revolute"] * 3]
    ranges = torch.tensor([[-1.0, 1.0]] * 5, dtype=torch.float64)
    robot = Robot.from_dh(dh, ranges, frame((0.1, 0, 0.2), (0, 0, 0.3)), convention, types,
                          base=frame((0.3, -0.1, 0.0), (0.1, 0.2, 0.0)))  # fmt: skip
    joints = robot.random_joints(40, g)
    assert robot.dh is not None
    torch.testing.assert_close(robot.dh.fk(joints), robot.fk(joints), atol=1e-14, rtol=0)


def test_a_rigid_arm_is_recovered_exactly() -> None:
    puma = robots.load("puma560")
    assert puma.dh is not None
    # The true arm: every length off by up to 2 mm, every angle by up to 0.3 deg, a base and a
    # tool the nominal model does not know.
    g = torch.Generator().manual_seed(1)
    off = (torch.rand(6, 4, generator=g, dtype=torch.float64) - 0.5) * 2
    rows = puma.dh.rows + off * torch.tensor([2e-3, math.radians(0.3), 2e-3, math.radians(0.3)])
    truth = Robot.from_dh(rows, puma.joint_ranges, frame((0.001, -0.002, 0.003), (0.002, 0, 0.001)),
                          base=frame((0.002, 0.001, 0.0), (0.001, -0.002, 0.0)))  # fmt: skip
    joints = puma.random_joints(60, g)
    result = calibrate(puma, joints, truth.fk(joints))
    assert float(result.position_mm.max()) < 1e-8
    check = puma.random_joints(200, g)
    moved = (result.robot.fk(check) - truth.fk(check)).abs().max()
    assert float(moved) < 1e-10
    nominal = (puma.fk(check) - truth.fk(check))[:, :3, 3].norm(dim=-1).mean()
    assert float(nominal) > 1e-3  # the nominal model was millimetres off


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_a_base_turned_and_raised_about_z_is_absorbed(convention: str) -> None:
    # The base's rotation about and translation along z are not among its four parameters:
    # the first row's theta and d take them (and in the modified convention, with its alpha_0
    # and a_0 before the first joint, the four and those together).
    g = torch.Generator().manual_seed(2)
    dh = torch.rand(5, 4, generator=g, dtype=torch.float64) * torch.tensor([0.4, 3, 0.3, 3])
    ranges = torch.tensor([[-1.5, 1.5]] * 5, dtype=torch.float64)
    nominal = Robot.from_dh(dh, ranges, convention=convention)
    tool = frame((0.01, 0.002, -0.003), (0.001, -0.002, 0.004))
    base = frame((0.004, -0.003, 0.02), (0.003, 0.001, 0.05))
    truth = Robot.from_dh(dh, ranges, tool, convention, base=base)
    joints = nominal.random_joints(80, g)
    result = calibrate(nominal, joints, truth.fk(joints))
    check = nominal.random_joints(200, g)
    assert float((result.robot.fk(check) - truth.fk(check)).abs().max()) < 1e-10
    assert float((nominal.fk(check) - truth.fk(check))[:, :3, 3].norm(dim=-1).mean()) > 5e-3


@pytest.mark.parametrize(("name", "seed"), [("puma560", 2), ("puma560", 3), ("ur5", 1)])
def test_a_tilted_arm_is_recovered_within_the_default_iterations(
    name: str, seed: int, recwarn: pytest.WarningsRecorder
) -> None:
    # Every offset of the true arm is off by a random rigid motion, which tilts the parallel
    # axes (the PUMA's joints 2 and 3, the UR5's 2, 3 and 4): DH holds such a tilt only with
    # the common normal metres away, far from the nominal table.
    nominal = robots.load(name)
    truth = nominal.perturbed(seed=seed)
    g = torch.Generator().manual_seed(4)
    joints = truth.random_joints(30, g)
    result = calibrate(nominal, joints, truth.fk(joints))
    assert result.converged and int(result.result.status[0]) != Status.MAX_ITERATIONS
    assert int(result.result.iterations[0]) <= 20
    check = truth.random_joints(200, g)
    assert float(frame_errors(result.robot.fk(check), truth.fk(check))[0].max()) < 1e-8  # mm
    assert not [w for w in recwarn if "calibrate" in str(w.message)]


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_tilted_parallel_axes_are_written_as_dh_in_either_convention(convention: str) -> None:
    # Three parallel axes in a row, and a prismatic joint among them in the standard table.
    rows = torch.tensor(
        [[0.0, 0.0, 0.3, 0.0], [0.05, -math.pi / 2, 0.0, 0.2], [0.4, 0.0, 0.1, -0.3],
         [0.35, 0.0, 0.0, 0.5], [0.0, math.pi / 2, 0.2, 0.0], [0.0, -math.pi / 2, 0.0, 0.1]],
        dtype=torch.float64,
    )  # fmt: skip
    ranges = torch.tensor([[-2.0, 2.0]] * 4 + [[0.0, 0.2], [-2.0, 2.0]], dtype=torch.float64)
    types = ["revolute"] * 4 + ["prismatic", "revolute"]
    nominal = Robot.from_dh(rows, ranges, convention=convention, joint_types=types)
    truth = nominal.perturbed(seed=3)
    g = torch.Generator().manual_seed(5)
    joints = nominal.random_joints(40, g)
    result = calibrate(nominal, joints, truth.fk(joints))
    assert result.converged
    check = nominal.random_joints(200, g)
    assert float(frame_errors(result.robot.fk(check), truth.fk(check))[0].max()) < 1e-8  # mm
    # The tilts are in the table: common normals far from the arm.
    assert float(result.table.rows[:, 2].abs().max()) > 10.0


def test_a_noisy_log_ends_converged_below_the_true_arms_cost() -> None:
    puma = robots.load("puma560")
    truth = puma.perturbed(seed=2)
    g = torch.Generator().manual_seed(0)
    joints = truth.random_joints(100, g)
    F = add_sensor_noise(truth.fk(joints), 0.1, math.degrees(0.1 / 500), g)
    result = calibrate(puma, joints, F)
    assert result.converged and int(result.result.status[0]) != Status.MAX_ITERATIONS
    # The true arm is one of the tables the fit searches: the least-squares minimum is below
    # its cost on the same noisy frames, by about the noise the parameters absorb.
    p = pose_weights(POSITION_WEIGHT, dtype=F.dtype)
    true_cost = 0.5 * ((frame_to_vector(truth.fk(joints)) - frame_to_vector(F)).square() * p).sum()
    assert float(result.result.cost[0]) < float(true_cost)
    assert float(result.position_mm.mean()) == pytest.approx(0.157, abs=0.02)


def test_a_fit_stopped_by_its_iteration_limit_warns() -> None:
    puma = robots.load("puma560")
    truth = puma.perturbed(seed=1)
    joints = truth.random_joints(30, torch.Generator().manual_seed(4))
    with pytest.warns(
        UserWarning,
        match=r"calibrate: not converged after 2 iterations \(status MAX_ITERATIONS\), "
        r"[0-9.e-]+ mm mean position residual .*pass max_iterations above 2",
    ):
        result = calibrate(puma, joints, truth.fk(joints), max_iterations=2)
    assert not result.converged
    assert int(result.result.status[0]) == Status.MAX_ITERATIONS


def test_a_flexible_arm_leaves_what_a_rigid_model_cannot_hold() -> None:
    arm = robots.load_flexible("puma560")
    joints = plan.paired_grid(arm.joint_ranges, 5, 3)
    unloaded = calibrate(arm.rigid, joints, arm.fk(joints))
    loaded = calibrate(arm.rigid, joints, arm.fk(joints, payload=5.0))
    sag = (arm.fk(joints, payload=5.0) - arm.rigid.fk(joints))[:, :3, 3].norm(dim=-1) * 1000
    # Better than the nominal model, worse than exact, and worse under load.
    assert 0.01 < float(unloaded.position_mm.mean()) < float(loaded.position_mm.mean())
    assert float(loaded.position_mm.mean()) < 0.5 * float(sag.mean())


def test_a_robot_without_a_dh_table_is_refused() -> None:
    panda = robots.load("panda")
    joints = panda.random_joints(5, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="robot: panda was not built from a DH table"):
        calibrate(panda, joints, panda.fk(joints))
