from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torch_psom import lagrange, nodes


@pytest.mark.parametrize("layout", ["uniform", "chebyshev"])
@pytest.mark.parametrize("q", [2, 3, 8])
def test_nodes_are_increasing_and_include_both_ends(layout: str, q: int) -> None:
    a = nodes(-0.3, 1.7, q, layout)
    assert a.shape == (q,) and a.dtype == torch.float64
    assert a[0] == -0.3 and a[-1] == 1.7
    assert bool((a[1:] > a[:-1]).all())


def test_uniform_nodes_are_equally_spaced() -> None:
    a = nodes(0.0, 7.0, 8, "uniform")
    torch.testing.assert_close(a, torch.arange(8, dtype=torch.float64))


def test_chebyshev_nodes_are_the_lobatto_points() -> None:
    q = 6
    expected = [-math.cos(math.pi * j / (q - 1)) for j in range(q)]
    torch.testing.assert_close(nodes(-1.0, 1.0, q, "chebyshev").tolist(), expected)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"low": 1.0, "high": 1.0, "q": 4}, "low, high"),
        ({"low": 0.0, "high": float("nan"), "q": 4}, "low, high"),
        ({"low": 0.0, "high": 1.0, "q": 1}, "q: expected at least 2"),
        ({"low": 0.0, "high": 1.0, "q": 4, "layout": "gauss"}, "layout"),
    ],
)
def test_nodes_bad_input(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        nodes(**kwargs)


def test_nodes_q_must_be_int() -> None:
    with pytest.raises(TypeError, match="q: expected an int"):
        nodes(0.0, 1.0, 4.0)  # type: ignore[arg-type]


@pytest.mark.parametrize("layout", ["uniform", "chebyshev"])
def test_basis_is_the_identity_on_the_nodes(layout: str) -> None:
    a = nodes(-2.0, 3.0, 7, layout)
    values, _ = lagrange(a, a)
    assert torch.equal(values, torch.eye(7, dtype=torch.float64))  # exact, no 0/0


def test_derivative_on_nodes_is_finite_and_matches_autograd() -> None:
    a = torch.tensor([0.0, 0.3, 1.1, 1.5, 2.6], dtype=torch.float64)
    s = torch.cat([a, torch.linspace(0.0, 2.6, 17, dtype=torch.float64)])
    _, d = lagrange(s, a, derivative=True)
    assert d is not None and bool(torch.isfinite(d).all())
    for i in range(a.numel()):
        grad = torch.autograd.functional.jacobian(lambda z, i=i: lagrange(z, a)[0][:, i], s)
        torch.testing.assert_close(d[:, i], grad.diagonal(), atol=1e-12, rtol=0)


def test_basis_reproduces_polynomials_of_lower_degree(generator: torch.Generator) -> None:
    a = torch.sort(torch.rand(6, generator=generator, dtype=torch.float64)).values * 4 - 2
    coeffs = torch.randn(6, generator=generator, dtype=torch.float64)
    s = torch.linspace(-3.0, 3.0, 41, dtype=torch.float64)  # also outside the nodes

    def poly(x: torch.Tensor) -> torch.Tensor:
        return sum(c * x**k for k, c in enumerate(coeffs))  # type: ignore[return-value]

    def dpoly(x: torch.Tensor) -> torch.Tensor:
        return sum(k * c * x ** (k - 1) for k, c in enumerate(coeffs) if k)  # type: ignore[return-value]

    values, d = lagrange(s, a, derivative=True)
    assert d is not None
    torch.testing.assert_close(values @ poly(a), poly(s), atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(d @ poly(a), dpoly(s), atol=1e-8, rtol=1e-8)


def test_basis_batched_nodes_broadcast_per_point() -> None:
    a = torch.tensor([[0.0, 1.0, 2.0], [10.0, 11.0, 13.0]], dtype=torch.float64)
    s = torch.tensor([1.0, 13.0], dtype=torch.float64)
    values, _ = lagrange(s, a)
    torch.testing.assert_close(values, torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]).double())


@settings(max_examples=60, deadline=None)
@given(
    q=st.integers(2, 9),
    seed=st.integers(0, 2**31 - 1),
    s=st.floats(-1.5, 1.5, allow_nan=False),
)
def test_partition_of_unity(q: int, seed: int, s: float) -> None:
    g = torch.Generator().manual_seed(seed)
    gaps = torch.rand(q, generator=g, dtype=torch.float64) + 0.05
    a = torch.cumsum(gaps, 0)
    a = (a - a[0]) / (a[-1] - a[0]) * 2 - 1  # strictly increasing on [-1, 1]
    values, d = lagrange(torch.tensor([s], dtype=torch.float64), a, derivative=True)
    assert d is not None
    scale = values.abs().sum().item()  # the Lebesgue function bounds the rounding
    assert abs(values.sum().item() - 1.0) <= 1e-12 * max(1.0, scale) * q
    assert abs(d.sum().item()) <= 1e-10 * max(1.0, d.abs().sum().item()) * q
