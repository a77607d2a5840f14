from __future__ import annotations

import pytest
import torch

from torch_psom.solve import LMState, levenberg_marquardt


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
