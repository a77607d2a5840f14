"""Where the fit of a chain to end frames starts: factor PSOMs of zero coefficients, rigid
starts with random frames between the joints, alternating least squares from every start at once
(normal equations by Cholesky), and the rigid chain a fitted chain of one-joint factors is (its
twists at the ranges' centre)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from torch_psom.basis import nodes
from torch_psom.fit import basis_of
from torch_psom.ik.arguments import Options
from torch_psom.ik.chain import Factors, homogeneous, products
from torch_psom.ik.fitting import part_axes
from torch_psom.ik.relation import part_inputs
from torch_psom.pose import invert_frames, rotation_matrix
from torch_psom.psom import PSOM

# Starts of the alternating least squares (the first: every joint turning about z with no
# frame between; the others: random frames between) and their sweeps.
STARTS = 16
SWEEPS = 10
# The rows of a log the starts are found on, at most (and at least twice the factors' unknowns
# over 12 numbers a frame).
START_ROWS = 400
# A sweep's normal equations that rounding leaves short of positive definite are factored
# again with the damping raised this much, at most this many times (from the floor of 100
# rounding units of the mean diagonal to far above the mean diagonal itself).
DAMPING_STEP = 100.0
REFACTORISATIONS = 8


def solve_normal(JtJ: Tensor, Jty: Tensor, ridge: float) -> Tensor:
    """``(J^T J + lambda I)^-1 J^T y`` batched, ``JtJ (b, P, P)``, ``Jty (b, P)`` -> ``(b,
    P)``, by Cholesky: ``lambda`` the ridge relative to the mean of ``diag(J^T J)`` (at least a
    rounding-level floor, for directions nothing determines). Where rounding leaves ``J^T J +
    lambda I`` short of positive definite, its ``lambda`` is raised ``DAMPING_STEP``-fold and
    it is factored again, up to ``REFACTORISATIONS`` times; a start whose matrix is still not
    positive definite (not finite, or ``J^T J`` zero) gets NaN coefficients, and its cost ranks
    it last."""
    scale = JtJ.diagonal(dim1=-2, dim2=-1).mean(-1)  # (b,)
    lam = max(ridge, 100 * torch.finfo(JtJ.dtype).eps) * scale

    def factored(index: Tensor | slice) -> tuple[Tensor, Tensor]:
        A = JtJ[index].clone()
        A.diagonal(dim1=-2, dim2=-1).add_(lam[index, None])
        L, info = torch.linalg.cholesky_ex(A)
        return torch.cholesky_solve(Jty[index, :, None], L)[..., 0], info

    x, info = factored(slice(None))
    for _ in range(REFACTORISATIONS):
        failed = info.nonzero()[:, 0]
        if failed.numel() == 0:
            break
        lam[failed] *= DAMPING_STEP
        x[failed], info[failed] = factored(failed)
    return torch.where((info == 0)[:, None], x, torch.nan)


def rigid_start(
    psom: PSOM, columns: slice, types: Sequence[str], frames: Tensor, centre: Tensor
) -> Tensor:
    """Coefficients ``(P, 3, 4)`` of ``psom`` (a factor of joints ``columns``) that hold the
    chain ``G_1 Z_1 G_2 Z_2 ...`` over its joints, ``Z_i`` the joint's motion about (or along)
    ``z`` from the range centre ``centre (n,)`` and ``G_i`` the rigid ``frames (m, 4, 4)``: a
    least-squares fit at a grid of points (exact where the basis holds the chain)."""
    lower, upper = psom.bounds()
    m = psom.dim
    joints = range(columns.start, columns.stop)
    axes = [nodes(float(lo), float(hi), 5, dtype=lower.dtype, device=lower.device)
            for lo, hi in zip(lower, upper, strict=True)]  # fmt: skip
    points = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, m)
    T = torch.eye(4, dtype=lower.dtype, device=lower.device).expand(points.shape[0], 4, 4)
    for i, j in enumerate(joints):
        q = points[:, i] - centre[j]
        Z = torch.eye(4, dtype=q.dtype, device=q.device).repeat(q.shape[0], 1, 1)
        if types[j] == "revolute":
            c, s = torch.cos(q), torch.sin(q)
            Z[:, 0, 0], Z[:, 0, 1], Z[:, 1, 0], Z[:, 1, 1] = c, -s, s, c
        else:
            Z[:, 2, 3] = q
        T = T @ frames[i] @ Z
    design = psom.design(points)
    W = torch.linalg.lstsq(design, T[:, :3, :].flatten(1)).solution
    return W.reshape(-1, 3, 4)


def factor_psoms(
    joints: Tensor,
    groups: Sequence[slice],
    types: Sequence[str],
    ranges: Tensor,
    context: Tensor | None,
    options: Options,
) -> tuple[list[PSOM], list[str]]:
    """A factor PSOM (12 outputs, zero coefficients) per group of joints, on the basis the
    options ask (``fourier`` degree 1 by default), and their labels."""
    psoms, labels = [], []
    n = joints.shape[1]
    for g in groups:
        bases, label = basis_of(
            part_axes(ranges, types, g, context),
            part_inputs(joints, g, context),
            options.basis.part(g, n),
        )
        psoms.append(PSOM(bases, joints.new_zeros(*[b.size for b in bases], 12)))
        labels.append(label)
    return psoms, labels


def starts(
    psoms: Sequence[PSOM],
    groups: Sequence[slice],
    types: Sequence[str],
    centre: Tensor,
    scale: float,
    count: int,
) -> list[Tensor]:
    """Per factor the coefficients ``(count, P_j, 3, 4)`` of ``count`` starts: the first with
    every joint turning about ``z`` and no frame between, the others with random frames
    between (rotations of any angle, offsets of ``scale``), drawn from a fixed seed."""
    generator = torch.Generator().manual_seed(0)
    dtype, device = centre.dtype, centre.device
    n = centre.shape[0]
    eye = torch.eye(4, dtype=dtype)
    frames = [eye.expand(n, 4, 4)]
    for _ in range(count - 1):
        rotvec = 2.0 * torch.randn(n, 3, generator=generator, dtype=dtype)
        offset = scale / n * torch.randn(n, 3, generator=generator, dtype=dtype)
        G = eye.repeat(n, 1, 1)
        G[:, :3, :3] = rotation_matrix(rotvec)
        G[:, :3, 3] = offset
        frames.append(G)
    return [
        torch.stack([rigid_start(p, g, types, G[g].to(device), centre) for G in frames])
        for p, g in zip(psoms, groups, strict=True)
    ]


def rigidify(W: Sequence[Tensor], sample: Sequence[Tensor]) -> list[Tensor]:
    """The coefficients ``W`` (per factor ``(P_j, 3, 4)``) with every interface between
    factors made as rigid as it can be: the product of the factors up to it takes the constant
    linear map ``S^(1/2)`` off its rotation block, ``S`` the mean of ``A^T A`` over the
    ``sample`` (per factor its design at points of the ranges), and hands it to the next
    factor (the product is unchanged)."""
    W = [w.clone() for w in W]
    before = None
    for j in range(len(W) - 1):
        M = homogeneous(torch.einsum("mp,pxy->mxy", sample[j], W[j]))
        before = M if before is None else before @ M
        A = before[:, :3, :3]
        e, V = torch.linalg.eigh((A.mT @ A).mean(0))
        root = V @ torch.diag(e.clamp_min(0).sqrt()) @ V.mT
        inverse = V @ torch.diag(e.clamp_min(torch.finfo(e.dtype).tiny).rsqrt()) @ V.mT
        W[j] = torch.cat([W[j][..., :3] @ inverse, W[j][..., 3:]], -1)
        W[j + 1] = root @ W[j + 1]
        before = before @ torch.block_diag(inverse, inverse.new_ones(1, 1))
    return W


def to_rigid(psoms: Sequence[PSOM], centre: Tensor) -> tuple[Tensor, Tensor]:
    """The product of exponentials of a chain of one-joint factor PSOMs (fitted): the twists
    ``(n, 6)`` and the home frame ``(4, 4)`` at the joints' ``centre (n,)``, each twist
    ``dF/dtheta_i F^-1`` there (its rotation part made skew)."""
    Ms, dMs = [], []
    for i, p in enumerate(psoms):
        value, slope = p.value_and_jacobian(centre[i : i + 1][None])  # (1, 12), (1, 12, 1)
        Ms.append(homogeneous(value.reshape(1, 3, 4)))
        dMs.append(torch.cat([slope[..., 0].reshape(1, 3, 4), torch.zeros_like(Ms[-1][:, :1])], 1))
    before, after = products(Ms)
    F0 = (before[-1] @ Ms[-1])[0]
    U, _, Vh = torch.linalg.svd(F0[:3, :3])
    R = U @ Vh
    if torch.linalg.det(R) < 0:
        R = U @ torch.diag(R.new_tensor([1.0, 1.0, -1.0])) @ Vh
    home = F0.clone()
    home[:3, :3] = R
    inverse = invert_frames(home)
    twists = []
    for i in range(len(psoms)):
        X = (before[i] @ dMs[i] @ after[i])[0] @ inverse
        skewed = 0.5 * (X[:3, :3] - X[:3, :3].mT)
        w = torch.stack([skewed[2, 1], skewed[0, 2], skewed[1, 0]])
        twists.append(torch.cat([w, X[:3, 3]]))
    return torch.stack(twists), home


def spread_rows(M: int, count: int, device: torch.device) -> Tensor:
    """``(min(M, count),)`` rows spread evenly over a log of ``M`` (a log in the order it was
    recorded keeps every task)."""
    if M <= count:
        return torch.arange(M, device=device)
    return torch.linspace(0, M - 1, count, device=device).round().long().unique()


def relaxed_starts(
    psoms: Sequence[PSOM],
    groups: Sequence[slice],
    types: Sequence[str],
    factors: Factors,
    F: Tensor,
    centre: Tensor,
    scale: float,
    ridge: float,
) -> tuple[Tensor, Tensor]:
    """``STARTS`` fits of the factors ``psoms`` (one per group of joints) to the frames ``F (M,
    4, 4)`` of ``factors``' rows, by ``SWEEPS`` sweeps of alternating least squares from
    :func:`starts` about the ranges' ``centre (n,)`` (their frames' offsets of ``scale``, the
    spread of the whole log's positions), every start at once: their coefficients ``(STARTS,
    sum_j 12 P_j)`` and costs ``(STARTS,)``."""
    W = starts(psoms, groups, types, centre, scale, STARTS)
    for _ in range(SWEEPS):
        for j in range(len(W)):
            JtJ, Jty = factors.normal_equations(j, W, F)
            W[j] = solve_normal(JtJ, Jty, ridge).reshape(W[j].shape)
    x = torch.cat([w.flatten(1) for w in W], -1)
    return x, factors.cost(x, F)
