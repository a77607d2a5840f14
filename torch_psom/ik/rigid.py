"""A rigid serial chain (:class:`RigidChain`), the chain a model learned from the end frame
alone holds by default:

    F = G_1 Z_1(theta_1 - c_1) G_2 Z_2(theta_2 - c_2) ... G_n Z_n(theta_n - c_n) G_(n+1),

a fixed frame before every joint and after the last, each joint turning about (or sliding
along) its own ``z`` axis: what a rigid revolute joint is (a unit rotation axis through a
point; a prismatic joint a unit direction: no scale or pitch to drift into), as a URDF
describes an arm. Its parameters are motions of the fixed frames (and of each session's base
and tool), whose Jacobian is analytic (:class:`~torch_psom.ik.chain.LatentChain`).
"""

from __future__ import annotations

import functools
from collections.abc import Iterator, Sequence
from typing import Any

import torch
from torch import Tensor

from torch_psom.ik.chain import ROWS, LatentChain, column_weights, products
from torch_psom.pose import invert_frames, rotation_matrix, skew, so3_right_jacobian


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
        out = functools.reduce(torch.matmul, self._links(G, joints))
        return out if sessions is None else B[sessions] @ out @ T[sessions]

    def cut_frames(self, joints: Tensor, context: Tensor | None, cut: int) -> Tensor:
        """``G_1 Z_1 ... G_k Z_k`` at ``joints (M, n)``: the frame of link ``k = cut``."""
        return functools.reduce(torch.matmul, self._links(self.links, joints)[:cut])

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
