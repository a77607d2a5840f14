"""Throughput and memory of the learned IK, what users would pick instead, and the PSOM core.

Learned IK of the PUMA 560 (paper workspace, default settings): solves per second at batch 1,
100 and 10^4 for CompositeIK at 512 movements (q = 8) and ClassicIK at 4096 (q = 4), with the
iterations, the fraction converged, the largest position error, and the peak memory of a
10^4 solve (in a fresh process, the peak reset just before the solve; Linux).

Against the alternatives, on the same 1000 targets of the evaluation protocol:
pytorch-kinematics' numerical IK (PseudoInverseIK, 10 random restarts, damped least squares)
given the exact PUMA model, and given the nominal model while the arm is a deformed one (what a
user without learning gets), beside CompositeIK learned from 512 movements of that arm; and a
plain MLP (pose -> joints) trained on the same 512 movements and on 10x and 100x more random
ones. Ratios are ours over theirs.

PSOM core, a 3-D PSOM with 8^3 nodes and d = 12 (the 9 pose numbers and 3 joints of a spatial
3R arm, the size of the paper's virtual robots at 512 movements): forward + Jacobian
evaluations per second and completions (pose -> joints) per second at batch 1, 100 and 10^4,
whole grid and 4-node LPSOM; and the peak memory of a best-match search of 10^5 queries
against 10^4 nodes. Timings are medians of repeated runs; batch 1 is 20 targets one by one.

End-frame fits (``--fit``): the sizes of a real arm's tracker log, with the time, the model's
error and the peak memory.

Arms over their real ranges (``--wide``, issue 28): end-frame models of the UR5 (+-360 deg), the
iiwa 14 and the Panda over their limits, and the PUMA over its paper ranges, 1000 random
targets against pytorch-kinematics tuned, with the fraction converged, that needed further
starts and the mean iterations; and batch 1 on the same arms, cold and warm, eager and
compiled, against pytorch-kinematics in the same run.

    python scripts/benchmark.py [--device cpu|cuda] [--skip-baselines]
    python scripts/benchmark.py --speed | --contention | --fit | --wide
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import statistics
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from functools import partial

import torch
from torch import nn

from torch_psom import PSOM, ClassicIK, CompositeIK, frame_to_vector, nodes
from torch_psom.experiments import (
    Method,
    draw_targets,
    learn,
    peak_memory_mb,
    pseudo_inverse_ik,
    session_log,
    surface_task,
)
from torch_psom.grid import grid_points
from torch_psom.ik import IKResult, IKStatus
from torch_psom.plan import paired_grid
from torch_psom.pose import orientation_error_deg, position_error_mm
from torch_psom.robot import Robot
from torch_psom.robots import load
from torch_psom.virtual import VirtualSplit, add_sensor_noise

# pytorch-kinematics' PseudoInverseIK (10 random restarts, inside the joint limits) as a user
# would call it: with its defaults (tolerances 1 mm and 0.01 rad, 50 iterations, all restarts
# run), and tuned to stop at the first converged restart (0.01 mm, 1e-4 rad, 100 iterations).
PK_CONFIGS: dict[str, dict[str, object]] = {
    "pk defaults": {},
    "pk early stop": {
        "pos_tolerance": 1e-5, "rot_tolerance": 1e-4, "max_iterations": 100,
        "early_stopping_any_converged": True,
    },
}  # fmt: skip
# Issue 13's ratios: (figure, what must be reached).
SPEED_TARGETS = {"throughput": 8.0, "cold": 8.0, "warm": 40.0}

# (name, method, nodes per joint) of the learned IKs measured.
IK_MODELS: list[tuple[str, Method, int]] = [
    ("composite", "composite", 8),
    ("classic", "classic", 4),
]


def median_seconds(fn: Callable[[], object], device: torch.device, repeats: int) -> float:
    """Median wall time of ``fn`` over ``repeats`` runs after one warm-up."""
    return medians_alternating([fn], device, repeats)[0]


def medians_alternating(
    fns: list[Callable[[], object]], device: torch.device, repeats: int
) -> list[float]:
    """Median wall time of each of ``fns`` over ``repeats`` rounds that run each once, in turn,
    after one warm-up each: the machine's slow spells fall on all of them alike."""
    for fn in fns:
        fn()
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, spent in zip(fns, times, strict=True):
            if device.type == "cuda":
                torch.cuda.synchronize()
            start = time.perf_counter()
            fn()
            if device.type == "cuda":
                torch.cuda.synchronize()
            spent.append(time.perf_counter() - start)
    return [statistics.median(spent) for spent in times]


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
    axes = [nodes(lo, hi, q, "uniform", device=device) for lo, hi in RANGES]
    S = grid_points(axes)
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
    _, memory = peak_memory_mb(partial(psom.best_match, x, p), device)
    return f"{memory:.0f} MB, {time.perf_counter() - start:.2f} s"


def ik_solve_memory(method: Method, q: int, device: torch.device) -> float:
    """Peak memory (MB) a solve of 10^4 targets adds to a process holding the model and the
    targets; run by ``--memory`` in a fresh process."""
    robot = load("puma560", device=device)
    model = learn(method, robot, q)
    _, targets = draw_targets(robot, 10_000, seed=1)
    model.solve(targets[:100])  # one-time allocations (thread pools, LAPACK workspaces)
    return peak_memory_mb(partial(model.solve, targets), device)[1]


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


def _one_by_one(solve: Callable[..., object], *columns: torch.Tensor) -> float:
    """Seconds per call of ``solve`` on the rows of ``columns``, one row at a time (the median
    of three passes)."""
    times = []
    for _ in range(3):
        start = time.perf_counter()
        for row in zip(*columns, strict=True):
            solve(*row)
        times.append((time.perf_counter() - start) / columns[0].shape[0])
    return statistics.median(times)


def _agreement(found: list[IKResult], batch: IKResult) -> tuple[float, bool]:
    """How far solves one by one (``found``, batch 1 each) are from one batch solve of the same
    targets: the largest joint difference (rad) and whether converged, status and restarted
    are all the same."""
    difference = (torch.cat([r.joints for r in found]) - batch.joints).abs().max().item()
    flags = all(
        torch.equal(torch.cat([getattr(r, f) for r in found]), getattr(batch, f))
        for f in ("converged", "status", "restarted")
    )
    return difference, flags


def _near(joints: torch.Tensor, seed: int) -> torch.Tensor:
    """``joints (N, n)`` moved by 0.01 rad per joint, up or down at random: warm starts."""
    step = 2 * torch.randint(0, 2, joints.shape, generator=generator(seed)) - 1
    return joints + 0.01 * step


def _warm(model: ClassicIK | CompositeIK, target: torch.Tensor, start: torch.Tensor) -> IKResult:
    """``model``'s solve of ``target`` from ``start``."""
    return model.solve(target, initial=start)


def _warm_pk(
    robot: Robot, options: dict[str, object], target: torch.Tensor, start: torch.Tensor
) -> torch.Tensor:
    """PseudoInverseIK on one target ``(4, 4)`` from one start ``(n,)``."""
    return pseudo_inverse_ik(
        robot, target[None], retries=None, retry_configs=start[None], **options
    )


def speed_table(repeats: int) -> None:
    """Issue 13's ratios against pytorch-kinematics' PseudoInverseIK on the exact PUMA model,
    the same targets, this run: throughput at batch 10^4, and batch-1 latency cold (the start
    search included) and warm-started from joints 0.01 rad (per joint) from a solution, eager
    and through the compiled small-batch solve (``compile_solver``). With the machine's thread
    count and load; ours on CUDA where a GPU is present."""
    cpu = torch.device("cpu")
    robot = load("puma560")
    model = learn("composite", robot, 8)
    joints, targets = draw_targets(robot, 10_000, seed=1)
    few, near = targets[:40], _near(joints[:40], seed=2)
    model.solve(targets[:10])  # one-time costs of a process's first solve
    warm = partial(_warm, model)
    ours = {
        "throughput": 10_000 / median_seconds(partial(model.solve, targets), cpu, repeats),
        "cold": _one_by_one(model.solve, few),
        "warm": _one_by_one(warm, few, near),
    }
    eager = [model.solve(targets), model.solve(few), model.solve(few, initial=near)]
    start = time.perf_counter()
    model.compile_solver(keep_slower=True)
    print(f"compile_solver(): {time.perf_counter() - start:.1f} s")
    ours["cold, compiled"] = _one_by_one(model.solve, few)
    ours["warm, compiled"] = _one_by_one(warm, few, near)
    compiled = [
        [model.solve(t[None]) for t in few],
        [warm(t[None], j[None]) for t, j in zip(few, near, strict=True)],
    ]
    load1, load5, _ = os.getloadavg()
    print(
        f"threads {torch.get_num_threads()}, load average {load1:.2f} (1 min) {load5:.2f} (5 min)"
    )
    for name, result, goal in zip(
        ("10^4", "cold", "warm"), eager, (targets, few, few), strict=True
    ):
        error = position_error_mm(goal, robot.fk(result.joints))
        print(f"ours, {name}: converged {100 * result.converged.double().mean():.2f} %, "
              f"max error {error.max():.2e} mm")  # fmt: skip
    for name, found, result in zip(("cold", "warm"), compiled, eager[1:], strict=True):
        difference, flags = _agreement(found, result)
        print(f"ours compiled, {name}, one by one: max joint difference from the eager batch "
              f"{difference:.1e} rad, same converged/status/restarted flags: {flags}")  # fmt: skip
    theirs = {}
    for name, options in PK_CONFIGS.items():
        everything = partial(pseudo_inverse_ik, robot, targets, **options)
        theirs[name] = {
            "throughput": 10_000 / median_seconds(everything, cpu, 1),
            "cold": _one_by_one(lambda t, o=options: pseudo_inverse_ik(robot, t[None], **o), few),
            # Warm: started from the same joints as ours, that one start only.
            "warm": _one_by_one(partial(_warm_pk, robot, options), few, near),
        }
    head = f"{'figure':46s} {'ours':>10s}" + "".join(f" {n:>14s} {'ratio':>6s}" for n in theirs)
    print(head + f" {'must reach':>10s}")
    rows = (
        ("batch 10^4 throughput (solves/s)", "throughput", "throughput"),
        ("batch 1, cold (ms), eager", "cold", "cold"),
        ("batch 1, cold (ms), compiled", "cold, compiled", "cold"),
        ("batch 1, warm from 0.01 rad (ms), eager", "warm", "warm"),
        ("batch 1, warm from 0.01 rad (ms), compiled", "warm, compiled", "warm"),
    )
    for label, ours_key, figure in rows:
        value, rate = ours[ours_key], figure == "throughput"
        line = f"{label:46s} " + (f"{value:10.0f}" if rate else f"{1e3 * value:10.3f}")
        for numbers in theirs.values():
            ratio = value / numbers[figure] if rate else numbers[figure] / value
            shown = numbers[figure] if rate else 1e3 * numbers[figure]
            line += f" {shown:14.3f} {ratio:5.1f}x"
        goal = "" if ours_key in ("cold", "warm") else f"{SPEED_TARGETS[figure]:9.0f}x"
        print(line + f" {goal:>10s}")
    cold_over_warm = theirs["pk defaults"]["cold"] / ours["warm, compiled"]
    print(f"(pk defaults cold / ours compiled warm, as issue 13's table reads: "
          f"{cold_over_warm:.1f}x)")  # fmt: skip
    if torch.cuda.is_available():
        gpu = model.to("cuda").compile_solver(max_batch=0)  # eager first
        on_gpu, cuda = targets.to("cuda"), torch.device("cuda")
        rate = 10_000 / median_seconds(partial(gpu.solve, on_gpu), cuda, repeats)
        eager_ms = 1e3 * _one_by_one(gpu.solve, on_gpu[:20])
        gpu.compile_solver(keep_slower=True)
        compiled_ms = 1e3 * _one_by_one(gpu.solve, on_gpu[:20])
        print(f"GPU ({torch.cuda.get_device_name()}): batch 10^4 {rate:.0f} solves/s, "
              f"batch 1 cold {eager_ms:.2f} ms eager, {compiled_ms:.2f} ms compiled")  # fmt: skip
    else:
        print("GPU: unmeasured (no CUDA device here)")


def redundant_arm_latency() -> None:
    """Batch-1 warm starts of a 7-joint arm (the KUKA iiwa 14, cuts (2, 4), 27 movements; 128
    starts, the default over its limits), eager and compiled: each seeks the solution nearest
    its start, a posture solve (two solves per start), as a controller tracking a path calls
    it."""
    arm = load("iiwa14")
    joints = paired_grid(arm.joint_ranges, 3, cuts=(2, 4))
    end, mid = VirtualSplit(arm, cuts=(2, 4)).measure(joints)
    model = CompositeIK.fit(joints, end, mid, cuts=(2, 4))
    truth, targets = draw_targets(arm, 40, seed=4)
    near = _near(truth, seed=5)
    warm = partial(_warm, model)
    eager_ms = 1e3 * _one_by_one(warm, targets, near)
    eager = model.solve(targets, initial=near)
    start = time.perf_counter()
    model.compile_solver(keep_slower=True)
    compile_s = time.perf_counter() - start
    compiled_ms = 1e3 * _one_by_one(warm, targets, near)
    found = [model.solve(t[None], initial=j[None]) for t, j in zip(targets, near, strict=True)]
    error = position_error_mm(targets, arm.fk(torch.cat([r.joints for r in found])))
    converged = torch.cat([r.converged for r in found])
    difference, flags = _agreement(found, eager)
    print(f"iiwa 14 (7 joints), batch 1 warm from 0.01 rad: eager {eager_ms:.2f} ms, compiled "
          f"{compiled_ms:.2f} ms ({eager_ms / compiled_ms:.1f}x; compile_solver {compile_s:.1f} s),"
          f" converged {100 * converged.double().mean():.1f} %, max error {error.max():.1e} mm;"
          f" compiled one by one against the eager batch: joints within {difference:.1e} rad,"
          f" same flags: {flags}")  # fmt: skip


def unreachable_cost(repeats: int) -> None:
    """Issue 10's check: a batch of 1000 targets of which 10 % are moved out of reach (radially
    away from the base by 0.5, 1 or 2 m) against the 900 reachable ones alone: the time ratio
    (at most 2x asked) and the fraction of the moved ones judged beyond the stored poses'
    cover (a short solve, no restarts)."""
    robot = load("puma560")
    model = learn("composite", robot, 8)
    _, targets = draw_targets(robot, 1000, seed=3)
    reachable = targets[100:]
    alone = median_seconds(partial(model.solve, reachable), torch.device("cpu"), repeats)
    print(f"{'10 % out of reach by':22s} {'time / reachable alone':>23s} {'not converged':>14s} "
          f"{'beyond the cover':>19s} {'converged, reachable':>21s}")  # fmt: skip
    for distance in (0.5, 1.0, 2.0):
        far = targets.clone()
        radial = far[:100, :3, 3] / far[:100, :3, 3].norm(dim=-1, keepdim=True)
        far[:100, :3, 3] += distance * radial
        seconds = median_seconds(partial(model.solve, far), torch.device("cpu"), repeats)
        result = model.solve(far)
        flagged = (~result.converged[:100]).double().mean()
        beyond = (result.status[:100] == IKStatus.BEYOND_COVER).double().mean()
        kept = result.converged[100:].double().mean()
        print(f"{distance:20.1f} m {seconds / alone:23.2f} {100 * flagged:13.1f}% "
              f"{100 * beyond:18.1f}% {100 * kept:20.1f}%")  # fmt: skip


def _errors(arm: Robot, targets: torch.Tensor, joints: torch.Tensor) -> tuple[float, float, float]:
    """Mean and max position error (mm) and mean orientation error (deg) of ``joints`` on
    ``arm`` against ``targets``."""
    reached = arm.fk(joints)
    position = position_error_mm(targets, reached)
    return (
        position.mean().item(),
        position.max().item(),
        orientation_error_deg(targets, reached).mean().item(),
    )


def _solved_joints(model: ClassicIK | CompositeIK, targets: torch.Tensor) -> torch.Tensor:
    return model.solve(targets).joints


def mlp_ik(arm: Robot, joints: torch.Tensor, steps: int = 4000) -> nn.Module:
    """A plain MLP, pose vector (9) -> joints scaled to [-1, 1], trained with Adam on the
    movements ``joints: (M, n)`` and their measured end poses."""
    low, high = arm.joint_ranges.unbind(-1)
    x, y = frame_to_vector(arm.fk(joints)), 2 * (joints - low) / (high - low) - 1
    mean, std = x.mean(0), x.std(0)
    torch.manual_seed(0)
    net = nn.Sequential(
        nn.Linear(9, 256), nn.SiLU(), nn.Linear(256, 256), nn.SiLU(),
        nn.Linear(256, 256), nn.SiLU(), nn.Linear(256, arm.dof),
    ).double()  # fmt: skip
    optimiser = torch.optim.Adam(net.parameters(), lr=1e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, steps)
    for _ in range(steps):
        rows = torch.randint(0, x.shape[0], (min(512, x.shape[0]),))
        loss = (net((x[rows] - mean) / std) - y[rows]).square().mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()

    class Scaled(nn.Module):
        def forward(self, targets: torch.Tensor) -> torch.Tensor:
            out = net((frame_to_vector(targets) - mean) / std).clamp(-1, 1)
            return low + (out + 1) * (high - low) / 2

    return Scaled()


def baselines() -> None:
    """Ours against PseudoInverseIK (exact and nominal models) and MLPs, same targets."""
    nominal = load("puma560")
    deformed = nominal.perturbed(seed=1)
    print(f"{'method':58s} {'solves/s':>9s} {'success':>8s} {'mean mm':>9s} {'max mm':>9s} "
          f"{'mean deg':>9s}")  # fmt: skip

    def report(
        name: str, arm: Robot, targets: torch.Tensor, solve: Callable[[], torch.Tensor]
    ) -> float:
        start = time.perf_counter()
        joints = solve()
        seconds = time.perf_counter() - start
        mean, worst, degrees = _errors(arm, targets, joints)
        success = (position_error_mm(targets, arm.fk(joints)) < 1.0).double().mean().item()
        rate = targets.shape[0] / seconds
        print(
            f"{name:58s} {rate:9.0f} {100 * success:7.1f}% {mean:9.3g} {worst:9.3g} {degrees:9.3g}"
        )
        return rate

    for arm, label in ((nominal, "exact"), (deformed, "deformed")):
        _, targets = draw_targets(arm, 1000)
        ours = learn("composite", arm, 8)
        ours.solve(targets[:10])
        rate = report(f"CompositeIK, 512 movements of the {label} arm", arm, targets,
                      partial(_solved_joints, ours, targets))  # fmt: skip
        # Numerical IK always has the nominal model: exact for the nominal arm, wrong for the other.
        theirs = report(
            f"PseudoInverseIK on the {'exact' if arm is nominal else 'nominal'} model",
            arm, targets,
            partial(pseudo_inverse_ik, nominal, targets, **PK_CONFIGS["pk early stop"]),
        )  # fmt: skip
        print(f"{'':58s} speed ratio ours/theirs: {rate / theirs:.1f}")
    _, targets = draw_targets(nominal, 1000)
    grid = paired_grid(nominal.joint_ranges, 8, 3)
    generator = torch.Generator().manual_seed(5)
    for name, joints in (
        ("the same 512 movements", grid),
        ("5120 random movements", nominal.random_joints(5120, generator)),
        ("51200 random movements", nominal.random_joints(51200, generator)),
    ):
        net = mlp_ik(nominal, joints)
        with torch.no_grad():
            report(f"MLP (3 x 256) trained on {name}", nominal, targets, partial(net, targets))


def psom_table(device: torch.device, repeats: int) -> None:
    print(f"{'psom':10s} {'batch':>7s} {'fwd+jac evals/s':>16s} {'completions/s':>14s} "
          f"{'iterations':>10s} {'max err (rad)':>14s}")  # fmt: skip
    p = torch.tensor([1.0] * 9 + [0.0] * 3, dtype=torch.float64, device=device)
    for local in (None, 4):
        psom = arm_psom(q=8, local=local, device=device)
        for batch in (1, 100, 10_000):
            theta = random_joints(batch, device, seed=batch)
            x = torch.cat([frame_to_vector(spatial_arm(theta)), torch.zeros_like(theta)], -1)
            t_eval = median_seconds(partial(psom.value_and_jacobian, theta), device, repeats)
            t_comp = median_seconds(partial(psom.complete, x, p), device, repeats)
            done = psom.complete(x, p)
            error = (done.s - theta).abs().max().item()
            name = "whole" if local is None else f"local={local}"
            print(f"{name:10s} {batch:7d} {batch / t_eval:16.0f} {batch / t_comp:14.0f} "
                  f"{done.iterations.double().mean():10.1f} {error:14.1e}")  # fmt: skip


# Another torch program on the same cores: matrix products on torch's default threads.
OTHER_PROGRAM = "import torch\na = torch.randn(800, 800)\nwhile True:\n    a = (a @ a).tanh()"
# The one-thread configuration the README recommends on a shared machine: set before Python
# starts (torch.set_num_threads in a running process breaks torch 2.13's batched LU).
ONE_THREAD = {"OMP_NUM_THREADS": "1"}


def contention_row(repeats: int) -> None:
    """One row of the shared-machine table, in this process as its environment set it: the
    PUMA's fit (512 movements), its solves at batch 1 (40 one by one), 100, 1000 and 10^4, and
    pytorch-kinematics' early stop at 10^4, printed as numbers."""
    cpu = torch.device("cpu")
    robot = load("puma560")
    joints = paired_grid(robot.joint_ranges, 8, 3)
    F, F_I = VirtualSplit(robot, 3).measure(joints)
    model = CompositeIK.fit(joints, F, F_I, 3)
    _, targets = draw_targets(robot, 10_000, seed=1)
    fit = median_seconds(partial(CompositeIK.fit, joints, F, F_I, 3), cpu, repeats)
    rates = [
        b / median_seconds(partial(model.solve, targets[:b]), cpu, repeats)
        for b in (100, 1000, 10_000)
    ]
    pk = partial(pseudo_inverse_ik, robot, targets, **PK_CONFIGS["pk early stop"])
    pk()  # its warm-up
    pk_rate = 10_000 / median_seconds(pk, cpu, 1)
    batch_1 = _one_by_one(model.solve, targets[:40])
    print(torch.get_num_threads(), 1e3 * fit, 1e3 * batch_1, *rates, pk_rate)


def contention_table(repeats: int) -> None:
    """The shared-machine table: each configuration (torch's default threads, and
    ``OMP_NUM_THREADS=1`` set before the process starts: the library never changes torch's
    threads) in a fresh process, quiet and while another torch program runs on the same
    cores, the rounds interleaved and the medians kept (a loaded machine's timings move by
    several times from one minute to the next)."""
    print(f"{'another torch program':22s} {'threads':>20s} {'fit (ms)':>9s} "
          f"{'batch 1 (ms)':>13s} {'100 (/s)':>9s} {'1000 (/s)':>10s} {'10^4 (/s)':>10s} "
          f"{'pk 10^4 (/s)':>13s}")  # fmt: skip
    configurations = {"default": {}, "OMP_NUM_THREADS=1": ONE_THREAD}
    for busy in (False, True):
        other = subprocess.Popen([sys.executable, "-c", OTHER_PROGRAM]) if busy else None
        try:
            time.sleep(2.0 if busy else 0.0)  # its start-up done
            rows: dict[str, list[list[float]]] = {name: [] for name in configurations}
            for _ in range(3):
                for name, env in configurations.items():
                    out = subprocess.run(
                        [sys.executable, __file__, "--contention-row", "--repeats", str(repeats)],
                        env={**os.environ, **env}, capture_output=True, text=True, check=True,
                    )  # fmt: skip
                    figures = out.stdout.strip().splitlines()[-1]  # past the header
                    rows[name].append([float(v) for v in figures.split()])
            for name, runs in rows.items():
                threads, *figures = (statistics.median(c) for c in zip(*runs, strict=True))
                label = f"{name} ({threads:.0f})"
                rates = " ".join(f"{r:9.0f}" for r in figures[2:])
                print(f"{'running' if busy else 'none':22s} {label:>20s} {figures[0]:9.1f} "
                      f"{figures[1]:13.2f} {rates}")  # fmt: skip
        finally:
            if other is not None:
                other.kill()
                other.wait()


def fit_table(repeats: int) -> None:
    """End-frame fits of a real arm's log sizes (issue 29): a perturbed PUMA over its enlarged
    workspace logged along five surface tasks with 0.03 mm / 0.0034 deg sensors (2,500 and
    10,000 poses) and along one (1,750 poses, as the real log's surface task), the KUKA iiwa 14
    from 200 random poses of its URDF limits, and 1,500 poses of three sessions
    (:func:`~torch_psom.experiments.session_log`); defaults, float64, ``ranges=`` the arm's.
    Each: the median fit time of ``repeats`` (at most 3) fits, the model's mean and largest
    position error against the arm at 300 random joint vectors, and, for 10,000 poses, the peak
    resident memory above the process (in a fresh process, Linux). The load average says
    whether the machine was quiet."""
    puma = load("puma560", "enlarged").perturbed(seed=2)
    iiwa = load("iiwa14")
    rows: list[tuple[str, Robot, torch.Tensor, torch.Tensor, dict[str, object]]] = []
    for count in (2_500, 10_000):
        joints = torch.cat([surface_task(puma, count // 5, seed) for seed in range(5)])
        F = add_sensor_noise(puma.fk(joints), 0.03, math.degrees(0.03 / 500), generator(0))
        rows.append(("PUMA, five surface tasks, 0.03 mm sensors", puma, joints, F, {}))
    joints = surface_task(puma, 1_750, 0)  # as the real log's surface task
    F = add_sensor_noise(puma.fk(joints), 0.03, math.degrees(0.03 / 500), generator(0))
    rows.append(("PUMA, one surface task, 0.03 mm sensors", puma, joints, F, {}))
    joints = iiwa.random_joints(200, generator(0))
    rows.append(("iiwa 14, random, noise-free", iiwa, joints, iiwa.fk(joints), {}))
    joints, F, labels = session_log(puma, 500, task=True)  # the tracker moved 0.3-0.6 m
    rows.append(("PUMA, three sessions, noise-free", puma, joints, F, {"sessions": labels}))
    print(f"{'end-frame fit':42s} {'poses':>6s} {'fit (s)':>8s} {'mean (mm)':>10s} "
          f"{'max (mm)':>9s}")  # fmt: skip
    cpu = torch.device("cpu")
    for name, robot, joints, F, extra in rows:
        fit = partial(CompositeIK.fit, joints, F, ranges=robot.joint_ranges, **extra)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the task logs' amplification, said in README
            model = fit()
            seconds = median_seconds(fit, cpu, min(repeats, 3))
        check = robot.random_joints(300, generator(5))
        error = position_error_mm(robot.fk(check), model.forward_frames(check))
        print(f"{name:42s} {joints.shape[0]:6d} {seconds:8.2f} {error.mean():10.3g} "
              f"{error.max():9.3g}")  # fmt: skip
    out = subprocess.run(
        [sys.executable, __file__, "--fit-memory"], capture_output=True, text=True, check=True
    )
    peak = out.stdout.split()[-1]  # after the "$ argv" line
    print(f"peak resident memory of the 10,000-pose fit, above the process: {peak} MB")
    load1, load5, _ = os.getloadavg()
    print(f"load average {load1:.2f} (1 min) {load5:.2f} (5 min)")


# Arms over the ranges they really turn (issue 28), beside the PUMA over its paper ranges: (label,
# shipped robot, its range set).
WIDE_ARMS = (
    ("UR5, controller limits (+-360 deg every joint)", "ur5", "limits"),
    ("KUKA iiwa 14, URDF limits (7 joints)", "iiwa14", "limits"),
    ("Franka Panda, URDF limits (7 joints)", "panda", "limits"),
    ("Stanford arm, limits (+-170 deg, slide 0.30-1.27 m)", "stanford", "limits"),
    ("PUMA 560, the paper's ranges (115 deg per joint)", "puma560", None),
)
# pytorch-kinematics as issue 28 tuned it: stopped at its first converged retry, 50 iterations.
PK_WIDE = {**PK_CONFIGS["pk early stop"], "max_iterations": 50}


def wide_table(repeats: int) -> None:
    """Solves over the arms' real ranges (issue 28): each arm learned from 200 random end frames
    with its ranges given, 1000 random targets of those ranges solved in one batch (the median
    of ``repeats``, the two taking turns), eager and with the solver's steps compiled
    (``compile_solver(max_batch=0)`` on a copy, its time in the last column), against
    pytorch-kinematics' ``PseudoInverseIK`` tuned (``PK_WIDE``, 10 retries; one timed run after
    a warm-up, as the other tables time it) on the exact arm, the same targets, this run; of
    the compiled-steps solve, the fraction converged, that needed further starts, the mean
    iterations, and how many converged targets the arm's own FK puts more than 1 mm off. Then
    batch 1 on the same arms: 20 targets one by one, cold (the start search included) and
    warm-started 0.01 rad from a solution (pk from the same start, that one only), eager and
    after ``compile_solver()``."""
    cpu = torch.device("cpu")
    print(f"{'arm':50s} {'eager (/s)':>10s} {'steps (/s)':>10s} {'pk (/s)':>8s} "
          f"{'ratios':>11s} {'converged':>10s} {'further':>8s} {'iterations':>10s} "
          f"{'>1 mm':>6s} {'compile (s)':>11s}")  # fmt: skip
    models = []
    for label, name, ranges in WIDE_ARMS:
        arm = load(name, ranges)
        joints = arm.random_joints(200, generator(0))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the fit's notes on the log, not measured here
            model = CompositeIK.fit(
                joints, arm.fk(joints), ranges=arm.joint_ranges, joint_types=arm.joint_types
            )
        truth, targets = draw_targets(arm, 1000, seed=1)
        model.solve(targets[:50])  # one-time costs
        stepped = copy.deepcopy(model)
        start = time.perf_counter()
        stepped.compile_solver(max_batch=0)
        compile_s = time.perf_counter() - start
        eager_s, steps_s = medians_alternating(
            [partial(model.solve, targets), partial(stepped.solve, targets)], cpu, repeats
        )
        eager_rate, steps_rate = 1000 / eager_s, 1000 / steps_s
        result = stepped.solve(targets)
        off = position_error_mm(targets, arm.fk(result.joints))[result.converged] > 1.0
        pk = partial(pseudo_inverse_ik, arm, targets, **PK_WIDE)
        pk()  # its warm-up
        pk_rate = 1000 / median_seconds(pk, cpu, 1)
        print(f"{label:50s} {eager_rate:10.0f} {steps_rate:10.0f} {pk_rate:8.0f} "
              f"{eager_rate / pk_rate:4.2f}/{steps_rate / pk_rate:4.2f}x "
              f"{100 * result.converged.double().mean():9.2f}% "
              f"{100 * result.restarted.double().mean():7.1f}% "
              f"{result.iterations.double().mean():10.1f} {int(off.sum()):6d} "
              f"{compile_s:11.0f}")  # fmt: skip
        models.append((label, arm, model, truth[:20], targets[:20]))
    print(f"\nbatch 1 (ms): {'arm':36s} {'cold':>7s} {'compiled':>8s} {'pk':>7s} {'ratios':>11s}"
          f"  {'warm':>7s} {'compiled':>8s} {'pk':>7s} {'ratios':>11s}  compile (s)")  # fmt: skip
    for label, arm, model, truth, few in models:
        near, warm = _near(truth, seed=2), partial(_warm, model)
        cold_pk = _one_by_one(lambda t, a=arm: pseudo_inverse_ik(a, t[None], **PK_WIDE), few)
        warm_pk = _one_by_one(partial(_warm_pk, arm, PK_WIDE), few, near)
        eager = (_one_by_one(model.solve, few), _one_by_one(warm, few, near))
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # keep_slower's note where a graph is slower
            model.compile_solver(keep_slower=True)
        compile_s = time.perf_counter() - start
        compiled = (_one_by_one(model.solve, few), _one_by_one(warm, few, near))
        cells = []
        for (ours, fast), theirs in zip(zip(eager, compiled, strict=True), (cold_pk, warm_pk),
                                        strict=True):  # fmt: skip
            cells.append(f"{1e3 * ours:7.2f} {1e3 * fast:8.2f} {1e3 * theirs:7.2f} "
                         f"{theirs / ours:4.1f}/{theirs / fast:4.1f}x")  # fmt: skip
        short = label.split(",")[0]  # the arm's name
        print(f"batch 1 (ms): {short:36s} {cells[0]}  {cells[1]}  {compile_s:9.0f}")
    load1, load5, _ = os.getloadavg()
    threads = torch.get_num_threads()
    print(f"threads {threads}, load average {load1:.2f} (1 min) {load5:.2f} (5 min)")


def fit_memory() -> float:
    """The peak resident memory (MB above the process) of the 10,000-pose fit of
    :func:`fit_table`, in this (fresh) process."""
    puma = load("puma560", "enlarged").perturbed(seed=2)
    joints = torch.cat([surface_task(puma, 2_000, seed) for seed in range(5)])
    F = add_sensor_noise(puma.fk(joints), 0.03, math.degrees(0.03 / 500), generator(0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit = partial(CompositeIK.fit, joints, F, ranges=puma.joint_ranges)
        return peak_memory_mb(fit, torch.device("cpu"))[1]


def generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--device", default=None, help="one device; default: the CPU, and CUDA when present"
    )
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--memory", nargs=2, metavar=("METHOD", "Q"), help=argparse.SUPPRESS)
    parser.add_argument("--skip-baselines", action="store_true")
    parser.add_argument(
        "--speed", action="store_true", help="the batch-1 latency tables only (PUMA and iiwa)"
    )
    parser.add_argument(
        "--contention",
        action="store_true",
        help="the table with and without another torch program only",
    )
    parser.add_argument("--contention-row", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--fit", action="store_true", help="the end-frame fit table only")
    parser.add_argument("--fit-memory", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument(
        "--wide", action="store_true", help="solves over real arms' ranges against pk only"
    )
    args = parser.parse_args()
    torch.manual_seed(0)
    if args.memory:
        device = torch.device(args.device or "cpu")
        print(f"{ik_solve_memory(args.memory[0], int(args.memory[1]), device):.0f}")
        return
    names = [args.device] if args.device else ["cpu"] + ["cuda"] * torch.cuda.is_available()

    print(f"$ {' '.join(sys.argv)}")
    if args.contention_row:
        contention_row(args.repeats)
        return
    if args.contention:
        contention_table(args.repeats)
        return
    if args.fit_memory:
        print(f"{fit_memory():.0f}")
        return
    if args.fit:
        fit_table(args.repeats)
        return
    if args.wide:
        wide_table(args.repeats)
        return
    if args.speed:
        speed_table(args.repeats)
        redundant_arm_latency()
        print()
        contention_table(args.repeats)
        return
    for device in map(torch.device, names):
        print(f"torch {torch.__version__}, device {device}, {torch.get_num_threads()} threads")
        print(f"best_match, 10^5 queries x 10^4 nodes, d=12: {best_match_memory(device)}")
        print()
        ik_table(device, args.repeats)
        print()
        if device.type == "cpu":
            speed_table(args.repeats)
            redundant_arm_latency()
            print()
            contention_table(args.repeats)
            print()
            fit_table(args.repeats)
            print()
            wide_table(args.repeats)
            print()
            unreachable_cost(args.repeats)
            print()
        psom_table(device, args.repeats)
        print()
    if not args.skip_baselines:
        baselines()


if __name__ == "__main__":
    main()
