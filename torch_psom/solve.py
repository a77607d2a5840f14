"""Batched, bounded Levenberg–Marquardt for many small least-squares problems at once.

Every problem ``b`` of the batch minimises ``cost_b(x) = 0.5 * ||r_b(x)||^2`` over ``x_b`` in a box.
Damping, acceptance and termination are ``(B,)`` tensors updated with ``torch.where``: there is
no Python loop over the batch and no ``.item()`` per iteration. The problems still running form
a working set that holds its own state; problems that stop are frozen by a mask, and the
working set drops them (one host sync) at every iteration on the CPU, every ``compact_every``
on an accelerator, so stragglers do not make the whole batch pay.

Every problem ends with a :class:`Status` saying why it stopped, as theseus' optimizer info
does: an exact fit (``COST``), a stationary point (``GRADIENT``), a step too small to matter
(``STEP``), no step that gains (``STALLED``), the iteration limit, or, for starts of one problem
solved together (:class:`Together`), another start's solution (``SUPERSEDED``). Only the first
three are convergence: a run of rejected steps never is.

Logging is not done here: an optional ``callback(state, iteration)`` sees the state after each
iteration (TensorBoard writers in :mod:`torch_psom.ik` are such callbacks).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple, TypedDict

import torch
from torch import Tensor
from torch.fx.experimental.proxy_tensor import get_proxy_mode

from torch_psom._checks import check_tensor

# A working set this small is compacted at every iteration.
_SMALL = 64
# Iterations between compactions on an accelerator, where the sync waits for the queued
# kernels; on the CPU it costs nothing beside a step of problems that have stopped (1000 PUMA
# targets: 10,000 against 7,700 solves per second compacted every 4th iteration).
_ACCELERATOR_COMPACT = 4

# (x: (b, m), index: (b,) long into the batch) -> (residuals (b, d), Jacobian dr/dx (b, d, m))
ResidualFn = Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]


class Status(IntEnum):
    """Why a problem stopped (``LMResult.status`` holds these as ``long``)."""

    RUNNING = 0
    COST = 1  # the cost fell to its tolerance or below what it can resolve: no step can gain
    GRADIENT = 2  # the projected gradient is zero to its tolerance
    STEP = 3  # an accepted step moved x by less than the step tolerance
    STALLED = 4  # the damping reached its ceiling and the step still does not lower the cost
    MAX_ITERATIONS = 5
    SUPERSEDED = 6  # another start of the same problem stopped at a solution first (Together)


CONVERGED = (Status.COST, Status.GRADIENT, Status.STEP)


@dataclass
class LMState:
    """The solver's state after an iteration, full batch. Read-only for callbacks.

    Attributes:
        x: ``(B, m)`` current points.
        cost: ``(B,)`` ``0.5 * ||r||^2`` at ``x``.
        grad_norm: ``(B,)`` norm of the projected gradient at ``x``.
        damping: ``(B,)`` Levenberg–Marquardt damping.
        active: ``(B,)`` bool, problems still iterating.
        iterations: ``(B,)`` iterations done per problem.
    """

    x: Tensor
    cost: Tensor
    grad_norm: Tensor
    damping: Tensor
    active: Tensor
    iterations: Tensor


@dataclass
class LMResult:
    """Per-problem results of :func:`levenberg_marquardt`.

    Attributes:
        x: ``(B, m)`` solutions.
        cost: ``(B,)`` ``0.5 * ||r||^2`` at ``x``.
        grad_norm: ``(B,)`` projected gradient norm at ``x``.
        iterations: ``(B,)`` long, iterations used.
        status: ``(B,)`` long, a :class:`Status` per problem.
    """

    x: Tensor
    cost: Tensor
    grad_norm: Tensor
    iterations: Tensor
    status: Tensor

    @property
    def converged(self) -> Tensor:
        """``(B,)`` bool: stopped on a tolerance (cost, gradient or step). A converged problem
        is at a stationary point of its cost, not necessarily at cost zero."""
        return _converged(self.status)

    def rows(self, index: Tensor) -> LMResult:
        """The results of the problems ``index (r,)`` (copies)."""
        return LMResult(
            self.x[index], self.cost[index], self.grad_norm[index], self.iterations[index],
            self.status[index],
        )  # fmt: skip


Callback = Callable[[LMState, int], None]


class Together(NamedTuple):
    """Rows of a batch that are starts of the same problems, for :func:`levenberg_marquardt`:
    once a row stops converged at a solution of its problem, the problem's rows still running
    stop too, as ``SUPERSEDED`` (a round of further starts lasts as long as its slowest row,
    and a problem needs one solution).

    Attributes:
        problem: ``(B,)`` long in ``[0, B)``, the problem of each row.
        solves: ``(result, rows) -> (s,)`` bool: whether the rows ``rows (s,)`` of the batch,
            stopped converged with ``result`` (an :class:`LMResult` of those ``s`` rows), are
            solutions of their problems.
    """

    problem: Tensor
    solves: Callable[[LMResult, Tensor], Tensor]


class Tolerances(TypedDict):
    """Keyword arguments of :func:`levenberg_marquardt` set by :func:`default_tolerances`."""

    gradient_tolerance: float
    step_tolerance: float


def default_tolerances(dtype: torch.dtype) -> Tolerances:
    """Tolerances suited to ``dtype``'s precision, as keyword arguments of
    :func:`levenberg_marquardt` (the cost floor is :func:`rounding_floor`)."""
    eps = torch.finfo(dtype).eps
    return Tolerances(gradient_tolerance=10 * eps, step_tolerance=eps**0.75)


def rounding_floor(values: Tensor, weights: Tensor) -> Tensor:
    """The cost ``0.5 * ||r||^2`` below which a residual is rounding noise: ``(B,)``.

    ``values: (B, d)`` are what the residual compares (either side), ``weights: (d,)`` the
    weights of its squared components: interpolation and subtraction leave errors of a few tens
    of ulps of the weighted values, ``0.5 (32 eps)^2 sum_j p_j (1 + x_j^2)``.
    """
    eps = torch.finfo(values.dtype).eps
    return 0.5 * (32 * eps) ** 2 * (weights * (1 + values.square())).sum(-1)


def _projected_gradient(
    J: Tensor, r: Tensor, x: Tensor, lower: Tensor, upper: Tensor
) -> tuple[Tensor, Tensor]:
    """``J^T r`` with the components that push ``x`` out of the box removed, and that mask.

    Shapes: ``J (b, d, m)``, ``r (b, d)``, ``x, lower, upper (b, m)``; returns ``(b, m)`` twice.
    """
    g = torch.bmm(J.mT, r[..., None])[..., 0]
    blocked = ((x <= lower) & (g > 0)) | ((x >= upper) & (g < 0))
    return g.masked_fill(blocked, 0.0), blocked


def _free_step(JtJ: Tensor, g: Tensor, blocked: Tensor, damping: Tensor) -> tuple[Tensor, Tensor]:
    """Solve ``(J^T J + damping D) h = -g`` over the free variables, ``h = 0`` on the blocked,
    with Marquardt's scaling ``D = diag(J^T J)`` (at least ``1e-9`` of its largest entry): each
    variable is damped in its own units, so a joint that moves the pose little is not held
    back by the damping of one that moves it much.

    Shapes: ``JtJ (b, m, m)``, ``g (b, m)``, ``blocked (b, m)`` bool, ``damping (b,)``.
    Returns ``h (b, m)`` and the Cholesky ``info (b,)`` (nonzero: not positive definite).
    """
    free = ~blocked
    diagonal = JtJ.diagonal(dim1=-2, dim2=-1)
    scale = torch.maximum(diagonal, 1e-9 * diagonal.amax(-1, keepdim=True))
    coupled = (free[:, :, None] & free[:, None, :]).to(JtJ.dtype)
    # Blocked variables: an identity row; g is zero there (projected), so h is too.
    A = JtJ * coupled + torch.diag_embed(torch.where(free, damping[:, None] * scale, 1.0))
    if _traced():
        return _unrolled_cholesky_solve(A, -g)
    L, info = torch.linalg.cholesky_ex(A)
    return torch.cholesky_solve(-g[..., None], L)[..., 0], info


def _traced() -> bool:
    """Whether this code is being traced into a compiled graph (by ``torch.compile``, or by
    ``make_fx`` for :mod:`torch_psom.ik.compiled`'s small-batch solve): the arithmetic is then
    written for the compiler to fuse."""
    return torch.compiler.is_compiling() or get_proxy_mode() is not None


def _unrolled_cholesky_solve(A: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """``A^-1 b`` by Cholesky for small symmetric ``A (B, m, m)``, ``b (B, m)``, written as
    elementwise operations on ``(B,)`` columns: compiled code fuses them into one loop, where
    LAPACK's factorisation is a call per matrix outside the compiled kernel. Returns ``x (B, m)``
    and ``info (B,)``, nonzero where ``A`` is not positive definite, as ``cholesky_ex``'s."""
    m = A.shape[-1]
    L = [[A[:, i, j] for j in range(i + 1)] for i in range(m)]  # the lower triangle, by rows
    pivots = []
    for j in range(m):
        for k in range(j):
            L[j][j] = L[j][j] - L[j][k] * L[j][k]
        pivots.append(L[j][j])
        L[j][j] = L[j][j].sqrt()
        for i in range(j + 1, m):
            for k in range(j):
                L[i][j] = L[i][j] - L[i][k] * L[j][k]
            L[i][j] = L[i][j] / L[j][j]
    y = [b[:, i] for i in range(m)]
    for i in range(m):  # L y = b
        for k in range(i):
            y[i] = y[i] - L[i][k] * y[k]
        y[i] = y[i] / L[i][i]
    for i in reversed(range(m)):  # L^T x = y, in place
        for k in range(i + 1, m):
            y[i] = y[i] - L[k][i] * y[k]
        y[i] = y[i] / L[i][i]
    info = (~(torch.stack(pivots, -1) > 0)).any(-1).long()  # a nonpositive (or NaN) pivot
    return torch.stack(y, -1), info


def _box(bound: Tensor | None, fill: float, B: int, m: int, like: Tensor, name: str) -> Tensor:
    """A bound as ``(B, m)``: ``None`` (``fill``), ``(m,)`` shared or ``(B, m)`` per problem."""
    if bound is None:
        return like.new_full((B, m), fill)
    if bound.shape not in ((m,), (B, m)):
        raise ValueError(f"{name}: expected shape ({m},) or ({B}, {m}), got {tuple(bound.shape)}")
    return bound.to(like).expand(B, m)


class _Rules(NamedTuple):
    """The scalar settings of an iteration (see :func:`levenberg_marquardt`)."""

    gradient_tolerance: float = 1e-12
    step_tolerance: float = 1e-12
    reduction_tolerance: float = 0.0
    damping_range: tuple[float, float] = (1e-15, 1e15)


class _Limits(NamedTuple):
    """Per-problem constants of a solve, ``(b, m)`` or ``(b,)``: the box, the cost floor, the
    residual norm of that floor, and the cost below which the reduction test is off."""

    lower: Tensor
    upper: Tensor
    tolerance: Tensor
    rounding: Tensor
    slow: Tensor


class _Iterate(NamedTuple):
    """The solver's state per problem: ``x (b, m)``, ``r (b, d)``, ``J (b, d, m)``, the cost,
    the projected gradient ``g (b, m)`` and its blocked components, its norm, the damping,
    Nielsen's ``nu``, the iterations done and the :class:`Status` (``(b,)`` each)."""

    x: Tensor
    r: Tensor
    J: Tensor
    cost: Tensor
    g: Tensor
    blocked: Tensor
    grad_norm: Tensor
    damping: Tensor
    nu: Tensor
    iterations: Tensor
    status: Tensor


# (state, limits, index (b,), rules) -> the state after one iteration of the working set (rows
# ``index`` of the batch): :func:`iterate` on a residual, or code computing the same
StepFn = Callable[[_Iterate, _Limits, Tensor, _Rules], _Iterate]


def _start(
    residual_fn: ResidualFn,
    x0: Tensor,
    lower: Tensor,
    upper: Tensor,
    cost_tolerance: float | Tensor,
    reduction_floor: float | Tensor,
    initial_damping: float | Tensor,
    rules: _Rules,
    rounding_cost: float | Tensor | None = None,
) -> tuple[_Iterate, _Limits]:
    """The state at ``x0 (b, m)`` clamped into the box ``lower, upper: (b, m)``, and the
    problems' constants; ``cost_tolerance``, ``reduction_floor``, ``initial_damping`` and
    ``rounding_cost`` (None: ``cost_tolerance``) are floats or ``(b,)``. Pure tensor code (it
    is part of compiled solves)."""
    B = x0.shape[0]
    dtype, device = x0.dtype, x0.device
    x = torch.minimum(torch.maximum(x0, lower), upper)
    r, J = residual_fn(x, torch.arange(B, device=device))  # (B, d), (B, d, m): read only
    cost = 0.5 * r.square().sum(-1)
    g, blocked = _projected_gradient(J, r, x, lower, upper)
    grad_norm = g.norm(dim=-1)
    tolerance = torch.as_tensor(cost_tolerance, dtype=dtype, device=device).expand(B)
    slow = torch.as_tensor(reduction_floor, dtype=dtype, device=device).expand(B)
    floor, ceiling = rules.damping_range
    damping = torch.as_tensor(initial_damping, dtype=dtype, device=device)
    damping = damping.clamp(floor, ceiling).expand(B).clone()
    status = torch.where(cost <= tolerance, int(Status.COST), int(Status.RUNNING))
    status = torch.where(grad_norm <= rules.gradient_tolerance, int(Status.GRADIENT), status)
    status = status.masked_fill(~torch.isfinite(cost), int(Status.STALLED))
    state = _Iterate(
        x, r, J, cost, g, blocked, grad_norm, damping, torch.full_like(cost, 2.0),
        torch.zeros(B, dtype=torch.long, device=device), status,
    )  # fmt: skip
    # The residual norm of rounding noise.
    noise = tolerance if rounding_cost is None else torch.as_tensor(rounding_cost).to(cost)
    return state, _Limits(lower, upper, tolerance, (2 * noise.expand(B)).sqrt(), slow)


def iterate(
    residual_fn: ResidualFn, state: _Iterate, limits: _Limits, index: Tensor, rules: _Rules
) -> _Iterate:
    """One iteration of :func:`levenberg_marquardt` for the problems ``index (b,)`` of the
    batch, whose state and constants are ``state`` and ``limits`` (``(b, ...)`` each);
    problems that have stopped are left as they are, so any number of iterations past a
    problem's stop change nothing. Pure tensor code, no host sync (compiled solves run it)."""
    x, r, J, cost, g, blocked, grad_norm, damping, nu, iterations, status = state
    lo, hi, tolerance, rounding, slow = limits
    floor, ceiling = rules.damping_range
    tiny, eps = torch.finfo(x.dtype).tiny, torch.finfo(x.dtype).eps
    running = status == int(Status.RUNNING)
    JtJ = torch.bmm(J.mT, J)  # (b, m, m)
    h, info = _free_step(JtJ, g, blocked, damping)
    # Not positive definite (to rounding): no step, and the damping grows.
    factored = info == 0
    h = torch.where(factored[:, None], h, 0.0)
    x_free = x + h
    x_trial = torch.minimum(torch.maximum(x_free, lo), hi)
    # The box cut the step: its forecast is not the model's.
    projected = (x_trial != x_free).any(-1)
    h = x_trial - x
    r_trial, J_trial = residual_fn(x_trial, index)
    cost_trial = 0.5 * r_trial.square().sum(-1)
    # The decrease the Gauss-Newton model predicts for the step taken (h is zero on the
    # blocked variables, so the full J^T J gives the free-variable model).
    predicted = -(g * h).sum(-1) - 0.5 * torch.bmm(J, h[..., None]).square().sum((-2, -1))
    decrease = cost - cost_trial
    rho = decrease / predicted.clamp_min(tiny)
    # Below the cost's resolution, the model's own forecast for a step taken at a damping
    # that has not grown since the last accepted step (or the start) says no step can gain.
    resolution = 4 * eps * cost + rounding * r.norm(dim=-1)
    exhausted = factored & (nu == 2.0) & ~projected & (predicted <= resolution)
    good = (rho > 1e-4) | (cost_trial <= tolerance)
    accept = running & factored & torch.isfinite(cost_trial) & good

    # Nielsen's rule, but a step the model predicts well (rho near 1) cuts the damping
    # tenfold: near a solution the steps become Gauss-Newton's at once.
    shrink = torch.where(rho > 0.9, 0.1, torch.clamp(1 - (2 * rho - 1) ** 3, min=1 / 3))
    grown = torch.where(accept, damping * shrink, damping * nu).clamp(floor, ceiling)
    damping = torch.where(running, grown, damping)
    nu = torch.where(accept, 2.0, torch.where(running, 2 * nu, nu))

    step = rules.step_tolerance
    step_small = h.norm(dim=-1) <= step * (x.norm(dim=-1) + step)
    a = accept[:, None]
    x = torch.where(a, x_trial, x)
    r = torch.where(a, r_trial, r)
    J = torch.where(a[..., None], J_trial, J)
    cost = torch.where(accept, cost_trial, cost)
    g, blocked = _projected_gradient(J, r, x, lo, hi)
    grad_norm = g.norm(dim=-1)
    iterations = iterations + running

    # Why a running problem stops; rejected steps never converge.
    flat = accept & (decrease <= rules.reduction_tolerance * (cost + decrease)) & (cost > slow)
    at_cost = (cost <= tolerance) | flat | exhausted
    stalled = ~accept & ~exhausted & (damping >= ceiling)
    stopped = torch.where(
        at_cost,
        int(Status.COST),
        torch.where(
            grad_norm <= rules.gradient_tolerance,
            int(Status.GRADIENT),
            torch.where(
                accept & step_small,
                int(Status.STEP),
                torch.where(stalled, int(Status.STALLED), int(Status.RUNNING)),
            ),
        ),
    )
    status = torch.where(running, stopped, status)
    return _Iterate(x, r, J, cost, g, blocked, grad_norm, damping, nu, iterations, status)


def levenberg_marquardt(
    residual_fn: ResidualFn,
    x0: Tensor,
    lower: Tensor | None = None,
    upper: Tensor | None = None,
    *,
    max_iterations: int = 100,
    cost_tolerance: float | Tensor = 0.0,
    rounding_cost: float | Tensor | None = None,
    gradient_tolerance: float = 1e-12,
    step_tolerance: float = 1e-12,
    reduction_tolerance: float = 0.0,
    reduction_floor: float | Tensor = 0.0,
    initial_damping: float = 1e-3,
    damping_range: tuple[float, float] = (1e-15, 1e15),
    compact_every: int | None = None,
    callback: Callback | None = None,
    together: Together | None = None,
    step: StepFn | None = None,
) -> LMResult:
    """Minimise ``0.5 * ||r_b(x_b)||^2`` for every problem ``b`` of a batch, inside a box.

    Steps solve ``(J^T J + lambda_b diag(J^T J)) h = -J^T r`` on the free variables (one
    Cholesky factorisation per iteration, Marquardt's scaling) and are projected into the
    box: a variable on a bound whose gradient pushes outward is held there (an active-set
    projected step), so minima on the box's faces are found as precisely as interior ones. A
    step is accepted when the actual decrease is a positive fraction of the one the linear
    model predicts; the damping then shrinks (Nielsen's rule), otherwise it grows, within
    ``damping_range``.

    Args:
        residual_fn: ``(x (b, m), index (b,)) -> (r (b, d), J (b, d, m))`` for the problems
            ``index`` of the batch at points ``x``. The solver never writes into what it
            returns.
        x0: ``(B, m)`` starting points, clamped into the box.
        lower, upper: ``(m,)`` or ``(B, m)`` bounds; ``None`` for unbounded.
        max_iterations: iteration limit per problem (status ``MAX_ITERATIONS``).
        cost_tolerance: ``COST`` once ``cost <= cost_tolerance``: a float or a ``(B,)`` tensor
            (the rounding floor of each problem's residual, :func:`rounding_floor`). Also
            ``COST`` once the decrease the model forecasts for a step at a damping that has not
            grown since the last accepted step is below the cost's resolution,
            ``4 eps cost + sqrt(2 rounding_cost) ||r||``: no step can gain (a minimum of
            nonzero cost, found to the dtype's precision).
        rounding_cost: a float or ``(B,)``, the cost of the residual's rounding noise (None:
            ``cost_tolerance``, the tolerance a rounding floor); give it where the tolerance
            is set above the rounding floor, to stop there and not earlier.
        gradient_tolerance: ``GRADIENT`` once the projected gradient norm is at most this.
        step_tolerance: ``STEP`` once an accepted step is
            ``<= step_tolerance * (||x|| + step_tolerance)``. Rejected steps never count.
        reduction_tolerance: ``COST`` once an accepted step lowers the cost by at most this
            fraction of it, where the cost is above ``reduction_floor``: progress too slow to be
            worth more iterations (0: never).
        reduction_floor: a float or ``(B,)``: below this cost the reduction test is off, so
            problems that near an exact fit converge to ``cost_tolerance`` however slowly.
        initial_damping: ``lambda_0``, the damping relative to ``diag(J^T J)``.
        damping_range: the damping's floor and ceiling. A rejected step at the ceiling is
            ``STALLED``: no step lowers the cost.
        compact_every: shrink the working set to the running problems every this many
            iterations (a host sync each time); every iteration while at most 64 remain.
            None: every iteration on the CPU, every 4 on an accelerator.
        callback: ``callback(state, iteration)`` after every iteration (copies the working set
            into full-batch tensors each time).
        together: rows that are starts of the same problems (:class:`Together`): judged as
            they stop, at each compaction of the working set; None: every row on its own.
        step: the iteration of the working set, :func:`iterate` on ``residual_fn`` or code
            that computes the same (a compiled one, :class:`~torch_psom.ik.compiled.Steps`);
            None: :func:`iterate`.

    Returns:
        :class:`LMResult` with per-problem values.
    """
    x0 = check_tensor("x0", x0, (None, None))
    B, m = x0.shape
    rules = _Rules(gradient_tolerance, step_tolerance, reduction_tolerance, damping_range)
    lo = _box(lower, float("-inf"), B, m, x0, "lower")
    hi = _box(upper, float("inf"), B, m, x0, "upper")
    state, limits = _start(
        residual_fn, x0, lo, hi, cost_tolerance, reduction_floor, initial_damping, rules,
        rounding_cost,
    )  # fmt: skip
    out = LMResult(*(t.clone() for t in (state.x, state.cost, state.grad_norm,
                                         state.iterations, state.status)))  # fmt: skip

    # The working set: rows `index` of the batch, with their own copies of the state.
    index = torch.arange(B, device=x0.device)
    if step is None:
        step = functools.partial(iterate, residual_fn)
    if compact_every is None:
        compact_every = 1 if x0.device.type == "cpu" else _ACCELERATOR_COMPACT
    solved = torch.zeros(B, dtype=torch.bool, device=x0.device)  # problems of `together`
    for iteration in range(max_iterations):
        # A small working set is checked every iteration: there a sync costs less than an
        # iteration of problems that have stopped.
        if iteration % compact_every == 0 or index.numel() <= _SMALL:
            if together is not None:
                state = _stop_together(state, index, together, solved)
            keep = torch.nonzero(state.status == Status.RUNNING).squeeze(1)  # the only host sync
            if keep.numel() == 0:
                break
            if keep.numel() < index.numel():
                _write(out, index, state)
                index = index[keep]
                state = _Iterate(*(t[keep] for t in state))
                limits = _Limits(*(t[keep] for t in limits))
        state = step(state, limits, index, rules)
        if callback is not None:
            _write(out, index, state)
            full_damping = torch.zeros_like(out.cost).index_put_((index,), state.damping)
            callback(
                LMState(out.x, out.cost, out.grad_norm, full_damping,
                        out.status == Status.RUNNING, out.iterations),
                iteration,
            )  # fmt: skip
    _write(out, index, state._replace(status=_finished(state.status)))
    return out


def _stop_together(state: _Iterate, index: Tensor, together: Together, solved: Tensor) -> _Iterate:
    """The working set (rows ``index (b,)`` of the batch) with the rows still running whose
    problem is solved marked ``SUPERSEDED``. The rows that stopped converged since the last
    compaction (those the working set still holds) are judged by ``together.solves``, and their
    problems that are solved marked in ``solved (B,)`` (in place)."""
    status = state.status
    ended = torch.nonzero(_converged(status)).squeeze(1)
    if ended.numel() > 0:
        rows = index[ended]
        result = LMResult(state.x[ended], state.cost[ended], state.grad_norm[ended],
                          state.iterations[ended], status[ended])  # fmt: skip
        solved[together.problem[rows[together.solves(result, rows)]]] = True
    cut = (status == int(Status.RUNNING)) & solved[together.problem[index]]
    return state._replace(status=status.masked_fill(cut, int(Status.SUPERSEDED)))


def _converged(status: Tensor) -> Tensor:
    """``status (b,)`` is a convergence (cost, gradient or step): ``(b,)`` bool."""
    return (status >= Status.COST) & (status <= Status.STEP)


def _finished(status: Tensor) -> Tensor:
    """``status (b,)`` with the problems still running marked ``MAX_ITERATIONS``."""
    return status.masked_fill(status == int(Status.RUNNING), int(Status.MAX_ITERATIONS))


def fixed_iterations(
    residual_fn: ResidualFn,
    x0: Tensor,
    lower: Tensor,
    upper: Tensor,
    *,
    iterations: int,
    max_iterations: int = 100,
    cost_tolerance: float | Tensor = 0.0,
    rounding_cost: float | Tensor | None = None,
    gradient_tolerance: float = 1e-12,
    step_tolerance: float = 1e-12,
    reduction_tolerance: float = 0.0,
    reduction_floor: float | Tensor = 0.0,
    initial_damping: float | Tensor = 1e-3,
) -> LMResult:
    """:func:`levenberg_marquardt` run for a fixed count of ``min(iterations, max_iterations)``
    iterations over the whole batch: no working set, no host sync, pure tensor code (the body
    of compiled solves). An iteration leaves a problem that has stopped as it is, so every
    problem that stops within the count ends exactly as :func:`levenberg_marquardt` ends it;
    the others keep status ``RUNNING`` (``MAX_ITERATIONS`` once the count is
    ``max_iterations``, as the loop marks them).

    Args:
        residual_fn, x0: as for :func:`levenberg_marquardt`.
        lower, upper: ``(B, m)`` bounds.
        iterations: how many iterations to run.
        max_iterations, cost_tolerance, rounding_cost, gradient_tolerance, step_tolerance,
            reduction_tolerance, reduction_floor, initial_damping: as for
            :func:`levenberg_marquardt` (``initial_damping`` may be a ``()`` tensor).

    Returns:
        :class:`LMResult`, ``status`` possibly ``RUNNING``.
    """
    rules = _Rules(gradient_tolerance, step_tolerance, reduction_tolerance)
    state, limits = _start(
        residual_fn, x0, lower, upper, cost_tolerance, reduction_floor, initial_damping, rules,
        rounding_cost,
    )  # fmt: skip
    index = torch.arange(x0.shape[0], device=x0.device)
    count = min(iterations, max_iterations)
    for _ in range(count):
        state = iterate(residual_fn, state, limits, index, rules)
    status = _finished(state.status) if count == max_iterations else state.status
    return LMResult(state.x, state.cost, state.grad_norm, state.iterations, status)


def _write(out: LMResult, index: Tensor, state: _Iterate) -> None:
    """Copy the working set's state into rows ``index`` of the full-batch result."""
    out.x[index] = state.x
    out.cost[index] = state.cost
    out.grad_norm[index] = state.grad_norm
    out.iterations[index] = state.iterations
    out.status[index] = state.status
