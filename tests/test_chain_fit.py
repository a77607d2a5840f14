"""The linear algebra of the end-frame fit's alternating least squares: each factor's normal
equations against the Jacobian formed explicitly, their memory bounded whatever the log's
length, and their solve by Cholesky (never LU) that raises the damping where the
factorisation fails."""

from __future__ import annotations

import pytest
import torch

import torch_psom.ik.chain
from torch_psom.experiments import peak_tensor_mb
from torch_psom.ik.chain import Factors, column_weights
from torch_psom.ik.chain_starts import solve_normal


def random_factors(
    sizes: list[int], rows: int, starts: int, generator: torch.Generator
) -> tuple[Factors, list[torch.Tensor], torch.Tensor]:
    """Factors of random designs ``(rows, P_j)``, random coefficients ``(starts, P_j, 3, 4)``
    (no rigid motions: the equations hold for any) and random end frames ``(rows, 4, 4)``."""
    designs = [torch.randn(rows, P, generator=generator, dtype=torch.float64) for P in sizes]
    W = [torch.randn(starts, P, 3, 4, generator=generator, dtype=torch.float64) for P in sizes]
    F = torch.randn(rows, 4, 4, generator=generator, dtype=torch.float64)
    F[:, 3] = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F.dtype)
    return Factors(designs, column_weights(0.3, F)), W, F


@pytest.mark.parametrize("j", [0, 1, 2], ids=["first", "middle", "last"])
def test_normal_equations_are_those_of_the_explicit_jacobian(
    j: int, generator: torch.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``J_j^T J_j`` and ``J_j^T y`` from the Jacobian ``J`` of all factors (:meth:`chunks`),
    ``y = J_j w_j - r`` (the end frame is affine in one factor's coefficients), over rows in
    several chunks."""
    monkeypatch.setattr(torch_psom.ik.chain, "ROWS", 4)  # 11 rows: chunks of 4, 4 and 3
    factors, W, F = random_factors([4, 3, 5], 11, 2, generator)
    JtJ, Jty = factors.normal_equations(j, W, F)
    x = torch.cat([w.flatten(1) for w in W], -1)
    J = torch.cat([J for J, _ in factors.chunks(x, F)], 1)  # (b, 12 m, sum P_j 12)
    r = torch.cat([r for _, r in factors.chunks(x, F)], 1)  # (b, 12 m)
    begin = sum(factors.sizes[:j])
    J_j = J[..., begin : begin + factors.sizes[j]]  # (b, 12 m, P_j 12)
    y = (J_j @ W[j].flatten(1)[..., None])[..., 0] - r
    torch.testing.assert_close(JtJ, J_j.mT @ J_j, rtol=1e-12, atol=1e-10)
    torch.testing.assert_close(Jty, (J_j.mT @ y[..., None])[..., 0], rtol=1e-12, atol=1e-10)


def test_normal_equations_memory_does_not_grow_with_the_rows(generator: torch.Generator) -> None:
    """A factor of 81 functions (four joints of degree 1) after one of 27, 4 starts: the
    matrices returned (28.8 MB for the 4 of 972 x 972), their reordering and a chunk's work
    (under 24 MB), at 200 rows as at 1000 (the products of the starts' 3 x 3 and 4 x 4 blocks
    over every pair of functions at every row were 0.35 GB at 200 rows, 1.76 GB at 1000)."""
    for rows in (200, 1000):
        factors, W, F = random_factors([27, 81], rows, 4, generator)
        (JtJ, _), peak = peak_tensor_mb(lambda f=factors, W=W, F=F: f.normal_equations(1, W, F))
        returned = JtJ.numel() * JtJ.element_size() / 2**20
        assert returned == pytest.approx(28.8, rel=1e-2)
        assert peak < 2 * returned + 24


def no_lu(*args: object, **kwargs: object) -> None:
    raise AssertionError("an LU factorisation (torch 2.13's batched LU is broken after any "
                         "torch.set_num_threads in the process)")  # fmt: skip


def test_the_normal_equations_are_solved_by_cholesky_raising_the_damping_where_it_fails(
    generator: torch.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Three starts' equations, 200 unknowns: one positive definite, one that rounding left
    with an eigenvalue below zero beyond the damping's floor (factored again, more damped),
    one not finite (NaN, alone: its batch-mates' answers are their own)."""
    for name in ("solve", "lu_factor", "lu", "inv"):
        monkeypatch.setattr(torch.linalg, name, no_lu)
    Q = torch.linalg.qr(torch.randn(3, 200, 200, generator=generator, dtype=torch.float64)).Q
    e = torch.rand(3, 200, generator=generator, dtype=torch.float64) + 0.5
    e[1, 0] = -1e-9  # 1e-9 of the mean diagonal: the floor is 100 rounding units, 2.2e-14
    JtJ = Q @ torch.diag_embed(e) @ Q.mT
    JtJ[2, 5, 7] = JtJ[2, 7, 5] = torch.nan
    Jty = torch.randn(3, 200, generator=generator, dtype=torch.float64)
    x = solve_normal(JtJ, Jty, 0.0)
    assert bool(x[:2].isfinite().all()) and bool(x[2].isnan().all())
    eye = torch.eye(200, dtype=JtJ.dtype)
    floor = 100 * torch.finfo(JtJ.dtype).eps * JtJ[:2].diagonal(dim1=-2, dim2=-1).mean(-1)
    torch.testing.assert_close((JtJ[0] + floor[0] * eye) @ x[0], Jty[0], rtol=0, atol=1e-12)
    # Its damping: the first of the floor's 100-fold steps above the eigenvalue's -1e-9.
    lam = floor[1] * 100**3
    assert lam > 1e-9 > lam / 100
    torch.testing.assert_close((JtJ[1] + lam * eye) @ x[1], Jty[1], rtol=0, atol=1e-6)


def test_the_rigid_chains_jacobian_is_autograds_with_sessions_and_prismatic_joints() -> None:
    """The analytic Jacobian of a rigid chain's residual (its fixed frames, and each session's
    base and tool after the first) against forward-mode autograd, away from the chain's own
    parameters (rotations of up to a radian) and across three sessions."""
    from torch_psom.ik.chain import column_weights
    from torch_psom.ik.rigid import RigidChain
    from torch_psom.pose import rotation_matrix

    g = torch.Generator().manual_seed(3)

    def frames(k: int) -> torch.Tensor:
        T = torch.eye(4, dtype=torch.float64).repeat(k, 1, 1)
        T[:, :3, :3] = rotation_matrix(torch.randn(k, 3, generator=g, dtype=torch.float64))
        T[:, :3, 3] = 0.3 * torch.randn(k, 3, generator=g, dtype=torch.float64)
        return T

    types = ["revolute", "prismatic", "revolute", "revolute"]
    chain = RigidChain(frames(5), torch.zeros(4, dtype=torch.float64), types, 4.0,
                       torch.zeros(0, 0, dtype=torch.float64), bases=frames(3),
                       tools=frames(3))  # fmt: skip
    joints = torch.randn(7, 4, generator=g, dtype=torch.float64)
    sessions = torch.tensor([0, 1, 2, 2, 0, 1, 2])
    F = frames(7)
    x = 0.5 * torch.randn(chain.flat().shape[0], generator=g, dtype=torch.float64)
    J, r = chain._jacobian(x, joints, F, column_weights(4.0, x), sessions)
    weights = column_weights(4.0, x)

    def residual(v: torch.Tensor) -> torch.Tensor:
        return ((chain.frames_at(v, joints, None, sessions) - F)[:, :3, :] * weights).flatten()

    torch.testing.assert_close(r, residual(x), rtol=0, atol=1e-13)
    torch.testing.assert_close(J, torch.func.jacfwd(residual)(x), rtol=1e-10, atol=1e-11)
