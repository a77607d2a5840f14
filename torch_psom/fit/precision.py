"""The precision a fit's diagnostics are judged with: one policy, in one place, for every limit
that depends on the dtype the quantities were formed in.

A diagnostic (the rank of a design, a sample's leverage, a bad row's residual, the coverage of
a log) compares numbers that rounding has touched: what the data's dtype could represent
decides what it can tell apart. Each limit below is a fixed value that float64 resolves, and
at least a multiple of the dtype's ``eps`` where a coarser dtype cannot.
"""

from __future__ import annotations

import math

import torch

# A basis the movements determine no better than this (smallest over largest pivot of the
# factor) is refused: some joint or region lacks data.
RANK_TOLERANCE = 1e-10
# Residual components below this (metres, unit rotation entries: a micrometre, 0.2
# arcseconds) are below any pose sensor's resolution, no sample's fault.
ROW_FLOOR = 1e-6
# An amplification above this times 1/sqrt(eps) is a direction the log does not determine
# (rounding decides it): 7e5 in float64.
UNDETERMINED = 0.01
# Eigenvalues of a model's range information below this fraction of its largest are a gauge
# (directions that change no output anywhere).
GAUGE = 1e-10


def eps(dtype: torch.dtype) -> float:
    """The machine epsilon of ``dtype``."""
    return torch.finfo(dtype).eps


def rank_tolerance(dtype: torch.dtype) -> float:
    """The smallest pivot ratio of a factor whose design determines its basis, in ``dtype``:
    ``RANK_TOLERANCE`` (float64), at least ``1000 eps`` (1.2e-4 in float32, whose rounding
    leaves pivots of ``eps`` in a rank-deficient design)."""
    return max(RANK_TOLERANCE, 1000 * eps(dtype))


def leverage_limit(dtype: torch.dtype) -> float:
    """The leverage at and above which a sample is interpolated (its leave-one-out residual
    undefined), in ``dtype``: ``1 - 1e-8``, at least ``100 eps`` below 1."""
    return 1 - max(1e-8, 100 * eps(dtype))


def row_floor(dtype: torch.dtype) -> float:
    """The residual scale below which no row is judged far, in ``dtype``: ``ROW_FLOOR``, at
    least ``1000 eps`` (1.2e-4 in float32)."""
    return max(ROW_FLOOR, 1000 * eps(dtype))


def undetermined_amplification(dtype: torch.dtype) -> float:
    """The amplification beyond which a log leaves a direction undetermined, in ``dtype``:
    ``UNDETERMINED / sqrt(eps)``."""
    return UNDETERMINED / math.sqrt(eps(dtype))
