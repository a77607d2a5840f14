from __future__ import annotations

import itertools
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from torch_psom import plan, robots
from torch_psom.robot import Robot
from torch_psom.virtual import VirtualSplit

DEG = math.pi / 180
PUMA_DH = [  # a (m), alpha, d (m): Fu, Gonzalez & Lee, written out independently of the TOML file
    (0.0, -90 * DEG, 0.0),
    (0.4318, 0.0, 0.14909),
    (-0.02032, 90 * DEG, 0.0),
    (0.0, -90 * DEG, 0.43307),
    (0.0, 90 * DEG, 0.0),
    (0.0, 0.0, 0.05625),
]


def numpy_dh(
    table, theta: np.ndarray, modified: bool = False, prismatic: tuple[int, ...] = ()
) -> np.ndarray:
    """Product of DH link transforms, written here from the textbook formulas: (4, 4). Rows
    ``(a, alpha, d)`` or ``(a, alpha, d, theta_offset)``; a joint in ``prismatic`` adds its value
    to d, the others to theta."""
    T = np.eye(4)
    for i, (row, value) in enumerate(zip(table, theta, strict=True)):
        a, alpha, d, offset = (*row, 0.0) if len(row) == 3 else row
        d, t = (d + value, offset) if i in prismatic else (d, offset + value)
        ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(t), np.sin(t)
        if modified:  # Rx(alpha) Tx(a) Rz(theta) Tz(d)
            link = np.array([[ct, -st, 0, a], [st * ca, ct * ca, -sa, -sa * d],
                             [st * sa, ct * sa, ca, ca * d], [0, 0, 0, 1]])  # fmt: skip
        else:  # Rz(theta) Tz(d) Tx(a) Rx(alpha)
            link = np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st],
                             [0, sa, ca, d], [0, 0, 0, 1]])  # fmt: skip
        T = T @ link
    return T


def test_puma_fk_matches_an_independent_dh_product(puma: Robot, generator) -> None:
    theta = puma.random_joints(50, generator)
    T = puma.fk(theta)
    for row, t in zip(T, theta, strict=True):
        np.testing.assert_allclose(row.numpy(), numpy_dh(PUMA_DH, t.numpy()), atol=1e-12, rtol=0)


def test_puma_description_matches_the_design(puma: Robot) -> None:
    expected = torch.tensor(
        [[-150, -35], [-215, -100], [-35, 80], [-110, 5], [-100, 15], [-100, 15]]
    )
    torch.testing.assert_close(puma.joint_ranges, expected.double() * DEG)
    enlarged = robots.load("puma560", "enlarged").joint_ranges / DEG
    torch.testing.assert_close(enlarged[:, 1], torch.tensor([15, -50, 130, 55, 65, 65.0]).double())
    assert puma.dof == 6 and puma.dtype == torch.float64


def test_fk_of_links_and_any_batch_shape(puma: Robot, generator) -> None:
    theta = puma.random_joints(12, generator).reshape(3, 4, 6)
    T3 = puma.fk(theta, "link3")
    assert T3.shape == (3, 4, 4, 4)
    expected = numpy_dh(PUMA_DH[:3], theta[1, 2, :3].numpy())
    np.testing.assert_allclose(T3[1, 2].numpy(), expected, atol=1e-12, rtol=0)


def test_ur5_fk_against_its_dh_table_by_hand() -> None:
    ur5 = robots.load("ur5")
    table = [(0.0, 90 * DEG, 0.089159), (-0.425, 0.0, 0.0), (-0.39225, 0.0, 0.0),
             (0.0, 90 * DEG, 0.10915), (0.0, -90 * DEG, 0.09465), (0.0, 0.0, 0.0823)]  # fmt: skip
    # At zero joints the UR5 lies stretched along -x: x = a2 + a3, y = -(d4 + d6), z = d1 - d5.
    T0 = ur5.fk(torch.zeros(6, dtype=torch.float64))
    np.testing.assert_allclose(T0[:3, 3].numpy(), [-0.81725, -0.19145, -0.005491], atol=1e-12)
    for theta in ([0.3, -1.2, 1.1, -0.4, 0.9, 0.2], [-1.0, -2.0, 2.5, -1.5, 1.2, 3.0]):
        t = torch.tensor(theta, dtype=torch.float64)
        np.testing.assert_allclose(ur5.fk(t).numpy(), numpy_dh(table, t.numpy()), atol=1e-12)


def test_panda_urdf_equals_its_modified_dh_table() -> None:
    panda = robots.load("panda")
    assert panda.dof == 7 and panda.end_link == "panda_link8"
    table = [(0, 0, 0.333), (0, -90 * DEG, 0), (0, 90 * DEG, 0.316), (0.0825, 90 * DEG, 0),
             (-0.0825, -90 * DEG, 0.384), (0, 90 * DEG, 0), (0.088, 90 * DEG, 0)]  # fmt: skip
    flange = np.eye(4)
    flange[2, 3] = 0.107
    g = torch.Generator().manual_seed(7)
    theta = panda.random_joints(20, g)
    for row, t in zip(panda.fk(theta), theta, strict=True):
        expected = numpy_dh(table, t.numpy(), modified=True) @ flange
        np.testing.assert_allclose(row.numpy(), expected, atol=1e-12, rtol=0)  # float64 throughout


def test_from_dh_modified_convention_with_a_tool() -> None:
    table = [(0.1, 0.3, 0.2), (0.25, -0.7, 0.05), (0.0, 1.1, 0.3)]
    tool = torch.eye(4, dtype=torch.float64)
    tool[:3, 3] = torch.tensor([0.01, 0.02, 0.03], dtype=torch.float64)
    robot = Robot.from_dh([(*row, 0.0) for row in table], [[-1.0, 1.0]] * 3, tool=tool,
                          convention="modified")  # fmt: skip
    t = torch.tensor([0.4, -0.2, 0.9], dtype=torch.float64)
    expected = numpy_dh(table, t.numpy(), modified=True) @ tool.numpy()
    np.testing.assert_allclose(robot.fk(t).numpy(), expected, atol=1e-12)
    assert robot.end_link == "tool"


def test_theta_offsets_of_a_dh_table() -> None:
    table = [(0.3, 0.0, 0.0, 0.5), (0.2, 0.0, 0.0, -0.25)]
    robot = Robot.from_dh(table, [[-1.0, 1.0]] * 2)
    t = torch.tensor([0.1, 0.2], dtype=torch.float64)
    shifted = numpy_dh([(0.3, 0.0, 0.0), (0.2, 0.0, 0.0)], t.numpy() + np.array([0.5, -0.25]))
    np.testing.assert_allclose(robot.fk(t).numpy(), shifted, atol=1e-12)


def spong_stanford(q: list[float]) -> np.ndarray:
    """The Stanford arm's end frame in closed form (Spong, Hutchinson & Vidyasagar, "Robot
    Modeling and Control", Sec. 3.3, d1 = 0), with the shipped table's base height d1 = 0.412 m
    and its -90 deg offset on the slide's frame (joint 4 turned by -90 deg in Spong's terms)."""
    d1, d2, d6 = 0.412, 0.154, 0.263
    t1, t2, d3, t4, t5, t6 = q
    t4 -= math.pi / 2
    c1, s1, c2, s2 = math.cos(t1), math.sin(t1), math.cos(t2), math.sin(t2)
    c4, s4, c5, s5, c6, s6 = (f(t) for t in (t4, t5, t6) for f in (math.cos, math.sin))
    return np.array([
        [c1 * (c2 * (c4 * c5 * c6 - s4 * s6) - s2 * s5 * c6) - s1 * (s4 * c5 * c6 + c4 * s6),
         c1 * (-c2 * (c4 * c5 * s6 + s4 * c6) + s2 * s5 * s6) - s1 * (-s4 * c5 * s6 + c4 * c6),
         c1 * (c2 * c4 * s5 + s2 * c5) - s1 * s4 * s5,
         c1 * s2 * d3 - s1 * d2 + d6 * (c1 * c2 * c4 * s5 + c1 * c5 * s2 - s1 * s4 * s5)],
        [s1 * (c2 * (c4 * c5 * c6 - s4 * s6) - s2 * s5 * c6) + c1 * (s4 * c5 * c6 + c4 * s6),
         -s1 * (c2 * (c4 * c5 * s6 + s4 * c6) - s2 * s5 * s6) + c1 * (-s4 * c5 * s6 + c4 * c6),
         s1 * (c2 * c4 * s5 + s2 * c5) + c1 * s4 * s5,
         s1 * s2 * d3 + c1 * d2 + d6 * (c1 * s4 * s5 + c2 * c4 * s1 * s5 + c5 * s1 * s2)],
        [-s2 * (c4 * c5 * c6 - s4 * s6) - c2 * s5 * c6,
         s2 * (c4 * c5 * s6 + s4 * c6) + c2 * s5 * s6,
         -s2 * c4 * s5 + c2 * c5,
         c2 * d3 + d6 * (c2 * c5 - c4 * s2 * s5) + d1],
        [0.0, 0.0, 0.0, 1.0],
    ])  # fmt: skip


@pytest.mark.parametrize("ranges", ["workspace", "limits"])
def test_stanford_arm_fk_matches_its_closed_form(ranges: str, generator) -> None:
    stanford = robots.load("stanford", ranges)
    assert stanford.joint_types == ["revolute", "revolute", "prismatic"] + ["revolute"] * 3
    theta = stanford.random_joints(50, generator)
    for row, t in zip(stanford.fk(theta), theta, strict=True):
        np.testing.assert_allclose(row.numpy(), spong_stanford(t.tolist()), atol=1e-12, rtol=0)
    # The slide moves the wrist along the arm's axis by exactly its value (metres).
    longer = theta.clone()
    longer[:, 2] += 0.1
    wrist, moved = stanford.fk(theta, "link3"), stanford.fk(longer, "link3")
    step = (moved[:, :3, 3] - wrist[:, :3, 3]).norm(dim=-1)
    torch.testing.assert_close(step, torch.full_like(step, 0.1), atol=1e-12, rtol=0)


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_from_dh_prismatic_joints_in_both_conventions(convention: str, generator) -> None:
    table = [(0.1, 0.3, 0.2, 0.1), (0.25, -0.7, 0.05, 0.4), (0.0, 1.1, 0.3, -0.2)]
    robot = Robot.from_dh(
        table, [[-1.0, 1.0], [0.1, 0.6], [-1.0, 1.0]], convention=convention,
        joint_types=["revolute", "prismatic", "revolute"],
    )  # fmt: skip
    assert robot.joint_types == ["revolute", "prismatic", "revolute"]
    theta = robot.random_joints(20, generator)
    for row, t in zip(robot.fk(theta), theta, strict=True):
        expected = numpy_dh(table, t.numpy(), convention == "modified", prismatic=(1,))
        np.testing.assert_allclose(row.numpy(), expected, atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match=r"joint_types: expected 3 of 'revolute' or 'prismatic'"):
        Robot.from_dh(table, [[-1.0, 1.0]] * 3, joint_types=["revolute", "sliding", "revolute"])


SLIDER_URDF = """<?xml version="1.0" encoding="utf-8"?>
<!-- as xacro writes it: an encoding declaration, and a tag the parser does not know -->
<robot name="slider">
  <link name="base"/>
  <link name="carriage"/>
  <link name="arm"><gazebo_only/></link>
  <link name="tip"/>
  <joint name="rail" type="prismatic">
    <parent link="base"/><child link="carriage"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.2" upper="0.3" effort="10" velocity="1"/>
  </joint>
  <joint name="turn" type="revolute">
    <parent link="carriage"/><child link="arm"/>
    <origin xyz="0 0 0.05" rpy="0.3 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1.5" upper="1.5" effort="10" velocity="1"/>
  </joint>
  <joint name="tool" type="fixed">
    <parent link="arm"/><child link="tip"/><origin xyz="0.4 0 0" rpy="0 0 0"/>
  </joint>
</robot>
"""


def test_from_urdf_reads_what_xacro_writes_with_a_prismatic_joint(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "slider.urdf"
    path.write_text(SLIDER_URDF)
    robot = Robot.from_urdf(path, "tip")
    # Tags that are not kinematics (Gazebo's, transmissions') are not printed.
    assert "gazebo_only" not in capfd.readouterr().err
    assert robot.joint_types == ["prismatic", "revolute"] and robot.dof == 2
    limits = torch.tensor([[-0.2, 0.3], [-1.5, 1.5]], dtype=torch.float64)
    torch.testing.assert_close(robot.joint_ranges, limits)
    d, t, c, s = 0.25, 0.7, math.cos(0.3), math.sin(0.3)
    roll = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    spin = np.array([math.cos(t), math.sin(t), 0.0])
    expected = np.array([d, 0.0, 0.15]) + roll @ (0.4 * spin)  # origin: xyz, then rpy
    T = robot.fk(torch.tensor([d, t], dtype=torch.float64))
    np.testing.assert_allclose(T[:3, 3].numpy(), expected, atol=1e-12, rtol=0)


def test_a_range_wider_than_one_turn_is_a_real_arms() -> None:
    """Wrists turn +/-360 deg (a Yaskawa GP8's T axis, a UR5's every joint): no warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        arm = Robot.from_dh([(0.1, 0, 0, 0)] * 2, [[-1.0, 1.0], [-2 * math.pi, 2 * math.pi]])
        ur5 = robots.load("ur5", "limits")
    assert float(arm.joint_ranges[1, 1]) == 2 * math.pi
    assert bool((ur5.joint_ranges[:2, 1] - ur5.joint_ranges[:2, 0] > 2 * math.pi).all())


def test_iiwa_urdf_equals_its_standard_dh_table(generator) -> None:
    # KUKA's DH table of the LBR iiwa 14 R820: d = 360, 0, 420, 0, 400, 0, 126 mm (the flange),
    # a = 0, alpha = -90, 90, 90, -90, -90, 90, 0 deg; the flange frame turned by a constant.
    iiwa = robots.load("iiwa14")
    assert iiwa.dof == 7 and iiwa.end_link == "iiwa_link_ee_kuka"
    table = [(0, -90 * DEG, 0.36), (0, 90 * DEG, 0), (0, 90 * DEG, 0.42), (0, -90 * DEG, 0),
             (0, -90 * DEG, 0.4), (0, 90 * DEG, 0), (0, 0, 0.126)]  # fmt: skip
    theta = iiwa.random_joints(20, generator)
    frames = iiwa.fk(theta).numpy()
    tool = np.linalg.inv(numpy_dh(table, np.zeros(7))) @ iiwa.fk(torch.zeros(7).double()).numpy()
    for row, t in zip(frames, theta, strict=True):
        np.testing.assert_allclose(row, numpy_dh(table, t.numpy()) @ tool, atol=1e-12, rtol=0)


@pytest.mark.parametrize("name", ["puma560", "ur5", "panda", "stanford", "iiwa14"])
def test_every_shipped_robot_loads_with_finite_orthonormal_fk(name: str, generator) -> None:
    robot = robots.load(name)
    T = robot.fk(robot.random_joints(64, generator))
    assert bool(torch.isfinite(T).all())
    R = T[:, :3, :3]
    torch.testing.assert_close(R.mT @ R, torch.eye(3, dtype=torch.float64).expand_as(R))
    torch.testing.assert_close(torch.det(R), torch.ones(64, dtype=torch.float64))
    assert bool((T[:, 3] == torch.tensor([0.0, 0, 0, 1], dtype=torch.float64)).all())


def test_load_lists_the_names_for_an_unknown_robot() -> None:
    with pytest.raises(ValueError, match=r"unknown robot 'kuka'; available: \['iiwa14', 'panda'"):
        robots.load("kuka")
    with pytest.raises(ValueError, match="joint_ranges: expected one of"):
        robots.load("puma560", "huge")


def test_load_from_a_description_path(tmp_path: Path) -> None:
    (tmp_path / "two_link.toml").write_text(
        'name = "two_link"\nkind = "dh"\nlength_unit = "m"\nangle_unit = "deg"\n'
        "dh = [[0.5, 0, 0, 0], [0.25, 0, 0, 0]]\ndefault_ranges = 'all'\n"
        "[joint_ranges]\nall = [[-90, 90], [-90, 90]]\n"
    )
    robot = robots.load(tmp_path / "two_link.toml")
    T = robot.fk(torch.tensor([90 * DEG, -90 * DEG], dtype=torch.float64))
    np.testing.assert_allclose(T[:3, 3].numpy(), [0.25, 0.5, 0.0], atol=1e-12)


TWO_LINK_MJCF = """
<mujoco model="two_link">
  <compiler angle="radian"/>
  <worldbody>
    <body name="link1" pos="0 0 0.1">
      <joint name="j1" type="hinge" axis="0 0 1" range="-1.5 1.5"/>
      <geom type="capsule" size="0.02" fromto="0 0 0 0.5 0 0"/>
      <body name="link2" pos="0.5 0 0">
        <joint name="j2" type="hinge" axis="0 0 1" range="-1.0 1.2"/>
        <geom type="capsule" size="0.02" fromto="0 0 0 0.25 0 0"/>
        <body name="tip" pos="0.25 0 0"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def test_from_mjcf(tmp_path: Path) -> None:
    path = tmp_path / "two_link.xml"
    path.write_text(TWO_LINK_MJCF)
    try:
        import mujoco  # noqa: F401
    except ImportError:
        with pytest.raises(ModuleNotFoundError, match="pip install mujoco"):
            Robot.from_mjcf(path, "tip")
        return
    robot = Robot.from_mjcf(path, "tip")
    assert robot.dof == 2 and robot.dtype == torch.float64
    torch.testing.assert_close(
        robot.joint_ranges, torch.tensor([[-1.5, 1.5], [-1.0, 1.2]]).double()
    )
    t = torch.tensor([0.5, -0.2], dtype=torch.float64)
    expected = [
        0.5 * math.cos(0.5) + 0.25 * math.cos(0.3),
        0.5 * math.sin(0.5) + 0.25 * math.sin(0.3),
        0.1,
    ]
    np.testing.assert_allclose(robot.fk(t)[:3, 3].numpy(), expected, atol=1e-7)  # float32 parse


def test_perturbed_robot_is_off_by_about_the_asked_amount(puma: Robot, generator) -> None:
    theta = puma.random_joints(200, generator)
    wrong = puma.perturbed(seed=1, length_mm=1.0, angle_deg=0.1)
    error_mm = (wrong.fk(theta)[:, :3, 3] - puma.fk(theta)[:, :3, 3]).norm(dim=-1) * 1e3
    assert 1.0 < error_mm.mean() < 30.0  # 12 perturbed offsets, lever arms up to ~0.9 m
    again = puma.perturbed(seed=1, length_mm=1.0, angle_deg=0.1)
    assert torch.equal(again.fk(theta), wrong.fk(theta))  # seeded
    assert not torch.equal(puma.perturbed(seed=2).fk(theta), wrong.fk(theta))
    assert torch.equal(puma.fk(theta), robots.load("puma560").fk(theta))  # original untouched


@pytest.mark.parametrize("name", ["puma560", "ur5", "panda", "stanford", "iiwa14"])
def test_split_identity(name: str, generator) -> None:
    robot = robots.load(name)
    k = robot.dof // 2
    offset = torch.eye(4, dtype=torch.float64)
    offset[:3, 3] = torch.tensor([0.05, -0.02, 0.1], dtype=torch.float64)
    split = VirtualSplit(robot, k, offset)
    theta = robot.random_joints(40, generator)
    F, F_I = split.measure(theta)
    torch.testing.assert_close(F, robot.fk(theta), atol=0, rtol=0)
    torch.testing.assert_close(F_I, robot.fk(theta, robot.link_names[k - 1]) @ offset)
    torch.testing.assert_close(split.fk_a(theta[:, :k]), F_I, atol=1e-12, rtol=0)
    torch.testing.assert_close(F @ split.fk_b(theta[:, k:]), F_I, atol=1e-12, rtol=0)
    # Robot B's output depends only on joints k+1..n: changing joints 1..k leaves it.
    moved = theta.clone()
    moved[:, :k] += 0.1
    F2, F_I2 = split.measure(moved)
    torch.testing.assert_close(
        torch.linalg.inv(F2) @ F_I2, split.fk_b(theta[:, k:]), atol=1e-12, rtol=0
    )


@pytest.mark.parametrize(("name", "cuts"), [("puma560", (2, 4)), ("iiwa14", (2, 4)),
                                           ("puma560", (1, 3, 5))])  # fmt: skip
def test_a_split_at_several_cuts_composes_to_the_arm(name: str, cuts, generator) -> None:
    robot = robots.load(name)
    offsets = torch.eye(4, dtype=torch.float64).repeat(len(cuts), 1, 1)
    offsets[:, :3, 3] = torch.randn(len(cuts), 3, generator=generator, dtype=torch.float64) / 10
    split = VirtualSplit(robot, cuts=cuts, offset=offsets)
    theta = robot.random_joints(30, generator)
    F, F_I = split.measure(theta)
    assert F_I.shape == (30, len(cuts), 4, 4)
    for j, (link, offset) in enumerate(zip(split.cut_links, offsets, strict=True)):
        torch.testing.assert_close(F_I[:, j], robot.fk(theta, link) @ offset)
    # The virtual robots' outputs, each from its own joints, compose to F.
    parts = [split.fk(j, theta[:, c]) for j, c in enumerate(split.columns())]
    composed = parts[0]
    for middle in parts[1:-1]:
        composed = composed @ middle
    torch.testing.assert_close(composed, F_I[:, -1], atol=1e-12, rtol=0)
    torch.testing.assert_close(composed @ torch.linalg.inv(parts[-1]), F, atol=1e-12, rtol=0)
    # One cut given as k keeps the (M, 4, 4) layout.
    assert VirtualSplit(robot, cuts[0]).measure(theta)[1].shape == (30, 4, 4)


@pytest.mark.parametrize(("q", "cuts"), [(3, (2, 4)), (4, (1, 3, 5)), ([2, 3, 4, 2, 3, 2], (2, 4))])
def test_paired_grid_with_cuts_visits_every_node_of_every_part(puma: Robot, q, cuts) -> None:
    moves = plan.paired_grid(puma.joint_ranges, q, cuts=cuts)
    bounds = [0, *cuts, 6]
    sizes = []
    for a, b in itertools.pairwise(bounds):
        part = plan.full_grid(puma.joint_ranges[a:b], q if isinstance(q, int) else q[a:b])
        assert torch.equal(moves[:, a:b].unique(dim=0), part.unique(dim=0))
        sizes.append(part.shape[0])
    assert moves.shape == (max(sizes), 6)


def test_sensor_noise_statistics(puma: Robot) -> None:
    split = VirtualSplit(puma, 3)
    theta = puma.random_joints(1, torch.Generator().manual_seed(0)).expand(20_000, 6)
    clean_end, clean_mid = split.measure(theta)
    g = torch.Generator().manual_seed(5)
    end, mid = split.measure(theta, position_sigma_mm=0.5, rotation_sigma_deg=0.2, generator=g)
    for noisy, clean in ((end, clean_end), (mid, clean_mid)):
        dt = (noisy[:, :3, 3] - clean[:, :3, 3]) * 1e3  # (M, 3) mm
        torch.testing.assert_close(
            dt.mean(0), torch.zeros(3, dtype=torch.float64), atol=0.02, rtol=0
        )
        torch.testing.assert_close(
            dt.std(0), torch.full((3,), 0.5, dtype=torch.float64), atol=0.02, rtol=0
        )
        R = clean[:, :3, :3].mT @ noisy[:, :3, :3]
        omega = (
            torch.stack(
                [R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1
            )
            / 2
        )
        omega_deg = torch.rad2deg(omega)  # small angles: the skew part is the rotation vector
        torch.testing.assert_close(
            omega_deg.std(0), torch.full((3,), 0.2, dtype=torch.float64), atol=0.01, rtol=0
        )
        torch.testing.assert_close(
            omega_deg.mean(0), torch.zeros(3, dtype=torch.float64), atol=0.01, rtol=0
        )
    with pytest.raises(ValueError, match="generator"):
        split.measure(theta, position_sigma_mm=0.1)


def test_full_grid_counts_and_ranges(puma: Robot) -> None:
    grid = plan.full_grid(puma.joint_ranges, 3)
    assert grid.shape == (3**6, 6)
    torch.testing.assert_close(grid.min(0).values, puma.joint_ranges[:, 0])
    torch.testing.assert_close(grid.max(0).values, puma.joint_ranges[:, 1])
    assert grid.unique(dim=0).shape[0] == 3**6
    mixed = plan.full_grid(puma.joint_ranges, [2, 3, 4, 2, 2, 2], layout="chebyshev")
    assert mixed.shape == (2 * 3 * 4 * 8, 6)
    assert [mixed[:, j].unique().numel() for j in range(6)] == [2, 3, 4, 2, 2, 2]


@pytest.mark.parametrize(("q", "k"), [(8, 3), (4, 2), ([3, 4, 5, 2, 3, 2], 3)])
def test_paired_grid_visits_every_node_of_both_grids(puma: Robot, q, k: int) -> None:
    moves = plan.paired_grid(puma.joint_ranges, q, k)
    full_a = plan.full_grid(puma.joint_ranges[:k], q if isinstance(q, int) else q[:k])
    full_b = plan.full_grid(puma.joint_ranges[k:], q if isinstance(q, int) else q[k:])
    assert moves.shape == (max(full_a.shape[0], full_b.shape[0]), 6)
    for half, full in ((moves[:, :k], full_a), (moves[:, k:], full_b)):
        assert half.unique(dim=0).shape[0] == full.shape[0]
        assert torch.equal(half.unique(dim=0), full.unique(dim=0))


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (
            lambda r: r.fk(torch.zeros(4, 5, dtype=torch.float64)),
            r"joints: expected shape \(\.\.\., 6\)",
        ),
        (
            lambda r: r.fk(torch.zeros(6, dtype=torch.float32)),
            "joints: expected dtype torch.float64",
        ),
        (
            lambda r: r.fk(torch.full((6,), float("nan"), dtype=torch.float64)),
            "joints: expected finite",
        ),
        (lambda r: r.fk(torch.zeros(6, dtype=torch.float64), "link9"), "link: expected one of"),
        (lambda r: VirtualSplit(r, 0), r"k: expected an int >= 1"),
        (lambda r: VirtualSplit(r, 6), r"k: expected 1 <= k <= 5"),
        (
            lambda r: r.with_joint_ranges([[0.0, -1.0]] * 6),
            "joint_ranges: expected low < high .* joint 1",
        ),
        (lambda r: plan.full_grid(torch.tensor([[0.0, 1.0], [2.0, 2.0]]).double(), 3), "joint 2"),
        (lambda r: plan.full_grid(r.joint_ranges, 1), r"q: expected an int >= 2"),
        (lambda r: plan.full_grid(r.joint_ranges, [3, 3]), r"q: expected an int or 6 ints"),
        (lambda r: plan.paired_grid(r.joint_ranges, 3, 6), r"k: expected 1 <= k <= 5"),
        (lambda r: Robot.from_dh([(0.1, 0, 0, 0)], [[0.0, 1.0]], convention="craig"), "convention"),
        (
            lambda r: Robot.from_dh([(0.1, 0, 0, 0)], [[0.0, 1.0], [0.0, 1.0]]),
            r"joint_ranges: expected shape \(1, 2\)",
        ),
    ],
)
def test_bad_input(puma: Robot, call, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        call(puma)


def test_rotation_matrix_is_rodrigues(generator) -> None:
    from torch_psom.robot import rotation_matrix

    w = torch.randn(50, 3, generator=generator, dtype=torch.float64)
    x, y, z = w.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1),
                        torch.stack([-y, x, zero], -1)], -2)  # fmt: skip
    torch.testing.assert_close(
        rotation_matrix(w), torch.linalg.matrix_exp(skew), atol=1e-12, rtol=0
    )
    torch.testing.assert_close(
        rotation_matrix(torch.zeros(3, dtype=torch.float64)), torch.eye(3).double()
    )
    tiny = torch.tensor([1e-9, -2e-9, 3e-9], dtype=torch.float64)
    torch.testing.assert_close(
        rotation_matrix(tiny)[2, 1], torch.tensor(1e-9).double(), atol=1e-20, rtol=1e-6
    )
