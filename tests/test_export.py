"""The learned arm leaves the library: its URDF (read by the library in float64, by
pytorch-kinematics' own loader, by urdfdom's check_urdf), the library's Robot of it, DH tables
of any arm, its base and tool against a nominal robot, and what changed."""

from __future__ import annotations

import copy
import math
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from torch_psom import plan, robots
from torch_psom.basis import nodes
from torch_psom.dh import robot_dh
from torch_psom.export import learned_robot
from torch_psom.ik import CompositeIK, place, register, what_changed
from torch_psom.ik.chain import FactorChain
from torch_psom.ik.rigid import RigidChain
from torch_psom.ik.urdf import rpy
from torch_psom.pose import frame_errors, invert_frames, rotation_matrix, rotation_vector
from torch_psom.psom import PSOM
from torch_psom.robot import Robot
from torch_psom.tracker import frames_from_quaternions
from torch_psom.virtual import VirtualSplit


@pytest.fixture(scope="module")
def nominal() -> Robot:
    return robots.load("ur5")


@pytest.fixture(scope="module")
def arm(nominal: Robot) -> Robot:
    return nominal.perturbed(seed=2)


@pytest.fixture(scope="module")
def model(arm: Robot) -> CompositeIK:
    """The perturbed UR5 learned from 40 random movements: exact to about 1e-12 m."""
    joints = arm.random_joints(40, torch.Generator().manual_seed(0))
    return CompositeIK.fit(joints, arm.fk(joints), ranges=arm.joint_ranges)


def chain_of(robot: Robot) -> RigidChain:
    """The rigid chain of an arm built from a DH table (its frames ``joint{i}`` turn about
    their ``z`` axes), as a fit would learn it, without the fit."""
    frames = robot.frames(robot.joint_ranges.new_zeros(robot.dof))
    A = torch.stack([frames[f"joint{i}"] for i in range(1, robot.dof + 1)])  # (n, 4, 4)
    links = torch.cat([A[:1], invert_frames(A[:-1]) @ A[1:], invert_frames(A[-1:]) @ frames[
        robot.end_link][None]])  # fmt: skip
    zero = robot.joint_ranges.new_zeros(robot.dof)
    return RigidChain(links, zero, robot.joint_types, 4.0, torch.zeros(1, 1, dtype=torch.float64))


def frame(rotvec: list[float], position: list[float]) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = rotation_matrix(torch.tensor(rotvec, dtype=torch.float64))
    T[:3, 3] = torch.tensor(position, dtype=torch.float64)
    return T


def largest_errors(T_a: torch.Tensor, T_b: torch.Tensor) -> tuple[float, float]:
    """The largest position (m) and orientation (rad) differences."""
    position_mm, orientation_deg = frame_errors(T_a, T_b)
    return float(position_mm.max()) / 1e3, math.radians(float(orientation_deg.max()))


def inside(model: CompositeIK, count: int = 1000) -> torch.Tensor:
    u = torch.rand(count, model.dof, generator=torch.Generator().manual_seed(1),
                   dtype=torch.float64)  # fmt: skip
    lo, hi = model.joint_ranges.unbind(-1)
    return lo + (hi - lo) * u


def test_the_urdf_read_in_float64_is_the_models_chain(model: CompositeIK, tmp_path: Path) -> None:
    path = model.to_urdf(tmp_path / "learned.urdf")
    robot = Robot.from_urdf(path, "tool")
    joints = inside(model)
    assert model.chain is not None
    position, angle = largest_errors(robot.fk(joints), model.chain.frames(joints))
    assert position < 1e-12 and angle < 1e-12  # the issue asks 1e-9; float64 holds 1e-15
    assert torch.equal(robot.joint_ranges, model.joint_ranges)  # the limits read back exactly
    assert robot.root_link == "tracker" and robot.joint_names[0] == "joint_1"


def test_pytorch_kinematics_own_loader_reads_it_to_float32(model: CompositeIK) -> None:
    pk = pytest.importorskip("pytorch_kinematics")
    chain = pk.build_serial_chain_from_urdf(model.urdf(), "tool")  # float32 throughout
    joints = inside(model)
    reached = chain.forward_kinematics(joints.float()).get_matrix().double()
    assert model.chain is not None
    position, angle = largest_errors(reached, model.chain.frames(joints))
    # float32's eps is 6e-8: rpy parsed and composed in float32 over a metre of arm.
    assert position < 1e-6 and angle < 1e-6


@pytest.mark.skipif(shutil.which("check_urdf") is None, reason="urdfdom's check_urdf absent")
def test_urdfdom_parses_it(model: CompositeIK, tmp_path: Path) -> None:
    path = model.to_urdf(tmp_path / "learned.urdf")
    out = subprocess.run(["check_urdf", str(path)], capture_output=True, text=True)
    assert out.returncode == 0 and "Successfully Parsed XML" in out.stdout
    assert "root Link: tracker" in out.stdout


def test_rpy_holds_every_rotation_even_at_a_quarter_turn_of_pitch() -> None:
    g = torch.Generator().manual_seed(3)
    turns = [rotation_matrix(torch.randn(3, generator=g, dtype=torch.float64)) for _ in range(50)]
    y = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    for sign in (1.0, -1.0):  # gimbal lock, and a hair beside it
        for tilt in (0.0, 1e-9):
            z_turn = rotation_matrix(torch.tensor([0.0, 0.0, 0.3], dtype=torch.float64))
            turns.append(rotation_matrix(y * sign * (math.pi / 2 - tilt)) @ z_turn)
    about = torch.eye(3, dtype=torch.float64)
    for R in turns:
        roll, pitch, yaw = rpy(R)
        rebuilt = (rotation_matrix(yaw * about[2]) @ rotation_matrix(pitch * about[1])
                   @ rotation_matrix(roll * about[0]))  # fmt: skip
        assert float((rebuilt - R).abs().max()) < 1e-15 * 8


def test_the_learned_robot_keeps_the_nominals_names_and_takes_a_base_and_tool(
    model: CompositeIK, nominal: Robot
) -> None:
    assert model.chain is not None
    joints = inside(model, 200)
    robot = learned_robot(model, nominal)
    assert robot.joint_names == nominal.joint_names and robot.link_names == nominal.link_names
    assert robot.root_link == "tracker" and robot.end_link == "tool"
    assert largest_errors(robot.fk(joints), model.chain.frames(joints))[0] < 1e-12
    base, tcp = frame([0.2, -0.1, 0.4], [0.5, -0.3, 0.1]), frame([0.0, 0.3, 0.0], [0.0, 0.0, 0.2])
    placed = learned_robot(model, nominal, base=base, tool=tcp)
    assert placed.root_link == nominal.root_link
    expected = invert_frames(base[None]) @ model.chain.frames(joints) @ tcp
    assert max(largest_errors(placed.fk(joints), expected)) < 1e-12


def test_arms_without_a_rigid_chain_are_refused(puma: Robot, model: CompositeIK) -> None:
    joints = plan.paired_grid(puma.joint_ranges, 3, k=3)
    F, F_I = VirtualSplit(puma, k=3).measure(joints)
    with pytest.raises(ValueError, match=r"learned with F_I .*holds no chain of its joints"):
        CompositeIK.fit(joints, F, F_I, k=3).urdf()
    # A chain of factor PSOMs with a context input (what another basis, a ridge, groups= or
    # context= give; fitting one takes half a minute, its refusal needs only its kind).
    factors = copy.deepcopy(model)
    factors.chain = FactorChain(
        [PSOM([nodes(-1.0, 1.0, 3), nodes(0.0, 1.0, 2)], torch.zeros(3, 2, 12, dtype=torch.float64))
         for _ in range(6)],
        [slice(i, i + 1) for i in range(6)], 1, 4.0, torch.zeros(1, 1),
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"its chain is of 6 factor PSOM\(s\) and context inputs"):
        factors.to_urdf("never_written.urdf")
    assert not Path("never_written.urdf").exists()
    with pytest.raises(ValueError, match=r"nominal: expected a robot of the model's 6 joints"):
        learned_robot(model, robots.load("iiwa14"))


def test_a_chain_kept_with_a_residual_is_exported_saying_what_is_left_out(
    model: CompositeIK,
) -> None:
    """A chain kept although it leaves what no rigid chain should (``unexplained="keep"``; its
    reports say so, as here): the rigid chain goes out, and a warning says the residual stays
    out."""
    kept = copy.deepcopy(model)
    left = "the chain leaves 48 mm and 2 deg RMS at its own movements"
    kept.reports = [replace(r, explained=False, judgement=left) for r in kept.reports]
    with pytest.warns(UserWarning, match=r"the rigid chain is kept although the chain leaves 48"):
        kept.urdf()


def test_a_log_read_in_another_convention_is_named_before_any_fit(puma: Robot) -> None:
    """A FANUC-like log, joint 3 read against the horizon: no rigid chain of its readings holds
    it (the fit refuses it), and its registration on the nominal names the reading."""
    joints = puma.random_joints(60, torch.Generator().manual_seed(5))
    readings = joints.clone()
    readings[:, 2] -= joints[:, 1]
    placement = register(puma, readings, puma.fk(joints))
    assert "the nominal's joint 3 is J3 + J2" in placement.reading.label
    assert float(placement.position_mm.max()) < 1e-9
    torch.testing.assert_close(readings @ placement.reading.matrix.mT, joints)
    reversed_ = joints * torch.tensor([1.0, 1, 1, 1, -1, 1], dtype=torch.float64)
    assert register(puma, reversed_, puma.fk(joints)).reading.label == (
        "joint 5 reads opposite to the nominal's"
    )


def test_the_dh_table_of_the_learned_arm_is_the_models_chain(model: CompositeIK) -> None:
    robot = learned_robot(model)
    table = robot_dh(robot)
    rebuilt = Robot.from_dh(table.rows, robot.joint_ranges, table.tool, "modified",
                            list(table.joint_types), base=table.base)  # fmt: skip
    joints = inside(model, 500)
    assert model.chain is not None
    assert max(largest_errors(rebuilt.fk(joints), model.chain.frames(joints))) < 1e-9


def test_a_moved_base_and_tool_are_found_and_nothing_else_changed(nominal: Robot) -> None:
    base, tool = frame([0.3, -0.2, 1.0], [1.0, 2.0, -0.5]), frame([0.1, 0.5, -0.3], [0.02, 0, 0.15])
    chain = chain_of(nominal)
    chain.links[0], chain.links[-1] = base @ chain.links[0], chain.links[-1] @ tool
    check = nominal.random_joints(50, torch.Generator().manual_seed(7))
    assert max(largest_errors(chain.frames(check), base @ nominal.fk(check) @ tool)) < 1e-12
    changes = what_changed(chain, nominal, nominal.joint_ranges)
    placement = changes.placement
    assert float((placement.base - base).abs().max()) < 1e-9
    assert float((placement.tool - tool).abs().max()) < 1e-9
    assert placement.reading.label == "" and float(placement.position_mm.max()) < 1e-9
    assert float(changes.axis_angle_deg.max()) < 1e-7 and float(changes.axis_offset_mm.max()) < 1e-7
    assert float(changes.zero_offset_deg[:-1].abs().max()) < 1e-7
    # Targets in the robot's base frame, of a TCP given in the flange frame: the probe's frames
    # in the tracker's, as the model solves them.
    tcp = frame([0.0, 0.0, 0.5], [0.0, 0.01, 0.12])
    probe = placement.probe_targets(nominal.fk(check) @ tcp, tool=placement.tcp_in_probe(tcp))
    assert max(largest_errors(probe, chain.frames(check))) < 1e-9


def test_one_links_changes_show_at_their_joints_alone(nominal: Robot) -> None:
    """Joint 3's zero off by 1 deg, axis 4 moved 2 mm (a_3), axis 5 tilted 0.5 deg (alpha_4):
    each shows at its own joint and nowhere else (the base registration spreads them over the
    base, which joint 1 is measured against)."""
    assert nominal.dh is not None
    rows = nominal.dh.rows.clone()
    rows[2, 3] += math.radians(1.0)
    rows[2, 0] += 0.002
    rows[3, 1] += math.radians(0.5)
    changed = Robot.from_dh(rows, nominal.joint_ranges)
    changes = what_changed(chain_of(changed), nominal, nominal.joint_ranges)
    expected = torch.zeros(3, 6, dtype=torch.float64)
    expected[0, 4] = 0.5  # axis angle (deg) of joint 5
    expected[1, 3] = 2.0  # axis offset (mm) of joint 4
    expected[2, 2] = 1.0  # zero (deg) of joint 3
    found = torch.stack([changes.axis_angle_deg, changes.axis_offset_mm, changes.zero_offset_deg])
    torch.testing.assert_close(found[:, 1:5], expected[:, 1:5], atol=1e-7, rtol=0)
    torch.testing.assert_close(found[:2, 5], expected[:2, 5], atol=1e-7, rtol=0)
    assert math.isnan(float(changes.zero_offset_deg[5]))  # the last joint's is the tool's
    assert "(in the tool)" in changes.table() and "q3" in changes.table()


def test_the_learned_chain_shows_what_the_perturbation_changed(
    model: CompositeIK, arm: Robot, nominal: Robot
) -> None:
    """Learned from the perturbed arm's end frames, the report is the perturbed arm's own
    (its chain taken straight from its joint frames)."""
    learned = what_changed(model, nominal)
    own = what_changed(chain_of(arm), nominal, model.joint_ranges)
    for name in ("axis_angle_deg", "axis_offset_mm", "zero_offset_deg"):
        torch.testing.assert_close(
            getattr(learned, name), getattr(own, name), atol=1e-7, rtol=0, equal_nan=True
        )
    assert float(learned.axis_angle_deg[1:].max()) > 0.05  # a perturbation of 0.1 deg per frame


def test_a_reversed_joint_is_named_and_its_changes_are_the_same(
    model: CompositeIK, nominal: Robot
) -> None:
    assert isinstance(model.chain, RigidChain)
    # Joint 2 read the other way: Z(-t) = Rx(pi) Z(t) Rx(pi) moves into the frames around it.
    flip = frame([math.pi, 0.0, 0.0], [0.0, 0.0, 0.0])
    reversed_ = copy.deepcopy(model.chain)
    reversed_.links[1], reversed_.links[2] = reversed_.links[1] @ flip, flip @ reversed_.links[2]
    reversed_.centre[1] *= -1
    ranges = model.joint_ranges.clone()
    ranges[1] = -ranges[1].flip(0)
    joints = inside(model, 50)
    sign = torch.tensor([1.0, -1, 1, 1, 1, 1], dtype=torch.float64)
    assert max(largest_errors(reversed_.frames(joints * sign), model.chain.frames(joints))) < 1e-12
    changes, straight = what_changed(reversed_, nominal, ranges), what_changed(model, nominal)
    assert changes.placement.reading.label == "joint 2 reads opposite to the nominal's"
    assert straight.placement.reading.label == ""
    # The same arm at the same centre: what each joint changed against the one before is the
    # same (joint 1's is against the base, registered on other samples).
    torch.testing.assert_close(changes.axis_angle_deg[1:], straight.axis_angle_deg[1:])
    torch.testing.assert_close(changes.axis_offset_mm[1:], straight.axis_offset_mm[1:])
    assert "joints read: joint 2 reads opposite" in changes.table()


def test_what_changed_is_logged_to_tensorboard(model: CompositeIK, nominal: Robot) -> None:
    class Writer:
        def __init__(self) -> None:
            self.scalars: dict[str, float] = {}
            self.texts: list[str] = []

        def add_scalar(self, tag: str, value: float, step: int) -> None:
            self.scalars[tag] = value

        def add_text(self, tag: str, text: str, step: int) -> None:
            self.texts.append(tag)

    changes = what_changed(model, nominal)
    writer = Writer()
    changes.log(writer, tag="arm")
    assert writer.scalars["arm/q4/axis_angle_deg"] == float(changes.axis_angle_deg[3])
    assert "arm/q6/zero_offset_deg" not in writer.scalars  # nan: in the tool
    assert {"arm/base/position_mm", "arm/tool/angle_deg", "arm/residual/position_mm_rms"} <= set(
        writer.scalars
    )
    assert writer.texts == ["arm/table"]


def test_placement_refusals(model: CompositeIK) -> None:
    with pytest.raises(ValueError, match=r"nominal: expected a robot of 6 joints, got 7"):
        place(model, robots.load("iiwa14"))
    assert model.chain is not None
    with pytest.raises(ValueError, match=r"ranges: expected the learned ranges"):
        what_changed(model.chain, robots.load("ur5"))  # type: ignore[arg-type]


def test_the_readmes_walk_from_a_tracker_log_to_a_urdf(
    nominal: Robot, arm: Robot, tmp_path: Path
) -> None:
    """README, "From a tracker log to a calibrated URDF": a tracker 2.1 m away and turned
    40 deg logs the probe of the perturbed UR5 as millimetres and quaternions of 6 decimals;
    the fit, the reading, what changed, the URDF in the robot's base frame, read by
    pytorch-kinematics and by the library."""
    pk = pytest.importorskip("pytorch_kinematics")
    tracker = frame([0.0, 0.0, 0.7], [2.1, -0.4, 0.3])
    probe = frame([0.0, 0.0, 0.0], [0.0, 0.03, 0.05])
    joints = arm.random_joints(60, torch.Generator().manual_seed(0))
    T = tracker @ arm.fk(joints) @ probe
    rotvec = rotation_vector(T[:, :3, :3])
    angle = rotvec.norm(dim=-1, keepdim=True)
    quaternions = torch.cat([torch.cos(angle / 2), torch.sin(angle / 2) * rotvec / angle], -1)
    positions_mm = torch.round(T[:, :3, 3] * 1e3, decimals=6)
    F = frames_from_quaternions(positions_mm / 1000, torch.round(quaternions, decimals=6),
                                order="wxyz")  # fmt: skip
    assert register(nominal, joints, F).reading.label == ""
    ik = CompositeIK.fit(joints, F, nominal=nominal)
    changes = what_changed(ik, nominal)
    assert ik.fit_reports[0].changes == changes.table()
    base = changes.placement.base
    assert float((base[:3, 3] - tracker[:3, 3]).norm()) < 0.01  # the compromise: 4.5 mm
    assert "joints read: as the nominal" in changes.table()
    path = ik.to_urdf(tmp_path / "ur5_calibrated.urdf", base=base,
                      joint_names=nominal.joint_names, link_names=nominal.link_names)  # fmt: skip
    check = nominal.random_joints(1000, torch.Generator().manual_seed(9))
    model = torch.linalg.solve(base, ik.forward_frames(check))
    chain = pk.build_serial_chain_from_urdf(path.read_text(), "tool", "base")
    reached = chain.forward_kinematics(check.float()).get_matrix().double()
    assert max(largest_errors(reached, model)) < 2e-6
    robot = Robot.from_urdf(path, "tool", "base")
    assert robot.joint_names == nominal.joint_names
    assert max(largest_errors(robot.fk(check), model)) < 1e-11  # the virtual robots' 1e-12
