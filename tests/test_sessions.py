"""A log recorded in sessions (the tracker moved between them, the tool remounted): one rigid
chain, a base and a tool frame per session, exact across sessions; a fit without the labels
says what it sees."""

from __future__ import annotations

import warnings

import pytest
import torch

from torch_psom import CompositeIK, robots
from torch_psom.experiments import SESSION_BASES as BASES
from torch_psom.experiments import SESSION_TOOLS as TOOLS
from torch_psom.experiments import session_log
from torch_psom.pose import frame_errors

DTYPE = torch.float64


@pytest.fixture(scope="module")
def arm():  # a PUMA 560 off its nominal geometry, over its enlarged workspace
    return robots.load("puma560", "enlarged").perturbed(seed=2)


@pytest.fixture(scope="module")
def fitted(arm):
    joints, F, sessions = session_log(arm, 60, task=False, labels=(3, 7, 9))
    return CompositeIK.fit(joints, F, sessions=sessions, ranges=arm.joint_ranges)


def test_one_chain_and_a_base_and_tool_per_session_are_exact_across_sessions(arm, fitted):
    """Noise-free, the chain is the arm in every session's frames (1e-6 mm), the report gives
    each session's frames relative to the first (the lowest label) and its residual, and a
    solve in a session's frames reaches the arm's joints."""
    report = fitted.fit_reports[0]
    assert fitted.sessions == (3, 7, 9)
    assert [s.label for s in report.sessions] == [3, 7, 9]
    assert [s.movements for s in report.sessions] == [60, 60, 60]
    for s, session in enumerate(report.sessions):
        torch.testing.assert_close(
            torch.tensor(session.base, dtype=DTYPE), BASES[s], atol=1e-9, rtol=0
        )
        torch.testing.assert_close(
            torch.tensor(session.tool, dtype=DTYPE), TOOLS[s], atol=1e-9, rtol=0
        )
        assert session.position_mm < 1e-6
    assert report.sessions[2].moved == pytest.approx((600, 35, 50, 180), abs=1e-6)
    anywhere = arm.random_joints(200, torch.Generator().manual_seed(99))
    for s, label in enumerate((3, 7, 9)):
        measured = BASES[s] @ arm.fk(anywhere) @ TOOLS[s]
        checked = fitted.validate(anywhere, measured, sessions=label)
        assert float(checked.position_mm.max()) < 1e-6
    targets = BASES[2] @ arm.fk(anywhere[:50]) @ TOOLS[2]
    solved = fitted.solve(targets, session=9)
    assert bool(solved.converged.all())
    assert float(frame_errors(arm.fk(solved.joints), arm.fk(anywhere[:50]))[0].max()) < 1e-6
    # Its errors are in the session's frames: the model's end frame as that session sees it.
    assert float(solved.position_mm.max()) < 1e-6
    # In the wrong session's frames the same targets are far off.
    wrong = fitted.validate(anywhere[:50], targets, sessions=[3] * 50)
    assert float(wrong.position_mm.min()) > 100


def test_task_logs_in_three_sessions_are_exact_too(arm):
    """One surface task per session, 60 movements each: the tasks together determine the chain
    and every session's frames."""
    joints, F, sessions = session_log(arm, 60, task=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tasks: their amplification away from them is warned of
        model = CompositeIK.fit(joints, F, sessions=sessions, ranges=arm.joint_ranges)
    anywhere = arm.random_joints(200, torch.Generator().manual_seed(98))
    for s in range(3):
        checked = model.validate(anywhere, BASES[s] @ arm.fk(anywhere) @ TOOLS[s], sessions=s)
        assert float(checked.position_mm.max()) < 1e-6


def test_without_sessions_the_fit_is_off_by_far_more_than_millimetres_and_says_why(arm):
    joints, F, _ = session_log(arm, 60, task=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the screening's, of rows beyond the rest
        with pytest.raises(ValueError, match="sessions=, a label per movement"):
            CompositeIK.fit(joints, F, ranges=arm.joint_ranges)
        kept = CompositeIK.fit(joints, F, ranges=arm.joint_ranges, unexplained="keep")
    report = kept.fit_reports[0]
    assert not report.explained and "tracker moved" in report.judgement
    anywhere = arm.random_joints(100, torch.Generator().manual_seed(97))
    assert float(kept.validate(anywhere, arm.fk(anywhere)).position_mm.mean()) > 1.0


def test_rows_left_out_that_agree_up_to_one_rigid_transform_are_said_to_be_a_session(arm):
    """Before, 20 movements of another tracker placement among 300 were dropped as bad rows and
    nothing more was said."""
    q = arm.random_joints(320, torch.Generator().manual_seed(1))
    F = arm.fk(q)
    F[300:] = BASES[1] @ F[300:]
    with pytest.warns(UserWarning, match="rows 300-319.*a session of their own") as caught:
        model = CompositeIK.fit(q, F, ranges=arm.joint_ranges)
    said = next(str(w.message) for w in caught if "session of their own" in str(w.message))
    assert "(300 mm, 20 deg)" in said
    report = model.fit_reports[0]
    assert report.outliers == tuple(range(300, 320)) or sorted(report.outliers) == list(
        range(300, 320)
    )
    assert "session of their own" in report.judgement


def test_an_update_adds_a_session_and_learns_its_frames(arm):
    """The tracker moved after the fit: a few movements in the new setup, labelled, and the
    model answers in its frames."""
    joints, F, sessions = session_log(arm, 60, task=False, labels=(0, 1))
    model = CompositeIK.fit(joints[:120], F[:120], sessions=sessions[:120], ranges=arm.joint_ranges)
    q = arm.random_joints(20, torch.Generator().manual_seed(50))
    model.update(q, BASES[2] @ arm.fk(q) @ TOOLS[2], sessions=[5] * 20)
    assert model.sessions == (0, 1, 5)
    anywhere = arm.random_joints(100, torch.Generator().manual_seed(51))
    checked = model.validate(anywhere, BASES[2] @ arm.fk(anywhere) @ TOOLS[2], sessions=5)
    assert float(checked.position_mm.max()) < 1e-6
    assert (
        float(model.validate(anywhere, BASES[1] @ arm.fk(anywhere), sessions=1).position_mm.max())
        < 1e-6
    )


def test_a_session_whose_tool_never_turns_but_about_one_axis_is_refused_by_name(arm):
    """Only joint 1 moving in a session: its base could turn about joint 1's axis (and its tool
    back) without changing a frame measured."""
    joints, F, _ = session_log(arm, 60, task=False, labels=(0, 1))
    q = arm.random_joints(1, torch.Generator().manual_seed(4)).repeat(30, 1)
    low, high = arm.joint_ranges[0].tolist()
    q[:, 0] = torch.linspace(low, high, 30, dtype=DTYPE)
    joints = torch.cat([joints[:60], q])
    F = torch.cat([F[:60], BASES[1] @ arm.fk(q)])
    labels = torch.tensor([0] * 60 + [4] * 30)
    with pytest.raises(ValueError, match="session 4's base and tool frames"):
        CompositeIK.fit(joints, F, sessions=labels, ranges=arm.joint_ranges)


def test_sessions_are_saved_with_the_model(fitted, tmp_path, arm):
    loaded = CompositeIK.load(fitted.save(tmp_path / "sessions.pt"))
    assert loaded.sessions == (3, 7, 9)
    assert loaded.fit_reports[0].sessions == fitted.fit_reports[0].sessions
    targets = BASES[1] @ arm.fk(arm.random_joints(5, torch.Generator().manual_seed(5)))
    torch.testing.assert_close(
        loaded.solve(targets, session=7).joints, fitted.solve(targets, session=7).joints
    )


def test_bad_sessions_are_refused_by_name(arm, fitted):
    joints, F, sessions = session_log(arm, 10, task=False)
    with pytest.raises(TypeError, match="sessions: expected integer labels"):
        CompositeIK.fit(joints, F, sessions=sessions.double())
    with pytest.raises(
        ValueError, match=r"sessions: expected one label per movement, shape \(30,\)"
    ):
        CompositeIK.fit(joints, F, sessions=sessions[:20])
    with pytest.raises(ValueError, match="sessions: only for a fit from the end frame alone"):
        CompositeIK.fit(joints, F, F, sessions=sessions)
    with pytest.raises(ValueError, match="sessions: a log in sessions is learned by a rigid chain"):
        CompositeIK.fit(joints, F, groups=(3,), sessions=sessions)
    with pytest.raises(
        ValueError, match=r"sessions: the model learned sessions \[3, 7, 9\], got label\(s\) \[4\]"
    ):
        fitted.solve(F[:2], session=4)


def test_a_session_of_few_movements_is_named_where_the_log_determines_it_poorly() -> None:
    """Three of 160 movements in a second session: its base and tool are what the log leaves
    poorly determined, not the chain's joints, and the warning says so."""
    ur5 = robots.load("ur5", "limits")
    joints = ur5.random_joints(160, torch.Generator().manual_seed(1))
    F = ur5.fk(joints)
    F[-3:] = BASES[1] @ F[-3:]  # the tracker moved 0.3 m and 20 deg
    F[:, :3, 3] += 3e-5 * torch.randn(
        160, 3, generator=torch.Generator().manual_seed(5), dtype=DTYPE
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        CompositeIK.fit(joints, F, ranges=ur5.joint_ranges, sessions=[0] * 157 + [1] * 3)
    said = " ".join(str(w.message) for w in caught)
    assert "session 1's base and tool frames" in said and "(3 now)" in said
    assert "determine the chain" not in said
