"""The closest-pair search against brute force, and its lower bound."""

from __future__ import annotations

import warnings

import pytest
import torch

from torch_psom import frame_to_vector, transform_vectors
from torch_psom.pairs import PairIndex
from torch_psom.pose import invert_frames


def virtual_grids(robot, q: int, k: int = 3):
    from torch_psom import plan
    from torch_psom.virtual import VirtualSplit

    split = VirtualSplit(robot, k)
    zeta = plan.full_grid(robot.joint_ranges[:k], q)  # every node of A's grid once
    mu = plan.full_grid(robot.joint_ranges[k:], q)
    return frame_to_vector(split.fk_a(zeta)), frame_to_vector(split.fk_b(mu))


def brute_force(a: torch.Tensor, b: torch.Tensor, targets: torch.Tensor, k: int):
    moved = transform_vectors(targets[:, None], b.reshape(-1, 9))  # (N, Q, 9)
    d2 = torch.cdist(a.reshape(1, -1, 9).expand(len(targets), -1, -1), moved).square()
    best, flat = d2.flatten(1).topk(k, largest=False)
    Q = moved.shape[1]
    return flat // Q, flat % Q, best


def assert_exact(a: torch.Tensor, b: torch.Tensor, targets: torch.Tensor, k: int) -> None:
    """The search returns brute force's k best distances, k distinct pairs with those distances,
    and brute force's pairs wherever the distances are not tied."""
    ia, ib, d2 = PairIndex.of_grids(a, b).search(targets, k)
    ja, jb, e2 = brute_force(a, b, targets, k + 1)  # one more, to see ties with the k-th
    ja, jb, e2, after = ja[:, :k], jb[:, :k], e2[:, :k], e2[:, k:]
    torch.testing.assert_close(d2, e2, rtol=0, atol=1e-12)
    moved = transform_vectors(targets[:, None], b.reshape(-1, 9)[ib])
    torch.testing.assert_close((a.reshape(-1, 9)[ia] - moved).square().sum(-1), d2)
    pairs = ia * b.reshape(-1, 9).shape[0] + ib
    assert all(len(set(row.tolist())) == k for row in pairs)  # no pair twice
    gaps = torch.cat([e2, after], 1).diff(dim=1)  # (N, k): to the next distance
    apart = torch.cat([torch.full_like(e2[:, :1], 1.0), gaps[:, :-1]], 1).minimum(gaps) > 1e-12
    assert torch.equal(ia[apart], ja[apart]) and torch.equal(ib[apart], jb[apart])


@pytest.mark.parametrize("k", [1, 7])
@pytest.mark.parametrize(
    ("name", "ranges", "q", "cut"),
    [("puma560", "paper", 6, 3), ("puma560", "enlarged", 6, 3), ("ur5", "workspace", 6, 3),
     ("ur5", "limits", 4, 3), ("panda", "limits", 5, 3), ("stanford", "workspace", 5, 3)],
)  # fmt: skip
def test_search_finds_the_exact_k_best_pairs(name, ranges, q, cut, k: int, generator) -> None:
    from torch_psom import robots

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the UR5's limits span two turns
        robot = robots.load(name, joint_ranges=ranges)
    a, b = virtual_grids(robot, q=q, k=cut)
    assert_exact(a, b, robot.fk(robot.random_joints(300, generator)), k)


@pytest.mark.parametrize("k", [1, 5, 40])
def test_search_is_exact_when_many_bounds_tie(k: int, generator) -> None:
    # A's 60 frames all sit at the origin: for targets without translation every A node has the
    # same bound, so the order of ties decides which nodes get scored.
    a = frame_to_vector(random_frames(60, generator, translation=0.0))
    b = frame_to_vector(random_frames(70, generator, translation=0.3))
    targets = random_frames(200, generator, translation=0.0)
    assert_exact(a, b, targets, k)
    assert_exact(a, b, random_frames(200, generator, translation=0.2), k)


@pytest.mark.parametrize(("P", "Q", "k"), [(12, 1, 10), (12, 1, 11), (5, 9, 30), (20, 40, 100)])
def test_search_is_exact_for_more_pairs_than_a_round_holds(
    P: int, Q: int, k: int, generator
) -> None:
    # B of one node (a classic model's: later rounds hold fewer than k pairs), fewer A nodes
    # than k (the first round is all of A), and k beyond a round of 16 nodes.
    a = frame_to_vector(random_frames(P, generator, translation=0.3))
    b = frame_to_vector(random_frames(Q, generator, translation=0.3))
    assert_exact(a, b, random_frames(100, generator, translation=0.3), k)


def random_frames(n: int, generator: torch.Generator, translation: float) -> torch.Tensor:
    """``(n, 4, 4)`` frames with random rotations and translations of ``translation`` scale."""
    from torch_psom.robot import rotation_matrix

    T = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    T[:, :3, :3] = rotation_matrix(3 * torch.randn(n, 3, generator=generator, dtype=torch.float64))
    T[:, :3, 3] = translation * torch.randn(n, 3, generator=generator, dtype=torch.float64)
    return T


@pytest.mark.parametrize(("name", "ranges"), [("puma560", "paper"), ("iiwa14", "limits")])
def test_lower_bound_never_exceeds_the_distance(name: str, ranges: str, generator) -> None:
    from torch_psom import robots

    robot = robots.load(name, joint_ranges=ranges)
    a, b = virtual_grids(robot, q=5)
    index = PairIndex.of_grids(a, b)
    T = robot.fk(robot.random_joints(50, generator))
    # The invariant u(F) = R^T p of T^-1 A and of B, for every pair.
    ta = invert_frames(T)[:, None] @ _frames(a)  # (N, P, 4, 4)
    u_a = (ta[..., :3, :3].mT @ ta[..., :3, 3:])[..., 0]
    fb = _frames(b)
    u_b = (fb[:, :3, :3].mT @ fb[:, :3, 3:])[:, :, 0]
    lhs = (u_a[:, :, None] - u_b[None, None]).square().sum(-1)  # (N, P, Q)
    scale = 1 + b.reshape(-1, 9)[:, :3].square().sum(-1)
    moved = transform_vectors(T[:, None], b.reshape(-1, 9))
    D = torch.cdist(a.reshape(1, -1, 9).expand(50, -1, -1), moved).square()
    assert bool((lhs <= scale * D + 1e-12).all())
    # The search's bound per A node: below the best distance of every pair of that node, and
    # no lower than the bounding sphere's alone; the cell table's well above it over wide ranges.
    bound = index.bounds(T)  # (N, P)
    assert bool((bound <= D.amin(-1) + 1e-12).all())
    assert bool((bound <= (lhs / scale).amin(-1) + 1e-12).all())  # what it bounds, sharply
    gap = ((u_a - index.centre).norm(dim=-1) - index.radius).clamp_min(0)
    sphere = gap.square() / index.scale
    assert bool((bound >= sphere * (1 - 1e-5) - 1e-12).all())
    if ranges == "limits":
        assert float(bound.mean()) >= 2 * float(sphere.mean())


def test_rotations_differ_no_more_than_their_y_and_z_columns(generator) -> None:
    """The bound's lemma: ``||R_X - R_Y||_2^2 <= |dy|^2 + |dz|^2``, with equality for turns
    about an axis across x, and twice over for turns about x (the whole rotation's difference
    would give 3 |p_b|^2 in the bound, not |p_b|^2)."""

    def turn(w: torch.Tensor) -> torch.Tensor:  # (N, 3) axis times angle -> (N, 3, 3)
        skew = torch.zeros(w.shape[0], 3, 3, dtype=w.dtype)
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
        return torch.linalg.matrix_exp(skew - skew.mT)

    axes = torch.nn.functional.normalize(
        torch.randn(2000, 3, generator=generator, dtype=torch.float64), dim=-1
    )
    angles = torch.rand(2000, 1, generator=generator, dtype=torch.float64) * torch.pi
    y = turn(torch.randn(2000, 3, generator=generator, dtype=torch.float64))
    x = y @ turn(axes * angles)
    difference = x - y
    spectral = torch.linalg.matrix_norm(difference, ord=2).square()
    columns = difference[..., 1:].square().sum((-1, -2))
    assert bool((spectral <= columns * (1 + 1e-9) + 1e-12).all())
    torch.testing.assert_close(columns, spectral * (1 + axes[:, 0:1].square()[:, 0]))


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
