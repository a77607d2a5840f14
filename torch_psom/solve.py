"""Batched, bounded Levenberg–Marquardt for many small least-squares problems at once.

Every problem ``b`` of the batch minimises ``cost_b(x) = 0.5 * ||r_b(x)||^2`` over ``x_b`` in a box.
Damping, acceptance and termination are ``(B,)`` tensors updated with ``torch.where``: there is
no Python loop over the batch and no ``.item()`` per iteration. Problems that have stopped are
frozen by a mask; every ``compact_every`` iterations the working set shrinks to the problems
still running (one host sync), so stragglers do not make the whole batch pay.

Logging is not done here: an optional ``callback(state, iteration)`` sees the state after each
iteration (TensorBoard writers in :mod:`torch_psom.ik` are such callbacks).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypedDict

import torch
from torch import Tensor

from torch_psom._checks import check_tensor

# (x: (b, m), index: (b,) long into the batch) -> (residuals (b, d), Jacobian dr/dx (b, d, m))
ResidualFn = Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]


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
        converged: ``(B,)`` bool: stopped on a tolerance (cost, gradient or step), not on
            ``max_iterations`` or a damping blow-up. A converged problem is at a stationary
            point of its cost, not necessarily at cost zero.
    """

    x: Tensor
    cost: Tensor
    grad_norm: Tensor
    iterations: Tensor
    converged: Tensor


Callback = Callable[[LMState, int], None]


class Tolerances(TypedDict):
    """Keyword arguments of :func:`levenberg_marquardt` set by :func:`default_tolerances`."""

    gradient_tolerance: float
    step_tolerance: float
    reduction_tolerance: float


def default_tolerances(dtype: torch.dtype) -> Tolerances:
    """Tolerances suited to ``dtype``'s precision, as keyword arguments of
    :func:`levenberg_marquardt` (the cost floor is :func:`rounding_floor`)."""
    eps = torch.finfo(dtype).eps
    return Tolerances(
        gradient_tolerance=10 * eps,
        step_tolerance=eps**0.75,
        reduction_tolerance=4 * eps,
    )


def rounding_floor(scale: Tensor) -> Tensor:
    """The cost ``0.5 * ||r||^2`` below which a residual is rounding noise: ``(B,)``.

    ``scale: (B,)`` is ``sum_j p_j (1 + x_j^2)`` for the weighted values a residual compares;
    interpolation and subtraction leave errors of a few tens of ulps of those values.
    """
    eps = torch.finfo(scale.dtype).eps
    return 0.5 * (32 * eps) ** 2 * scale


def _projected_gradient(
    J: Tensor, r: Tensor, x: Tensor, lower: Tensor, upper: Tensor
) -> tuple[Tensor, Tensor]:
    """``J^T r`` with the components that push ``x`` out of the box removed, and that mask.

    Shapes: ``J (b, d, m)``, ``r (b, d)``, ``x, lower, upper (b, m)``; returns ``(b, m)`` twice.
    """
    g = (J.mT @ r[..., None])[..., 0]
    blocked = ((x <= lower) & (g > 0)) | ((x >= upper) & (g < 0))
    return torch.where(blocked, torch.zeros_like(g), g), blocked


def _free_step(JtJ: Tensor, g: Tensor, blocked: Tensor, damping: Tensor) -> tuple[Tensor, Tensor]:
    """Solve ``(J^T J + damping I) h = -g`` over the free variables, ``h = 0`` on the blocked.

    Shapes: ``JtJ (b, m, m)``, ``g (b, m)``, ``blocked (b, m)`` bool, ``damping (b,)``.
    Returns ``h (b, m)`` and the Cholesky ``info (b,)`` (nonzero: not positive definite).
    """
    free = (~blocked).to(JtJ.dtype)
    A = JtJ * free[:, :, None] * free[:, None, :]
    diagonal = damping[:, None] * free + (1 - free)  # identity rows for the blocked
    L, info = torch.linalg.cholesky_ex(A + torch.diag_embed(diagonal))
    h = torch.cholesky_solve(-(g * free)[..., None], L)[..., 0]
    return h, info


def levenberg_marquardt(
    residual_fn: ResidualFn,
    x0: Tensor,
    lower: Tensor | None = None,
    upper: Tensor | None = None,
    *,
    max_iterations: int = 100,
    cost_tolerance: float | Tensor = 0.0,
    gradient_tolerance: float = 1e-12,
    step_tolerance: float = 1e-12,
    reduction_tolerance: float = 1e-15,
    initial_damping: float = 1e-3,
    compact_every: int = 4,
    callback: Callback | None = None,
) -> LMResult:
    """Minimise ``0.5 * ||r_b(x_b)||^2`` for every problem ``b`` of a batch, inside a box.

    Steps solve ``(J^T J + lambda_b I) h = -J^T r`` on the free variables: a variable on a bound
    whose gradient pushes outward is held there (an active-set projected step), so minima on the
    box's faces are found as precisely as interior ones. A step is accepted when the actual
    decrease is a positive fraction of the one the linear model predicts; the damping then
    shrinks (Nielsen's rule), otherwise it grows.

    Args:
        residual_fn: ``(x (b, m), index (b,)) -> (r (b, d), J (b, d, m))`` for the problems
            ``index`` of the batch at points ``x``.
        x0: ``(B, m)`` starting points, clamped into the box.
        lower, upper: ``(m,)`` or ``(B, m)`` bounds; ``None`` for unbounded.
        max_iterations: iteration limit per problem.
        cost_tolerance: stop once ``cost <= cost_tolerance`` (an exact fit reached); a float
            or a ``(B,)`` tensor (the rounding floor of each problem's residual).
        gradient_tolerance: stop once the projected gradient norm ``<= gradient_tolerance``.
        step_tolerance: stop once a step, accepted or not, is
            ``<= step_tolerance * (||x|| + step_tolerance)``: ``x`` cannot move further (at a
            kink of a piecewise model, such as an LPSOM at a cell border, no step gains).
        reduction_tolerance: stop once the decrease the linear model predicts for the next step
            is ``<= reduction_tolerance * cost``: the precision of the dtype is exhausted.
        initial_damping: ``lambda_0 = initial_damping * max(diag(J^T J))`` per problem.
        compact_every: shrink the working set to the running problems every this many
            iterations (a host sync each time).
        callback: ``callback(state, iteration)`` after every iteration.

    Returns:
        :class:`LMResult` with per-problem values.
    """
    x0 = check_tensor("x0", x0, (None, None))
    B, m = x0.shape
    device, dtype = x0.device, x0.dtype
    inf = torch.tensor(float("inf"), dtype=dtype, device=device)
    lower = (-inf if lower is None else lower).expand(B, m)
    upper = (inf if upper is None else upper).expand(B, m)
    x = torch.minimum(torch.maximum(x0, lower), upper).clone()
    everyone = torch.arange(B, device=device)
    cost_tolerance = torch.as_tensor(cost_tolerance, dtype=dtype, device=device).expand(B)
    r, J = residual_fn(x, everyone)  # (B, d), (B, d, m)
    cost = 0.5 * r.square().sum(-1)
    g, blocked_all = _projected_gradient(J, r, x, lower, upper)  # kept up to date below
    grad_norm = g.norm(dim=-1)
    damping = initial_damping * torch.diagonal(J.mT @ J, dim1=-2, dim2=-1).amax(-1).clamp_min(1e-12)
    nu = torch.full_like(cost, 2.0)
    iterations = torch.zeros(B, dtype=torch.long, device=device)
    converged = (cost <= cost_tolerance) | (grad_norm <= gradient_tolerance)
    active = ~converged & torch.isfinite(cost)
    index = everyone
    eps = torch.finfo(dtype).eps

    for iteration in range(max_iterations):
        if iteration % compact_every == 0:
            index = torch.nonzero(active).squeeze(1)
            if index.numel() == 0:
                break
        xi, ri, Ji, lo, hi = x[index], r[index], J[index], lower[index], upper[index]
        gi, blocked = g[index], blocked_all[index]  # (b, m), at xi
        JtJ = Ji.mT @ Ji  # (b, m, m)
        h, _ = _free_step(JtJ, gi, blocked, damping[index])
        # A variable on a bound that the step would push outward is held there too.
        outward = ((xi <= lo) & (h < 0)) | ((xi >= hi) & (h > 0))
        blocked = blocked | outward
        h, info = _free_step(JtJ, gi, blocked, damping[index])
        x_trial = torch.minimum(torch.maximum(xi + h, lo), hi)
        h = x_trial - xi
        # The most any step could gain under the Gauss-Newton model, damping aside: when that
        # is below the dtype's resolution of the cost, the problem is solved as far as it can be.
        h_gn, info_gn = _free_step(JtJ, gi, blocked, JtJ.diagonal(dim1=-2, dim2=-1).amax(-1) * eps)
        best_gain = -0.5 * (gi * h_gn).sum(-1)
        r_trial, J_trial = residual_fn(x_trial, index)
        cost_trial = 0.5 * r_trial.square().sum(-1)
        # Predicted decrease of the Gauss-Newton model for the step actually taken (h is zero
        # on the blocked variables, so the full J^T J gives the free-variable model).
        predicted = -(gi * h).sum(-1) - 0.5 * (h * (JtJ @ h[..., None])[..., 0]).sum(-1)
        rho = (cost[index] - cost_trial) / predicted.clamp_min(torch.finfo(dtype).tiny)
        running = active[index]
        accept = running & (info == 0) & torch.isfinite(cost_trial) & (rho > 1e-4)
        accept = accept | (running & (cost_trial <= cost_tolerance[index]))

        shrink = torch.clamp(1 - (2 * rho - 1) ** 3, min=1 / 3)
        di, nui = damping[index], nu[index]
        di_new = torch.where(accept, di * shrink, di * nui)
        damping[index] = torch.where(running, di_new, di)
        nu[index] = torch.where(running & ~accept, 2 * nui, torch.where(accept, 2.0, nui))

        a2 = accept[:, None]
        x[index] = torch.where(a2, x_trial, xi)
        r[index] = torch.where(a2, r_trial, ri)
        J[index] = torch.where(a2[..., None], J_trial, Ji)
        cost[index] = torch.where(accept, cost_trial, cost[index])
        g_new, blocked_new = _projected_gradient(J[index], r[index], x[index], lo, hi)
        g[index], blocked_all[index] = g_new, blocked_new
        grad_norm[index] = g_new.norm(dim=-1)
        iterations[index] += running.long()

        small_step = h.norm(dim=-1) <= step_tolerance * (xi.norm(dim=-1) + step_tolerance)
        exhausted = (info_gn == 0) & (best_gain <= reduction_tolerance * cost[index])
        done = running & (
            (cost[index] <= cost_tolerance[index])
            | (grad_norm[index] <= gradient_tolerance)
            | small_step
            | exhausted
        )
        stalled = running & ~done & (damping[index] > 1e30)
        converged[index] = converged[index] | done
        active[index] = running & ~done & ~stalled

        if callback is not None:
            callback(LMState(x, cost, grad_norm, damping, active, iterations), iteration)

    return LMResult(x=x, cost=cost, grad_norm=grad_norm, iterations=iterations, converged=converged)


# (problems (r,) long, count) -> starting points (r, count', m), best first, count' <= count
StartsFn = Callable[[Tensor, int], Tensor]


def multistart(
    residual_fn: ResidualFn,
    starts_fn: StartsFn,
    starts: int,
    solved: Callable[[LMResult], Tensor],
    lower: Tensor | None = None,
    upper: Tensor | None = None,
    *,
    cost_tolerance: Tensor,
    callback: Callback | None = None,
    **options: Any,
) -> tuple[LMResult, Tensor]:
    """:func:`levenberg_marquardt` from the best start of every problem, then from its next
    starts only where the result so far is not ``solved``; the lowest cost wins.

    The further starts come in rounds that grow fourfold (starts 2-4, then 5-16, then 17-64,
    ...), each round only for the problems still unsolved: most false minima are left after
    the second or third start, and a round costs one batched solve.

    Args:
        residual_fn: as for :func:`levenberg_marquardt`, over the ``B`` problems.
        starts_fn: ``(problems (r,), count) -> (r, count', m)`` starting points, best first
            (``count' <= count`` where fewer exist).
        starts: how many starts a problem may use in all.
        solved: ``LMResult -> (B,)`` bool, the problems that need no further start (called on
            the full-batch result so far).
        lower, upper: bounds, as for :func:`levenberg_marquardt`.
        cost_tolerance: ``(B,)`` per-problem cost floor.
        callback: called on the first round's iterations.
        options: further keyword arguments of :func:`levenberg_marquardt`.

    Returns:
        ``(result, restarted)``: the best result per problem, with ``iterations`` summed over the
        starts it used, and ``(B,)`` bool marking the problems given further starts.
    """
    B = cost_tolerance.shape[0]
    everyone = torch.arange(B, device=cost_tolerance.device)
    result = levenberg_marquardt(
        residual_fn,
        starts_fn(everyone, 1)[:, 0],
        lower,
        upper,
        cost_tolerance=cost_tolerance,
        callback=callback,
        **options,
    )
    restarted = torch.zeros(B, dtype=torch.bool, device=cost_tolerance.device)
    used = 1
    while used < starts:
        retry = torch.nonzero(~solved(result)).squeeze(1)
        if retry.numel() == 0:
            break
        upto = min(4 * used, starts)
        extra = starts_fn(retry, upto)[:, used:]  # (r, c, m): the starts not tried yet
        r, c, m = extra.shape
        if c == 0:
            break
        restarted[retry] = True
        problem = retry.repeat_interleave(c)

        def restart_residual(
            x: Tensor, rows: Tensor, problem: Tensor = problem
        ) -> tuple[Tensor, Tensor]:
            return residual_fn(x, problem[rows])

        more = levenberg_marquardt(
            restart_residual,
            extra.reshape(r * c, m),
            lower,
            upper,
            cost_tolerance=cost_tolerance[problem],
            **options,
        )
        costs = torch.cat([result.cost[retry, None], more.cost.reshape(r, c)], 1)
        best = costs.argmin(1)
        better = best > 0
        rows = retry[better]
        pick = (torch.arange(r, device=retry.device) * c + best - 1)[better]
        result.x[rows] = more.x[pick]
        result.cost[rows] = more.cost[pick]
        result.grad_norm[rows] = more.grad_norm[pick]
        result.converged[rows] = more.converged[pick]
        result.iterations[retry] += more.iterations.reshape(r, c).sum(1)
        used = upto
    return result, restarted
