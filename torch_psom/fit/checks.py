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
from torch_psom.fit.coverage import WARN_AMPLIFICATION
from torch_psom.fit.precision import UNDETERMINED_AMPLIFICATION
from torch_psom.fit.reports import Axis, Candidate
from torch_psom.psom import PSOM

# The most basis functions a least-squares fit takes (its QR costs M P^2).
MAX_FUNCTIONS = 2048
# The points per axis a basis's information over its range is measured at.
AXIS_SAMPLES = 64


class Undetermined(ValueError):
    """The movements do not determine a basis: too few of them, too few distinct values of a
    joint, a region of a range without any, or a rank-deficient design (a log along a curve or
    a surface of the joint space). A ``ValueError`` whose message says which."""


def check_rank(R: Tensor, bases: Sequence[Basis], what: str, lacking: Callable[[], str]) -> None:
    """Raise :class:`Undetermined` where the triangular ``R (P, P)`` of a design over ``bases``
    leaves a direction undetermined: the ratio of its smallest to its largest singular value
    once whitened by the basis's own information over its ranges (:func:`whitened`) below
    ``1 / UNDETERMINED_AMPLIFICATION``. Whitened, a design of movements spread over the
    ranges has singular values near each other whatever the basis's own conditioning (the
    PUMA's degree-1 tensor basis: design condition 6e6 for any movements), so the test judges
    the log, not the basis. ``lacking()`` says what is missing."""
    sigma = torch.linalg.svdvals(whitened(R, bases))
    ratio = float(sigma.min() / sigma.max()) if float(sigma.max()) > 0 else 0.0
    if not ratio > 1 / UNDETERMINED_AMPLIFICATION:
        raise Undetermined(
            f"joints: the movements do not determine {what} ({R.shape[0]} functions): rank "
            f"deficient (whitened singular value ratio {ratio:.2g}); {lacking()}"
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


def axis_grams(bases: Sequence[Basis]) -> list[Tensor]:
    """Per axis ``phi^T phi / S`` ``(q, q)`` of its basis at ``AXIS_SAMPLES`` points spread
    uniformly over its domain, in the bases' dtype (a fit's: float64)."""
    grams = []
    for b in bases:
        t = torch.arange(AXIS_SAMPLES, dtype=b.low.dtype, device=b.low.device)
        points = b.low + (b.high - b.low) * (t + 0.5) / AXIS_SAMPLES
        design = PSOM([b], points.new_zeros(b.size, 1)).design(points[:, None])
        grams.append(design.mT @ design / AXIS_SAMPLES)
    return grams


def range_information(bases: Sequence[Basis]) -> Tensor:
    """``(P, P)``: ``Phi^T Phi / S`` of points spread uniformly over the bases' domains, the
    Kronecker product of each axis's (the design is row-major over the axes)."""
    return functools.reduce(torch.kron, axis_grams(bases))


def whitened(R: Tensor, bases: Sequence[Basis]) -> Tensor:
    """``R (P, P)``, a factor of a design over ``bases``, in the basis orthonormal over their
    domains: ``R K`` with ``K = (x)_i L_i^-T``, ``L_i L_i^T`` each axis's
    information (:func:`axis_grams`), applied axis by axis (``K`` is never formed). For movements
    spread uniformly over the ranges ``(R K)^T (R K) / M`` is about the identity."""
    sizes = [b.size for b in bases]
    out = R.reshape(R.shape[0], *sizes)
    for i, gram in enumerate(axis_grams(bases)):
        L = torch.linalg.cholesky(gram)
        eye = torch.eye(sizes[i], dtype=L.dtype, device=L.device)
        T = torch.linalg.solve_triangular(L, eye, upper=False).mT
        out = torch.movedim(torch.tensordot(out, T, dims=([i + 1], [0])), -1, i + 1)
    return out.reshape(R.shape)


def amplification(R: Tensor, movements: float, bases: Sequence[Basis]) -> float:
    """How many times worse the log whose design factor over ``bases`` is ``R (P, P)`` (of
    ``movements`` rows) determines them over their domains than at its movements:
    ``sqrt(M) / sigma_min`` of :func:`whitened` ``R`` (the coverage's amplification, for a
    basis without gauge); ``inf`` where a direction is undetermined."""
    least = float(torch.linalg.svdvals(whitened(R, bases)).min())
    return math.sqrt(movements) / least if least > 0 else math.inf


def judge_coverage(
    factor: Tensor,
    M: int,
    bases: Sequence[Basis],
    axes: Sequence[Axis],
    what: str,
    chosen: Candidate,
) -> float:
    """How many times worse movements that form no grid determine the basis over the learned
    ranges than at the movements (:func:`amplification`; ``nan`` where the fit keeps no
    factor), warned about above ``WARN_AMPLIFICATION``: a log along curves or tasks, whose
    leave-one-out error holds near its movements only, or too few movements for the basis
    (uniform movements as many as the log's are judged too, to tell which)."""
    P = chosen.functions
    if factor.numel() == 0:
        return math.nan
    seen = amplification(factor[:P, :P], M, bases)
    if seen > WARN_AMPLIFICATION:
        uniform = uniform_amplification(M, bases, axes)
        if seen <= 2 * uniform:
            why = (
                f"too few movements for the basis: {M} movements for {P} functions (as many "
                f"uniform random movements give {uniform:.3g}); its leave-one-out error "
                f"({chosen.loo_position_mm:.3g} mm) holds near the movements, not between them; "
                "measure more movements, or use a smaller basis (degree=1, fewer nodes)"
            )
        else:
            why = (
                "they lie along curves or tasks, not spread over the ranges (as many uniform "
                f"random movements give {uniform:.3g}): its leave-one-out error "
                f"({chosen.loo_position_mm:.3g} mm) holds near the movements, not between them; "
                "validate over the ranges, add movements away from the log's paths, or learn "
                "the arm as a chain of its joints (CompositeIK.fit(joints, F))"
            )
        warn(
            f"fit: the {M} movements determine {what}'s basis {chosen.label} {seen:.3g} times "
            f"worse over its learned ranges than at the movements: {why}"
        )
    return seen


def uniform_amplification(M: int, bases: Sequence[Basis], axes: Sequence[Axis]) -> float:
    """The :func:`amplification` of ``M`` movements drawn uniformly over the axes' ranges
    (a fixed seed): what a log of as many movements spread over the ranges gives."""
    generator = torch.Generator().manual_seed(2)
    like = bases[0].low
    low = torch.tensor([a.low for a in axes], dtype=like.dtype)
    high = torch.tensor([a.high for a in axes], dtype=like.dtype)
    points = low + (high - low) * torch.rand(M, len(axes), generator=generator, dtype=low.dtype)
    design = PSOM(bases, like.new_zeros(*[b.size for b in bases], 1)).design(points.to(like))
    return amplification(torch.linalg.qr(design, mode="r").R, M, bases)
