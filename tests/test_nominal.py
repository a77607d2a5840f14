"""A fit from the end frames started from the arm's nominal model (``fit(..., nominal=)``):
registered on the log, polished from there instead of relaxed starts, held toward it by a
stated prior; what changed in its reports."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import pytest
import torch

from torch_psom import CompositeIK, robots
from torch_psom.ik.nominal import LINK_DEG, LINK_MM, SENSOR_DEG, SENSOR_MM
from torch_psom.pose import frame_errors, rotation_matrix
from torch_psom.robot import Robot


@pytest.fixture(scope="module")
def nominal() -> Robot:
    return robots.load("ur5")


@pytest.fixture(scope="module")
def arm(nominal: Robot) -> Robot:
    """Every link off the nominal's by about 1 mm and 0.1 deg."""
    return nominal.perturbed(seed=2)


def tracker() -> tuple[torch.Tensor, torch.Tensor]:
    """The robot's base in the tracker's frame (2.1 m away, turned 39 deg) and the probe in
    the flange's frame."""
    B = torch.eye(4, dtype=torch.float64)
    B[:3, :3] = rotation_matrix(torch.tensor([0.1, 0.3, 0.6], dtype=torch.float64))
    B[:3, 3] = torch.tensor([2.1, -0.4, 0.3], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 3] = torch.tensor([0.0, 0.03, 0.05], dtype=torch.float64)
    return B, T


def measured(arm: Robot, joints: torch.Tensor) -> torch.Tensor:
    B, T = tracker()
    return B @ arm.fk(joints) @ T


def held_out_mm(model: CompositeIK, arm: Robot) -> torch.Tensor:
    """The model's position error (mm) at 300 joint vectors it was not fitted to."""
    joints = arm.random_joints(300, torch.Generator().manual_seed(5))
    return frame_errors(model.forward_frames(joints), measured(arm, joints))[0]


def fitted(arm: Robot, nominal: Robot, count: int, **options: object) -> CompositeIK:
    joints = arm.random_joints(count, torch.Generator().manual_seed(0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # few movements: warned of, checked below
        return CompositeIK.fit(joints, measured(arm, joints), nominal=nominal, **options)


def test_ten_movements_from_the_nominal_are_exact_to_a_micrometre(
    arm: Robot, nominal: Robot
) -> None:
    """Ten random movements (60 equations for the chain's 30 unknowns) where the fit without a
    nominal model needs 13 for its relaxed starts; the prior's pull is far below 1e-3 mm."""
    joints = arm.random_joints(10, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="needs at least 13 movements"):
        CompositeIK.fit(joints, measured(arm, joints), ranges=arm.joint_ranges)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # ten movements, the ranges: no warning
        model = CompositeIK.fit(joints, measured(arm, joints), nominal=nominal)
    assert float(held_out_mm(model, arm).max()) < 1e-4
    torch.testing.assert_close(model.joint_ranges, nominal.joint_ranges)
    report = model.fit_reports[0]
    assert report.source.startswith("the end frames: a rigid chain")
    assert "started from the nominal model ur5 and held toward it" in report.source
    # The perturbation is millimetres: the fit moved that far from the nominal.
    assert "what changed against ur5" in report.changes
    assert "joints read: as the nominal" in report.changes


def test_the_prior_holds_what_too_few_movements_leave_open(arm: Robot, nominal: Robot) -> None:
    """Three movements (18 equations for 30 unknowns): not refused; the prior puts what they
    leave open at the nominal's, so the model is the nominal's millimetres off, not metres."""
    model = fitted(arm, nominal, 3)
    error = held_out_mm(model, arm)
    assert 0.1 < float(error.mean()) < 10.0
    assert model.fit_reports[0].amplification > 100  # and the report says how poorly


def test_the_prior_is_stated_and_pulls_little_on_a_full_log(arm: Robot, nominal: Robot) -> None:
    assert (LINK_MM, LINK_DEG, SENSOR_MM, SENSOR_DEG) == (1.0, 0.1, 0.001, 0.0001)
    assert float(held_out_mm(fitted(arm, nominal, 30), arm).max()) < 1e-5


def test_a_reversed_joint_is_fitted_and_named(arm: Robot, nominal: Robot) -> None:
    joints = arm.random_joints(12, torch.Generator().manual_seed(0))
    sign = torch.tensor([1.0, 1, -1, 1, 1, 1], dtype=torch.float64)
    model = CompositeIK.fit(joints * sign, measured(arm, joints), nominal=nominal)
    test = arm.random_joints(100, torch.Generator().manual_seed(5))
    error = frame_errors(model.forward_frames(test * sign), measured(arm, test))[0]
    assert float(error.max()) < 1e-4
    assert "joints read: joint 3 reads opposite to the nominal's" in model.fit_reports[0].changes


def test_a_coupled_reading_is_refused_saying_what_to_fit(arm: Robot) -> None:
    puma = robots.load("puma560")
    joints = puma.random_joints(20, torch.Generator().manual_seed(5))
    readings = joints.clone()
    readings[:, 2] -= joints[:, 1]  # J3 against the horizon, as a FANUC reads it
    with pytest.raises(ValueError, match=r"J3 \+ J2.*fit joints @ register"):
        CompositeIK.fit(readings, puma.fk(joints), nominal=puma)


def test_sessions_from_the_nominal(arm: Robot, nominal: Robot) -> None:
    joints = arm.random_joints(24, torch.Generator().manual_seed(0))
    F = measured(arm, joints)
    moved = torch.eye(4, dtype=torch.float64)
    moved[:3, :3] = rotation_matrix(torch.tensor([0.0, 0.0, math.radians(30)]).double())
    moved[:3, 3] = torch.tensor([0.4, 0.2, 0.0], dtype=torch.float64)
    labels = torch.arange(24) % 2
    F[labels == 1] = moved @ F[labels == 1]
    model = CompositeIK.fit(joints, F, nominal=nominal, sessions=labels)
    assert float(held_out_mm(model, arm).max()) < 1e-4
    session = model.fit_reports[0].sessions[1]
    assert abs(session.base[0][3] - moved[0, 3].item()) < 1e-6


def test_the_changes_are_saved_with_the_model(arm: Robot, nominal: Robot, tmp_path: Path) -> None:
    model = fitted(arm, nominal, 10)
    model.save(tmp_path / "model.pt")
    again = CompositeIK.load(tmp_path / "model.pt")
    assert again.fit_reports[0].changes == model.fit_reports[0].changes != ""


def test_bad_nominal_fits_are_refused(arm: Robot, nominal: Robot) -> None:
    joints = arm.random_joints(20, torch.Generator().manual_seed(0))
    F = measured(arm, joints)
    with pytest.raises(ValueError, match="nominal: expected a robot of the log's 6 joints"):
        CompositeIK.fit(joints, F, nominal=robots.load("iiwa14"))
    with pytest.raises(ValueError, match="nominal: a fit from a nominal model learns"):
        CompositeIK.fit(joints, F, F, 3, nominal=nominal)
    with pytest.raises(ValueError, match="joint_types: expected the nominal model's"):
        CompositeIK.fit(joints, F, nominal=nominal, joint_types=["prismatic"] * 6)
    with pytest.raises(ValueError, match="nominal: a fit from a nominal model is of a rigid"):
        CompositeIK.fit(joints, F, nominal=nominal, groups=(3,))
