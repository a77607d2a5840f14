"""Figures: the arm and its two virtual robots (the paper's Figs. 1 and 3), error
distributions, and error against movements (the paper's Fig. 4).

matplotlib is imported only when a figure is drawn (``pip install torch-psom[plot]``).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from torch_psom.robot import Robot
from torch_psom.virtual import VirtualSplit

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from torch_psom.experiments import Row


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
    """A 3-D drawing of ``robot`` at ``joints: (n,)``; with ``split``, every cut point I_j and
    the virtual robots it makes, in their own colours, and beside it the virtual robots apart,
    each in the frame it is learned in (the paper's Figs. 1 and 3, for any number of cuts).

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
        cuts = [names.index(link) + 1 for link in split.cut_links]
        bounds = [0, *cuts, len(names)]
        for j, (a, b) in enumerate(itertools.pairwise(bounds)):
            ax.plot(*_xyz(points[max(a - 1, 0) : b]), "-o", color=_COLOURS[j % len(_COLOURS)],
                    lw=3, ms=4, label=_part_label(j, len(cuts)))  # fmt: skip
        for j, (cut, offset) in enumerate(zip(cuts, split.offsets, strict=True)):
            T_I = (T[cut - 1] @ offset.cpu()).double()
            ax.scatter(*_xyz(T_I[None, :3, 3]), s=80, color="black", marker="*",
                       label="cut points I" if j == 0 else None)  # fmt: skip
            _draw_axes(ax, T_I, 0.12 * reach)
        ax.legend(loc="upper left", fontsize=8)
    _draw_axes(ax, T[-1], 0.15 * reach)
    _equal_box(ax, points)

    if split is not None:
        ax_v = fig.add_subplot(1, 2, 2, projection="3d")
        ax_v.set_title("the virtual robots, each in its own frame")
        shown = []
        for j, (a, b) in enumerate(itertools.pairwise(bounds)):
            # Each robot from its base: the base or the previous cut point I, or, for the last,
            # the end effector (the paper's robot B, drawn from the tool inward).
            last = j == len(cuts)
            base = T[-1] if last else (T[0] if j == 0 else T[bounds[j] - 1] @ split.offsets[j - 1])
            inv = torch.linalg.inv(base.double())
            part = points[max(a - 1, 0) : b].double()
            local = (inv[:3, :3] @ part.T).T + inv[:3, 3]
            local = local.flip(0) if last else local
            local = local + torch.tensor([j * reach, 0.0, 0.0], dtype=local.dtype)
            ax_v.plot(*_xyz(local), "-o", color=_COLOURS[j % len(_COLOURS)], lw=3, ms=4,
                      label=_part_label(j, len(cuts)))  # fmt: skip
            shown.append(local)
        ax_v.legend(loc="upper left", fontsize=8)
        _equal_box(ax_v, torch.cat(shown))
    fig.tight_layout()
    return fig


_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:red")


def _part_label(j: int, cuts: int) -> str:
    """``robot A``/``robot B`` for one cut, ``virtual robot j`` for more."""
    if cuts == 1:
        return "robot A" if j == 0 else "robot B"
    return f"virtual robot {j + 1}"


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


def error_histogram(position_mm: Tensor, orientation_deg: Tensor, title: str = "") -> Figure:
    """Histograms of position errors ``(N,)`` (mm) and orientation errors ``(N,)`` (degrees),
    on logarithmic bins, with the mean and max marked."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, values, unit in zip(
        axes,
        (position_mm, orientation_deg),
        ("position error (mm)", "orientation error (deg)"),
        strict=True,
    ):
        v = values.detach().double().cpu().clamp_min(1e-12)
        low, high = float(v.min().log10()), float(v.max().log10())
        bins = torch.logspace(low, max(high, low + 1e-3), 40).numpy()
        ax.hist(v.numpy(), bins=bins, color="tab:blue", alpha=0.8)
        ax.set_xscale("log")
        for stat, style in ((v.mean(), "--"), (v.max(), ":")):
            ax.axvline(float(stat), color="k", linestyle=style, lw=1)
        ax.set_xlabel(unit)
        ax.set_ylabel("targets")
        ax.set_title(f"mean {float(v.mean()):.3g}, max {float(v.max()):.3g}")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def error_curves(rows: list[Row]) -> Figure:
    """Mean position and orientation error against movements, log axes, one line per method,
    workspace and setting (solid: ``fourier``, dash-dot: ``lagrange``, dashed: the paper's
    settings), as the paper's Fig. 4 with its own values as crosses."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.4))
    keys = sorted({(r.method, r.workspace, r.setting) for r in rows})
    colors = {"composite": "tab:blue", "classic": "tab:orange"}
    for method, workspace, setting in keys:
        line = sorted(
            (r for r in rows if (r.method, r.workspace, r.setting) == (method, workspace, setting)),
            key=lambda r: r.movements,
        )
        x = [r.movements for r in line]
        style = {"fourier": "-", "lagrange": "-."}.get(setting, "--")
        marker = "o" if workspace == "paper" else "s"
        label = f"{method}, {workspace} workspace, {setting}"
        for ax, stat in zip(axes, ("position", "orientation"), strict=True):
            y = [getattr(r, stat).mean for r in line]
            ax.plot(x, y, style, marker=marker, color=colors[method], label=label, ms=4)
    for ax, index in zip(axes, (0, 2), strict=True):
        for name, color in colors.items():
            paper = sorted(
                {(r.movements, r.paper[index]) for r in rows if r.method == name and r.paper}
            )
            if paper:
                px, py = zip(*paper, strict=True)
                ax.plot(px, py, "x", color=color, ms=8, label=f"{name}, the paper")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("movements")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("mean position error (mm)")
    axes[1].set_ylabel("mean orientation error (deg)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.2, 1, 1))
    return fig


def error_vs_context(
    values: Sequence[float],
    errors: dict[str, list[Tensor]],
    learned: Sequence[float] = (),
    xlabel: str = "payload (kg)",
) -> Figure:
    """Mean position error (a band to the 95th percentile) against a context value: per method
    its errors ``(N,)`` (mm) at each of ``values``; ``learned`` marks the values measured."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    x = list(values)
    for label, per_value in errors.items():
        mean = [float(e.mean()) for e in per_value]
        p95 = [float(e.double().quantile(0.95)) for e in per_value]
        (line,) = ax.plot(x, mean, marker="o", label=label)
        ax.fill_between(x, mean, p95, color=line.get_color(), alpha=0.15)
    for v in learned:
        ax.axvline(v, color="0.6", lw=0.8, linestyle=":")
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("position error (mm): mean, band to p95")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def save_figure(fig: Figure, path: str | Path, close: bool = True) -> Path:
    """Write ``fig`` as a PNG (folders created) and close it unless ``close=False``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    if close:
        _pyplot().close(fig)
    return path


def log_figure(writer: Any, tag: str, fig: Figure, step: int = 0) -> None:
    """Log ``fig`` to a TensorBoard ``SummaryWriter`` (closes it)."""
    writer.add_figure(tag, fig, global_step=step, close=True)
