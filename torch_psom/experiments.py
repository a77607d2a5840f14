"""The evaluation protocol of the paper's Tables I and II, shared by scripts and tests.

A robot (``robots/puma560.toml``) is moved through a movement plan, its sensors are simulated,
an IK is learned from those measurements alone, and it is judged on a fixed test set: 1000 joint
vectors drawn uniformly in the joint ranges (seed 0), whose FK are the targets. The error of a
solution is the FK of the returned joints against the target: position in mm, orientation as
the rotation angle in degrees. See ``DESIGN.md``.
"""

from __future__ import annotations

import math
import sys
import time
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

import pytorch_kinematics as pk
import torch
from torch import Tensor
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

from torch_psom.basis import Layout
from torch_psom.ik import ClassicIK, CompositeIK, Errors, IKResult, Stats
from torch_psom.plan import full_grid, paired_grid
from torch_psom.pose import orientation_error_deg, position_error_mm, rotation_matrix
from torch_psom.robot import Robot
from torch_psom.virtual import VirtualSplit, add_sensor_noise

Method = Literal["classic", "composite"]
Result = TypeVar("Result")

TEST_COUNT = 1000
TEST_SEED = 0

# The paper's results (mm, deg): movements -> (position mean, position std, orientation mean).
PAPER_CLASSIC = {64: (476.0, 229.0, 53.0), 729: (46.0, 21.0, 5.8), 4096: (11.0, 17.0, 0.69)}
PAPER_COMPOSITE = {
    8: (377.0, 236.0, 44.0),
    27: (48.0, 42.0, 5.27),
    64: (10.0, 35.0, 0.92),
    125: (3.6, 27.0, 0.29),
    216: (2.1, 8.3, 0.11),
    343: (1.6, 6.4, 0.11),
    512: (0.9, 2.9, 0.11),
}


@dataclass
class Evaluation(Errors):
    """How a learned IK did on a test set.

    Attributes:
        position_mm: ``(N,)`` position errors.
        orientation_deg: ``(N,)`` orientation errors.
        result: the solve's :class:`IKResult`.
        seconds: wall time of the solve.
    """

    position_mm: Tensor
    orientation_deg: Tensor
    result: IKResult
    seconds: float

    @property
    def converged(self) -> float:
        """Fraction of the targets reported converged."""
        return float(self.result.converged.double().mean())

    @property
    def solves_per_second(self) -> float:
        """Targets solved per second of wall time, in one batch."""
        return self.position_mm.shape[0] / self.seconds


def surface_task(robot: Robot, count: int, seed: int) -> Tensor:
    """``count`` joint vectors ``(count, n)`` on a curved 2-D patch of the joint space (a
    factory's surface task, as ``scripts/end_frames.py`` logs them): a centre in the middle half
    of the ranges, moved along ``u``, ``v``, ``u v`` and ``u^2 - v^2`` (each by up to a quarter of
    the span) for ``u, v`` uniform in [-1, 1]; kept inside the ranges, from ``seed``."""
    g = torch.Generator().manual_seed(seed)
    lower, upper = robot.joint_ranges.unbind(-1)
    span = upper - lower
    centre = lower + span * (0.25 + 0.5 * torch.rand(robot.dof, generator=g, dtype=span.dtype))
    a, b, c, d = (span / 4 * (2 * torch.rand(robot.dof, generator=g, dtype=span.dtype) - 1)
                  for _ in range(4))  # fmt: skip
    u, v = (2 * torch.rand(count, 1, generator=g, dtype=span.dtype) - 1 for _ in range(2))
    joints = centre + u * a + v * b + u * v * c + (u.square() - v.square()) * d
    return torch.minimum(torch.maximum(joints, lower), upper)


def moved_frame(mm: float, deg: float, seed: int) -> Tensor:
    """A frame ``(4, 4)`` (float64) ``mm`` from the identity along a random direction, turned
    ``deg`` about a random axis, both from ``seed``."""
    g = torch.Generator().manual_seed(seed)
    axis, direction = torch.randn(2, 3, generator=g, dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = rotation_matrix(math.radians(deg) * axis / axis.norm())
    T[:3, 3] = mm / 1000 * direction / direction.norm()
    return T


# Three setups of a log in sessions, as ``scripts/end_frames.py`` and ``scripts/benchmark.py``
# log them: the tracker moved by 0.3 and 0.6 m, 20 and 35 deg; in the last the tool remounted
# half a turn about a random axis, 50 mm off. Bases ``(3, 4, 4)``, tools ``(3, 4, 4)``.
SESSION_BASES = torch.stack([torch.eye(4, dtype=torch.float64), moved_frame(300, 20, 1),
                             moved_frame(600, 35, 2)])  # fmt: skip
SESSION_TOOLS = torch.stack([torch.eye(4, dtype=torch.float64)] * 2 + [moved_frame(50, 180, 3)])


def session_log(
    robot: Robot, count: int, task: bool, labels: Sequence[int] = (0, 1, 2)
) -> tuple[Tensor, Tensor, Tensor]:
    """A log in the three sessions :data:`SESSION_BASES` and :data:`SESSION_TOOLS`: ``count``
    movements per session (random, seeds 10, 11, 12, or one :func:`surface_task` each, seeds
    0, 1, 2), noise-free, measured in each session's frames: joints ``(3 count, n)``, end
    frames ``(3 count, 4, 4)`` and each movement's label from ``labels`` ``(3 count,)``."""
    joints, frames = [], []
    for s in range(len(labels)):
        q = surface_task(robot, count, s) if task else robot.random_joints(
            count, torch.Generator().manual_seed(10 + s)
        )  # fmt: skip
        joints.append(q)
        frames.append(SESSION_BASES[s] @ robot.fk(q) @ SESSION_TOOLS[s])
    sessions = torch.tensor(list(labels)).repeat_interleave(count)
    return torch.cat(joints), torch.cat(frames), sessions


def draw_targets(
    robot: Robot, count: int = TEST_COUNT, seed: int = TEST_SEED
) -> tuple[Tensor, Tensor]:
    """The test set: joints ``(count, n)`` uniform in the robot's ranges, and their FK
    ``(count, 4, 4)``."""
    joints = robot.random_joints(count, torch.Generator().manual_seed(seed))
    return joints, robot.fk(joints)


def movements(method: Method, robot: Robot, q: int, k: int | None = None) -> int:
    """How many movements a plan of ``q`` nodes per joint needs."""
    return int(max(q**m for m in _part_joints(method, robot, k)))


def feasible(setting: str, q: int) -> bool:
    """Whether ``SETTINGS[setting]`` can be learned from a plan of ``q`` nodes per joint: the
    degree-1 trigonometric basis needs 3 nodes per joint."""
    return setting != "fourier" or q >= 3


def _part_joints(method: Method, robot: Robot, k: int | None) -> list[int]:
    n = robot.dof
    if method == "classic":
        return [n]
    k = n // 2 if k is None else k
    return [k, n - k]


def learn(
    method: Method,
    robot: Robot,
    q: int,
    *,
    k: int | None = None,
    layout: Layout = "uniform",
    position_sigma_mm: float = 0.0,
    rotation_sigma_deg: float = 0.0,
    noise_seed: int = 0,
    **options: Any,
) -> ClassicIK | CompositeIK:
    """Move ``robot`` through the plan for ``method`` with ``q`` nodes per joint, measure it,
    and learn its IK from the measurements alone.

    Args:
        method: ``"classic"`` (full grid, Algorithm 1) or ``"composite"`` (paired grid split at
            ``k``, Algorithm 2).
        robot: the arm being learned (its FK simulates the sensors).
        q: nodes per joint.
        k: the split for ``"composite"``; ``n // 2`` if None (3 for the PUMA).
        layout: ``"uniform"`` (the paper) or ``"chebyshev"`` nodes.
        position_sigma_mm, rotation_sigma_deg: Gaussian sensor noise on every measured frame
            (:func:`torch_psom.virtual.add_sensor_noise`), drawn with ``noise_seed``.
        options: keyword options of ``fit`` (``basis``, ``degree``, ``nodes``, ``local``,
            ``ridge``) and the solve settings (:class:`torch_psom.ik.Settings`).
    """
    generator = torch.Generator().manual_seed(noise_seed)
    noise = {"position_sigma_mm": position_sigma_mm, "rotation_sigma_deg": rotation_sigma_deg}
    if method == "classic":
        joints = full_grid(robot.joint_ranges, q, layout)
        end = robot.fk(joints)
        if position_sigma_mm > 0 or rotation_sigma_deg > 0:
            end = add_sensor_noise(end, position_sigma_mm, rotation_sigma_deg, generator)
        return ClassicIK.fit(joints, end, joint_types=robot.joint_types, **options)
    k = robot.dof // 2 if k is None else k
    joints = paired_grid(robot.joint_ranges, q, k, layout)
    end, mid = VirtualSplit(robot, k).measure(joints, **noise, generator=generator)
    return CompositeIK.fit(joints, end, mid, k, joint_types=robot.joint_types, **options)


def evaluate(
    model: ClassicIK | CompositeIK,
    robot: Robot,
    targets: tuple[Tensor, Tensor] | None = None,
) -> Evaluation:
    """Solve the test set (:func:`draw_targets` unless given) and judge it with the true FK."""
    _, frames = draw_targets(robot) if targets is None else targets
    start = time.perf_counter()
    result = model.solve(frames)
    seconds = time.perf_counter() - start
    reached = robot.fk(result.joints)
    return Evaluation(
        position_error_mm(frames, reached), orientation_error_deg(frames, reached), result, seconds
    )


# The settings the tables are run with: keyword arguments of learn(). "fourier" is what the
# default fit chooses for a rigid arm whenever it has enough movements (3^joints per PSOM).
SETTINGS: dict[str, dict[str, Any]] = {
    "fourier": {"basis": "fourier", "degree": 1},  # least squares, degree-1 trigonometric
    "lagrange": {"basis": "lagrange"},  # interpolation over the whole grid
    "paper": {"local": 4, "starts": 1, "position_weight": 1.0},  # LPSOM, one start, metres
}
# Nodes per joint of the paper's rows: Table I (classic, 6 joints), Table II (composite, k = 3).
TABLE_I_Q = (2, 3, 4, 5)  # 64, 729, 4096, 15625 movements
TABLE_II_Q = (2, 3, 4, 5, 6, 7, 8)  # 8 ... 512 movements


@dataclass
class Row:
    """One row of a reproduced table.

    Attributes:
        method: ``"classic"`` or ``"composite"``.
        workspace: the robot's joint-range name (``"paper"``, ``"enlarged"``).
        setting: a key of :data:`SETTINGS`.
        movements: movements learned from.
        position, orientation: error statistics (mm, degrees).
        converged: fraction of targets reported converged.
        solves_per_second: of the test set, in one batch.
        paper: the paper's ``(position mean, position std, orientation mean)``, if it has the row.
    """

    method: Method
    workspace: str
    setting: str
    movements: int
    position: Stats
    orientation: Stats
    converged: float
    solves_per_second: float
    paper: tuple[float, float, float] | None


def table_row(
    method: Method,
    robot: Robot,
    q: int,
    workspace: str,
    setting: str,
    targets: tuple[Tensor, Tensor],
    layout: Layout = "uniform",
    local: int | None = None,
) -> Row:
    """Learn ``robot`` with ``method`` at ``q`` nodes per joint under ``SETTINGS[setting]``
    (``local`` overrides its LPSOM size when given) and judge it on ``targets``."""
    options = dict(SETTINGS[setting])
    if local is not None:
        options["local"] = local
    model = learn(method, robot, q, layout=layout, **options)
    evaluation = evaluate(model, robot, targets)
    count = movements(method, robot, q)
    paper = (PAPER_CLASSIC if method == "classic" else PAPER_COMPOSITE).get(count)
    return Row(
        method,
        workspace,
        setting,
        count,
        evaluation.position,
        evaluation.orientation,
        evaluation.converged,
        evaluation.solves_per_second,
        paper if workspace == "paper" else None,
    )


def markdown_table(rows: list[Row]) -> str:
    """Rows as a Markdown table: statistics of position (mm) and orientation (deg), converged,
    and the paper's means beside ours."""
    head = (
        "| movements | setting | pos mean | pos std | pos median | pos p95 | pos max "
        "| ori mean | ori std | ori median | ori p95 | ori max | converged | paper pos mean "
        "| paper ori mean |\n|" + "---:|" * 15
    )
    lines = [head.replace("|---:|---:|", "|---:|:---|", 1)]
    for r in rows:
        p, o = r.position, r.orientation
        paper = ("", "") if r.paper is None else (f"{r.paper[0]:g}", f"{r.paper[2]:g}")
        lines.append(
            f"| {r.movements} | {r.setting} | {p.mean:.3g} | {p.std:.3g} | {p.median:.3g} "
            f"| {p.p95:.3g} | {p.max:.3g} | {o.mean:.3g} | {o.std:.3g} | {o.median:.3g} "
            f"| {o.p95:.3g} | {o.max:.3g} | {100 * r.converged:.1f} % | {paper[0]} | {paper[1]} |"
        )
    return "\n".join(lines) + "\n"


def pseudo_inverse_ik(
    model: Robot, targets: Tensor, *, retries: int | None = 10, seed: int = 0, **options: Any
) -> Tensor:
    """pytorch-kinematics' numerical IK (``PseudoInverseIK``) on ``model``: the best of
    ``retries`` random restarts inside the joint ranges (or of ``retry_configs=`` given in
    ``options``); ``options`` are its other keyword arguments, its defaults otherwise
    (tolerances 1 mm and 0.01 rad, 50 iterations, every restart run to its end or until it
    stops improving). ``targets: (N, 4, 4)`` -> joints ``(N, n)``. The restarts are drawn with
    ``seed`` without touching the caller's global generators (CPU and CUDA)."""
    with torch.random.fork_rng(devices=range(torch.cuda.device_count())):
        torch.manual_seed(seed)  # pytorch-kinematics draws its restarts from the global one
        solver = pk.PseudoInverseIK(
            model.chain, num_retries=retries, joint_limits=model.joint_ranges, **options
        )
        solution = solver.solve(pk.Transform3d(matrix=targets))
    best = (solution.err_pos + solution.err_rot).argmin(-1)  # (N,)
    return solution.solutions[torch.arange(targets.shape[0]), best]


def write_report(
    path: Path, script: str, argv: list[str] | None, title: str, intro: str, body: str
) -> str:
    """Write a script's results page to ``path`` (a title, the command that wrote it and what
    it measured, then ``body``) and return its text. ``argv``: the script's arguments as its
    ``main`` got them (None: the command line's)."""
    arguments = sys.argv[1:] if argv is None else argv
    command = " ".join(["python", f"scripts/{script}.py", *arguments])
    text = f"# {title}\n\n`{command}`: {intro}\n\n{body.rstrip()}\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return text


def resident_mb() -> float:
    """This process's resident memory (Linux's VmRSS), in MB."""
    return _status_mb("VmRSS")


def peak_memory_mb(fn: Callable[[], Result], device: torch.device) -> tuple[Result, float]:
    """``fn()`` and the peak memory it adds, in MB: the CUDA allocator's peak on a GPU, or on the
    CPU the resident peak (Linux's VmHWM, reset just before) above the resident size before:
    what the process is seen to take, the C allocator's retention included (it moves by
    hundreds of MB between identical calls; :func:`peak_tensor_mb` is the working set)."""
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
        allocated = torch.cuda.memory_allocated()
        out = fn()
        return out, (torch.cuda.max_memory_allocated() - allocated) / 2**20
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # reset VmHWM to the current resident size
    resident = resident_mb()
    out = fn()
    return out, _status_mb("VmHWM") - resident


class _TensorBytes(TorchDispatchMode):
    """Counts the bytes of the storages the operations it sees create while their tensors
    live (storages that existed before, and views of them, are not counted)."""

    def __init__(self) -> None:
        super().__init__()
        self.holders: dict[int, int] = {}  # storage pointer -> tensors of it alive
        self.outside: set[int] = set()
        self.live = self.peak = 0

    def __torch_dispatch__(
        self, func: Any, types: Any, args: tuple[Any, ...] = (), kwargs: Any = None
    ) -> Any:
        for t in tree_leaves((args, kwargs)):
            if isinstance(t, Tensor) and self._key(t) not in self.holders:
                self.outside.add(self._key(t))
        out = func(*args, **(kwargs or {}))
        for t in tree_leaves(out):
            if isinstance(t, Tensor) and self._key(t) not in self.outside:
                self._hold(t)
        return out

    @staticmethod
    def _key(t: Tensor) -> int:
        return t.untyped_storage().data_ptr()

    def _hold(self, t: Tensor) -> None:
        key, size = self._key(t), t.untyped_storage().nbytes()
        if key not in self.holders:
            self.holders[key] = 0
            self.live += size
            self.peak = max(self.peak, self.live)
        self.holders[key] += 1
        weakref.finalize(t, self._release, key, size)

    def _release(self, key: int, size: int) -> None:
        self.holders[key] -= 1
        if not self.holders[key]:
            del self.holders[key]
            self.live -= size


def peak_tensor_mb(fn: Callable[[], Result]) -> tuple[Result, float]:
    """``fn()`` and the peak of the tensor memory it allocates, in MB, on any device: the
    bytes of the tensors its operations create that are alive at once (its working set; no
    allocator's caching or retention, so the same on every run)."""
    counter = _TensorBytes()
    with counter:
        out = fn()
    return out, counter.peak / 2**20


def _status_mb(key: str) -> float:
    """A memory figure of this process from /proc/self/status (kB there), in MB."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(key)) / 1024
