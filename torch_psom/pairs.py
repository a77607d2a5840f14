"""The closest pairs of stored poses of two virtual robots, for many targets at once.

Algorithm 2 starts at the pair of nodes ``(a, b)`` of robot A's and robot B's grids whose pose
vectors are closest once B's are moved by the target ``T``: ``D = ||A_a - T B_b||^2``. Brute
force scores ``|A| |B|`` pairs per target (262,144 at q = 8). This search is exact and scores
fewer pairs, from a lower bound on the distance of every pair of an A node.

``T`` acts on pose vectors as an isometry, so ``D = ||T^-1 A_a - B_b||^2``. The position of
each frame in its own axes, ``u(F) = R^T p``, does not change when ``F`` is rotated, and
``u(T^-1 A_a) = R_a^T (p_a - t)`` depends only on the target's position. For frames ``X = T^-1
A_a`` and ``Y = B_b`` with orthonormal rotations, ``u_X - u_Y = R_X^T (p_X - p_Y) + (R_X -
R_Y)^T p_Y``, and the rotations' difference is no larger (spectral norm) than its y and z
columns, the pose vector's: with ``R_Y^T R_X`` a turn by ``theta`` about ``n``, ``||R_X -
R_Y||^2 = 4 sin^2(theta / 2)`` and ``|dy|^2 + |dz|^2 = 4 sin^2(theta / 2) (1 + n_x^2)``. By
Cauchy-Schwarz then

    ||u(T^-1 A_a) - u(B_b)||^2 <= (1 + |p_b|^2) D(a, b),

so 3-D points give a lower bound on ``D`` (positions scaled as in the cost, rotations not). B's
points ``u(B_b)`` are fixed: a table over a cube of cells about them holds, per cell, a bound
for any point of the cell on the nearest of them (each with its own ``1 + |p_b|^2``); a point
outside the cube adds its squared distance to it, and one bounding sphere around B's points
bounds all (the larger of the two is taken). A nodes are then scored exactly against all of B
(one batched matrix product) 8, then 16 at a time, in order of their bounds, until the
``k``-th best pair found is below the bound of every A node not yet scored: the answer is
always the exact ``k`` best. Models learned from 200 random end frames over the arms' limits
(216 A nodes against 1296 of B), 1000 targets: A nodes whose bound is below the best pair's
distance (so scored, at least), 131 of an iiwa 14's, 92 of a Panda's, 56 of a UR5's (165, 112
and 83 with the ``1 + 3 |p_b|^2`` of the whole rotation's difference); a PUMA's over the
paper's ranges 26 (54).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torch_psom.distance import augmented, squared_distances
from torch_psom.pose import vector_to_frame

# A nodes scored exactly per round, in order of their bounds: the first round small (most
# targets are done within 24 nodes: a median of 23 on the PUMA at q = 8), the others larger
# (fewer rounds for the targets that need many, and for the k best of a search for starts).
_FIRST_ROUND = 8
_ROUND = 16
# Bytes of the largest intermediate per chunk of targets: large enough that a round's few
# dozen operations cost little beside its work (1000 targets of an iiwa 14 over its limits,
# float32: 0.126 s with 8 MB chunks, 0.101 s with 16 MB, 0.101 s with 32 MB).
_CHUNK_BYTES = 2**24
# The bound holds for orthonormal frames; measured frames are, up to rounding and averaging.
_BOUND_SAFETY = 1 - 1e-6
# Cells per side of the table of bounds around B's points (32^3 floats, 128 kB in float32).
_CELLS = 32


@dataclass
class PairIndex:
    """The stored poses of robots A and B, prepared for :meth:`search`.

    Build with :meth:`of_grids`. Attributes (``P`` nodes of A, ``Q`` nodes of B):
        a: ``(P, 9)`` A's pose vectors.
        u_a: ``(P, 3)`` A's points ``u(A_a) = R_a^T p_a`` (rotations orthonormalised).
        axes_a: ``(3, 3 P)`` A's rotations side by side, ``[R_1 ... R_P]``: ``t @ axes_a`` is
            every ``R_a^T t`` at once.
        b: ``(Q, 9)`` B's pose vectors.
        b_augmented: ``(Q, 11)`` ``[b, 1, |b|^2]`` (:func:`~torch_psom.distance.augmented`).
        centre: ``(3,)`` centre of the points ``u(B_b) = R_b^T p_b``.
        radius: ``()`` the radius of their bounding sphere.
        scale: ``()`` the largest ``1 + |p_b|^2``.
        corner: ``(3,)`` the lowest corner of the table's box.
        side: ``()`` the side of its cubic cells.
        cells: ``(C^3,)`` per cell, row-major, a lower bound on ``||u - u(B_b)||^2 /
            (1 + |p_b|^2)`` over its points ``u`` and all ``b`` (:func:`_cell_bounds`).
    """

    a: Tensor
    u_a: Tensor
    axes_a: Tensor
    b: Tensor
    b_augmented: Tensor
    centre: Tensor
    radius: Tensor
    scale: Tensor
    corner: Tensor
    side: Tensor
    cells: Tensor

    @classmethod
    def of_grids(cls, a: Tensor, b: Tensor) -> PairIndex:
        """From the pose vectors of two grids, ``a: (q_1, ..., q_k, 9)`` and
        ``b: (r_1, ..., r_l, 9)`` (their first 9 components, at least)."""
        a_flat, b_flat = a[..., :9].reshape(-1, 9), b[..., :9].reshape(-1, 9)
        rotations_a, u_a = _own_positions(a_flat)
        u = _own_positions(b_flat)[1]  # (Q, 3)
        centre = (u.amax(0) + u.amin(0)) / 2
        scales = 1 + b_flat[:, :3].square().sum(-1)  # (Q,)
        return cls(
            a=a_flat,
            u_a=u_a,
            axes_a=rotations_a.permute(1, 0, 2).reshape(3, -1),
            b=b_flat,
            b_augmented=augmented(b_flat),
            centre=centre,
            radius=(u - centre).norm(dim=-1).amax(),
            scale=scales.amax(),
            **_cell_bounds(u, scales),
        )

    def bounds(self, transforms: Tensor) -> Tensor:
        """``(N, P)``: for each target ``T`` of ``transforms (N, 4, 4)`` and each A node, a
        lower bound on ``||A_a - T B_b||^2`` over all of B: the larger of the cell table's
        (with the squared distance to its cube, outside it) and the bounding sphere's."""
        t = transforms[:, :3, 3]
        # u(T^-1 A_a) = R_a^T (p_a - t) for every target and A node, (N, P, 3), in one product
        # (as P N products of 3 x 3 matrices and vectors it was 15x slower).
        u_a = self.u_a - (t @ self.axes_a).view(-1, self.a.shape[0], 3)
        gap = ((u_a - self.centre).norm(dim=-1) - self.radius).clamp_min_(0)
        sphere = gap.square_().div_(self.scale)
        # The point's nearest in the box, u_c: for any u_b inside, |u - u_b|^2 >= |u - u_c|^2
        # + |u_c - u_b|^2 (the box is convex), and the table bounds the second for u_c's cell.
        offset = u_a - self.corner
        cell = (offset / self.side).floor_().clamp_(0, _CELLS - 1)
        cell = cell.nan_to_num_(0.0).long()  # a target that is no frame is refused after
        flat = (cell * cell.new_tensor([_CELLS * _CELLS, _CELLS, 1])).sum(-1)  # (N, P)
        box = offset - offset.clamp_min(0).minimum(_CELLS * self.side)  # u - u_c
        table = box.square_().sum(-1).div_(self.scale).add_(self.cells[flat])
        return torch.maximum(sphere, table).mul_(_BOUND_SAFETY)

    def search(self, transforms: Tensor, k: int) -> tuple[Tensor, Tensor, Tensor]:
        """The ``k`` pairs of nodes minimising ``||A_a - T B_b||^2`` for each target ``T``.

        Args:
            transforms: ``(N, 4, 4)`` rigid transforms (the targets).
            k: pairs per target; at most ``P Q`` are returned.

        Returns:
            ``(index_a (N, k'), index_b (N, k'), squared distances (N, k'))`` with
            ``k' = min(k, P Q)``, best first, with flat (row-major) node indices of each grid.
        """
        k = min(k, self.a.shape[0] * self.b.shape[0])
        n = transforms.shape[0]
        index_a = torch.empty(n, k, dtype=torch.long, device=transforms.device)
        index_b = torch.empty_like(index_a)
        cost = transforms.new_empty(n, k)
        # The larger intermediate bounds the chunk: the bounds (n, P, 3) or a round's scores.
        per_target = max(_ROUND * self.b.shape[0], 3 * self.a.shape[0])
        chunk = max(1, _CHUNK_BYTES // (per_target * self.a.element_size()))
        for start in range(0, n, chunk):
            part = slice(start, start + chunk)
            index_a[part], index_b[part], cost[part] = self._search_chunk(transforms[part], k)
        return index_a, index_b, cost

    def _search_chunk(self, transforms: Tensor, k: int) -> tuple[Tensor, Tensor, Tensor]:
        n, P = transforms.shape[0], self.a.shape[0]
        R, t = transforms[:, :3, :3], transforms[:, :3, 3]
        bound = self.bounds(transforms)  # (n, P): no pair is closer
        # One stable order per chunk: each round scores the next A nodes of it, so every node is
        # scored once, ties included (re-ranking per round can drop or repeat tied nodes).
        bound, order = bound.sort(dim=-1, stable=True)
        infinity = torch.tensor(float("inf"), dtype=bound.dtype, device=bound.device)
        bound = torch.cat([bound, infinity.expand(n, 1)], 1)  # (n, P + 1): + the one after the last
        index_a = torch.zeros(n, k, dtype=torch.long, device=transforms.device)
        index_b = torch.zeros_like(index_a)
        cost = infinity.expand(n, k).clone()
        pending = torch.arange(n, device=transforms.device)
        scored = 0
        while pending.numel() > 0 and scored < P:
            upto = min(scored + (_ROUND if scored else _FIRST_ROUND), P)
            chosen = order[pending, scored:upto]
            d2 = self._distances(R[pending], t[pending], chosen)  # (m, C, Q)
            if k == 1:  # the B node is found at the end, once
                best, row = d2.amin(-1).min(-1, keepdim=True)  # (m, 1)
                better = best < cost[pending]
                index_a[pending] = torch.where(better, chosen.gather(-1, row), index_a[pending])
                cost[pending] = torch.minimum(best, cost[pending])
            else:
                _merge(pending, chosen, d2, (index_a, index_b, cost), scored == 0)
            # Done where the k-th best is below the bound of every A node not yet scored.
            pending = pending[cost[pending, -1] > bound[pending, upto]]
            scored = upto
        if k == 1:  # the B node of each target's closest pair: once, in its A node's row
            index_b = self._distances(R, t, index_a)[:, 0].argmin(-1, keepdim=True)
        return index_a, index_b, cost.clamp_min_(0)

    def _distances(self, R: Tensor, t: Tensor, chosen: Tensor) -> Tensor:
        """``||T^-1 A_a - B_b||^2`` for the A nodes ``chosen: (n, C)`` against all of B, for
        targets of rotations ``R (n, 3, 3)`` and positions ``t (n, 3)``: ``(n, C, Q)``."""
        a = self.a[chosen].unflatten(-1, (3, 3))  # (n, C, 3, 3): position, y and z rows
        a[..., 0, :] -= t[:, None]
        n, C = chosen.shape
        moved = (a.view(n, 3 * C, 3) @ R).view(n, C, 9)  # rows times R: T^-1 on pose vectors
        return squared_distances(moved, self.b_augmented)


def _own_positions(vectors: Tensor) -> tuple[Tensor, Tensor]:
    """The orthonormalised rotations ``R (M, 3, 3)`` of pose vectors ``(M, 9)`` and each frame's
    position in its own axes, ``u = R^T p (M, 3)``."""
    frames = vector_to_frame(vectors)
    rotations = frames[:, :3, :3]
    return rotations, (rotations.mT @ frames[:, :3, 3:])[..., 0]


def _merge(
    rows: Tensor, chosen: Tensor, d2: Tensor, best: tuple[Tensor, Tensor, Tensor], first: bool
) -> None:
    """Merge the distances ``d2 (m, C, Q)`` of the A nodes ``chosen (m, C)`` of the targets
    ``rows (m,)`` into their ``k`` best pairs so far, ``best = (index_a, index_b, cost)``,
    ``(n, k)`` each, best first (in place); ``first``: the first round (none so far).

    Only a pair no farther than a target's k-th best so far (in the first round, the round's
    own k-th best) can enter: the nodes holding such pairs are few after the first round, and
    their pairs are listed with the ones so far and sorted by target, then distance (the pairs
    so far first among equals). A top-k over every round's ``C Q`` distances cost 20x their
    least per node, 62 % of a Panda's further starts' search."""
    index_a, index_b, cost = best
    m, C, Q = d2.shape
    k = cost.shape[1]
    least = d2.amin(-1)  # (m, C)
    limit = cost[rows, -1]  # (m,)
    if first and C * Q >= k:
        limit = d2.flatten(1).topk(k, dim=-1, largest=False).values[:, -1]
    live = torch.nonzero(least <= limit[:, None])  # (L, 2): target, node
    near = d2[live[:, 0], live[:, 1]]  # (L, Q)
    hits = torch.nonzero(near <= limit[live[:, 0], None])  # (M, 2): live node, B node
    owner = live[hits[:, 0]]  # (M, 2)
    target = torch.cat([torch.arange(m, device=d2.device).repeat_interleave(k), owner[:, 0]])
    value = torch.cat([cost[rows].flatten(), near[hits[:, 0], hits[:, 1]]])
    node_a = torch.cat([index_a[rows].flatten(), chosen[owner[:, 0], owner[:, 1]]])
    node_b = torch.cat([index_b[rows].flatten(), hits[:, 1]])
    order = value.argsort(stable=True)
    order = order[target[order].argsort(stable=True)]  # by target, then distance
    counts = torch.bincount(target, minlength=m)
    start = counts.cumsum(0) - counts
    rank = torch.arange(order.numel(), device=d2.device) - start[target[order]]
    kept = rank < k
    order, slot = order[kept], rank[kept]
    where = rows[target[order]]
    cost[where, slot] = value[order]
    index_a[where, slot] = node_a[order]
    index_b[where, slot] = node_b[order]


def _cell_bounds(u: Tensor, scales: Tensor) -> dict[str, Tensor]:
    """The table of :class:`PairIndex`: a cube of ``_CELLS^3`` cells twice as wide as the
    points ``u (Q, 3)`` spread (targets move A's points about: most fall inside) and, per cell
    of centre ``c`` and half diagonal ``h``, ``min_b ((|c - u_b| - h)^+)^2 / scales_b``, which
    no point of the cell undercuts (``|u - u_b| >= |c - u_b| - h`` there). As
    :class:`PairIndex`'s fields ``corner, side, cells``."""
    low, high = u.amin(0), u.amax(0)
    span = 2 * (high - low).amax().clamp_min(1e-3)  # one point (a classic model's B): any cube
    side = span / _CELLS
    corner = (low + high) / 2 - span / 2
    steps = torch.arange(_CELLS, dtype=u.dtype, device=u.device) + 0.5
    centres = corner + side * torch.cartesian_prod(steps, steps, steps)  # (C^3, 3), row-major
    half = side * (3**0.5 / 2) * (1 + 1e-3)  # a little more: rounding of a point's cell
    inverse = 1 / scales
    u_norm = u.square().sum(-1)
    # Squared distances by the matrix product, less what its rounding can add.
    rounding = 16 * torch.finfo(u.dtype).eps * (centres.square().sum(-1).amax() + u_norm.amax())
    chunk = max(1, _CHUNK_BYTES // (u.shape[0] * u.element_size()))
    cells = []
    for part in centres.split(chunk):  # (c, 3) against all of u: (c, Q)
        d2 = torch.addmm(u_norm, part, u.mT, alpha=-2).add_(part.square().sum(-1, True) - rounding)
        gap = d2.clamp_min_(0).sqrt_().sub_(half).clamp_min_(0)
        cells.append(gap.square_().mul_(inverse).amin(-1))
    return {"corner": corner, "side": side, "cells": torch.cat(cells)}
