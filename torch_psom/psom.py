"""The Parametrized Self-Organizing Map (Walter & Ritter) as a batched ``nn.Module``.

A PSOM stores reference vectors ``w_a`` on an ``m``-dimensional rectangular grid of nodes and
interpolates them with tensor-product Lagrange polynomials, Eq. (8) of the paper:
``w(s) = sum_a H(a, s) w_a``. Any components of ``w`` can be fixed and the rest completed by
minimising the weighted distance of Eq. (7) over ``s`` (associative completion, Eq. (6)).
With ``local=n'`` it is an LPSOM: each query interpolates only the ``n' x ... x n'`` subgrid
around its current ``s``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from torch_psom._batch import flatten_batch, unflatten_batch
from torch_psom._checks import check_like, check_nodes, check_positive_int, check_tensor
from torch_psom.basis import lagrange
from torch_psom.solve import default_tolerances, multistart, rounding_floor

# Elements (not bytes) of the largest intermediate one evaluation chunk may hold: small enough
# to stay in cache (2^22 ran 2.6 times slower on 2 cores at 8^3 nodes).
_CHUNK_ELEMENTS = 2**20


@dataclass
class Completion:
    """Result of :meth:`PSOM.complete` for queries of leading shape ``(...)``.

    Attributes:
        s: ``(..., m)`` grid coordinates of the completed points.
        w: ``(..., d)`` the completed vectors ``w(s)``.
        residual: ``(...)`` weighted distance ``sqrt(sum_j p_j (w_j(s) - x_j)^2)``.
        converged: ``(...)`` bool, the minimisation stopped at a stationary point.
        iterations: ``(...)`` long, solver iterations used.
    """

    s: Tensor
    w: Tensor
    residual: Tensor
    converged: Tensor
    iterations: Tensor


class PSOM(nn.Module):
    """A PSOM over an ``m``-dimensional grid of ``q_1 x ... x q_m`` nodes in ``R^d``.

    Args:
        nodes: ``m`` tensors, ``nodes[i]: (q_i,)`` strictly increasing coordinates of axis ``i``
            (uniform, Chebyshev or any other spacing).
        weights: ``(q_1, ..., q_m, d)`` reference vectors, ``weights[i_1, ..., i_m]`` stored at
            the node ``(nodes[0][i_1], ..., nodes[m-1][i_m])``.
        local: ``None`` interpolates over the whole grid (degree ``q_i - 1`` per axis). An int
            ``n' >= 2`` makes an LPSOM: each query uses the ``n'`` nodes per axis whose central
            cell holds it (shifted inward at the borders), degree ``n' - 1``.

    Nodes and weights are registered buffers (``nodes_0 ... nodes_{m-1}``, ``weights``), so
    ``.to()``, ``.double()`` and ``state_dict()`` carry them; ``local`` is the module's extra
    state.
    """

    weights: Tensor

    def __init__(self, nodes: Sequence[Tensor], weights: Tensor, local: int | None = None) -> None:
        super().__init__()
        if isinstance(nodes, Tensor) or not isinstance(nodes, Sequence) or len(nodes) == 0:
            got = type(nodes).__name__
            raise TypeError(f"nodes: expected a non-empty sequence of (q_i,) tensors, got {got}")
        for i, a in enumerate(nodes):
            check_nodes(f"nodes[{i}]", a)
            check_like(f"nodes[{i}]", a, nodes[0], "nodes[0]")
        m = len(nodes)
        sizes = tuple(int(a.shape[0]) for a in nodes)
        check_tensor("weights", weights, (*([None] * m), None))
        if tuple(weights.shape[:m]) != sizes:
            raise ValueError(
                f"weights: expected shape {(*sizes, 'd')} to match the nodes, "
                f"got {tuple(weights.shape)}"
            )
        check_like("weights", weights, nodes[0], "nodes[0]")
        if local is not None:
            check_positive_int("local", local, minimum=2)
        self.local = local
        for i, a in enumerate(nodes):
            self.register_buffer(f"nodes_{i}", a.detach().clone())
        self.register_buffer("weights", weights.detach().clone())

    @property
    def nodes(self) -> list[Tensor]:
        """The ``m`` node vectors, ``(q_i,)`` each."""
        return [getattr(self, f"nodes_{i}") for i in range(self.dim)]

    @property
    def dim(self) -> int:
        """``m``, the number of grid axes."""
        return self.weights.ndim - 1

    @property
    def out_features(self) -> int:
        """``d``, the length of a reference vector."""
        return int(self.weights.shape[-1])

    @property
    def grid_shape(self) -> tuple[int, ...]:
        """``(q_1, ..., q_m)``."""
        return tuple(self.weights.shape[:-1])

    def bounds(self, margin: float = 0.0) -> tuple[Tensor, Tensor]:
        """The grid's box ``(lower (m,), upper (m,))``, widened by ``margin`` times each span."""
        lower = torch.stack([a[0] for a in self.nodes])
        upper = torch.stack([a[-1] for a in self.nodes])
        span = upper - lower
        return lower - margin * span, upper + margin * span

    def get_extra_state(self) -> dict[str, int | None]:
        """``local`` travels in ``state_dict()``: a loaded LPSOM stays an LPSOM."""
        return {"local": self.local}

    def set_extra_state(self, state: dict[str, int | None]) -> None:
        self.local = state["local"]

    def extra_repr(self) -> str:
        return f"grid_shape={self.grid_shape}, out_features={self.out_features}, local={self.local}"

    # ------------------------------------------------------------------ evaluation
    def forward(self, s: Tensor) -> Tensor:
        """``w(s)``, Eq. (8): ``s: (..., m)`` -> ``(..., d)``."""
        s_flat, batch = flatten_batch(self._check_points("s", s), 1)
        return unflatten_batch(self._evaluate(s_flat, jacobian=False)[:, 0], batch)

    def jacobian(self, s: Tensor) -> Tensor:
        """Analytic ``dw/ds``: ``s: (..., m)`` -> ``(..., d, m)``."""
        return self.value_and_jacobian(s)[1]

    def value_and_jacobian(self, s: Tensor) -> tuple[Tensor, Tensor]:
        """``w(s): (..., d)`` and ``dw/ds: (..., d, m)`` in one pass."""
        s_flat, batch = flatten_batch(self._check_points("s", s), 1)
        T = self._evaluate(s_flat, jacobian=True)  # (N, 1 + m, d)
        return unflatten_batch(T[:, 0], batch), unflatten_batch(T[:, 1:].mT, batch)

    def _check_points(self, name: str, s: Tensor) -> Tensor:
        check_tensor(name, s, ("...", self.dim))
        check_like(name, s, self.weights, "the PSOM's buffers")
        return s

    def _evaluate(self, s: Tensor, jacobian: bool, weights: Tensor | None = None) -> Tensor:
        """``s: (N, m)`` -> ``(N, 1 + m, d)`` (``w``, then ``dw/ds_i``) or ``(N, 1, d)``,
        chunked over ``N`` to bound the intermediates. ``weights: (q_1, ..., q_m, d')``
        replaces the stored ones (e.g. a contiguous copy of some of their components)."""
        W = self.weights if weights is None else weights
        sizes = self._subgrid_sizes()
        if self.local is None:  # shared grid: bases once, the contraction in chunks
            bases = [lagrange(s[:, i], a, derivative=jacobian) for i, a in enumerate(self.nodes)]
            per_query = (2 if jacobian else 1) * W.shape[-1] * _prod(sizes[1:])
            chunk = max(1, _CHUNK_ELEMENTS // per_query)
            outs = [
                _contract(W, [(v[rows], None if d is None else d[rows]) for v, d in bases])
                for rows in _slices(s.shape[0], chunk)
            ]
        else:  # a subgrid per query: gather, bases and contraction in chunks
            per_query = (1 + self.dim if jacobian else 1) * W.shape[-1] * _prod(sizes)
            chunk = max(1, _CHUNK_ELEMENTS // per_query)
            outs = [self._evaluate_local(part, jacobian, W) for part in s.split(chunk)]
        return torch.cat(outs) if len(outs) > 1 else outs[0]

    def _evaluate_local(self, s: Tensor, jacobian: bool, W: Tensor) -> Tensor:
        """LPSOM: ``s: (n, m)`` -> ``(n, 1 + m, d)`` or ``(n, 1, d)`` on each query's subgrid."""
        W, axis_nodes = self._subgrid(s, W)
        bases = [lagrange(s[:, i], a, derivative=jacobian) for i, a in enumerate(axis_nodes)]
        return _contract(W, bases)

    def _subgrid_sizes(self) -> tuple[int, ...]:
        if self.local is None:
            return self.grid_shape
        return tuple(min(self.local, q) for q in self.grid_shape)

    def _subgrid(self, s: Tensor, W: Tensor) -> tuple[Tensor, list[Tensor]]:
        """Per query, the local subgrid of ``W: (q_1, ..., q_m, d)`` around ``s: (n, m)``:
        weights ``(n, n_1, ..., n_m, d)`` and node vectors ``(n, n_i)``."""
        n = s.shape[0]
        flat_index = s.new_zeros((n,) + (1,) * self.dim, dtype=torch.long)
        axis_nodes = []
        stride = 1
        for i in reversed(range(self.dim)):
            a = self.nodes[i]
            q, size = a.shape[0], min(int(self.local or 0), a.shape[0])
            if size % 2 == 0:  # even: centre the cell that holds s
                cell = torch.searchsorted(a, s[:, i].contiguous(), right=True) - 1
                start = cell - (size // 2 - 1)
            else:  # odd: centre the nearest node
                nearest = (s[:, i, None] - a).abs().argmin(-1)
                start = nearest - size // 2
            start = start.clamp(0, q - size)
            idx = start[:, None] + torch.arange(size, device=s.device)  # (n, size)
            axis_nodes.append(a[idx])
            shape = [n] + [1] * self.dim
            shape[1 + i] = size
            flat_index = flat_index + idx.reshape(shape) * stride
            stride *= q
        axis_nodes.reverse()
        return W.reshape(-1, W.shape[-1])[flat_index], axis_nodes  # (n, n_1, ..., n_m, d)

    # ------------------------------------------------------------------ search
    def best_match(self, x: Tensor, p: Tensor, k: int | None = None) -> Tensor:
        """Grid coordinates of the node(s) whose reference vectors are closest to ``x``, Eq. (7).

        Args:
            x: ``(..., d)`` queries (components with ``p_j = 0`` are ignored).
            p: ``(d,)`` non-negative weights of the distance.
            k: ``None`` for the best node, or the number of best nodes to return, best first.

        Returns:
            ``(..., m)`` for ``k=None``, else ``(..., k, m)``.
        """
        x_flat, batch = flatten_batch(self._check_query(x, p), 1)
        index, _ = self._nearest_nodes(x_flat, p, 1 if k is None else k)
        s = self.node_coordinates(index)  # (N, k, m)
        return unflatten_batch(s[:, 0] if k is None else s, batch)

    def _check_query(self, x: Tensor, p: Tensor) -> Tensor:
        check_tensor("x", x, ("...", self.out_features))
        check_like("x", x, self.weights, "the PSOM's buffers")
        check_tensor("p", p, (self.out_features,))
        check_like("p", p, self.weights, "the PSOM's buffers")
        if bool((p < 0).any()) or not bool((p > 0).any()):
            raise ValueError("p: expected non-negative weights with at least one positive")
        return x

    def _nearest_nodes(self, x: Tensor, p: Tensor, k: int) -> tuple[Tensor, Tensor]:
        """``x: (N, d)`` -> flat node indices ``(N, k)`` and squared distances ``(N, k)``,
        chunked so that at most ``_CHUNK_ELEMENTS`` distances exist at once."""
        check_positive_int("k", k)
        root_p = p.sqrt()
        W = self.weights.reshape(-1, self.out_features) * root_p  # (Q, d)
        k = min(k, W.shape[0])
        W_sq = W.square().sum(-1)  # (Q,)
        chunk = min(x.shape[0], max(1, _CHUNK_ELEMENTS // W.shape[0]))
        # One score buffer reused by every chunk: repeated large temporaries fragment the heap.
        score = W.new_empty(chunk, W.shape[0])  # (chunk, Q)
        costs = W.new_empty(x.shape[0], k)
        indices = torch.empty(x.shape[0], k, dtype=torch.long, device=W.device)
        for start in range(0, x.shape[0], chunk):
            part = x[start : start + chunk] * root_p  # (n, d)
            n = part.shape[0]
            # ||x - w||^2 = ||x||^2 - 2 x.w + ||w||^2; the first term does not change the order.
            torch.addmm(W_sq, part, W.mT, alpha=-2.0, out=score[:n])
            torch.topk(
                score[:n],
                k,
                dim=-1,
                largest=False,
                out=(costs[start : start + n], indices[start : start + n]),
            )
        costs += (x * root_p).square().sum(-1, keepdim=True)
        return indices, costs.clamp_min_(0)

    def node_coordinates(self, flat_index: Tensor) -> Tensor:
        """Grid coordinates of nodes by flat (row-major) index: ``(...)`` -> ``(..., m)``."""
        coords = []
        rest = flat_index
        for a in reversed(self.nodes):
            coords.append(a[rest % a.shape[0]])
            rest = rest // a.shape[0]
        return torch.stack(coords[::-1], -1)

    def complete(
        self,
        x: Tensor,
        p: Tensor,
        *,
        starts: int = 1,
        margin: float = 0.0,
        max_iterations: int = 100,
    ) -> Completion:
        """Associative completion, Eq. (6): the point of the manifold closest to ``x`` under ``p``.

        Starts at the best-matching node and minimises the weighted distance over ``s`` inside
        the grid's box (widened by ``margin``) with the batched Levenberg–Marquardt of
        :mod:`torch_psom.solve`. Queries left off the manifold (cost above rounding) are
        started again from their next ``starts - 1`` best nodes; the lowest cost wins.

        Args:
            x: ``(..., d)`` queries; components with ``p_j = 0`` are free (the outputs).
            p: ``(d,)`` non-negative weights; ``p_j > 0`` marks the inputs.
            starts: how many best-matching nodes a query may start from.
            margin: fraction of each axis' span by which ``s`` may leave the grid's box.
            max_iterations: solver iterations per start; the tolerances follow the dtype
                (:func:`default_tolerances`).

        Returns:
            :class:`Completion` with leading shape ``(...)``.
        """
        x_flat, batch = flatten_batch(self._check_query(x, p), 1)
        check_positive_int("starts", starts)
        root_p = p.sqrt()

        def residual(s: Tensor, rows: Tensor) -> tuple[Tensor, Tensor]:
            T = self._evaluate(s, jacobian=True)  # (b, 1 + m, d)
            return root_p * (T[:, 0] - x_flat[rows]), root_p[:, None] * T[:, 1:].mT

        def start_points(rows: Tensor, count: int) -> Tensor:
            return self.node_coordinates(self._nearest_nodes(x_flat[rows], p, count)[0])

        floor = rounding_floor((p * (1 + x_flat.square())).sum(-1))
        lower, upper = self.bounds(margin)
        result, _ = multistart(
            residual,
            start_points,
            starts,
            lambda r: r.converged & (r.cost <= floor),
            lower,
            upper,
            cost_tolerance=floor,
            max_iterations=max_iterations,
            **default_tolerances(x.dtype),
        )
        return Completion(
            s=unflatten_batch(result.x, batch),
            w=unflatten_batch(self._evaluate(result.x, jacobian=False)[:, 0], batch),
            residual=unflatten_batch((2 * result.cost).sqrt(), batch),
            converged=unflatten_batch(result.converged, batch),
            iterations=unflatten_batch(result.iterations, batch),
        )


def _slices(total: int, size: int) -> list[slice]:
    return [slice(start, start + size) for start in range(0, total, size)]


def _prod(values: Sequence[int]) -> int:
    out = 1
    for v in values:
        out *= v
    return out


def _contract(W: Tensor, bases: list[tuple[Tensor, Tensor | None]]) -> Tensor:
    """Tensor-product contraction of ``W`` with per-axis bases, with forward-mode derivatives.

    Args:
        W: ``(q_1, ..., q_m, d)`` shared, or ``(n, q_1, ..., q_m, d)`` per query.
        bases: per axis ``(values (n, q_i), derivatives (n, q_i) | None)``.

    Returns:
        ``(n, C, d)``: channel 0 is ``w(s)``; with derivatives, channel ``1 + i`` is ``dw/ds_i``.
    """
    n = bases[0][0].shape[0]
    values, derivs = bases[0]
    G = values[:, None] if derivs is None else torch.stack([values, derivs], 1)  # (n, C, q_1)
    T = G @ W.reshape(*W.shape[: W.ndim - len(bases) - 1], W.shape[-len(bases) - 1], -1)
    for values, derivs in bases[1:]:
        T = T.reshape(n, T.shape[1], values.shape[-1], -1)  # (n, C, q_i, rest)
        if derivs is None:
            T = torch.einsum("nq,ncqr->ncr", values, T)
            continue
        # The value channel opens d/ds_i; the earlier derivative channels take the values.
        head = torch.einsum("ncq,nqr->ncr", torch.stack([values, derivs], 1), T[:, 0])
        tail = torch.einsum("nq,ncqr->ncr", values, T[:, 1:])
        T = torch.cat([head[:, :1], tail, head[:, 1:]], 1)  # (n, C + 1, rest)
    return T
