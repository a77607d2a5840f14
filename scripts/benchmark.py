"""Throughput and memory of the learned IK and of the PSOM core, printed with the command.

Learned IK of the PUMA 560 (paper workspace, default settings): solves per second at batch 1,
100 and 10^4 for CompositeIK at 512 movements (q = 8) and ClassicIK at 4096 (q = 4), with the
iterations, the fraction converged, the largest position error, and the peak memory of a
10^4 solve (in a fresh process, the peak reset just before the solve; Linux).

PSOM core, a 3-D PSOM with 8^3 nodes and d = 12 (the 9 pose numbers and 3 joints of a spatial
3R arm, the size of the paper's virtual robots at 512 movements): forward + Jacobian
evaluations per second and completions (pose -> joints) per second at batch 1, 100 and 10^4,
whole grid and 4-node LPSOM; and the peak memory of a best-match search of 10^5 queries
against 10^4 nodes. Timings are medians of repeated runs; batch 1 is 20 targets one by one.

    python scripts/benchmark.py [--device cuda]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from functools import partial

import torch

from torch_psom import PSOM, ClassicIK, CompositeIK, frame_to_vector, nodes
from torch_psom.experiments import Method, draw_targets, learn
from torch_psom.pose import position_error_mm
from torch_psom.robots import load

# (name, method, nodes per joint) of the learned IKs measured.
IK_MODELS: list[tuple[str, Method, int]] = [
    ("composite", "composite", 8),
    ("classic", "classic", 4),
]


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


def best_match_memory(device: torch.device) -> str:
    """Peak memory added by a best-match search of 10^5 queries against 10^4 nodes."""
    psom = arm_psom(q=22, local=None, device=device)  # 22^3 = 10648 nodes
    g = torch.Generator(device=device).manual_seed(0)
    x = torch.randn(100_000, 12, generator=g, dtype=torch.float64, device=device)
    p = torch.ones(12, dtype=torch.float64, device=device)
    start = time.perf_counter()
    memory = peak_mb(partial(psom.best_match, x, p), device)
    return f"{memory:.0f} MB, {time.perf_counter() - start:.2f} s"


def _status_mb(key: str) -> float:
    """A memory figure of this process from Linux's /proc/self/status (kB there), in MB."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(key)) / 1024


def peak_mb(fn: Callable[[], object], device: torch.device) -> float:
    """Peak memory ``fn()`` adds: the CUDA allocator's peak, or on the CPU the resident peak
    (Linux's VmHWM, reset just before) above the resident size before."""
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
        allocated = torch.cuda.memory_allocated()
        fn()
        return (torch.cuda.max_memory_allocated() - allocated) / 2**20
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # reset VmHWM to the current resident size
    resident = _status_mb("VmRSS")
    fn()
    return _status_mb("VmHWM") - resident


def ik_solve_memory(method: Method, q: int, device: torch.device) -> float:
    """Peak memory (MB) a solve of 10^4 targets adds to a process holding the model and the
    targets; run by ``--memory`` in a fresh process."""
    robot = load("puma560", device=device)
    model = learn(method, robot, q)
    _, targets = draw_targets(robot, 10_000, seed=1)
    model.solve(targets[:100])  # one-time allocations (thread pools, LAPACK workspaces)
    return peak_mb(partial(model.solve, targets), device)


def _solve_each(model: ClassicIK | CompositeIK, targets: tuple[torch.Tensor, ...]) -> None:
    for target in targets:
        model.solve(target)


def ik_table(device: torch.device, repeats: int) -> None:
    robot = load("puma560", device=device)
    print(f"{'learned IK':14s} {'batch':>7s} {'solves/s':>9s} {'iterations':>10s} "
          f"{'converged':>9s} {'max err (mm)':>12s}")  # fmt: skip
    for name, method, q in IK_MODELS:
        model = learn(method, robot, q)
        for batch in (1, 100, 10_000):
            _, targets = draw_targets(robot, 20 if batch == 1 else batch, seed=batch)
            if batch == 1:
                one_by_one = partial(_solve_each, model, targets.split(1))
                seconds = median_seconds(one_by_one, device, 1) / targets.shape[0]
            else:
                seconds = median_seconds(partial(model.solve, targets), device, repeats)
            result = model.solve(targets)
            error = position_error_mm(targets, robot.fk(result.joints)).max().item()
            label = f"{name} ({q**robot.dof if method == 'classic' else q**3})"
            print(f"{label:14s} {batch:7d} {batch / seconds:9.0f} "
                  f"{result.iterations.double().mean():10.1f} "
                  f"{result.converged.double().mean():9.4f} {error:12.2e}")  # fmt: skip
        memory = subprocess.run(
            [sys.executable, __file__, "--memory", method, str(q), "--device", str(device)],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        print(f"{'':14s} peak memory of a 10^4 solve: {memory} MB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--memory", nargs=2, metavar=("METHOD", "Q"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    device = torch.device(args.device)
    torch.manual_seed(0)
    if args.memory:
        print(f"{ik_solve_memory(args.memory[0], int(args.memory[1]), device):.0f}")
        return

    print(f"$ {' '.join(sys.argv)}")
    print(f"torch {torch.__version__}, device {device}, {torch.get_num_threads()} threads")
    print(f"best_match, 10^5 queries x 10^4 nodes, d=12: {best_match_memory(device)}")
    print()
    ik_table(device, args.repeats)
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
