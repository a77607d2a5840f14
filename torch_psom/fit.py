"""Least squares of a PSOM's reference vectors from measured samples, and the choice of basis.

A PSOM ``w(s) = design(s) @ W`` is linear in its reference vectors ``W``, so fitting it to
samples ``(s_i, y_i)`` is least squares: ``min ||Phi W - Y||^2 (+ ridge ||W||^2)`` with the design
``Phi`` evaluated at the measured ``s_i`` (nothing is snapped to a grid). It takes any set of
movements: an exact grid, a grid with repeats or gaps, jittered or scattered movements. On an
exact grid with the Lagrange basis of its own nodes the solution is the grid's means: the
paper's interpolating PSOM, computed as such.

The solution comes from the triangular factor ``F`` of ``[Phi Y]`` (a QR decomposition, as
recursive least squares keeps it): ``F^T F = [Phi Y]^T [Phi Y]``. ``F`` is what online updates
fold new movements into (``F <- qr([sqrt(forget) F; Phi_new Y_new])``), and it gives every
sample's leverage ``h_i`` cheaply, hence the leave-one-out residuals ``e_i / (1 - h_i)`` that
choose the basis and its degree, as scikit-learn's ``RidgeCV`` chooses its ``alpha_``.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, NamedTuple, cast

import torch
from torch import Tensor

from torch_psom._checks import warn
from torch_psom.basis import Basis, FourierBasis, LagrangeBasis, PolynomialBasis, nodes
from torch_psom.coverage import WARN_AMPLIFICATION, coverage
from torch_psom.grid import Grid, find_grid, grid_mean
from torch_psom.psom import PSOM

# The most basis functions a least-squares fit takes (its QR costs M P^2), and the most whose
# factor (P + d)^2 a model keeps for online updates.
MAX_FUNCTIONS = 2048
MAX_FACTOR = 1024
# The degrees the default fit tries, simplest first.
DEGREES = (1, 2, 3)
# The most distinct values of a context axis that a Lagrange basis takes as its nodes.
MAX_CONTEXT_NODES = 8
# A simpler basis is kept unless a later one's leave-one-out error (RMS) is lower than this
# fraction of it, less a nanometre: more functions must pay for themselves.
PREFER = 1.1
NANOMETRE = 1e-9
# A basis the movements determine no better than this (smallest over largest pivot of the
# factor) is refused: some joint or region lacks data. In float32 no better than 1000 eps.
RANK_TOLERANCE = 1e-10


def rank_tolerance(dtype: torch.dtype) -> float:
    """The smallest pivot ratio of a factor whose design determines its basis, in ``dtype``:
    ``RANK_TOLERANCE`` (float64), at least ``1000 eps`` (1.2e-4 in float32, whose rounding
    leaves pivots of ``eps`` in a rank-deficient design)."""
    return max(RANK_TOLERANCE, 1000 * torch.finfo(dtype).eps)


def leverage_limit(dtype: torch.dtype) -> float:
    """The leverage at and above which a sample is interpolated (its leave-one-out residual
    undefined), in ``dtype``: ``1 - 1e-8``, at least ``100 eps`` below 1."""
    return 1 - max(1e-8, 100 * torch.finfo(dtype).eps)


# A sample whose studentized residual is more than this many times the median sample's
# disagrees with the rest far beyond the noise (Gaussian noise leaves at most about 2.2 at
# 512 samples; a smooth error of the basis about 3 to 6); residual components below ROW_FLOOR
# (metres, unit rotation entries: a micrometre, 0.2 arcseconds) are below any pose sensor's
# resolution, no sample's fault.
FAR_ROW = 8.0
ROW_FLOOR = 1e-6
# A log's bad rows are few: where more than this share of it stands out, the rows do not
# disagree with the rest, the model does not hold them all (a basis too small for the arm).
FEW_ROWS = 0.1
# The most functions of a basis whose coverage a fit judges (an eigendecomposition of P x P), and
# the points per axis its range information is measured at.
COVERAGE_FUNCTIONS = 1024
AXIS_SAMPLES = 64
# Elements of the largest block one QR step takes.
_QR_ELEMENTS = 2**22


class Undetermined(ValueError):
    """The movements do not determine a basis: too few of them, too few distinct values of a
    joint, a region of a range without any, or a rank-deficient design (a log along a curve or
    a surface of the joint space). A ``ValueError`` whose message says which."""


@dataclass
class Axis:
    """One input of a PSOM as the fit sees it.

    Attributes:
        kind: ``"revolute"`` (radians), ``"prismatic"`` (metres) or ``"context"`` (the user's
            unit: payload, temperature, ...).
        low, high: the learned range.
        name: for messages, e.g. ``"joint 3"``.
    """

    kind: str
    low: float
    high: float
    name: str


@dataclass
class Candidate:
    """One basis the fit tried.

    Attributes:
        label: e.g. ``"fourier degree 1"``, ``"lagrange 8x8x8 (the grid's nodes)"``.
        functions: ``P``, the number of tensor-product functions.
        loo_rms: RMS over the movements of the weighted leave-one-out residual, in the solve's
            metric (metres for position, scaled by the position weight's square root, and
            rotation entries); ``inf`` where it is undefined (a basis that interpolates).
        loo_position_mm: mean leave-one-out position error (mm); ``nan`` where undefined.
        loo_rotation: mean leave-one-out error of the six rotation entries; ``nan`` likewise.
        note: why the candidate was not usable, if it was not.
    """

    label: str
    functions: int
    loo_rms: float = math.inf
    loo_position_mm: float = math.nan
    loo_rotation: float = math.nan
    note: str = ""


@dataclass
class FitReport:
    """How one PSOM was fitted: the basis chosen from ``candidates`` and why.

    Attributes:
        label: the chosen basis.
        movements: how many movements it was fitted to (updates add theirs, scaled by
            ``forget``).
        ridge: the ridge factor used (relative to the mean of ``diag(Phi^T Phi)``).
        residual_rms: RMS over the movements of the weighted residual the fit leaves (the
            solve's metric): sensor noise, what the basis cannot represent, and rounding.
        candidates: every basis tried, in order of preference.
        source: what the PSOM was fitted to: empty for the measured outputs of its virtual
            robot; for a model learned from the end frame alone, the chain learned (whose
            residual, iterations and judgement the following fields hold), the PSOM then
            being fitted to that chain's own outputs (``candidates``).
        iterations: the chain fit's alternating sweeps and solver iterations (0: a linear fit).
        converged: the chain fit's solver stopped on a tolerance, not its iteration limit.
        amplification: how many times worse the log determines the model over the learned
            ranges than at its movements (:func:`~torch_psom.coverage.coverage`; nan: not
            judged).
        judgement: what the log leaves poorly determined, or what the fit leaves that it
            should not (empty where nothing).
        unknowns, equations: the chain's parameters (beyond its gauge) and the numbers its
            movements gave; 0 for a linear fit, whose are its functions and movements.
        updates: how many updates were folded in since the fit (``movements`` and
            ``residual_rms`` follow them; the candidates' errors are the fit's).
        outliers: the movements (rows of the log, or of the last update's) that disagreed
            with the rest far beyond the noise, left out unless the fit was told to keep them.
        outlier_residuals: their leave-one-out position residuals when found (mm).
    """

    label: str
    movements: float
    ridge: float
    residual_rms: float
    candidates: list[Candidate] = field(default_factory=list)
    source: str = ""
    iterations: int = 0
    converged: bool = True
    amplification: float = math.nan
    judgement: str = ""
    unknowns: int = 0
    equations: int = 0
    updates: int = 0
    outliers: list[int] = field(default_factory=list)
    outlier_residuals: list[float] = field(default_factory=list)

    def name_outliers(self, named: Sequence[tuple[int, float]]) -> None:
        """Record the movements a fit named as far beyond the noise: ``(index, leave-one-out
        position residual in mm)`` each (:func:`leave_out_far_rows`)."""
        self.outliers = [i for i, _ in named]
        self.outlier_residuals = [mm for _, mm in named]

    @property
    def chosen(self) -> Candidate:
        """The candidate that was chosen."""
        return next(c for c in self.candidates if c.label == self.label)

    @property
    def error_estimate(self) -> float:
        """The model's expected RMS error at the movements, in the solve's metric: the fit's
        residual times ``sqrt(P / (M - P))``, the standard error of a least-squares fit of
        ``P`` functions to ``M`` samples (``M - P`` taken as 1 for an interpolating fit, whose
        residual is rounding); for a chain, ``sqrt(unknowns / (equations - unknowns))``."""
        if self.unknowns:
            ratio = self.unknowns / max(self.equations - self.unknowns, 1.0)
        else:
            P = self.chosen.functions
            ratio = P / max(self.movements - P, 1.0)
        return self.residual_rms * math.sqrt(ratio)

    def to_dict(self) -> dict[str, Any]:
        """Plain numbers and strings, for saved models."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FitReport:
        """The report of :meth:`to_dict`."""
        candidates = [Candidate(**c) for c in data["candidates"]]
        known = {f: data[f] for f in cls.__dataclass_fields__ if f in data}
        return cls(**{**known, "candidates": candidates})


@dataclass
class Fitted:
    """A fitted PSOM, its report and its factor.

    Attributes:
        psom: the PSOM.
        report: :class:`FitReport`.
        factor: ``(P + d, P + d)`` the triangular factor of ``[Phi Y]``, or ``(0, 0)`` when
            ``P > MAX_FACTOR`` (no online updates).
        residuals: ``(M, d)`` what the fit leaves at each sample.
        leverage: ``(M,)`` each sample's leverage (1: the fit interpolates it).
    """

    psom: PSOM
    report: FitReport
    factor: Tensor
    residuals: Tensor
    leverage: Tensor


def fit_psom(
    s: Tensor,
    y: Tensor,
    axes: Sequence[Axis],
    *,
    what: str,
    metric: Tensor,
    basis: str | None = None,
    degree: int | Sequence[int] | None = None,
    context_degree: int | Sequence[int] | None = None,
    nodes_: int | Sequence[int] | Sequence[Tensor] | None = None,
    local: int | None = None,
    ridge: float = 0.0,
    tolerance: float = 1e-6,
) -> Fitted:
    """Fit a PSOM ``s -> y`` to samples by least squares, choosing the basis if not given.

    Args:
        s: ``(M, m)`` the measured inputs (joint values, then context values).
        y: ``(M, d)`` the measured outputs (pose vectors).
        axes: ``m`` :class:`Axis` descriptions of the inputs.
        what: the PSOM's name for messages (``"robot A"``).
        metric: ``(d,)`` weights of the output components in the leave-one-out error.
        basis: ``"fourier"`` (trigonometric on revolute joints, polynomial on prismatic joints
            and context), ``"lagrange"``, or ``None`` to choose by leave-one-out error among
            Fourier degrees 1-3 and, on a grid, the Lagrange basis of its nodes.
        degree: the Fourier/polynomial degree of the joint axes, an int or one per joint axis
            (``basis="fourier"``).
        context_degree: the polynomial degree of the context axes (an int, or one per context
            axis); None to choose each by leave-one-out error, from 1 to one less than the
            distinct values of that axis (at most 3). Given, the default fit leaves out the
            grid's Lagrange basis, whose context nodes are the measured values.
        nodes_: Lagrange nodes: ``None`` for the grid's own, an int or one per axis for that
            many Chebyshev nodes over each range, or ``m`` node tensors.
        local: the LPSOM subgrid size for the Lagrange basis (``local`` or ``nodes_`` without
            ``basis`` mean ``basis="lagrange"``, ``degree`` alone ``basis="fourier"``).
        ridge: ``lambda = ridge * mean(diag(Phi^T Phi))``; 0 for plain least squares.
        tolerance: values closer than this are one grid node (finding the grid).

    Raises:
        ValueError: too few or badly placed movements for the basis asked (naming the joints
            or regions that lack data and how many movements the basis needs), or a Lagrange
            basis without nodes on movements that do not form a grid (naming why).
    """
    M = s.shape[0]
    if basis is None and (local is not None or nodes_ is not None):
        basis = "lagrange"  # nodes and subgrids are the Lagrange basis's
    elif basis is None and degree is not None:
        basis = "fourier"  # a degree is the trigonometric (and polynomial) basis's
    names = [a.name for a in axes]
    grid, reason = find_grid(s, tolerance, names, f"{what}'s grid")
    # Each context axis's degree is chosen from the data, up to what its own values determine.
    contexts = [i for i, a in enumerate(axes) if a.kind == "context"]
    context_degrees: list[tuple[int, ...]]
    if context_degree is not None and (not contexts or basis == "lagrange"):
        raise ValueError(
            "context_degree: only for context inputs (fit(..., context=)) with a basis other "
            "than 'lagrange', whose context axes have the measured values as nodes"
        )
    if context_degree is not None:
        context_degrees = [tuple(_per_axis("context_degree", context_degree, len(contexts)))]
    else:
        highest = [min(max(DEGREES), int(s[:, i].unique().numel()) - 1) for i in contexts]
        context_degrees = list(itertools.product(*(range(1, h + 1) for h in highest)))
    options: list[tuple[str, list[int], object]]  # (family, degrees, nodes) per candidate
    if basis is None:
        options = [
            ("fourier", _degrees(axes, d, c), None) for d in DEGREES for c in context_degrees
        ]
        options.sort(key=lambda option: _fourier_size(axes, option[1]))  # simplest first
        if grid is not None and context_degree is None:  # its context nodes are the values
            options.append(("lagrange", [], None))
    elif basis == "fourier":
        if nodes_ is not None or local is not None:
            raise ValueError("nodes, local: only for basis='lagrange'")
        joint = degree if degree is not None else 1
        options = [("fourier", _degrees(axes, joint, c), None) for c in context_degrees]
    elif basis == "lagrange":
        if degree is not None:
            raise ValueError("degree: only for basis='fourier'; the Lagrange basis has nodes")
        options = [("lagrange", [], nodes_)]
    else:
        raise ValueError(f"basis: expected 'fourier', 'lagrange' or None, got {basis!r}")

    tried: list[tuple[Candidate, tuple[PSOM, Tensor, float, Tensor, Tensor] | None]] = []
    errors: list[ValueError] = []
    for family, degrees, given in options:
        if family == "fourier":
            bases = _fourier_bases(axes, degrees, s)
            label = _fourier_label(axes, degrees)
        else:
            if given is None and grid is None:
                raise ValueError(
                    f"joints: {what}'s movements do not form a grid ({reason}); pass nodes=q "
                    "(Chebyshev nodes per joint) for a Lagrange basis, or basis='fourier'"
                )
            bases = _lagrange_bases(axes, given, grid, local, s)
            sizes = "x".join(str(b.size) for b in bases)
            label = f"lagrange {sizes}" + (" (the grid's nodes)" if given is None else "")
            if local is not None:
                label += f", local={local}"
        candidate = Candidate(label, math.prod([b.size for b in bases]))
        closed_form = family == "lagrange" and given is None and grid is not None and grid.exact
        try:
            _check_feasible(s, bases, axes, what, label, closed_form)
            weights, factor, within, leverage = _fit(
                s, y, bases, grid if closed_form else None, ridge, what, label, axes
            )
        except ValueError as error:
            if basis is not None and len(options) == 1:  # the basis asked: say why not
                raise
            candidate.note = str(error)
            errors.append(error)
            tried.append((candidate, None))
            continue
        _score(candidate, _loo(within, leverage), metric)
        psom = PSOM(bases, weights.reshape(*[b.size for b in bases], -1))
        left = (y - psom(s)).square().mul(metric).sum(-1).mean().sqrt()
        tried.append((candidate, (psom, factor, float(left), within, leverage)))

    usable = [(c, fitted) for c, fitted in tried if fitted is not None]
    if not usable:
        raise errors[0]
    best = min(c.loo_rms for c, _ in usable)
    if basis is None and best == math.inf and all(f[0].is_lagrange for _, f in usable):
        # Only the grid's own interpolation fits: nothing is left to judge it by, and no basis
        # that holds a rigid arm exactly.
        raise ValueError(
            f"joints: the default fit of {what} needs at least the degree-1 trigonometric basis "
            f"(exact for a rigid arm) or a basis whose error it can estimate; "
            f"{tried[0][0].note.removeprefix('joints: ')}. Only {usable[0][0].label} fits the "
            f"{M} movements, interpolating every one: pass basis='lagrange' to use it anyway, "
            "or measure more movements"
        )
    # The simplest basis whose error is within reach of the best (any, where none has one).
    chosen, (psom, factor, residual_rms, within, leverage) = next(
        (c, fitted) for c, fitted in usable
        if best == math.inf or c.loo_rms <= PREFER * best + NANOMETRE
    )  # fmt: skip
    _warn_of_gaps(s, axes, what)
    report = FitReport(chosen.label, float(M), ridge, residual_rms, [c for c, _ in tried])
    if grid is None:  # a grid spreads its movements over the ranges by construction
        report.amplification = _judge_coverage(psom, factor, M, axes, what, chosen)
    return Fitted(psom, report, factor, within, leverage)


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


def _judge_coverage(
    psom: PSOM, factor: Tensor, M: int, axes: Sequence[Axis], what: str, chosen: Candidate
) -> float:
    """How many times worse movements that form no grid determine ``psom``'s basis over the
    learned ranges than at the movements (:func:`~torch_psom.coverage.coverage`; ``nan``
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
    robust scale (1.4826 times the median absolute value, at least ``ROW_FLOOR`` and ``1000
    eps`` of the dtype), its norm over the median sample's (at least 1: a residual of that
    floor) above ``FAR_ROW``. Samples the fit interpolates (leverage 1) are not judged.

    Args:
        residuals: ``(M, d)`` what the fit leaves at each sample.
        leverage: ``(M,)`` each sample's leverage.
        position: the components of ``residuals`` that are a position.
        metres: metres per unit of those components (their weight's inverse square root).
    """
    judged = leverage < leverage_limit(residuals.dtype)
    if int(judged.sum()) < 3:
        return None
    z = residuals / (1 - leverage).clamp_min(0).sqrt()[:, None]
    floor = max(ROW_FLOOR, 1000 * torch.finfo(residuals.dtype).eps)  # float32: 1.2e-4
    scale = (1.4826 * z[judged].abs().median(0).values).clamp_min(floor)
    t = torch.where(judged, (z / scale).norm(dim=-1), 0.0)
    # Over the median sample's, or over a residual of ROW_FLOOR where the fit is exact.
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


def leave_out_far_rows(
    count: int,
    farthest: Callable[[Tensor], FarRow | None],
    refit: Callable[[Tensor], object],
    mode: str,
    device: torch.device,
) -> tuple[Tensor, list[tuple[int, float]]]:
    """The rows of a log of ``count`` a fit keeps, and those it names: the rows that disagree
    with the rest far beyond the noise (a joint misread, a frame the tracker lost), found one
    at a time, the farthest first, the fit redone without each.

    A log's bad rows are few: where more than ``FEW_ROWS`` of it (at least one row) stands out,
    the model does not hold the log (its basis is too small for the arm) and rows are not to
    blame; every row is kept and a warning says so.

    Args:
        count: the rows of the log.
        farthest: the row of the current fit on ``rows (r,)`` farthest beyond the noise (its
            position in ``rows``; :func:`farthest_row`), or None.
        refit: fits again on ``rows (r,)``.
        mode: ``"drop"`` leaves them out (the fit is on the rest), ``"keep"`` names them and
            fits on every row, ``"ignore"`` does not look.
        device: the log's.

    Returns:
        the rows kept ``(r,)`` and the rows named, ``(index, leave-one-out position residual
        in mm)`` each; the last ``refit`` (if any) was on the rows kept.
    """
    check_outliers(mode)
    everyone = torch.arange(count, device=device)
    rows, named = everyone, list[tuple[int, float]]()
    most = max(1, int(FEW_ROWS * count))
    while mode != "ignore" and (found := farthest(rows)) is not None:
        if len(named) == most:
            refit(everyone)
            warn(
                f"fit: more than {len(named)} of the {count} movements disagree with the rest "
                f"far beyond the median residual (the farthest: {_listed_rows(named[:3])}, ...): "
                "the model does "
                "not hold them (a larger basis may: degree=, or factors over more joints), "
                "not a few bad rows; every movement kept"
            )
            return everyone, []
        named.append((int(rows[found.row]), found.mm))
        rows = torch.cat([rows[: found.row], rows[found.row + 1 :]])
        refit(rows)
    if named:
        if mode == "keep":
            rows = everyone
            refit(rows)
        action = (
            "named, kept (outliers='keep')"
            if mode == "keep"
            else "left out and the rest refitted (outliers='keep' keeps them)"
        )
        warn(
            f"fit: movement(s) {_listed_rows(named)} disagree with the rest far beyond the "
            f"noise (each residual over {FAR_ROW:g} times the median movement's): {action}"
        )
    return rows, named


def check_outliers(mode: object) -> str:
    """``mode``, what a fit does with rows far beyond the noise: ``"drop"``, ``"keep"`` or
    ``"ignore"`` (else a ``ValueError`` naming ``outliers``)."""
    if mode not in ("drop", "keep", "ignore"):
        raise ValueError(f"outliers: expected 'drop', 'keep' or 'ignore', got {mode!r}")
    return str(mode)


def _listed_rows(named: Sequence[tuple[int, float]]) -> str:
    return ", ".join(f"{i} ({mm:.3g} mm)" for i, mm in named)


def basis_of(
    axes: Sequence[Axis],
    s: Tensor,
    *,
    basis: str | None = None,
    degree: int | Sequence[int] | None = None,
    context_degree: int | Sequence[int] | None = None,
    nodes_: int | Sequence[int] | Sequence[Tensor] | None = None,
    local: int | None = None,
) -> tuple[list[Basis], str]:
    """One basis from the options, chosen by nobody: ``"fourier"`` (the default) of
    ``degree`` (1) on the joints and ``context_degree`` (1) on the context axes, or
    ``"lagrange"`` on ``nodes_`` (counts or node tensors, required) with ``local``; and its
    label. ``s: (M, m)`` gives the dtype and device (and a context axis's measured values, for
    Lagrange nodes along it)."""
    if basis is None and (local is not None or nodes_ is not None):
        basis = "lagrange"
    if basis in (None, "fourier"):
        if nodes_ is not None or local is not None:
            raise ValueError("nodes, local: only for basis='lagrange'")
        contexts = sum(a.kind == "context" for a in axes)
        context = _per_axis(
            "context_degree", 1 if context_degree is None else context_degree, contexts
        )
        degrees = _degrees(axes, 1 if degree is None else degree, context)
        return _fourier_bases(axes, degrees, s), _fourier_label(axes, degrees)
    if basis == "lagrange":
        if degree is not None or context_degree is not None:
            raise ValueError(
                "degree, context_degree: only for basis='fourier'; the Lagrange basis has nodes"
            )
        if nodes_ is None:
            raise ValueError(
                "nodes: a Lagrange basis needs its nodes here (an int or one per joint)"
            )
        bases = _lagrange_bases(axes, nodes_, None, local, s)
        label = "lagrange " + "x".join(str(b.size) for b in bases)
        return bases, label + (f", local={local}" if local is not None else "")
    raise ValueError(f"basis: expected 'fourier', 'lagrange' or None, got {basis!r}")


def refit(factor: Tensor, functions: int, ridge: float, what: str, lacking: str) -> Tensor:
    """The reference vectors ``(P, d)`` from a factor (after :func:`fold`), checked as a fit's
    are: an :class:`Undetermined` naming ``what`` (``"robot A's basis"``) and what is
    ``lacking`` where the information the factor holds does not determine them."""
    R, z = _ridged(factor, functions, ridge)
    _check_rank(R, what, lambda: lacking)
    return torch.linalg.solve_triangular(R, z, upper=True)


def residual_rms(factor: Tensor, weights: Tensor, metric: Tensor, movements: float) -> float:
    """RMS over ``movements`` of the weighted residual ``sqrt(sum_j p_j r_j^2)`` that the
    reference vectors ``weights (P, d)`` leave on the samples a factor ``(P + d, P + d)``
    holds: ``||F [W; -I]||`` per output, the factor standing for its rows."""
    d = weights.shape[1]
    stacked = torch.cat([weights, -torch.eye(d, dtype=weights.dtype, device=weights.device)])
    left = (factor @ stacked).square().sum(0)  # (d,): each output's sum of squares
    return float((left * metric).sum().div(max(movements, 1.0)).sqrt())


def _check_rank(R: Tensor, what: str, lacking: Callable[[], str]) -> None:
    """Raise :class:`Undetermined` where the triangular ``R (P, P)`` of a design is rank
    deficient in its dtype (:func:`rank_tolerance`); ``lacking()`` says what is missing."""
    pivots = R.diagonal().abs()
    ratio = float(pivots.min() / pivots.max()) if float(pivots.max()) > 0 else 0.0
    if not ratio > rank_tolerance(R.dtype):
        raise Undetermined(
            f"joints: the movements do not determine {what} ({R.shape[0]} functions): rank "
            f"deficient (pivot ratio {ratio:.2g}); {lacking()}"
        )


def fold(factor: Tensor, design: Tensor, values: Tensor, forget: float) -> Tensor:
    """The factor of ``[sqrt(forget) F; Phi Y]``: new samples folded into an old factor,
    the old information scaled down by ``forget`` first (``0`` keeps only the new)."""
    return triangular_factor(design, values, forget**0.5 * factor)


# ---------------------------------------------------------------------------- candidates


def _degrees(axes: Sequence[Axis], joint: object, context: Sequence[int]) -> list[int]:
    """The degree of every axis: ``joint`` (an int, or one per joint axis) on the joints,
    ``context`` (one per context axis) on the context axes."""
    joints = [a for a in axes if a.kind != "context"]
    per_joint, per_context = iter(_per_axis("degree", joint, len(joints))), iter(context)
    return [next(per_context) if a.kind == "context" else next(per_joint) for a in axes]


def _fourier_size(axes: Sequence[Axis], degrees: Sequence[int]) -> int:
    """The number of tensor-product functions of trigonometric and polynomial bases."""
    pairs = zip(axes, degrees, strict=True)
    return math.prod([2 * d + 1 if a.kind == "revolute" else d + 1 for a, d in pairs])


def _fourier_bases(axes: Sequence[Axis], degrees: Sequence[int], s: Tensor) -> list[Basis]:
    out: list[Basis] = []
    for axis, d in zip(axes, degrees, strict=True):
        family = FourierBasis if axis.kind == "revolute" else PolynomialBasis
        out.append(family(axis.low, axis.high, d, dtype=s.dtype, device=s.device))
    return out


def _fourier_label(axes: Sequence[Axis], degrees: Sequence[int]) -> str:
    """``"fourier degree 2"``, ``"fourier degree (1, 2)"``, with ``", context degree 1"``."""
    joint = [d for a, d in zip(axes, degrees, strict=True) if a.kind != "context"]
    context = [d for a, d in zip(axes, degrees, strict=True) if a.kind == "context"]
    label = "fourier degree " + _degree_label(joint[0] if len(set(joint)) == 1 else joint)
    if context:
        label += ", context degree " + _degree_label(
            context[0] if len(set(context)) == 1 else context
        )
    return label


def _lagrange_bases(
    axes: Sequence[Axis],
    given: object,
    grid: Grid | None,
    local: int | None,
    s: Tensor,
) -> list[Basis]:
    if given is None and grid is not None:
        points = grid.nodes
    elif (
        isinstance(given, Sequence)
        and not isinstance(given, int)
        and all(isinstance(a, Tensor) for a in given)
    ):
        if len(given) != len(axes):
            raise ValueError(f"nodes: expected {len(axes)} node tensors, got {len(given)}")
        points = [a.to(s) for a in given]
    else:  # counts for the joints; a context axis interpolates between its measured values
        joints = [a for a in axes if a.kind != "context"]
        counts = iter(_per_axis("nodes", given, len(joints), minimum=2))
        points = []
        for i, a in enumerate(axes):
            if a.kind != "context":
                points.append(nodes(a.low, a.high, next(counts), dtype=s.dtype, device=s.device))
                continue
            values = s[:, i].unique()
            if values.numel() > MAX_CONTEXT_NODES:
                raise ValueError(
                    f"nodes: {a.name} takes {values.numel()} distinct values; a Lagrange basis "
                    f"along a context has its measured values as nodes, at most "
                    f"{MAX_CONTEXT_NODES}: use basis='fourier' (polynomial along the context)"
                )
            points.append(values)
    return [LagrangeBasis(a, local) for a in points]


def _per_axis(name: str, value: object, m: int, minimum: int = 1) -> list[int]:
    """An int for every axis, or one int per axis."""
    if isinstance(value, int):
        values: list[object] = [value] * m
    elif isinstance(value, Sequence) and not isinstance(value, str):
        values = list(value)
    else:
        raise TypeError(f"{name}: expected an int or {m} of them, got {type(value).__name__}")
    if len(values) != m or any(
        isinstance(v, bool) or not isinstance(v, int) or v < minimum for v in values
    ):
        raise ValueError(f"{name}: expected an int >= {minimum} or {m} of them, got {value!r}")
    return cast(list[int], values)


def _degree_label(degree: object) -> str:
    if isinstance(degree, int):
        return str(degree)
    return "(" + ", ".join(map(str, degree)) + ")"  # type: ignore[call-overload]


def _check_feasible(
    s: Tensor,
    bases: Sequence[Basis],
    axes: Sequence[Axis],
    what: str,
    label: str,
    closed_form: bool,
) -> None:
    """Raise why the movements ``s`` cannot determine the basis: too few movements, too many
    functions for least squares, too few distinct values of a joint, or a region of a joint's
    range without data."""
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
        distinct = _distinct(values)
        needed = b.size if not isinstance(b, LagrangeBasis) or b.local is None else 2
        if distinct < needed:
            turn = ""
            if isinstance(b, FourierBasis):
                turn = " modulo one turn"
                if distinct < _distinct(s[:, i]):  # two of its values are one angle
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
            span = axis.high - axis.low
            gap_low, gap_high = _widest_gap(s[:, i], axis)
            allowed = 1.5 * span / max(resolution, 1) if not isinstance(b, LagrangeBasis) else None
            if isinstance(b, LagrangeBasis):
                # Its nodes must each have data within half a cell.
                cell = torch.cat([b.nodes.diff(), b.nodes.diff()[-1:]])
                near = (s[:, i, None] - b.nodes).abs().amin(0) <= cell  # (q,)
                if not bool(near.all()):
                    bare = b.nodes[~near][:3].tolist()
                    problems.append(f"{axis.name} has no movement near its node(s) "
                                    f"{', '.join(f'{v:.4g}' for v in bare)}")  # fmt: skip
            elif gap_high - gap_low > allowed:  # type: ignore[operator]
                problems.append(
                    f"{axis.name} has no movement in [{gap_low:.4g}, {gap_high:.4g}] of its "
                    f"range [{axis.low:.4g}, {axis.high:.4g}]"
                )
    if problems:
        raise Undetermined(f"joints: {head}: " + "; ".join(problems))


def _distinct(values: Tensor) -> int:
    """How many distinct values ``(M,)`` holds, to ``1e-9`` of their size."""
    return int((values.sort().values.diff() > 1e-9 * (1 + values.abs().max())).sum()) + 1


def _warn_of_gaps(s: Tensor, axes: Sequence[Axis], what: str) -> None:
    """Warn of a region of an axis's learned range without movements: wider than a quarter of
    the range and than 2.5 times the gap evenly spread values would leave. The fit is
    well-posed, but the model extrapolates there (and magnifies the sensors' noise)."""
    for i, axis in enumerate(axes):
        low, high = _widest_gap(s[:, i], axis)
        span = axis.high - axis.low
        even = span / max(s[:, i].unique().numel() - 1, 1)
        if high - low > max(0.25 * span, 2.5 * even):
            warn(
                f"{what}: {axis.name} has no movement in [{low:.4g}, {high:.4g}] "
                f"({100 * (high - low) / span:.0f} % of its learned range [{axis.low:.4g}, "
                f"{axis.high:.4g}]): the model extrapolates there; add movements or validate "
                "there"
            )


def _widest_gap(values: Tensor, axis: Axis) -> tuple[float, float]:
    """The widest interval of the axis's range without a value of ``values: (M,)``."""
    ends = values.new_tensor([axis.low, axis.high])
    edges = torch.cat([ends[:1], values.clamp(axis.low, axis.high).sort().values, ends[1:]])
    widest = int(edges.diff().argmax())
    return float(edges[widest]), float(edges[widest + 1])


# ---------------------------------------------------------------------------- solving


def _fit(
    s: Tensor,
    y: Tensor,
    bases: list[Basis],
    grid: Grid | None,
    ridge: float,
    what: str,
    label: str,
    axes: Sequence[Axis],
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Weights ``(P, d)``, the factor (or ``(0, 0)``), the residuals ``(M, d)`` and the
    samples' leverages ``(M,)``."""
    P, d = math.prod([b.size for b in bases]), y.shape[1]
    if grid is not None and ridge == 0.0:  # the grid's means: exact interpolation of an exact grid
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
            factor[P:, P:] = _upper(within)
        return means, factor, within, leverage
    template = PSOM(bases, y.new_zeros(*[b.size for b in bases], 1))
    design = template.design(s)  # (M, P)
    factor = triangular_factor(design, y)
    R, z = _ridged(factor, P, ridge)
    _check_rank(R, f"{what}'s basis {label}", lambda: (
        f"some joint or region lacks movements ({_coverage(s, axes)}), or, where each joint "
        "alone covers its range, the joints' combinations do: movements along a curve or a "
        "few (a trajectory, a task) leave a tensor basis undetermined; it needs the joints "
        "varied independently (random movements, a grid)"
    ))  # fmt: skip
    weights = torch.linalg.solve_triangular(R, z, upper=True)
    leverage = leverages(R, design)
    within = y - design @ weights
    return weights, factor if P <= MAX_FACTOR else y.new_zeros(0, 0), within, leverage


def leverages(R: Tensor, design: Tensor) -> Tensor:
    """The leverages ``h_i = ||R^-T phi_i||^2`` ``(M,)`` of samples whose design rows are
    ``design (M, P)``, under the triangular factor ``R (P, P)`` of a fit's design."""
    return torch.linalg.solve_triangular(R.mT, design.mT, upper=False).square().sum(0)


def _loo(residual: Tensor, leverage: Tensor) -> Tensor:
    """Leave-one-out residuals ``(M, d)``: ``e_i / (1 - h_i)``, ``inf`` where ``h_i`` is 1."""
    out = residual / (1 - leverage)[:, None]
    undefined = leverage >= leverage_limit(residual.dtype)
    return torch.where(undefined[:, None], torch.full_like(out, math.inf), out)


def _score(candidate: Candidate, loo: Tensor, metric: Tensor) -> None:
    if not bool(torch.isfinite(loo).all()):
        return
    candidate.loo_rms = float((loo.square() * metric).sum(-1).mean().sqrt())
    candidate.loo_position_mm = float(loo[:, :3].norm(dim=-1).mean() * 1000)
    candidate.loo_rotation = float(loo[:, 3:9].norm(dim=-1).mean())


def _coverage(s: Tensor, axes: Sequence[Axis]) -> str:
    """Per axis its number of distinct values and its widest gap, for messages."""
    parts = []
    for i, axis in enumerate(axes):
        low, high = _widest_gap(s[:, i], axis)
        parts.append(
            f"{axis.name}: {s[:, i].unique().numel()} distinct values, widest gap "
            f"[{low:.4g}, {high:.4g}]"
        )
    return "; ".join(parts)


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
        factor = _upper(torch.cat([factor, block], -2))
    return factor


def _upper(A: Tensor) -> Tensor:
    """The ``R`` of ``A = Q R``, padded with zero rows to ``(..., n, n)`` for ``A: (..., M, n)``."""
    R = torch.linalg.qr(A, mode="r").R
    n = A.shape[-1]
    if R.shape[-2] < n:
        R = torch.cat([R, R.new_zeros(*A.shape[:-2], n - R.shape[-2], n)], -2)
    return R


def _ridged(factor: Tensor, P: int, ridge: float) -> tuple[Tensor, Tensor]:
    """``(R (P, P), z (P, d))`` of the (ridge-regularised) least-squares problem."""
    if ridge > 0.0:
        lam = ridge * factor[:, :P].square().sum(0).mean()
        penalty = torch.cat(
            [lam.sqrt() * torch.eye(P, dtype=factor.dtype, device=factor.device),
             factor.new_zeros(P, factor.shape[1] - P)], 1,
        )  # fmt: skip
        factor = _upper(torch.cat([factor[:P], penalty]))
    return factor[:P, :P], factor[:P, P:]
