"""Past the rigid chain: a fit from end frames with ``residual="auto"`` refits its virtual
robots to the log and keeps them where they beat the chain on held-out movements (a flexible
arm under payload: at least 3 times closer to the true arm), refuses them where they do not (a
rigid arm with sensor noise: the same model as without), and says which."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from torch_psom import ClassicIK, CompositeIK, robots
from torch_psom.pose import frame_errors, rotation_matrix
from torch_psom.robot import Robot
from torch_psom.virtual import VirtualSplit, add_sensor_noise

DTYPE = torch.float64
PAYLOAD_KG = 5.0
SIGMA_MM = 0.05
SIGMA_DEG = math.degrees(SIGMA_MM / 1000 / 0.5)  # moves a point 0.5 m away as much


def fit(joints, F, ranges, **options) -> CompositeIK:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return CompositeIK.fit(joints, F, ranges=ranges, **options)


@pytest.fixture(scope="module")
def flexible():  # a PUMA 560 whose joints yield under a 5 kg payload: 300 movements, 500 new
    arm = robots.load_flexible("puma560")
    joints = arm.random_joints(300, torch.Generator().manual_seed(0))
    held = arm.random_joints(500, torch.Generator().manual_seed(1))
    return arm, joints, arm.fk(joints, payload=PAYLOAD_KG), held, arm.fk(held, payload=PAYLOAD_KG)


@pytest.fixture(scope="module")
def flexible_models(flexible):
    arm, joints, F, _, _ = flexible
    return tuple(fit(joints, F, arm.joint_ranges, residual=r) for r in ("off", "auto"))


def test_flexible_arm_residual_kept_three_times_closer(flexible, flexible_models):
    arm, _, _, held, truth = flexible
    rigid, model = flexible_models
    assert not rigid.residual_kept and rigid.fit_reports[0].residual == ""
    assert model.residual_kept
    said = model.fit_reports[0].residual
    assert said.startswith("virtual robots refitted to the log") and said.endswith(": kept")
    rigid_mm = frame_errors(rigid.forward_frames(held), truth)[0]
    model_mm = frame_errors(model.forward_frames(held), truth)[0]
    # Measured: 0.118 mm mean (0.48 max) for the rigid chain, 0.038 (0.21) refitted.
    assert float(rigid_mm.mean()) >= 3 * float(model_mm.mean())
    assert float(model_mm.max()) < float(rigid_mm.max())
    # What the model reports of itself is the refitted virtual robots', not the chain's.
    checked = model.validate(held, truth)
    assert torch.allclose(checked.position_mm, model_mm, atol=1e-9)
    result = model.solve(truth[:50])
    assert float(result.converged.double().mean()) >= 0.98
    reached = model.forward_frames(result.joints)
    assert torch.allclose(frame_errors(reached, truth[:50])[0], result.position_mm, atol=1e-6)
    assert float(frame_errors(arm.fk(result.joints, payload=PAYLOAD_KG), truth[:50])[0].mean()) < (
        float(rigid_mm.mean()) / 2
    )


def test_noisy_rigid_arm_residual_refused_same_model(puma):
    joints = puma.random_joints(300, torch.Generator().manual_seed(0))
    F = add_sensor_noise(puma.fk(joints), SIGMA_MM, SIGMA_DEG, torch.Generator().manual_seed(1))
    rigid, model = (fit(joints, F, puma.joint_ranges, residual=r) for r in ("off", "auto"))
    assert not model.residual_kept
    said = model.fit_reports[0].residual
    assert "held-out" in said and "refused" in said  # measured: 0.104 mm vs 0.088 mm
    held = puma.random_joints(500, torch.Generator().manual_seed(2))
    # The chain's virtual robots, as without the option (to the chain fit's rounding).
    assert torch.allclose(model.forward_frames(held), rigid.forward_frames(held), atol=1e-9)
    assert [r.label for r in model.fit_reports] == [r.label for r in rigid.fit_reports]


def test_residual_in_sessions_composed_in_the_first_sessions_frames(flexible):
    arm, joints, F, held, truth = flexible
    base = torch.eye(4, dtype=DTYPE)
    base[:3, :3] = rotation_matrix(torch.tensor([0.1, -0.3, 0.2], dtype=DTYPE))
    base[:3, 3] = torch.tensor([0.4, -0.2, 0.1], dtype=DTYPE)
    sessions = torch.arange(300) % 2
    measured = torch.where(sessions[:, None, None] == 1, base @ F, F)
    model = fit(joints, measured, arm.joint_ranges, residual="auto", sessions=sessions)
    assert model.residual_kept, model.fit_reports[0].residual
    first = frame_errors(model.forward_frames(held), truth)[0]
    rigid = frame_errors(model.chain.frames(held), truth)[0]
    assert float(rigid.mean()) >= 2.5 * float(first.mean())
    # In the second session's frames, as the chain placed them (their error is the chain's).
    second = model.validate(held, base @ truth, sessions=1).position_mm
    assert float(rigid.mean()) >= 2.5 * float(second.mean())


def test_saved_model_keeps_the_residual_and_update_is_refused(flexible, flexible_models, tmp_path):
    _, joints, F, held, _ = flexible
    model = flexible_models[1]
    loaded = CompositeIK.load(model.save(tmp_path / "flexible.psom"))
    assert loaded.residual_kept
    for old, new in zip(model.fit_reports, loaded.fit_reports, strict=True):
        assert (new.residual, new.residual_kept, new.label) == (old.residual, True, old.label)
    assert torch.equal(loaded.forward_frames(held), model.forward_frames(held))
    for m in (model, loaded):
        with pytest.raises(ValueError, match="residual='auto'"):
            m.update(joints[:10], F[:10])


def test_urdf_of_a_kept_residual_is_the_rigid_chain_and_says_so(
    flexible, flexible_models, tmp_path
):
    _, _, _, held, _ = flexible
    model = flexible_models[1]
    with pytest.warns(UserWarning, match="this is the rigid chain alone, without it"):
        path = model.to_urdf(tmp_path / "flexible.urdf")
    written = Robot.from_urdf(path, "tool").fk(held)
    assert float(frame_errors(written, model.chain.frames(held))[0].max()) < 1e-9
    assert float(frame_errors(written, model.forward_frames(held))[0].mean()) > 0.01  # mm


def test_model_of_format_version_5_has_no_residual(flexible_models, tmp_path, monkeypatch):
    from torch_psom import io
    from torch_psom.ik import saved

    rigid = flexible_models[0]
    body = saved.body(rigid.psoms, rigid.factors, rigid.get_extra_state(), rigid.chain)
    for report in body["state"]["reports"]:  # as version 5 wrote them
        del report["residual"], report["residual_kept"]
    monkeypatch.setattr(io, "VERSION", 5)
    path = io.write(tmp_path / "old.psom", "CompositeIK", body)
    monkeypatch.undo()
    loaded = CompositeIK.load(path)
    assert not loaded.residual_kept and loaded.fit_reports[0].residual == ""


def test_residual_option_checked(puma):
    joints = puma.random_joints(40, torch.Generator().manual_seed(3))
    F = puma.fk(joints)
    with pytest.raises(ValueError, match="residual: expected 'off' or 'auto', got 'on'"):
        CompositeIK.fit(joints, F, residual="on")
    _, F_I = VirtualSplit(puma, 3).measure(joints)
    with pytest.raises(ValueError, match="residual: only for a fit from the end frame alone"):
        CompositeIK.fit(joints, F, F_I, 3, residual="auto")
    with pytest.raises(ValueError, match="residual: only for a fit from the end frame alone"):
        ClassicIK.fit(joints, F, residual="auto", basis="fourier", degree=1)
