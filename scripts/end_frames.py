"""Learning from the end frame alone: logs of random movements and of tasks, no sensor at the
cut points, no nominal model.

Every row learns ``CompositeIK.fit(joints, F)`` (no ``F_I``: a rigid chain, a twist per joint)
from a log of the arm's movements and the end frames measured in them, then solves 1000
random targets of the arm's ranges (``--quick``: 200) and judges the answers with the arm's
own FK. A surface task is a curved 2-D patch in joint space (the joints a tool's path over a
surface runs through). Then, on the same logs, the fit from the end frame beside geometric
calibration from the nominal model (``calibration.calibrate``, then pytorch-kinematics'
``PseudoInverseIK`` on the calibrated arm) and the fit with ``F_I`` measured, and the fewest
random movements each needs for 1e-3 mm (with the end-frame fit started from the nominal
model, ``nominal=``) and how long that fit took. Last, past the rigid chain:
``residual="auto"`` on a flexible arm under payload (kept) and on a rigid arm with sensor
noise (refused).

    python scripts/end_frames.py [--quick]

Writes ``results/end_frames.md``.
"""

from __future__ import annotations

import argparse
import math
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import torch
from tqdm import tqdm

from torch_psom import CompositeIK, robots
from torch_psom.calibration import calibrate
from torch_psom.experiments import (
    SESSION_BASES,
    SESSION_TOOLS,
    TEST_COUNT,
    draw_targets,
    pseudo_inverse_ik,
    session_log,
    surface_task,
    write_report,
)
from torch_psom.pose import frame_errors
from torch_psom.robot import Robot
from torch_psom.virtual import VirtualSplit, add_sensor_noise

# Sensor noise of the noisy row: mm per axis, and the matching angle (the one that moves a
# point 0.5 m away by as much).
SIGMA_MM = 0.1
SIGMA_DEG = math.degrees(SIGMA_MM / 1000 / 0.5)


def measured(robot: Robot, joints: torch.Tensor, sigma_mm: float, seed: int) -> torch.Tensor:
    """The end frames a tracker reports at ``joints``, with ``sigma_mm`` of noise (and the
    matching angle)."""
    F = robot.fk(joints)
    if sigma_mm == 0:
        return F
    g = torch.Generator().manual_seed(seed)
    return add_sensor_noise(F, sigma_mm, math.degrees(sigma_mm / 1000 / 0.5), g)


def fit(robot: Robot, joints: torch.Tensor, F: torch.Tensor) -> tuple[CompositeIK, float, str]:
    """The end-frame fit over the arm's ranges, its time (s) and the warning it gave."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        start = time.perf_counter()
        model = CompositeIK.fit(joints, F, ranges=robot.joint_ranges)
        seconds = time.perf_counter() - start
    said = "; ".join(str(w.message) for w in caught if issubclass(w.category, UserWarning))
    return model, seconds, said


def ik_errors(robot: Robot, model: CompositeIK, count: int) -> tuple[torch.Tensor, float, float]:
    """Position errors (mm) of the model's answers on ``count`` random targets of the arm's
    ranges, judged with its FK; the fraction converged; solves per second."""
    _, targets = draw_targets(robot, count)
    start = time.perf_counter()
    result = model.solve(targets)
    seconds = time.perf_counter() - start
    error = frame_errors(robot.fk(result.joints), targets)[0]
    return error, float(result.converged.double().mean()), count / seconds


def model_error(robot: Robot, fk: Callable[[torch.Tensor], torch.Tensor], count: int) -> float:
    """Mean position error (mm) of a learned forward map at random joints of the ranges."""
    joints = robot.random_joints(count, torch.Generator().manual_seed(7))
    return float(frame_errors(fk(joints), robot.fk(joints))[0].mean())


def rows_table(count: int, quick: bool) -> list[str]:
    puma, ur5, iiwa = (robots.load(n) for n in ("puma560", "ur5", "iiwa14"))
    worn_puma, worn_ur5 = puma.perturbed(seed=1), ur5.perturbed(seed=2)
    g = torch.Generator().manual_seed(0)
    tasks = torch.cat([surface_task(worn_puma, 100, seed) for seed in (10, 11, 12)])
    cases = [
        ("PUMA 560, random", puma, puma.random_joints(30, g), 0.0, "median <= 1e-6, mean <= 1e-5"),
        ("perturbed PUMA 560 (seed 1), random", worn_puma, worn_puma.random_joints(30, g), 0.0,
         "median <= 1e-6, mean <= 1e-5"),
        ("perturbed UR5 (seed 2), random", worn_ur5, worn_ur5.random_joints(30, g), 0.0,
         "median <= 1e-6, mean <= 1e-5"),
        ("KUKA LBR iiwa 14, URDF limits, random", iiwa, iiwa.random_joints(40, g), 0.0,
         "median <= 1e-6, >= 99.5 %"),
        (f"perturbed PUMA 560, {SIGMA_MM} mm / {SIGMA_DEG:.4f} deg sensors, random", worn_puma,
         worn_puma.random_joints(200, g), SIGMA_MM, "mean <= 0.06, max <= 0.25; fit <= 10 s"),
        ("perturbed PUMA 560, three surface tasks", worn_puma, tasks, 0.0, "mean <= 1e-3"),
        ("perturbed PUMA 560, one surface task", worn_puma, tasks[:100], 0.0,
         "refused or warned"),
        (f"perturbed PUMA 560, three surface tasks, {SIGMA_MM} mm sensors", worn_puma, tasks,
         SIGMA_MM, "(what the amplification means)"),
        (f"perturbed PUMA 560, one surface task, {SIGMA_MM} mm sensors", worn_puma,
         tasks[:100], SIGMA_MM, "refused or warned"),
    ]  # fmt: skip
    lines = [
        "| arm, log | movements | fit (s) | chain iterations | amplification | converged "
        "| median / mean / max (mm) | solves/s | must reach | what the fit said |",
        "|:---|---:|---:|---:|---:|---:|:---|---:|:---|:---|",
    ]
    for name, robot, joints, sigma, goal in tqdm(cases, desc="logs", unit="row"):
        F = measured(robot, joints, sigma, seed=3)
        try:
            model, seconds, said = fit(robot, joints, F)
        except ValueError as error:
            lines.append(f"| {name} | {joints.shape[0]} | | | | | refused | | {goal} | {error} |")
            continue
        error, converged, rate = ik_errors(robot, model, count)
        report = model.fit_reports[0]
        lines.append(
            f"| {name} | {joints.shape[0]} | {seconds:.1f} | {report.iterations} "
            f"| {report.amplification:.1f} | {100 * converged:.2f} % "
            f"| {error.median():.2g} / {error.mean():.2g} / {error.max():.2g} | {rate:.0f} "
            f"| {goal} | {said or '(nothing)'} |"
        )
    return lines


def comparison(count: int, quick: bool) -> list[str]:
    """The end-frame fit beside calibration from the nominal model and the fit with F_I, on
    the same random logs of the perturbed PUMA."""
    puma = robots.load("puma560")
    arm = puma.perturbed(seed=1)
    split = VirtualSplit(arm, 3)
    lines = [
        "| method | log | movements | model error, mean (mm) | IK mean / max (mm) | converged "
        "| solves/s |",
        "|:---|:---|---:|---:|:---|---:|---:|",
    ]
    logs = [("noise-free", 30, 0.0), (f"{SIGMA_MM} mm sensors", 200, SIGMA_MM)]
    _, targets = draw_targets(arm, count)
    for log, M, sigma in logs:
        joints = arm.random_joints(M, torch.Generator().manual_seed(4))
        generator = torch.Generator().manual_seed(5)
        noise = {"position_sigma_mm": sigma, "rotation_sigma_deg": math.degrees(sigma / 500)}
        F, F_I = split.measure(joints, **noise, generator=generator)
        end_frame, _, _ = fit(arm, joints, F)
        with_mid = CompositeIK.fit(joints, F, F_I, 3, ranges=arm.joint_ranges)
        calibrated = calibrate(puma, joints, F).robot
        for method, fk, solve in (
            ("calibration from the nominal model + PseudoInverseIK", calibrated.fk,
             lambda t, m=calibrated: _pseudo_inverse(m, t)),
            ("end-frame fit (CompositeIK, no F_I)", end_frame.forward_frames,
             lambda t, m=end_frame: _learned(m, t)),
            ("fit with F_I measured (CompositeIK, k = 3)", with_mid.forward_frames,
             lambda t, m=with_mid: _learned(m, t)),
        ):  # fmt: skip
            start = time.perf_counter()
            joints_out, ok = solve(targets)
            rate = count / (time.perf_counter() - start)
            error = frame_errors(arm.fk(joints_out), targets)[0]
            converged = 100 * float(ok.double().mean())
            lines.append(
                f"| {method} | {log} | {M} | {model_error(arm, fk, count):.3g} "
                f"| {error.mean():.3g} / {error.max():.3g} | {converged:.1f} % | {rate:.0f} |"
            )
    return lines


def session_rows(quick: bool) -> list[str]:
    """Logs in three sessions (:func:`~torch_psom.experiments.session_log`: the tracker moved
    0.3 and 0.6 m, 20 and 35 deg, the tool remounted half a turn in the last) of the perturbed
    PUMA over its enlarged workspace, noise-free: the fit without ``sessions=`` (refused;
    kept with ``unexplained="keep"`` to show how far off it is) beside the fit with them. The
    model error is at 300 new random movements in each session's own frames."""
    arm = robots.load("puma560", "enlarged").perturbed(seed=2)
    count = 20 if quick else 60
    lines = [
        "| log | sessions= | fit (s) | held-out max, sessions 1 / 2 / 3 (mm) | what the fit says |",
        "|:---|:---|---:|:---|:---|",
    ]
    anywhere = arm.random_joints(300, torch.Generator().manual_seed(99))
    for task in (False, True):
        joints, F, labels = session_log(arm, count, task)
        name = f"3 x {count} {'surface-task' if task else 'random'} movements"
        for given in (False, True):
            options = {"sessions": labels} if given else {"unexplained": "keep"}
            said = ""
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the refusal says it
                if not given:
                    try:
                        CompositeIK.fit(joints, F, ranges=arm.joint_ranges)
                    except ValueError as error:
                        said = f"refused: {str(error).split(' (')[0]} ..."
                start = time.perf_counter()
                model = CompositeIK.fit(joints, F, ranges=arm.joint_ranges, **options)
                seconds = time.perf_counter() - start
            errors = []
            for s in range(3):
                truth = SESSION_BASES[s] @ arm.fk(anywhere) @ SESSION_TOOLS[s]
                session = {"sessions": s} if given else {}
                errors.append(float(model.validate(anywhere, truth, **session).position_mm.max()))
            if given:
                said = "; ".join(
                    f"session {r.label}: base {r.moved[0]:.0f} mm, {r.moved[1]:.0f} deg, "
                    f"tool {r.moved[2]:.0f} mm, {r.moved[3]:.0f} deg"
                    for r in model.fit_reports[0].sessions[1:]
                )  # fmt: skip
            lines.append(
                f"| {name} | {'given' if given else 'none'} | {seconds:.1f} "
                f"| {' / '.join(f'{e:.3g}' for e in errors)} | {said} |"
            )
    return lines


def residual_rows(count: int) -> list[str]:
    """A fit with ``residual="auto"`` beside one without, on 300 random movements: of a PUMA
    560 whose joints yield under a 5 kg payload (elastostatic), and of the rigid PUMA with
    0.05 mm sensors (and the matching angle). The model error is on 500 new random movements
    against the true arm; the IK's answers judged with the true arm."""
    flexible, puma = robots.load_flexible("puma560"), robots.load("puma560")
    kg, sigma = 5.0, 0.05
    cases: list[tuple[str, Robot, Callable[[torch.Tensor], torch.Tensor], float]] = [
        (f"flexible PUMA 560, {kg:g} kg payload", flexible,
         lambda q: flexible.fk(q, payload=kg), 0.0),
        (f"PUMA 560 (rigid), {sigma} mm sensors", puma, puma.fk, sigma),
    ]  # fmt: skip
    lines = [
        "| arm, log | movements | residual= | fit (s) | model error mean / max (mm) "
        "| IK mean / max (mm) | converged | what the report says |",
        "|:---|---:|:---|---:|:---|:---|---:|:---|",
    ]
    for name, robot, truth, noise in cases:
        joints = robot.random_joints(300, torch.Generator().manual_seed(0))
        F = truth(joints)
        if noise:
            g = torch.Generator().manual_seed(1)
            F = add_sensor_noise(F, noise, math.degrees(noise / 1000 / 0.5), g)
        held = robot.random_joints(500, torch.Generator().manual_seed(1))
        targets = truth(robot.random_joints(count, torch.Generator().manual_seed(2)))
        for mode in ("off", "auto"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                start = time.perf_counter()
                model = CompositeIK.fit(joints, F, ranges=robot.joint_ranges, residual=mode)
                seconds = time.perf_counter() - start
            model_mm = frame_errors(model.forward_frames(held), truth(held))[0]
            result = model.solve(targets)
            ik_mm = frame_errors(truth(result.joints), targets)[0]
            said = model.fit_reports[0].residual or "(nothing tried)"
            lines.append(
                f"| {name} | 300 | {mode} | {seconds:.1f} "
                f"| {model_mm.mean():.3g} / {model_mm.max():.3g} "
                f"| {ik_mm.mean():.3g} / {ik_mm.max():.3g} "
                f"| {100 * float(result.converged.double().mean()):.1f} % | {said} |"
            )
    return lines


def _learned(model: CompositeIK, targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    result = model.solve(targets)
    return result.joints, result.converged


def _pseudo_inverse(model: Robot, targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    answer = pseudo_inverse_ik(
        model, targets, pos_tolerance=1e-6, rot_tolerance=1e-5, max_iterations=100,
        early_stopping_any_converged=True,
    )  # fmt: skip
    return answer, frame_errors(model.fk(answer), targets)[0] <= 1e-3


def fewest(quick: bool) -> list[str]:
    """The fewest random movements of the perturbed PUMA (noise-free) whose model is within
    1e-3 mm (mean, 300 random joints) for each method, and how long its fit took (a warm
    process; one run)."""
    puma = robots.load("puma560")
    arm = puma.perturbed(seed=1)
    split = VirtualSplit(arm, 3)
    counts = (
        (4, 6, 8, 13, 20, 30, 40, 60) if quick
        else (3, 4, 5, 6, 8, 10, 13, 16, 20, 25, 30, 40, 50, 60, 80)
    )  # fmt: skip
    methods: dict[str, Callable[[torch.Tensor, torch.Tensor, torch.Tensor], Callable]] = {
        "calibration from the nominal model": lambda j, F, F_I: calibrate(puma, j, F).robot.fk,
        "end-frame fit from the nominal model (`nominal=`)": lambda j, F, F_I: (
            CompositeIK.fit(j, F, nominal=puma).forward_frames
        ),
        "end-frame fit": lambda j, F, F_I: fit(arm, j, F)[0].forward_frames,
        "fit with F_I": lambda j, F, F_I: (
            CompositeIK.fit(j, F, F_I, 3, ranges=arm.joint_ranges).forward_frames
        ),
    }
    lines = [
        "| method | fewest movements for 1e-3 mm | error there (mm) | fit time there (s) |",
        "|:---|---:|---:|---:|",
    ]
    for name, build in methods.items():
        found = "more than " + str(counts[-1]), math.nan, math.nan
        for M in counts:
            joints = arm.random_joints(M, torch.Generator().manual_seed(6))
            F, F_I = split.measure(joints)
            start = time.perf_counter()
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # few movements: the error below says it
                    fk = build(joints, F, F_I)
            except ValueError:  # too few movements for it
                continue
            seconds = time.perf_counter() - start
            error = model_error(arm, fk, 300)
            if error <= 1e-3:
                found = str(M), error, seconds
                break
        lines.append(f"| {name} | {found[0]} | {found[1]:.3g} | {found[2]:.2f} |")
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="200 targets, fewer counts")
    parser.add_argument("--out", type=Path, default=Path("results"))
    args = parser.parse_args(argv)
    count = 200 if args.quick else TEST_COUNT
    lines = rows_table(count, args.quick)
    lines += ["", "## Beside calibration and the fit with F_I, on the same logs", "",
              *comparison(count, args.quick), "",
              "## The fewest random movements for 1e-3 mm (perturbed PUMA, noise-free)", "",
              *fewest(args.quick), "",
              "## A log in sessions (the tracker moved, the tool remounted; noise-free)", "",
              *session_rows(args.quick), "",
              "## Past the rigid chain: residual='auto' (virtual robots refitted to the log)",
              "", *residual_rows(count)]  # fmt: skip
    text = write_report(
        args.out / "end_frames.md", "end_frames", argv, "Learning from the end frame alone",
        f"{count} random targets of the arm's ranges per row (seed 0), position errors against "
        "the true arm in mm.", "\n".join(lines),
    )  # fmt: skip
    print(text)
    print(f"wrote {args.out / 'end_frames.md'}")


if __name__ == "__main__":
    main()
