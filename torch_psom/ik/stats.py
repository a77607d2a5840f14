"""Error statistics: per-movement or per-target errors and their summaries (shared by
:class:`~torch_psom.ik.results.Validation` and the experiments' evaluations)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class Stats:
    """Summary of errors ``(N,)``: mean, standard deviation, median, 95th percentile, max."""

    mean: float
    std: float
    median: float
    p95: float
    max: float

    @classmethod
    def of(cls, values: Tensor) -> Stats:
        """The statistics of ``values: (N,)``, NaN entries (not judged) left out."""
        v = values.double().cpu()
        v = v[~v.isnan()]
        return cls(
            mean=float(v.mean()),
            std=float(v.std()) if v.numel() > 1 else 0.0,
            median=float(v.median()),
            p95=float(torch.quantile(v, 0.95)),
            max=float(v.max()),
        )

    def __str__(self) -> str:
        return (
            f"mean {self.mean:.3g}, std {self.std:.3g}, median {self.median:.3g}, "
            f"p95 {self.p95:.3g}, max {self.max:.3g}"
        )


class Errors:
    """Per-movement or per-target errors, ``position_mm (N,)`` and ``orientation_deg (N,)``,
    and their :class:`Stats`."""

    position_mm: Tensor
    orientation_deg: Tensor

    @property
    def position(self) -> Stats:
        """Statistics of the position errors (mm)."""
        return Stats.of(self.position_mm)

    @property
    def orientation(self) -> Stats:
        """Statistics of the orientation errors (degrees)."""
        return Stats.of(self.orientation_deg)
