"""Figures: the arm and its two virtual robots (the paper's Figs. 1 and 3).

matplotlib is imported only when a figure is drawn (``pip install torch-psom[plot]``).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from torch_psom.robot import Robot
from torch_psom.virtual import VirtualSplit

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
    except ImportError as error:  # pragma: no cover
        raise ModuleNotFoundError(
            "drawing needs matplotlib: pip install torch-psom[plot]"
        ) from error
    return plt


def _xyz(points: Tensor) -> Any:
    """``(k, 3)`` points as the three coordinate arrays matplotlib wants."""
    return points.T.numpy()


def _draw_axes(ax: Any, T: Tensor, length: float) -> None:
    origin = T[:3, 3]
    for column, color in zip(range(3), ("tab:red", "tab:green", "tab:blue"), strict=True):
        tip = origin + length * T[:3, column]
        ax.plot(*[[origin[i].item(), tip[i].item()] for i in range(3)], color=color, lw=1.5)


def draw_arm(robot: Robot, joints: Tensor, split: VirtualSplit | None = None) -> Figure:
    """A 3-D drawing of ``robot`` at ``joints: (n,)``; with ``split``, the cut point I and the
    virtual robots A (base -> I) and B (end effector -> I) side by side, as in the paper.

    Returns the matplotlib ``Figure``; see :func:`save_figure` and :func:`log_figure`.
    """
    plt = _pyplot()
    joints = robot.check_joints(joints)
    frames = robot.frames(joints[None])
    names = list(robot.chain.frame_to_idx)
    T = torch.stack([frames[name][0] for name in names]).detach().cpu()  # (frames, 4, 4)
    points = T[:, :3, 3]
    reach = float((points - points[0]).norm(dim=-1).max().clamp_min(1e-3))
    panels = 1 if split is None else 2
    fig = plt.figure(figsize=(5.5 * panels, 5.0))
    ax = fig.add_subplot(1, panels, 1, projection="3d")
    ax.set_title(f"{robot.name} at the given joints")
    if split is None:
        ax.plot(*_xyz(points), "-o", color="0.3", lw=3, ms=4)
    else:
        cut = names.index(split.cut_link) + 1
        ax.plot(*_xyz(points[:cut]), "-o", color="tab:blue", lw=3, ms=4, label="robot A")
        ax.plot(*_xyz(points[cut - 1 :]), "-o", color="tab:orange", lw=3, ms=4, label="robot B")
        T_I = (T[cut - 1] @ split.offset.cpu()).double()
        ax.scatter(*_xyz(T_I[None, :3, 3]), s=80, color="black", marker="*", label="I")
        _draw_axes(ax, T_I, 0.15 * reach)
        ax.legend(loc="upper left")
    _draw_axes(ax, T[-1], 0.15 * reach)
    _equal_box(ax, points)

    if split is not None:
        ax_b = fig.add_subplot(1, 2, 2, projection="3d")
        ax_b.set_title("virtual robots: A (base -> I), B (end -> I)")
        T_ee = T[-1]
        # B drawn in its own base, the end effector's frame: points F^-1 p.
        inv = torch.linalg.inv(T_ee)
        b_points = (inv[:3, :3] @ points[cut - 1 :].T).T + inv[:3, 3]
        a_points = points[:cut]
        ax_b.plot(*_xyz(a_points), "-o", color="tab:blue", lw=3, ms=4, label="A")
        offset = torch.tensor([reach, 0.0, 0.0], dtype=b_points.dtype)
        ax_b.plot(*_xyz(b_points.flip(0) + offset), "-o", color="tab:orange", lw=3, ms=4, label="B")
        ax_b.legend(loc="upper left")
        _equal_box(ax_b, torch.cat([a_points, b_points + offset]))
    fig.tight_layout()
    return fig


def _equal_box(ax: Any, points: Tensor) -> None:
    """Equal scales on the three axes, so the arm is not distorted."""
    centre = ((points.max(0).values + points.min(0).values) / 2).tolist()
    half = float((points.max(0).values - points.min(0).values).max()) / 2 + 0.05
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")


def save_figure(fig: Figure, path: str | Path) -> Path:
    """Write ``fig`` as a PNG (folders created) and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    _pyplot().close(fig)
    return path


def log_figure(writer: Any, tag: str, fig: Figure, step: int = 0) -> None:
    """Log ``fig`` to a TensorBoard ``SummaryWriter`` (closes it)."""
    writer.add_figure(tag, fig, global_step=step, close=True)
