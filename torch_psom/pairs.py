"""The closest pairs of stored poses of two virtual robots, for many targets at once.

Algorithm 2 starts at the pair of nodes ``(a, b)`` of robot A's and robot B's grids whose pose
vectors are closest once B's are moved by the target ``T``: ``D = ||A_a - T B_b||^2``. Brute
force scores ``|A| |B|`` pairs per target (262,144 at q = 8). This search is exact and scores far
fewer pairs, from one bound.

``T`` acts on pose vectors as an isometry, so ``D = ||T^-1 A_a - B_b||^2``. The position of
each frame in its own axes, ``u(F) = R^T p``, does not change when ``F`` is rotated, and
``u(T^-1 A_a) = R_a^T (p_a - t)`` depends only on the target's position. For orthonormal frames

    ||u(T^-1 A_a) - u(B_b)||^2 <= (1 + 3 |p_b|^2) D(a, b),

so 3-D points give a lower bound on ``D``. B's points ``u(B_b)`` are fixed; one bounding sphere
around them bounds every A node against all of B at the cost of one 3-D distance. A nodes are
then scored exactly against all of B (one batched matrix product) 8, then 16 at a time, in
order of their bounds, until the ``k``-th best pair found is below the bound of every A node not
yet scored: the answer is always the exact ``k`` best. On the PUMA at q = 8 a target needs 23 A
nodes scored in the median and 101 at most (of 512): 10-20 times fewer scores than brute force,
in chunks of targets.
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
# Elements of the largest intermediate per chunk of targets (16 MB in float64): large enough
# that a round's few dozen operations cost little beside its work (a 10^4-target search took
# 0.63 s with chunks of 512 targets against 0.95 s with chunks of 64, rounds of 16, one run).
_CHUNK_ELEMENTS = 2**21
# The bound holds for orthonormal frames; measured frames are, up to rounding and averaging.
_BOUND_SAFETY = 1 - 1e-6


@dataclass
class PairIndex:
    """The stored poses of robots A and B, prepared for :meth:`search`.

    Build with :meth:`of_grids`. Attributes (``P`` nodes of A, ``Q`` nodes of B):
        a: ``(P, 9)`` A's pose vectors.
        rotation_a: ``(P, 3, 3)`` A's orthonormalised rotations.
        b: ``(Q, 9)`` B's pose vectors.
        b_augmented: ``(Q, 11)`` ``[b, 1, |b|^2]`` (:func:`~torch_psom.distance.augmented`).
        centre: ``(3,)`` centre of the points ``u(B_b) = R_b^T p_b``.
        radius: ``()`` the radius of their bounding sphere.
        scale: ``()`` the largest ``1 + 3 |p_b|^2``.
    """

    a: Tensor
    rotation_a: Tensor
    b: Tensor
    b_augmented: Tensor
    centre: Tensor
    radius: Tensor
    scale: Tensor

    @classmethod
    def of_grids(cls, a: Tensor, b: Tensor) -> PairIndex:
        """From the pose vectors of two grids, ``a: (q_1, ..., q_k, 9)`` and
        ``b: (r_1, ..., r_l, 9)`` (their first 9 components, at least)."""
        frames_b = vector_to_frame(b[..., :9].reshape(-1, 9))  # (Q, 4, 4)
        u = (frames_b[:, :3, :3].mT @ frames_b[:, :3, 3:])[..., 0]  # (Q, 3)
        centre = (u.amax(0) + u.amin(0)) / 2
        b_flat = b[..., :9].reshape(-1, 9)
        return cls(
            a=a[..., :9].reshape(-1, 9),
            rotation_a=vector_to_frame(a[..., :9].reshape(-1, 9))[:, :3, :3],
            b=b_flat,
            b_augmented=augmented(b_flat),
            centre=centre,
            radius=(u - centre).norm(dim=-1).amax(),
            scale=(1 + 3 * b_flat[:, :3].square().sum(-1)).amax(),
        )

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
        chunk = max(1, _CHUNK_ELEMENTS // per_target)
        for start in range(0, n, chunk):
            part = slice(start, start + chunk)
            index_a[part], index_b[part], cost[part] = self._search_chunk(transforms[part], k)
        return index_a, index_b, cost

    def _search_chunk(self, transforms: Tensor, k: int) -> tuple[Tensor, Tensor, Tensor]:
        n, P = transforms.shape[0], self.a.shape[0]
        R, t = transforms[:, :3, :3], transforms[:, :3, 3]
        # u(T^-1 A_a) = R_a^T (p_a - t) for every target and A node: (n, P, 3).
        u_a = (self.rotation_a.mT @ (self.a[:, :3] - t[:, None])[..., None])[..., 0]
        gap = ((u_a - self.centre).norm(dim=-1) - self.radius).clamp_min_(0)
        bound = gap.square_().mul_(_BOUND_SAFETY / self.scale)  # (n, P): no pair is closer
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
            ia, ib, d2 = self._score(R[pending], t[pending], order[pending, scored:upto], k)
            # Merge with the best so far (node pairs are scored once, so no duplicates).
            merged = torch.cat([cost[pending], d2], 1)
            best, which = torch.topk(merged, k, dim=-1, largest=False)
            index_a[pending] = torch.cat([index_a[pending], ia], 1).gather(1, which)
            index_b[pending] = torch.cat([index_b[pending], ib], 1).gather(1, which)
            cost[pending] = best
            # Done where the k-th best is below the bound of every A node not yet scored.
            pending = pending[best[:, -1] > bound[pending, upto]]
            scored = upto
        return index_a, index_b, cost

    def _score(self, R: Tensor, t: Tensor, chosen: Tensor, k: int) -> tuple[Tensor, Tensor, Tensor]:
        """Exact ``||T^-1 A_a - B_b||^2`` for the A nodes ``chosen: (n, C)`` against all of B;
        the ``k`` best per target as ``(index_a, index_b, d2)``."""
        a = self.a[chosen].unflatten(-1, (3, 3))  # (n, C, 3, 3): position, y and z rows
        a[..., 0, :] -= t[:, None]
        moved = (a @ R[:, None]).flatten(-2)  # rows times R: T^-1 acting on the pose vectors
        d2 = squared_distances(moved, self.b_augmented)  # (n, C, Q)
        if k == 1:
            return _closest(chosen, d2)
        Q = self.b.shape[0]
        best, flat = torch.topk(d2.flatten(1), min(k, d2[0].numel()), dim=-1, largest=False)
        return chosen.gather(-1, flat // Q), flat % Q, best.clamp_min(0)


def _closest(chosen: Tensor, d2: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The closest pair of each target, ``(index_a, index_b, d2)`` ``(n, 1)`` each, of the
    scores ``d2 (n, C, Q)`` of the A nodes ``chosen (n, C)`` against all of B. A reduction
    with indices is 10x slower than one without on the CPU (it was 37 % of a 7-joint arm's
    solve): the values first, then the index in the one row that holds the least."""
    row_best = d2.amin(-1)  # (n, C)
    best, row = row_best.min(-1, keepdim=True)  # (n, 1)
    index_b = d2[torch.arange(d2.shape[0], device=d2.device), row[:, 0]].argmin(-1, True)
    return chosen.gather(-1, row), index_b, best.clamp_min(0)
