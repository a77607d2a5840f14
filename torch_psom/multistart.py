"""Multistart for the batched Levenberg-Marquardt of :mod:`torch_psom.solve`: every problem
from its best start, then from further starts, in rounds that grow fourfold, only where the
result so far is not solved."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from torch_psom.solve import (
    Callback,
    LMResult,
    ResidualFn,
    Status,
    StepFn,
    Together,
    levenberg_marquardt,
)

# (problems (r,) long, count) -> (starting points (r, count', m), best first, count' <= count;
# which of them are worth a solve (r, count') bool, or None for all)
StartsFn = Callable[[Tensor, int], tuple[Tensor, Tensor | None]]
# (problems (r,), points (r, c, m), costs (r, c)) -> the column each problem keeps (r,)
Chooser = Callable[[Tensor, Tensor, Tensor], Tensor]


def multistart(
    residual_fn: ResidualFn,
    starts_fn: StartsFn,
    starts: int,
    solved: Callable[[LMResult, Tensor], Tensor],
    lower: Tensor | None = None,
    upper: Tensor | None = None,
    *,
    cost_tolerance: Tensor,
    callback: Callback | None = None,
    explore: dict[str, Any] | None = None,
    first: LMResult | None = None,
    choose: Chooser | None = None,
    steps: Callable[[Tensor], StepFn | None] | None = None,
    **options: Any,
) -> tuple[LMResult, Tensor]:
    """:func:`levenberg_marquardt` from the best start of every problem, then from its next
    starts only where the result so far is not ``solved``; the lowest cost wins.

    The further starts come in rounds that grow fourfold (starts 2-4, then 5-16, then 17-64,
    ...), each round only for the problems still unsolved: most false minima are left after
    the second or third start, and a round costs one batched solve. Within a round a problem's
    starts stop once one of them stops at a solution (:class:`~torch_psom.solve.Together`),
    unless ``choose`` picks among all of their ends: a round lasts as long as its slowest start
    (over a Panda's limits the third and fourth rounds' longest chains of iterations were 100
    and 34 with every start run to its end, 46 and 12 stopped at the first solution).

    Args:
        residual_fn: as for :func:`levenberg_marquardt`, over the ``B`` problems.
        starts_fn: ``(problems (r,), count) -> (points (r, count', m), worth (r, count') |
            None)``: starting points, best first (``count' <= count`` where fewer exist), and
            which of them are worth a solve (the others are skipped; None: all).
        starts: how many starts a problem may use in all.
        solved: ``(result, problems (r,)) -> (r,)`` bool, whether the results ``result`` (an
            :class:`LMResult` of ``r`` rows) solve the problems ``problems`` (so need no further
            start): called on the full-batch result so far, and on a round's starts as they stop.
        lower, upper: ``(m,)`` or ``(B, m)`` bounds, as for :func:`levenberg_marquardt`.
        cost_tolerance: ``(B,)`` per-problem cost floor.
        callback: called on the first round's iterations.
        explore: keyword arguments of :func:`levenberg_marquardt` for the further starts only
            (e.g. their own ``initial_damping``), over ``options``.
        first: the result of the first start, if it was solved already (its start is then
            the first of ``starts_fn``'s, which is not asked for).
        choose: ``(problems (r,), x (r, c, m), cost (r, c)) -> (r,)`` which of the result so
            far (column 0) and a round's ``c - 1`` new results each problem keeps, every start
            run to its end; None: the lowest cost, the starts of a problem stopping at its first
            solution.
        steps: ``problems (s,) -> step``: the solver's iteration of those problems as a batch
            of their own (row ``i`` is problem ``problems[i]``), as
            :func:`~torch_psom.solve.levenberg_marquardt` takes it (a compiled one), or None
            for its eager iteration on ``residual_fn``; None: eager throughout.
        options: further keyword arguments of :func:`levenberg_marquardt` (e.g. a
            ``reduction_tolerance`` that gives up a start making slow progress); a ``(B,)``
            tensor among them or ``explore`` is per problem, as ``cost_tolerance`` is.

    Returns:
        ``(result, restarted)``: the best result per problem, with ``iterations`` summed over the
        starts it used, and ``(B,)`` bool marking the problems given further starts.
    """
    B = cost_tolerance.shape[0]
    everyone = torch.arange(B, device=cost_tolerance.device)
    result = first or levenberg_marquardt(
        residual_fn,
        starts_fn(everyone, 1)[0][:, 0],
        lower,
        upper,
        cost_tolerance=cost_tolerance,
        callback=callback,
        step=None if steps is None else steps(everyone),
        **options,
    )
    restarted = torch.zeros(B, dtype=torch.bool, device=cost_tolerance.device)
    used = 1
    while used < starts:
        retry = torch.nonzero(~solved(result, everyone)).squeeze(1)
        if retry.numel() == 0:
            break
        upto = min(4 * used, starts)
        points, worth = starts_fn(retry, upto)
        extra = points[:, used:]  # (r, c, m): the starts not tried yet
        r, c, m = extra.shape
        tried = torch.ones(r, c, dtype=torch.bool, device=extra.device)
        if worth is not None:
            tried = worth[:, used:].clone()
        flat = torch.nonzero(tried.flatten()).squeeze(1)  # the (problem, start) pairs to solve
        if c == 0 or flat.numel() == 0:
            break
        restarted[retry[tried.any(1)]] = True
        owner = flat // c  # (s,): the start's problem, into retry (ascending)
        problem = retry[owner]

        def restart_residual(
            x: Tensor, rows: Tensor, problem: Tensor = problem
        ) -> tuple[Tensor, Tensor]:
            return residual_fn(x, problem[rows])

        def solves(ended: LMResult, rows: Tensor, problem: Tensor = problem) -> Tensor:
            return solved(ended, problem[rows])

        together = None
        if choose is None:  # the starts of a problem numbered 0, 1, ... in the round's batch
            together = Together(torch.unique_consecutive(owner, return_inverse=True)[1], solves)

        more = levenberg_marquardt(
            restart_residual,
            extra.reshape(r * c, m)[flat],
            _rows(lower, problem),
            _rows(upper, problem),
            cost_tolerance=cost_tolerance[problem],
            together=together,
            step=None if steps is None else steps(problem),
            **{k: _per_problem(v, B, problem) for k, v in {**options, **(explore or {})}.items()},
        )
        # Back to (r, c): skipped and superseded starts cost infinity (skipped ones stay where
        # they are).
        new_x = extra.reshape(r * c, m).clone()
        new_x[flat] = more.x
        new_cost = result.cost.new_full((r * c,), float("inf"))
        new_cost[flat] = more.cost.masked_fill(more.status == Status.SUPERSEDED, float("inf"))
        costs = torch.cat([result.cost[retry, None], new_cost.reshape(r, c)], 1)
        if choose is None:
            best = costs.argmin(1)
        else:
            candidates = torch.cat([result.x[retry, None], new_x.reshape(r, c, m)], 1)
            best = choose(retry, candidates, costs)
        better = best > 0
        rows = retry[better]
        slot = torch.full((r * c,), -1, dtype=torch.long, device=extra.device)
        slot[flat] = torch.arange(flat.numel(), device=extra.device)
        pick = slot[(torch.arange(r, device=retry.device) * c + best - 1)[better]]
        result.x[rows] = more.x[pick]
        result.cost[rows] = more.cost[pick]
        result.grad_norm[rows] = more.grad_norm[pick]
        result.status[rows] = more.status[pick]
        spent = torch.zeros(r * c, dtype=torch.long, device=extra.device)
        spent[flat] = more.iterations
        result.iterations[retry] += spent.reshape(r, c).sum(1)
        used = upto
    return result, restarted


def _per_problem(value: Any, B: int, problem: Tensor) -> Any:
    """An option for the restarts ``problem (s,)``: a ``(B,)`` tensor gathered, else as it is."""
    return value[problem] if isinstance(value, Tensor) and value.shape == (B,) else value


def _rows(bound: Tensor | None, problem: Tensor) -> Tensor | None:
    """Bounds for the problems ``problem``: shared ``(m,)`` bounds as they are, per-problem
    ``(B, m)`` ones gathered."""
    return bound if bound is None or bound.ndim == 1 else bound[problem]
