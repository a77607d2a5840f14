"""One-dimensional bases: the functions a PSOM uses along each of its axes.

A PSOM's basis functions are tensor products of one 1-D basis per axis. Every family here has
one interface, as ``numpy.polynomial``'s do: values and first derivatives at any points of the
axis, a domain ``[low, high]``, and the points a search starts from along the axis
(:meth:`Basis.anchors`). Constants that can be recomputed are non-persistent buffers, so
``.to()`` moves them and ``state_dict()`` leaves them out.

- :class:`LagrangeBasis`: the Lagrange polynomials of a set of nodes (Walter & Ritter's PSOM):
  interpolating, the coefficients are values at the nodes. ``local=n'`` gives the LPSOM: at each
  point only the ``n'`` nodes around it count.
- :class:`FourierBasis`: ``1, cos t, sin t, ..., cos(d t), sin(d t)`` of the angle's offset from
  the domain's centre. A rigid revolute chain's forward kinematics is multilinear in
  ``(cos theta_i, sin theta_i)``: degree 1 is exact for it over any range.
- :class:`PolynomialBasis`: Chebyshev polynomials ``T_0 ... T_d`` of the domain mapped onto
  ``[-1, 1]``, for prismatic joints (exact at degree 1 for a rigid chain) and context axes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal, NamedTuple

import torch
from torch import Tensor, nn

from torch_psom._checks import check_nodes, check_positive_int

Layout = Literal["uniform", "chebyshev"]
LAYOUTS: tuple[str, ...] = ("uniform", "chebyshev")


def nodes(
    low: float,
    high: float,
    q: int,
    layout: Layout = "chebyshev",
    *,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> Tensor:
    """Return ``q`` node coordinates on ``[low, high]``, ends included: ``(q,)``.

    Args:
        low, high: the interval, ``low < high``.
        q: number of nodes, ``q >= 2``.
        layout: ``"chebyshev"`` (default): the Chebyshev–Lobatto points
            ``(low + high)/2 - (high - low)/2 * cos(pi j / (q - 1))``, the extrema of the
            Chebyshev polynomial T_(q-1). This family keeps both interval ends (a movement plan
            must visit the range borders, where IK solutions often lie) and its Lebesgue constant
            grows only logarithmically in ``q``, so high-degree interpolation amplifies
            measurement noise far less than on equally spaced nodes. ``"uniform"``: equally
            spaced, as in the paper.
    """
    if isinstance(q, bool) or not isinstance(q, int):
        raise TypeError(f"q: expected an int, got {type(q).__name__}")
    if q < 2:
        raise ValueError(f"q: expected at least 2 nodes, got {q}")
    if not (math.isfinite(low) and math.isfinite(high)) or not low < high:
        raise ValueError(f"low, high: expected finite low < high, got low={low}, high={high}")
    j = torch.arange(q, dtype=dtype, device=device)
    if layout == "uniform":
        t = j / (q - 1)
    elif layout == "chebyshev":
        t = (1.0 - torch.cos(math.pi * j / (q - 1))) / 2.0
        t[0], t[-1] = 0.0, 1.0  # exact ends, free of cos rounding
    else:
        raise ValueError(f"layout: expected one of {LAYOUTS}, got {layout!r}")
    return low + (high - low) * t


def _leave_one_out(diff: Tensor) -> Tensor:
    """``prod_{j != i} diff_j`` for each ``i`` of ``diff: (..., q)``: prefix times suffix
    products (two cumulative products), ``O(q)`` and division-free."""
    ones = torch.ones_like(diff[..., :1])
    prefix = torch.cat([ones, diff[..., :-1]], -1).cumprod(-1)  # prod_{j < i}
    suffix = torch.cat([diff[..., 1:], ones], -1).flip(-1).cumprod(-1).flip(-1)  # prod_{j > i}
    return prefix * suffix


def _lagrange_constants(nodes: Tensor) -> tuple[Tensor, Tensor]:
    """The denominators ``prod_{j != i} (a_i - a_j)``: ``(..., q)``, and the differentiation
    matrix ``D_ki = L_i'(a_k)``: ``(..., q, q)``, of nodes ``(..., q)``."""
    gaps = nodes[..., :, None] - nodes[..., None, :]  # (..., q, q): a_k - a_i
    # The denominators are the numerators' products taken at s = a_i.
    denom = _leave_one_out(gaps).diagonal(dim1=-2, dim2=-1)
    q = nodes.shape[-1]
    eye = torch.eye(q, dtype=torch.bool, device=nodes.device)
    safe = torch.where(eye, torch.ones_like(gaps), gaps)
    # D_ki = denom_k / (denom_i (a_k - a_i)) off the diagonal, D_kk = sum_{j != k} 1/(a_k - a_j).
    off = denom[..., :, None] / (denom[..., None, :] * safe)
    diagonal = torch.where(eye, torch.zeros_like(gaps), 1 / safe).sum(-1)
    return denom, torch.where(eye, torch.diag_embed(diagonal), off)


def _lagrange_values(
    s: Tensor, nodes: Tensor, denom: Tensor, D: Tensor | None
) -> tuple[Tensor, Tensor | None]:
    """Values ``(..., q)`` (and derivatives, with ``D``) of the Lagrange basis at ``s (...)``."""
    values = _leave_one_out(s[..., None] - nodes) / denom
    if D is None:
        return values, None
    return values, (values[..., None, :] @ D)[..., 0, :]


def lagrange(s: Tensor, nodes: Tensor, derivative: bool = False) -> tuple[Tensor, Tensor | None]:
    """Lagrange basis values (and first derivatives) at points ``s``.

    ``L_i(s) = prod_{j != i} (s - a_j) / (a_i - a_j)``. Numerator and denominator are the same
    prefix-times-suffix products, at ``s`` and at ``a_i``, so nothing is ever divided by
    ``s - a_j`` and the basis is exact on a node (the same operations give one 1, the rest are
    exactly 0). The derivatives are ``L'(s) = L(s) D`` with the differentiation matrix
    ``D_ki = L_i'(a_k)``: ``L_i'`` has degree ``q - 2`` and is reproduced exactly by its values at
    the nodes. ``O(q)`` per point plus one ``q x q`` product.

    Args:
        s: ``(...)`` points.
        nodes: ``(..., q)`` strictly increasing node coordinates, broadcastable against ``s``
            (a shared ``(q,)`` vector, or one per point for local subgrids).
        derivative: also return ``dL_i/ds``.

    Returns:
        ``(values, derivatives)``, each ``(..., q)``; ``derivatives`` is ``None`` unless asked.
    """
    denom, D = _lagrange_constants(nodes)
    return _lagrange_values(s, nodes, denom, D if derivative else None)


# Anchors of a grid of axes without nodes: at most this many points beyond a few axes.
_ANCHOR_BUDGET = 4096


def _anchors_per_axis(dim: int, most: int) -> int:
    """Anchors per axis of a ``dim``-axis grid: ``most``, fewer where the grid would pass
    ``_ANCHOR_BUDGET`` points, at least 3."""
    return max(3, min(most, round(_ANCHOR_BUDGET ** (1 / dim))))


class Basis(nn.Module):
    """One axis of a PSOM: :attr:`size` functions of a coordinate on ``[low, high]``.

    Subclasses implement :meth:`terms` (their constants, evaluated by :class:`Stacked`),
    :attr:`size`, the domain and :meth:`config`.
    """

    kind: str = ""

    @property
    def size(self) -> int:
        """``P``, the number of functions."""
        raise NotImplementedError

    @property
    def low(self) -> Tensor:
        """``()`` the domain's lower end."""
        raise NotImplementedError

    @property
    def high(self) -> Tensor:
        """``()`` the domain's upper end."""
        raise NotImplementedError

    def terms(self) -> Stacked:
        """The basis as tensors: its constants, one axis (:class:`Stacked`)."""
        raise NotImplementedError

    def values_and_derivatives(
        self, s: Tensor, derivative: bool = True
    ) -> tuple[Tensor, Tensor | None]:
        """``s: (N,)`` -> values ``(N, P)`` and, if asked, derivatives ``(N, P)``."""
        values, slopes = self.terms().values(s[:, None], derivative)
        return values[:, 0], None if slopes is None else slopes[:, 0]

    def forward(self, s: Tensor) -> Tensor:
        """The functions' values at ``s: (N,)``: ``(N, P)``."""
        return self.values_and_derivatives(s, derivative=False)[0]

    @property
    def period(self) -> float | None:
        """The period of the functions (a turn for the Fourier basis), or None."""
        return None

    def anchor_count(self, dim: int) -> int:
        """How many anchors this axis takes in a grid of ``dim`` axes: 8 up to 4 axes, then
        so that the grid stays near 4096 points."""
        return _anchors_per_axis(dim, 8)

    def anchors(self, count: int) -> Tensor:
        """``(a,)`` points along the axis where a search may start: ``count`` Chebyshev–Lobatto
        points of the domain (the Lagrange basis: its nodes; the Fourier basis: evenly spaced
        angles)."""
        return nodes(
            float(self.low), float(self.high), count, dtype=self.low.dtype, device=self.low.device
        )

    def config(self) -> dict[str, Any]:
        """What rebuilds the basis (:func:`basis_from_config`): its kind and plain numbers or
        CPU tensors."""
        raise NotImplementedError


class LagrangeBasis(Basis):
    """The Lagrange polynomials of ``q`` nodes: interpolation, exact at every node.

    Args:
        nodes: ``(q,)`` strictly increasing node coordinates (uniform, Chebyshev or any).
        local: ``None`` for the whole grid (degree ``q - 1``). An int ``n' >= 2`` makes the
            LPSOM's basis: at a point only the ``n'`` nodes whose central cell holds it count
            (shifted inward at the borders), degree ``n' - 1``; the other functions are 0 there.

    Buffers: ``nodes`` (persistent); the denominators and differentiation matrices of every
    window of ``n'`` consecutive nodes (non-persistent, rebuilt on load).
    """

    kind = "lagrange"
    nodes: Tensor
    denominators: Tensor
    differentiation: Tensor

    def __init__(self, nodes: Tensor, local: int | None = None) -> None:
        super().__init__()
        check_nodes("nodes", nodes)
        if local is not None:
            check_positive_int("local", local, minimum=2)
        self.local = local
        self.register_buffer("nodes", nodes.detach().clone())
        self.register_buffer("denominators", torch.empty(0), persistent=False)
        self.register_buffer("differentiation", torch.empty(0), persistent=False)
        self._refresh()

    @property
    def size(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def low(self) -> Tensor:
        return self.nodes[0]

    @property
    def high(self) -> Tensor:
        return self.nodes[-1]

    @property
    def window(self) -> int:
        """How many nodes count at a point: ``q``, or ``min(local, q)`` for an LPSOM."""
        return self.size if self.local is None else min(self.local, self.size)

    def _refresh(self) -> None:
        """Recompute the constants of every window of consecutive nodes."""
        n = self.window
        windows = self.nodes.unfold(0, n, 1)  # (q - n + 1, n)
        denom, D = _lagrange_constants(windows)
        self.denominators, self.differentiation = denom, D

    def _load_from_state_dict(self, *args: Any, **kwargs: Any) -> None:
        super()._load_from_state_dict(*args, **kwargs)
        self._refresh()

    def get_extra_state(self) -> dict[str, int | None]:
        """``local`` travels in ``state_dict()``: a loaded LPSOM stays an LPSOM."""
        return {"local": self.local}

    def set_extra_state(self, state: dict[str, int | None]) -> None:
        self.local = state["local"]
        self._refresh()

    def extra_repr(self) -> str:
        return f"q={self.size}, local={self.local}"

    def anchors(self, count: int) -> Tensor:
        """The nodes (``count`` is ignored): the stored points of the paper's PSOM."""
        return self.nodes

    def terms(self) -> Stacked:
        return Stacked(
            "lagrange", (self.nodes[None], self.denominators[None], self.differentiation[None])
        )

    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, "nodes": self.nodes.detach().cpu(), "local": self.local}


class _DomainBasis(Basis):
    """A basis on a domain ``[low, high]`` (buffer ``domain: (2,)``) with a ``degree``."""

    domain: Tensor

    def __init__(
        self,
        low: float | Tensor,
        high: float | Tensor,
        degree: int,
        *,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        self.degree = check_positive_int("degree", degree)
        domain = torch.as_tensor([float(low), float(high)], dtype=dtype or torch.float64)
        if not bool(torch.isfinite(domain).all()) or not domain[0] < domain[1]:
            raise ValueError(f"low, high: expected finite low < high, got {domain.tolist()}")
        self.register_buffer("domain", domain.to(device))

    @property
    def low(self) -> Tensor:
        return self.domain[0]

    @property
    def high(self) -> Tensor:
        return self.domain[1]

    def get_extra_state(self) -> dict[str, int]:
        return {"degree": self.degree}

    def set_extra_state(self, state: dict[str, int]) -> None:
        self.degree = int(state["degree"])

    def extra_repr(self) -> str:
        return f"degree={self.degree}, domain=[{float(self.low):.6g}, {float(self.high):.6g}]"

    def config(self) -> dict[str, Any]:
        low, high = self.domain.tolist()
        return {"kind": self.kind, "low": low, "high": high, "degree": self.degree}


class FourierBasis(_DomainBasis):
    """``1, cos t, sin t, cos 2t, sin 2t, ..., cos(d t), sin(d t)`` with ``t = s - c``, the
    offset from the domain's centre ``c``: ``2 d + 1`` functions.

    The offset spans the same functions as the angle itself (``cos(s - c)`` and ``sin(s - c)``
    are combinations of ``cos s`` and ``sin s``) and keeps them well apart over narrow ranges.
    Degree 1 represents any rigid revolute joint exactly; higher degrees what bends with it.
    """

    kind = "fourier"

    @property
    def size(self) -> int:
        return 2 * self.degree + 1

    def terms(self) -> Stacked:
        k = torch.arange(1, self.degree + 1, dtype=self.low.dtype, device=self.low.device)
        return Stacked("fourier", ((0.5 * (self.low + self.high)).reshape(1), k))

    @property
    def period(self) -> float:
        return 2 * math.pi

    def anchor_count(self, dim: int) -> int:
        """8 up to 2 axes, 6 for 3 and 4, then so that the grid stays near 4096 points. A
        composite search scores every anchor of one virtual robot against every one of the
        other's; 6 evenly spaced angles leave no angle of the axis farther from one than 8
        Chebyshev–Lobatto points did, and 8^3 x 8^4 made a 7-joint arm's search most of its
        solve (1000 targets over the arms' limits, 6 against 8 evenly spaced, two runs on a
        noisy machine: the iiwa 14 2.9-3.2x the solves per second, the Panda 2.5-3.4x, the UR5
        0.8-1.9x; mean iterations 8.7 -> 9.2, 16.9 -> 20.2 and 10.5 -> 11.7)."""
        return 8 if dim <= 2 else _anchors_per_axis(dim, 6)

    def anchors(self, count: int) -> Tensor:
        """``count`` evenly spaced angles about the domain's centre, ``(count,)``: the middles
        of ``count`` equal parts of the domain, or angles a ``1 / count`` turn apart where it
        spans a turn or more (the functions repeat every turn). No angle the axis takes is then
        farther than half their spacing from one, and none is a joint limit: a start on a
        limit is held there by the box from its first step (a search from the domain's ends
        and the points between sent 16 % of a Panda's targets and 5 % of an iiwa 14's over
        their limits to further starts, 10 and 1 % from these; from Chebyshev–Lobatto points,
        dense at the ends, 40 % of a UR5's over +-360 deg)."""
        count = check_positive_int("count", count)
        low, high = float(self.low), float(self.high)
        spacing = min(high - low, 2 * math.pi) / count
        k = torch.arange(count, dtype=self.low.dtype, device=self.low.device) - (count - 1) / 2
        return 0.5 * (low + high) + k * spacing


class PolynomialBasis(_DomainBasis):
    """Chebyshev polynomials ``T_0 ... T_d`` of ``x = (2 s - low - high) / (high - low)``:
    ``d + 1`` functions, well conditioned on the domain, which they map onto ``[-1, 1]``."""

    kind = "polynomial"

    @property
    def size(self) -> int:
        return self.degree + 1

    def terms(self) -> Stacked:
        centre, scale = 0.5 * (self.low + self.high), 2 / (self.high - self.low)
        orders = torch.arange(self.size, dtype=self.low.dtype, device=self.low.device)
        return Stacked("polynomial", (centre.reshape(1), scale.reshape(1), orders))


class Stacked(NamedTuple):
    """The constants of ``m`` bases of one family, size (and window), stacked along a first
    axis: tensors only, so that compiled graphs take them as inputs and guard no module
    (:meth:`Basis.terms` gives one axis, :func:`stack` joins them, :meth:`values` evaluates).

    Attributes:
        kind: the family: ``"lagrange"``, ``"fourier"`` or ``"polynomial"``.
        constants: per axis first, then any shared by the axes: Lagrange ``nodes (m, q)``,
            the denominators ``(m, W, n)`` and differentiation matrices ``(m, W, n, n)`` of its
            ``W`` windows of ``n`` consecutive nodes (``W = 1, n = q``: the whole grid);
            Fourier the domains' centres ``(m,)`` and the frequencies ``1..d`` ``(d,)``;
            polynomial the domains' centres and ``2 / (high - low)`` ``(m,)`` each and the
            orders ``0..d`` ``(d + 1,)`` (read for their count: the degree, static in a graph).
    """

    kind: str
    constants: tuple[Tensor, ...]

    @property
    def axes(self) -> int:
        """``m``, the axes stacked."""
        return int(self.constants[0].shape[0])

    @property
    def size(self) -> int:
        """``P``, the functions per axis."""
        if self.kind == "fourier":
            return 2 * int(self.constants[1].shape[0]) + 1
        return int(self.constants[0 if self.kind == "lagrange" else 2].shape[-1])

    @property
    def shared(self) -> int:
        """How many of the last constants the axes share."""
        return 0 if self.kind == "lagrange" else 1

    def values(self, s: Tensor, derivative: bool) -> tuple[Tensor, Tensor | None]:
        """Values ``(N, m, P)`` (and derivatives) at ``s: (N, m)``, axis ``i`` by basis ``i``.
        Pure tensor code (compiled solves run it)."""
        if self.kind == "fourier":
            centre, k = self.constants  # (m,), (d,)
            angle = (s - centre)[..., None] * k  # (N, m, d)
            cos, sin = torch.cos(angle), torch.sin(angle)
            one = torch.ones_like(angle[..., :1])
            values = torch.cat([one, torch.stack([cos, sin], -1).flatten(-2)], -1)
            if not derivative:
                return values, None
            slopes = torch.stack([-k * sin, k * cos], -1).flatten(-2)
            return values, torch.cat([torch.zeros_like(one), slopes], -1)
        if self.kind == "polynomial":
            centre, scale, orders = self.constants  # (m,), (m,), (d + 1,)
            x = (s - centre) * scale
            T = [torch.ones_like(x), x]
            dT = [torch.zeros_like(x), torch.ones_like(x)]
            for _ in range(2, orders.shape[0]):  # T_(j+1) = 2 x T_j - T_(j-1), and its slope
                T.append(2 * x * T[-1] - T[-2])
                dT.append(2 * T[-2] + 2 * x * dT[-1] - dT[-2])
            values = torch.stack(T[: orders.shape[0]], -1)
            if not derivative:
                return values, None
            return values, torch.stack(dT[: orders.shape[0]], -1) * scale[:, None]
        if self.kind != "lagrange":
            raise ValueError(f"kind: expected one of {sorted(BASES)}, got {self.kind!r}")
        nodes, denominators, D = self.constants
        return _windowed_lagrange(s, nodes, denominators, D, derivative)

    def joined(self, other: Stacked) -> Stacked:
        """These axes, then ``other``'s (of the same family, size and window)."""
        k = len(self.constants) - self.shared
        own = [torch.cat([a, b]) for a, b in zip(self.constants[:k], other.constants, strict=False)]
        return Stacked(self.kind, (*own, *self.constants[k:]))


def _windowed_lagrange(
    s: Tensor, nodes: Tensor, denominators: Tensor, D: Tensor, derivative: bool
) -> tuple[Tensor, Tensor | None]:
    """The Lagrange bases of ``nodes (m, q)`` at ``s (N, m)`` through their windows of ``n``
    nodes (:class:`Stacked`'s constants): ``(N, m, q)`` values (and derivatives), 0 outside
    the window that holds each point (an LPSOM's), the whole grid where ``n = q``."""
    q, n = nodes.shape[-1], denominators.shape[-1]
    if n == q:  # the whole grid: one window
        return _lagrange_values(s, nodes, denominators[:, 0], D[:, 0] if derivative else None)
    if n % 2 == 0:  # even: centre the cell that holds s
        start = torch.searchsorted(nodes, s.mT.contiguous(), right=True).mT - 1 - (n // 2 - 1)
    else:  # odd: centre the nearest node
        start = (s[..., None] - nodes).abs().argmin(-1) - n // 2
    start = start.clamp(0, q - n)  # (N, m)
    axis = torch.arange(nodes.shape[0], device=s.device)
    index = start[..., None] + torch.arange(n, device=s.device)  # (N, m, n)
    local, local_d = _lagrange_values(
        s, nodes[axis[:, None], index], denominators[axis, start],
        D[axis, start] if derivative else None,
    )  # fmt: skip
    values = s.new_zeros(*s.shape, q).scatter_(-1, index, local)
    if local_d is None:
        return values, None
    return values, s.new_zeros(*s.shape, q).scatter_(-1, index, local_d)


def stack(bases: Sequence[Basis]) -> tuple[Stacked, ...]:
    """The bases as tensors: each run of consecutive axes of one family, size and window
    stacked (:class:`Stacked`), in axis order."""
    groups: list[tuple[tuple[object, ...], Stacked]] = []
    for b in bases:
        terms = b.terms()
        key = (type(b), b.size, getattr(b, "window", None))
        if groups and groups[-1][0] == key:
            groups[-1] = (key, groups[-1][1].joined(terms))
        else:
            groups.append((key, terms))
    return tuple(terms for _, terms in groups)


BASES: dict[str, type[Basis]] = {
    cls.kind: cls for cls in (LagrangeBasis, FourierBasis, PolynomialBasis)
}


def basis_from_config(config: dict[str, Any], dtype: torch.dtype = torch.float64) -> Basis:
    """Rebuild a basis from :meth:`Basis.config`, in ``dtype``."""
    kind = config.get("kind")
    if kind == "lagrange":
        return LagrangeBasis(config["nodes"].to(dtype), config["local"])
    if kind in ("fourier", "polynomial"):
        family = FourierBasis if kind == "fourier" else PolynomialBasis
        return family(config["low"], config["high"], config["degree"], dtype=dtype)
    raise ValueError(f"basis: expected a kind in {sorted(BASES)}, got {kind!r}")
