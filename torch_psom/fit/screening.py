"""Bad rows in a log: the movements that disagree with the rest far beyond the noise (a joint
misread, a frame the tracker lost), found one at a time, the farthest first, the fit redone
without each. One mechanism for every fit (a PSOM's least squares, a chain's, an update's).

A row is scored by its studentized residual per component (``e / sqrt(1 - h)``) over the
component's robust scale (1.4826 times the median absolute value, at least
:data:`~torch_psom.fit.precision.ROW_FLOOR`), and named where its norm is more than
``FAR_ROW`` times the median row's.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import NamedTuple, TypeVar

import torch
from torch import Tensor

from torch_psom._checks import warn
from torch_psom.fit.precision import LEVERAGE_LIMIT, ROW_FLOOR

# A sample whose studentized residual is more than this many times the median sample's
# disagrees with the rest far beyond the noise (Gaussian noise leaves at most about 2.2 at
# 512 samples; a smooth error of the basis about 3 to 6).
FAR_ROW = 8.0
# A log's bad rows are few: where more than this share of it stands out, the rows do not
# disagree with the rest, the model does not hold them all (a basis too small for the arm).
FEW_ROWS = 0.1

State = TypeVar("State")


class FarRow(NamedTuple):
    """The sample of a fit that disagrees with the rest farthest beyond ``FAR_ROW``: its score
    (:func:`farthest_row`), its row, and its leave-one-out position residual in mm."""

    score: float
    row: int
    mm: float


def farthest_row(
    residuals: Tensor, leverage: Tensor, position: slice = slice(0, 3), metres: float = 1.0
) -> FarRow | None:
    """The sample of a fit that disagrees with the rest farthest beyond the noise, if any:
    its studentized residual ``e_ij / sqrt(1 - h_i)`` per component over the component's
    robust scale, its norm over the median sample's (at least 1: a residual of the floor)
    above ``FAR_ROW``. Samples the fit interpolates (leverage 1) are not judged.

    Args:
        residuals: ``(M, d)`` what the fit leaves at each sample.
        leverage: ``(M,)`` each sample's leverage.
        position: the components of ``residuals`` that are a position.
        metres: metres per unit of those components (their weight's inverse square root).
    """
    judged = leverage < LEVERAGE_LIMIT
    if int(judged.sum()) < 3:
        return None
    z = residuals / (1 - leverage).clamp_min(0).sqrt()[:, None]
    scale = (1.4826 * z[judged].abs().median(0).values).clamp_min(ROW_FLOOR)
    t = torch.where(judged, (z / scale).norm(dim=-1), 0.0)
    # Over the median sample's, or over a residual of the floor where the fit is exact.
    score = t / t[judged].median().clamp_min(1.0)
    worst = int(score.argmax())
    if float(score[worst]) <= FAR_ROW:
        return None
    h = float(leverage[worst])
    mm = float(residuals[worst, position].norm()) * metres / max(1 - h, 1e-12) * 1000
    return FarRow(float(score[worst]), worst, mm)


def farthest_of(found: Iterable[FarRow | None]) -> FarRow | None:
    """The farthest of the rows several parts of a fit found (:func:`farthest_row` each), or
    None where none did."""
    return max((f for f in found if f is not None), default=None)


def screen(
    count: int,
    fit: Callable[[Tensor, State | None], State],
    farthest: Callable[[State, Tensor], FarRow | None],
    mode: str,
    device: torch.device,
) -> tuple[State, Tensor, list[tuple[int, float]]]:
    """The fit of a log of ``count`` rows with the rows that disagree with the rest far beyond
    the noise left out, one at a time, the farthest first.

    A log's bad rows are few: where more than ``FEW_ROWS`` of it (at least one row) stands out,
    the model does not hold the log (its basis is too small for the arm) and rows are not to
    blame; every row is kept and a warning says so.

    Args:
        count: the rows of the log.
        fit: ``(rows (r,), the fit before or None) -> the fit on those rows``; nothing it is
            given is changed.
        farthest: the row of a fit on ``rows (r,)`` farthest beyond the noise (its position in
            ``rows``; :func:`farthest_row`), or None.
        mode: ``"drop"`` leaves them out (the fit is on the rest), ``"keep"`` names them and
            fits on every row, ``"ignore"`` does not look.
        device: the log's.

    Returns:
        the fit on the rows kept, those rows ``(r,)``, and the rows named, ``(index,
        leave-one-out position residual in mm)`` each.
    """
    check_outliers(mode)
    everyone = torch.arange(count, device=device)
    first = fit(everyone, None)
    state, rows, named = first, everyone, list[tuple[int, float]]()
    most = max(1, int(FEW_ROWS * count))
    while mode != "ignore" and (found := farthest(state, rows)) is not None:
        if len(named) == most:
            warn(
                f"fit: more than {len(named)} of the {count} movements disagree with the rest "
                f"far beyond the median residual (the farthest: {_listed_rows(named[:3])}, ...): "
                "the model does "
                "not hold them (a larger basis may: degree=, or factors over more joints), "
                "not a few bad rows; every movement kept"
            )
            return first, everyone, []
        named.append((int(rows[found.row]), found.mm))
        rows = torch.cat([rows[: found.row], rows[found.row + 1 :]])
        state = fit(rows, state)
    if named:
        if mode == "keep":
            state, rows = first, everyone
        action = (
            "named, kept (outliers='keep')"
            if mode == "keep"
            else "left out and the rest refitted (outliers='keep' keeps them)"
        )
        warn(
            f"fit: movement(s) {_listed_rows(named)} disagree with the rest far beyond the "
            f"noise (each residual over {FAR_ROW:g} times the median movement's): {action}"
        )
    return state, rows, named


def check_outliers(mode: object) -> str:
    """``mode``, what a fit does with rows far beyond the noise: ``"drop"``, ``"keep"`` or
    ``"ignore"`` (else a ``ValueError`` naming ``outliers``)."""
    if mode not in ("drop", "keep", "ignore"):
        raise ValueError(f"outliers: expected 'drop', 'keep' or 'ignore', got {mode!r}")
    return str(mode)


def _listed_rows(named: Sequence[tuple[int, float]]) -> str:
    return ", ".join(f"{i} ({mm:.3g} mm)" for i, mm in named)
