"""Fitting a chain to end frames: tensors in, a chain out (no models, no reports).

The end frame of a serial arm is a product of factors, one per group of joints,

    F(theta) = M_1(theta_1) M_2(theta_2) ... M_f(theta_f),

each a PSOM of its joints (and the context inputs) whose 12 outputs are the top rows of a
homogeneous matrix. ``F`` is linear in each factor's coefficients when the others are fixed, so
alternating least squares over the factors (from several starts, the best kept), then a
Levenberg-Marquardt polish over all of them at once, fits any log of end frames. The factors
are determined up to a constant transform between neighbours (a gauge that cancels in the
product); each interface is then made as rigid as it can be.

With a factor per joint of degree 1 (the default) the factors are a rigid chain, and the fit
goes on in its own form (:class:`~torch_psom.ik.rigid.RigidChain`: a fixed frame before every
joint and after the last, each joint turning about or sliding along its own unit ``z`` axis; no
gauge): the relaxed factors give its start (each joint's twist ``dF/dtheta_i F^-1`` at the
ranges' centre), and a Levenberg-Marquardt polish over the fixed frames holds it to a rigid
motion per joint, which a log of tasks cannot pull away from.

What the log determines is judged (:func:`~torch_psom.ik.judgement.judge_chain`), and the
movements that disagree with the rest far beyond the noise are left out
(:func:`~torch_psom.fit.screen`). An update (:func:`refit_chain`) fits a copy of a chain to new
movements and its old information.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from torch_psom._checks import warn
from torch_psom.fit import FarRow, Session, farthest_row, screen, triangular_factor
from torch_psom.ik.arguments import Options
from torch_psom.ik.chain import (
    FactorChain,
    Factors,
    LatentChain,
    column_weights,
    compress,
)
from torch_psom.ik.chain_starts import (
    START_ROWS,
    SWEEPS,
    factor_psoms,
    relaxed_starts,
    rigidify,
    spread_rows,
    to_rigid,
)
from torch_psom.ik.judgement import Log, judge_chain
from torch_psom.ik.relation import part_inputs
from torch_psom.ik.rigid import RigidChain
from torch_psom.ik.sessions import (
    joined_sessions,
    placed_sessions,
    session_hint,
    session_reports,
)
from torch_psom.solve import (
    LMResult,
    Status,
    default_tolerances,
    levenberg_marquardt,
    rounding_floor,
)

# How many of the best relaxed starts are polished.
POLISHED = 3
# What a chain fit does, in order (the stages of its progress bar).
STAGES = (
    "starts (alternating least squares)",
    "polish",
    "the rigid chain and bad rows",
    "judgement",
)
# Levenberg-Marquardt iterations of each polish, and the fraction of the cost below which a
# step's gain is too slow to go on for (a minimum of nonzero cost).
ITERATIONS = 200
SLOW = 1e-4
# Iterations of the relaxed polish where it is only the start of a rigid chain's: it ranks the
# starts and brings the best near a rigid chain, which the rigid polish then converges from on
# every row (a one-task log, whose relaxed polish crawls for a hundred steps, fits 3-4 times
# faster, to the same digits).
RELAXED_ITERATIONS = 10
# Points of the learned ranges the coverage is judged at.
_RANGE_SAMPLES = 2048
# Equations per unknown below which a log's bad rows cannot be told from the rest.
REDUNDANCY = 2.0


class Start(NamedTuple):
    """A rigid chain to fit from instead of the relaxed factors' (a nominal model's, placed in
    the tracker's frame) and the prior that holds the fit toward it: ``prior (P,)`` the weight
    of each of the chain's parameters (:meth:`RigidChain.flat
    <torch_psom.ik.rigid.RigidChain.flat>`) as a residual row of its motion from the start."""

    chain: RigidChain
    prior: Tensor


@dataclass(frozen=True)
class ChainFit:
    """How a chain was fitted to end frames.

    Attributes:
        kind: ``"rigid"`` or ``"factors"`` (:class:`LatentChain`).
        residual_rms: RMS over the movements of the weighted pose-vector residual (the solve's
            metric, as :attr:`~torch_psom.fit.FitReport.residual_rms`).
        position_mm, orientation_deg: RMS position and orientation residual at the movements.
        iterations: alternating sweeps and solver iterations spent.
        converged: the last solver stopped on a tolerance (not its iteration limit).
        amplification: :attr:`~torch_psom.fit.Coverage.amplification` of the log.
        judgement: what the log leaves poorly determined (empty where nothing).
        unknowns, equations: the chain's parameters beyond its gauge
            (:attr:`~torch_psom.ik.chain.LatentChain.unknowns`), and the numbers the
            movements give (12 per frame).
        outliers, outlier_residuals: the movements that disagreed with the rest far beyond
            the noise, and their residuals when found (mm).
        explained: the residual is one a rigid chain of these joints leaves (else the fit
            was kept, ``unexplained="keep"``).
        movements: the movements its information holds (the rows kept; an update's, with the
            old scaled by ``forget``).
        sessions: each session's frames and residual at the movements last given, for a log
            in sessions (:class:`~torch_psom.fit.Session`).
    """

    kind: str
    residual_rms: float
    position_mm: float
    orientation_deg: float
    iterations: int
    converged: bool
    amplification: float
    judgement: str
    unknowns: int
    equations: int
    outliers: tuple[int, ...]
    outlier_residuals: tuple[float, ...]
    explained: bool
    movements: float
    sessions: tuple[Session, ...] = ()


def _solve(
    residual: Callable[[Tensor, Tensor], tuple[Tensor, Tensor]],
    x0: Tensor,
    floor: Tensor,
    iterations: int = ITERATIONS,
) -> LMResult:
    """Levenberg-Marquardt from ``x0 (b, P)`` on a compressed residual, down to the cost
    ``floor`` (``()``: rounding), or until a step gains less than ``SLOW`` of the cost (a
    minimum of nonzero cost: what the chain cannot hold, or the sensors' noise), for at most
    ``iterations``."""
    return levenberg_marquardt(
        residual, x0, max_iterations=iterations, cost_tolerance=floor.expand(x0.shape[0]),
        reduction_tolerance=SLOW, **default_tolerances(x0.dtype),
    )  # fmt: skip


def range_sample(ranges: Tensor, context_ranges: Tensor | None) -> tuple[Tensor, Tensor | None]:
    """Joints ``(S, n)`` (and context values ``(S, p)``) spread uniformly over the learned
    ranges ``(n, 2)`` (and ``(p, 2)``), from a fixed seed: where the coverage is judged."""
    generator = torch.Generator().manual_seed(1)

    def spread(table: Tensor) -> Tensor:
        u = torch.rand(_RANGE_SAMPLES, table.shape[0], generator=generator, dtype=table.dtype)
        low, high = table.unbind(-1)
        return low + (high - low) * u.to(table.device)

    return spread(ranges), None if context_ranges is None else spread(context_ranges)


def fit_chain(
    joints: Tensor,
    F: Tensor,
    groups: Sequence[slice],
    types: Sequence[str],
    ranges: Tensor,
    context: Tensor | None,
    options: Options,
    position_weight: float,
    step: Callable[[str], None] = lambda stage: None,
    sessions: tuple[Tensor, Tensor] | None = None,
    start: Start | None = None,
) -> tuple[LatentChain, ChainFit]:
    """Fit ``F (M, 4, 4) = M_1 ... M_f`` at ``joints (M, n)`` (and ``context (M, p)``), a
    factor per group of joints; a rigid chain where every group is one joint of the default
    degree-1 basis without context or ridge. Returns the chain and how it was fitted.
    ``step(name)`` is called as each of its ``STAGES`` begins (a progress bar's).

    A log in ``sessions`` (each movement's session index ``(M,)`` and the labels ``(S,)``,
    :func:`~torch_psom.ik.sessions.check_sessions`) is learned by a rigid chain with a base and
    a tool frame per session: the chain found on the largest session's movements, each other
    session's frames placed in closed form (:func:`~torch_psom.ik.sessions.hand_eye`), then
    all of them polished together on every movement. From a ``start`` (a nominal model's
    chain) the relaxed starts are skipped: the rigid chain is polished from it, held toward it
    by its prior (so that any number of movements determines it).

    Raises:
        ValueError: fewer movements than the factors' unknowns need (the number needed named),
            a log that leaves a direction of the chain (or a session's frames) undetermined
            (the joints named), sessions for a chain of factors.
    """
    M = joints.shape[0]
    psoms, labels = factor_psoms(joints, groups, types, ranges, context, options)
    unknowns = 12 * sum(p.size for p in psoms) - 12 * (len(psoms) - 1)
    rigid = (
        all(g.stop - g.start == 1 for g in groups)
        and context is None
        and options.ridge == 0.0
        and options.basis.degree_one
    )
    if sessions is not None and not rigid:
        raise ValueError(
            "sessions: a log in sessions is learned by a rigid chain (a factor per joint of the "
            "default basis, no context inputs or ridge), with a base and tool frame per session"
        )
    index = None if sessions is None else sessions[0]
    seed = 0 if index is None else int(index.bincount().argmax())
    everyone = torch.arange(M, device=joints.device)
    own = everyone if index is None else everyone[index == seed]
    if start is not None and not rigid:
        raise ValueError(
            "nominal: a fit from a nominal model is of a rigid chain (a factor per joint of the "
            "default basis, no context inputs or ridge)"
        )
    if start is None and 12 * own.shape[0] < unknowns:
        where = "" if index is None else " in one session (the largest)"
        raise ValueError(
            f"joints: learning {len(psoms)} factor(s) ({', '.join(labels)}) from the end frame "
            f"alone needs at least {math.ceil(unknowns / 12)} movements{where} (their "
            f"{unknowns} unknowns beyond the gauge, 12 numbers per frame), got {own.shape[0]}"
        )
    weights = column_weights(position_weight, joints)
    context_ranges = (
        None if context is None else torch.stack([context.amin(0), context.amax(0)], -1)
    )
    sample, sample_context = range_sample(ranges, context_ranges)
    chain: LatentChain
    prior = None if start is None else start.prior
    if start is not None:  # from the nominal model: no relaxed starts, held toward it
        step(STAGES[1])
        chain, iterations, status = copy.deepcopy(start.chain), 0, int(Status.COST)
    else:
        designs = [
            p.design(part_inputs(joints, g, context)) for p, g in zip(psoms, groups, strict=True)
        ]
        # The starts are found on a spread of the (largest session's) rows: the ALS costs rows
        # x starts x P^2; a chain of factors is then polished on every row, a rigid chain in
        # its own form.
        step(STAGES[0])
        spread = own[
            spread_rows(own.shape[0], max(START_ROWS, math.ceil(2 * unknowns / 12)), own.device)
        ]
        factors = Factors([D[spread] for D in designs], weights)
        centre = ranges.mean(-1)
        scale = float(F[:, :3, 3].std(0).norm())  # of the whole log, not the spread rows
        x, cost = relaxed_starts(
            psoms, groups, types, factors, F[spread], centre, scale, options.ridge
        )
        if not rigid:
            factors, spread = Factors(designs, weights), torch.arange(M, device=joints.device)
        step(STAGES[1])
        result = _solve(
            lambda v, index: compress(factors.chunks(v, F[spread])),
            x[cost.argsort()[:POLISHED]],
            _floor(F[spread], weights),
            RELAXED_ITERATIONS if rigid else ITERATIONS,
        )
        best = int(result.cost.argmin())
        iterations = SWEEPS * len(psoms) + int(result.iterations[best])
        status = int(result.status[best])
        W = rigidify([w[0] for w in factors.split(result.x[best : best + 1])], [
            p.design(part_inputs(sample, g, sample_context))
            for p, g in zip(psoms, groups, strict=True)
        ])  # fmt: skip
        for p, w in zip(psoms, W, strict=True):
            p.assign(w.reshape(p.weights.shape))
        empty = joints.new_zeros(0, 0)
        if rigid:
            twists, home = to_rigid(psoms, centre)
            chain = RigidChain.from_twists(twists, home, centre, types, position_weight, empty)
        else:
            contexts = 0 if context is None else context.shape[1]
            chain = FactorChain(psoms, groups, contexts, position_weight, empty)
    if sessions is not None:
        assert isinstance(chain, RigidChain)
        chain = placed_sessions(chain, joints, F, sessions[0], seed, sessions[1])
        if prior is not None:  # nothing known before of the later sessions' frames
            prior = torch.cat([prior, prior.new_zeros(chain.flat().shape[0] - prior.shape[0])])
    log = Log(joints, context, F, index)
    solved: list[LMResult] = []
    P = chain.flat().shape[0]
    eye = torch.eye(P, dtype=F.dtype, device=F.device)
    known = None if prior is None else prior[:, None] * eye  # (P, P): the prior's rows
    residual = (
        (lambda v, rows: chain.residual(v, *log.rows(rows))) if known is None
        else _with_prior(chain, log, known, known.new_zeros(P), known.new_zeros(P))
    )  # fmt: skip

    def polish(rows: Tensor, previous: Tensor | None) -> Tensor:
        """The chain's parameters polished on the movements ``rows``, from ``previous`` (the
        start's where None; a chain of factors is fitted already)."""
        if previous is None and not rigid:
            return chain.flat()
        start = chain.flat() if previous is None else previous
        solved.append(_solve(lambda v, index: residual(v, rows), start[None],
                             _floor(F[rows], weights)))  # fmt: skip
        return solved[-1].x[0]

    def information(x: Tensor, rows: Tensor) -> Tensor:
        r, J = residual(x[None], rows)
        return torch.cat([J[0], r[0, :, None]], -1)

    step(STAGES[2])
    x, rows, named = _screened(chain, log, options.outliers, polish, information)
    step(STAGES[3])
    if solved:  # the polished chain's: its last solve is the fit it keeps
        iterations += sum(int(r.iterations[0]) for r in solved)
        status = int(solved[-1].status[0])
    kept = log.rows(rows)
    chain.assign(x)  # the information at the chain as fitted (a rigid chain's frames moved)
    if known is not None:  # the prior's residual is now the motion from the start
        residual = _with_prior(chain, log, known, known @ x, known.new_zeros(P))
    x = chain.flat()
    held = information(x, rows)
    count = rows.shape[0]
    judged = judge_chain(
        chain, x, held, count, kept, sample, sample_context, types, options.unexplained
    )
    chain.assign(x, held)
    hint = session_hint(chain, x, log, [i for i, _ in named])
    return chain, ChainFit(
        chain.kind, *judged[:3], iterations, _converged(status), *judged[3:4],
        "; ".join(filter(None, [judged[4], hint])), chain.unknowns,
        (6 if rigid else 12) * count, tuple(i for i, _ in named), tuple(mm for _, mm in named),
        judged[5], float(count), session_reports(chain, kept),
    )  # fmt: skip


def refit_chain(
    chain: LatentChain,
    joints: Tensor,
    F: Tensor,
    context: Tensor | None,
    forget: float,
    held: float,
    types: Sequence[str],
    ranges: Tensor,
    context_ranges: Tensor | None,
    unexplained: str,
    sessions: tuple[Tensor, Tensor] | None = None,
) -> tuple[LatentChain, ChainFit]:
    """A copy of ``chain`` refitted to movements ``joints (M, n)``, ``F (M, 4, 4)``
    (``context (M, p)``) and its old information (the triangular factor of the old fit's
    ``[J r]``, of ``held`` movements, scaled by ``forget``: for ``forget=1`` the union's fit
    to first order in the change), judged as a fit is over the learned ``ranges (n, 2)`` (and
    ``context_ranges (p, 2)``); the new movements that disagree with the rest far beyond the
    noise left out; ``unexplained``: what is done where the refitted chain leaves a residual no
    rigid chain of these joints leaves (:func:`~torch_psom.ik.judgement.judge_chain`);
    ``sessions`` (the movements' indices into the labels ``(S,)``, as :func:`fit_chain`): a
    session the chain does not know is added, its frames placed in closed form (without, the
    movements are the first session's). ``chain`` is not changed.

    Raises:
        ValueError: what the old information (scaled by ``forget``) and the new movements
            leave undetermined (for ``forget=0``, the new movements alone), named; a residual
            no rigid chain leaves, with ``unexplained="refuse"``."""
    index = None
    if sessions is not None:
        chain, index = joined_sessions(chain, joints, F, *sessions)
    x0 = chain.flat()
    P = x0.shape[0]
    old = chain.information
    if old.shape[1:] != (P + 1,):
        raise ValueError(
            "update: the chain keeps no information of its fit to fold new movements into (a "
            "model saved by format version 4 holds it of the twists it had): refit it on the log"
        )
    root = forget**0.5
    prior_J = root * old[:, :P]  # (P + 1, P): R over a zero row (a new session's zero)
    prior_r = root * old[:, P]  # z; rho
    log = Log(joints, context, F, index)
    residual = _with_prior(chain, log, prior_J, prior_r, x0)
    weights = column_weights(chain.position_weight, joints)
    solved: list[LMResult] = []

    def refit(rows: Tensor, previous: Tensor | None) -> Tensor:
        """The parameters fitted to the old information and the movements ``rows``."""
        solved.append(_solve(lambda v, i: residual(v, rows), x0[None], _floor(F[rows], weights)))
        return solved[-1].x[0]

    def information(x: Tensor, rows: Tensor) -> Tensor:
        r, J = residual(x[None], rows)
        return torch.cat([J[0], r[0, :, None]], -1)

    x, rows, named = _screened(chain, log, "drop", refit, information)
    combined = information(x, rows)
    count = forget * held + rows.shape[0]
    sample, sample_context = range_sample(ranges, context_ranges)
    hint = (
        f"; with forget={forget:g} the old movements weigh {forget:g} times these: lower "
        "forget to follow an arm that changed"
        if forget > 0
        else ""
    )
    kept = log.rows(rows)
    judged = judge_chain(
        chain, x, combined, count, kept, sample, sample_context, types, unexplained, hint
    )
    updated = copy.deepcopy(chain)
    updated.assign(x, combined)
    found = session_hint(updated, updated.flat(), log, [i for i, _ in named])
    result = solved[-1]
    iterations = sum(int(r.iterations[0]) for r in solved)  # the bad rows' refits too
    return updated, ChainFit(
        chain.kind, *judged[:3], iterations, _converged(int(result.status[0])), judged[3],
        "; ".join(filter(None, [judged[4], found])), chain.unknowns,
        round((6 if chain.kind == "rigid" else 12) * count), tuple(i for i, _ in named),
        tuple(mm for _, mm in named), judged[5], count, session_reports(updated, kept),
    )  # fmt: skip


def _with_prior(
    chain: LatentChain, log: Log, prior_J: Tensor, prior_r: Tensor, x0: Tensor
) -> Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]:
    """The residual of the movements ``rows`` of ``log`` with what was known before them (a
    prior, or an earlier fit's information): rows ``prior_J (k, P)`` whose residual at ``x0
    (P,)`` is ``prior_r (k,)``; at ``x (b, P)``, ``prior_r + (x - x0) prior_J^T``. Compressed
    to the triangular factor, as :meth:`LatentChain.residual <torch_psom.ik.chain.LatentChain.
    residual>`."""

    def residual(x: Tensor, rows: Tensor) -> tuple[Tensor, Tensor]:
        r, J = chain.residual(x, *log.rows(rows))
        moved = prior_r + (x - x0) @ prior_J.mT  # (b, k)
        rows_J = torch.cat([prior_J.expand(x.shape[0], -1, -1), J], 1)
        factor = triangular_factor(rows_J, torch.cat([moved, r], 1)[..., None])
        return factor[..., -1], factor[..., :-1]

    return residual


def _screened(
    chain: LatentChain,
    log: Log,
    mode: str,
    fit: Callable[[Tensor, Tensor | None], Tensor],
    information: Callable[[Tensor, Tensor], Tensor],
) -> tuple[Tensor, Tensor, list[tuple[int, float]]]:
    """The chain's parameters ``fit(rows, previous)`` on the movements of ``log`` that agree
    with the rest (:func:`~torch_psom.fit.screen`): each movement judged by its residual and
    its leverage under ``information(x, rows)`` (the factor of ``[J r]``). Where the log gives
    fewer than ``REDUNDANCY`` equations per unknown, a movement's residual is mostly fitted
    away and no bad row can be told from the rest: a warning says so, and none is looked for.
    Returns the parameters, the rows kept and the movements named (index, residual in mm)."""
    M = log[0].shape[0]
    equations = (6 if chain.kind == "rigid" else 12) * M
    if mode != "ignore" and equations < REDUNDANCY * chain.unknowns:
        warn(
            f"fit from end frames: the {M} movements give {equations} equations for the chain's "
            f"{chain.unknowns} unknowns, too few to tell a bad row from the rest (each "
            "movement's residual is mostly fitted away): no bad row looked for; about "
            f"{math.ceil(REDUNDANCY * chain.unknowns / (equations / M))} movements would tell"
        )
        mode = "ignore"

    def farthest(x: Tensor, rows: Tensor) -> FarRow | None:
        residuals, leverage = chain.movements(x, information(x, rows), *log.rows(rows))
        # Its translation entries (3, 7, 11 of the 12), weighted as the fit weighs metres.
        return farthest_row(residuals, leverage, slice(3, None, 4), chain.position_weight**-0.5)

    return screen(M, fit, farthest, mode, log[0].device)


def _floor(F: Tensor, weights: Tensor) -> Tensor:
    """``()`` the cost below which a chain's residual at frames ``F (M, 4, 4)`` is rounding."""
    values = (F[:, :3, :] * weights).reshape(1, -1)
    return rounding_floor(values, torch.ones_like(values[0]))[0]


def _converged(status: int) -> bool:
    """The solver stopped on a tolerance (cost, gradient or step), not its iteration limit."""
    return Status.COST <= status <= Status.STEP
