"""Learning from the logs a real arm gives (a task or two, sensors' noise, the arm's own
ranges), as a new user meets them: the chain a task log determines is a rigid chain of unit
joint axes, and the model holds it exactly."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from torch_psom import CompositeIK, IKStatus, robots
from torch_psom.experiments import surface_task
from torch_psom.pose import frame_errors, invert_frames
from torch_psom.virtual import add_sensor_noise


@pytest.fixture(scope="module")
def wide_arm():  # a PUMA 560 off its nominal geometry, over its enlarged workspace
    return robots.load("puma560", "enlarged").perturbed(seed=2)


def task_log(arm, count: int, seed: int, sigma_mm: float = 0.03):
    """``count`` movements of one surface task with ``sigma_mm`` sensors, and the true frames."""
    joints = surface_task(arm, count, seed)
    true = arm.fk(joints)
    g = torch.Generator().manual_seed(seed)
    return joints, add_sensor_noise(true, sigma_mm, sigma_mm / 500 * 180 / math.pi, g), true


@pytest.mark.parametrize("seed", [0, 5])
def test_a_one_task_log_gives_a_chain_of_unit_axes_which_the_model_holds(wide_arm, seed) -> None:
    """Before, the "rigid" chain's twists drifted off a unit axis on such logs (|w| = 1 -+ 3e-4
    here): a motion the degree-1 virtual robots cannot hold, so the model was up to 0.05 mm off
    its own chain and its IK on the task's poses up to 0.8 mm off the arm (0.03 mm sensors)."""
    joints, F, true = task_log(wide_arm, 150, seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # one task: its amplification is warned of
        model = CompositeIK.fit(joints[:60], F[:60], ranges=wide_arm.joint_ranges)
    chain = model.chain
    assert chain is not None and chain.kind == "rigid"
    # Each joint a rotation about a unit axis: the virtual robots hold the chain exactly.
    anywhere = wide_arm.random_joints(300, torch.Generator().manual_seed(1))
    apart = frame_errors(model.forward_frames(anywhere), chain.frames(anywhere))[0]
    assert float(apart.max()) < 1e-6  # mm
    held_out = model.solve(true[60:])
    error = frame_errors(wide_arm.fk(held_out.joints), true[60:])[0]
    assert bool(held_out.converged.all()) and float(error.max()) < 0.2


def _degrees(joints: torch.Tensor, F: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.rad2deg(joints), F


def _transposed(joints: torch.Tensor, F: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    out = F.clone()
    out[:, :3, :3] = F[:, :3, :3].mT
    return joints, out


def _inverted(joints: torch.Tensor, F: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return joints, invert_frames(F)


def _one_far_row(joints: torch.Tensor, F: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    out = F.clone()
    out[7, :3, 3] += 0.015  # 15 mm off, kept below
    return joints, out


@pytest.mark.parametrize(
    ("mistake", "options"),
    [(_degrees, {}), (_transposed, {}), (_inverted, {}), (_one_far_row, {"outliers": "keep"})],
    ids=["degrees", "transposed rotations", "inverted frames", "a far row kept"],
)
def test_a_fit_whose_residual_says_it_is_not_the_arm_is_refused_unless_kept(
    puma, mistake, options
) -> None:
    """Before, these fitted with a warning and every target of the model came back converged
    (degrees: the chain 542 mm off at its movements, the answers 803 mm off the arm)."""
    joints, F = mistake(*_random_log(puma, 60))
    ranges = None if mistake is _degrees else puma.joint_ranges
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the units, or the row named
        with pytest.raises(ValueError, match=r"no rigid chain of these joints produces.*Refused"):
            CompositeIK.fit(joints, F, ranges=ranges, **options)
        kept = CompositeIK.fit(joints, F, ranges=ranges, unexplained="keep", **options)
    assert not kept.explained and not any(r.explained for r in kept.fit_reports)
    result = kept.solve(kept.forward_frames(joints[:20]))  # the model's own poses
    assert not bool(result.converged.any())
    assert bool((result.status == IKStatus.UNFIT).all())


def _random_log(arm, count: int) -> tuple[torch.Tensor, torch.Tensor]:
    joints = arm.random_joints(count, torch.Generator().manual_seed(21))
    return joints, arm.fk(joints)


def test_float32_end_frame_logs_fit_as_float64_ones(puma) -> None:
    """Before, refused as "could change there without changing any end frame": the
    undetermined limit was 0.01/sqrt(eps) (29 in float32) on a log of amplification 40-112."""
    worn = puma.perturbed(seed=1)
    joints = surface_task(worn, 60, seed=4)
    F = worn.fk(joints)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # one task: its amplification is warned of
        model = CompositeIK.fit(joints.float(), F.float(), ranges=worn.joint_ranges.float())
    assert model.fit_reports[0].amplification > 29
    anywhere = worn.random_joints(200, torch.Generator().manual_seed(2))
    error = frame_errors(model.forward_frames(anywhere.float()).double(), worn.fk(anywhere))[0]
    assert float(error.max()) < 0.01  # mm: float32 rounding of an exact chain
    uniform = worn.random_joints(120, torch.Generator().manual_seed(3))
    degree_2 = CompositeIK.fit(uniform.float(), worn.fk(uniform).float(), degree=2,
                               ranges=worn.joint_ranges.float())  # fmt: skip
    assert degree_2.chain is not None and degree_2.chain.kind == "factors"


def test_a_bad_row_is_named_in_a_chain_of_grouped_factors(puma) -> None:
    """Before, leverages came from a gauge-singular system (their sum 667 for rank 636) and one
    5 mm row went unnamed, the chain 0.31 mm mean / 2.6 mm max off (clean: 2.5e-13)."""
    joints = puma.random_joints(150, torch.Generator().manual_seed(7))
    F = puma.fk(joints)
    F[11, 0, 3] += 0.005
    with pytest.warns(UserWarning, match=r"movement\(s\) 11 \(4.99 mm\)"):
        model = CompositeIK.fit(joints, F, groups=(3,), ranges=puma.joint_ranges)
    assert model.fit_reports[0].outliers == (11,)
    check = puma.random_joints(200, torch.Generator().manual_seed(8))
    assert float(frame_errors(model.forward_frames(check), puma.fk(check))[0].max()) < 1e-8
    few = joints[20:60]  # 480 equations for 300 unknowns: a bad row cannot be told
    with pytest.warns(UserWarning, match=r"too few to tell a bad row .* about 50 movements"):
        CompositeIK.fit(few, puma.fk(few), groups=(2, 4), ranges=puma.joint_ranges,
                        unexplained="keep")  # fmt: skip


def test_a_task_logs_model_is_told_its_ranges_at_fit_time_and_widened_by_an_update(
    wide_arm,
) -> None:
    """Before, without ranges= a task log's model learned the log's span (3 % of the arm's
    joint volume for 60 surface movements): 96.5 % of the arm's random targets came back
    out of range though the chain is exact there, without a word; update() could not widen."""
    joints = surface_task(wide_arm, 60, seed=3)
    F = wide_arm.fk(joints)
    with pytest.warns(UserWarning, match=r"no ranges= given, so the learned ranges are the log"):
        model = CompositeIK.fit(joints, F)
    targets = wide_arm.fk(wide_arm.random_joints(200, torch.Generator().manual_seed(9)))
    assert float(model.solve(targets).converged.double().mean()) < 0.5
    more = wide_arm.random_joints(20, torch.Generator().manual_seed(10))
    model.update(more, wide_arm.fk(more), ranges=wide_arm.joint_ranges)
    torch.testing.assert_close(model.joint_ranges, wide_arm.joint_ranges)
    solved = model.solve(targets)
    assert float(solved.converged.double().mean()) > 0.99
    error = frame_errors(wide_arm.fk(solved.joints[solved.converged]), targets[solved.converged])
    assert float(error[0].max()) < 1e-6
    assert model.fit_reports[0].updates == 1


def test_a_long_fit_shows_its_stages_on_a_terminal_only(puma, monkeypatch) -> None:
    import torch_psom._progress as progress

    shown: list[tuple[str, float, object]] = []
    real = progress.tqdm

    class Recording(real):  # type: ignore[misc, valid-type]
        def __init__(self, *args: object, **kwargs: object) -> None:
            super().__init__(*args, **kwargs)
            shown.append(("open", kwargs["delay"], kwargs["disable"]))  # type: ignore[arg-type]

        def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
            shown.append((s, 0.0, None))
            super().set_postfix_str(s, refresh)

    monkeypatch.setattr(progress, "tqdm", Recording)
    joints = puma.random_joints(40, torch.Generator().manual_seed(4))
    CompositeIK.fit(joints, puma.fk(joints), ranges=puma.joint_ranges)
    assert shown[0] == ("open", progress.DELAY, None)  # None: off where stderr is no terminal
    assert [s for s, _, _ in shown[1:]] == [
        "starts (alternating least squares)", "polish", "the rigid chain and bad rows",
        "judgement", "virtual robots",
    ]  # fmt: skip
