"""The basis options of a fit, resolved in one place, and the bases they build.

A fit takes ``basis=``, ``degree=``, ``context_degree=``, ``nodes=`` and ``local=``. The rules
that turn them into a basis are here and nowhere else (:meth:`BasisOptions.of`): ``nodes=`` or
``local=`` without ``basis=`` mean the Lagrange basis, ``degree=`` alone the trigonometric
(Fourier) one; options of the other family are refused. The trigonometric basis is Fourier
along revolute joints and polynomial along prismatic joints and context axes; the Lagrange basis
interpolates on nodes (a grid's own, Chebyshev nodes over the ranges, or given node tensors).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple, cast

from torch import Tensor

from torch_psom.basis import Basis, FourierBasis, LagrangeBasis, PolynomialBasis, nodes
from torch_psom.fit.reports import Axis

# The most distinct values of a context axis that a Lagrange basis takes as its nodes.
MAX_CONTEXT_NODES = 8

Degree = int | Sequence[int]
Nodes = int | Sequence[int] | Sequence[Tensor]


class BasisOptions(NamedTuple):
    """A fit's basis options, resolved (:meth:`of`).

    Attributes:
        family: ``"fourier"``, ``"lagrange"``, or None: the fit chooses.
        degree: the trigonometric degree along the joints (an int or one per joint), or None.
        context_degree: the polynomial degree along the context axes (an int or one per
            context axis), or None: chosen (or 1 where nothing chooses).
        nodes: Lagrange nodes (counts or node tensors), or None: a grid's own.
        local: the LPSOM subgrid size of the Lagrange basis, or None.
    """

    family: str | None = None
    degree: Degree | None = None
    context_degree: Degree | None = None
    nodes: Nodes | None = None
    local: int | None = None

    @classmethod
    def of(
        cls,
        basis: str | None = None,
        degree: Degree | None = None,
        context_degree: Degree | None = None,
        nodes: Nodes | None = None,
        local: int | None = None,
    ) -> BasisOptions:
        """The options resolved: ``nodes=`` or ``local=`` alone mean ``basis="lagrange"``,
        ``degree=`` alone ``basis="fourier"``.

        Raises:
            ValueError: an unknown basis, or options of the other family (``nodes``/``local``
                with the trigonometric basis, ``degree``/``context_degree`` with Lagrange's).
        """
        if basis is None and (local is not None or nodes is not None):
            basis = "lagrange"  # nodes and subgrids are the Lagrange basis's
        elif basis is None and degree is not None:
            basis = "fourier"  # a degree is the trigonometric (and polynomial) basis's
        if basis not in (None, "fourier", "lagrange"):
            raise ValueError(f"basis: expected 'fourier', 'lagrange' or None, got {basis!r}")
        if basis == "fourier" and (nodes is not None or local is not None):
            raise ValueError("nodes, local: only for basis='lagrange'")
        if basis == "lagrange" and (degree is not None or context_degree is not None):
            raise ValueError(
                "degree, context_degree: only for basis='fourier'; the Lagrange basis has nodes"
            )
        return cls(basis, degree, context_degree, nodes, local)

    def part(self, columns: slice, n: int) -> BasisOptions:
        """The options of a PSOM of the joints ``columns`` (of ``n``): per-joint sequences cut
        to its joints."""
        return self._replace(
            degree=cast(Degree | None, _sliced("degree", self.degree, columns, n)),
            nodes=cast(Nodes | None, _sliced("nodes", self.nodes, columns, n)),
        )

    @property
    def degree_one(self) -> bool:
        """The trigonometric basis of degree 1 along every joint (the default of a factor):
        what holds a rigid revolute or prismatic joint exactly."""
        if self.family == "lagrange":
            return False
        if self.degree is None or isinstance(self.degree, int):
            return self.degree in (None, 1)
        return all(d == 1 for d in self.degree)


def _sliced(name: str, value: object, columns: slice, n: int) -> object:
    """A per-joint option ``name`` (a sequence of ``n``) cut to ``columns``; others as they
    are."""
    if isinstance(value, (int, float)) or value is None:
        return value
    values = list(value)  # type: ignore[call-overload]
    if len(values) != n:
        raise ValueError(
            f"{name}: expected an int or {n} values (one per joint), got {len(values)}"
        )
    return values[columns]


def per_axis(name: str, value: object, m: int, minimum: int = 1) -> list[int]:
    """An int for every axis, or one int per axis."""
    if isinstance(value, int):
        values: list[object] = [value] * m
    elif isinstance(value, Sequence) and not isinstance(value, str):
        values = list(value)
    else:
        raise TypeError(f"{name}: expected an int or {m} of them, got {type(value).__name__}")
    if len(values) != m or any(
        isinstance(v, bool) or not isinstance(v, int) or v < minimum for v in values
    ):
        raise ValueError(f"{name}: expected an int >= {minimum} or {m} of them, got {value!r}")
    return cast(list[int], values)


def axis_degrees(axes: Sequence[Axis], joint: object, context: Sequence[int]) -> list[int]:
    """The degree of every axis: ``joint`` (an int, or one per joint axis) on the joints,
    ``context`` (one per context axis) on the context axes."""
    joints = [a for a in axes if a.kind != "context"]
    per_joint, per_context = iter(per_axis("degree", joint, len(joints))), iter(context)
    return [next(per_context) if a.kind == "context" else next(per_joint) for a in axes]


def fourier_size(axes: Sequence[Axis], degrees: Sequence[int]) -> int:
    """The number of tensor-product functions of trigonometric and polynomial bases."""
    pairs = zip(axes, degrees, strict=True)
    return math.prod([2 * d + 1 if a.kind == "revolute" else d + 1 for a, d in pairs])


def fourier_bases(axes: Sequence[Axis], degrees: Sequence[int], like: Tensor) -> list[Basis]:
    """Per axis its trigonometric (revolute) or polynomial (prismatic, context) basis of the
    given degree over the axis's range, in the dtype and on the device of ``like``."""
    out: list[Basis] = []
    for axis, d in zip(axes, degrees, strict=True):
        family = FourierBasis if axis.kind == "revolute" else PolynomialBasis
        out.append(family(axis.low, axis.high, d, dtype=like.dtype, device=like.device))
    return out


def fourier_label(axes: Sequence[Axis], degrees: Sequence[int]) -> str:
    """``"fourier degree 2"``, ``"fourier degree (1, 2)"``, with ``", context degree 1"``."""
    joint = [d for a, d in zip(axes, degrees, strict=True) if a.kind != "context"]
    context = [d for a, d in zip(axes, degrees, strict=True) if a.kind == "context"]
    label = "fourier degree " + _degree_label(joint[0] if len(set(joint)) == 1 else joint)
    if context:
        label += ", context degree " + _degree_label(
            context[0] if len(set(context)) == 1 else context
        )
    return label


def lagrange_bases(
    axes: Sequence[Axis],
    given: object,
    grid_nodes: Sequence[Tensor] | None,
    local: int | None,
    s: Tensor,
) -> list[Basis]:
    """Per axis a Lagrange basis on ``given`` nodes (counts of Chebyshev nodes over the
    ranges, or node tensors), or on ``grid_nodes`` where ``given`` is None; a context axis
    interpolates between its measured values ``s[:, i]``."""
    if given is None and grid_nodes is not None:
        points = list(grid_nodes)
    elif (
        isinstance(given, Sequence)
        and not isinstance(given, int)
        and all(isinstance(a, Tensor) for a in given)
    ):
        if len(given) != len(axes):
            raise ValueError(f"nodes: expected {len(axes)} node tensors, got {len(given)}")
        points = [a.to(s) for a in given]
    else:  # counts for the joints; a context axis interpolates between its measured values
        joints = [a for a in axes if a.kind != "context"]
        counts = iter(per_axis("nodes", given, len(joints), minimum=2))
        points = []
        for i, a in enumerate(axes):
            if a.kind != "context":
                points.append(nodes(a.low, a.high, next(counts), dtype=s.dtype, device=s.device))
                continue
            values = s[:, i].unique()
            if values.numel() > MAX_CONTEXT_NODES:
                raise ValueError(
                    f"nodes: {a.name} takes {values.numel()} distinct values; a Lagrange basis "
                    f"along a context has its measured values as nodes, at most "
                    f"{MAX_CONTEXT_NODES}: use basis='fourier' (polynomial along the context)"
                )
            points.append(values)
    return [LagrangeBasis(a, local) for a in points]


def lagrange_label(bases: Sequence[Basis], own_grid: bool, local: int | None) -> str:
    """``"lagrange 8x8x8"``, with ``" (the grid's nodes)"`` and ``", local=4"``."""
    label = "lagrange " + "x".join(str(b.size) for b in bases)
    if own_grid:
        label += " (the grid's nodes)"
    return label + (f", local={local}" if local is not None else "")


def basis_of(axes: Sequence[Axis], s: Tensor, options: BasisOptions) -> tuple[list[Basis], str]:
    """One basis from resolved ``options``, chosen by nobody: the trigonometric basis (the
    default where ``options.family`` is None) of ``degree`` (1) on the joints and
    ``context_degree`` (1) on the context axes, or the Lagrange basis on ``nodes`` (required)
    with ``local``; and its label. ``s: (M, m)`` gives the dtype and device (and a context
    axis's measured values, for Lagrange nodes along it)."""
    if options.family == "lagrange":
        if options.nodes is None:
            raise ValueError(
                "nodes: a Lagrange basis needs its nodes here (an int or one per joint)"
            )
        bases = lagrange_bases(axes, options.nodes, None, options.local, s)
        return bases, lagrange_label(bases, False, options.local)
    contexts = sum(a.kind == "context" for a in axes)
    given = options.context_degree
    context = per_axis("context_degree", 1 if given is None else given, contexts)
    degrees = axis_degrees(axes, 1 if options.degree is None else options.degree, context)
    return fourier_bases(axes, degrees, s), fourier_label(axes, degrees)


def _degree_label(degree: object) -> str:
    if isinstance(degree, int):
        return str(degree)
    return "(" + ", ".join(map(str, degree)) + ")"  # type: ignore[call-overload]
