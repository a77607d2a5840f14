from __future__ import annotations

import pytest
import torch

from torch_psom.multistart import multistart
from torch_psom.solve import (
    LMState,
    Status,
    Together,
    _unrolled_cholesky_solve,
    levenberg_marquardt,
)


def rosenbrock(a: torch.Tensor, b: torch.Tensor):
    """Per-problem Rosenbrock residuals r = (a - x, sqrt(b) (y - x^2)); minimum at (a, a^2)."""

    def residual(x: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ai, bi = a[index], b[index].sqrt()
        r = torch.stack([ai - x[:, 0], bi * (x[:, 1] - x[:, 0] ** 2)], -1)
        zero = torch.zeros_like(ai)
        J = torch.stack(
            [torch.stack([-torch.ones_like(ai), zero], -1),
             torch.stack([-2 * bi * x[:, 0], bi], -1)], -2)  # fmt: skip
        return r, J

    return residual


def test_batched_rosenbrock_each_problem_its_own_minimum(generator: torch.Generator) -> None:
    B = 257
    a = torch.rand(B, generator=generator, dtype=torch.float64) * 2 - 1
    b = torch.rand(B, generator=generator, dtype=torch.float64) * 99 + 1
    x0 = torch.randn(B, 2, generator=generator, dtype=torch.float64)
    out = levenberg_marquardt(rosenbrock(a, b), x0, max_iterations=200, cost_tolerance=1e-30)
    assert bool(out.converged.all())
    torch.testing.assert_close(out.x, torch.stack([a, a**2], -1), atol=1e-10, rtol=0)
    assert out.iterations.max() < 200 and out.iterations.min() >= 1
    # Problems converge after different numbers of iterations: the masks froze the early ones.
    assert out.iterations.unique().numel() > 3


def test_minimum_on_a_bound_is_found_and_bounds_hold(generator: torch.Generator) -> None:
    B = 64
    a = torch.full((B,), 0.8, dtype=torch.float64)
    b = torch.full((B,), 10.0, dtype=torch.float64)
    lower = torch.tensor([-2.0, -2.0], dtype=torch.float64)
    upper = torch.tensor([0.5, 2.0], dtype=torch.float64)  # the free minimum (0.8, 0.64) is outside
    x0 = torch.rand(B, 2, generator=generator, dtype=torch.float64) * 2 - 1.5
    out = levenberg_marquardt(rosenbrock(a, b), x0, lower, upper, max_iterations=300)
    assert bool(out.converged.all())
    assert bool((out.x >= lower).all() and (out.x <= upper).all())
    # On the face x = 0.5 the cost is minimised by y = 0.25.
    torch.testing.assert_close(out.x, torch.tensor([[0.5, 0.25]]).double().expand(B, 2))
    assert out.grad_norm.max() < 1e-7  # stationary on the face, to the cost's resolution


def test_iteration_limit_is_not_convergence() -> None:
    a = torch.tensor([1.0], dtype=torch.float64)
    b = torch.tensor([100.0], dtype=torch.float64)
    out = levenberg_marquardt(
        rosenbrock(a, b), torch.tensor([[-1.5, 2.0]]).double(), max_iterations=2
    )
    assert not bool(out.converged[0]) and int(out.iterations[0]) == 2
    assert out.status.tolist() == [Status.MAX_ITERATIONS]


def test_a_wrong_sign_jacobian_stalls_and_is_not_converged() -> None:
    # r = x - 1 with J = -1: every step goes uphill and is rejected; the damping climbs to its
    # ceiling. Rejected steps, however small, are not convergence.
    def residual(x: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return x - 1.0, -torch.ones(x.shape[0], 1, 1, dtype=x.dtype)

    seen: list[torch.Tensor] = []
    x0 = torch.tensor([[3.0], [-2.0]], dtype=torch.float64)
    out = levenberg_marquardt(
        residual, x0, max_iterations=200, callback=lambda s, i: seen.append(s.damping.clone())
    )
    assert out.status.tolist() == [Status.STALLED, Status.STALLED]
    assert not bool(out.converged.any())
    assert torch.equal(out.x, x0)  # never moved: no step was accepted
    assert out.iterations.max() < 200  # gave up once the damping hit its ceiling
    damping = torch.stack(seen)
    assert bool((damping <= 1e15 * 1.0).all()) and bool((damping > 0).all())  # J^T J = 1


def test_statuses_say_why_each_problem_stopped() -> None:
    def residual(x: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # Problem 0: r = x - 1 (an exact fit). Problem 1: r = (x - 1, 2) (a minimum of cost 2).
        target = torch.tensor([1.0, 1.0], dtype=x.dtype)[index]
        offset = torch.tensor([0.0, 2.0], dtype=x.dtype)[index]
        r = torch.stack([x[:, 0] - target, offset], -1)
        J = torch.tensor([[1.0], [0.0]], dtype=x.dtype).expand(x.shape[0], 2, 1)
        return r, J

    x0 = torch.tensor([[5.0], [5.0]], dtype=torch.float64)
    out = levenberg_marquardt(residual, x0, cost_tolerance=1e-20)
    assert out.status[0] == Status.COST and out.cost[0] <= 1e-20
    assert out.status[1] in (Status.COST, Status.GRADIENT, Status.STEP)
    assert bool(out.converged.all())
    torch.testing.assert_close(out.x, torch.ones(2, 1, dtype=torch.float64))
    torch.testing.assert_close(out.cost[1], torch.tensor(2.0, dtype=torch.float64))


def test_the_solver_never_writes_into_what_the_residual_returned(generator) -> None:
    returned: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = []
    inner = rosenbrock(torch.rand(16, generator=generator, dtype=torch.float64),
                       torch.full((16,), 10.0, dtype=torch.float64))  # fmt: skip

    def residual(x: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r, J = inner(x, index)
        returned.append((r, J, r.clone(), J.clone()))
        return r, J

    levenberg_marquardt(residual, torch.zeros(16, 2, dtype=torch.float64), compact_every=1)
    assert len(returned) > 3
    assert all(torch.equal(r, r0) and torch.equal(J, J0) for r, J, r0, J0 in returned)


def test_multistart_with_bounds_per_problem(generator) -> None:
    # r = cos(x) - a: each problem's box [2 pi k - 0.5, 2 pi k + 2.5] holds one root, and its
    # first start, x = 2 pi k, is a stationary point of the cost (the top of cos) left at once.
    B = 40
    a = torch.rand(B, generator=generator, dtype=torch.float64) * 1.6 - 0.8
    centre = (torch.arange(B, dtype=torch.float64) % 5 - 2) * 2 * torch.pi
    lower, upper = (centre - 0.5)[:, None], (centre + 2.5)[:, None]

    def residual(x: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.cos(x) - a[index, None], -torch.sin(x)[..., None]

    def starts(rows: torch.Tensor, count: int) -> tuple[torch.Tensor, None]:
        offsets = torch.tensor([0.0, 1.5, 2.2, -0.3], dtype=torch.float64)[:count]
        return centre[rows, None, None] + offsets[None, :, None], None

    solved = lambda result, rows: result.cost <= 1e-20  # noqa: E731
    floor = torch.full((B,), 1e-24, dtype=torch.float64)
    result, restarted = multistart(residual, starts, 4, solved, lower, upper, cost_tolerance=floor)
    assert bool(restarted.all())  # every first start stopped on the top of cos
    assert bool(((result.x >= lower) & (result.x <= upper)).all())  # restarts kept their boxes
    torch.testing.assert_close(torch.cos(result.x[:, 0]), a, atol=1e-10, rtol=0)
    torch.testing.assert_close(result.x[:, 0], centre + torch.acos(a), atol=1e-8, rtol=0)


def test_callback_sees_every_iteration_and_monotone_costs(generator: torch.Generator) -> None:
    a = torch.rand(8, generator=generator, dtype=torch.float64)
    b = torch.full((8,), 100.0, dtype=torch.float64)
    seen: list[tuple[int, torch.Tensor, torch.Tensor]] = []

    def callback(state: LMState, iteration: int) -> None:
        seen.append((iteration, state.cost.clone(), state.active.clone()))

    x0 = torch.full((8, 2), -1.0, dtype=torch.float64)
    out = levenberg_marquardt(rosenbrock(a, b), x0, max_iterations=500, callback=callback)
    assert [i for i, _, _ in seen] == list(range(len(seen)))
    costs = torch.stack([c for _, c, _ in seen])
    assert bool((costs[1:] <= costs[:-1]).all())  # accepted steps only ever lower the cost
    assert not bool(seen[-1][2].any()) and bool(out.converged.all())


def test_x0_shape_is_checked() -> None:
    with pytest.raises(ValueError, match=r"x0: expected shape \(\*, \*\)"):
        levenberg_marquardt(lambda x, i: (x, x[:, :, None]), torch.zeros(3))


def test_bounds_of_the_wrong_shape_are_refused() -> None:
    with pytest.raises(ValueError, match=r"lower: expected shape \(2,\) or \(3, 2\), got \(3,\)"):
        levenberg_marquardt(
            rosenbrock(torch.zeros(3).double(), torch.ones(3).double()),
            torch.zeros(3, 2, dtype=torch.float64),
            lower=torch.zeros(3, dtype=torch.float64),
        )


def test_multistart_skips_the_starts_not_worth_a_solve() -> None:
    # r = x - 2 from x = 0 converges at once; the test asks for a second start anyway (it never
    # calls a problem solved) and marks every further start not worth a solve.
    calls: list[int] = []

    def residual(x: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        calls.append(x.shape[0])
        return x - 2.0, torch.ones(x.shape[0], 1, 1, dtype=x.dtype)

    def starts(rows: torch.Tensor, count: int) -> tuple[torch.Tensor, torch.Tensor]:
        points = torch.zeros(rows.shape[0], count, 1, dtype=torch.float64)
        worth = torch.zeros(rows.shape[0], count, dtype=torch.bool)
        worth[:, 0] = True
        return points, worth

    never = lambda result, rows: torch.zeros_like(result.cost, dtype=torch.bool)  # noqa: E731
    result, restarted = multistart(residual, starts, 8, never,
                                   cost_tolerance=torch.zeros(3, dtype=torch.float64))  # fmt: skip
    assert max(calls) == 3 and not bool(restarted.any())  # only the first round ran
    torch.testing.assert_close(result.x, torch.full((3, 1), 2.0, dtype=torch.float64))


@pytest.mark.parametrize("m", [1, 6, 7])
def test_the_unrolled_cholesky_of_compiled_solves_is_lapacks(m: int, generator) -> None:
    M = torch.randn(5, m, m, generator=generator, dtype=torch.float64)
    A = M @ M.mT + 0.1 * torch.eye(m, dtype=torch.float64)
    b = torch.randn(5, m, generator=generator, dtype=torch.float64)
    A[3] = -A[3]  # not positive definite: flagged as cholesky_ex flags it
    x, info = _unrolled_cholesky_solve(A, b)
    assert torch.equal(info, torch.linalg.cholesky_ex(A).info.clamp(max=1))
    ok = info == 0
    torch.testing.assert_close(x[ok], torch.linalg.solve(A[ok], b[ok]), rtol=1e-10, atol=1e-12)


def test_starts_solved_together_stop_at_their_problems_first_solution() -> None:
    # Rows 0 and 1 are starts of problem 0, row 2 the only start of problem 1: row 0 starts at
    # the minimum's doorstep, rows 1 and 2 far down Rosenbrock's valley.
    a = torch.ones(3, dtype=torch.float64)
    b = torch.full((3,), 100.0, dtype=torch.float64)
    x0 = torch.tensor([[1.001, 1.0], [-1.2, 1.0], [-1.2, 1.0]], dtype=torch.float64)
    solves = lambda result, rows: result.cost <= 1e-20  # noqa: E731
    alone = levenberg_marquardt(rosenbrock(a, b), x0, max_iterations=500)
    together = Together(torch.tensor([0, 0, 1]), solves)
    out = levenberg_marquardt(rosenbrock(a, b), x0, max_iterations=500, together=together)
    assert bool(alone.converged.all()) and int(alone.iterations[1]) > int(alone.iterations[0]) + 5
    assert out.status.tolist() == [alone.status[0], Status.SUPERSEDED, alone.status[2]]
    assert not bool(out.converged[1])  # cut short, not a solution
    # Stopped at the compaction after its sibling's solution (every iteration on the CPU).
    assert int(out.iterations[1]) == int(out.iterations[0])
    torch.testing.assert_close(out.x[[0, 2]], alone.x[[0, 2]], rtol=0, atol=0)


@pytest.mark.parametrize("choose", [False, True])
def test_multistart_stops_a_problems_starts_at_its_first_solution(choose: bool) -> None:
    # r = ((x - 2)(x + 1), 0.1 (x + 1)): a root at -1 and a false minimum near 2. From x = 1e3
    # the first start ends at the false minimum; the further starts are 1e4 (farther, slower)
    # and -1.01 (the root at once). The second stops when the third solves the problem, unless
    # `choose` picks among all of a round's ends (here: the largest x).
    B = 4

    def residual(x: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r = torch.cat([(x - 2) * (x + 1), 0.1 * (x + 1)], -1)
        return r, torch.stack([2 * x - 1, torch.full_like(x, 0.1)], -2)

    def starts(rows: torch.Tensor, count: int) -> tuple[torch.Tensor, None]:
        points = torch.tensor([1e3, 1e4, -1.01, 0.0], dtype=torch.float64)[:count]
        return points[None, :, None].expand(rows.shape[0], count, 1), None

    first = levenberg_marquardt(residual, torch.full((B, 1), 1e3, dtype=torch.float64))
    alone = levenberg_marquardt(residual, torch.tensor([[1e4], [-1.01]], dtype=torch.float64))
    assert int(alone.iterations[0]) > int(alone.iterations[1]) + 5
    assert float(first.x[0, 0]) > 1.9  # the false minimum
    expected_x = first.x.clone() if choose else torch.full((B, 1), -1.0, dtype=torch.float64)
    later = alone.iterations.sum() if choose else 2 * alone.iterations[1]
    expected_iterations = (first.iterations + later).tolist()
    solves = lambda result, rows: result.cost <= 1e-20  # noqa: E731
    largest = lambda rows, x, cost: x[..., 0].argmax(1)  # noqa: E731
    result, restarted = multistart(
        residual, starts, 3, solves, cost_tolerance=torch.zeros(B, dtype=torch.float64),
        first=first, choose=largest if choose else None,
    )  # fmt: skip
    assert bool(restarted.all())
    torch.testing.assert_close(result.x, expected_x, rtol=0, atol=1e-6)
    assert result.iterations.tolist() == expected_iterations
