"""The checks of a log against a basis: whether the movements can determine it (enough of them,
enough distinct values per joint, no region of a range without data, a design of full rank),
where the model extrapolates (gaps, warned about), and how much worse a log that forms no grid
determines the basis over the learned ranges than at its movements (the coverage, warned about
above :data:`~torch_psom.fit.coverage.WARN_AMPLIFICATION`)."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from torch_psom._checks import warn
from torch_psom.basis import Basis, FourierBasis, LagrangeBasis
from torch_psom.fit.coverage import WARN_AMPLIFICATION, coverage
from torch_psom.fit.precision import rank_tolerance
from torch_psom.fit.reports import Axis, Candidate
from torch_psom.psom import PSOM

# The most basis functions a least-squares fit takes (its QR costs M P^2).
MAX_FUNCTIONS = 2048
# The most functions of a basis whose coverage a fit judges (an eigendecomposition of P x P), and
# the points per axis its range information is measured at.
COVERAGE_FUNCTIONS = 1024
AXIS_SAMPLES = 64


class Undetermined(ValueError):
    """The movements do not determine a basis: too few of them, too few distinct values of a
    joint, a region of a range without any, or a rank-deficient design (a log along a curve or
    a surface of the joint space). A ``ValueError`` whose message says which."""


def check_rank(R: Tensor, what: str, lacking: Callable[[], str]) -> None:
    """Raise :class:`Undetermined` where the triangular ``R (P, P)`` of a design is rank
    deficient in its dtype (:func:`~torch_psom.fit.precision.rank_tolerance`); ``lacking()``
    says what is missing."""
    pivots = R.diagonal().abs()
    ratio = float(pivots.min() / pivots.max()) if float(pivots.max()) > 0 else 0.0
    if not ratio > rank_tolerance(R.dtype):
        raise Undetermined(
            f"joints: the movements do not determine {what} ({R.shape[0]} functions): rank "
            f"deficient (pivot ratio {ratio:.2g}); {lacking()}"
        )


def check_feasible(
    s: Tensor,
    bases: Sequence[Basis],
    axes: Sequence[Axis],
    what: str,
    label: str,
    closed_form: bool,
) -> None:
    """Raise why the movements ``s (M, m)`` cannot determine the basis: too few movements, too
    many functions for least squares (unless ``closed_form``: a grid's means), too few
    distinct values of a joint, or a region of a joint's range without data."""
    M = s.shape[0]
    P = math.prod([b.size for b in bases])
    head = f"{what}'s basis {label} ({P} functions)"
    if P > M:
        raise Undetermined(f"joints: {head} needs at least {P} movements, got {M}")
    if P > MAX_FUNCTIONS and not closed_form:
        raise ValueError(
            f"joints: {head} has more functions than least squares takes ({MAX_FUNCTIONS}); "
            "use fewer nodes or a lower degree"
        )
    problems = []
    for i, (b, axis) in enumerate(zip(bases, axes, strict=True)):
        values = s[:, i]
        if isinstance(b, FourierBasis):  # the pose repeats every turn
            values = torch.remainder(values - axis.low, 2 * math.pi)
        distinct = count_distinct(values)
        needed = b.size if not isinstance(b, LagrangeBasis) or b.local is None else 2
        if distinct < needed:
            turn = ""
            if isinstance(b, FourierBasis):
                turn = " modulo one turn"
                if distinct < count_distinct(s[:, i]):  # two of its values are one angle
                    ends = s[:, i].amin(), s[:, i].amax()
                    turn += (f" ({float(ends[0]):.4g} and {float(ends[1]):.4g} are one angle, a "
                             "full turn apart: over a full turn plan q distinct angles, as "
                             "plan.paired_grid does)")  # fmt: skip
            problems.append(f"{axis.name} takes {distinct} distinct value(s){turn}, its basis "
                            f"needs {needed}")  # fmt: skip
            continue
        # Bases finer than degree 1 must see every part of the range they model.
        resolution = b.size - 1 if not isinstance(b, LagrangeBasis) else b.window - 1
        if resolution >= 2 or isinstance(b, LagrangeBasis):
            if isinstance(b, LagrangeBasis):
                # Its nodes must each have data within half a cell.
                cell = torch.cat([b.nodes.diff(), b.nodes.diff()[-1:]])
                near = (s[:, i, None] - b.nodes).abs().amin(0) <= cell  # (q,)
                if not bool(near.all()):
                    bare = b.nodes[~near][:3].tolist()
                    problems.append(f"{axis.name} has no movement near its node(s) "
                                    f"{', '.join(f'{v:.4g}' for v in bare)}")  # fmt: skip
                continue
            gap_low, gap_high = widest_gap(s[:, i], axis)
            if gap_high - gap_low > 1.5 * (axis.high - axis.low) / resolution:
                problems.append(
                    f"{axis.name} has no movement in [{gap_low:.4g}, {gap_high:.4g}] of its "
                    f"range [{axis.low:.4g}, {axis.high:.4g}]"
                )
    if problems:
        raise Undetermined(f"joints: {head}: " + "; ".join(problems))


def count_distinct(values: Tensor) -> int:
    """How many distinct values ``(M,)`` holds, to ``1e-9`` of their size."""
    return int((values.sort().values.diff() > 1e-9 * (1 + values.abs().max())).sum()) + 1


def warn_of_gaps(s: Tensor, axes: Sequence[Axis], what: str) -> None:
    """Warn of a region of an axis's learned range without movements: wider than a quarter of
    the range and than 2.5 times the gap evenly spread values would leave. The fit is
    well-posed, but the model extrapolates there (and magnifies the sensors' noise)."""
    for i, axis in enumerate(axes):
        low, high = widest_gap(s[:, i], axis)
        span = axis.high - axis.low
        even = span / max(s[:, i].unique().numel() - 1, 1)
        if high - low > max(0.25 * span, 2.5 * even):
            warn(
                f"{what}: {axis.name} has no movement in [{low:.4g}, {high:.4g}] "
                f"({100 * (high - low) / span:.0f} % of its learned range [{axis.low:.4g}, "
                f"{axis.high:.4g}]): the model extrapolates there; add movements or validate "
                "there"
            )


def widest_gap(values: Tensor, axis: Axis) -> tuple[float, float]:
    """The widest interval of the axis's range without a value of ``values: (M,)``."""
    ends = values.new_tensor([axis.low, axis.high])
    edges = torch.cat([ends[:1], values.clamp(axis.low, axis.high).sort().values, ends[1:]])
    widest = int(edges.diff().argmax())
    return float(edges[widest]), float(edges[widest + 1])


def describe_coverage(s: Tensor, axes: Sequence[Axis]) -> str:
    """Per axis its number of distinct values and its widest gap, for messages."""
    parts = []
    for i, axis in enumerate(axes):
        low, high = widest_gap(s[:, i], axis)
        parts.append(
            f"{axis.name}: {s[:, i].unique().numel()} distinct values, widest gap "
            f"[{low:.4g}, {high:.4g}]"
        )
    return "; ".join(parts)


def range_information(bases: Sequence[Basis], axes: Sequence[Axis], like: Tensor) -> Tensor:
    """``(P, P)``: ``Phi^T Phi / S`` of points spread uniformly over the axes' ranges, the
    Kronecker product of each axis's (the design is row-major over the axes), in the dtype and
    on the device of ``like``."""
    grams = []
    for b, axis in zip(bases, axes, strict=True):
        t = torch.arange(AXIS_SAMPLES, dtype=like.dtype, device=like.device)
        points = axis.low + (axis.high - axis.low) * (t + 0.5) / AXIS_SAMPLES
        design = PSOM([b], like.new_zeros(b.size, 1)).design(points[:, None])
        grams.append(design.mT @ design / AXIS_SAMPLES)
    return functools.reduce(torch.kron, grams)


def judge_coverage(
    psom: PSOM, factor: Tensor, M: int, axes: Sequence[Axis], what: str, chosen: Candidate
) -> float:
    """How many times worse movements that form no grid determine ``psom``'s basis over the
    learned ranges than at the movements (:func:`~torch_psom.fit.coverage.coverage`; ``nan``
    where the fit keeps no factor or the basis has more than ``COVERAGE_FUNCTIONS``), warned
    about above ``WARN_AMPLIFICATION``: a log along curves or tasks, whose leave-one-out error
    holds near its movements only."""
    P = chosen.functions
    if factor.numel() == 0 or P > COVERAGE_FUNCTIONS:
        return math.nan
    R = factor[:P, :P]
    seen = coverage(R.mT @ R / M, range_information(psom.axes, axes, R))
    if seen.amplification > WARN_AMPLIFICATION:
        warn(
            f"fit: the {M} movements determine {what}'s basis {chosen.label} "
            f"{seen.amplification:.3g} times worse over its learned ranges than at the "
            "movements (they lie along curves or tasks, not spread over the ranges): its "
            f"leave-one-out error ({chosen.loo_position_mm:.3g} mm) holds near the movements, "
            "not between them; validate over the ranges, add movements away from the log's "
            "paths, or learn the arm as a chain of its joints (CompositeIK.fit(joints, F))"
        )
    return seen.amplification
