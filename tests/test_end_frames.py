"""Learning from the end frame alone (no F_I, no nominal model): the chain learned exactly from
random and task-shaped logs, judged against the arm's own FK; what the log leaves undetermined
refused or warned about; too few movements and impossible frames named; updates, saving,
validation and compiled solves of such models."""

from __future__ import annotations

import copy
import math
import warnings
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from torch_psom import ClassicIK, CompositeIK, robots
from torch_psom.experiments import draw_targets, surface_task
from torch_psom.ik.chain import FactorChain
from torch_psom.ik.fitting import unexplained_part
from torch_psom.pose import frame_errors
from torch_psom.robot import Robot
from torch_psom.virtual import add_sensor_noise


def random_log(robot: Robot, count: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    joints = robot.random_joints(count, torch.Generator().manual_seed(seed))
    return joints, robot.fk(joints)


def model_error_mm(model: CompositeIK, robot: Robot, count: int = 300) -> torch.Tensor:
    """The learned forward map against the arm's own FK at random joints of its ranges."""
    joints = robot.random_joints(count, torch.Generator().manual_seed(99))
    return frame_errors(model.forward_frames(joints), robot.fk(joints))[0]


def solved_mm(model: CompositeIK, robot: Robot, count: int) -> tuple[torch.Tensor, float]:
    """True IK errors on random targets of the arm's ranges, and the fraction converged."""
    _, targets = draw_targets(robot, count)
    result = model.solve(targets)
    return frame_errors(robot.fk(result.joints), targets)[0], float(
        result.converged.double().mean()
    )


@pytest.fixture(scope="module")
def worn_puma(puma) -> Robot:
    return puma.perturbed(seed=1)


@pytest.fixture(scope="module")
def puma_30(puma) -> CompositeIK:
    return CompositeIK.fit(*random_log(puma, 30, seed=0), ranges=puma.joint_ranges)


def test_the_puma_from_30_random_end_frames(puma, puma_30) -> None:
    error, converged = solved_mm(puma_30, puma, 300)
    assert float(error.median()) <= 1e-6 and float(error.mean()) <= 1e-5 and converged >= 0.999
    assert puma_30.chain is not None and puma_30.chain.kind == "rigid"
    report = puma_30.fit_reports[0]
    assert report.source.startswith("the end frames: a rigid chain of 6 joints")
    assert report.converged and 0 < report.iterations <= 500 and report.judgement == ""
    assert report.amplification < 3  # random movements cover the ranges
    assert report.movements == 30 and report.residual_rms < 1e-12


@pytest.mark.parametrize(("name", "seed"), [("puma560", 1), ("ur5", 2)])
def test_perturbed_arms_from_30_random_end_frames(name: str, seed: int) -> None:
    arm = robots.load(name).perturbed(seed=seed)
    model = CompositeIK.fit(*random_log(arm, 30, seed=3), ranges=arm.joint_ranges)
    assert float(model_error_mm(model, arm).max()) < 1e-9
    error, converged = solved_mm(model, arm, 200)
    assert float(error.median()) <= 1e-6 and float(error.mean()) <= 1e-5 and converged >= 0.999


def test_a_seven_joint_arm_from_40_random_end_frames() -> None:
    arm = robots.load("iiwa14")
    model = CompositeIK.fit(*random_log(arm, 40, seed=4), ranges=arm.joint_ranges)
    assert model.cuts == (3,) and float(model_error_mm(model, arm).max()) < 1e-9
    error, converged = solved_mm(model, arm, 200)
    assert float(error.median()) <= 1e-6 and converged >= 0.995


def test_noisy_sensors_are_averaged(worn_puma) -> None:
    joints = worn_puma.random_joints(200, torch.Generator().manual_seed(5))
    sigma = 0.1  # mm per axis, and the angle that moves a point 0.5 m away as much
    F = add_sensor_noise(worn_puma.fk(joints), sigma, math.degrees(sigma / 500),
                         torch.Generator().manual_seed(6))  # fmt: skip
    model = CompositeIK.fit(joints, F, ranges=worn_puma.joint_ranges)
    error, converged = solved_mm(model, worn_puma, 300)
    assert float(error.mean()) <= 0.06 and float(error.max()) <= 0.25 and converged == 1.0
    # The chain's residual is the sensors' noise, not what a chain cannot hold: no warning.
    assert model.fit_reports[0].judgement == ""


def test_three_surface_tasks_determine_the_whole_ranges(worn_puma) -> None:
    joints = torch.cat([surface_task(worn_puma, 100, seed) for seed in (10, 11, 12)])
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # nothing to warn of
        model = CompositeIK.fit(joints, worn_puma.fk(joints), ranges=worn_puma.joint_ranges)
    assert float(model_error_mm(model, worn_puma).mean()) <= 1e-3
    assert model.fit_reports[0].amplification < 10


def test_one_surface_task_is_warned_about_naming_where_to_move(worn_puma) -> None:
    joints = surface_task(worn_puma, 100, 10)
    with pytest.warns(UserWarning, match=r"determine the chain \d+ times worse over the learned "
                      r"ranges .* near joints \[-?\d+ deg, "):  # fmt: skip
        model = CompositeIK.fit(joints, worn_puma.fk(joints), ranges=worn_puma.joint_ranges)
    report = model.fit_reports[0]
    assert report.amplification > 10 and "times worse" in report.judgement
    # With sensor noise the warning is what happens: errors grow away from the task.
    F = add_sensor_noise(worn_puma.fk(joints), 0.1, math.degrees(0.1 / 500),
                         torch.Generator().manual_seed(7))  # fmt: skip
    with pytest.warns(UserWarning, match="times worse"):
        noisy = CompositeIK.fit(joints, F, ranges=worn_puma.joint_ranges)
    at_task = frame_errors(noisy.forward_frames(joints), worn_puma.fk(joints))[0].mean()
    assert float(model_error_mm(noisy, worn_puma).mean()) > 2 * float(at_task)


def test_a_joint_the_log_never_moves_is_refused_by_name(puma) -> None:
    joints, _ = random_log(puma, 40, seed=8)
    joints[:, 3] = puma.joint_ranges[3].mean()  # joint 4 held still
    with pytest.raises(ValueError, match=r"do not determine the chain at joints? .*4"):
        CompositeIK.fit(joints, puma.fk(joints), ranges=puma.joint_ranges)


def test_too_few_movements_name_the_number_needed(puma) -> None:
    with pytest.raises(ValueError, match=r"needs at least 13 movements .* got 12"):
        CompositeIK.fit(*random_log(puma, 12, seed=9), ranges=puma.joint_ranges)
    with pytest.raises(ValueError, match=r"needs at least 53 movements .* got 40"):
        CompositeIK.fit(*random_log(puma, 40, seed=9), groups=(3,), ranges=puma.joint_ranges)


def test_frames_no_rigid_chain_produces_are_said_in_the_residual(puma) -> None:
    joints, F = random_log(puma, 60, seed=10)
    moved = F.clone()
    moved[30:, :3, 3] += torch.tensor([0.02, 0.0, 0.0], dtype=F.dtype)  # the base moved 2 cm
    with pytest.raises(ValueError, match=r"frames that no rigid chain of these joints produce"):
        CompositeIK.fit(joints, moved, ranges=puma.joint_ranges)
    with pytest.warns(UserWarning, match=r"frames that no rigid chain .* Kept"):
        model = CompositeIK.fit(joints, moved, ranges=puma.joint_ranges, unexplained="keep")
    report = model.fit_reports[0]
    assert "RMS at its own movements" in report.judgement and report.residual_rms > 1e-3
    assert not model.explained and not bool(model.solve(moved[:5]).converged.any())


def test_any_order_and_repeated_rows_give_the_same_chain(puma, puma_30) -> None:
    joints, F = random_log(puma, 30, seed=0)
    order = torch.randperm(30, generator=torch.Generator().manual_seed(1))
    twice = torch.cat([order, order[:10]])  # shuffled, ten movements measured twice
    model = CompositeIK.fit(joints[twice], F[twice], ranges=puma.joint_ranges)
    check = puma.random_joints(50, torch.Generator().manual_seed(2))
    torch.testing.assert_close(model.forward_frames(check), puma_30.forward_frames(check),
                               rtol=0, atol=1e-12)  # fmt: skip


def test_factors_grouped_by_links_are_exact_for_a_rigid_arm(worn_puma) -> None:
    model = CompositeIK.fit(*random_log(worn_puma, 150, seed=11), groups=(3,),
                            ranges=worn_puma.joint_ranges)  # fmt: skip
    assert model.chain is not None and model.chain.kind == "factors" and model.cuts == (3,)
    assert float(model_error_mm(model, worn_puma).max()) < 1e-8
    _, converged = solved_mm(model, worn_puma, 200)
    assert converged >= 0.999


def test_k_alone_places_the_virtual_robots_and_keeps_the_rigid_chain(puma) -> None:
    # k= (or cuts=) is where the virtual robots are split; the chain's factors are grouped only
    # by groups=: 30 movements, too few for factors grouped at 3 (53 needed), fit it exactly.
    model = CompositeIK.fit(*random_log(puma, 30, seed=0), k=2, ranges=puma.joint_ranges)
    assert model.chain is not None and model.chain.kind == "rigid" and model.cuts == (2,)
    assert model.chain.unknowns == 4 * puma.dof + 6  # a unit axis and a point per joint
    assert float(model_error_mm(model, puma).max()) < 1e-9


def test_virtual_robots_that_miss_the_chain_blame_the_basis_not_swapped_frames() -> None:
    # A virtual robot fitted to a chain's outputs has no F_I that could have been swapped.
    missed = SimpleNamespace(residuals=torch.full((10, 9), 0.1), report=SimpleNamespace(label="x"))
    said = unexplained_part(missed, slice(0, 3), "robot A", 2, "chain")  # type: ignore[arg-type]
    assert "does not hold the chain's outputs" in said and "swapped" not in said
    measured = unexplained_part(missed, slice(0, 3), "robot A", 2, "measured")  # type: ignore[arg-type]
    assert "F and F_I swapped" in measured


def test_a_prismatic_joint_is_a_translation_of_the_chain() -> None:
    arm = robots.load("stanford")
    model = CompositeIK.fit(*random_log(arm, 30, seed=12), ranges=arm.joint_ranges,
                            joint_types=arm.joint_types)  # fmt: skip
    assert model.chain is not None and model.chain.kind == "rigid"
    assert float(model_error_mm(model, arm).max()) < 1e-9


def test_context_inputs_are_factors_inputs() -> None:
    arm = robots.load_flexible("puma560")  # sags 0.27 mm unloaded, up to 1.1 mm under 5 kg
    g = torch.Generator().manual_seed(13)
    joints = arm.random_joints(240, g)
    payload = (torch.arange(240) % 6).double()  # 0 to 5 kg
    F = torch.cat(
        [arm.fk(j[None], payload=float(kg)) for j, kg in zip(joints, payload, strict=True)]
    )
    model = CompositeIK.fit(joints, F, ranges=arm.joint_ranges, context=payload)
    assert model.contexts == 1 and model.chain is not None and model.chain.kind == "factors"
    rigid = CompositeIK.fit(joints, F, ranges=arm.joint_ranges)
    check = arm.random_joints(100, torch.Generator().manual_seed(14))
    for kg in (0.0, 2.5, 5.0):
        truth = arm.fk(check, payload=kg)
        error = frame_errors(model.forward_frames(check, context=kg), truth)[0].mean()
        blind = frame_errors(rigid.forward_frames(check), truth)[0].mean()
        # A factor per joint cannot hold how the sag of one joint depends on the others (the
        # coupling the measured-F_I fit has too): 0.03-0.1 mm, against 0.07-0.18 blind.
        assert float(error) < 0.12 and (kg == 2.5 or float(error) < 0.7 * float(blind))


def test_classic_ik_points_to_the_end_frame_fit_when_the_log_is_too_thin(puma) -> None:
    joints, F = random_log(puma, 200, seed=15)
    with pytest.raises(ValueError, match=r"CompositeIK.fit\(joints, end_poses\)"):
        ClassicIK.fit(joints, F)


def test_an_update_follows_an_arm_that_drifted_all_or_nothing(puma, puma_30) -> None:
    worn = puma.perturbed(seed=2)
    joints, F = random_log(worn, 40, seed=16)
    followed = copy.deepcopy(puma_30).update(joints, F, forget=0.0)
    assert float(model_error_mm(followed, worn).max()) < 1e-9
    report = followed.fit_reports[0]
    assert report.movements == 40 and report.converged and report.updates == 1
    # Fewer movements than the chain's unknowns with nothing of the old kept: refused, unchanged.
    model = copy.deepcopy(puma_30)
    chain = model.chain
    state = [chain.links, chain.information]
    before = [t.clone() for t in [p.weights for p in model.psoms] + state]
    with pytest.raises(ValueError, match="do not determine the chain"):
        model.update(joints[:3], F[:3], forget=0.0)
    after = [p.weights for p in model.psoms] + [chain.links, chain.information]
    assert all(torch.equal(a, b) for a, b in zip(before, after, strict=True))
    assert model.fit_reports[0].movements == 30
    # forget=1: the old movements weigh as the new ones; the arm is neither one nor the other:
    # refused, naming forget, and nothing changed.
    with pytest.raises(ValueError, match=r"forget=1 the old movements weigh .* Refused"):
        model.update(joints, F, forget=1.0)
    assert all(torch.equal(a, b) for a, b in zip(before, after, strict=True))


def test_saved_validated_and_compiled_like_any_model(
    puma, puma_30, tmp_path: Path, graphs: list, step_graphs: list
) -> None:
    _, targets = draw_targets(puma, 30)
    loaded = CompositeIK.load(puma_30.save(tmp_path / "arm.pt"))
    assert loaded.chain is not None and torch.equal(loaded.chain.links, puma_30.chain.links)
    a, b = puma_30.solve(targets), loaded.solve(targets)
    assert torch.equal(a.joints, b.joints) and torch.equal(a.converged, b.converged)
    loaded.update(*random_log(puma, 20, seed=17))  # the chain came back: updates work
    state = copy.deepcopy(puma_30)
    state.load_state_dict(puma_30.state_dict())
    assert torch.equal(state.solve(targets).joints, a.joints)
    joints, F = random_log(puma, 50, seed=18)
    check = puma_30.validate(joints, F)
    assert float(check.position_mm.max()) < 1e-9 and check.parts == []
    with pytest.raises(ValueError, match="mid_poses: this model learned its cut frames"):
        puma_30.validate(joints, F, F)
    compiled = copy.deepcopy(puma_30).compile_solver(keep_slower=True)
    warm = compiled.solve(targets[0], initial=draw_targets(puma, 30)[0][0])
    assert len(graphs) == 1 and len(step_graphs) == 2 and bool(warm.converged)


@pytest.mark.parametrize(
    ("options", "tolerance_mm"),
    [({"degree": 2}, 1e-8), ({"basis": "lagrange", "nodes": 7}, 0.05), ({"ridge": 1e-12}, 1e-6)],
    ids=["degree 2", "lagrange", "ridge"],
)
def test_basis_options_are_the_factors(puma, options: dict, tolerance_mm: float) -> None:
    """Another basis or a ridge keeps the factors as fitted (not the rigid chain): degree 2
    holds a rigid arm exactly, 7 Lagrange nodes per joint approximate its sines."""
    model = CompositeIK.fit(*random_log(puma, 120, seed=19), ranges=puma.joint_ranges, **options)
    assert model.chain is not None and model.chain.kind == "factors"
    assert float(model_error_mm(model, puma).mean()) < tolerance_mm


def test_warm_starts_and_postures_solve_such_a_model(puma, puma_30) -> None:
    joints, targets = draw_targets(puma, 20)
    warm = puma_30.solve(targets, initial=joints + 0.01)
    assert bool(warm.converged.all()) and float((warm.joints - joints).abs().max()) < 1e-6
    home = puma.joint_ranges.mean(-1)
    leaning = puma_30.solve(targets, posture=home)
    assert float(leaning.converged.double().mean()) >= 0.95
    reached = frame_errors(puma.fk(leaning.joints[leaning.converged]), targets[leaning.converged])
    assert float(reached[0].max()) < 1e-6


def test_the_basis_options_are_resolved_once_for_the_chain(puma) -> None:
    """Before, nodes=7 alone took the rigid path on Lagrange factors, and degree=[1] * 6 gave
    factors where degree=1 gave a rigid chain."""
    joints, F = random_log(puma, 120, seed=19)
    ranges = puma.joint_ranges
    per_joint = CompositeIK.fit(joints, F, ranges=ranges, degree=[1] * 6)
    assert per_joint.chain is not None and per_joint.chain.kind == "rigid"
    lagrange = CompositeIK.fit(joints, F, ranges=ranges, nodes=7)
    assert isinstance(lagrange.chain, FactorChain) and lagrange.chain.psoms[0].is_lagrange
