"""Any leading batch dims, handled once: flatten to ``(N, ...)`` and restore afterwards."""

from __future__ import annotations

from torch import Tensor


def flatten_batch(x: Tensor, event_ndim: int) -> tuple[Tensor, tuple[int, ...]]:
    """``(..., *event)`` -> ``(N, *event)`` and the leading shape ``...``."""
    batch_shape = tuple(x.shape[: x.ndim - event_ndim])
    return x.reshape(-1, *x.shape[x.ndim - event_ndim :]), batch_shape


def unflatten_batch(x: Tensor, batch_shape: tuple[int, ...]) -> Tensor:
    """``(N, *event)`` -> ``(*batch_shape, *event)``."""
    if not batch_shape:  # one, unbatched: its row (a third of reshape's cost at batch 1)
        return x[0]
    return x.reshape((*batch_shape, *x.shape[1:]))
