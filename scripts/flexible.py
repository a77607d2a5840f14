"""A flexible arm under payload: learned IK with payload as a context input against the method a
robotics engineer would pick instead, geometric calibration.

The arm is ``robots.load_flexible(name)`` (default the PUMA 560: AKB masses, joints of 1e4-2e5
N m/rad, the payload at the tool). It is moved through the paired grid of 6 nodes per joint (216
movements) at each learned payload (0, 2 and 5 kg: 648 movements), F and F_I measured. Judged on
the 1000 targets of the evaluation protocol (``--quick``: 200) at payloads 0, 1.7, 2, 3.3 and 5
kg, errors against the flexible arm (FK of the answer under the payload):

- the nominal model with pytorch-kinematics' IK (PseudoInverseIK, 10 restarts, 1e-6 m);
- geometric calibration (every DH parameter and joint offset, the base and the tool identified
  by least squares through the DH chain; :mod:`torch_psom.calibration`) from all the movements,
  and from the movements at the nearest learned payload, then the same IK on the calibrated
  model;
- CompositeIK without context, learned at 0 kg, used at every payload;
- CompositeIK with the payload as a context input, learned from all the movements.

Also the coupling of the virtual robots under load: how far F_I moves with the wrist joints alone.

    python scripts/flexible.py [--quick] [--robot NAME_OR_TOML] [--joint-ranges SET] [--logdir DIR]

About 15 s on a quiet 2-core CPU (a busy machine's thread contention can make it ten times
longer: ``OMP_NUM_THREADS=1`` helps there). Writes ``results/flexible.md`` and
``results/flexible.png`` (and the figure to TensorBoard).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import torch
from tqdm import tqdm

from torch_psom import CompositeIK, figures, plan, robots
from torch_psom.calibration import Calibration, calibrate
from torch_psom.experiments import TEST_COUNT, draw_targets, pseudo_inverse_ik, write_report
from torch_psom.flexible import FlexibleRobot
from torch_psom.pose import position_error_mm
from torch_psom.robot import Robot
from torch_psom.virtual import VirtualSplit

LEARNED = (0.0, 2.0, 5.0)  # kg: the payloads the arm is measured at
JUDGED = (0.0, 1.7, 2.0, 3.3, 5.0)  # kg: where the methods are judged
Q, K = 6, 3  # nodes per joint of the paired grid, the cut


def measure(arm: FlexibleRobot) -> tuple[torch.Tensor, ...]:
    """The paired grid at every learned payload: joints, F, F_I and payload, 216 rows each."""
    grid = plan.paired_grid(arm.joint_ranges, Q, K)
    split = VirtualSplit(arm, K)
    rows = []
    for kg in LEARNED:
        payload = torch.full((grid.shape[0],), kg, dtype=arm.dtype)
        F, F_I = split.measure(grid, payload=payload)
        rows.append((grid, F, F_I, payload))
    return tuple(torch.cat(column) for column in zip(*rows, strict=True))


def coupling_mm(arm: FlexibleRobot, payload: float, count: int) -> float:
    """The largest move of the cut point I (mm) over random wrist joints (4..n) with the arm's
    joints (1..k) held, under ``payload``: zero for a rigid arm, where F_I depends on joints
    1..k alone."""
    generator = torch.Generator().manual_seed(7)
    held = arm.random_joints(count, generator)
    worst = 0.0
    for row in held:
        joints = arm.random_joints(64, generator)
        joints[:, :K] = row[:K]
        F_I = arm.fk(joints, link=arm.link_names[K - 1], payload=payload)[:, :3, 3]
        worst = max(worst, float((F_I - F_I.mean(0)).norm(dim=-1).max()) * 1000)
    return worst


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="200 targets")
    parser.add_argument("--robot", default="puma560", help="a flexible robot's name or TOML")
    parser.add_argument("--joint-ranges", default=None, help="a joint-range set of the file")
    parser.add_argument("--logdir", default=None, help="also log the figure to TensorBoard")
    parser.add_argument("--out", default="results")
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    arm = robots.load_flexible(args.robot, args.joint_ranges)
    count = 200 if args.quick else TEST_COUNT
    joints, F, F_I, payload = measure(arm)
    print(f"{arm}: {joints.shape[0]} movements at {LEARNED} kg; {count} targets per payload")
    test, _ = draw_targets(arm.rigid, count)

    context = CompositeIK.fit(joints, F, F_I, K, context=payload, joint_types=arm.joint_types)
    at_zero = payload == 0
    rigid_fit = CompositeIK.fit(
        joints[at_zero], F[at_zero], F_I[at_zero], K, joint_types=arm.joint_types
    )
    everywhere = calibrate(arm.rigid, joints, F)
    per_payload = {kg: calibrate(arm.rigid, joints[payload == kg], F[payload == kg])
                   for kg in LEARNED}  # fmt: skip

    def nearest(kg: float) -> float:
        return min(LEARNED, key=lambda v: abs(v - kg))

    methods: dict[str, Callable[[torch.Tensor, float], tuple[torch.Tensor, torch.Tensor]]] = {
        "nominal model + PseudoInverseIK": lambda T, kg: _model_ik(arm.rigid, T),
        "calibrated on all movements + PseudoInverseIK": lambda T, kg: _model_ik(
            everywhere.robot, T
        ),
        "calibrated at the nearest learned payload + PseudoInverseIK": lambda T, kg: _model_ik(
            per_payload[nearest(kg)].robot, T
        ),
        "CompositeIK learned at 0 kg (no context)": lambda T, kg: _learned(rigid_fit, T, None),
        "CompositeIK, payload as context": lambda T, kg: _learned(context, T, kg),
    }
    errors: dict[str, list[torch.Tensor]] = {name: [] for name in methods}
    converged: dict[str, list[float]] = {name: [] for name in methods}
    for kg in tqdm(JUDGED, desc="payloads", unit="payload"):
        targets = arm.fk(test, payload=kg)
        for name, solve in methods.items():
            answer, ok = solve(targets, kg)
            errors[name].append(position_error_mm(targets, arm.fk(answer, payload=kg)))
            converged[name].append(float(ok.double().mean()))

    floor = {kg: coupling_mm(arm, kg, 20 if args.quick else 100) for kg in (0.0, 5.0)}
    intro, body = report(
        arm, joints.shape[0], count, errors, converged, context, everywhere, floor
    ).split("\n\n", 1)
    out = Path(args.out)
    print(write_report(out / "flexible.md", "flexible", argv, "A flexible arm under payload",
                       intro, body))  # fmt: skip
    fig = figures.error_vs_context(JUDGED, errors, LEARNED)
    if args.logdir:
        from torch.utils.tensorboard import SummaryWriter

        with SummaryWriter(args.logdir) as writer:
            figures.log_figure(writer, "flexible/error_vs_payload", fig)
    figures.save_figure(fig, out / "flexible.png")


def _model_ik(model: Robot, targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """PseudoInverseIK on a rigid model; converged: within its tolerance on that model."""
    answer = pseudo_inverse_ik(
        model, targets, pos_tolerance=1e-6, rot_tolerance=1e-5, max_iterations=100,
        early_stopping_any_converged=True,
    )  # fmt: skip
    return answer, position_error_mm(targets, model.fk(answer)) <= 1e-3


def _learned(
    model: CompositeIK, targets: torch.Tensor, kg: float | None
) -> tuple[torch.Tensor, torch.Tensor]:
    result = model.solve(targets, context=kg)
    return result.joints, result.converged


def report(
    arm: FlexibleRobot,
    movements: int,
    count: int,
    errors: dict[str, list[torch.Tensor]],
    converged: dict[str, list[float]],
    context: CompositeIK,
    everywhere: Calibration,
    floor: dict[float, float],
) -> str:
    """The Markdown of the results: the table, the issue's checks, the coupling."""
    head = "| method | " + " | ".join(f"{kg:g} kg" for kg in JUDGED) + " |"
    lines = [
        f"{arm.name}: {movements} movements ({Q}^{K} paired grid at {', '.join(map(str, LEARNED))}"
        f" kg), {count} targets per payload. Mean (max) position error in mm against the "
        "flexible arm; converged fraction in brackets.",
        "",
        head,
        "|:---|" + "---:|" * len(JUDGED),
    ]
    for name, per_payload in errors.items():
        cells = [
            f"{float(e.mean()):.4f} ({float(e.max()):.3f}) [{100 * c:.1f} %]"
            for e, c in zip(per_payload, converged[name], strict=True)
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    ours = errors["CompositeIK, payload as context"]
    calibrated = min(
        float(errors[name][-1].mean()) for name in errors if name.startswith("calibrated")
    )
    worst = max(float(e.mean()) for e in ours)
    least = min(converged["CompositeIK, payload as context"])
    lines += [
        "",
        f"- payload as context, {movements} movements: mean at most {worst:.4f} mm over the "
        f"judged payloads (issue 14: <= 0.06 at every payload): "
        f"{'met' if worst <= 0.06 else 'NOT met'}; converged at least {100 * least:.1f} % "
        f"(>= 99.9 %): {'met' if least >= 0.999 else 'NOT met'}",
        f"- at 5 kg: {float(ours[-1].mean()):.4f} mm against {calibrated:.4f} mm for the better "
        f"calibration, ratio {float(ours[-1].mean()) / calibrated:.2f} (<= 0.5): "
        f"{'met' if float(ours[-1].mean()) <= 0.5 * calibrated else 'NOT met'}",
        f"- bases chosen: {', '.join(r.label for r in context.fit_reports)}",
        f"- calibration on all movements leaves {float(everywhere.position_mm.mean()):.4f} mm "
        "mean at the movements themselves",
        f"- coupling: with joints 1-{K} held, the wrist joints move the cut point I by up to "
        f"{floor[0.0]:.4f} mm at 0 kg and {floor[5.0]:.4f} mm at 5 kg (the arm's tilt under "
        "the wrist's load): F_I is not a function of joints 1-3 alone, the floor of any split",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
