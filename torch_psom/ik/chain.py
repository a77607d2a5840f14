"""The chain a model learned from the end frame alone holds: its learned forward map.

``F(theta) = M_1(theta_1) ... M_f(theta_f)``, a product of factors along the joints, is either
a rigid chain (:class:`~torch_psom.ik.rigid.RigidChain`: a fixed frame before every joint and
after the last, each joint turning about or sliding along its own axis), or a chain of factor
PSOMs (:class:`FactorChain`), each mapping its joints (and the context inputs) to the
top rows of a homogeneous matrix. Both are evaluated at any joints, give the latent frame at a
cut, and their fit residual with its Jacobian (analytic) in compressed form (the triangular
factor of ``[J r]``: the cost, gradient and normal equations in as many rows as parameters,
however long the log), which :mod:`torch_psom.ik.chain_fit` fits and updates with.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from torch_psom.fit import triangular_factor
from torch_psom.fit.precision import GAUGE
from torch_psom.ik.relation import part_inputs
from torch_psom.psom import PSOM

# Rows of a chunk whose Jacobian is formed at once.
ROWS = 512
# Products of two design columns at a row that a factor's normal equations form at once (16 MB
# in float64): the rows of their chunk times the factor's functions squared.
PAIRS = 2**21


def homogeneous(top: Tensor) -> Tensor:
    """``(..., 3, 4)`` -> ``(..., 4, 4)`` with the bottom row ``[0, 0, 0, 1]``."""
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)


def column_weights(position_weight: float, like: Tensor) -> Tensor:
    """``(4,)`` the weights of a frame's columns in the fit: 1 on the rotation, the root of the
    position weight on the position."""
    w = like.new_ones(4)
    w[3] = position_weight**0.5
    return w


def products(Ms: Sequence[Tensor]) -> tuple[list[Tensor], list[Tensor]]:
    """Prefix and suffix products of matrices ``(..., 4, 4)``: ``before[j] = M_1 ... M_(j-1)``,
    ``after[j] = M_(j+1) ... M_f`` (identities at the ends)."""
    eye = torch.eye(4, dtype=Ms[0].dtype, device=Ms[0].device).expand_as(Ms[0])
    before, after = [eye], [eye]
    for M in Ms[:-1]:
        before.append(before[-1] @ M)
    for M in reversed(Ms[1:]):
        after.append(M @ after[-1])
    return before, after[::-1]


class Factors:
    """A chain of factor PSOMs over groups of joints, evaluated at the log's movements.

    Args:
        designs: per factor its design matrix at the movements ``(M, P_j)``.
        weights: ``(4,)`` the weights of a frame's columns.
    """

    def __init__(self, designs: Sequence[Tensor], weights: Tensor) -> None:
        self.designs = list(designs)
        self.weights = weights
        self.sizes = [D.shape[1] * 12 for D in designs]

    def matrices(self, W: Sequence[Tensor], rows: slice) -> list[Tensor]:
        """Every factor at the movements ``rows``: ``(b, m, 4, 4)``, from coefficients
        ``(b, P_j, 3, 4)``."""
        return [
            homogeneous(torch.einsum("mp,bpxy->bmxy", D[rows], w))
            for D, w in zip(self.designs, W, strict=True)
        ]

    def split(self, x: Tensor) -> list[Tensor]:
        """Coefficients ``(b, sum P_j 12)`` -> per factor ``(b, P_j, 3, 4)``."""
        return [w.unflatten(-1, (-1, 3, 4)) for w in x.split(self.sizes, -1)]

    def blocks(self, j: int, before: Tensor, after: Tensor, rows: slice) -> Tensor:
        """``d F_top / d W_j`` at the movements ``rows``, weighted: ``(b, m, 12, P_j 12)``."""
        D = self.designs[j][rows]
        J = torch.einsum("mk,bmap,bmqc->bmackpq", D, before[..., :3, :3], after)
        return (J * self.weights[:, None, None, None]).flatten(2, 3).flatten(-3)

    def normal_equations(self, j: int, W: Sequence[Tensor], F: Tensor) -> tuple[Tensor, Tensor]:
        """``(J^T J, J^T y)`` of factor ``j``'s least squares with the others fixed:
        ``(b, P 12, P 12)``, ``(b, P 12)``. Each movement's block of ``J^T J`` is a Kronecker
        product, ``phi phi^T (x) A^T A (x) R D R^T`` (``A`` the rotation block of the product
        before the factor, ``R`` the product after it, ``D`` the column weights squared), so
        ``J`` itself is never formed: the sum over the movements is one matrix product of the
        ``(b 144, m)`` blocks ``A^T A (x) R D R^T`` with the ``(m, P^2)`` pairs ``phi_k phi_l``,
        movements at most ``PAIRS / P^2`` at a time (the result and its reordering aside, no
        intermediate grows with the rows or the starts times ``P^2``)."""
        P = self.designs[j].shape[1]
        b = W[0].shape[0]
        JtJ = F.new_zeros(b * 144, P * P)  # rows (b, p, q, r, s), columns (k, l)
        Jty = F.new_zeros(b, P, 12)
        square = self.weights.square()
        step = max(1, min(ROWS, PAIRS // P**2))
        for start in range(0, F.shape[0], step):
            rows = slice(start, start + step)
            phi = self.designs[j][rows]
            before, after = products(self.matrices(W, rows))
            A, R = before[j][..., :3, :3], after[j]
            # What the other factors give alone: the translation of the product before.
            target = F[rows, :3, :] - torch.cat([torch.zeros_like(A), before[j][..., :3, 3:]], -1)
            AtA = (A.mT @ A).permute(0, 2, 3, 1)  # (b, 3, 3, m): p, r, movement
            RDR = ((R * square) @ R.mT).permute(0, 2, 3, 1)  # (b, 4, 4, m): q, s, movement
            blocks = AtA[:, :, None, :, None] * RDR[:, None, :, None]  # (b, 3, 4, 3, 4, m)
            pairs = (phi[:, :, None] * phi[:, None, :]).flatten(1)  # (m, P^2)
            JtJ.addmm_(blocks.reshape(b * 144, -1), pairs)
            Jty += phi.mT @ (A.mT @ (target * square) @ R.mT).flatten(2)  # (b, P, 12)
        size = P * 12
        JtJ = JtJ.view(b, 3, 4, 3, 4, P, P).permute(0, 5, 1, 2, 6, 3, 4)  # (b, P, 3, 4, P, 3, 4)
        return JtJ.reshape(b, size, size), Jty.reshape(b, size)

    def cost(self, x: Tensor, F: Tensor) -> Tensor:
        """The fit's squared residual summed over the movements at coefficients ``x (b, P)``:
        ``(b,)`` (no Jacobian formed)."""
        W = self.split(x)
        total = x.new_zeros(x.shape[0])
        for start in range(0, F.shape[0], ROWS):
            rows = slice(start, start + ROWS)
            Ms = self.matrices(W, rows)
            before, _ = products(Ms)
            left = ((before[-1] @ Ms[-1] - F[rows])[..., :3, :] * self.weights).square()
            total += left.flatten(1).sum(-1)
        return total

    def chunks(self, x: Tensor, F: Tensor) -> Iterator[tuple[Tensor, Tensor]]:
        """The fit's Jacobian and residual at coefficients ``x (b, P)``, movements ``ROWS``
        at a time: ``(b, 12 m, P)`` and ``(b, 12 m)``."""
        W = self.split(x)
        for start in range(0, F.shape[0], ROWS):
            rows = slice(start, start + ROWS)
            Ms = self.matrices(W, rows)
            before, after = products(Ms)
            J = torch.cat(
                [self.blocks(j, before[j], after[j], rows) for j in range(len(Ms))], -1
            ).flatten(1, 2)  # (b, 12 m, P)
            full = before[-1] @ Ms[-1]
            yield J, ((full - F[rows])[..., :3, :] * self.weights).flatten(-3)  # (b, 12 m)


def compress(chunks: Iterable[tuple[Tensor, Tensor]]) -> tuple[Tensor, Tensor]:
    """A residual given in chunks of Jacobian ``(b, k, P)`` and residual ``(b, k)``, compressed
    to the triangular factor of ``[J r]``: the same cost, gradient and normal equations in
    ``P + 1`` rows, however many the chunks hold: ``(b, P + 1)`` and ``(b, P + 1, P)``."""
    factor = None
    for J, r in chunks:
        factor = triangular_factor(J, r[..., None], factor)
    assert factor is not None
    return factor[..., -1], factor[..., :-1]


class LatentChain(nn.Module):
    """What both kinds of learned chain share: the joints of each factor, the weight of squared
    metres in their fit, the information an update folds new movements into (the triangular
    factor ``(P + 1, P + 1)`` of ``[J r]`` at the fit), and their residuals.

    Subclasses: :class:`~torch_psom.ik.rigid.RigidChain`, :class:`FactorChain`. They set
    :attr:`kind` and implement :meth:`flat`, :meth:`assign`, :meth:`frames_at`,
    :meth:`cut_frames`, :meth:`chunks` and :attr:`unknowns`.
    """

    kind = ""
    information: Tensor

    def __init__(
        self, columns: Sequence[slice], contexts: int, position_weight: float, information: Tensor
    ) -> None:
        super().__init__()
        self.columns = list(columns)
        self.contexts = contexts
        self.position_weight = position_weight
        self.register_buffer("information", information.detach().clone())

    def get_extra_state(self) -> dict[str, object]:
        """What the buffers do not hold: the kind, the factors' joints, the context count and
        the position weight (carried by ``state_dict()``)."""
        return {
            "kind": self.kind,
            "columns": [[c.start, c.stop] for c in self.columns],
            "contexts": self.contexts,
            "position_weight": self.position_weight,
        }

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`get_extra_state` returned."""
        self.columns = [slice(int(a), int(b)) for a, b in state["columns"]]
        self.contexts = int(state["contexts"])
        self.position_weight = float(state["position_weight"])

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
        # The buffers are as large as the chain: take the saved sizes, in this chain's dtype.
        for name, mine in self.named_buffers(recurse=False):
            key = prefix + name
            if key in state_dict:
                setattr(self, name, mine.new_empty(state_dict[key].shape))
        super()._load_from_state_dict(state_dict, prefix, *args)

    @property
    def unknowns(self) -> int:
        """The chain's parameters beyond its gauge."""
        raise NotImplementedError

    def flat(self) -> Tensor:
        """The parameters as one vector ``(P,)``, at the chain as it is."""
        raise NotImplementedError

    def assign(self, x: Tensor, information: Tensor | None = None) -> None:
        """Set the parameters ``x (P,)`` (as :meth:`flat` orders them), in place, and (if
        given) the information at them, the triangular factor of ``[J r]`` at the new
        :meth:`flat`."""
        raise NotImplementedError

    @property
    def sessions(self) -> int:
        """``S``, the sessions of the log it was fitted to (only a rigid chain learns more
        than one)."""
        return 1

    def frames_at(
        self, x: Tensor, joints: Tensor, context: Tensor | None, sessions: Tensor | None = None
    ) -> Tensor:
        """``F`` at parameters ``x (P,)``: ``(M, 4, 4)`` at ``joints (M, n)`` (as each
        movement's session measures it, given ``sessions (M,)``: a rigid chain's)."""
        raise NotImplementedError

    def cut_frames(self, joints: Tensor, context: Tensor | None, cut: int) -> Tensor:
        """The latent frame ``F_I (M, 4, 4)`` of a point on link ``cut``."""
        raise NotImplementedError

    def chunks(
        self,
        x: Tensor,
        joints: Tensor,
        context: Tensor | None,
        F: Tensor,
        sessions: Tensor | None = None,
    ) -> Iterator[tuple[Tensor, Tensor]]:
        """The weighted residual of ``F (M, 4, 4)`` and its Jacobian at parameters ``x (b,
        P)``, movements ``ROWS`` at a time: ``(b, 12 m, P)`` and ``(b, 12 m)`` (row-major: a
        movement's 12 entries together); ``sessions (M,)`` as :meth:`frames_at`."""
        raise NotImplementedError

    def frames(self, joints: Tensor, context: Tensor | None = None) -> Tensor:
        """The learned end frames ``(M, 4, 4)`` at ``joints (M, n)`` (and ``context (M, p)``)."""
        return self.frames_at(self.flat(), joints, context)

    def residual(
        self,
        x: Tensor,
        joints: Tensor,
        context: Tensor | None,
        F: Tensor,
        sessions: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """The weighted residual of ``F (M, 4, 4)`` at parameters ``x (b, P)``, compressed to
        the triangular factor of ``[J r]`` (the same cost, gradient and normal equations in
        ``P + 1`` rows, however long the log): ``(b, P + 1)`` and its Jacobian ``(b, P + 1,
        P)``."""
        return compress(self.chunks(x, joints, context, F, sessions))

    def movements(
        self,
        x: Tensor,
        information: Tensor,
        joints: Tensor,
        context: Tensor | None,
        F: Tensor,
        sessions: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Each movement's weighted residual ``(M, 12)`` at parameters ``x (P,)`` and its
        leverage ``(M,)`` under ``information`` (the triangular factor ``(P + 1, P + 1)`` of
        the fit's ``[J r]``): the mean over its 12 entries of ``J_i (J^T J)^+ J_i^T``, the
        pseudo-inverse taken in the range of ``J`` (its gauge directions, which no movement
        determines, left out: the leverages sum to the rank)."""
        P = x.shape[0]
        R = information[:P, :P]
        e, V = torch.linalg.eigh(R.mT @ R)
        keep = e > GAUGE * e.max()
        whiten = V[:, keep] * e[keep].rsqrt()  # (P, rank): (J^T J)^+ = whiten whiten^T
        residuals, leverages = [], []
        for J, r in self.chunks(x[None], joints, context, F, sessions):
            leverages.append((J[0] @ whiten).square().sum(-1).unflatten(0, (-1, 12)).mean(-1))
            residuals.append(r[0].unflatten(0, (-1, 12)))
        return torch.cat(residuals), torch.cat(leverages)


class FactorChain(LatentChain):
    """A chain of factor PSOMs with 12 outputs (the top rows of a homogeneous matrix) over
    groups of joints (and the context): ``F = M_1 ... M_f``. Its parameters are every factor's
    coefficients, determined up to a constant transform between neighbours (12 each).

    Args:
        factors: the factor PSOMs.
        columns: the joints of each factor.
        contexts: the number of context inputs every factor takes after its joints.
        position_weight: the weight of squared metres in the fit.
        information: ``(P + 1, P + 1)`` the triangular factor of ``[J r]`` at the fit.
    """

    kind = "factors"

    def __init__(
        self,
        factors: Sequence[PSOM],
        columns: Sequence[slice],
        contexts: int,
        position_weight: float,
        information: Tensor,
    ) -> None:
        super().__init__(columns, contexts, position_weight, information)
        self.factors = nn.ModuleList(factors)

    @property
    def psoms(self) -> list[PSOM]:
        """The factor PSOMs."""
        return list(self.factors)  # type: ignore[arg-type]

    @property
    def unknowns(self) -> int:
        """The coefficients less the constant transform between neighbours (12 each)."""
        return 12 * sum(p.size for p in self.psoms) - 12 * (len(self.psoms) - 1)

    def flat(self) -> Tensor:
        """Every factor's coefficients, ``(P,)``."""
        return torch.cat([p.weights.flatten() for p in self.psoms])

    def assign(self, x: Tensor, information: Tensor | None = None) -> None:
        """Set every factor's coefficients from ``x (P,)``, in place."""
        for p, w in zip(self.psoms, x.split([p.weights.numel() for p in self.psoms]),
                        strict=True):  # fmt: skip
            p.assign(w.reshape(p.weights.shape))
        if information is not None:
            self.information = information.detach().clone()

    def _designs(self, joints: Tensor, context: Tensor | None) -> list[Tensor]:
        return [
            p.design(part_inputs(joints, c, context))
            for p, c in zip(self.psoms, self.columns, strict=True)
        ]

    def frames_at(
        self, x: Tensor, joints: Tensor, context: Tensor | None, sessions: Tensor | None = None
    ) -> Tensor:
        """``F (M, 4, 4)`` at coefficients ``x (P,)`` and ``joints (M, n)`` (no sessions)."""
        _no_sessions(sessions)
        factors = Factors(self._designs(joints, context), column_weights(1.0, x))
        Ms = factors.matrices(factors.split(x[None]), slice(None))
        out = Ms[0]
        for M in Ms[1:]:
            out = out @ M
        return out[0]

    def cut_frames(self, joints: Tensor, context: Tensor | None, cut: int) -> Tensor:
        """The product of the factors of joints ``1..cut``; ``cut`` ends a factor."""
        ends = [c.stop for c in self.columns]
        if cut not in ends:
            raise ValueError(f"cut: expected the end of a factor {ends}, got {cut}")
        return functools.reduce(torch.matmul, [
            homogeneous(p(part_inputs(joints, c, context)).unflatten(-1, (3, 4)))
            for p, c in zip(self.psoms[: ends.index(cut) + 1], self.columns, strict=False)
        ])  # fmt: skip

    def chunks(
        self,
        x: Tensor,
        joints: Tensor,
        context: Tensor | None,
        F: Tensor,
        sessions: Tensor | None = None,
    ) -> Iterator[tuple[Tensor, Tensor]]:
        """The weighted residual and its Jacobian (see :class:`LatentChain`; no sessions)."""
        _no_sessions(sessions)
        weights = column_weights(self.position_weight, x)
        yield from Factors(self._designs(joints, context), weights).chunks(x, F)


def _no_sessions(sessions: Tensor | None) -> None:
    if sessions is not None:
        raise ValueError(
            "sessions: a chain of factors takes none; sessions are a rigid chain's (its base "
            "and tool frames per session)"
        )
