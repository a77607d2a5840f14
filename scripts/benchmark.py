"""Throughput and memory of the PSOM core, printed with the command that made them.

For a 3-D PSOM with 8^3 nodes and d = 12 (the 9 pose numbers and 3 joints of a spatial 3R
arm, the size of the paper's virtual robots at 512 movements):
forward + Jacobian evaluations per second and completions (pose -> joints) per second at
batch 1, 100 and 10^4, whole grid and 4-node LPSOM; and the peak memory of a best-match
search of 10^5 queries against 10^4 nodes. Timings are medians of repeated runs.

    python scripts/benchmark.py [--device cuda]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
from collections.abc import Callable
from functools import partial

import torch

from torch_psom import PSOM, frame_to_vector, nodes


def median_seconds(fn: Callable[[], object], device: torch.device, repeats: int) -> float:
    """Median wall time of ``fn`` over ``repeats`` runs after one warm-up."""
    fn()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _rotation(axis: int, angle: torch.Tensor) -> torch.Tensor:
    """Homogeneous rotations about x/y/z: ``(...)`` -> ``(..., 4, 4)``."""
    c, s = torch.cos(angle), torch.sin(angle)
    T = torch.eye(4, dtype=angle.dtype, device=angle.device).expand(*angle.shape, 4, 4).clone()
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    T[..., i, i], T[..., i, j], T[..., j, i], T[..., j, j] = c, -s, s, c
    return T


def _translation(x: float, y: float, z: float, like: torch.Tensor) -> torch.Tensor:
    T = torch.eye(4, dtype=like.dtype, device=like.device)
    T[:3, 3] = torch.tensor([x, y, z], dtype=like.dtype)
    return T


def spatial_arm(theta: torch.Tensor) -> torch.Tensor:
    """Frames ``(..., 4, 4)`` of a spatial 3R arm (waist, shoulder, elbow) at ``(..., 3)``."""
    T = _rotation(2, theta[..., 0]) @ _translation(0.1, 0.0, 0.3, theta)
    T = T @ _rotation(1, theta[..., 1]) @ _translation(0.0, 0.0, 0.43, theta)
    return T @ _rotation(1, theta[..., 2]) @ _translation(0.0, 0.05, 0.4, theta)


RANGES = ((-1.0, 1.0), (-0.8, 0.8), (0.3, 1.8))


def arm_psom(q: int, local: int | None, device: torch.device) -> PSOM:
    """PSOM of the spatial arm: grid ``(q, q, q)``, vectors ``(9 pose numbers, 3 joints)``."""
    axes = [nodes(lo, hi, q, device=device) for lo, hi in RANGES]
    S = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)
    return PSOM(axes, torch.cat([frame_to_vector(spatial_arm(S)), S], -1), local=local)


def random_joints(n: int, device: torch.device, seed: int) -> torch.Tensor:
    g = torch.Generator(device=device).manual_seed(seed)
    lo = torch.tensor([r[0] for r in RANGES], dtype=torch.float64, device=device)
    hi = torch.tensor([r[1] for r in RANGES], dtype=torch.float64, device=device)
    return lo + (hi - lo) * torch.rand(n, 3, generator=g, dtype=torch.float64, device=device)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def best_match_memory(device: torch.device) -> str:
    """Peak memory added by a best-match search of 10^5 queries against 10^4 nodes."""
    psom = arm_psom(q=22, local=None, device=device)  # 22^3 = 10648 nodes
    g = torch.Generator(device=device).manual_seed(0)
    x = torch.randn(100_000, 12, generator=g, dtype=torch.float64, device=device)
    p = torch.ones(12, dtype=torch.float64, device=device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        psom.best_match(x, p)
        return f"{(torch.cuda.max_memory_allocated() - base) / 2**20:.0f} MB (CUDA allocator)"
    before = peak_rss_mb()
    start = time.perf_counter()
    psom.best_match(x, p)
    took = time.perf_counter() - start
    return f"{peak_rss_mb() - before:.0f} MB above the process peak so far, {took:.2f} s"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    device = torch.device(args.device)
    torch.manual_seed(0)

    print(f"$ {' '.join(sys.argv)}")
    print(f"torch {torch.__version__}, device {device}, {torch.get_num_threads()} threads")
    print(f"best_match, 10^5 queries x 10^4 nodes, d=12: {best_match_memory(device)}")
    print()
    print(f"{'psom':10s} {'batch':>7s} {'fwd+jac evals/s':>16s} {'completions/s':>14s} "
          f"{'iterations':>10s} {'max err (rad)':>14s}")  # fmt: skip
    p = torch.tensor([1.0] * 9 + [0.0] * 3, dtype=torch.float64, device=device)
    for local in (None, 4):
        psom = arm_psom(q=8, local=local, device=device)
        for batch in (1, 100, 10_000):
            theta = random_joints(batch, device, seed=batch)
            x = torch.cat([frame_to_vector(spatial_arm(theta)), torch.zeros_like(theta)], -1)
            t_eval = median_seconds(partial(psom.value_and_jacobian, theta), device, args.repeats)
            t_comp = median_seconds(partial(psom.complete, x, p), device, args.repeats)
            done = psom.complete(x, p)
            error = (done.s - theta).abs().max().item()
            name = "whole" if local is None else f"local={local}"
            print(f"{name:10s} {batch:7d} {batch / t_eval:16.0f} {batch / t_comp:14.0f} "
                  f"{done.iterations.double().mean():10.1f} {error:14.1e}")  # fmt: skip


if __name__ == "__main__":
    main()
