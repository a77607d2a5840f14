"""The linear algebra of the end-frame fit's alternating least squares: each factor's normal
equations against the Jacobian formed explicitly, and their memory bounded whatever the log's
length."""

from __future__ import annotations

import pytest
import torch

import torch_psom.ik.chain
from torch_psom.experiments import peak_tensor_mb
from torch_psom.ik.chain import Factors, column_weights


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
