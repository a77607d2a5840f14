"""Least squares on the PSOM's bases: exactness of the trigonometric basis on rigid arms,
interpolation as its special case, online updates, what too few movements are told, and how
noise averages out."""

from __future__ import annotations

import dataclasses
import itertools
import math

import pytest
import torch

from torch_psom import ClassicIK, CompositeIK, plan
from torch_psom.experiments import draw_targets, evaluate
from torch_psom.robot import Robot
from torch_psom.virtual import VirtualSplit


def random_arm(seed: int, prismatic: tuple[int, ...] = ()) -> Robot:
    """A random 6-joint arm (standard DH, link lengths up to 0.4 m, any twists), revolute but for
    the joints in ``prismatic``; revolute ranges of 100-200 degrees, prismatic of 0.2-0.4 m."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(6, 5, generator=g, dtype=torch.float64)
    dh = torch.stack([0.4 * u[:, 0], math.pi * (2 * u[:, 1] - 1), 0.3 * u[:, 2],
                      math.pi * (2 * u[:, 3] - 1)], -1)  # fmt: skip
    span = torch.where(
        torch.tensor([j in prismatic for j in range(6)]),
        0.2 + 0.2 * u[:, 4],
        math.radians(100) + math.radians(100) * u[:, 4],
    )
    low = -span / 2 + 0.1
    types = ["prismatic" if j in prismatic else "revolute" for j in range(6)]
    return Robot.from_dh(dh, torch.stack([low, low + span], -1), joint_types=types)


def measured(robot: Robot, joints: torch.Tensor, sigma_mm: float = 0.0, seed: int = 0):
    degrees = math.degrees(sigma_mm / 1000 / 0.5)
    g = torch.Generator().manual_seed(seed)
    return VirtualSplit(robot, 3).measure(
        joints, position_sigma_mm=sigma_mm, rotation_sigma_deg=degrees, generator=g
    )


def model_error_mm(model: CompositeIK, robot: Robot, count: int = 300) -> torch.Tensor:
    """The learned forward map against the true one at random joints: ``(count,)`` mm."""
    held_out = robot.random_joints(count, torch.Generator().manual_seed(99))
    return model.validate(held_out, robot.fk(held_out)).position_mm


@pytest.mark.parametrize("prismatic", [(), (2,), (1, 4)])
@pytest.mark.parametrize("seed", [0, 1])
def test_degree_one_is_exact_for_rigid_arms_from_three_nodes_per_joint(seed, prismatic) -> None:
    robot = random_arm(seed, prismatic)
    joints = plan.paired_grid(robot.joint_ranges, 3, 3)  # 27 movements
    model = CompositeIK.fit(joints, *measured(robot, joints), k=3, basis="fourier",
                            joint_types=robot.joint_types)  # fmt: skip
    kinds = [type(b).__name__ for p in model.psoms for b in p.axes]
    assert kinds == ["PolynomialBasis" if j in prismatic else "FourierBasis" for j in range(6)]
    assert model_error_mm(model, robot).max() < 1e-9
    # The inverse too: random targets of the arm are reached exactly.
    evaluation = evaluate(model, robot, draw_targets(robot, 100, seed=3))
    reached = evaluation.result.converged
    assert reached.double().mean() >= 0.95 and evaluation.position_mm[reached].max() < 1e-6


@pytest.mark.parametrize("prismatic", [(), (2,)])
def test_degree_one_is_exact_from_random_movements(prismatic) -> None:
    robot = random_arm(5, prismatic)
    joints = robot.random_joints(100, torch.Generator().manual_seed(1))  # no grid at all
    model = CompositeIK.fit(joints, *measured(robot, joints), k=3, basis="fourier",
                            ranges=robot.joint_ranges, joint_types=robot.joint_types)  # fmt: skip
    assert model_error_mm(model, robot).max() < 1e-9
    torch.testing.assert_close(model.joint_ranges, robot.joint_ranges)


def test_the_default_fit_chooses_degree_one_for_a_rigid_arm_and_says_why(puma) -> None:
    joints = plan.paired_grid(puma.joint_ranges, 5, 3)
    model = CompositeIK.fit(joints, *measured(puma, joints, 0.05), k=3)
    for report in model.fit_reports:
        assert report.label == "fourier degree 1"
        labels = [c.label for c in report.candidates]
        assert labels[:3] == ["fourier degree 1", "fourier degree 2", "fourier degree 3"]
        assert labels[3] == "lagrange 5x5x5 (the grid's nodes)"
        chosen, *others = report.candidates
        assert chosen.loo_rms < others[0].loo_rms  # degree 2 overfits the noise
        assert others[2].loo_rms == math.inf  # interpolation: no leave-one-out error
        assert 0.01 < chosen.loo_position_mm < 0.2  # of the order of the 0.05 mm noise
        assert "needs at least 343 movements, got 125" in others[1].note


def test_least_squares_on_the_grids_nodes_is_interpolation(puma) -> None:
    joints = plan.paired_grid(puma.joint_ranges, 5, 3)
    F, F_I = measured(puma, joints)
    closed = CompositeIK.fit(joints, F, F_I, k=3, basis="lagrange")  # the grid's means
    nodes = [p.nodes for p in closed.psoms]
    solved = CompositeIK.fit(joints, F, F_I, k=3, basis="lagrange", nodes=nodes[0] + nodes[1])
    for a, b in zip(closed.psoms, solved.psoms, strict=True):  # QR least squares, same nodes
        torch.testing.assert_close(a.weights, b.weights, rtol=0, atol=1e-12)
    # ... and interpolation reproduces every measured pose exactly.
    from torch_psom.pose import frame_to_vector

    torch.testing.assert_close(
        closed.psom_a(joints[:, :3]), frame_to_vector(F_I), atol=1e-14, rtol=0
    )


def test_reports_are_frozen_and_an_update_makes_new_ones(puma) -> None:
    joints = plan.paired_grid(puma.joint_ranges, 3, 3)
    model = CompositeIK.fit(joints, *measured(puma, joints), k=3)
    before = model.fit_reports
    with pytest.raises(dataclasses.FrozenInstanceError):
        before[0].movements = 0.0  # type: ignore[misc]
    more = puma.random_joints(20, torch.Generator().manual_seed(3))
    model.update(more, *measured(puma, more))
    after = model.fit_reports
    assert [r.movements for r in before] == [27, 27] and [r.updates for r in before] == [0, 0]
    assert [r.movements for r in after] == [47, 47] and [r.updates for r in after] == [1, 1]
    assert after[0].candidates == before[0].candidates  # the fit's errors, not the update's


def test_a_fit_then_an_update_is_one_fit_on_the_union(puma) -> None:
    g = torch.Generator().manual_seed(4)
    first, second = puma.random_joints(150, g), puma.random_joints(90, g)
    F1, F_I1 = measured(puma, first, 0.1, seed=1)
    F2, F_I2 = measured(puma, second, 0.1, seed=2)
    options = {"basis": "fourier", "degree": 2, "ranges": puma.joint_ranges}
    model = CompositeIK.fit(first, F1, F_I1, k=3, **options)
    union = CompositeIK.fit(torch.cat([first, second]), torch.cat([F1, F2]),
                            torch.cat([F_I1, F_I2]), k=3, **options)  # fmt: skip
    model.update(second, F2, F_I2)
    held_out = puma.random_joints(200, g)
    # To rounding, as amplified by the conditioning of 125 functions over the workspace (1e-10 m).
    torch.testing.assert_close(
        model.forward_frames(held_out), union.forward_frames(held_out), rtol=0, atol=1e-10
    )
    assert model.fit_reports[0].movements == 240
    # The updated weights reach the solve (its starts and caches follow): the same solutions,
    # to what the models' 1e-11 m apart move them by.
    _, targets = draw_targets(puma, 50, seed=5)
    a, b = model.solve(targets), union.solve(targets)
    assert bool(a.converged.all()) and bool(b.converged.all())
    torch.testing.assert_close(a.joints, b.joints, rtol=0, atol=1e-6)


def test_forget_follows_a_drifting_arm(puma) -> None:
    g = torch.Generator().manual_seed(6)
    before, after = puma, puma.perturbed(seed=2, length_mm=2.0, angle_deg=0.2)  # the arm drifts
    old, new = puma.random_joints(200, g), puma.random_joints(60, g)
    options = {"basis": "fourier", "ranges": puma.joint_ranges}
    model = CompositeIK.fit(old, *measured(before, old), k=3, **options)
    stale = model_error_mm(model, after).mean()
    kept = CompositeIK.fit(old, *measured(before, old), k=3, **options)
    kept.update(new, *measured(after, new), forget=1.0)  # old and new weighed alike: a compromise
    model.update(new, *measured(after, new), forget=0.0)  # only the new movements
    assert model_error_mm(model, after).max() < 1e-9 < stale
    assert model_error_mm(model, after).mean() < model_error_mm(kept, after).mean() < stale
    fresh = CompositeIK.fit(new, *measured(after, new), k=3, **options)
    torch.testing.assert_close(model.psom_a.weights, fresh.psom_a.weights, rtol=0, atol=1e-12)
    half = CompositeIK.fit(old, *measured(before, old), k=3, **options)
    half.update(new, *measured(after, new), forget=0.5)
    assert model_error_mm(half, after).mean() < model_error_mm(kept, after).mean()


@pytest.mark.parametrize(
    ("rows", "options", "match"),
    [
        (slice(0, 20), {"basis": "fourier"},
         r"robot A's basis fourier degree 1 \(27 functions\) needs at least 27 movements, got 20"),
        (slice(0, 60), {"basis": "fourier", "degree": 2},
         r"basis fourier degree 2 \(125 functions\) needs at least 125 movements, got 60"),
        (slice(None), {"basis": "lagrange", "nodes": 12},
         r"lagrange 12x12x12 \(1728 functions\) needs at least 1728 movements, got 512"),
    ],
)  # fmt: skip
def test_too_few_movements_for_the_basis_are_refused_with_the_count(puma, rows, options, match):
    grid = plan.paired_grid(puma.joint_ranges, 8, 3)
    joints = grid[torch.randperm(512, generator=torch.Generator().manual_seed(0))[rows]]
    with pytest.raises(ValueError, match=match):
        CompositeIK.fit(joints, *measured(puma, joints), k=3, **options)


def test_a_joint_that_barely_moves_is_named(puma) -> None:
    joints = plan.paired_grid(puma.joint_ranges, 4, 3).clone()
    joints[:, 1] = torch.where(joints[:, 1] > joints[:, 1].median(), joints[:, 1].max(),
                               joints[:, 1].min())  # fmt: skip  # joint 2 at two values only
    with pytest.raises(ValueError, match=r"joint 2 takes 2 distinct value\(s\) modulo one turn, "
                                         r"its basis needs 3"):  # fmt: skip
        CompositeIK.fit(joints, *measured(puma, joints), k=3, basis="fourier")


def test_a_region_without_movements_is_named(puma) -> None:
    ranges = puma.joint_ranges
    joints = puma.random_joints(400, torch.Generator().manual_seed(8))
    low = float(ranges[2, 0])
    joints[:, 2] = low + (joints[:, 2] - low) * 0.4  # joint 3 only in the lower 40 % of its range
    region = r"joint 3 has no movement in \[0.1\d+, 1.396\] of its range \[-0.6109, 1.396\]"
    with pytest.raises(ValueError, match=r"fourier degree 2 \(125 functions\): " + region):
        CompositeIK.fit(joints, *measured(puma, joints), k=3, basis="fourier", degree=2,
                        ranges=ranges)  # fmt: skip
    # Degree 1 is exact for a rigid joint from any three angles: no region is needed, but the
    # model extrapolates there (and would magnify noisy sensors' errors): a warning says so.
    extrapolates = r"robot A: joint 3 has no movement in \[0.1\d+, 1.396\] \(60 % of its"
    with pytest.warns(UserWarning, match=extrapolates):
        model = CompositeIK.fit(
            joints, *measured(puma, joints), k=3, basis="fourier", ranges=ranges
        )
    assert model_error_mm(model, puma).max() < 1e-9


def test_the_default_fit_refuses_to_only_interpolate_a_coarse_grid(puma) -> None:
    joints = plan.paired_grid(puma.joint_ranges, 2, 3)  # 8 movements: 2 values per joint
    message = (
        r"the default fit of robot A needs at least the degree-1 trigonometric basis .*"
        r"fourier degree 1 \(27 functions\) needs at least 27 movements, got 8\. "
        r"Only lagrange 2x2x2 \(the grid's nodes\) fits the 8 movements.*basis='lagrange'"
    )
    with pytest.raises(ValueError, match=message):
        CompositeIK.fit(joints, *measured(puma, joints), k=3)
    CompositeIK.fit(joints, *measured(puma, joints), k=3, basis="lagrange")  # asked for: fine


def test_a_revolute_range_wider_than_one_turn_needs_a_periodic_basis(puma) -> None:
    joints = plan.paired_grid(puma.joint_ranges, 4, 3).clone()
    joints[:, 0] = joints[:, 0] * 4  # joint 1 over 460 degrees
    wide = puma.with_joint_ranges(puma.joint_ranges * 4)
    F, F_I = measured(wide, joints)
    with pytest.raises(ValueError, match=r"ranges: joint 1 spans 460 deg, more than one turn"):
        CompositeIK.fit(joints, F, F_I, k=3, basis="lagrange")
    model = CompositeIK.fit(joints, F, F_I, k=3, basis="fourier")  # periodic: fine
    assert model.joint_ranges[0, 1] - model.joint_ranges[0, 0] > 2 * math.pi


def test_noise_averages_out_as_one_over_the_root_of_the_movements(puma) -> None:
    errors = []
    for count in (128, 512, 2048):
        joints = puma.random_joints(count, torch.Generator().manual_seed(count))
        F, F_I = measured(puma, joints, 0.1, seed=count)
        model = CompositeIK.fit(joints, F, F_I, k=3, basis="fourier", ranges=puma.joint_ranges)
        errors.append(float(model_error_mm(model, puma, 1000).square().mean().sqrt()))
    # Four times the movements, half the error (1/sqrt(M)), within the spread of one draw.
    for fewer, more in itertools.pairwise(errors):
        assert 1.6 < fewer / more < 2.5, errors


def test_float32_logs_are_judged_as_their_movements_not_their_rounding(puma) -> None:
    """Before, float32 fits were refused where float64 fits the same log exactly: the rank
    test was a pivot ratio of the basis (the degree-1 tensor basis over the PUMA's ranges has
    design condition ~6e6 whatever the movements) in float32's precision. Fits compute in
    float64 and judge the log against the basis's own conditioning; the model is float32."""
    joints = puma.random_joints(6000, torch.Generator().manual_seed(0))
    F = puma.fk(joints)
    model = ClassicIK.fit(joints.float(), F.float(), degree=1, ranges=puma.joint_ranges.float())
    assert model.psom.weights.dtype == torch.float32
    held_out = puma.random_joints(300, torch.Generator().manual_seed(5))
    error = model.validate(held_out.float(), puma.fk(held_out).float()).position_mm
    assert float(error.max()) < 0.01  # mm: float32's rounding of the model, nothing of the fit
    report = model.fit_report
    assert report is not None and report.amplification < 5


def test_too_few_uniform_movements_are_told_so_not_blamed_on_curves(puma) -> None:
    """1500 uniform movements for 729 functions: before, "they lie along curves or tasks"."""
    joints = puma.random_joints(1500, torch.Generator().manual_seed(1))
    with pytest.warns(UserWarning, match=r"too few movements for the basis: 1500 movements for"):
        ClassicIK.fit(joints, puma.fk(joints), degree=1, ranges=puma.joint_ranges)
