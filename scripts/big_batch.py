"""One solve of 10^6 targets: time, peak memory, and the answers of small batches.

    python scripts/big_batch.py [--count 1000000]

The PUMA 560 learned by CompositeIK from 512 movements solves ``count`` random targets in one
call (chunked inside, 16,384 targets at a time); the peak resident memory of that call (Linux's
VmHWM, reset just before it) is printed, and the first 1000 answers are compared bit for bit
with a solve of those 1000 targets alone.
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import torch

from torch_psom import position_error_mm, robots
from torch_psom.experiments import learn, peak_memory_mb, resident_mb


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--count", type=int, default=1_000_000)
    args = parser.parse_args()
    puma = robots.load("puma560")
    model = learn("composite", puma, 8)
    joints = puma.random_joints(args.count, torch.Generator().manual_seed(7))
    targets = torch.cat([puma.fk(part) for part in joints.split(100_000)])
    small = model.solve(targets[:1000])
    resident = resident_mb()
    start = time.perf_counter()
    result, peak = peak_memory_mb(partial(model.solve, targets), targets.device)
    seconds = time.perf_counter() - start
    error = torch.cat([
        position_error_mm(t, puma.fk(j))
        for t, j in zip(targets.split(100_000), result.joints.split(100_000), strict=True)
    ])  # fmt: skip
    same = all(
        torch.equal(getattr(small, n), getattr(result, n)[:1000])
        for n in ("joints", "converged", "residual", "iterations")
    )
    print(f"{args.count} targets in {seconds:.0f} s ({args.count / seconds:.0f} solves/s)")
    print(f"peak memory of the solve: {peak:.0f} MB above the {resident:.0f} MB before it")
    print(f"converged {result.converged.double().mean():.5f}, position error mean "
          f"{error.mean():.2e} mm, max {error.max():.2e} mm")  # fmt: skip
    print(f"first 1000 answers bit-identical to a solve of those alone: {same}")


if __name__ == "__main__":
    main()
