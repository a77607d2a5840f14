"""Where a solve starts: the closest pairs of stored poses under each target (Algorithm 2's
start), searched exactly (:class:`~torch_psom.pairs.PairIndex`), and spread over distinct
stored poses for further starts.

The stored poses are the PSOMs' anchors: every combination of the left side's, and the last
PSOM's moved by the target (composite); nothing on the right for a classic model, whose target
is then the identity moved by itself.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from torch_psom.ik.relation import Relation, composed_vectors, product_points
from torch_psom.pairs import PairIndex
from torch_psom.pose import POSE_DIM, frame_to_vector

# Further starts are picked among this many times as many closest pairs (see diverse).
SPREAD = 4
# Elements of the (r, K, K) comparisons of the targets whose further starts are picked at once
# (8 MB of booleans, whatever the starts).
DIVERSE_ELEMENTS = 2**23


class StoredPoses(NamedTuple):
    """The stored poses of a model, prepared for searching: the pair index (positions scaled
    as in the cost) and the joints of each side's anchors (the left side's combinations, and
    the right side's, if any)."""

    pairs: PairIndex
    joints: list[Tensor]

    @classmethod
    def of(cls, relation: Relation) -> StoredPoses:
        """The stored poses of ``relation``'s PSOMs. The index scores in float32 for float64
        models (it is memory-bound; its start pairs match float64's for all 10^4 PUMA targets
        tried, and the solve refines in the model's dtype)."""
        psoms = [part.psom for part in relation.parts]
        ref = psoms[0].weights
        search = torch.float32 if ref.dtype == torch.float64 else ref.dtype
        left_psoms = psoms[: relation.left_parts]
        left = composed_vectors(left_psoms, [p.anchor_points() for p in left_psoms])
        joints = [product_points(left_psoms)]
        if relation.right:
            right = psoms[-1].anchor_values()[:, :POSE_DIM]
            joints.append(psoms[-1].anchor_points())
        else:  # nothing on the right: the identity, moved by the target, is the target
            right = frame_to_vector(torch.eye(4, dtype=ref.dtype, device=ref.device))[None]
        scale = relation.root_p  # positions scaled as in the cost
        return cls(
            PairIndex.of_grids((left * scale).to(search), (right * scale).to(search)), joints
        )

    def search(self, targets: Tensor, root_p: Tensor, most: int) -> StartSearch:
        """The start search of ``targets (b, 4, 4)``, up to ``most`` starts each."""
        return StartSearch(self, targets, root_p, most)


class StartSearch:
    """The start search of one chunk of targets ``(b, 4, 4)``: every target's closest pairs,
    searched when first asked for (a warm start that reaches its target needs none): the best
    for all at first, then as many as a round of further starts asks for, after the ones
    handed out already, which keep their places (most targets need one round of 3: searching
    all the starts a target may use made the search cost more than the solve over wide
    ranges)."""

    def __init__(self, stored: StoredPoses, targets: Tensor, root_p: Tensor, most: int) -> None:
        self._stored = stored
        self._targets = targets
        self._root_p = root_p
        self._most = max(most, 1)
        self._state: tuple[Tensor, Tensor, Tensor, Tensor, Tensor] | None = None

    def _prepared(self) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        if self._state is None:
            index, targets = self._stored.pairs, self._targets
            b, most = targets.shape[0], self._most
            scaled = targets.to(dtype=index.a.dtype, copy=True)
            scaled[:, :3, 3] *= self._root_p[:3].to(index.a.dtype)
            found = torch.zeros(b, dtype=torch.long, device=targets.device)
            pairs_a = torch.zeros(b, most, dtype=torch.long, device=targets.device)
            distance = targets.new_full((b, most), math.inf)
            self._state = (scaled, found, pairs_a, pairs_a.clone(), distance)
        return self._state

    def _search(self, rows: Tensor, count: int) -> tuple[Tensor, Tensor, Tensor]:
        scaled, found, pairs_a, pairs_b, distance = self._prepared()
        want = min(count, self._most)
        lacking = rows[found[rows] < want]
        if lacking.numel() > 0:
            index = self._stored.pairs
            if want == 1:
                ia, ib, d2 = index.search(scaled[lacking], 1)
            else:  # further starts: spread over distinct stored poses of each side, after the
                # starts already handed out (a multistart round takes the ones after those)
                kept = found[lacking]
                width = int(kept.max())
                stale = torch.arange(width, device=kept.device) >= kept[:, None]
                handed = (
                    pairs_a[lacking, :width].masked_fill(stale, -1),
                    pairs_b[lacking, :width].masked_fill(stale, -1),
                    distance[lacking, :width].to(index.a.dtype).masked_fill(stale, math.inf),
                )
                more = index.search(scaled[lacking], SPREAD * want)
                ia, ib, d2 = (torch.cat(p, 1) for p in zip(handed, more, strict=True))
                ia, ib, d2 = diverse((ia, ib, d2), want, kept)
            pairs_a[lacking, : ia.shape[1]], pairs_b[lacking, : ia.shape[1]] = ia, ib
            distance[lacking, : ia.shape[1]] = d2.to(distance.dtype)
            found[lacking] = want  # all the pairs there are, if fewer
        return pairs_a[rows, :want], pairs_b[rows, :want], distance[rows, :want]

    def starts(self, rows: Tensor, count: int) -> tuple[Tensor, Tensor]:
        """The starting joints of the targets ``rows (r,)`` from their ``count`` closest
        pairs, best first, ``(r, count', n)``, and each pair's distance ``(r, count')``."""
        points = self._stored.joints
        ia, ib, d2 = self._search(rows, count)  # (r, count') each
        pairs = (ia, ib)[: len(points)]
        joints = torch.cat([p[i] for p, i in zip(points, pairs, strict=True)], -1)
        return joints, d2.sqrt()

    def closest(self, rows: Tensor) -> Tensor:
        """``(r,)`` the distance of each target's closest pair."""
        return self._search(rows, 1)[2][:, 0].sqrt()


def diverse(
    pairs: tuple[Tensor, Tensor, Tensor], k: int, kept: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Of each target's closest pairs ``(index_a, index_b, d2)``, ``(n, K)`` each, best first,
    the ``k`` best that repeat no stored pose of a better one on either side (then the others,
    in order): the next best pairs are mostly neighbours of the best and lead to the same
    minimum.

    ``kept (n,)``: each target's first ``kept`` columns are starts already handed out; they
    stay first, in their order, a later pair equal to one of them comes last, and columns
    marked ``-1`` (a target's that kept fewer) are no pairs."""
    ia, ib, d2 = pairs
    K = ia.shape[1]
    earlier = torch.ones(K, K, dtype=torch.bool, device=ia.device).tril(-1)
    column = torch.arange(K, device=ia.device)
    rows = max(1, DIVERSE_ELEMENTS // (K * K))
    orders = []
    chunks = kept.split(rows) if kept is not None else [None] * len(ia.split(rows))
    for a, b, c in zip(ia.split(rows), ib.split(rows), chunks, strict=True):  # (r, K, K) each
        same_a, same_b = a[:, :, None] == a[:, None, :], b[:, :, None] == b[:, None, :]
        pair = (a >= 0)[:, None, :]  # an earlier column that is a pair
        key = ((same_a | same_b) & earlier & pair).any(-1).to(torch.int8)
        if c is not None:
            handed = column < c[:, None]
            again = (same_a & same_b & earlier & handed[:, None, :]).any(-1)
            key = torch.where(again, 2, key).masked_fill(a < 0, 3).masked_fill(handed, -1)
        orders.append(key.argsort(dim=1, stable=True)[:, :k])
    order = torch.cat(orders)
    return ia.gather(1, order), ib.gather(1, order), d2.gather(1, order)
