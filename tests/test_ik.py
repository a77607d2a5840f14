"""ClassicIK and CompositeIK: fitting from raw measurements, solving, accuracy, statuses,
validation, logging."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from torch_psom import ClassicIK, CompositeIK, frame_to_vector, plan
from torch_psom.experiments import draw_targets, evaluate, learn
from torch_psom.ik import IKStatus
from torch_psom.virtual import VirtualSplit


def composite_data(robot, q: int, k: int = 3, layout: str = "chebyshev"):
    joints = plan.paired_grid(robot.joint_ranges, q, k, layout)
    end, mid = VirtualSplit(robot, k).measure(joints)
    return joints, end, mid


@pytest.fixture(scope="module")
def puma_512(puma) -> CompositeIK:
    return learn("composite", puma, 8, basis="lagrange")  # the paper's PSOM, whole grid


@pytest.fixture(scope="module")
def puma_27(puma) -> CompositeIK:
    return learn("composite", puma, 3)  # the default fit: degree-1 trigonometric, exact


# ---------------------------------------------------------------------------- the paper's PSOM


@pytest.mark.parametrize("basis", [None, "lagrange"])
def test_composite_recovers_its_training_movements(puma, basis) -> None:
    joints, end, mid = composite_data(puma, q=5)
    result = CompositeIK.fit(joints, end, mid, k=3, basis=basis).solve(end)
    assert bool(result.converged.all()) and bool((result.status == IKStatus.CONVERGED).all())
    assert (result.joints - joints).abs().max() <= 1e-9
    assert result.residual.max() <= 1e-9 and result.position_mm.max() <= 1e-9


def test_classic_recovers_its_training_movements(puma) -> None:
    joints = plan.full_grid(puma.joint_ranges, 3)
    model = ClassicIK.fit(joints, puma.fk(joints))
    assert model.fit_report is not None and model.fit_report.label == "fourier degree 1"
    frames = puma.fk(joints)
    result = model.solve(frames)
    # The stored poses lie off the joint limits (mid-cell): of the movements with three joints
    # at their limits, a corner of the box, one ends on a face of the box 4.7 mm away, flagged.
    ok = result.converged
    assert int((~ok).sum()) <= 1
    # The exact model may find another of the arm's solutions for a pose: judge the pose.
    reached = puma.fk(result.joints)
    error = (reached[:, :3, 3] - frames[:, :3, 3]).norm(dim=-1)
    assert error[ok].max() <= 1e-9 and bool((error[~ok] > 1e-3).all())
    assert (reached[ok, :3, :3] - frames[ok, :3, :3]).abs().max() <= 1e-9
    assert (result.joints - joints).abs().amax(-1).le(1e-9).double().mean() >= 0.95


def test_composite_at_125_movements_is_accurate(puma) -> None:
    model = learn("composite", puma, 5, basis="lagrange")
    evaluation = evaluate(model, puma, draw_targets(puma, 200, seed=1))
    assert evaluation.position.mean < 0.5
    assert evaluation.orientation.mean < 0.07
    assert evaluation.converged == 1.0


def test_composite_at_512_movements_reaches_micrometres(puma, puma_512) -> None:
    evaluation = evaluate(puma_512, puma, draw_targets(puma, 300, seed=2))
    assert evaluation.position.mean <= 1e-3 and evaluation.position.max <= 5e-3
    assert evaluation.orientation.mean <= 1e-4
    assert evaluation.converged == 1.0
    lower, upper = puma_512.joint_ranges.unbind(-1)
    assert bool(((evaluation.result.joints >= lower) & (evaluation.result.joints <= upper)).all())


def test_composite_is_ten_times_more_accurate_than_classic_at_64_movements(puma) -> None:
    targets = draw_targets(puma, 200, seed=3)
    composite = evaluate(learn("composite", puma, 4, basis="lagrange"), puma, targets)
    classic = evaluate(learn("classic", puma, 2, basis="lagrange"), puma, targets)
    assert composite.position.mean * 10 <= classic.position.mean
    assert composite.orientation.mean * 10 <= classic.orientation.mean


def test_a_deformed_arm_is_learned_as_well_as_the_nominal_one(puma) -> None:
    deformed = puma.perturbed(seed=7)
    for options in ({"basis": "lagrange"}, {}):
        model = learn("composite", deformed, 8, **options)
        evaluation = evaluate(model, deformed, draw_targets(deformed, 200))
        assert evaluation.position.max <= 5e-3 and evaluation.converged == 1.0


def test_the_paper_setting_lpsom_with_one_start(puma) -> None:
    model = learn("composite", puma, 8, local=4, starts=1, position_weight=1.0)
    evaluation = evaluate(model, puma, draw_targets(puma, 300, seed=4))
    # The paper: 0.9 mm, 0.11 deg mean at 512 movements; a few targets stay in false minima.
    assert evaluation.position.median < 0.5 and evaluation.orientation.median < 0.05
    assert 0.95 <= evaluation.converged < 1.0
    bad = ~evaluation.result.converged
    assert bool((evaluation.position_mm[bad] > evaluation.position.median).all())
    assert bool((evaluation.result.status[bad] != IKStatus.CONVERGED).all())


def test_restarts_cut_the_largest_error_of_one_start_a_hundredfold(puma) -> None:
    targets = draw_targets(puma, 300, seed=4)
    one = evaluate(learn("composite", puma, 8, basis="lagrange", starts=1), puma, targets)
    many = evaluate(learn("composite", puma, 8, basis="lagrange"), puma, targets)
    assert many.position.max * 100 <= one.position.max
    assert many.converged > one.converged and many.converged == 1.0
    assert bool(many.result.restarted.any()) and not bool(one.result.restarted.any())


# ---------------------------------------------------------------------------- beyond the paper


def test_27_movements_learn_the_puma_exactly_with_the_default_fit(puma, puma_27) -> None:
    assert [r.label for r in puma_27.fit_reports] == ["fourier degree 1"] * 2
    evaluation = evaluate(puma_27, puma, draw_targets(puma, 300, seed=2))
    assert evaluation.position.max <= 1e-6 and evaluation.orientation.max <= 1e-7
    assert evaluation.converged == 1.0


def test_an_exact_model_solves_every_target_to_rounding(puma) -> None:
    """Every start gives up on slow progress, but not within what counts as reached: there a
    target near a singularity is approached slowly, and one stopped there is reached but
    micrometres off (5e-4 mm, 1 of 10^4 here, when the patience ran down to the rounding)."""
    model = learn("composite", puma, 8)  # the default fit, exact
    _, targets = draw_targets(puma, 10_000, seed=1)
    result = model.solve(targets)
    assert bool(result.converged.all())
    reached = puma.fk(result.joints)
    assert float((reached[:, :3, 3] - targets[:, :3, 3]).norm(dim=-1).max()) <= 1e-11


def test_unreachable_targets_are_flagged_cheaply_with_their_closest_solution(puma, puma_27) -> None:
    _, frames = draw_targets(puma, 3, seed=5)
    far = frames.clone()
    far[:, :3, 3] += torch.tensor([2.0, 0.0, 0.0], dtype=far.dtype)  # 2 m outside
    result = puma_27.solve(torch.cat([frames, far]))
    assert result.converged.tolist() == [True] * 3 + [False] * 3
    assert result.status.tolist() == [IKStatus.CONVERGED] * 3 + [IKStatus.BEYOND_COVER] * 3
    assert bool((result.iterations[3:] <= 10).all()) and not bool(result.restarted.any())
    assert bool((result.residual[3:] > 1.0).all()) and bool(result.residual[:3].max() < 1e-9)
    # The model's end frame at the closest solution is still metres from the target.
    assert bool(((result.position_mm[3:] > 1000) & (result.position_mm[3:] < 2000)).all())
    lower, upper = puma_27.joint_ranges.unbind(-1)
    assert bool(((result.joints >= lower) & (result.joints <= upper)).all())


def test_a_target_that_needs_joints_outside_the_ranges_is_out_of_range(puma, puma_27) -> None:
    joints = puma.joint_ranges[:, 1].clone()
    joints[1] += 0.3  # joint 2 past its upper limit by 17 degrees
    result = puma_27.solve(puma.fk(joints))
    assert not bool(result.converged) and result.status == IKStatus.OUT_OF_RANGE
    assert result.position_mm > 1.0


def test_a_single_frame_and_any_leading_batch_shape(puma, puma_27) -> None:
    _, frames = draw_targets(puma, 6, seed=6)
    whole = puma_27.solve(frames)
    one = puma_27.solve(frames[2])
    assert one.joints.shape == (6,) and one.converged.shape == ()
    torch.testing.assert_close(one.joints, whole.joints[2], rtol=0, atol=1e-12)
    grid = puma_27.solve(frames.reshape(2, 3, 4, 4))
    assert grid.joints.shape == (2, 3, 6) and grid.status.shape == (2, 3)
    torch.testing.assert_close(grid.joints.reshape(6, 6), whole.joints, rtol=0, atol=0)


def test_residuals_against_the_model_are_in_millimetres_and_degrees(puma, puma_512) -> None:
    _, frames = draw_targets(puma, 100, seed=7)
    result = puma_512.solve(frames)
    model = puma_512.forward_frames(result.joints)
    from torch_psom.pose import frame_errors

    position, orientation = frame_errors(model, frames)
    torch.testing.assert_close(result.position_mm, position)
    torch.testing.assert_close(result.orientation_deg, orientation)
    assert result.position_mm.max() < 1e-3 and bool((result.tolerance > 0).all())
    assert bool((result.residual <= result.tolerance).all())


def test_shuffled_rows_give_the_same_model(puma) -> None:
    joints, end, mid = composite_data(puma, q=4)
    rows = torch.randperm(joints.shape[0], generator=torch.Generator().manual_seed(0))
    for basis in ("lagrange", "fourier"):
        a = CompositeIK.fit(joints, end, mid, k=3, basis=basis)
        b = CompositeIK.fit(joints[rows], end[rows], mid[rows], k=3, basis=basis)
        for p, q in zip(a.psoms, b.psoms, strict=True):
            if basis == "lagrange":  # the grid's nodes hold one movement each: the same values
                assert torch.equal(p.weights, q.weights)
            else:  # least squares in another order: the same to rounding
                torch.testing.assert_close(p.weights, q.weights, rtol=0, atol=1e-12)


def test_noisy_repeats_are_averaged(puma) -> None:
    joints, end, mid = composite_data(puma, q=3, k=2)  # 81 movements: A's 9 nodes 9 times each
    g = torch.Generator().manual_seed(3)
    end, mid = VirtualSplit(puma, 2).measure(
        joints, position_sigma_mm=0.5, rotation_sigma_deg=0.1, generator=g
    )
    model = CompositeIK.fit(joints, end, mid, k=2, basis="lagrange")
    assert model.psom_a.grid_shape == (3, 3) and model.psom_b.grid_shape == (3, 3, 3, 3)
    node = torch.arange(81) % 9  # the paired plan visits A's node i at rows i, i + 9, ...
    expected = torch.stack([frame_to_vector(mid[node == i]).mean(0) for i in range(9)])
    torch.testing.assert_close(model.psom_a.weights.reshape(9, 9), expected, rtol=0, atol=1e-15)
    assert not torch.allclose(expected, frame_to_vector(mid[:9]), atol=1e-5)  # not the first


def test_a_log_that_is_not_a_grid_is_fitted_by_default_and_named_for_lagrange(puma) -> None:
    joints, _, _ = composite_data(puma, q=4)
    stray = torch.cat([joints, joints[:1] + torch.tensor([0, 0, 0.01, 0, 0, 0])]).double()
    end, mid = VirtualSplit(puma, 3).measure(stray)
    with pytest.raises(ValueError, match=r"robot A's movements do not form a grid \(joint 3: "
                       r"stray samples: value\(s\) .* in 1 row\(s\) \[64\]"):  # fmt: skip
        CompositeIK.fit(stray, end, mid, k=3, basis="lagrange")
    model = CompositeIK.fit(stray, end, mid, k=3)
    evaluation = evaluate(model, puma, draw_targets(puma, 100, seed=8))
    assert evaluation.position.max < 1e-6 and evaluation.converged == 1.0


def test_fit_checks_its_arguments(puma) -> None:
    joints, end, mid = composite_data(puma, q=3)
    with pytest.raises(ValueError, match=r"k: expected 1 <= k <= 5"):
        CompositeIK.fit(joints, end, mid, k=6)
    with pytest.raises(ValueError, match=r"k, cuts: expected one of them"):
        CompositeIK.fit(joints, end, mid)
    with pytest.raises(ValueError, match=r"mid_poses: expected one frame per row of joints"):
        CompositeIK.fit(joints, end, mid[1:], k=3)
    with pytest.raises(ValueError, match=r"end_poses: expected dtype torch.float64"):
        CompositeIK.fit(joints, end.float(), mid, k=3)
    bad = end.clone()
    bad[0, :3, :3] *= 1.1
    with pytest.raises(ValueError, match=r"end_poses: expected rotations.*frame 0"):
        CompositeIK.fit(joints, bad, mid, k=3)
    with pytest.raises(ValueError, match=r"starts: expected an int >= 1"):
        CompositeIK.fit(joints, end, mid, k=3, starts=0)
    with pytest.raises(ValueError, match=r"basis: expected 'fourier', 'lagrange' or None"):
        CompositeIK.fit(joints, end, mid, k=3, basis="spline")
    with pytest.raises(ValueError, match=r"joints: row 0 has joint 1 = .* outside the given range"):
        CompositeIK.fit(joints, end, mid, k=3, ranges=puma.joint_ranges * 0.5)


def test_state_dict_round_trip_gives_identical_solutions(puma) -> None:
    _, frames = draw_targets(puma, 100, seed=6)
    for options in ({"local": 4, "starts": 4}, {"starts": 4}):
        source = learn("composite", puma, 5, **options)
        target = learn("composite", puma.perturbed(seed=3), 5, **options)  # same shapes
        target.load_state_dict(source.state_dict())
        assert target.starts == 4 and target.psom_a.local == options.get("local")
        assert [r.label for r in target.reports] == [r.label for r in source.reports]
        a, b = source.solve(frames), target.solve(frames)
        assert torch.equal(a.joints, b.joints) and torch.equal(a.residual, b.residual)


def test_composite_jacobian_matches_autograd(puma) -> None:
    for options in ({"basis": "lagrange"}, {}):
        model = learn("composite", puma, 4, **options)
        _, frames = draw_targets(puma, 5, seed=8)
        relation = model.relation
        lower, upper = relation.lower, relation.upper
        g = torch.Generator().manual_seed(1)
        x = lower + (upper - lower) * torch.rand(5, 6, generator=g, dtype=torch.float64)

        def residual(xi: torch.Tensor, i: int, frames=frames, relation=relation) -> torch.Tensor:
            left, right, _, _ = relation.poses(xi[None], frames[i : i + 1], False)
            return (relation.root_p * (left - right))[0]

        J = relation.residual(x, frames)[1]
        for i in range(5):
            auto = torch.autograd.functional.jacobian(lambda xi, i=i: residual(xi, i), x[i])
            torch.testing.assert_close(J[i], auto, rtol=1e-9, atol=1e-10)


def test_float32_models_solve_too(puma) -> None:
    joints, end, mid = composite_data(puma, q=6)
    model = CompositeIK.fit(joints.float(), end.float(), mid.float(), k=3, basis="lagrange")
    _, frames = draw_targets(puma, 200, seed=9)
    result = model.solve(frames.float())
    error = (puma.fk(result.joints.double())[:, :3, 3] - frames[:, :3, 3]).norm(dim=-1)
    assert result.joints.dtype == torch.float32 and result.converged.float().mean() >= 0.99
    assert error.mean() < 1e-4  # 0.1 mm: the model's 0.04 mm plus float32 rounding


# ---------------------------------------------------------------------------- validation


def test_validate_predicts_the_true_ik_error_of_a_coarse_model(puma) -> None:
    from torch_psom import robots

    enlarged = robots.load("puma560", "enlarged")
    model = learn("composite", enlarged, 4, basis="lagrange")  # 64 movements: coarse
    truth = evaluate(model, enlarged, draw_targets(enlarged, 1000, seed=11))
    held_out = enlarged.random_joints(300, torch.Generator().manual_seed(12))
    F, F_I = VirtualSplit(enlarged, 3).measure(held_out)
    report = model.validate(held_out, F, F_I)
    assert report.position_mm.shape == (300,) and len(report.parts) == 2
    ratio = report.position.mean / truth.position.mean
    assert 1 / 1.5 <= ratio <= 1.5, (report.position.mean, truth.position.mean)
    assert truth.converged > 0.95 and truth.position.mean > 1.0  # converged, yet millimetres off
    assert "300 movements, end frame: position (mm) mean" in report.summary()


def test_validate_judges_the_rows_inside_the_learned_ranges_and_names_the_others(
    puma, puma_27
) -> None:
    """Before, 2 of 48 held-out rows 0.0014 rad outside the ranges refused the whole batch."""
    joints = puma.random_joints(48, torch.Generator().manual_seed(6))
    joints[[3, 17], 4] = puma_27.joint_ranges[4, 1] + 0.0014
    F, F_I = VirtualSplit(puma, 3).measure(joints)
    with pytest.warns(UserWarning, match=r"2 of the 48 movements lie outside .*\(rows 3, 17\)"):
        check = puma_27.validate(joints, F, F_I)
    assert check.outside.tolist() == [3, 17]
    assert bool(check.position_mm[[3, 17]].isnan().all())
    inside = torch.ones(48, dtype=torch.bool)
    inside[[3, 17]] = False
    assert bool(check.position_mm[inside].isfinite().all()) and check.position.max < 1e-9
    summary = check.summary()
    assert "46 movements, end frame" in summary and "2 movement(s) outside" in summary
    far = puma.joint_ranges.mean(-1)[None].repeat(3, 1)
    far[:, 4] = puma.joint_ranges[4, 1] + 0.1
    with pytest.raises(ValueError, match=r"joints: row 0 has joint 5 = .* outside the learned"):
        puma_27.validate(far, *VirtualSplit(puma, 3).measure(far))  # nothing to judge


# ---------------------------------------------------------------------------- logging


class RecordingWriter:
    def __init__(self) -> None:
        self.scalars: dict[str, list[tuple[int, float]]] = {}
        self.histograms: dict[str, list[tuple[int, torch.Tensor]]] = {}

    def add_scalar(self, tag: str, value: float, step: int = 0) -> None:
        self.scalars.setdefault(tag, []).append((step, value))

    def add_histogram(self, tag: str, values: torch.Tensor, step: int = 0) -> None:
        self.histograms.setdefault(tag, []).append((step, values))


def test_solve_logs_per_solve_series_at_its_global_step(puma, puma_512) -> None:
    _, frames = draw_targets(puma, 200, seed=10)
    writer = RecordingWriter()
    puma_512.solve(frames, writer, fk=puma.fk, tag="ik", global_step=3)
    puma_512.solve(frames[:50], writer, fk=puma.fk, tag="ik", global_step=4)
    assert writer.scalars["ik/converged_fraction"] == [(3, 1.0), (4, 1.0)]
    assert [s for s, _ in writer.scalars["ik/status/beyond_cover_fraction"]] == [3, 4]
    steps = {s for series in writer.scalars.values() for s, _ in series}
    assert steps == {3, 4}  # two solves, two steps, nothing overlapping
    (step, errors), _ = writer.histograms["ik/position_error_mm"]
    assert step == 3 and errors.shape == (200,) and float(errors.max()) < 5e-3
    assert writer.histograms["ik/residual_log10"][0][1].shape == (200,)


def test_solve_traces_its_iterations_when_asked(puma, puma_512) -> None:
    _, frames = draw_targets(puma, 200, seed=10)
    writer = RecordingWriter()
    puma_512.solve(frames, writer, tag="ik", trace=True)
    mean = [v for _, v in writer.scalars["ik/trace/residual/mean"]]
    median = [v for _, v in writer.scalars["ik/trace/residual/median"]]
    worst = [v for _, v in writer.scalars["ik/trace/residual/max"]]
    fraction = [v for _, v in writer.scalars["ik/trace/converged_fraction"]]
    steps = [s for s, _ in writer.scalars["ik/trace/residual/mean"]]
    assert steps == list(range(len(steps))) and len(steps) >= 3
    assert all(m <= w for m, w in zip(median, worst, strict=True))
    # The series follow every target's first start; restarts then fix its few false minima.
    assert median[-1] < median[0] * 1e-3 and mean[-1] < mean[0]
    assert fraction[0] < fraction[-1] and fraction[-1] >= 0.95


def test_solve_writes_tensorboard_event_files(puma, puma_512, tmp_path: Path) -> None:
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from torch.utils.tensorboard import SummaryWriter

    _, frames = draw_targets(puma, 50, seed=11)
    with SummaryWriter(tmp_path) as writer:
        puma_512.solve(frames, writer, fk=puma.fk, trace=True)
    events = EventAccumulator(str(tmp_path))
    events.Reload()
    assert "solve/trace/residual/median" in events.Tags()["scalars"]
    assert "solve/converged_fraction" in events.Tags()["scalars"]
    assert "solve/orientation_error_deg" in events.Tags()["histograms"]


def test_cuda_solutions_match_the_cpu(puma, puma_512, cuda: torch.device) -> None:
    _, frames = draw_targets(puma, 100, seed=12)
    cpu = puma_512.solve(frames)
    moved = learn("composite", puma, 8, basis="lagrange").to(cuda)
    result = moved.solve(frames.to(cuda))
    assert result.joints.device.type == cuda.type
    torch.testing.assert_close(result.joints.cpu(), cpu.joints, rtol=0, atol=1e-9)
    assert torch.equal(result.converged.cpu(), cpu.converged)
    with pytest.raises(ValueError, match=r"targets: expected dtype torch.float64 on"):
        moved.solve(frames.float().to(cuda))
    with pytest.raises(ValueError, match=r"targets: expected .* on cuda.*got .* on cpu"):
        moved.solve(frames)  # mixed devices: CPU targets for a CUDA model
