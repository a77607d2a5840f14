"""TensorBoard records of a solve: per-solve statistics at a global step, and optionally the
residuals of every solver iteration.

Only the writer's ``add_scalar`` and ``add_histogram`` are used: tensorboard is imported by
whoever creates the writer, never here.

Series, under ``tag``, at the solve's ``global_step`` (so that the solves of a loop line up and
two solves into one writer do not overlap):
    ``converged_fraction``, ``restarted_fraction``, ``status/<name>_fraction`` for every
    :class:`~torch_psom.ik.IKStatus`, ``iterations_mean``;
    histograms ``residual_log10``, ``position_residual_mm`` and ``orientation_residual_deg``
    (against the learned model) and, when the true FK is given, ``position_error_mm`` and
    ``orientation_error_deg`` (against the arm), each with its ``/mean`` and ``/max``.
With a trace (:class:`SolveLog`), per solver iteration of the first start (steps are
iterations): ``trace/residual/mean``, ``median``, ``max`` and ``trace/converged_fraction``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from torch_psom.pose import orientation_error_deg, position_error_mm
from torch_psom.solve import Callback, LMState

if TYPE_CHECKING:
    from torch_psom.ik import IKResult


class SolveLog:
    """Collects the residuals of every iteration of a chunked solve (5 bytes per target and
    iteration) and writes them as a trace."""

    def __init__(self) -> None:
        # Per chunk, per iteration: (residuals (b,) float32, reached (b,) bool).
        self._chunks: list[list[tuple[Tensor, Tensor]]] = []

    def new_chunk(self, reached: Callable[[Tensor, Tensor], Tensor]) -> Callback:
        """A solver callback recording the next chunk's targets at every iteration.

        ``reached(x (b, n), cost (b,)) -> (b,)`` bool is the solve's test of a reached target.
        """
        history: list[tuple[Tensor, Tensor]] = []
        self._chunks.append(history)

        def record(state: LMState, iteration: int) -> None:
            history.append(((2 * state.cost).sqrt().float(), reached(state.x, state.cost)))

        return record

    def write_trace(self, writer: Any, tag: str) -> None:
        """Write the per-iteration series (a chunk that stopped keeps its last values)."""
        histories = [h for h in self._chunks if h]
        steps = max((len(h) for h in histories), default=0)
        for step in range(steps):
            states = [h[min(step, len(h) - 1)] for h in histories]
            residual = torch.cat([r for r, _ in states])
            converged = torch.cat([c for _, c in states]).float().mean().item()
            writer.add_scalar(f"{tag}/trace/residual/mean", residual.mean().item(), step)
            writer.add_scalar(f"{tag}/trace/residual/median", residual.median().item(), step)
            writer.add_scalar(f"{tag}/trace/residual/max", residual.max().item(), step)
            writer.add_scalar(f"{tag}/trace/converged_fraction", converged, step)


def write_solve(
    writer: Any,
    tag: str,
    result: IKResult,
    global_step: int,
    judged: tuple[Tensor, Tensor] | None = None,
) -> None:
    """Write the per-solve series (see the module docstring) at ``global_step``.

    Args:
        writer: a ``SummaryWriter``.
        tag: prefix of the series.
        result: the solve's :class:`~torch_psom.ik.IKResult`, flat ``(B, ...)``.
        global_step: the step of every series.
        judged: ``(targets (B, 4, 4), reached (B, 4, 4))``: the true FK of the solutions.
    """
    from torch_psom.ik import IKStatus

    def scalar(name: str, value: Tensor | float) -> None:
        writer.add_scalar(f"{tag}/{name}", float(value), global_step)

    def histogram(name: str, values: Tensor) -> None:
        writer.add_histogram(f"{tag}/{name}", values.detach().float().cpu(), global_step)
        scalar(f"{name}/mean", values.double().mean())
        scalar(f"{name}/max", values.max())

    scalar("converged_fraction", result.converged.double().mean())
    scalar("restarted_fraction", result.restarted.double().mean())
    for status in IKStatus:
        scalar(f"status/{status.name.lower()}_fraction", (result.status == status).double().mean())
    scalar("iterations_mean", result.iterations.double().mean())
    tiny = torch.finfo(torch.float32).tiny
    writer.add_histogram(
        f"{tag}/residual_log10", result.residual.float().clamp_min(tiny).log10().cpu(), global_step
    )
    histogram("position_residual_mm", result.position_mm)
    histogram("orientation_residual_deg", result.orientation_deg)
    if judged is not None:
        targets, reached = judged
        histogram("position_error_mm", position_error_mm(targets, reached))
        histogram("orientation_error_deg", orientation_error_deg(targets, reached))
