"""The closest-pair search against brute force, and its lower bound."""

from __future__ import annotations

import pytest
import torch

from torch_psom import frame_to_vector, transform_vectors
from torch_psom.pairs import PairIndex
from torch_psom.pose import invert_frames


def virtual_grids(robot, q: int, k: int = 3):
    from torch_psom import plan
    from torch_psom.virtual import VirtualSplit

    joints = plan.paired_grid(robot.joint_ranges, q, k)
    end, mid = VirtualSplit(robot, k).measure(joints)
    shape = (q,) * k
    return (
        frame_to_vector(mid).reshape(*shape, 9),
        frame_to_vector(invert_frames(end) @ mid).reshape(*shape, 9),
    )


def brute_force(a: torch.Tensor, b: torch.Tensor, targets: torch.Tensor, k: int):
    moved = transform_vectors(targets[:, None], b.reshape(-1, 9))  # (N, Q, 9)
    d2 = torch.cdist(a.reshape(1, -1, 9).expand(len(targets), -1, -1), moved).square()
    best, flat = d2.flatten(1).topk(k, largest=False)
    Q = moved.shape[1]
    return flat // Q, flat % Q, best


@pytest.mark.parametrize("k", [1, 7])
@pytest.mark.parametrize("ranges", ["paper", "enlarged"])
def test_search_finds_the_exact_k_best_pairs(k: int, ranges: str, generator) -> None:
    from torch_psom import robots

    robot = robots.load("puma560", joint_ranges=ranges)
    a, b = virtual_grids(robot, q=6)
    targets = robot.fk(robot.random_joints(300, generator))
    ia, ib, d2 = PairIndex.of_grids(a, b).search(targets, k)
    ja, jb, e2 = brute_force(a, b, targets, k)
    torch.testing.assert_close(d2, e2, rtol=0, atol=1e-12)
    unique = (
        (e2[:, 1:] - e2[:, :-1]).abs().amin(-1) > 1e-12 if k > 1 else torch.ones(300, dtype=bool)
    )
    assert torch.equal(ia[unique], ja[unique]) and torch.equal(ib[unique], jb[unique])
    # The returned distances are those of the returned pairs.
    moved = transform_vectors(targets[:, None], b.reshape(-1, 9)[ib])
    torch.testing.assert_close((a.reshape(-1, 9)[ia] - moved).square().sum(-1), d2)


def test_lower_bound_never_exceeds_the_distance(puma, generator) -> None:
    a, b = virtual_grids(puma, q=5)
    index = PairIndex.of_grids(a, b)
    T = puma.fk(puma.random_joints(50, generator))
    # The invariant u(F) = R^T p of T^-1 A and of B, for every pair.
    ta = invert_frames(T)[:, None] @ _frames(a)  # (N, P, 4, 4)
    u_a = (ta[..., :3, :3].mT @ ta[..., :3, 3:])[..., 0]
    fb = _frames(b)
    u_b = (fb[:, :3, :3].mT @ fb[:, :3, 3:])[:, :, 0]
    lhs = (u_a[:, :, None] - u_b[None, None]).square().sum(-1)  # (N, P, Q)
    scale = 1 + 3 * b.reshape(-1, 9)[:, :3].square().sum(-1)
    moved = transform_vectors(T[:, None], b.reshape(-1, 9))
    D = torch.cdist(a.reshape(1, -1, 9).expand(50, -1, -1), moved).square()
    assert bool((lhs <= scale * D + 1e-12).all())
    # The search's bound per A node: below the best distance of every pair of that node.
    gap = ((u_a - index.centre).norm(dim=-1) - index.radius).clamp_min(0)
    assert bool((gap.square() / index.scale <= D.amin(-1) + 1e-12).all())


def _frames(vectors: torch.Tensor) -> torch.Tensor:
    from torch_psom import vector_to_frame

    return vector_to_frame(vectors.reshape(-1, 9))


def test_float32_scoring_picks_the_float64_pairs(puma, generator) -> None:
    a, b = virtual_grids(puma, q=8)
    targets = puma.fk(puma.random_joints(2000, generator))
    ia, ib, d2 = PairIndex.of_grids(a, b).search(targets, 1)
    ja, jb, e2 = PairIndex.of_grids(a.float(), b.float()).search(targets.float(), 1)
    same = (ia == ja) & (ib == jb)
    assert same.double().mean() >= 0.999
    # Where they differ, the two pairs are tied to float32 rounding.
    torch.testing.assert_close(e2.double()[~same], d2[~same], rtol=1e-5, atol=1e-7)


def test_asking_for_more_pairs_than_exist_returns_them_all(puma, generator) -> None:
    a, b = virtual_grids(puma, q=2)  # 8 x 8 = 64 pairs
    targets = puma.fk(puma.random_joints(5, generator))
    ia, ib, d2 = PairIndex.of_grids(a, b).search(targets, 100)
    assert ia.shape == (5, 64) and bool(d2.isfinite().all())
    assert all(
        len(set(zip(x.tolist(), y.tolist(), strict=True))) == 64
        for x, y in zip(ia, ib, strict=True)
    )
