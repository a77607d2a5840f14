"""Learning from what a real arm gives: least squares on the trigonometric basis, from exact
grids, noisy, repeated, scattered and incomplete logs, judged against the true PUMA 560.

Every row moves the arm (simulated), measures F and F_I (with sensor noise where stated: sigma
mm per axis on positions and sigma / 0.5 m radians on rotations, as ``noise_study.py``),
learns from those measurements alone and solves the 1000 targets of the evaluation protocol
(``--quick``: 200). The last column is the requirement of issue 11 for that row.

    python scripts/least_squares.py [--quick]

Writes ``results/least_squares.md``.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from torch_psom import ClassicIK, CompositeIK, plan, robots
from torch_psom.experiments import TEST_COUNT, Evaluation, draw_targets, evaluate, write_report
from torch_psom.robot import Robot
from torch_psom.virtual import VirtualSplit, add_sensor_noise

LEVER_M = 0.5  # rotation noise: sigma / LEVER_M radians
K = 3


@dataclass
class Case:
    """One row: how the log is made, how it is fitted, what it must reach.

    Attributes:
        name: the row's label.
        robot: the arm.
        movements: ``generator -> joints (M, n)`` of the log.
        sigma_mm: sensor noise.
        options: keyword options of ``fit``.
        must: the requirement (mean mm, max mm), or None for the wide-range row's own rule.
        classic: learn with ClassicIK (F alone) instead of CompositeIK.
    """

    name: str
    robot: Robot
    movements: Callable[[torch.Generator], torch.Tensor]
    sigma_mm: float = 0.0
    options: dict[str, Any] | None = None
    must: tuple[float, float] | None = (0.001, 0.005)
    classic: bool = False


def measure(case: Case, generator: torch.Generator) -> tuple[torch.Tensor, ...]:
    """The log of ``case``: joints and the measured frames (noisy where asked)."""
    joints = case.movements(generator)
    degrees = math.degrees(case.sigma_mm / 1000 / LEVER_M)
    if case.classic:
        end = case.robot.fk(joints)
        if case.sigma_mm > 0:
            end = add_sensor_noise(end, case.sigma_mm, degrees, generator)
        return joints, end
    end, mid = VirtualSplit(case.robot, K).measure(
        joints, position_sigma_mm=case.sigma_mm, rotation_sigma_deg=degrees, generator=generator
    )
    return joints, end, mid


def cases() -> list[Case]:
    """The rows of issue 11's table."""
    puma = robots.load("puma560")
    wide = puma.with_joint_ranges(torch.deg2rad(torch.tensor([[-160.0, 160.0]] * 6)).double())
    ranges = puma.joint_ranges

    def paired(q: int, robot: Robot = puma) -> Callable[[torch.Generator], torch.Tensor]:
        return lambda g: plan.paired_grid(robot.joint_ranges, q, K)

    def twice(g: torch.Generator) -> torch.Tensor:
        grid = plan.paired_grid(ranges, 8, K)
        return torch.cat([grid, grid])

    def missing(g: torch.Generator) -> torch.Tensor:
        grid = plan.paired_grid(ranges, 8, K)
        keep = torch.randperm(grid.shape[0], generator=g)[: int(0.9 * grid.shape[0])]
        return grid[keep.sort().values]

    fourier = {"basis": "fourier", "degree": 1}
    return [
        Case("27 movements (paired grid, 3 per joint), fourier degree 1", puma, paired(3),
             options=fourier),
        Case("ClassicIK, 729 movements (3^6), fourier degree 1", puma,
             lambda g: plan.full_grid(ranges, 3), options=fourier, classic=True),
        Case("100 random movements (no grid), fourier degree 1", puma,
             lambda g: puma.random_joints(100, g), options={**fourier, "ranges": ranges}),
        Case("27 movements over +/-160 deg on every joint (default fit: 128 starts there)", wide,
             paired(3, wide), must=None),
        Case("default fit, 512 movements, 0.1 mm noise", puma, paired(8), 0.1, must=(0.08, 0.35)),
        Case("default fit, 512 movements, 0.01 mm noise", puma, paired(8), 0.01,
             must=(0.008, 0.035)),
        Case("default fit, the 512-grid measured twice, 0.1 mm noise", puma, twice, 0.1,
             must=(0.05, 0.25)),
        Case("default fit, 2048 random movements, 0.1 mm noise", puma,
             lambda g: puma.random_joints(2048, g), 0.1, options={"ranges": ranges},
             must=(0.05, 0.25)),
        Case("default fit, the 512-grid with 10 % of movements missing", puma, missing),
    ]  # fmt: skip


def verdict(case: Case, e: Evaluation) -> tuple[str, bool]:
    """The requirement and whether the row meets it."""
    if case.must is None:  # the wide ranges: most targets exact, no converged target far off
        converged = e.result.converged
        far = int((e.position_mm[converged] > 1.0).sum())
        ok = e.position.median <= 1e-3 and e.converged >= 0.995 and far == 0
        return f"median <= 0.001, >= 99.5 % converged, {far} converged > 1 mm", ok
    mean, worst = case.must
    ok = e.position.mean <= mean and e.position.max <= worst and e.converged >= 0.999
    return f"<= {mean:g} / <= {worst:g}, >= 99.9 %", ok


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="200 targets")
    parser.add_argument("--out", type=Path, default=Path("results"))
    args = parser.parse_args(argv)
    count = 200 if args.quick else TEST_COUNT
    lines = [
        "| data | movements | basis chosen | pos mean | pos median | pos max | ori mean "
        "| converged | must reach | met |",
        "|:---|---:|:---|---:|---:|---:|---:|---:|:---|:---|",
    ]
    met = []
    for case in tqdm(cases(), desc="least squares", unit="row"):
        generator = torch.Generator().manual_seed(11)
        log = measure(case, generator)
        options = dict(case.options or {})
        kinds = {"joint_types": case.robot.joint_types}
        if case.classic:
            model: ClassicIK | CompositeIK = ClassicIK.fit(*log, **kinds, **options)
        else:
            model = CompositeIK.fit(*log, k=K, **kinds, **options)
        e = evaluate(model, case.robot, draw_targets(case.robot, count))
        requirement, ok = verdict(case, e)
        met.append(ok)
        chosen = " / ".join(dict.fromkeys(r.label for r in model.reports))
        lines.append(
            f"| {case.name} | {log[0].shape[0]} | {chosen} | {e.position.mean:.3g} "
            f"| {e.position.median:.3g} | {e.position.max:.3g} | {e.orientation.mean:.3g} "
            f"| {100 * e.converged:.2f} % | {requirement} | {'yes' if ok else 'NO'} |"
        )
    text = write_report(
        args.out / "least_squares.md", "least_squares", argv, "Least squares from real logs",
        f"PUMA 560 (paper workspace unless stated), CompositeIK (k = 3) unless stated, {count} "
        "test targets (seed 0), position errors against the true arm in mm, orientation in "
        "degrees.", "\n".join(lines),
    )  # fmt: skip
    print(text)
    print(f"wrote {args.out / 'least_squares.md'}; rows met: {sum(met)} of {len(met)}")


if __name__ == "__main__":
    main()
