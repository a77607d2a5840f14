"""The Parametrized Self-Organizing Map (Walter & Ritter) as a batched ``nn.Module``.

A PSOM maps grid coordinates ``s`` (a robot's joints) to data vectors ``w(s)`` through a tensor
product of one 1-D basis per axis (:mod:`torch_psom.basis`) and its reference vectors, Eq. (8)
of the paper: ``w(s) = sum_a H(a, s) w_a``. With Lagrange bases the reference vectors are the
data at the grid's nodes and ``w`` interpolates them, the paper's PSOM; ``local=n'`` makes it an
LPSOM. With trigonometric or polynomial bases they are coefficients fitted by least squares
(:mod:`torch_psom.fit`). Any components of ``w`` can be fixed and the rest completed by
minimising the weighted distance of Eq. (7) over ``s`` (associative completion, Eq. (6)),
starting from the best of the PSOM's anchors: its nodes, or a grid of points along each axis.

Evaluation goes through the design matrix: the tensor product of the per-axis values (and, for
the Jacobian, derivatives) times the reference vectors, one batched product per query. A
query's result does not depend on the other queries of its batch.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, cast

import torch
from torch import Tensor, nn

from torch_psom._batch import flatten_batch, unflatten_batch
from torch_psom._checks import check_like, check_positive_int, check_tensor
from torch_psom.basis import Basis, LagrangeBasis, Stacked, stack
from torch_psom.distance import augmented, squared_distances
from torch_psom.grid import grid_points
from torch_psom.multistart import multistart
from torch_psom.solve import default_tolerances, rounding_floor

# Elements of the largest intermediate one evaluation chunk may hold: small enough to stay in
# cache.
_CHUNK_ELEMENTS = 2**20


class Terms(NamedTuple):
    """What evaluates a PSOM's design matrix, as tensors only (:attr:`PSOM.terms`): compiled
    solves take it as an input, so that ``torch.compile`` guards tensors, not modules.

    Attributes:
        groups: the bases, runs of consecutive axes stacked (:func:`~torch_psom.basis.stack`).
        opens: ``(1 + m, m, 1)`` bool: channel ``c`` takes axis ``i``'s derivative where
            ``c = 1 + i``, its values elsewhere.
    """

    groups: tuple[Stacked, ...]
    opens: Tensor

    @property
    def size(self) -> int:
        """``P = P_1 ... P_m``, the number of tensor-product basis functions."""
        return math.prod([g.size**g.axes for g in self.groups])

    def channels(self, s: Tensor, jacobian: bool) -> Tensor:
        """``s: (n, m)`` -> ``(n, C, P)``: the design row (channel 0) and, with ``jacobian``,
        its derivative along each axis (channel ``1 + i``), the tensor product in ``m - 1``
        products. Pure tensor code."""
        factors: list[Tensor] = []  # (n, C, P_i) per axis
        first = 0
        for group in self.groups:
            axes = slice(first, first + group.axes)
            values, slopes = group.values(s[:, axes], jacobian)  # (n, m_g, P_g) each
            if slopes is None:
                factors += values[:, None].unbind(2)
            else:
                factors += torch.where(
                    self.opens[:, axes], slopes[:, None], values[:, None]
                ).unbind(2)
            first = axes.stop
        T = factors[0]
        for factor in factors[1:]:
            T = (T[..., :, None] * factor[..., None, :]).flatten(-2)
        return T

    def evaluate(self, s: Tensor, weights: Tensor, jacobian: bool) -> Tensor:
        """``w(s)`` for reference vectors ``weights (P_1, ..., P_m, d')`` and, with
        ``jacobian``, its derivatives: ``s: (N, m)`` -> ``(N, 1 + m, d')`` or ``(N, 1, d')``,
        chunked over ``N`` (:meth:`rows_at_once`). Pure tensor code."""
        W = weights.flatten(0, -2)  # (P, d')
        chunk = self.rows_at_once(jacobian, W.shape[1])
        if s.shape[0] <= chunk:  # one product per query (not a folded matrix product), so
            channels = self.channels(s, jacobian)  # a query's result does not depend on
            return torch.bmm(channels, W.expand(s.shape[0], -1, -1))  # the batch's others
        return torch.cat([self.evaluate(part, weights, jacobian) for part in s.split(chunk)])

    def rows_at_once(self, jacobian: bool, width: int) -> int:
        """The most queries :meth:`evaluate` takes in one product (more are chunked), with
        ``jacobian`` or not, for weights of ``width`` components."""
        m = self.opens.shape[1]
        per_query = (1 + m if jacobian else 1) * (self.size + width)
        return max(1, _CHUNK_ELEMENTS // per_query)


@dataclass
class Completion:
    """Result of :meth:`PSOM.complete` for queries of leading shape ``(...)``.

    Attributes:
        s: ``(..., m)`` grid coordinates of the completed points.
        w: ``(..., d)`` the completed vectors ``w(s)``.
        residual: ``(...)`` weighted distance ``sqrt(sum_j p_j (w_j(s) - x_j)^2)``.
        converged: ``(...)`` bool, the minimisation stopped at a stationary point.
        iterations: ``(...)`` long, solver iterations used.
        status: ``(...)`` long, the solver's :class:`~torch_psom.solve.Status` of the best start.
    """

    s: Tensor
    w: Tensor
    residual: Tensor
    converged: Tensor
    iterations: Tensor
    status: Tensor


class PSOM(nn.Module):
    """A PSOM over ``m`` axes with ``P_1 x ... x P_m`` basis functions, in ``R^d``.

    Args:
        bases: ``m`` per-axis bases (:class:`~torch_psom.basis.Basis`), or ``m`` node tensors
            ``(q_i,)`` (strictly increasing; uniform, Chebyshev or any spacing) for the paper's
            Lagrange PSOM.
        weights: ``(P_1, ..., P_m, d)`` reference vectors. For Lagrange bases
            ``weights[i_1, ..., i_m]`` is the vector stored at the node
            ``(nodes[0][i_1], ..., nodes[m-1][i_m])``.
        local: with node tensors only: ``None`` interpolates over the whole grid (degree
            ``q_i - 1`` per axis); an int ``n' >= 2`` makes an LPSOM, each query using the
            ``n'`` nodes per axis whose central cell holds it (shifted inward at the borders).

    The bases' buffers and ``weights`` are registered buffers, so ``.to()``, ``.double()`` and
    ``state_dict()`` carry them.
    """

    weights: Tensor
    _opens: Tensor

    def __init__(
        self, bases: Sequence[Basis] | Sequence[Tensor], weights: Tensor, local: int | None = None
    ) -> None:
        super().__init__()
        if isinstance(bases, Tensor) or not isinstance(bases, Sequence) or len(bases) == 0:
            got = type(bases).__name__
            raise TypeError(
                f"bases: expected a non-empty sequence of bases or (q_i,) node tensors, got {got}"
            )
        axes: list[Basis] = []
        for i, b in enumerate(bases):
            if isinstance(b, Basis):
                if local is not None:
                    raise ValueError("local: give it to the LagrangeBasis, not with bases")
                axes.append(b)
            elif isinstance(b, Tensor):
                check_tensor(f"nodes[{i}]", b, (None,))
                axes.append(_lagrange(f"nodes[{i}]", b, local))
            else:
                raise TypeError(
                    f"bases[{i}]: expected a Basis or a (q,) tensor, got {type(b).__name__}"
                )
        m = len(axes)
        sizes = tuple(b.size for b in axes)
        check_tensor("weights", weights, (*([None] * m), None))
        if tuple(weights.shape[:m]) != sizes:
            raise ValueError(
                f"weights: expected shape {(*sizes, 'd')} to match the bases, "
                f"got {tuple(weights.shape)}"
            )
        for i, b in enumerate(axes):
            check_like("weights", weights, b.low, f"bases[{i}]")
        self.bases = nn.ModuleList(axes)
        self.register_buffer("weights", weights.detach().clone())
        # (1 + m, m, 1): channel c differentiates axis i where c = 1 + i (see Terms).
        opens = torch.eye(m + 1, dtype=torch.bool, device=weights.device)[:, 1:, None]
        self.register_buffer("_opens", opens, persistent=False)
        self._generation = 0
        self._anchor_cache: tuple[tuple[int, int], Tensor] | None = None
        self._terms: Terms | None = None  # rebuilt after .to() or a load

    def _apply(self, fn: Any, *args: Any, **kwargs: Any) -> PSOM:
        self._changed()
        self._terms = None
        return super()._apply(fn, *args, **kwargs)

    def _load_from_state_dict(self, *args: Any, **kwargs: Any) -> None:
        self._changed()
        self._terms = None
        super()._load_from_state_dict(*args, **kwargs)

    def _changed(self) -> None:
        """Forget what was derived from the weights."""
        self._generation += 1
        self._anchor_cache = None

    @property
    def generation(self) -> tuple[int, int]:
        """What changes whenever the buffers do: a count of :meth:`assign`, ``load_state_dict``
        and ``.to()``/``.double()`` calls, and the version of ``weights`` (an edit in place
        moves it). What is derived from them (the anchors' values here, a model's solve
        constants) is recomputed when it changes."""
        return self._generation, self.weights._version

    def assign(self, weights: Tensor) -> None:
        """Replace the reference vectors in place by ``weights`` (of ``weights``' shape, dtype
        and device): the online update's path."""
        check_tensor("weights", weights, tuple(self.weights.shape))
        check_like("weights", weights, self.weights, "the PSOM's weights")
        self.weights.copy_(weights)
        self._changed()

    @property
    def axes(self) -> list[Basis]:
        """The ``m`` per-axis bases."""
        return cast(list[Basis], list(self.bases))

    @property
    def nodes(self) -> list[Tensor]:
        """The node vectors ``(q_i,)`` of a Lagrange PSOM."""
        if not self.is_lagrange:
            raise ValueError("nodes: only a PSOM of Lagrange bases has nodes; see anchor_axes")
        return [cast(LagrangeBasis, b).nodes for b in self.axes]

    @property
    def is_lagrange(self) -> bool:
        """Every axis is a :class:`~torch_psom.basis.LagrangeBasis` (the paper's PSOM)."""
        return all(isinstance(b, LagrangeBasis) for b in self.axes)

    @property
    def local(self) -> int | None:
        """The LPSOM subgrid size of a Lagrange PSOM, ``None`` for the whole grid."""
        locals_ = {getattr(b, "local", None) for b in self.axes}
        return locals_.pop() if len(locals_) == 1 else None

    @property
    def dim(self) -> int:
        """``m``, the number of grid axes."""
        return len(self.bases)

    @property
    def out_features(self) -> int:
        """``d``, the length of a reference vector."""
        return int(self.weights.shape[-1])

    @property
    def grid_shape(self) -> tuple[int, ...]:
        """``(P_1, ..., P_m)``, the number of basis functions per axis."""
        return tuple(self.weights.shape[:-1])

    @property
    def size(self) -> int:
        """``P = P_1 ... P_m``, the number of tensor-product basis functions."""
        return math.prod(self.grid_shape)

    def bounds(self, margin: float = 0.0) -> tuple[Tensor, Tensor]:
        """The domain's box ``(lower (m,), upper (m,))``, widened by ``margin`` times each span."""
        lower = torch.stack([b.low for b in self.axes])
        upper = torch.stack([b.high for b in self.axes])
        span = upper - lower
        return lower - margin * span, upper + margin * span

    def extra_repr(self) -> str:
        return f"grid_shape={self.grid_shape}, out_features={self.out_features}"

    # ------------------------------------------------------------------ evaluation
    def forward(self, s: Tensor) -> Tensor:
        """``w(s)``, Eq. (8): ``s: (..., m)`` -> ``(..., d)``."""
        s_flat, batch = flatten_batch(self._check_points("s", s), 1)
        return unflatten_batch(self.evaluate(s_flat, jacobian=False)[:, 0], batch)

    def jacobian(self, s: Tensor) -> Tensor:
        """Analytic ``dw/ds``: ``s: (..., m)`` -> ``(..., d, m)``."""
        return self.value_and_jacobian(s)[1]

    def value_and_jacobian(self, s: Tensor) -> tuple[Tensor, Tensor]:
        """``w(s): (..., d)`` and ``dw/ds: (..., d, m)`` in one pass."""
        s_flat, batch = flatten_batch(self._check_points("s", s), 1)
        T = self.evaluate(s_flat, jacobian=True)  # (N, 1 + m, d)
        return unflatten_batch(T[:, 0], batch), unflatten_batch(T[:, 1:].mT, batch)

    def design(self, s: Tensor) -> Tensor:
        """The design matrix at points ``s: (N, m)``: ``(N, P)``, row ``j`` holding every
        tensor-product basis function at ``s_j`` (row-major over the axes, as ``weights``), so
        that ``w(s) = design(s) @ weights.reshape(P, d)``. Least squares fits on it."""
        s = self._check_points("s", s)
        check_tensor("s", s, (None, self.dim))
        return self.terms.channels(s, jacobian=False)[:, 0]

    def at(self, values: Tensor) -> PSOM:
        """The PSOM over the first ``m - p`` axes with the last ``p`` fixed at ``values: (p,)``:
        its reference vectors are these contracted with the fixed axes' functions at
        ``values``, so it equals this PSOM on that slice exactly. Its bases are copies of this
        one's (moving it moves nothing here)."""
        p = check_tensor("values", values, (None,)).shape[0]
        check_like("values", values, self.weights, "the PSOM's buffers")
        if not 1 <= p < self.dim:
            raise ValueError(f"values: expected 1 to {self.dim - 1} values, got {p}")
        W = self.weights
        for i in range(self.dim - 1, self.dim - p - 1, -1):  # the last axis first
            phi = self.axes[i](values[i - (self.dim - p), None])[0]  # (P_i,)
            W = torch.einsum("...pd,p->...d", W, phi)  # (P_1, ..., P_(i-1), d)
        return PSOM(copy.deepcopy(self.axes[: self.dim - p]), W)

    def _check_points(self, name: str, s: Tensor) -> Tensor:
        check_tensor(name, s, ("...", self.dim))
        check_like(name, s, self.weights, "the PSOM's buffers")
        return s

    @property
    def terms(self) -> Terms:
        """The design matrix's constants as tensors (:class:`Terms`), kept until ``.to()`` or a
        load."""
        if self._terms is None:
            self._terms = Terms(stack(self.axes), self._opens)
        return self._terms

    def evaluate(self, s: Tensor, jacobian: bool = False, weights: Tensor | None = None) -> Tensor:
        """``w(s)`` and, with ``jacobian``, its derivatives, without input checks (the solve's
        inner loop): ``s: (N, m)`` -> ``(N, 1 + m, d)`` (``w``, then ``dw/ds_i``) or ``(N, 1,
        d)``, chunked over ``N`` to bound the intermediates. ``weights: (P_1, ..., P_m, d')``
        replaces the stored ones (e.g. a contiguous copy of some of their components)."""
        return self.terms.evaluate(s, self.weights if weights is None else weights, jacobian)

    def rows_at_once(self, jacobian: bool, width: int) -> int:
        """The most queries :meth:`evaluate` takes in one product (more are chunked), with
        ``jacobian`` or not, for weights of ``width`` components."""
        return self.terms.rows_at_once(jacobian, width)

    # ------------------------------------------------------------------ anchors and search
    def anchor_axes(self) -> list[Tensor]:
        """Per axis the points ``(a_i,)`` a search starts from: a Lagrange basis's nodes, else
        the basis's anchors, as many as it takes in a grid of this PSOM's axes
        (:meth:`~torch_psom.basis.Basis.anchor_count`)."""
        return [b.anchors(b.anchor_count(self.dim)) for b in self.axes]

    def anchor_values(self, weights: Tensor | None = None) -> Tensor:
        """``w`` at every anchor, row-major over the anchor grid: ``(A, d)`` (the reference
        vectors themselves for a Lagrange PSOM). Cached until the weights change."""
        if weights is not None:
            return self.evaluate(self.anchor_points(), jacobian=False, weights=weights)[:, 0]
        if self._anchor_cache is None or self._anchor_cache[0] != self.generation:
            if self.is_lagrange:
                values = self.weights.reshape(-1, self.out_features)
            else:
                values = self.evaluate(self.anchor_points(), jacobian=False)[:, 0]
            self._anchor_cache = (self.generation, values)
        return self._anchor_cache[1]

    def anchor_points(self) -> Tensor:
        """Every anchor's grid coordinates, row-major: ``(A, m)``."""
        return grid_points(self.anchor_axes()).reshape(-1, self.dim)

    def anchor_coordinates(self, flat_index: Tensor) -> Tensor:
        """Grid coordinates of anchors by flat (row-major) index: ``(...)`` -> ``(..., m)``."""
        coords = []
        rest = flat_index
        for a in reversed(self.anchor_axes()):
            coords.append(a[rest % a.shape[0]])
            rest = rest // a.shape[0]
        return torch.stack(coords[::-1], -1)

    def best_match(self, x: Tensor, p: Tensor, k: int | None = None) -> Tensor:
        """Grid coordinates of the anchor(s) whose vectors are closest to ``x``, Eq. (7).

        Args:
            x: ``(..., d)`` queries (components with ``p_j = 0`` are ignored).
            p: ``(d,)`` non-negative weights of the distance.
            k: ``None`` for the best anchor, or the number of best anchors to return, best first.

        Returns:
            ``(..., m)`` for ``k=None``, else ``(..., k, m)``.
        """
        x_flat, batch = flatten_batch(self._check_query(x, p), 1)
        index, _ = self._nearest_anchors(x_flat, p, 1 if k is None else k)
        s = self.anchor_coordinates(index)  # (N, k, m)
        return unflatten_batch(s[:, 0] if k is None else s, batch)

    def _check_query(self, x: Tensor, p: Tensor) -> Tensor:
        check_tensor("x", x, ("...", self.out_features))
        check_like("x", x, self.weights, "the PSOM's buffers")
        check_tensor("p", p, (self.out_features,))
        check_like("p", p, self.weights, "the PSOM's buffers")
        if bool((p < 0).any()) or not bool((p > 0).any()):
            raise ValueError("p: expected non-negative weights with at least one positive")
        return x

    def _nearest_anchors(self, x: Tensor, p: Tensor, k: int) -> tuple[Tensor, Tensor]:
        """``x: (N, d)`` -> flat anchor indices ``(N, k)`` and squared distances ``(N, k)``,
        chunked so that at most ``_CHUNK_ELEMENTS`` distances exist at once."""
        check_positive_int("k", k)
        root_p = p.sqrt()
        W = augmented(self.anchor_values() * root_p)  # (A, d + 2)
        k = min(k, W.shape[0])
        chunk = min(x.shape[0], max(1, _CHUNK_ELEMENTS // W.shape[0]))
        costs = W.new_empty(x.shape[0], k)
        indices = torch.empty(x.shape[0], k, dtype=torch.long, device=W.device)
        for start in range(0, x.shape[0], chunk):
            part = x[start : start + chunk] * root_p  # (n, d)
            torch.topk(
                squared_distances(part[:, None], W)[:, 0],  # (n, A)
                k,
                dim=-1,
                largest=False,
                out=(costs[start : start + chunk], indices[start : start + chunk]),
            )
        return indices, costs.clamp_min_(0)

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

        Starts at the best-matching anchor and minimises the weighted distance over ``s`` inside
        the domain's box (widened by ``margin``) with the batched Levenberg–Marquardt of
        :mod:`torch_psom.solve`. Queries left off the manifold (cost above rounding) are
        started again from their next ``starts - 1`` best anchors; the lowest cost wins.

        Args:
            x: ``(..., d)`` queries; components with ``p_j = 0`` are free (the outputs).
            p: ``(d,)`` non-negative weights; ``p_j > 0`` marks the inputs.
            starts: how many best-matching anchors a query may start from.
            margin: fraction of each axis' span by which ``s`` may leave the domain's box.
            max_iterations: solver iterations per start; the tolerances follow the dtype
                (:func:`default_tolerances`).

        Returns:
            :class:`Completion` with leading shape ``(...)``.
        """
        x_flat, batch = flatten_batch(self._check_query(x, p), 1)
        check_positive_int("starts", starts)
        root_p = p.sqrt()

        def residual(s: Tensor, rows: Tensor) -> tuple[Tensor, Tensor]:
            T = self.evaluate(s, jacobian=True)  # (b, 1 + m, d)
            return root_p * (T[:, 0] - x_flat[rows]), root_p[:, None] * T[:, 1:].mT

        def start_points(rows: Tensor, count: int) -> tuple[Tensor, None]:
            return self.anchor_coordinates(self._nearest_anchors(x_flat[rows], p, count)[0]), None

        floor = rounding_floor(x_flat, p)
        lower, upper = self.bounds(margin)
        result, _ = multistart(
            residual,
            start_points,
            starts,
            lambda r, rows: r.converged & (r.cost <= floor[rows]),
            lower,
            upper,
            cost_tolerance=floor,
            max_iterations=max_iterations,
            **default_tolerances(x.dtype),
        )
        return Completion(
            s=unflatten_batch(result.x, batch),
            w=unflatten_batch(self.evaluate(result.x, jacobian=False)[:, 0], batch),
            residual=unflatten_batch((2 * result.cost).sqrt(), batch),
            converged=unflatten_batch(result.converged, batch),
            iterations=unflatten_batch(result.iterations, batch),
            status=unflatten_batch(result.status, batch),
        )


def _lagrange(name: str, nodes: Tensor, local: int | None) -> LagrangeBasis:
    """A Lagrange basis whose errors name the argument ``name``."""
    try:
        return LagrangeBasis(nodes, local)
    except ValueError as error:
        message = str(error)
        if message.startswith("nodes:"):
            message = name + message[len("nodes") :]
        raise ValueError(message) from None
    except TypeError as error:
        raise TypeError(str(error).replace("nodes:", f"{name}:", 1)) from None
