from __future__ import annotations

from pathlib import Path

import pytest
import torch

from torch_psom import robots
from torch_psom.virtual import VirtualSplit

pytest.importorskip("matplotlib")


@pytest.mark.parametrize("name", ["puma560", "panda"])
def test_draw_arm_with_its_virtual_robots_to_png(name: str, tmp_path: Path) -> None:
    from torch_psom.figures import draw_arm, save_figure

    robot = robots.load(name)
    split = VirtualSplit(robot, robot.dof // 2)
    path = save_figure(draw_arm(robot, robot.joint_ranges.mean(-1), split), tmp_path / "arm.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


def test_figure_logs_to_tensorboard(tmp_path: Path) -> None:
    pytest.importorskip("tensorboard")
    from torch.utils.tensorboard import SummaryWriter

    from torch_psom.figures import draw_arm, log_figure

    robot = robots.load("ur5")
    with SummaryWriter(tmp_path) as writer:
        log_figure(writer, "arm", draw_arm(robot, torch.zeros(6, dtype=torch.float64)))
    events = list(tmp_path.glob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 10_000  # the PNG is inside
