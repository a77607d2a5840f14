"""Finding the grid of a movement plan in raw joint values, and averaging samples onto it.

A real robot yields rows of joint values in whatever order the movements were made. The nodes
of joint ``j`` are its distinct values (values closer than ``tolerance`` are one node); every node
of a (sub)grid must then be visited at least once. Repeated visits are averaged. Values seen
far less often than the other nodes of their joint are stray samples, and grid nodes nobody
visited are missing samples: both are refused with the joints and values at fault.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

# A value seen in fewer than this fraction of the median count of its joint's values is stray.
_STRAY_FRACTION = 0.5
# How many faulty rows or nodes an error message lists.
_SHOWN = 3


def find_nodes(joints: Tensor, tolerance: float) -> tuple[list[Tensor], Tensor]:
    """The distinct values of each joint and each row's node.

    Args:
        joints: ``(M, n)`` joint values of ``M`` movements.
        tolerance: values of one joint closer than this (radians) are the same node.

    Returns:
        ``(nodes, index)``: ``nodes[j]: (q_j,)`` strictly increasing node values (the mean of
        the values grouped into each), ``index: (M, n)`` long, the node of each row and joint.

    Raises:
        ValueError: a joint with one value only, a group of values spread wider than
            ``tolerance``, or stray values (seen far less often than the joint's other nodes).
    """
    M, n = joints.shape
    nodes, columns = [], []
    for j in range(n):
        values, order = joints[:, j].sort()
        starts = torch.ones(M, dtype=torch.bool, device=joints.device)
        starts[1:] = (values[1:] - values[:-1]) > tolerance
        group = starts.cumsum(0) - 1  # (M,) node of each sorted value
        q = int(group[-1]) + 1
        counts = torch.bincount(group, minlength=q)
        low = torch.full((q,), float("inf"), dtype=values.dtype, device=values.device)
        high = torch.full_like(low, float("-inf"))
        low = low.scatter_reduce(0, group, values, "amin")
        high = high.scatter_reduce(0, group, values, "amax")
        name = f"joints[:, {j}] (joint {j + 1})"
        if q < 2:
            raise ValueError(f"{name}: expected at least 2 grid nodes, got one value {low[0]:.9g}")
        spread = high - low
        if bool((spread > tolerance).any()):
            g = int(spread.argmax())
            raise ValueError(
                f"{name}: values from {low[g]:.9g} to {high[g]:.9g} are each within tolerance "
                f"{tolerance:g} of the next but spread over {spread[g]:.3g}: not one node; "
                "pass a tolerance that separates the nodes"
            )
        typical = float(counts.double().median())
        stray = counts < _STRAY_FRACTION * typical
        if bool(stray.any()):
            rows = order[stray[group]][:_SHOWN].tolist()
            shown = ", ".join(f"{v:.9g}" for v in low[stray][:_SHOWN].tolist())
            raise ValueError(
                f"{name}: stray samples: value(s) {shown} in row(s) {rows} are seen "
                f"{int(counts[stray].min())} time(s), the joint's nodes about {typical:g} "
                "times each; these rows are not on the grid"
            )
        mean = torch.zeros_like(low).index_add_(0, group, values) / counts.to(values.dtype)
        index = torch.empty_like(group)
        index[order] = group
        nodes.append(mean)
        columns.append(index)
    return nodes, torch.stack(columns, -1)


def grid_mean(
    index: Tensor, nodes: Sequence[Tensor], values: Tensor, joint_numbers: Sequence[int], what: str
) -> Tensor:
    """Average the rows' ``values`` onto the grid of ``nodes`` (every node visited).

    Args:
        index: ``(M, m)`` each row's node per grid axis.
        nodes: ``m`` node vectors ``(q_i,)``.
        values: ``(M, d)`` one vector per row.
        joint_numbers: the robot's (1-based) joint number of each axis, for messages.
        what: what the grid is, for messages (e.g. ``"robot A's grid"``).

    Returns:
        ``(q_1, ..., q_m, d)`` mean of the rows at each node.

    Raises:
        ValueError: naming up to three nodes no row visited, and how many are missing.
    """
    sizes = [int(a.shape[0]) for a in nodes]
    flat = torch.zeros_like(index[:, 0])
    for i, q in enumerate(sizes):
        flat = flat * q + index[:, i]
    total = 1
    for q in sizes:
        total *= q
    counts = torch.bincount(flat, minlength=total)
    missing = torch.nonzero(counts == 0).squeeze(1)
    if missing.numel() > 0:
        shown = []
        for node in missing[:_SHOWN].tolist():
            position = list(_unravel(node, sizes))
            shown.append(
                "("
                + ", ".join(
                    f"joint {j}={nodes[i][c].item():.6g}"
                    for i, (j, c) in enumerate(zip(joint_numbers, position, strict=True))
                )
                + ")"
            )
        raise ValueError(
            f"joints: {what} of {'x'.join(map(str, sizes))} nodes lacks {missing.numel()} "
            f"node(s), e.g. {', '.join(shown)}: missing samples, or rows that do not form a "
            "grid"
        )
    sums = values.new_zeros(total, values.shape[-1]).index_add_(0, flat, values)
    return (sums / counts[:, None].to(values.dtype)).reshape(*sizes, values.shape[-1])


def grid_points(nodes: Sequence[Tensor]) -> Tensor:
    """Every node of the grid of ``nodes`` (``m`` vectors ``(q_i,)``): ``(q_1, ..., q_m, m)``."""
    return torch.stack(torch.meshgrid(*nodes, indexing="ij"), -1)


def _unravel(flat: int, sizes: Sequence[int]) -> tuple[int, ...]:
    out = []
    for q in reversed(sizes):
        out.append(flat % q)
        flat //= q
    return tuple(reversed(out))
