"""A new user's first hour: the mistakes that used to pass silently are named (units, F and
F_I swapped, an option ignored, a warm start outside the ranges, a full turn's grid, a log
along curves, a wrong link or a xacro file, a GPU this machine lacks)."""

from __future__ import annotations

import math
import time
import warnings
from pathlib import Path

import pytest
import torch

from torch_psom import ClassicIK, CompositeIK, IKStatus, Robot, plan, robots
from torch_psom.basis import nodes
from torch_psom.experiments import draw_targets, learn
from torch_psom.fit import Axis, BasisOptions, basis_of, range_information
from torch_psom.fit.checks import AXIS_SAMPLES
from torch_psom.grid import paired_points
from torch_psom.ik.compiled import CompiledSolve, timed_solves
from torch_psom.psom import PSOM
from torch_psom.virtual import VirtualSplit


@pytest.fixture(scope="module")
def log(puma):  # the 64-movement paired grid and its frames
    joints = plan.paired_grid(puma.joint_ranges, 4, 3)
    return (joints, *VirtualSplit(puma, 3).measure(joints))


def fit_quietly(*args, **kwargs) -> CompositeIK:  # type: ignore[no-untyped-def]
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        return CompositeIK.fit(*args, **kwargs)


def test_a_clean_log_fits_without_a_word(log) -> None:
    joints, F, F_I = log
    fit_quietly(joints, F, F_I, 3)


def test_joints_in_degrees_are_warned_about_and_the_fit_refused(log) -> None:
    joints, F, F_I = log
    with (
        pytest.warns(UserWarning, match=r"joints: joint 1, .* more than any arm's joint .* degr"),
        pytest.raises(ValueError, match=r"robot A's output varies .* Refused: the model would"),
    ):
        CompositeIK.fit(torch.rad2deg(joints), F, F_I, 3)


def test_joints_that_turn_as_far_as_real_wrists_are_not_taken_for_degrees() -> None:
    """A UR5 over its limits (+/-360 deg on every joint), a log of random movements: fitted
    from its end frames without a word, with its ranges given or not."""
    ur5 = robots.load("ur5", "limits")
    joints = ur5.random_joints(40, torch.Generator().manual_seed(3))
    assert float((joints.amax(0) - joints.amin(0)).max()) > 3 * math.pi  # 1.5 turns and more
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        CompositeIK.fit(joints, ur5.fk(joints), ranges=ur5.joint_ranges)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        CompositeIK.fit(joints, ur5.fk(joints))
    assert not any("degrees" in str(w.message) for w in caught)


def test_wrists_beyond_a_turn_are_mostly_solved_from_the_first_start() -> None:
    """A UR5 over +-360 deg on every joint, learned from 200 random end frames: the first start
    (the closest pair of stored poses) reaches most targets (with Chebyshev-Lobatto anchors,
    dense at the ends of each two-turn range, 40 % needed further starts), and every converged
    solve is the arm's pose to 1 mm by the arm's own FK."""
    ur5 = robots.load("ur5", "limits")
    joints = ur5.random_joints(200, torch.Generator().manual_seed(0))
    model = CompositeIK.fit(joints, ur5.fk(joints), ranges=ur5.joint_ranges)
    _, targets = draw_targets(ur5, 300, seed=1)
    result = model.solve(targets)
    assert float(result.converged.double().mean()) >= 0.995
    assert float(result.restarted.double().mean()) < 0.2
    off = (ur5.fk(result.joints)[:, :3, 3] - targets[:, :3, 3]).norm(dim=-1)[result.converged]
    assert float(off.max()) < 1e-3


def test_a_7_joint_arm_over_its_limits_starts_off_them_and_gives_up_slow_starts(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A Panda over its URDF limits, learned from 200 random end frames: no stored pose sits on
    a joint limit (a start there is held by the box), and no first start runs to the iteration
    limit: held at a limit or drawn to a singular false minimum, it gives up on slow progress
    and the target gets further starts (before both, 37 of 1000 first starts ran all 100
    iterations and a target took 20 iterations on average, over all its starts; now about 10,
    though more targets get further starts: 15 % of these 300); every converged solve is the
    arm's pose to 1 mm by the arm's own FK."""
    import torch_psom.multistart

    panda = robots.load("panda", "limits")
    joints = panda.random_joints(200, torch.Generator().manual_seed(0))
    model = CompositeIK.fit(joints, panda.fk(joints), ranges=panda.joint_ranges)
    lower, upper = panda.joint_ranges.unbind(-1)
    for part in model.relation.parts:
        anchors = part.psom.anchor_points()
        ends = lower[part.columns], upper[part.columns]
        assert bool(((anchors - ends[0]).abs().amin(0) > 0.05).all())
        assert bool(((anchors - ends[1]).abs().amin(0) > 0.05).all())
    first: list[torch.Tensor] = []
    solver = torch_psom.multistart.levenberg_marquardt

    def recording(*args, **kwargs):  # type: ignore[no-untyped-def]
        result = solver(*args, **kwargs)
        if not first:
            first.append(result.iterations.clone())
        return result

    monkeypatch.setattr(torch_psom.multistart, "levenberg_marquardt", recording)
    _, targets = draw_targets(panda, 300, seed=1)
    result = model.solve(targets)
    assert int(first[0].max()) < model.max_iterations
    assert float(result.converged.double().mean()) >= 0.995
    assert float(result.iterations.double().mean()) < 12  # all starts' iterations per target
    assert float(result.restarted.double().mean()) < 0.2
    off = (panda.fk(result.joints)[:, :3, 3] - targets[:, :3, 3]).norm(dim=-1)[result.converged]
    assert float(off.max()) < 1e-3


def test_ranges_given_in_degrees_are_refused_naming_them() -> None:
    """Joints in radians but the datasheet's limits passed in degrees: no arm turns 115 times,
    so the fit is refused (a fit over them would answer joints dozens of turns out)."""
    ur5 = robots.load("ur5", "limits")
    joints = ur5.random_joints(40, torch.Generator().manual_seed(3))
    with pytest.raises(ValueError, match=r"ranges: the ranges given for joint 1, .*\(115 turns\)"):
        CompositeIK.fit(joints, ur5.fk(joints), ranges=torch.rad2deg(ur5.joint_ranges))


def test_frames_in_millimetres_are_warned_about(log) -> None:
    joints, F, F_I = log
    F, F_I = F.clone(), F_I.clone()
    F[:, :3, 3] *= 1000
    F_I[:, :3, 3] *= 1000
    with pytest.warns(UserWarning, match=r"positions up to [\d.]+ m .* millimetres"):
        CompositeIK.fit(joints, F, F_I, 3)
    with pytest.warns(UserWarning, match=r"millimetres"):
        CompositeIK.fit(joints, F, ranges=torch.stack([joints.amin(0), joints.amax(0)], -1))


def test_end_and_mid_frames_swapped_are_refused_naming_the_likely_cause(log) -> None:
    joints, F, F_I = log
    with pytest.raises(ValueError, match=r"robot A's output varies .* F and F_I swapped"):
        CompositeIK.fit(joints, F_I, F, 3)


def test_a_degree_given_is_honoured(puma) -> None:
    joints = plan.paired_grid(puma.joint_ranges, 6, 3)  # 216: degree 2 has 125 functions
    F, F_I = VirtualSplit(puma, 3).measure(joints)
    model = fit_quietly(joints, F, F_I, 3, degree=2)
    assert [r.label for r in model.fit_reports] == ["fourier degree 2"] * 2
    few = joints[:64]
    with pytest.raises(ValueError, match="needs at least 125 movements, got 64"):
        CompositeIK.fit(few, *VirtualSplit(puma, 3).measure(few), 3, degree=2)


def test_a_warm_start_outside_the_learned_ranges_is_warned_about(puma, log) -> None:
    joints, F, F_I = log
    model = fit_quietly(joints, F, F_I, 3)
    start, targets = draw_targets(puma, 5, seed=1)
    far = start.clone()
    far[2, 0] += 10.0
    with pytest.warns(UserWarning, match=r"initial: row 2 has joint 1 = .* outside the learned"):
        model.solve(targets, initial=far)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        model.solve(targets, initial=start)


def test_a_full_turn_is_planned_with_distinct_angles_and_fits(puma) -> None:
    turn = torch.tensor([[-math.pi, math.pi]] * 6, dtype=torch.float64)
    joints = plan.paired_grid(turn, 3, 3)
    for column in joints.T:
        angles = torch.remainder(column - column.min(), 2 * math.pi).unique()
        assert angles.numel() == 3  # -pi and pi would be one angle
    arm = puma.with_joint_ranges(turn)
    model = fit_quietly(joints, *VirtualSplit(arm, 3).measure(joints), 3, ranges=turn)
    _, targets = draw_targets(arm, 200, seed=2)
    result = model.solve(targets)
    error = (arm.fk(result.joints)[:, :3, 3] - targets[:, :3, 3]).norm(dim=-1)
    assert float(result.converged.double().mean()) >= 0.995
    assert float(error[result.converged].max()) < 1e-9


def test_a_grid_with_both_ends_of_a_turn_says_they_are_one_angle(puma) -> None:
    axis = nodes(-math.pi, math.pi, 3, "uniform")  # -pi, 0, pi: the plan's nodes before
    joints = paired_points([axis] * 6, (0, 3, 6))
    arm = puma.with_joint_ranges(torch.tensor([[-math.pi, math.pi]] * 6, dtype=torch.float64))
    F, F_I = VirtualSplit(arm, 3).measure(joints)
    with pytest.raises(ValueError, match=r"-3.142 and 3.142 are one angle, a full turn apart"):
        CompositeIK.fit(joints, F, F_I, 3)


def sweeps(puma, count: int, samples: int) -> torch.Tensor:
    """A trajectory log: straight sweeps between random joint vectors, ``count * samples``."""
    ends = puma.random_joints(count + 1, torch.Generator().manual_seed(0))
    t = torch.linspace(0, 1, samples, dtype=torch.float64)[:, None, None]
    return (ends[:-1] + t * (ends[1:] - ends[:-1])).transpose(0, 1).reshape(-1, puma.dof)


def test_a_trajectory_log_is_not_trusted_between_its_paths(puma) -> None:
    """Leave-one-out on neighbouring samples of a curve says little of the model between the
    curves; the amplification says how much worse it may be there (the model misses by 0.3 m
    where its leave-one-out error is 25 mm)."""
    joints = sweeps(puma, 30, 20)
    F = puma.fk(joints)
    options = {"ranges": puma.joint_ranges, "basis": "lagrange", "nodes": 2}
    with pytest.raises(ValueError, match=r"the arm.s output varies .* 26.2 mm .* Refused"):
        ClassicIK.fit(joints, F, **options)  # 2 nodes per joint cannot hold the arm
    with pytest.warns(UserWarning, match=r"67.3 times worse .* curves or tasks"):
        model = ClassicIK.fit(joints, F, **options, unexplained="keep")
    assert model.fit_report is not None and model.fit_report.amplification > 10
    assert not model.fit_report.explained
    _, targets = draw_targets(puma, 100)
    result = model.solve(targets)
    assert not bool(result.converged.any())  # what its fit said reaches every answer
    assert bool((result.status == IKStatus.UNFIT).any())
    error = (puma.fk(result.joints)[:, :3, 3] - targets[:, :3, 3]).norm(dim=-1)
    assert float(error.mean()) * 1000 > 10 * model.fit_report.chosen.loo_position_mm
    line = sweeps(puma, 6, 100)  # six lines: 42 dimensions of the 64 multilinear functions
    with pytest.raises(ValueError, match=r"rank deficient .* combinations .*\(a trajectory"):
        ClassicIK.fit(line, puma.fk(line), ranges=puma.joint_ranges, basis="lagrange", nodes=2)


def test_random_movements_are_judged_spread(puma) -> None:
    joints = puma.random_joints(100, torch.Generator().manual_seed(0))
    model = fit_quietly(joints, *VirtualSplit(puma, 3).measure(joints), 3)
    assert all(1.0 <= r.amplification < 10 for r in model.fit_reports)


def test_the_range_information_is_that_of_uniform_points() -> None:
    """The Kronecker product of the axes' Gram matrices is the Gram matrix of the tensor
    basis over points spread uniformly (row-major, as the design)."""
    axes = [Axis("revolute", -1.0, 2.0, "joint 1"), Axis("prismatic", 0.0, 0.5, "joint 2")]
    options = BasisOptions.of(degree=1)
    bases = basis_of(axes, torch.zeros(1, 2, dtype=torch.float64), options)[0]
    psom = PSOM(bases, torch.zeros(3, 2, 1, dtype=torch.float64))
    S = AXIS_SAMPLES
    t = (torch.arange(S, dtype=torch.float64) + 0.5) / S
    points = torch.cartesian_prod(-1.0 + 3.0 * t, 0.5 * t)
    design = psom.design(points)
    assert torch.allclose(range_information(bases), design.mT @ design / S**2)


URDF = """<?xml version="1.0"?>
<robot name="two">
  <link name="base"/><link name="upper"/><link name="tip"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="upper"/>
    <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="upper"/><child link="tip"/>
    <origin xyz="0.3 0 0"/><axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
  <transmission name="t1"><type>transmission_interface/SimpleTransmission</type>
    <joint name="j1"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="m1"><hardwareInterface>EffortJointInterface</hardwareInterface></actuator>
  </transmission>
</robot>
"""


def test_a_urdf_loads_without_printing_its_unknown_tags(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "two.urdf"
    path.write_text(URDF)
    arm = Robot.from_urdf(path, "tip")
    assert arm.dof == 2
    captured = capfd.readouterr()
    assert "Unknown tag" not in captured.err + captured.out


def test_a_wrong_end_link_lists_the_links(tmp_path: Path) -> None:
    path = tmp_path / "two.urdf"
    path.write_text(URDF)
    with pytest.raises(ValueError, match=r"end_link: .* no link 'tool0'; its links: base, upper"):
        Robot.from_urdf(path, "tool0")


def test_a_xacro_file_says_how_to_expand_it(tmp_path: Path) -> None:
    path = tmp_path / "arm.urdf.xacro"
    path.write_text(URDF.replace('<robot name="two">', '<robot xmlns:xacro="x" name="two">'))
    with pytest.raises(ValueError, match=r"xacro file .* xacro arm.urdf.xacro > arm.urdf"):
        Robot.from_urdf(path, "tip")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_moving_to_a_gpu_this_machine_lacks_is_a_clear_error(puma) -> None:
    model = learn("composite", puma, 3)
    with pytest.raises(ValueError, match=r"device: 'cuda' asked, .* 0 CUDA device"):
        model.to("cuda")
    with pytest.raises(ValueError, match=r"device: 'cuda:0' asked"):
        Robot.from_dh(torch.zeros(2, 4, dtype=torch.float64), [[-1, 1]] * 2, device="cuda:0")
    assert model.to(torch.float32).psoms[0].weights.dtype == torch.float32


# ---------------------------------------------------------------------------- 7-DOF, paths

HOME = torch.tensor([0.0, 0.6, 0.0, -1.2, 0.0, 0.9, 0.0], dtype=torch.float64)


@pytest.fixture(scope="module")
def noisy_iiwa():  # -> (Robot, CompositeIK): 512 movements measured by 0.05 mm sensors
    arm = robots.load("iiwa14")
    joints = plan.paired_grid(arm.joint_ranges, 8, cuts=(2, 4))
    F, F_I = VirtualSplit(arm, cuts=(2, 4)).measure(
        joints, 0.05, math.degrees(0.05 / 500), torch.Generator().manual_seed(0)
    )
    return arm, CompositeIK.fit(joints, F, F_I, cuts=(2, 4))


def test_a_noisy_redundant_models_warm_start_keeps_to_the_start(noisy_iiwa) -> None:
    """Once the target is reached within what the model explains, the solve stops: chasing the
    part of the residual no joints remove slid the arm along its self-motion (0.18 rad median,
    0.98 max, 94 iterations before)."""
    arm, model = noisy_iiwa
    true, targets = draw_targets(arm, 100, seed=1)
    result = model.solve(targets, initial=true)
    distance = (result.joints - true).abs().amax(-1)
    assert bool(result.converged.all())
    assert float(distance.median()) < 1e-3 and float(distance.max()) < 0.01
    assert float(result.iterations.double().mean()) < 10


def smooth_path(count: int = 100) -> torch.Tensor:
    t = torch.linspace(0, 1, count, dtype=torch.float64)[:, None]
    j = torch.arange(7, dtype=torch.float64)
    return HOME + 0.6 * torch.sin(4 * math.pi * t * (0.5 + 0.1 * j) + j)


def test_a_path_on_a_noisy_redundant_model_is_continuous(noisy_iiwa) -> None:
    arm, model = noisy_iiwa
    path = smooth_path()
    solved = model.solve_path(arm.fk(path), path[0], max_step=0.15)
    true_step = float(path.diff(dim=0).abs().max())  # 0.084 rad
    assert bool(solved.result.converged.all()) and not bool(solved.jumped.any())
    assert float(solved.steps.max()) < 1.5 * true_step  # 0.27 rad with plain warm starts before
    error = (arm.fk(solved.result.joints)[:, :3, 3] - arm.fk(path)[:, :3, 3]).norm(dim=-1)
    assert float(error.max()) < 0.5e-3  # metres: the model's own error


@pytest.fixture(scope="module")
def puma_full_turn(puma):  # joint 1 over a full turn, and its model
    limits = puma.joint_ranges.clone()
    limits[0] = torch.tensor([-math.pi, math.pi])
    arm = puma.with_joint_ranges(limits)
    return arm, learn("composite", arm, 3, ranges=limits)  # the plan's 3 angles: 2/3 of the turn


@pytest.mark.parametrize("count", [40, 5])  # steps of 0.026 and 0.25 rad
def test_a_path_through_a_range_limit_is_flagged_where_it_jumps(puma_full_turn, count) -> None:
    """Joint 1 turning past its limit at +pi: the arm must turn all the way back, and the path
    says where; on a path coarser than ``max_step`` there only (every step was flagged)."""
    arm, model = puma_full_turn
    path = torch.tensor([0.0, -2.7, 0.4, -0.9, -0.7, -0.7], dtype=torch.float64).repeat(count, 1)
    path[:, 0] = torch.linspace(2.6, 3.6, count, dtype=torch.float64)  # 3.6 is -2.68: past pi
    wrapped = torch.remainder(path + math.pi, 2 * math.pi) - math.pi
    solved = model.solve_path(arm.fk(wrapped), wrapped[0], max_step=0.2)
    crossing = int(torch.nonzero(path[:, 0] > math.pi)[0])
    assert torch.nonzero(solved.jumped).squeeze(1).tolist() == [crossing]
    assert float(solved.steps[crossing]) > 5.0
    assert float(solved.steps[~solved.jumped].max()) < 1.01 / (count - 1)  # the path's own
    assert bool(solved.result.converged.all())


def test_a_path_refuses_what_it_cannot_use(noisy_iiwa) -> None:
    arm, model = noisy_iiwa
    targets = arm.fk(smooth_path(3))
    with pytest.raises(ValueError, match="max_step: expected a positive number"):
        model.solve_path(targets, HOME, max_step=0.0)
    with pytest.raises(ValueError, match=r"initial: expected shape \(7,\)"):
        model.solve_path(targets, HOME[:6])


def test_compiled_modes_that_do_not_pay_off_solve_eagerly_and_say_so() -> None:
    compiled = CompiledSolve(max_batch=1, iterations=8, steps=None)
    cold, warm = (False, False), (True, False)

    def cold_run(i: int) -> None:  # compiled slower than eager
        time.sleep(0.02 if cold not in compiled.eager_modes else 0.0)

    def warm_run(i: int) -> None:  # compiled faster
        time.sleep(0.0 if warm not in compiled.eager_modes else 0.02)

    with pytest.warns(RuntimeWarning, match=r"compiled cold solves took [\d.]+ ms against"):
        compiled.keep_faster({cold: cold_run, warm: warm_run}, 2)
    assert compiled.eager_modes == {cold}
    assert not compiled.takes(1, cold) and compiled.takes(1, warm) and not compiled.takes(2, warm)


@pytest.mark.parametrize("joints", [6, 7])
def test_the_timing_of_compiled_modes_runs_every_solve_a_mode_serves(joints: int) -> None:
    """A warm start of an arm of more than 6 joints is a posture solve: its mode is timed on
    warm starts and on solves toward the middle posture, not on either alone."""
    asked: list[str] = []

    def solve(targets: torch.Tensor, initial: object = None, posture: object = None) -> None:
        asked.append("warm" if initial is not None else "cold" if posture is None else "posture")

    ranges = torch.tensor([[-1.0, 1.0]] * joints, dtype=torch.float64)
    frames = lambda q: torch.eye(4, dtype=q.dtype).expand(q.shape[0], 4, 4)  # noqa: E731
    runs = timed_solves(solve, frames, ranges, posture=True)
    served = {(False, False): ["cold"], (True, True): ["posture"]}
    if joints > 6:
        served[(True, True)] = ["warm", "posture"]
    else:
        served[(True, False)] = ["warm"]
    assert set(runs) == set(served)
    for mode, solves in served.items():
        asked.clear()
        runs[mode](0)
        assert asked == solves, mode
