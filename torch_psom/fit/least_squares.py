"""Least squares of reference vectors on the triangular factor of ``[Phi Y]``.

The solution comes from the triangular factor ``F`` of ``[Phi Y]`` (a QR decomposition, as
recursive least squares keeps it): ``F^T F = [Phi Y]^T [Phi Y]``. ``F`` is what online updates
fold new movements into (``F <- qr([sqrt(forget) F; Phi_new Y_new])``), and it gives every
sample's leverage ``h_i`` cheaply, hence the leave-one-out residuals ``e_i / (1 - h_i)`` that
choose the basis and its degree, as scikit-learn's ``RidgeCV`` chooses its ``alpha_``. On an
exact grid with the Lagrange basis of its own nodes the solution is the grid's means: the
paper's interpolating PSOM, computed as such.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from torch_psom.basis import Basis
from torch_psom.fit.checks import check_rank
from torch_psom.fit.precision import LEVERAGE_LIMIT
from torch_psom.grid import Grid, grid_mean

# The most basis functions whose factor (P + d)^2 a model keeps for online updates.
MAX_FACTOR = 1024
# Elements of the largest block one QR step takes.
_QR_ELEMENTS = 2**22


class Solution(NamedTuple):
    """A least-squares fit of reference vectors to samples.

    Attributes:
        weights: ``(P, d)`` the reference vectors.
        factor: ``(P + d, P + d)`` the triangular factor of ``[Phi Y]``, or ``(0, 0)`` above
            ``MAX_FACTOR`` functions (no online updates).
        residuals: ``(M, d)`` what the fit leaves at each sample.
        leverage: ``(M,)`` each sample's leverage (1: the fit interpolates it).
    """

    weights: Tensor
    factor: Tensor
    residuals: Tensor
    leverage: Tensor


def grid_solution(grid: Grid, y: Tensor, P: int) -> Solution:
    """The least squares of the Lagrange basis of an exact grid's own nodes ``y (M, d)``: the
    means of the samples at each node (exact interpolation)."""
    d = y.shape[1]
    counts = grid.counts()
    flat = grid.flat_index()
    means = grid_mean(grid, y).reshape(P, d)
    within = y - means[flat]
    leverage = 1.0 / counts[flat].to(y.dtype)
    factor = y.new_zeros(0, 0)
    if P <= MAX_FACTOR:
        root = counts.to(y.dtype).sqrt()
        factor = y.new_zeros(P + d, P + d)
        factor[:P, :P] = torch.diag(root)
        factor[:P, P:] = root[:, None] * means
        factor[P:, P:] = upper_factor(within)
    return Solution(means, factor, within, leverage)


def design_solution(
    design: Tensor,
    y: Tensor,
    ridge: float,
    bases: Sequence[Basis],
    what: str,
    lacking: Callable[[], str],
) -> Solution:
    """The least squares of ``design (M, P) W = y (M, d)`` over ``bases`` (ridge-regularised),
    its rank checked (:func:`~torch_psom.fit.checks.check_rank`, naming ``what`` and what is
    ``lacking()``)."""
    P = design.shape[1]
    factor = triangular_factor(design, y)
    R, z = ridged(factor, P, ridge)
    check_rank(R, bases, what, lacking)
    weights = torch.linalg.solve_triangular(R, z, upper=True)
    leverage = leverages(R, design)
    within = y - design @ weights
    kept = factor if P <= MAX_FACTOR else y.new_zeros(0, 0)
    return Solution(weights, kept, within, leverage)


def leverages(R: Tensor, design: Tensor) -> Tensor:
    """The leverages ``h_i = ||R^-T phi_i||^2`` ``(M,)`` of samples whose design rows are
    ``design (M, P)``, under the triangular factor ``R (P, P)`` of a fit's design."""
    return torch.linalg.solve_triangular(R.mT, design.mT, upper=False).square().sum(0)


def leave_one_out(residual: Tensor, leverage: Tensor) -> Tensor:
    """Leave-one-out residuals ``(M, d)``: ``e_i / (1 - h_i)``, ``inf`` where ``h_i`` is 1."""
    out = residual / (1 - leverage)[:, None]
    undefined = leverage >= LEVERAGE_LIMIT
    return torch.where(undefined[:, None], torch.full_like(out, math.inf), out)


def triangular_factor(design: Tensor, values: Tensor, previous: Tensor | None = None) -> Tensor:
    """The triangular factor ``(..., P + d, P + d)`` of ``[previous; [design values]]`` for
    ``design (..., M, P)`` and ``values (..., M, d)``, row blocks at a time: ``R`` with
    ``R^T R = [Phi Y]^T [Phi Y]``, which holds everything least squares needs (the normal
    equations, ``Q^T Y`` and the residual) in ``(P + d)^2`` numbers however many rows."""
    columns = design.shape[-1] + values.shape[-1]
    rows = max(1, _QR_ELEMENTS // columns - columns)
    batch = design.shape[:-2]
    factor = design.new_zeros(*batch, 0, columns) if previous is None else previous
    for start in range(0, design.shape[-2], rows):
        block = torch.cat(
            [design[..., start : start + rows, :], values[..., start : start + rows, :]], -1
        )
        factor = upper_factor(torch.cat([factor, block], -2))
    return factor


def upper_factor(A: Tensor) -> Tensor:
    """The ``R`` of ``A = Q R``, padded with zero rows to ``(..., n, n)`` for ``A: (..., M,
    n)``."""
    R = torch.linalg.qr(A, mode="r").R
    n = A.shape[-1]
    if R.shape[-2] < n:
        R = torch.cat([R, R.new_zeros(*A.shape[:-2], n - R.shape[-2], n)], -2)
    return R


def ridged(factor: Tensor, P: int, ridge: float) -> tuple[Tensor, Tensor]:
    """``(R (P, P), z (P, d))`` of the (ridge-regularised) least-squares problem whose factor
    is ``factor (P + d, P + d)``: ``lambda = ridge * mean(diag(Phi^T Phi))``."""
    if ridge > 0.0:
        lam = ridge * factor[:, :P].square().sum(0).mean()
        penalty = torch.cat(
            [lam.sqrt() * torch.eye(P, dtype=factor.dtype, device=factor.device),
             factor.new_zeros(P, factor.shape[1] - P)], 1,
        )  # fmt: skip
        factor = upper_factor(torch.cat([factor[:P], penalty]))
    return factor[:P, :P], factor[:P, P:]


def fold(factor: Tensor, design: Tensor, values: Tensor, forget: float) -> Tensor:
    """The factor of ``[sqrt(forget) F; Phi Y]``: new samples folded into an old factor,
    the old information scaled down by ``forget`` first (``0`` keeps only the new)."""
    return triangular_factor(design, values, forget**0.5 * factor)


def refit(factor: Tensor, bases: Sequence[Basis], ridge: float, what: str, lacking: str) -> Tensor:
    """The reference vectors ``(P, d)`` from a factor over ``bases`` (after :func:`fold`),
    checked as a fit's are: an :class:`~torch_psom.fit.checks.Undetermined` naming ``what``
    (``"robot A's basis"``) and what is ``lacking`` where the information the factor holds
    does not determine them."""
    R, z = ridged(factor, math.prod([b.size for b in bases]), ridge)
    check_rank(R, bases, what, lambda: lacking)
    return torch.linalg.solve_triangular(R, z, upper=True)
