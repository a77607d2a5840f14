"""TensorBoard records of a solve: per-iteration residual statistics and final histograms.

The solver reports each iteration to a callback (:mod:`torch_psom.solve`); :class:`SolveLog`
keeps every target's residual and reached flag per iteration of the first start (5 bytes each),
over all chunks of a solve, and writes the series once the solve is done. Only the writer's
``add_scalar`` and ``add_histogram`` are used: tensorboard is imported by whoever creates the
writer, never here.

Series, under ``tag``:
    ``residual/mean``, ``residual/median``, ``residual/max`` per iteration: the pose-vector
    residual of the first start of every target (targets that stopped keep their last value);
    ``converged_fraction`` per iteration: the share of targets reached (``IKResult.converged``);
    ``final/converged_fraction``, ``final/restarted_fraction``: after all starts;
    histograms ``final/residual_log10`` and, when the true FK is given,
    ``final/position_error_mm`` and ``final/orientation_error_deg``, with their mean and max.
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
    """Collects the residuals of a chunked solve and writes them to a SummaryWriter."""

    def __init__(self) -> None:
        # Per chunk: its size and, per iteration, (residuals (b,) float32, reached (b,) bool).
        self._chunks: list[tuple[int, list[tuple[Tensor, Tensor]]]] = []

    def new_chunk(self, size: int, reached: Callable[[Tensor, Tensor], Tensor]) -> Callback:
        """A solver callback recording the next ``size`` targets at every iteration.

        ``reached(x (b, n), cost (b,)) -> (b,)`` bool is the solve's test of a reached target.
        """
        history: list[tuple[Tensor, Tensor]] = []
        self._chunks.append((size, history))

        def record(state: LMState, iteration: int) -> None:
            history.append(((2 * state.cost).sqrt().float(), reached(state.x, state.cost)))

        return record

    def write(
        self,
        writer: Any,
        tag: str,
        result: IKResult,
        restarted: Tensor,
        judged: tuple[Tensor, Tensor] | None = None,
    ) -> None:
        """Write the series (see the module docstring).

        Args:
            writer: a ``SummaryWriter``.
            tag: prefix of the series.
            result: the solve's :class:`IKResult` (``B`` targets, in chunk order).
            restarted: ``(B,)`` bool, the targets given further starts.
            judged: ``(targets (B, 4, 4), reached (B, 4, 4))``: the true FK of the solutions.
        """
        final = result.residual.float()
        # A chunk that stopped before its first iteration keeps its final state.
        histories = []
        offset = 0
        for size, history in self._chunks:
            rows = slice(offset, offset + size)
            histories.append(history or [(final[rows], result.converged[rows])])
            offset += size
        steps = max(len(h) for h in histories)
        for step in range(steps):
            states = [h[min(step, len(h) - 1)] for h in histories]
            residual = torch.cat([r for r, _ in states])
            converged = torch.cat([c for _, c in states]).float().mean().item()
            writer.add_scalar(f"{tag}/residual/mean", residual.mean().item(), step)
            writer.add_scalar(f"{tag}/residual/median", residual.median().item(), step)
            writer.add_scalar(f"{tag}/residual/max", residual.max().item(), step)
            writer.add_scalar(f"{tag}/converged_fraction", converged, step)
        writer.add_scalar(f"{tag}/final/converged_fraction", result.converged.float().mean().item())
        writer.add_scalar(f"{tag}/final/restarted_fraction", restarted.float().mean().item())
        tiny = torch.finfo(torch.float32).tiny
        writer.add_histogram(f"{tag}/final/residual_log10", final.clamp_min(tiny).log10().cpu())
        if judged is not None:
            targets, reached = judged
            errors = {
                "position_error_mm": position_error_mm(targets, reached),
                "orientation_error_deg": orientation_error_deg(targets, reached),
            }
            for name, error in errors.items():
                writer.add_histogram(f"{tag}/final/{name}", error.float().cpu())
                writer.add_scalar(f"{tag}/final/{name}/mean", error.mean().item())
                writer.add_scalar(f"{tag}/final/{name}/max", error.max().item())
