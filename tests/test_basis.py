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


def _basis(kind: str):
    from torch_psom.basis import FourierBasis, LagrangeBasis, PolynomialBasis

    if kind == "fourier":
        return FourierBasis(-0.4, 2.1, 3)
    if kind == "polynomial":
        return PolynomialBasis(0.2, 0.9, 4)
    return LagrangeBasis(nodes(-0.4, 2.1, 6), local=4 if kind == "lpsom" else None)


@pytest.mark.parametrize("kind", ["fourier", "polynomial", "lagrange", "lpsom"])
def test_every_basis_derivative_matches_autograd(kind: str, generator) -> None:
    basis = _basis(kind)
    s = float(basis.low) + float(basis.high - basis.low) * torch.rand(
        40, generator=generator, dtype=torch.float64
    )
    values, slopes = basis.values_and_derivatives(s)
    assert values.shape == slopes.shape == (40, basis.size)
    torch.testing.assert_close(basis(s), values, rtol=0, atol=0)
    for i in range(basis.size):
        auto = torch.autograd.functional.jacobian(lambda z, i=i: basis(z)[:, i], s).diagonal()
        torch.testing.assert_close(slopes[:, i], auto, atol=1e-10, rtol=1e-10)


def test_fourier_basis_spans_trigonometric_polynomials(generator) -> None:
    from torch_psom.basis import FourierBasis

    basis = FourierBasis(-1.0, 2.5, 2)
    s = torch.linspace(-3.0, 6.0, 50, dtype=torch.float64)  # also outside the domain: periodic
    target = 0.3 + 1.2 * torch.cos(s) - 0.7 * torch.sin(s) + 0.25 * torch.cos(2 * s + 0.4)
    coeffs = torch.linalg.lstsq(basis(s), target[:, None]).solution
    torch.testing.assert_close((basis(s) @ coeffs)[:, 0], target, atol=1e-12, rtol=0)
    torch.testing.assert_close(basis(s + 2 * math.pi), basis(s), atol=1e-12, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("count", [6, 8])
@pytest.mark.parametrize(
    ("low", "high"),
    [(-1.0, 2.0), (-2.9, 2.9), (-math.pi + 1e-9, math.pi - 1e-9), (0.3, 0.3 + 2 * math.pi),
     (-2 * math.pi, 2 * math.pi), (-4.0, 5.5)],
)  # fmt: skip
def test_fourier_anchors_leave_no_angle_of_the_axis_far_from_one(
    low: float, high: float, count: int, dtype: torch.dtype
) -> None:
    """Evenly spaced angles about the domain's centre: the middles of count equal parts where
    it is narrower than a turn, a 1/count turn apart where it spans a turn or more, distinct
    around the circle and none on a limit, so no angle the axis takes is farther than half
    their spacing from one."""
    from torch_psom.basis import FourierBasis

    anchors = FourierBasis(low, high, 1, dtype=dtype).anchors(count).double()
    slack = 1e-5 if dtype == torch.float32 else 1e-12
    assert anchors.shape == (count,)
    expected = min(high - low, 2 * math.pi) / count
    assert bool((anchors > low + expected / 4).all() and (anchors < high - expected / 4).all())
    spacing = anchors.diff()
    torch.testing.assert_close(spacing, torch.full_like(spacing, expected), atol=slack, rtol=0)
    torch.testing.assert_close(anchors.mean(), torch.tensor((low + high) / 2).double())

    def apart(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:  # on the circle
        return (torch.remainder(x[:, None] - y + math.pi, 2 * math.pi) - math.pi).abs()

    distinct = apart(anchors, anchors) + 10 * torch.eye(count, dtype=torch.float64)
    assert float(distinct.min()) >= min(expected, 2 * math.pi / count) - 1e-4
    angles = torch.linspace(low, high, 4001, dtype=torch.float64)
    assert float(apart(angles, anchors).amin(1).max()) <= expected / 2 + 1e-4


@pytest.mark.parametrize(
    ("kind", "counts"),
    [("fourier", [8, 8, 6, 6, 5, 4, 3]), ("polynomial", [8, 8, 8, 8, 5, 4, 3])],
)
def test_a_grid_takes_fewer_anchors_per_axis_as_it_has_more_axes(kind: str, counts) -> None:
    """Evenly spaced angles: 8 per axis up to 2 axes, 6 for 3 and 4 (a composite search scores
    both virtual robots' anchors against each other); Chebyshev-Lobatto points 8 up to 4 axes;
    then a grid near 4096 points."""
    from torch_psom import PSOM
    from torch_psom.basis import FourierBasis, PolynomialBasis

    kinds = {"fourier": FourierBasis, "polynomial": PolynomialBasis}
    for dim, count in enumerate(counts, start=1):
        axes = [kinds[kind](-1.0, 1.0, 1) for _ in range(dim)]
        psom = PSOM(axes, torch.zeros(*[a.size for a in axes], 2, dtype=torch.float64))
        assert [a.shape[0] for a in psom.anchor_axes()] == [count] * dim


def test_polynomial_basis_is_chebyshev_on_its_domain() -> None:
    from torch_psom.basis import PolynomialBasis

    basis = PolynomialBasis(1.0, 3.0, 3)
    s = torch.tensor([1.0, 1.5, 2.0, 3.0], dtype=torch.float64)
    x = s - 2.0  # the domain mapped onto [-1, 1]
    expected = torch.stack([torch.ones_like(x), x, 2 * x**2 - 1, 4 * x**3 - 3 * x], -1)
    torch.testing.assert_close(basis(s), expected, atol=1e-15, rtol=0)


def test_local_lagrange_basis_is_the_subgrid_of_its_window() -> None:
    # An LPSOM axis of 7 nodes, window 4: inside the cell [a_3, a_4] the basis is the Lagrange
    # basis of nodes a_2..a_5, placed at their indices, zero elsewhere.
    from torch_psom.basis import LagrangeBasis

    a = nodes(0.0, 6.0, 7, "uniform")
    basis = LagrangeBasis(a, local=4)
    s = torch.tensor([3.2, 3.9], dtype=torch.float64)
    values, slopes = basis.values_and_derivatives(s)
    window, window_slopes = lagrange(s, a[2:6], derivative=True)
    torch.testing.assert_close(values[:, 2:6], window, rtol=0, atol=1e-15)
    torch.testing.assert_close(slopes[:, 2:6], window_slopes, rtol=0, atol=1e-14)
    assert bool((values[:, [0, 1, 6]] == 0).all()) and bool((slopes[:, [0, 1, 6]] == 0).all())
    # At the borders the window shifts inward.
    edge, _ = basis.values_and_derivatives(torch.tensor([0.3, 5.8], dtype=torch.float64))
    assert bool((edge[0, 4:] == 0).all()) and bool((edge[1, :3] == 0).all())


def test_caches_follow_dtype_and_are_rebuilt_on_load() -> None:
    from torch_psom.basis import LagrangeBasis

    basis = LagrangeBasis(nodes(0.0, 1.0, 5))
    assert set(basis.state_dict()) == {"nodes", "_extra_state"}  # caches are not saved
    moved = LagrangeBasis(nodes(0.0, 1.0, 5)).float()
    assert moved.differentiation.dtype == torch.float32
    other = LagrangeBasis(nodes(-2.0, 3.0, 5, "uniform"))
    other.load_state_dict(basis.state_dict())
    s = torch.tensor([0.37], dtype=torch.float64)
    torch.testing.assert_close(
        other.values_and_derivatives(s)[1], basis.values_and_derivatives(s)[1], rtol=0, atol=0
    )
