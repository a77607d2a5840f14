"""One-dimensional Lagrange bases on arbitrary nodes, and node layouts.

A PSOM's basis functions are tensor products of the 1-D Lagrange polynomials of each grid axis
(Walter & Ritter). This module holds the 1-D part: node layouts and the values and first
derivatives of the basis at a batch of points.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor

Layout = Literal["uniform", "chebyshev"]
LAYOUTS: tuple[str, ...] = ("uniform", "chebyshev")


def nodes(
    low: float,
    high: float,
    q: int,
    layout: Layout = "uniform",
    *,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> Tensor:
    """Return ``q`` node coordinates on ``[low, high]``, ends included: ``(q,)``.

    Args:
        low, high: the interval, ``low < high``.
        q: number of nodes, ``q >= 2``.
        layout: ``"uniform"``: equally spaced, as in the paper. ``"chebyshev"``: the
            Chebyshev–Lobatto points ``(low + high)/2 - (high - low)/2 * cos(pi j / (q - 1))``,
            the extrema of the Chebyshev polynomial T_(q-1). This family keeps both interval ends
            (a movement plan must visit the range borders, where IK solutions often lie) and its
            Lebesgue constant grows only logarithmically in ``q``, so high-degree interpolation
            amplifies measurement noise far less than on equally spaced nodes.
    """
    if isinstance(q, bool) or not isinstance(q, int):
        raise TypeError(f"q: expected an int, got {type(q).__name__}")
    if q < 2:
        raise ValueError(f"q: expected at least 2 nodes, got {q}")
    if not (math.isfinite(low) and math.isfinite(high)) or not low < high:
        raise ValueError(f"low, high: expected finite low < high, got low={low}, high={high}")
    j = torch.arange(q, dtype=dtype, device=device)
    if layout == "uniform":
        t = j / (q - 1)
    elif layout == "chebyshev":
        t = (1.0 - torch.cos(math.pi * j / (q - 1))) / 2.0
        t[0], t[-1] = 0.0, 1.0  # exact ends, free of cos rounding
    else:
        raise ValueError(f"layout: expected one of {LAYOUTS}, got {layout!r}")
    return low + (high - low) * t


def _leave_one_out(diff: Tensor) -> Tensor:
    """``prod_{j != i} diff_j`` for each ``i`` of ``diff: (..., q)``: prefix times suffix
    products (two cumulative products), ``O(q)`` and division-free."""
    ones = torch.ones_like(diff[..., :1])
    prefix = torch.cat([ones, diff[..., :-1]], -1).cumprod(-1)  # prod_{j < i}
    suffix = torch.cat([diff[..., 1:], ones], -1).flip(-1).cumprod(-1).flip(-1)  # prod_{j > i}
    return prefix * suffix


def lagrange(s: Tensor, nodes: Tensor, derivative: bool = False) -> tuple[Tensor, Tensor | None]:
    """Lagrange basis values (and first derivatives) at points ``s``.

    ``L_i(s) = prod_{j != i} (s - a_j) / (a_i - a_j)``. Numerator and denominator are the same
    prefix-times-suffix products, at ``s`` and at ``a_i``, so nothing is ever divided by
    ``s - a_j`` and the basis is exact on a node (the same operations give one 1, the rest are
    exactly 0). The derivatives are ``L'(s) = L(s) D`` with the differentiation matrix
    ``D_ki = L_i'(a_k)``: ``L_i'`` has degree ``q - 2`` and is reproduced exactly by its values at
    the nodes. ``O(q)`` per point plus one ``q x q`` product.

    Args:
        s: ``(...)`` points.
        nodes: ``(..., q)`` strictly increasing node coordinates, broadcastable against ``s``
            (a shared ``(q,)`` vector, or one per point for local subgrids).
        derivative: also return ``dL_i/ds``.

    Returns:
        ``(values, derivatives)``, each ``(..., q)``; ``derivatives`` is ``None`` unless asked.
    """
    gaps = nodes[..., :, None] - nodes[..., None, :]  # (..., q, q): a_k - a_i
    # Denominators prod_{j != i} (a_i - a_j), as the numerators' products taken at s = a_i.
    denom = _leave_one_out(gaps).diagonal(dim1=-2, dim2=-1)  # (..., q)
    values = _leave_one_out(s[..., None] - nodes) / denom
    if not derivative:
        return values, None
    q = nodes.shape[-1]
    eye = torch.eye(q, dtype=torch.bool, device=nodes.device)
    safe = torch.where(eye, torch.ones_like(gaps), gaps)
    # D_ki = denom_k / (denom_i (a_k - a_i)) off the diagonal, D_kk = sum_{j != k} 1/(a_k - a_j).
    off = denom[..., :, None] / (denom[..., None, :] * safe)
    diagonal = torch.where(eye, torch.zeros_like(gaps), 1 / safe).sum(-1)
    D = torch.where(eye, torch.diag_embed(diagonal), off)  # (..., q, q)
    return values, (values[..., None, :] @ D)[..., 0, :]
