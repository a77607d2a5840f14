"""The main job: learn the PUMA 560's inverse kinematics from 512 measured movements.

1. Move the arm through a paired grid of 8 nodes per joint (512 movements, Chebyshev nodes) and
   measure, as an optical tracker would (0.1 mm per axis of Gaussian noise and the matching
   0.0115 deg), the end-effector frame F and the frame F_I of a point I on link 3.
2. Learn the IK by decomposition into two virtual robots (CompositeIK, Algorithm 2) from the
   measurements alone, with the default fit (least squares; basis and degree chosen by
   leave-one-out error).
3. Check the model on 200 held-out movements (``validate``), as a user with a real arm would.
4. Solve the 1000 random targets of the evaluation protocol in one batch and judge the answers
   by the true forward kinematics; also with the paper's own plan and settings (uniform nodes,
   LPSOM interpolation, one start) on the same noisy sensors, beside the paper's noise-free
   numbers.
5. Print the table, write a TensorBoard run under ``runs/demo`` and PNGs of the error
   distribution and of the arm with its two virtual robots under ``results/``.

    python scripts/demo.py [--quick]
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from torch_psom import CompositeIK, plan, robots
from torch_psom.experiments import PAPER_COMPOSITE, SETTINGS, Evaluation, draw_targets, evaluate
from torch_psom.figures import draw_arm, error_histogram, log_figure, save_figure
from torch_psom.virtual import VirtualSplit

K = 3  # the cut: robot A is joints 1-3 (to the wrist), robot B joints 4-6
NOISE_MM = 0.1  # an optical tracker's noise per axis
NOISE_DEG = math.degrees(NOISE_MM / 1000 / 0.5)  # the angle that moves a point 0.5 m as far
HELD_OUT = 200


def table(rows: list[tuple[str, Evaluation | None]], movements: int, targets: int) -> str:
    """Ours and the paper's, one line each."""
    paper = PAPER_COMPOSITE.get(movements)
    head = f"PUMA 560, {movements} movements, {targets} targets"
    lines = [
        f"{head:48s} {'mean pos':>10s} {'max pos':>10s} {'mean ori':>10s} {'converged':>10s} "
        f"{'solves/s':>9s}",
        f"{'':48s} {'(mm)':>10s} {'(mm)':>10s} {'(deg)':>10s}",
    ]
    for name, e in rows:
        if e is not None:
            lines.append(
                f"{name:48s} {e.position.mean:10.3g} {e.position.max:10.3g} "
                f"{e.orientation.mean:10.3g} {100 * e.converged:9.1f}% {e.solves_per_second:9.0f}"
            )
    if paper is not None:
        label = "the paper (Table II, noise-free)"
        lines.append(f"{label:48s} {paper[0]:10.3g} {'':>10s} {paper[2]:10.3g}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="125 movements, 200 targets")
    parser.add_argument("--out", type=Path, default=Path("results"))
    parser.add_argument("--runs", type=Path, default=Path("runs"))
    args = parser.parse_args(argv)
    q, count = (5, 200) if args.quick else (8, 1000)

    steps = tqdm(total=5, bar_format="{desc:40s} {n}/{total} |{bar:20}| {elapsed}")
    steps.set_description_str("moving the arm through the plans")
    puma = robots.load("puma560")
    split = VirtualSplit(puma, K)
    sensors = torch.Generator().manual_seed(0)

    def measure(joints: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return split.measure(joints, NOISE_MM, NOISE_DEG, sensors)

    movements = plan.paired_grid(puma.joint_ranges, q, K)  # Chebyshev nodes, the default
    the_papers = plan.paired_grid(puma.joint_ranges, q, K, layout="uniform")
    measured = {name: (m, *measure(m)) for name, m in (("ours", movements), ("paper", the_papers))}
    steps.update()

    steps.set_description_str(f"learning from {movements.shape[0]} movements")
    start = time.perf_counter()
    model = CompositeIK.fit(*measured["ours"], K)
    faithful = CompositeIK.fit(*measured["paper"], K, **SETTINGS["paper"])
    fit_seconds = time.perf_counter() - start
    steps.update()

    steps.set_description_str(f"validating on {HELD_OUT} held-out movements")
    held_out = puma.random_joints(HELD_OUT, torch.Generator().manual_seed(1))
    validation = model.validate(held_out, *measure(held_out))
    truth = model.validate(held_out, *split.measure(held_out))  # what only a simulation has
    steps.update()

    steps.set_description_str(f"solving {count} targets")
    test = draw_targets(puma, count)
    for warm in (model, faithful):  # one-time costs of a process's first solve stay out of timing
        warm.solve(test[1][:10])
    ours = evaluate(model, puma, test)
    paper_setting = evaluate(faithful, puma, test)
    steps.update()

    steps.set_description_str("drawing and logging to TensorBoard")
    run = args.runs / "demo" / time.strftime("%Y%m%d-%H%M%S")
    with SummaryWriter(run) as writer:
        model.solve(test[1], writer, fk=puma.fk, tag="demo")
        report = table(
            [("torch-psom, defaults (Chebyshev nodes)", ours),
             ("the paper's plan and settings, reproduced", paper_setting)],
            movements.shape[0], count,
        )  # fmt: skip
        writer.add_text("demo/table", f"<pre>{report}</pre>")
        histogram = error_histogram(
            ours.position_mm, ours.orientation_deg, f"CompositeIK, {movements.shape[0]} movements"
        )
        arm = draw_arm(puma, puma.joint_ranges.mean(-1), split)
        paths = [
            save_figure(histogram, args.out / "demo_errors.png", close=False),
            save_figure(arm, args.out / "demo_arm.png", close=False),
        ]
        log_figure(writer, "demo/errors", histogram)
        log_figure(writer, "demo/arm", arm)
    steps.set_description_str("done")
    steps.update()
    steps.close()

    print()
    print(report)
    print()
    print(f"sensors: {NOISE_MM} mm and {NOISE_DEG:.4f} deg of Gaussian noise per axis")
    print(f"fit: {1000 * fit_seconds / 2:.0f} ms per model; nodes per joint {q}, split at k={K}; "
          f"bases chosen: {', '.join(r.label for r in model.fit_reports)}")  # fmt: skip
    print(f"validate on held-out movements:\n{validation.summary()}")
    print("  (those are against the noisy measurements; against the true frames of the same "
          f"movements,\n   which only a simulation has: mean {truth.position.mean:.3g} mm, max "
          f"{truth.position.max:.3g} mm, the model's own error)")  # fmt: skip
    print("the paper's settings: uniform nodes, 4-node LPSOM, one start, position in metres")
    worst = int(ours.position_mm.argmax())
    print(f"worst target: {ours.position_mm[worst]:.3g} mm, joints (deg) "
          f"{[round(v) for v in torch.rad2deg(test[0][worst]).tolist()]}")  # fmt: skip
    for path in paths:
        print(f"wrote {path}")
    print(f"TensorBoard: tensorboard --logdir {args.runs}  (this run: {run})")


if __name__ == "__main__":
    main()
