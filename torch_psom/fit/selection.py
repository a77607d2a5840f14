"""The fit of one PSOM from samples, its basis chosen from the data.

The default fit tries the trigonometric basis of degrees 1-3 (polynomial along prismatic joints
and context axes, each context degree chosen too) and, where the samples form a grid, the
Lagrange basis of its nodes (the paper's PSOM); it keeps the simplest whose leave-one-out error
is within ``PREFER`` of the best, and reports every candidate (:class:`~torch_psom.fit.reports.
FitReport`).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import replace

from torch import Tensor

from torch_psom.basis import Basis
from torch_psom.fit.bases import (
    BasisOptions,
    axis_degrees,
    fourier_bases,
    fourier_label,
    fourier_size,
    lagrange_bases,
    lagrange_label,
    per_axis,
)
from torch_psom.fit.checks import (
    check_feasible,
    describe_coverage,
    judge_coverage,
    warn_of_gaps,
)
from torch_psom.fit.least_squares import (
    Solution,
    design_solution,
    grid_solution,
    leave_one_out,
)
from torch_psom.fit.reports import Axis, Candidate, FitReport, Fitted
from torch_psom.grid import Grid, find_grid
from torch_psom.psom import PSOM

# The degrees the default fit tries, simplest first.
DEGREES = (1, 2, 3)
# A simpler basis is kept unless a later one's leave-one-out error (RMS) is lower than this
# fraction of it, less a nanometre: more functions must pay for themselves.
PREFER = 1.1
NANOMETRE = 1e-9
# The options of a fit told nothing: the basis chosen from the data.
DEFAULT = BasisOptions()

# A candidate basis: its family, the degree of every axis (fourier) and its nodes (lagrange).
Option = tuple[str, list[int], object]


def fit_psom(
    s: Tensor,
    y: Tensor,
    axes: Sequence[Axis],
    *,
    what: str,
    metric: Tensor,
    options: BasisOptions = DEFAULT,
    ridge: float = 0.0,
    tolerance: float = 1e-6,
    again: Fitted | None = None,
) -> Fitted:
    """Fit a PSOM ``s -> y`` to samples by least squares, choosing the basis if not given.

    Args:
        s: ``(M, m)`` the measured inputs (joint values, then context values).
        y: ``(M, d)`` the measured outputs (pose vectors).
        axes: ``m`` :class:`~torch_psom.fit.reports.Axis` descriptions of the inputs.
        what: the PSOM's name for messages (``"robot A"``).
        metric: ``(d,)`` weights of the output components in the leave-one-out error.
        options: the basis (:class:`~torch_psom.fit.bases.BasisOptions`): ``family=None``
            chooses by leave-one-out error among Fourier degrees 1-3 and, on a grid, the
            Lagrange basis of its nodes; ``"fourier"`` of ``degree`` (1); ``"lagrange"`` on
            ``nodes`` (None: the grid's own; an int or one per axis: Chebyshev nodes over each
            range; or ``m`` node tensors) with ``local`` (the LPSOM subgrid). The context
            axes' degree (``context_degree``) is chosen by leave-one-out error, from 1 to one
            less than the distinct values of that axis (at most 3), unless given; given, the
            default fit leaves out the grid's Lagrange basis, whose context nodes are the
            measured values.
        ridge: ``lambda = ridge * mean(diag(Phi^T Phi))``; 0 for plain least squares.
        tolerance: values closer than this are one grid node (finding the grid).
        again: the fit of a log these samples are part of (a bad row left out): its chosen
            basis is fitted again, not chosen again (the other candidates' errors stay its).

    Raises:
        ValueError: too few or badly placed movements for the basis asked (naming the joints
            or regions that lack data and how many movements the basis needs), or a Lagrange
            basis without nodes on movements that do not form a grid (naming why).
    """
    M = s.shape[0]
    if again is not None:
        return _refitted(s, y, axes, what, metric, ridge, again)
    grid, reason = find_grid(s, tolerance, [a.name for a in axes], f"{what}'s grid")
    tried: list[tuple[Candidate, tuple[PSOM, Solution, float] | None]] = []
    errors: list[ValueError] = []
    candidates = _options(axes, s, options, grid)
    for family, degrees, given in candidates:
        if family == "fourier":
            bases = fourier_bases(axes, degrees, s)
            label = fourier_label(axes, degrees)
        else:
            if given is None and grid is None:
                raise ValueError(
                    f"joints: {what}'s movements do not form a grid ({reason}); pass nodes=q "
                    "(Chebyshev nodes per joint) for a Lagrange basis, or basis='fourier'"
                )
            bases = lagrange_bases(axes, given, None if grid is None else grid.nodes,
                                   options.local, s)  # fmt: skip
            label = lagrange_label(bases, given is None, options.local)
        candidate = Candidate(label, math.prod([b.size for b in bases]))
        closed_form = family == "lagrange" and given is None and grid is not None and grid.exact
        try:
            check_feasible(s, bases, axes, what, label, closed_form)
            solution = _solve(s, y, bases, grid if closed_form else None, ridge, what, label, axes)
        except ValueError as error:
            if options.family is not None and len(candidates) == 1:  # the basis asked: say why
                raise
            errors.append(error)
            tried.append((Candidate(label, candidate.functions, note=str(error)), None))
            continue
        candidate = _scored(candidate, leave_one_out(solution.residuals, solution.leverage),
                            metric)  # fmt: skip
        psom = PSOM(bases, solution.weights.reshape(*[b.size for b in bases], -1))
        left = (y - psom(s)).square().mul(metric).sum(-1).mean().sqrt()
        tried.append((candidate, (psom, solution, float(left))))

    usable = [(c, fitted) for c, fitted in tried if fitted is not None]
    if not usable:
        raise errors[0]
    best = min(c.loo_rms for c, _ in usable)
    if options.family is None and best == math.inf and all(f[0].is_lagrange for _, f in usable):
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
    chosen, (psom, solution, residual_rms) = next(
        (c, fitted) for c, fitted in usable
        if best == math.inf or c.loo_rms <= PREFER * best + NANOMETRE
    )  # fmt: skip
    warn_of_gaps(s, axes, what)
    amplification = math.nan
    if grid is None:  # a grid spreads its movements over the ranges by construction
        amplification = judge_coverage(solution.factor, M, psom.axes, axes, what, chosen)
    d = y.shape[1]
    report = FitReport(
        chosen.label, float(M), ridge, residual_rms, tuple(c for c, _ in tried),
        amplification=amplification, unknowns=chosen.functions * d, equations=M * d,
    )  # fmt: skip
    return Fitted(psom, report, solution.factor, solution.residuals, solution.leverage)


def _refitted(
    s: Tensor,
    y: Tensor,
    axes: Sequence[Axis],
    what: str,
    metric: Tensor,
    ridge: float,
    again: Fitted,
) -> Fitted:
    """:func:`fit_psom` of ``s (M, m) -> y (M, d)`` on the basis ``again`` chose."""
    bases, label = list(again.psom.axes), again.report.label
    check_feasible(s, bases, axes, what, label, False)
    solution = _solve(s, y, bases, None, ridge, what, label, axes)
    scored = _scored(again.report.chosen, leave_one_out(solution.residuals, solution.leverage),
                     metric)  # fmt: skip
    psom = PSOM(bases, solution.weights.reshape(*[b.size for b in bases], -1))
    left = float((y - psom(s)).square().mul(metric).sum(-1).mean().sqrt())
    M, d = y.shape
    report = replace(
        again.report,
        movements=float(M),
        residual_rms=left,
        candidates=tuple(scored if c.label == label else c for c in again.report.candidates),
        equations=M * d,
    )
    return Fitted(psom, report, solution.factor, solution.residuals, solution.leverage)


def _options(
    axes: Sequence[Axis], s: Tensor, options: BasisOptions, grid: Grid | None
) -> list[Option]:
    """The candidate bases of a fit, in order of preference."""
    contexts = [i for i, a in enumerate(axes) if a.kind == "context"]
    if options.context_degree is not None and not contexts:
        raise ValueError(
            "context_degree: only for context inputs (fit(..., context=)) with a basis other "
            "than 'lagrange', whose context axes have the measured values as nodes"
        )
    # Each context axis's degree is chosen from the data, up to what its own values determine.
    context_degrees: list[tuple[int, ...]]
    if options.context_degree is not None:
        context_degrees = [tuple(per_axis("context_degree", options.context_degree, len(contexts)))]
    else:
        highest = [min(max(DEGREES), int(s[:, i].unique().numel()) - 1) for i in contexts]
        context_degrees = list(itertools.product(*(range(1, h + 1) for h in highest)))
    if options.family == "lagrange":
        return [("lagrange", [], options.nodes)]
    if options.family == "fourier":
        joint = options.degree if options.degree is not None else 1
        return [("fourier", axis_degrees(axes, joint, c), None) for c in context_degrees]
    chosen: list[Option] = [
        ("fourier", axis_degrees(axes, d, c), None) for d in DEGREES for c in context_degrees
    ]
    chosen.sort(key=lambda option: fourier_size(axes, option[1]))  # simplest first
    if grid is not None and options.context_degree is None:  # its context nodes are the values
        chosen.append(("lagrange", [], None))
    return chosen


def _solve(
    s: Tensor,
    y: Tensor,
    bases: list[Basis],
    grid: Grid | None,
    ridge: float,
    what: str,
    label: str,
    axes: Sequence[Axis],
) -> Solution:
    """The least squares of the basis: an exact grid's means where ``grid`` is given and no
    ridge asked, else on the design at the samples."""
    if grid is not None and ridge == 0.0:  # the grid's means: exact interpolation
        return grid_solution(grid, y, math.prod([b.size for b in bases]))
    design = PSOM(bases, y.new_zeros(*[b.size for b in bases], 1)).design(s)  # (M, P)
    return design_solution(design, y, ridge, bases, f"{what}'s basis {label}", lambda: (
        f"some joint or region lacks movements ({describe_coverage(s, axes)}), or, where each "
        "joint alone covers its range, the joints' combinations do: movements along a curve or "
        "a few (a trajectory, a task) leave a tensor basis undetermined; it needs the joints "
        "varied independently (random movements, a grid)"
    ))  # fmt: skip


def _scored(candidate: Candidate, loo: Tensor, metric: Tensor) -> Candidate:
    """The candidate with its leave-one-out errors ``loo (M, d)`` (left undefined where any is
    infinite: a basis that interpolates)."""
    if not bool(loo.isfinite().all()):
        return candidate
    return Candidate(
        candidate.label,
        candidate.functions,
        float((loo.square() * metric).sum(-1).mean().sqrt()),
        float(loo[:, :3].norm(dim=-1).mean() * 1000),
        float(loo[:, 3:9].norm(dim=-1).mean()),
    )
