"""The chain a model learned from the end frame alone holds: its learned forward map.

``F(theta) = M_1(theta_1) ... M_f(theta_f)``, a product of factors along the joints, is either
a rigid chain, the product of exponentials ``exp(xi_1 (theta_1 - c_1)) ... exp(xi_n (theta_n -
c_n)) M_0`` (a twist per joint and the home frame), or a chain of factor PSOMs, each mapping its
joints (and the context inputs) to the top rows of a homogeneous matrix. Both are evaluated at
any joints, give the latent frame at a cut, and their fit residual with its Jacobian in
compressed form (the triangular factor of ``[J r]``: the cost, gradient and normal equations in
as many rows as parameters, however long the log), which :mod:`torch_psom.ik.chain_fit` fits and
updates with.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from torch_psom.fit import triangular_factor
from torch_psom.ik.relation import part_inputs
from torch_psom.pose import twist_frames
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


def rigid_frames(x: Tensor, joints: Tensor, centre: Tensor, home: Tensor) -> Tensor:
    """The product of exponentials at parameters ``x (6 n + 6,)`` (a twist per joint, then a
    motion of the home frame): ``(m, 4, 4)`` at ``joints (m, n)``."""
    n = joints.shape[1]
    twists = x[: 6 * n].reshape(n, 6)
    T = twist_frames(twists[0], joints[:, 0] - centre[0])
    for i in range(1, n):
        T = T @ twist_frames(twists[i], joints[:, i] - centre[i])
    return T @ twist_frames(x[6 * n :], x.new_ones(())) @ home


class LatentChain(nn.Module):
    """The learned forward map of a model fitted from the end frame alone, and the information
    an update folds new movements into.

    Either ``"rigid"``: a twist per joint and the home frame, ``F = exp(xi_1 (theta_1 - c_1))
    ... exp(xi_n (theta_n - c_n)) M_0`` (buffers ``twists (n, 6)``, ``home (4, 4)``, ``centre
    (n,)``); or ``"factors"``: factor PSOMs with 12 outputs over groups of joints (and the
    context), ``F = M_1 ... M_f``.

    Args:
        kind: ``"rigid"`` or ``"factors"``.
        columns: the joints of each factor (one per joint for ``"rigid"``).
        contexts: the number of context inputs (factors only).
        position_weight: the weight of squared metres in the fit.
        information: ``(P + 1, P + 1)`` the triangular factor of ``[J r]`` at the fit.
        twists, home, centre: the rigid chain's (``"rigid"``).
        factors: the factor PSOMs (``"factors"``).
    """

    twists: Tensor
    home: Tensor
    centre: Tensor
    information: Tensor

    def __init__(
        self,
        kind: str,
        columns: Sequence[slice],
        contexts: int,
        position_weight: float,
        information: Tensor,
        *,
        twists: Tensor | None = None,
        home: Tensor | None = None,
        centre: Tensor | None = None,
        factors: Sequence[PSOM] = (),
    ) -> None:
        super().__init__()
        if kind not in ("rigid", "factors"):
            raise ValueError(f"kind: expected 'rigid' or 'factors', got {kind!r}")
        self.kind = kind
        self.columns = list(columns)
        self.contexts = contexts
        self.position_weight = position_weight
        self.factors = nn.ModuleList(factors)
        ref = information
        empty = ref.new_zeros(0)
        self.register_buffer("twists", empty if twists is None else twists.detach().clone())
        self.register_buffer("home", empty if home is None else home.detach().clone())
        self.register_buffer("centre", empty if centre is None else centre.detach().clone())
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
        self.kind = str(state["kind"])
        self.columns = [slice(int(a), int(b)) for a, b in state["columns"]]
        self.contexts = int(state["contexts"])
        self.position_weight = float(state["position_weight"])

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
        # The buffers are as large as the chain: take the saved sizes, in this chain's dtype.
        for name in ("twists", "home", "centre", "information"):
            key = prefix + name
            if key in state_dict:
                mine = getattr(self, name)
                setattr(self, name, mine.new_empty(state_dict[key].shape))
        super()._load_from_state_dict(state_dict, prefix, *args)

    @property
    def psoms(self) -> list[PSOM]:
        """The factor PSOMs (``"factors"``; empty for a rigid chain)."""
        return list(self.factors)  # type: ignore[arg-type]

    @property
    def unknowns(self) -> int:
        """The chain's parameters beyond its gauge: ``6 n + 6`` for a rigid chain (a twist per
        joint, the home frame's motion), for factors their coefficients less the constant
        transform between neighbours (12 each)."""
        if self.kind == "rigid":
            return self.twists.numel() + 6
        return 12 * sum(p.size for p in self.psoms) - 12 * (len(self.psoms) - 1)

    def flat(self) -> Tensor:
        """The parameters as one vector ``(P,)``: the twists and a zero motion of the home
        frame, or every factor's coefficients."""
        if self.kind == "rigid":
            return torch.cat([self.twists.flatten(), self.twists.new_zeros(6)])
        return torch.cat([p.weights.flatten() for p in self.psoms])

    def assign(self, x: Tensor, information: Tensor | None = None) -> None:
        """Set the parameters ``x (P,)`` (as :meth:`flat` orders them; a rigid chain's home
        motion is applied to its home frame), in place, and (if given) the information at
        them, the triangular factor of ``[J r]`` at :meth:`flat`."""
        if self.kind == "rigid":
            n = self.twists.shape[0]
            self.home.copy_(twist_frames(x[6 * n :], x.new_ones(())) @ self.home)
            self.twists.copy_(x[: 6 * n].reshape(n, 6))
        else:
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

    def frames_at(self, x: Tensor, joints: Tensor, context: Tensor | None) -> Tensor:
        """``F`` at parameters ``x (P,)``: ``(M, 4, 4)`` at ``joints (M, n)``."""
        if self.kind == "rigid":
            return rigid_frames(x, joints, self.centre, self.home)
        factors = Factors(self._designs(joints, context), column_weights(1.0, x))
        Ms = factors.matrices(factors.split(x[None]), slice(None))
        out = Ms[0]
        for M in Ms[1:]:
            out = out @ M
        return out[0]

    def frames(self, joints: Tensor, context: Tensor | None = None) -> Tensor:
        """The learned end frames ``(M, 4, 4)`` at ``joints (M, n)`` (and ``context (M, p)``)."""
        return self.frames_at(self.flat(), joints, context)

    def cut_frames(self, joints: Tensor, context: Tensor | None, cut: int) -> Tensor:
        """The latent frame ``F_I (M, 4, 4)`` of a point on link ``cut``: the product of the
        factors (or exponentials) of joints ``1..cut``; ``cut`` ends a factor."""
        if self.kind == "rigid":
            T = twist_frames(self.twists[0], joints[:, 0] - self.centre[0])
            for i in range(1, cut):
                T = T @ twist_frames(self.twists[i], joints[:, i] - self.centre[i])
            return T
        ends = [c.stop for c in self.columns]
        if cut not in ends:
            raise ValueError(f"cut: expected the end of a factor {ends}, got {cut}")
        out = None
        for p, c in zip(self.psoms[: ends.index(cut) + 1], self.columns, strict=False):
            M = homogeneous(p(part_inputs(joints, c, context)).unflatten(-1, (3, 4)))
            out = M if out is None else out @ M
        assert out is not None
        return out

    def chunks(
        self, x: Tensor, joints: Tensor, context: Tensor | None, F: Tensor
    ) -> Iterator[tuple[Tensor, Tensor]]:
        """The weighted residual of ``F (M, 4, 4)`` and its Jacobian at parameters ``x (b,
        P)``, movements ``ROWS`` at a time: ``(b, 12 m, P)`` and ``(b, 12 m)`` (row-major: a
        movement's 12 entries together)."""
        weights = column_weights(self.position_weight, x)
        if self.kind == "factors":
            yield from Factors(self._designs(joints, context), weights).chunks(x, F)
            return
        for start in range(0, joints.shape[0], ROWS):
            rows = slice(start, start + ROWS)

            def rows_residual(v: Tensor, rows: slice = rows) -> Tensor:
                T = rigid_frames(v, joints[rows], self.centre, self.home)
                return ((T - F[rows])[:, :3, :] * weights).flatten()

            pairs = [torch.func.jacfwd(lambda v: (rows_residual(v),) * 2, has_aux=True)(xb)
                     for xb in x]  # fmt: skip
            yield torch.stack([J for J, _ in pairs]), torch.stack([r for _, r in pairs])

    def residual(
        self, x: Tensor, joints: Tensor, context: Tensor | None, F: Tensor
    ) -> tuple[Tensor, Tensor]:
        """The weighted residual of ``F (M, 4, 4)`` at parameters ``x (b, P)``, compressed to
        the triangular factor of ``[J r]`` (the same cost, gradient and normal equations in
        ``P + 1`` rows, however long the log): ``(b, P + 1)`` and its Jacobian ``(b, P + 1,
        P)``."""
        return compress(self.chunks(x, joints, context, F))

    def movements(
        self, x: Tensor, joints: Tensor, context: Tensor | None, F: Tensor, information: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Each movement's weighted residual ``(M, 12)`` at parameters ``x (P,)`` and its
        leverage ``(M,)`` under ``information`` (the triangular factor ``(P + 1, P + 1)`` of
        the fit's ``[J r]``): the mean over its 12 entries of ``J_i (J^T J)^-1 J_i^T``."""
        P = x.shape[0]
        R = information[:P, :P]
        residuals, leverages = [], []
        for J, r in self.chunks(x[None], joints, context, F):
            # ||J_i R^-1||^2 by rows: solve R^T Y = J_i^T.
            Y = torch.linalg.solve_triangular(R.mT, J[0].mT, upper=False)  # (P, 12 m)
            leverages.append(Y.square().sum(0).unflatten(0, (-1, 12)).mean(-1))
            residuals.append(r[0].unflatten(0, (-1, 12)))
        return torch.cat(residuals), torch.cat(leverages)
