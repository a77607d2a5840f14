"""ClassicIK and CompositeIK: fitting from raw measurements, solving, accuracy, logging."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from torch_psom import ClassicIK, CompositeIK, frame_to_vector, plan
from torch_psom.experiments import draw_targets, evaluate, learn
from torch_psom.virtual import VirtualSplit


def composite_data(robot, q: int, k: int = 3):
    joints = plan.paired_grid(robot.joint_ranges, q, k)
    end, mid = VirtualSplit(robot, k).measure(joints)
    return joints, end, mid


@pytest.fixture(scope="module")
def puma_512(puma) -> CompositeIK:
    return learn("composite", puma, 8)


def test_composite_recovers_its_training_movements(puma) -> None:
    joints, end, mid = composite_data(puma, q=5)
    result = CompositeIK.fit(joints, end, mid, k=3).solve(end)
    assert bool(result.converged.all())
    assert (result.joints - joints).abs().max() <= 1e-9
    assert result.residual.max() <= 1e-9


def test_classic_recovers_its_training_movements(puma) -> None:
    joints = plan.full_grid(puma.joint_ranges, 3)
    end = puma.fk(joints)
    result = ClassicIK.fit(joints, end).solve(end)
    assert bool(result.converged.all())
    assert (result.joints - joints).abs().max() <= 1e-9


def test_composite_at_125_movements_is_accurate(puma) -> None:
    evaluation = evaluate(learn("composite", puma, 5), puma, draw_targets(puma, 200, seed=1))
    assert evaluation.position.mean < 0.5
    assert evaluation.orientation.mean < 0.07
    assert evaluation.converged == 1.0


def test_composite_at_512_movements_reaches_micrometres(puma, puma_512) -> None:
    evaluation = evaluate(puma_512, puma, draw_targets(puma, 300, seed=2))
    assert evaluation.position.mean <= 1e-3 and evaluation.position.max <= 5e-3
    assert evaluation.orientation.mean <= 1e-4
    assert evaluation.converged == 1.0
    _joints, _frames = draw_targets(puma, 300, seed=2)
    lower, upper = puma_512.joint_ranges.unbind(-1)
    assert bool(((evaluation.result.joints >= lower) & (evaluation.result.joints <= upper)).all())


def test_composite_is_ten_times_more_accurate_than_classic_at_64_movements(puma) -> None:
    targets = draw_targets(puma, 200, seed=3)
    composite = evaluate(learn("composite", puma, 4), puma, targets)
    classic = evaluate(learn("classic", puma, 2), puma, targets)
    assert composite.position.mean * 10 <= classic.position.mean
    assert composite.orientation.mean * 10 <= classic.orientation.mean


def test_a_deformed_arm_is_learned_as_well_as_the_nominal_one(puma) -> None:
    deformed = puma.perturbed(seed=7)
    evaluation = evaluate(learn("composite", deformed, 8), deformed, draw_targets(deformed, 200))
    assert evaluation.position.max <= 5e-3 and evaluation.converged == 1.0


def test_the_paper_setting_lpsom_with_one_start(puma) -> None:
    model = learn("composite", puma, 8, local=4, starts=1, position_weight=1.0)
    evaluation = evaluate(model, puma, draw_targets(puma, 300, seed=4))
    # The paper: 0.9 mm, 0.11 deg mean at 512 movements; a few targets stay in false minima.
    assert evaluation.position.median < 0.5 and evaluation.orientation.median < 0.05
    assert 0.95 <= evaluation.converged < 1.0
    bad = ~evaluation.result.converged
    assert bool((evaluation.position_mm[bad] > evaluation.position.median).all())


def test_restarts_remove_the_false_minima_of_one_start(puma) -> None:
    targets = draw_targets(puma, 300, seed=4)
    one = evaluate(learn("composite", puma, 8, starts=1), puma, targets)
    many = evaluate(learn("composite", puma, 8), puma, targets)
    assert one.converged < 1.0 and one.position.max > 1.0  # false minima, mm off
    assert many.converged == 1.0 and many.position.max < 5e-3


def test_unreachable_target_returns_the_closest_solution_unconverged(puma, puma_512) -> None:
    _, frames = draw_targets(puma, 3, seed=5)
    far = frames.clone()
    far[:, :3, 3] += torch.tensor([1.0, 0.0, 0.0], dtype=far.dtype)  # 1 m outside
    result = puma_512.solve(torch.cat([frames, far]))
    assert result.converged.tolist() == [True] * 3 + [False] * 3
    assert bool((result.residual[3:] > 0.1).all()) and bool(result.residual[:3].max() < 1e-6)
    lower, upper = puma_512.joint_ranges.unbind(-1)
    assert bool(((result.joints >= lower) & (result.joints <= upper)).all())


def test_shuffled_rows_give_the_same_model(puma) -> None:
    joints, end, mid = composite_data(puma, q=4)
    rows = torch.randperm(joints.shape[0], generator=torch.Generator().manual_seed(0))
    a = CompositeIK.fit(joints, end, mid, k=3)
    b = CompositeIK.fit(joints[rows], end[rows], mid[rows], k=3)
    assert torch.equal(a.psom_a.weights, b.psom_a.weights)
    assert torch.equal(a.psom_b.weights, b.psom_b.weights)


def test_repeated_nodes_are_averaged(puma) -> None:
    joints, end, mid = composite_data(puma, q=3, k=2)  # 27 movements, A's 9 nodes thrice each
    model = CompositeIK.fit(joints, end, mid, k=2)
    assert model.psom_a.grid_shape == (3, 3) and model.psom_b.grid_shape == (3, 3, 3, 3)[:4]
    expected = frame_to_vector(mid[:9])
    torch.testing.assert_close(model.psom_a.weights[..., :9].reshape(9, 9), expected)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda j: j[1:], r"robot A's grid of 4x4x4 nodes lacks 1 node"),
        (
            lambda j: torch.cat([j, j[:1] + torch.tensor([0, 0, 0.01, 0, 0, 0])]),
            r"joints\[:, 2\] \(joint 3\): stray samples",
        ),
        (
            lambda j: j + 1e-3 * torch.randn(j.shape, generator=torch.Generator().manual_seed(0)),
            r"joint 1\).*stray samples|lacks",
        ),
    ],
    ids=["missing", "stray", "not-a-grid"],
)
def test_fit_refuses_what_is_not_a_grid(puma, edit, match: str) -> None:
    joints, _, _ = composite_data(puma, q=4)
    joints = edit(joints.clone()).double()
    end, mid = VirtualSplit(puma, 3).measure(joints)
    with pytest.raises(ValueError, match=match):
        CompositeIK.fit(joints, end, mid, k=3)


def test_fit_checks_its_arguments(puma) -> None:
    joints, end, mid = composite_data(puma, q=3)
    with pytest.raises(ValueError, match=r"k: expected 1 <= k <= 5"):
        CompositeIK.fit(joints, end, mid, k=6)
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


def test_state_dict_round_trip_gives_identical_solutions(puma) -> None:
    _, frames = draw_targets(puma, 100, seed=6)
    source = learn("composite", puma, 5, local=4, starts=4)
    target = learn("composite", puma.perturbed(seed=3), 5)  # same shapes, other weights
    target.load_state_dict(source.state_dict())
    assert target.psom_a.local == 4 and target.starts == 4
    a, b = source.solve(frames), target.solve(frames)
    assert torch.equal(a.joints, b.joints) and torch.equal(a.residual, b.residual)


def test_composite_jacobian_matches_autograd(puma) -> None:
    model = learn("composite", puma, 4)
    _, frames = draw_targets(puma, 5, seed=8)
    problem = model._problem(frames)
    lower, upper = model._bounds()
    x = lower + (upper - lower) * torch.rand(
        5, 6, generator=torch.Generator().manual_seed(1), dtype=torch.float64
    )
    rows = torch.arange(5)
    _r, J = problem.residual(x, rows)
    for i in range(5):
        auto = torch.autograd.functional.jacobian(
            lambda xi, i=i: problem.residual(xi[None], rows[i : i + 1])[0][0], x[i]
        )
        torch.testing.assert_close(J[i], auto, rtol=1e-9, atol=1e-10)


def test_float32_models_solve_too(puma) -> None:
    joints, end, mid = composite_data(puma, q=6)
    model = CompositeIK.fit(joints.float(), end.float(), mid.float(), k=3)
    _, frames = draw_targets(puma, 200, seed=9)
    result = model.solve(frames.float())
    error = (puma.fk(result.joints.double())[:, :3, 3] - frames[:, :3, 3]).norm(dim=-1)
    assert result.joints.dtype == torch.float32 and result.converged.float().mean() >= 0.99
    assert error.mean() < 1e-4  # 0.1 mm: the model's 0.04 mm plus float32 rounding


class RecordingWriter:
    def __init__(self) -> None:
        self.scalars: dict[str, list[tuple[int, float]]] = {}
        self.histograms: dict[str, torch.Tensor] = {}

    def add_scalar(self, tag: str, value: float, step: int = 0) -> None:
        self.scalars.setdefault(tag, []).append((step, value))

    def add_histogram(self, tag: str, values: torch.Tensor, step: int = 0) -> None:
        self.histograms[tag] = values


def test_solve_logs_its_iterations(puma, puma_512) -> None:
    _, frames = draw_targets(puma, 200, seed=10)
    writer = RecordingWriter()
    result = puma_512.solve(frames, writer, fk=puma.fk, tag="ik")
    mean = [v for _, v in writer.scalars["ik/residual/mean"]]
    median = [v for _, v in writer.scalars["ik/residual/median"]]
    worst = [v for _, v in writer.scalars["ik/residual/max"]]
    fraction = [v for _, v in writer.scalars["ik/converged_fraction"]]
    steps = [s for s, _ in writer.scalars["ik/residual/mean"]]
    assert steps == list(range(len(steps))) and len(steps) >= 3
    assert all(m <= w for m, w in zip(median, worst, strict=True))
    # The series follow every target's first start; restarts then fix its few false minima.
    assert median[-1] < median[0] * 1e-3 and mean[-1] < mean[0]
    assert fraction[0] < fraction[-1] and fraction[-1] >= 0.95
    assert writer.scalars["ik/final/converged_fraction"] == [(0, 1.0)]
    assert writer.histograms["ik/final/position_error_mm"].shape == (200,)
    assert float(writer.histograms["ik/final/position_error_mm"].max()) < 5e-3
    assert writer.histograms["ik/final/residual_log10"].shape == result.residual.shape


def test_solve_writes_tensorboard_event_files(puma, puma_512, tmp_path: Path) -> None:
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from torch.utils.tensorboard import SummaryWriter

    _, frames = draw_targets(puma, 50, seed=11)
    with SummaryWriter(tmp_path) as writer:
        puma_512.solve(frames, writer, fk=puma.fk)
    events = EventAccumulator(str(tmp_path))
    events.Reload()
    assert "solve/residual/median" in events.Tags()["scalars"]
    assert "solve/final/orientation_error_deg" in events.Tags()["histograms"]


def test_cuda_solutions_match_the_cpu(puma, puma_512, device: torch.device) -> None:
    _, frames = draw_targets(puma, 100, seed=12)
    cpu = puma_512.solve(frames)
    moved = learn("composite", puma, 8).to(device)
    result = moved.solve(frames.to(device))
    assert result.joints.device.type == device.type
    torch.testing.assert_close(result.joints.cpu(), cpu.joints, rtol=0, atol=1e-9)
    assert torch.equal(result.converged.cpu(), cpu.converged)
    with pytest.raises(ValueError, match=r"targets: expected dtype torch.float64 on"):
        moved.solve(frames.float().to(device))
    if device.type == "cuda":  # mixed devices: CPU targets for a CUDA model
        with pytest.raises(ValueError, match=r"targets: expected .* on cuda.*got .* on cpu"):
            moved.solve(frames)
