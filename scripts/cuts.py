"""More than two virtual robots: the PUMA 560 and the 7-DOF arms cut at several points, a 7-DOF
path solved target by target from warm starts, and movements against accuracy for 1, 2 and 3
cuts.

Each cut is one more frame to track per movement (F and one F_I per cut point) and divides the
joints per PSOM again: the largest virtual robot sets the movements, q^(its joints). Errors
against the true arm on the 1000 targets of the evaluation protocol (``--quick``: 200).

    python scripts/cuts.py [--quick]

Writes ``results/cuts.md``.
"""

from __future__ import annotations

import argparse
import itertools
import math
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from torch_psom import CompositeIK, plan, robots
from torch_psom.experiments import TEST_COUNT, draw_targets, evaluate, write_report
from torch_psom.robot import Robot
from torch_psom.virtual import VirtualSplit

# Over a 7-DOF arm's URDF limits (+-120 to +-175 degrees) more false minima wait: the default
# starts are 128 there (the table's starts column).
FOURIER = {"basis": "fourier", "degree": 1}
# A working posture of the 7-DOF arms (joints 2, 4 and 6 away from their singular zeros).
HOME = (0.0, 0.6, 0.0, -1.2, 0.0, 0.9, 0.0)


def learn(robot: Robot, q: int, cuts: tuple[int, ...], **options: Any) -> CompositeIK:
    """Move ``robot`` through the paired plan for ``cuts`` at ``q`` nodes per joint, measure F
    and every F_I, and learn."""
    joints = plan.paired_grid(robot.joint_ranges, q, cuts=cuts)
    F, F_I = VirtualSplit(robot, cuts=cuts).measure(joints)
    return CompositeIK.fit(joints, F, F_I, cuts=cuts, joint_types=robot.joint_types, **options)


def plan_size(model: CompositeIK, q: int) -> int:
    """Movements of the paired grid of ``q`` nodes per joint: the largest virtual robot's."""
    bounds = (0, *model.cuts, model.dof)
    return q ** max(b - a for a, b in itertools.pairwise(bounds))


def path_row(robot: Robot, model: CompositeIK, count: int) -> tuple[float, float, float, float]:
    """A smooth joint path around the working posture (sinusoids of 0.6 rad), its targets
    solved one at a time, each warm-started from the last answer: the largest position error
    (mm), the largest joint step of the answers and of the true path (rad), the median solve
    time (ms)."""
    import time

    t = torch.linspace(0, 1, count, dtype=torch.float64)[:, None]
    j = torch.arange(robot.dof, dtype=torch.float64)
    home = torch.tensor(HOME[: robot.dof], dtype=torch.float64)
    path = home + 0.6 * torch.sin(4 * math.pi * t * (0.5 + 0.1 * j) + j)
    targets = robot.fk(path)
    answers, previous, seconds = [], path[0], []
    for target in targets:
        start = time.perf_counter()
        previous = model.solve(target, initial=previous).joints
        seconds.append(time.perf_counter() - start)
        answers.append(previous)
    solved = torch.stack(answers)
    error = (robot.fk(solved)[:, :3, 3] - targets[:, :3, 3]).norm(dim=-1) * 1000
    step = float((solved[1:] - solved[:-1]).abs().max())
    true_step = float((path[1:] - path[:-1]).abs().max())
    return float(error.max()), step, true_step, 1000 * sorted(seconds)[len(seconds) // 2]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="200 targets, fewer rows")
    parser.add_argument("--out", type=Path, default=Path("results"))
    args = parser.parse_args(argv)
    count = 200 if args.quick else TEST_COUNT
    puma, iiwa, panda = (robots.load(n) for n in ("puma560", "iiwa14", "panda"))
    deformed_iiwa = iiwa.perturbed(seed=3, name="iiwa14 (deformed, seed 3)")
    rows: list[tuple[str, Robot, int, tuple[int, ...], dict[str, Any], tuple[float, float]]] = [
        ("PUMA 560", puma, 3, (2, 4), FOURIER, (0.001, 0.005)),
        ("deformed PUMA 560 (seed 1), default fit", puma.perturbed(seed=1), 8, (2, 4), {},
         (0.001, 0.005)),
        ("KUKA LBR iiwa 14, URDF limits", iiwa, 3, (2, 4), FOURIER, (0.001, 0.005)),
        ("deformed iiwa 14 (seed 3), URDF limits", deformed_iiwa, 3, (2, 4), FOURIER,
         (0.001, 0.005)),
        ("Franka Panda, URDF limits", panda, 3, (2, 4), FOURIER, (0.001, 0.005)),
    ]  # fmt: skip
    lines = [
        "| arm | cuts | movements | basis | starts | pos mean | pos max | ori mean | converged "
        "| must reach | met |",
        "|:---|:---|---:|:---|---:|---:|---:|---:|---:|:---|:---|",
    ]
    models = {}
    for name, robot, q, cuts, options, (mean, worst) in tqdm(rows, desc="arms", unit="row"):
        model = learn(robot, q, cuts, **options)
        models[name] = model
        e = evaluate(model, robot, draw_targets(robot, count))
        ok = e.position.mean <= mean and e.position.max <= worst and e.converged >= 0.999
        basis = " / ".join(dict.fromkeys(r.label for r in model.reports))
        lines.append(
            f"| {name} | {cuts} | {plan_size(model, q)} "
            f"| {basis} | {model.starts} | {e.position.mean:.3g} | {e.position.max:.3g} "
            f"| {e.orientation.mean:.3g} | {100 * e.converged:.2f} % "
            f"| <= {mean:g} / <= {worst:g}, >= 99.9 % | {'yes' if ok else 'NO'} |"
        )
    lines += [
        "",
        "## A 7-DOF path, target by target, each warm-started from the last answer",
        "",
        "| arm | targets | max error (mm) | largest joint step (rad) | true path's largest step "
        "| median solve (ms) | must reach | met |",
        "|:---|---:|---:|---:|---:|---:|:---|:---|",
    ]
    for name in ("KUKA LBR iiwa 14, URDF limits", "deformed iiwa 14 (seed 3), URDF limits"):
        arm = iiwa if name.startswith("KUKA") else deformed_iiwa
        error, step, true_step, ms = path_row(arm, models[name], 200)
        ok = error <= 0.005 and step <= 0.12
        lines.append(
            f"| {name} | 200 | {error:.3g} | {step:.3f} | {true_step:.3f} | {ms:.1f} "
            f"| max <= 0.005, step <= 0.12 | {'yes' if ok else 'NO'} |"
        )
    lines += [
        "",
        "## Movements against accuracy for 1, 2 and 3 cuts (PUMA 560, paper workspace)",
        "",
        "Each cut point is one more frame to track: 1 cut needs F and F_I (2 tracked frames), "
        "2 cuts 3, 3 cuts 4. `lagrange`: the paper's interpolation on the grid (whole grid); "
        "`fourier`: least squares, degree 1.",
        "",
        "| cuts | tracked frames | nodes per joint | movements | basis | pos mean | pos max "
        "| converged |",
        "|:---|---:|---:|---:|:---|---:|---:|---:|",
    ]
    splits = [(3,), (2, 4), (1, 3, 5)]
    qs = (3, 4, 5) if args.quick else (2, 3, 4, 5, 6, 8)
    sweep = [(c, q, b) for c in splits for q in qs for b in ("lagrange", "fourier")]
    targets = draw_targets(puma, count)
    for cuts, q, basis in tqdm(sweep, desc="cuts", unit="row"):
        if basis == "fourier" and q < 3:
            continue
        options = {"basis": basis} if basis == "lagrange" else FOURIER
        model = learn(puma, q, cuts, **options)
        e = evaluate(model, puma, targets)
        moves = plan_size(model, q)
        lines.append(
            f"| {cuts} | {len(cuts) + 1} | {q} | {moves} | {basis} | {e.position.mean:.3g} "
            f"| {e.position.max:.3g} | {100 * e.converged:.1f} % |"
        )
    text = write_report(
        args.out / "cuts.md", "cuts", argv, "More than two virtual robots",
        f"{count} test targets (seed 0), position errors against the true arm in mm, "
        "orientation in degrees.", "\n".join(lines),
    )  # fmt: skip
    print(text)
    print(f"wrote {args.out / 'cuts.md'}")


if __name__ == "__main__":
    main()
