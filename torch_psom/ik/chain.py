"""The chain a model learned from the end frame alone holds: its learned forward map.

``F(theta) = M_1(theta_1) ... M_f(theta_f)``, a product of factors along the joints, is either
a rigid chain (:class:`RigidChain`): a fixed frame before every joint and after the last, each
joint turning about (or sliding along) its own ``z`` axis,

    F = G_1 Z_1(theta_1 - c_1) G_2 Z_2(theta_2 - c_2) ... G_n Z_n(theta_n - c_n) G_(n+1),

which is what a rigid revolute joint is (a unit rotation axis through a point; a prismatic
joint a unit direction: no scale or pitch to drift into), as a URDF describes an arm; or a chain
of factor PSOMs (:class:`FactorChain`), each mapping its joints (and the context inputs) to the
top rows of a homogeneous matrix. Both are evaluated at any joints, give the latent frame at a
cut, and their fit residual with its Jacobian (analytic) in compressed form (the triangular
factor of ``[J r]``: the cost, gradient and normal equations in as many rows as parameters,
however long the log), which :mod:`torch_psom.ik.chain_fit` fits and updates with.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from torch_psom.fit import triangular_factor
from torch_psom.fit.precision import GAUGE
from torch_psom.ik.relation import part_inputs
from torch_psom.pose import invert_frames, rotation_matrix, skew, so3_right_jacobian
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


def joint_motions(theta: Tensor, revolute: Tensor) -> Tensor:
    """Each joint's own motion ``Z (..., n, 4, 4)`` at ``theta (..., n)``: a rotation about
    ``z`` where ``revolute (n,)`` is True, a translation along ``z`` elsewhere."""
    c, s = torch.cos(theta), torch.sin(theta)
    one, zero = torch.ones_like(theta), torch.zeros_like(theta)
    c, s = torch.where(revolute, c, one), torch.where(revolute, s, zero)
    z = torch.where(revolute, zero, theta)
    rows = [c, -s, zero, zero, s, c, zero, zero, zero, zero, one, z, zero, zero, zero, one]
    return torch.stack(rows, -1).unflatten(-1, (4, 4))


def moved_links(links: Tensor, x: Tensor) -> Tensor:
    """The fixed frames ``G (n + 1, 4, 4)`` moved by parameters ``x (n + 1, 6)``: each rotation
    turned by ``Exp(w)`` in its own axes, each origin shifted by ``dp`` (``x = (w, dp)``)."""
    G = links.clone()
    G[:, :3, :3] = links[:, :3, :3] @ rotation_matrix(x[:, :3])
    G[:, :3, 3] = links[:, :3, 3] + x[:, 3:]
    return G


def axis_frames(axis: Tensor, origin: Tensor) -> Tensor:
    """Frames ``(..., 4, 4)`` whose ``z`` axis is along ``axis (..., 3)`` (any length) and whose
    origin is ``origin (..., 3)``; their ``x`` axis is the one of the base axes most
    perpendicular to ``axis``, made perpendicular."""
    z = torch.nn.functional.normalize(axis, dim=-1)
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device)
    seed = eye[z.abs().argmin(-1)]  # (..., 3): the base axis least along z
    x = torch.nn.functional.normalize(seed - (seed * z).sum(-1, keepdim=True) * z, dim=-1)
    y = torch.linalg.cross(z, x, dim=-1)
    T = torch.eye(4, dtype=axis.dtype, device=axis.device).expand(*axis.shape[:-1], 4, 4).clone()
    T[..., :3, 0], T[..., :3, 1], T[..., :3, 2], T[..., :3, 3] = x, y, z, origin
    return T


class LatentChain(nn.Module):
    """What both kinds of learned chain share: the joints of each factor, the weight of squared
    metres in their fit, the information an update folds new movements into (the triangular
    factor ``(P + 1, P + 1)`` of ``[J r]`` at the fit), and their residuals.

    Subclasses: :class:`RigidChain`, :class:`FactorChain`. They set :attr:`kind` and implement
    :meth:`flat`, :meth:`assign`, :meth:`frames_at`, :meth:`cut_frames`, :meth:`chunks` and
    :attr:`unknowns`.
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


class RigidChain(LatentChain):
    """A rigid serial chain: ``F = G_1 Z_1(theta_1 - c_1) ... G_n Z_n(theta_n - c_n) G_(n+1)``,
    ``G`` the fixed frame before each joint (``links (n + 1, 4, 4)``, the last one the tool),
    ``Z`` the joint's rotation about its ``z`` axis (or translation along it, for a prismatic
    joint), ``c`` the centre of the learned ranges (``centre (n,)``).

    Its parameters are motions of the fixed frames from the chain as it is (``(n + 1) x 6``: a
    rotation vector in each frame's own axes, a shift of its origin; zero at the chain), whose
    Jacobian is analytic. A rotation about a joint's axis and a shift along it move between the
    frames before and after the joint without changing ``F``: a gauge of two directions per
    revolute joint (four per prismatic one), ``4 n_R + 2 n_P + 6`` unknowns beyond it.

    A log recorded in sessions (the tracker moved, the tool remounted) has a base frame ``B_s``
    and a tool frame ``T_s`` per session (``bases``, ``tools``: ``(S, 4, 4)``, the first the
    identity: the chain's own frames are the first session's; ``labels (S,)`` the user's names
    of the sessions): a movement of session ``s`` measures ``B_s F T_s``; the motions of each
    later session's base and tool (12 numbers, after the fixed frames') are parameters too, so
    a session added later (:meth:`with_sessions`) appends its own.

    Args:
        links: ``(n + 1, 4, 4)`` the fixed frames.
        centre: ``(n,)`` the joint values the frames are at.
        joint_types: ``"revolute"`` or ``"prismatic"`` per joint.
        position_weight: the weight of squared metres in the fit.
        information: ``(P + 1, P + 1)`` the triangular factor of ``[J r]`` at the fit.
        bases, tools: ``(S, 4, 4)`` each session's base and tool frames (the identity, one
            session, if None).
        labels: ``(S,)`` long, the sessions' labels (``0`` if None).
    """

    kind = "rigid"
    links: Tensor
    centre: Tensor
    bases: Tensor
    tools: Tensor
    labels: Tensor

    def __init__(
        self,
        links: Tensor,
        centre: Tensor,
        joint_types: Sequence[str],
        position_weight: float,
        information: Tensor,
        *,
        bases: Tensor | None = None,
        tools: Tensor | None = None,
        labels: Tensor | None = None,
    ) -> None:
        n = centre.shape[0]
        super().__init__([slice(i, i + 1) for i in range(n)], 0, position_weight, information)
        self.joint_types = list(joint_types)
        self.register_buffer("links", links.detach().clone())
        self.register_buffer("centre", centre.detach().clone())
        eye = torch.eye(4, dtype=links.dtype, device=links.device)[None]
        self.register_buffer("bases", eye.clone() if bases is None else bases.detach().clone())
        self.register_buffer("tools", eye.clone() if tools is None else tools.detach().clone())
        named = torch.zeros(1, dtype=torch.long) if labels is None else labels.detach().long()
        self.register_buffer("labels", named.clone().to(links.device))

    @classmethod
    def from_twists(
        cls,
        twists: Tensor,
        home: Tensor,
        centre: Tensor,
        joint_types: Sequence[str],
        position_weight: float,
        information: Tensor,
    ) -> RigidChain:
        """The chain ``exp(xi_1 (theta_1 - c_1)) ... exp(xi_n (theta_n - c_n)) M_0`` of twists
        ``(n, 6)`` and a home frame ``(4, 4)``, held to a revolute joint's unit axis through a
        point (its ``w`` normalised, its pitch dropped) or a prismatic joint's unit direction:
        with ``exp(xi t) = A Z(t) A^-1`` (``A`` the joint's axis frame), ``G_1 = A_1``, ``G_i =
        A_(i-1)^-1 A_i``, ``G_(n+1) = A_n^-1 M_0``."""
        w, v = twists[:, :3], twists[:, 3:]
        revolute = torch.tensor([t == "revolute" for t in joint_types], device=twists.device)
        square = w.square().sum(-1, keepdim=True).clamp_min(torch.finfo(w.dtype).tiny)
        point = torch.where(revolute[:, None], torch.linalg.cross(w, v, dim=-1) / square, 0.0)
        axis = torch.where(revolute[:, None], w, v)
        frames = axis_frames(axis, point)  # (n, 4, 4)
        inverse = invert_frames(frames)
        links = torch.cat([frames[:1], inverse[:-1] @ frames[1:], (inverse[-1] @ home)[None]])
        return cls(links, centre, joint_types, position_weight, information)

    def get_extra_state(self) -> dict[str, object]:
        """The base's, and the joint types."""
        return {**super().get_extra_state(), "joint_types": list(self.joint_types)}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`get_extra_state` returned."""
        super().set_extra_state(state)
        self.joint_types = [str(t) for t in state["joint_types"]]

    @property
    def revolute(self) -> Tensor:
        """``(n,)`` bool: which joints are revolute."""
        types = [t == "revolute" for t in self.joint_types]
        return torch.tensor(types, dtype=torch.bool, device=self.centre.device)

    @property
    def unknowns(self) -> int:
        """``4 n_R + 2 n_P + 6``: a line per revolute joint, a direction per prismatic one,
        the tool frame."""
        revolute = sum(t == "revolute" for t in self.joint_types)
        return 4 * revolute + 2 * (len(self.joint_types) - revolute) + 6 + 12 * (self.sessions - 1)

    @property
    def sessions(self) -> int:
        """``S``, the sessions the log was recorded in."""
        return self.bases.shape[0]

    def flat(self) -> Tensor:
        """Zero motions of the fixed frames, then of the sessions' bases and tools after the
        first: ``(6 (n + 1) + 12 (S - 1),)``."""
        return self.links.new_zeros(6 * self.links.shape[0] + 12 * (self.sessions - 1))

    def _moved(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The fixed frames ``(n + 1, 4, 4)``, bases and tools ``(S, 4, 4)`` moved by ``x``."""
        k = self.links.shape[0]
        motions = x.reshape(-1, 6)  # (n + 1 + 2 (S - 1), 6): the links', then (base, tool)s
        later = motions[k:].reshape(-1, 2, 6)
        G = moved_links(self.links, motions[:k])
        B = torch.cat([self.bases[:1], moved_links(self.bases[1:], later[:, 0])])
        T = torch.cat([self.tools[:1], moved_links(self.tools[1:], later[:, 1])])
        return G, B, T

    def with_sessions(self, labels: Tensor, bases: Tensor, tools: Tensor) -> RigidChain:
        """This chain with sessions ``labels (s,)`` added, their base and tool frames ``(s, 4,
        4)``; its information padded with zeros for their motions (nothing known of them)."""
        P = self.flat().shape[0]
        information = self.information
        if information.shape == (P + 1, P + 1):
            added = information.new_zeros(P + 1, 12 * labels.shape[0])
            information = torch.cat([information[:, :P], added, information[:, P:]], 1)
        return RigidChain(
            self.links, self.centre, self.joint_types, self.position_weight, information,
            bases=torch.cat([self.bases, bases]), tools=torch.cat([self.tools, tools]),
            labels=torch.cat([self.labels, labels.to(self.labels)]),
        )  # fmt: skip

    def assign(self, x: Tensor, information: Tensor | None = None) -> None:
        """Move the fixed frames, bases and tools by ``x``, in place (:func:`moved_links`)."""
        self.links, self.bases, self.tools = self._moved(x)
        if information is not None:
            self.information = information.detach().clone()

    def _motions(self, joints: Tensor) -> Tensor:
        """``Z (M, n, 4, 4)`` at ``joints (M, n)``."""
        return joint_motions(joints - self.centre, self.revolute)

    def _links(self, G: Tensor, joints: Tensor) -> list[Tensor]:
        """``G_1 Z_1, ..., G_n Z_n, G_(n+1)`` at ``joints (M, n)``: ``(M, 4, 4)`` each."""
        Z = self._motions(joints)
        out = [G[i] @ Z[:, i] for i in range(Z.shape[1])]
        return [*out, G[-1].expand_as(out[0])]

    def frames_at(
        self, x: Tensor, joints: Tensor, context: Tensor | None, sessions: Tensor | None = None
    ) -> Tensor:
        """``F (M, 4, 4)`` at parameters ``x`` and ``joints (M, n)``: the chain's own, or with
        ``sessions (M,)`` (each movement's session index) as each session measures it."""
        G, B, T = self._moved(x)
        out = None
        for L in self._links(G, joints):
            out = L if out is None else out @ L
        assert out is not None
        return out if sessions is None else B[sessions] @ out @ T[sessions]

    def cut_frames(self, joints: Tensor, context: Tensor | None, cut: int) -> Tensor:
        """``G_1 Z_1 ... G_k Z_k`` at ``joints (M, n)``: the frame of link ``k = cut``."""
        out = None
        for L in self._links(self.links, joints)[:cut]:
            out = L if out is None else out @ L
        assert out is not None
        return out

    def chunks(
        self,
        x: Tensor,
        joints: Tensor,
        context: Tensor | None,
        F: Tensor,
        sessions: Tensor | None = None,
    ) -> Iterator[tuple[Tensor, Tensor]]:
        """The weighted residual and its analytic Jacobian (see :class:`LatentChain`;
        ``sessions (M,)``: each movement's session index, as :meth:`frames_at`). With ``F =
        A G B`` (``A``, ``B`` the products before and after a fixed frame ``G``), a shift
        ``dp`` of ``G``'s origin moves ``F``'s translation by ``A^R dp``, and a rotation ``w``
        in its axes moves column ``c`` of ``F``'s top rows by ``-Q [B_c]_x J_r(w) dw`` (``Q``
        the rotation of ``A G``, ``B_c`` column ``c`` of ``B``'s top rows, ``J_r`` the right
        Jacobian of ``SO(3)``)."""
        weights = column_weights(self.position_weight, x)
        for start in range(0, joints.shape[0], ROWS):
            rows = slice(start, start + ROWS)
            part = None if sessions is None else sessions[rows]
            pairs = [self._jacobian(xb, joints[rows], F[rows], weights, part) for xb in x]
            yield torch.stack([J for J, _ in pairs]), torch.stack([r for _, r in pairs])

    def _jacobian(
        self, x: Tensor, joints: Tensor, F: Tensor, weights: Tensor, sessions: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """``J (12 m, P)`` and ``r (12 m,)`` at parameters ``x (P,)``."""
        G, B, T = self._moved(x)
        motions = x.reshape(-1, 6)
        k, S, m = G.shape[0], self.sessions, joints.shape[0]
        if sessions is None and S > 1:  # the first session's movements
            sessions = joints.new_zeros(m, dtype=torch.long)
        chain = self._links(G, joints)  # n + 1 of (m, 4, 4)
        ends = [] if sessions is None else [B[sessions], T[sessions]]
        before, after = products([*ends[:1], *chain, *ends[1:]])
        shift = 0 if sessions is None else 1  # the base before the chain
        Z = self._motions(joints)
        eye = torch.eye(4, dtype=G.dtype, device=G.device).expand(m, 4, 4)
        columns = []
        for i in range(k):
            suffix = Z[:, i] @ after[i + shift] if i < Z.shape[1] else after[i + shift]
            columns.append(_frame_block(before[i + shift], G[i], suffix, motions[i], weights))
        if sessions is not None:  # the later sessions' (base, tool) motions
            later = motions[k:].reshape(-1, 2, 6)[(sessions - 1).clamp_min(0)]  # (m, 2, 6)
            blocks = [
                _frame_block(eye, B[sessions], after[0], later[:, 0], weights),
                _frame_block(before[-1], T[sessions], eye, later[:, 1], weights),
            ]  # (12 m, 6) each
            rows = torch.nn.functional.one_hot(sessions, S)[:, 1:].to(G.dtype)  # (m, S - 1)
            spread = rows.repeat_interleave(12, 0)[:, :, None, None]  # (12 m, S - 1, 1, 1)
            columns.append((torch.stack(blocks, 1)[:, None] * spread).flatten(1))
        full = before[-1] @ ([*chain, *ends[1:]][-1])
        r = ((full - F)[:, :3, :] * weights).flatten()  # (12 m,)
        return torch.cat(columns, -1), r


def _frame_block(A: Tensor, G: Tensor, suffix: Tensor, motion: Tensor, weights: Tensor) -> Tensor:
    """The Jacobian ``(12 m, 6)`` of ``F = A G suffix``'s weighted top rows by the motion
    ``(w, dp)`` of the fixed frame ``G`` (``(4, 4)`` or ``(m, 4, 4)``; ``A``, ``suffix``: ``(m,
    4, 4)``; ``motion``: ``(6,)`` or ``(m, 6)``, its motion so far): see
    :meth:`RigidChain.chunks`."""
    m = A.shape[0]
    Q = A[:, :3, :3] @ G[..., :3, :3]  # (m, 3, 3)
    # d F_top[:, c] / d w = -Q [B_c]_x J_r(w): (m, 4, 3, 3) by column c.
    Jr = so3_right_jacobian(motion[..., :3])
    turn = -Q[:, None] @ skew(suffix[:, :3, :].mT) @ (Jr[:, None] if Jr.ndim == 3 else Jr)
    moved = A.new_zeros(m, 4, 3, 3)
    moved[:, 3] = A[:, :3, :3]
    block = torch.cat([turn, moved], -1) * weights[:, None, None]  # (m, 4, 3, 6)
    return block.transpose(1, 2).reshape(m * 12, 6)  # rows: 4 a + c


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
        out = None
        for p, c in zip(self.psoms[: ends.index(cut) + 1], self.columns, strict=False):
            M = homogeneous(p(part_inputs(joints, c, context)).unflatten(-1, (3, 4)))
            out = M if out is None else out @ M
        assert out is not None
        return out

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
