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


def lagrange(s: Tensor, nodes: Tensor, derivative: bool = False) -> tuple[Tensor, Tensor | None]:
    """Lagrange basis values (and first derivatives) at points ``s``.

    ``L_i(s) = prod_{j != i} (s - a_j) / (a_i - a_j)``, evaluated as a product over the *other*
    nodes, so nothing is ever divided by ``s - a_j``: the basis is exact on a node (one 1, the
    rest exactly 0) and between nodes. The derivative uses prefix and suffix products of the same
    factors, again without any division by ``s - a_j``.

    Args:
        s: ``(...)`` points.
        nodes: ``(..., q)`` strictly increasing node coordinates, broadcastable against ``s``
            (a shared ``(q,)`` vector, or one per point for local subgrids).
        derivative: also return ``dL_i/ds``.

    Returns:
        ``(values, derivatives)``, each ``(..., q)``; ``derivatives`` is ``None`` unless asked.
    """
    q = nodes.shape[-1]
    eye = torch.eye(q, dtype=torch.bool, device=nodes.device)
    # Denominators prod_{j != i} (a_i - a_j): nonzero for distinct nodes.
    node_diff = nodes[..., :, None] - nodes[..., None, :]  # (..., q, q)
    denom = torch.where(eye, torch.ones_like(node_diff), node_diff).prod(-1)  # (..., q)
    # factors[..., i, j] = s - a_j for j != i, and 1 on the diagonal.
    diff = (s[..., None] - nodes)[..., None, :]  # (..., 1, q)
    factors = torch.where(eye, torch.ones_like(diff), diff)  # (..., q, q)
    values = factors.prod(-1) / denom
    if not derivative:
        return values, None
    # d/ds prod_j f_j = sum_k prod_{j != k} f_j, with prod_{j != k} = prefix_(<k) * suffix_(>k);
    # the k = i term has f_i = 1 (constant) and drops out.
    ones = torch.ones_like(factors[..., :1])
    prefix = torch.cat([ones, factors[..., :-1]], -1).cumprod(-1)  # prod_{j<k} f_j
    suffix = torch.cat([factors[..., 1:], ones], -1).flip(-1).cumprod(-1).flip(-1)  # prod_{j>k}
    leave_one_out = torch.where(eye, torch.zeros_like(prefix), prefix * suffix)
    return values, leave_one_out.sum(-1) / denom
