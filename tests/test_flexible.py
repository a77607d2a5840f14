"""The elastostatic arm: its fixed point against a finite-difference torque balance, the rigid arm
as the limit of infinite stiffness, payloads per movement, and the shipped descriptions."""

from __future__ import annotations

import math
import re

import pytest
import torch

from torch_psom import plan, robots
from torch_psom.flexible import STANDARD_GRAVITY, Body, FlexibleRobot
from torch_psom.robot import Robot
from torch_psom.virtual import VirtualSplit

FLEXIBLE = ["puma560", "ur5", "panda", "iiwa14"]


def stanford_flexible() -> FlexibleRobot:
    """The Stanford arm (a prismatic joint) with made-up bodies and stiffness."""
    arm = robots.load("stanford")
    bodies = [Body(name, 2.0 + i, (0.01 * i, -0.02, 0.05)) for i, name in enumerate(arm.link_names)]
    return FlexibleRobot(arm, bodies, [3e4, 2e4, 5e4, 5e3, 5e3, 5e3], payload_point=(0, 0, 0.1))


def arms() -> list[FlexibleRobot]:
    return [robots.load_flexible(name) for name in FLEXIBLE] + [stanford_flexible()]


@pytest.mark.parametrize("arm", arms(), ids=[*FLEXIBLE, "stanford"])
@pytest.mark.parametrize("payload", [0.0, 4.0])
def test_fixed_point_balances_the_springs_against_gravity(arm: FlexibleRobot, payload: float):
    # K (theta* - theta) = -dV/dtheta at theta*, the potential differentiated numerically: an
    # independent check of the torques from the joint axes, of their signs and of the fixed point.
    joints = arm.random_joints(6, torch.Generator().manual_seed(3))
    settled = arm.deflected(joints, payload)
    h = 1e-6
    gradient = torch.zeros_like(joints)
    for j in range(arm.dof):
        step = torch.zeros(arm.dof, dtype=joints.dtype)
        step[j] = h
        up = arm.potential_energy(settled + step, payload)
        down = arm.potential_energy(settled - step, payload)
        gradient[:, j] = (up - down) / (2 * h)
    springs = arm.stiffness * (settled - joints)
    scale = gradient.abs().max()
    assert float(scale) > 0.1  # the load is real
    torch.testing.assert_close(springs, -gradient, atol=1e-6 * float(scale), rtol=0)
    torch.testing.assert_close(arm.gravity_torques(settled, payload), -gradient,
                               atol=1e-6 * float(scale), rtol=0)  # fmt: skip


def planar_2r(stiffness: float) -> tuple[FlexibleRobot, float, float, float, float, float]:
    """A planar 2R arm in the x-y plane, gravity along -y: uniform links, a payload at the tip."""
    a1, a2, m1, m2, mp = 0.5, 0.3, 4.0, 2.0, 3.0
    rigid = Robot.from_dh([[a1, 0, 0, 0], [a2, 0, 0, 0]], [[-3, 3], [-3, 3]])
    # DH frame i sits at the far end of link i, its x axis along the link.
    bodies = [Body("link1", m1, (-a1 / 2, 0, 0)), Body("link2", m2, (-a2 / 2, 0, 0))]
    arm = FlexibleRobot(rigid, bodies, [stiffness] * 2, gravity=(0, -STANDARD_GRAVITY, 0))
    return arm, a1, a2, m1, m2, mp


def test_gravity_torques_of_a_planar_arm_match_the_textbook():
    arm, a1, a2, m1, m2, mp = planar_2r(1e4)
    joints = arm.random_joints(20, torch.Generator().manual_seed(4))
    t1, t12 = joints[:, 0], joints[:, 0] + joints[:, 1]
    g = STANDARD_GRAVITY
    # tau = -dV/dtheta, V = g sum_i m_i y_i with y the height of each centre of mass.
    tau2 = -g * (m2 * a2 / 2 + mp * a2) * t12.cos()
    tau1 = -g * (m1 * a1 / 2 + (m2 + mp) * a1) * t1.cos() + tau2
    expected = torch.stack([tau1, tau2], -1)
    torch.testing.assert_close(arm.gravity_torques(joints, mp), expected, atol=1e-12, rtol=0)


def test_a_stiff_arm_deflects_by_its_compliance_times_the_torque():
    # First order in 1/k: theta* - theta = K^-1 tau(theta) + O(1/k^2), so the linear forecast's
    # relative error falls as 1/k (here about 25 N m/rad over k).
    relative = []
    for k in (1e5, 1e7):
        arm, *_, mp = planar_2r(k)
        joints = arm.random_joints(20, torch.Generator().manual_seed(5))
        moved = arm.deflected(joints, mp) - joints
        linear = arm.gravity_torques(joints, mp) / k
        relative.append(float((moved - linear).abs().max() / linear.abs().max()))
        assert relative[-1] <= 100 / k
    assert 80 < relative[0] / relative[1] < 120


def test_infinite_stiffness_is_the_rigid_arm_exactly():
    puma = robots.load_flexible("puma560")
    stiff = FlexibleRobot(puma.rigid, puma.bodies, [math.inf] * 6)
    joints = puma.random_joints(50, torch.Generator().manual_seed(0))
    assert torch.equal(stiff.fk(joints, payload=5.0), puma.rigid.fk(joints))
    assert torch.equal(stiff.deflected(joints, 5.0), joints)
    # A joint of infinite stiffness does not move; the others still yield.
    partly = FlexibleRobot(puma.rigid, puma.bodies, [2e5, math.inf, 5e4, 1.5e4, 1.5e4, 1e4])
    moved = partly.deflected(joints, 5.0) - joints
    assert torch.equal(moved[:, 1], torch.zeros(50, dtype=joints.dtype))
    assert float(moved[:, 2].abs().max()) > 1e-5


def test_the_shipped_puma_sags_as_measured_on_light_industrial_arms():
    puma = robots.load_flexible("puma560")
    joints = puma.random_joints(1000, torch.Generator().manual_seed(0))
    rigid = puma.rigid.fk(joints)[:, :3, 3]
    sag = {kg: (puma.fk(joints, payload=kg)[:, :3, 3] - rigid).norm(dim=-1) * 1000
           for kg in (0.0, 5.0)}  # fmt: skip
    assert 0.2 < float(sag[0.0].mean()) < 0.35
    assert 0.5 < float(sag[5.0].mean()) < 0.7
    # A weight at the tool lowers it, wherever the arm is: to first order by m g J_z K^-1 J_z^T.
    drop = puma.fk(joints, payload=5.0)[:, 2, 3] - puma.fk(joints)[:, 2, 3]
    assert bool((drop < 0).all())


def test_payload_per_movement_matches_one_payload_at_a_time():
    puma = robots.load_flexible("puma560")
    joints = puma.random_joints(12, torch.Generator().manual_seed(1))
    payload = torch.linspace(0, 5, 12, dtype=torch.float64)
    together = puma.fk(joints, payload=payload)
    one_by_one = torch.stack([puma.fk(joints[i], payload=float(payload[i])) for i in range(12)])
    torch.testing.assert_close(together, one_by_one, atol=1e-15, rtol=0)
    # Leading batch dims broadcast.
    grid = puma.fk(joints.reshape(3, 4, 6), payload=payload.reshape(3, 4))
    torch.testing.assert_close(grid.reshape(12, 4, 4), together, atol=0, rtol=0)


def test_measure_takes_the_payload_and_plans_take_the_flexible_arm():
    puma = robots.load_flexible("puma560")
    joints = plan.paired_grid(puma.joint_ranges, 3, 3)
    payload = torch.full((joints.shape[0],), 2.0, dtype=torch.float64)
    F, F_I = VirtualSplit(puma, 3).measure(joints, payload=payload)
    frames = puma.frames(joints, payload=2.0)
    torch.testing.assert_close(F, frames[puma.end_link], atol=0, rtol=0)
    torch.testing.assert_close(F_I, frames["link3"], atol=0, rtol=0)
    rigid_F, _ = VirtualSplit(puma.rigid, 3).measure(joints)
    assert float((F - rigid_F)[:, :3, 3].norm(dim=-1).min()) > 1e-5  # it sags
    with pytest.raises(TypeError, match=r"payload: .* rigid Robot"):
        VirtualSplit(puma.rigid, 3).measure(joints, payload=2.0)


def test_derived_arms_stay_flexible():
    puma = robots.load_flexible("puma560")
    assert isinstance(puma.perturbed(seed=1), FlexibleRobot)
    narrower = puma.with_joint_ranges(puma.joint_ranges * 0.5)
    assert isinstance(narrower, FlexibleRobot)
    assert torch.equal(narrower.stiffness, puma.stiffness)
    assert not isinstance(puma.rigid, FlexibleRobot)


def test_urdf_inertials_are_read_from_the_file():
    panda = robots.load_flexible("panda")
    masses = {b.frame: b.mass for b in panda.bodies}
    assert masses["panda_link1"] == 2.7907  # robots/fer/inertials.yaml of franka_description
    assert {b.frame: b.com for b in panda.bodies}["panda_link4"] == (-0.05113, 0.05825, 0.01698)
    assert len(robots.load_flexible("iiwa14").bodies) == 8


def test_bad_input_is_named():
    puma = robots.load_flexible("puma560")
    joints = puma.random_joints(3, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="payload: expected masses >= 0 kg"):
        puma.fk(joints, payload=-1.0)
    with pytest.raises(ValueError, match="payload: expected a number or a shape"):
        puma.fk(joints, payload=torch.ones(4, dtype=torch.float64))
    with pytest.raises(ValueError, match="payload: expected finite"):
        puma.fk(joints, payload=math.nan)
    with pytest.raises(ValueError, match="stiffness: expected 6 positive"):
        FlexibleRobot(puma.rigid, puma.bodies, [1e5] * 5 + [0.0])
    with pytest.raises(ValueError, match=re.escape("stiffness: expected shape (6,)")):
        FlexibleRobot(puma.rigid, puma.bodies, [1e5] * 5)
    with pytest.raises(ValueError, match="bodies: 'nowhere' is not a frame"):
        FlexibleRobot(puma.rigid, [Body("nowhere", 1.0, (0, 0, 0))], [1e5] * 6)
    with pytest.raises(ValueError, match="no \\[elastostatics\\] table"):
        robots.load_flexible("stanford")
    soft = FlexibleRobot(puma.rigid, puma.bodies, [1e5, 30.0, 5e4, 1.5e4, 1.5e4, 1e4])
    with pytest.raises(ValueError, match=r"stiffness: the fixed point .* does not settle"):
        soft.fk(joints, payload=5.0)
