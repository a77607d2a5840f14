"""The main job, for now: learn a known map with a PSOM and invert it.

A planar three-joint arm (link lengths 0.4, 0.3, 0.15 m) stands in for a robot: its forward map
(joints -> x, y, phi) is sampled on an 8 x 8 x 8 grid of joint values, a PSOM stores the samples,
and the same PSOM then answers both directions: joints -> pose (interpolation) and
pose -> joints (inversion by associative completion). Printed: the errors on 10^4 random
joint vectors, for the whole-grid PSOM and the 4-node LPSOM, on uniform and Chebyshev nodes.

    python scripts/demo.py
"""

from __future__ import annotations

import argparse
import time

import torch

from torch_psom import PSOM, nodes

LINKS = (0.4, 0.3, 0.15)
RANGES = ((-0.5, 1.0), (0.3, 1.8), (-1.0, 1.0))  # radians; elbow kept on one side


def planar_arm(theta: torch.Tensor) -> torch.Tensor:
    """Forward map of the planar arm: joints ``(..., 3)`` -> ``(x, y, phi)`` ``(..., 3)``."""
    angle = torch.cumsum(theta, -1)
    x = sum(length * torch.cos(angle[..., i]) for i, length in enumerate(LINKS))
    y = sum(length * torch.sin(angle[..., i]) for i, length in enumerate(LINKS))
    return torch.stack([torch.as_tensor(x), torch.as_tensor(y), angle[..., 2]], -1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--q", type=int, default=8, help="nodes per joint")
    parser.add_argument("--queries", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    generator = torch.Generator().manual_seed(args.seed)
    lower = torch.tensor([r[0] for r in RANGES], dtype=torch.float64)
    upper = torch.tensor([r[1] for r in RANGES], dtype=torch.float64)
    theta = lower + (upper - lower) * torch.rand(args.queries, 3, generator=generator).double()
    pose = planar_arm(theta)
    p_pose = torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64)

    print(f"planar 3R arm, {args.q}^3 = {args.q**3} samples, {args.queries} random queries")
    print(f"{'layout':10s} {'psom':8s} {'interp max (mm)':>16s} {'inverse max (mrad)':>19s} "
          f"{'converged':>9s} {'inversions/s':>13s}")  # fmt: skip
    for layout in ("uniform", "chebyshev"):
        axes = [nodes(lo, hi, args.q, layout) for lo, hi in RANGES]
        grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)  # (q, q, q, 3)
        samples = torch.cat([planar_arm(grid), grid], -1)  # (q, q, q, 6): pose, joints
        for local in (None, 4):
            psom = PSOM(axes, samples, local=local)
            interp = (psom(theta)[:, :2] - pose[:, :2]).norm(dim=-1).max() * 1e3
            start = time.perf_counter()
            inverse = psom.complete(torch.cat([pose, torch.zeros_like(theta)], -1), p_pose)
            rate = args.queries / (time.perf_counter() - start)
            joint_err = (inverse.s - theta).abs().max() * 1e3
            name = "whole" if local is None else f"local={local}"
            print(f"{layout:10s} {name:8s} {interp:16.2e} {joint_err:19.2e} "
                  f"{inverse.converged.double().mean():9.2%} {rate:13.0f}")  # fmt: skip


if __name__ == "__main__":
    main()
