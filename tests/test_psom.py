from __future__ import annotations

import itertools

import pytest
import torch

import torch_psom.psom as psom_module
from tests.conftest import TOLERANCE
from torch_psom import PSOM, nodes
from torch_psom.basis import FourierBasis, LagrangeBasis, PolynomialBasis

RANGES = [(-0.5, 1.0), (0.3, 1.8), (-1.0, 1.0)]
LINKS = (0.4, 0.3, 0.15)


def planar_arm(theta: torch.Tensor) -> torch.Tensor:
    """(x, y, phi) of a planar 3R arm, written independently of the library: (..., 3)."""
    c = torch.cumsum(theta, -1)
    x = sum(length * torch.cos(c[..., i]) for i, length in enumerate(LINKS))
    y = sum(length * torch.sin(c[..., i]) for i, length in enumerate(LINKS))
    return torch.stack([x, y, c[..., 2]], -1)  # type: ignore[list-item]


def grid_points(axes: list[torch.Tensor]) -> torch.Tensor:
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)


def arm_psom(q: int = 8, layout: str = "uniform", local: int | None = None, **kw) -> PSOM:
    axes = [nodes(lo, hi, q, layout, **kw) for lo, hi in RANGES]
    S = grid_points(axes)
    return PSOM(axes, torch.cat([planar_arm(S), S], -1), local=local)


def random_joints(n: int, generator: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    lo = torch.tensor([r[0] for r in RANGES], dtype=dtype)
    hi = torch.tensor([r[1] for r in RANGES], dtype=dtype)
    return lo + (hi - lo) * torch.rand(n, 3, generator=generator, dtype=dtype)


@pytest.mark.parametrize("local", [None, 2, 3, 4])
@pytest.mark.parametrize("layout", ["uniform", "chebyshev"])
def test_reference_vectors_are_reproduced_at_their_nodes(local: int | None, layout: str) -> None:
    psom = arm_psom(q=6, layout=layout, local=local)
    S = grid_points(psom.nodes)
    torch.testing.assert_close(psom(S), psom.weights, atol=1e-12, rtol=0)


def _random_grid(generator: torch.Generator, sizes: tuple[int, ...]) -> list[torch.Tensor]:
    axes = []
    for q in sizes:
        gaps = torch.rand(q, generator=generator, dtype=torch.float64) + 0.2
        a = torch.cumsum(gaps, 0)
        axes.append(a - a.mean())
    return axes


def _tensor_polynomial(s: torch.Tensor, coeffs: torch.Tensor) -> torch.Tensor:
    """sum_{i,j,k} c[i,j,k,:] s0^i s1^j s2^k for coeffs (I, J, K, d): (..., d)."""
    powers = [s[..., a, None] ** torch.arange(coeffs.shape[a], dtype=s.dtype) for a in range(3)]
    return torch.einsum("...i,...j,...k,ijkd->...d", *powers, coeffs)


@pytest.mark.parametrize(("sizes", "local"), [((5, 6, 4), None), ((7, 6, 8), 4), ((6, 5, 7), 3)])
def test_polynomial_reproduction(
    sizes: tuple[int, ...], local: int | None, generator: torch.Generator
) -> None:
    axes = _random_grid(generator, sizes)
    degree = sizes if local is None else (local,) * 3  # per-axis number of coefficients
    coeffs = torch.randn(*degree, 2, generator=generator, dtype=torch.float64) * 0.3
    psom = PSOM(axes, _tensor_polynomial(grid_points(axes), coeffs), local=local)
    lower, upper = psom.bounds()
    s = lower + (upper - lower) * torch.rand(500, 3, generator=generator, dtype=torch.float64)
    expected = _tensor_polynomial(s, coeffs)
    torch.testing.assert_close(psom(s), expected, atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize("local", [None, 4])
def test_interpolation_is_not_trivially_exact_off_the_nodes(local: int | None) -> None:
    # A function that is not a low-degree polynomial is only approximated: guards the tests above.
    psom = arm_psom(q=4, local=local)
    s = torch.tensor([[0.1, 1.0, 0.3]], dtype=torch.float64)
    err = (psom(s)[:, :3] - planar_arm(s)).abs().max()
    assert 1e-6 < err < 1e-2


@pytest.mark.parametrize("local", [None, 4])
def test_analytic_jacobian_matches_autograd(local: int | None, generator: torch.Generator) -> None:
    psom = arm_psom(q=7, layout="chebyshev", local=local)
    s = random_joints(6, generator)

    def w(z: torch.Tensor) -> torch.Tensor:
        return psom(z)

    reference = torch.autograd.functional.jacobian(w, s)  # (6, d, 6, m)
    reference = reference.diagonal(dim1=0, dim2=2).permute(2, 0, 1)
    torch.testing.assert_close(psom.jacobian(s), reference, atol=1e-12, rtol=1e-10)


def test_any_leading_batch_shape(generator: torch.Generator) -> None:
    psom = arm_psom(q=5)
    s = random_joints(24, generator).reshape(2, 3, 4, 3)
    w, J = psom.value_and_jacobian(s)
    assert w.shape == (2, 3, 4, 6) and J.shape == (2, 3, 4, 6, 3)
    torch.testing.assert_close(w.reshape(24, 6), psom(s.reshape(24, 3)))


def test_evaluation_in_chunks_equals_one_pass(
    monkeypatch: pytest.MonkeyPatch, generator: torch.Generator
) -> None:
    psom = arm_psom(q=6, local=4)
    s = random_joints(300, generator)
    whole = psom.value_and_jacobian(s)
    monkeypatch.setattr(psom_module, "_CHUNK_ELEMENTS", 1000)
    chunked = psom.value_and_jacobian(s)
    for a, b in zip(whole, chunked, strict=True):
        torch.testing.assert_close(a, b, atol=0, rtol=0)


@pytest.mark.parametrize("local", [None, 4])
def test_local_subgrid_follows_the_query(local: int | None) -> None:
    # Each query of a batch sits in its own subgrid; a batch equals the queries one by one.
    psom = arm_psom(q=8, local=local)
    lower, upper = psom.bounds()
    s = torch.stack([lower, upper, (lower + upper) / 2, lower + 0.01 * (upper - lower)])
    batched = psom(s)
    single = torch.cat([psom(row[None]) for row in s])
    torch.testing.assert_close(batched, single, atol=0, rtol=0)


def test_best_match_agrees_with_brute_force(
    monkeypatch: pytest.MonkeyPatch, generator: torch.Generator
) -> None:
    psom = arm_psom(q=5)
    x = torch.randn(200, 6, generator=generator, dtype=torch.float64)
    p = torch.tensor([1.0, 1.0, 0.5, 0.0, 0.0, 0.0], dtype=torch.float64)
    W = psom.weights.reshape(-1, 6)
    brute = ((x[:, None] - W) ** 2 * p).sum(-1).topk(3, largest=False).indices
    S = grid_points(psom.nodes).reshape(-1, 3)
    monkeypatch.setattr(psom_module, "_CHUNK_ELEMENTS", 500)  # many chunks
    torch.testing.assert_close(psom.best_match(x, p, k=3), S[brute])
    torch.testing.assert_close(psom.best_match(x, p), S[brute[:, 0]])


def test_best_match_of_a_node_is_that_node() -> None:
    psom = arm_psom(q=4)
    S = grid_points(psom.nodes).reshape(-1, 3)
    p = torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(psom.best_match(psom.weights.reshape(-1, 6), p), S)


@pytest.mark.parametrize(("local", "tol"), [(None, 1e-5), (4, 1e-2)])
def test_completion_in_both_directions(
    local: int | None, tol: float, generator: torch.Generator
) -> None:
    psom = arm_psom(q=8, local=local)
    theta = random_joints(10_000, generator)
    pose = planar_arm(theta)
    zeros = torch.zeros_like(theta)
    p_pose = torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64)

    inverse = psom.complete(torch.cat([pose, zeros], -1), p_pose)  # pose given: find joints
    assert bool(inverse.converged.all())
    assert (inverse.w[:, 3:] - theta).abs().max() < tol
    torch.testing.assert_close(inverse.w[:, 3:], inverse.s)  # the joints are the grid coordinates

    forward = psom.complete(torch.cat([zeros, theta], -1), 1 - p_pose)  # joints given: find pose
    assert bool(forward.converged.all())
    assert (forward.w[:, :3] - pose).abs().max() < tol / 10
    assert forward.residual.max() < 1e-9


def test_completion_of_an_unreachable_query_returns_the_closest_point() -> None:
    psom = arm_psom(q=6)
    far = torch.tensor([[5.0, 5.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    p = torch.tensor([1.0, 1.0, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    result = psom.complete(far, p, starts=4)
    lower, upper = psom.bounds()
    assert bool((result.s >= lower).all() and (result.s <= upper).all())
    assert result.residual.item() > 5.0
    # No node of the grid is closer than the completed point.
    node_distance = ((psom.weights.reshape(-1, 6)[:, :2] - far[:, :2]) ** 2).sum(-1).sqrt()
    assert result.residual.item() <= node_distance.min().item() + 1e-12


def test_more_starts_never_do_worse(generator: torch.Generator) -> None:
    psom = arm_psom(q=5, local=4)
    theta = random_joints(500, generator)
    x = torch.cat([planar_arm(theta) + 0.05, torch.zeros_like(theta)], -1)
    p = torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    one, four = psom.complete(x, p, starts=1), psom.complete(x, p, starts=4)
    assert bool((four.residual <= one.residual + 1e-12).all())


def test_dtypes_and_devices(device: torch.device, dtype: torch.dtype) -> None:
    psom = arm_psom(q=6).to(device=device, dtype=dtype)
    assert psom.weights.dtype == dtype and psom.nodes[0].device.type == device.type
    g = torch.Generator().manual_seed(1)
    theta = random_joints(64, g, dtype=dtype).to(device)
    pose = planar_arm(theta)
    out = psom.complete(
        torch.cat([pose, torch.zeros_like(theta)], -1),
        torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0, 0.0], dtype=dtype, device=device),
    )
    assert out.s.dtype == dtype and out.s.device.type == device.type
    assert (out.s - theta).abs().max() < 1e-3
    # Node exactness holds in every dtype, to that dtype's rounding.
    S = grid_points(psom.nodes)
    torch.testing.assert_close(psom(S), psom.weights, atol=TOLERANCE[dtype], rtol=0)


def test_inputs_of_another_dtype_are_refused() -> None:
    psom = arm_psom(q=4)
    with pytest.raises(ValueError, match=r"s: expected dtype torch.float64"):
        psom(torch.zeros(3, 3, dtype=torch.float32))
    p32 = torch.ones(6, dtype=torch.float32)
    with pytest.raises(ValueError, match=r"p: expected dtype torch.float64"):
        psom.best_match(torch.zeros(2, 6, dtype=torch.float64), p32)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_inputs_on_another_device_are_refused() -> None:
    psom = arm_psom(q=4)
    with pytest.raises(ValueError, match=r"s: expected dtype .* on cpu"):
        psom(torch.zeros(3, 3, dtype=torch.float64, device="cuda"))


def test_state_dict_round_trip(generator: torch.Generator) -> None:
    psom = arm_psom(q=5, layout="chebyshev", local=4)
    keys = set(psom.state_dict())
    axes = {f"bases.{i}.{name}" for i in range(3) for name in ("nodes", "_extra_state")}
    assert keys == axes | {"weights"}
    other = arm_psom(q=5, layout="uniform")
    other.load_state_dict(psom.state_dict())
    assert other.local == 4
    s = random_joints(10, generator)
    # The loaded nodes' constants (denominators, differentiation matrices) were rebuilt.
    assert torch.equal(other(s), psom(s))
    assert torch.equal(other.jacobian(s), psom.jacobian(s))


def _axes() -> list[torch.Tensor]:
    return [nodes(0.0, 1.0, 3), nodes(0.0, 1.0, 4)]


@pytest.mark.parametrize(
    ("make", "error", "match"),
    [
        (
            lambda: PSOM([torch.tensor([0.0, 1.0, 1.0]).double()], torch.zeros(3, 2).double()),
            ValueError,
            r"nodes\[0\]: expected strictly increasing",
        ),
        (
            lambda: PSOM([torch.tensor([0.0, 2.0, 1.0]).double()], torch.zeros(3, 2).double()),
            ValueError,
            r"nodes\[0\]: expected strictly increasing",
        ),
        (
            lambda: PSOM([torch.tensor([0.0, float("nan")]).double()], torch.zeros(2, 2).double()),
            ValueError,
            r"nodes\[0\]: expected finite",
        ),
        (
            lambda: PSOM(_axes(), torch.zeros(4, 3, 2).double()),
            ValueError,
            "weights: expected shape",
        ),
        (lambda: PSOM(_axes(), torch.zeros(3, 4).double()), ValueError, "weights: expected shape"),
        (
            lambda: PSOM(_axes(), torch.full((3, 4, 2), float("inf")).double()),
            ValueError,
            "weights: expected finite",
        ),
        (
            lambda: PSOM(_axes(), torch.zeros(3, 4, 2, dtype=torch.float32)),
            ValueError,
            "weights: expected dtype torch.float64",
        ),
        (
            lambda: PSOM(_axes(), torch.zeros(3, 4, 2).long()),
            TypeError,
            "weights: expected a float",
        ),
        (lambda: PSOM(_axes(), torch.zeros(3, 4, 2).double(), local=1), ValueError, "local"),
        (lambda: PSOM(torch.zeros(3), torch.zeros(3, 2)), TypeError, "bases: expected a non-empty"),
    ],
)
def test_bad_construction(make, error: type[Exception], match: str) -> None:
    with pytest.raises(error, match=match):
        make()


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda m: m(torch.zeros(5, 2).double()), r"s: expected shape \(\.\.\., 3\), got \(5, 2\)"),
        (lambda m: m(torch.full((5, 3), float("nan")).double()), "s: expected finite"),
        (lambda m: m.jacobian(torch.zeros(0, 3).double()), "s: expected a non-empty"),
        (
            lambda m: m.best_match(torch.zeros(5, 4).double(), torch.ones(6).double()),
            r"x: expected shape \(\.\.\., 6\)",
        ),
        (
            lambda m: m.best_match(torch.zeros(5, 6).double(), torch.ones(5).double()),
            r"p: expected shape \(6,\)",
        ),
        (
            lambda m: m.complete(torch.zeros(5, 6).double(), -torch.ones(6).double()),
            "p: expected non-negative",
        ),
        (
            lambda m: m.complete(torch.zeros(5, 6).double(), torch.zeros(6).double()),
            "at least one positive",
        ),
        (
            lambda m: m.complete(torch.zeros(5, 6).double(), torch.ones(6).double(), starts=0),
            "starts",
        ),
        (
            lambda m: m.complete(torch.full((5, 6), float("inf")).double(), torch.ones(6).double()),
            "x: expected finite",
        ),
    ],
)
def test_bad_queries(call, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        call(arm_psom(q=3))


def test_repr_names_the_grid() -> None:
    text = repr(arm_psom(q=3, local=2))
    assert "grid_shape=(3, 3, 3)" in text and "local=2" in text


def test_every_grid_axis_order_is_consistent(generator: torch.Generator) -> None:
    # Transposing the grid (and the query) must not change the interpolant.
    axes = _random_grid(generator, (4, 5, 3))
    W = torch.randn(4, 5, 3, 2, generator=generator, dtype=torch.float64)
    s = torch.stack(
        [
            a[0] + (a[-1] - a[0]) * torch.rand(20, generator=generator, dtype=torch.float64)
            for a in axes
        ],
        -1,
    )
    reference = PSOM(axes, W)(s)
    for perm in itertools.permutations(range(3)):
        moved = PSOM([axes[i] for i in perm], W.permute(*perm, 3))
        torch.testing.assert_close(moved(s[:, list(perm)]), reference, atol=1e-12, rtol=0)


def test_lpsom_evaluates_the_explicit_psom_of_each_querys_4x4x4_block(generator) -> None:
    # For a query in cell (i, j, k) of a 7^3 grid the LPSOM is the whole-grid PSOM of the
    # block of nodes i-1..i+2 (shifted inward at the borders) per axis.
    psom = arm_psom(q=7, layout="chebyshev", local=4)
    for s in random_joints(25, generator):
        blocks = []
        for a, v in zip(psom.nodes, s, strict=True):
            cell = int(torch.searchsorted(a, v[None], right=True)[0]) - 1
            start = min(max(cell - 1, 0), a.shape[0] - 4)
            blocks.append(slice(start, start + 4))
        explicit = PSOM([a[b] for a, b in zip(psom.nodes, blocks, strict=True)],
                        psom.weights[blocks[0], blocks[1], blocks[2]])  # fmt: skip
        w, J = psom.value_and_jacobian(s[None])
        w_block, J_block = explicit.value_and_jacobian(s[None])
        torch.testing.assert_close(w, w_block, rtol=0, atol=1e-14)
        torch.testing.assert_close(J, J_block, rtol=0, atol=1e-12)


@pytest.mark.parametrize("local", [None, 4])
@pytest.mark.parametrize("fixed", [1, 2])
def test_fixing_the_last_axes_is_the_psom_on_that_slice(local, fixed, generator) -> None:
    psom = arm_psom(6, local=local)
    values = random_joints(1, generator)[0, 3 - fixed :]
    sliced = psom.at(values)
    assert sliced.dim == 3 - fixed and sliced.grid_shape == psom.grid_shape[: 3 - fixed]
    free = random_joints(50, generator)[:, : 3 - fixed]
    full = psom(torch.cat([free, values.expand(50, fixed)], -1))
    torch.testing.assert_close(sliced(free), full, atol=1e-13, rtol=0)
    with pytest.raises(ValueError, match="values: expected 1 to 2 values, got 3"):
        psom.at(random_joints(1, generator)[0])


def test_mixed_bases_are_stacked_in_runs_and_evaluate_as_their_tensor_product(
    generator: torch.Generator,
) -> None:
    """Consecutive axes of one family and size evaluate together (one group each run); the
    design row is the Kronecker product of the axes' own values, whatever the grouping, and
    its derivative channels each take one axis' slopes."""
    bases = [
        FourierBasis(-2.0, 2.0, 1), FourierBasis(-1.0, 3.0, 1), PolynomialBasis(0.1, 0.6, 2),
        FourierBasis(-3.0, 3.0, 1), LagrangeBasis(nodes(0.0, 1.0, 5), local=3),
        LagrangeBasis(nodes(-1.0, 1.0, 5), local=3),
    ]  # fmt: skip
    psom = PSOM(bases, torch.randn(3, 3, 3, 3, 5, 5, 2, generator=generator, dtype=torch.float64))
    assert [(g.kind, g.axes) for g in psom.terms.groups] == [
        ("fourier", 2), ("polynomial", 1), ("fourier", 1), ("lagrange", 2),
    ]  # fmt: skip
    lower, upper = psom.bounds()
    s = lower + (upper - lower) * torch.rand(7, 6, generator=generator, dtype=torch.float64)
    channels = psom.terms.channels(s, jacobian=True)  # (7, 7, P)
    per_axis = [b.values_and_derivatives(s[:, i]) for i, b in enumerate(bases)]
    for c in range(7):
        factors = [d if c == 1 + i else v for i, (v, d) in enumerate(per_axis)]
        expected = factors[0]
        for f in factors[1:]:
            expected = torch.einsum("np,nq->npq", expected, f).flatten(1)
        torch.testing.assert_close(channels[:, c], expected, rtol=0, atol=1e-15)
