"""Movement plans: which joint vectors to visit so that a PSOM sees a full grid.

A classic PSOM of the whole arm needs the full grid, ``q^n`` movements. The decomposition needs
robot A's ``q^k`` grid and robot B's ``q^(n-k)`` grid; one movement samples both, so a paired grid
of ``max(q^k, q^(n-k))`` movements covers them, every node of each grid at least once. With more
cuts, the largest virtual robot's grid sets the count: ``q^2`` for a 6-joint arm cut at 2 and 4.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from torch_psom._checks import check_cuts, check_joint_ranges, check_positive_int
from torch_psom.basis import Layout, nodes
from torch_psom.grid import grid_points, paired_points


def _axes(joint_ranges: Tensor, q: int | Sequence[int], layout: Layout) -> list[Tensor]:
    ranges = check_joint_ranges(joint_ranges)
    n = ranges.shape[0]
    sizes = [q] * n if isinstance(q, int) else list(q)
    if len(sizes) != n:
        raise ValueError(f"q: expected an int or {n} ints (one per joint), got {len(sizes)}")
    for size in sizes:
        check_positive_int("q", size, minimum=2)
    low, high = ranges.cpu().double().unbind(-1)
    return [
        _turn(float(lo), float(hi), size, ranges)
        if hi - lo >= FULL_TURN
        else nodes(float(lo), float(hi), size, layout, dtype=ranges.dtype, device=ranges.device)
        for lo, hi, size in zip(low, high, sizes, strict=True)
    ]


def _turn(low: float, high: float, q: int, like: Tensor) -> Tensor:
    """``q`` distinct angles of a range of a full turn or more, equally spaced: its ends are one
    angle, so placing a node on both wastes one. ``(q,)``."""
    return low + (high - low) * torch.arange(q, dtype=like.dtype, device=like.device) / q


# A range this wide (radians, less rounding) is a full turn of a revolute joint: its ends are one
# angle.
FULL_TURN = 2 * math.pi - 1e-9


def _grid(axes: list[Tensor]) -> Tensor:
    """Row-major grid of the axes: ``(prod q_i, len(axes))``."""
    return grid_points(axes).reshape(-1, len(axes))


def full_grid(joint_ranges: Tensor, q: int | Sequence[int], layout: Layout = "chebyshev") -> Tensor:
    """All ``q^n`` (or ``prod q_i``) joint vectors of the grid: ``(q^n, n)``.

    Args:
        joint_ranges: ``(n, 2)`` radians.
        q: nodes per joint, or one count per joint.
        layout: ``"chebyshev"`` (default) or ``"uniform"`` (the paper's), see
            :func:`torch_psom.basis.nodes`. Chebyshev nodes keep the interpolation from
            amplifying sensor noise: on the PUMA at 512 movements, 0.1 mm of noise gives 0.31 mm
            mean error on Chebyshev nodes and 0.89 mm on uniform ones (noise-free: 0.00017 and
            0.00020 mm; ``scripts/noise_study.py``). A range of a full turn or more (a
            revolute joint's -pi..pi) gets ``q`` equally spaced distinct angles instead: its
            ends are one angle.
    """
    return _grid(_axes(joint_ranges, q, layout))


def paired_grid(
    joint_ranges: Tensor,
    q: int | Sequence[int],
    k: int | None = None,
    layout: Layout = "chebyshev",
    *,
    cuts: Sequence[int] | None = None,
) -> Tensor:
    """Movements that visit every virtual robot's grid: robot A's (joints 1..k) and robot B's
    (joints k+1..n), or, with ``cuts=(k_1, ..., k_c)``, the grid of each of the ``c + 1``.

    Row ``i`` pairs node ``i mod |G_j|`` of each robot's grid ``G_j``, so the smaller grids'
    nodes repeat and every node of every grid appears: ``(max_j |G_j|, n)``, e.g.
    ``max(q^k, q^(n-k))`` for one cut. ``layout`` as for :func:`full_grid` (Chebyshev by
    default; over a full turn, ``q`` equally spaced distinct angles).
    """
    axes = _axes(joint_ranges, q, layout)
    return paired_points(axes, (0, *check_cuts(k, cuts, len(axes)), len(axes)))
