"""Inverse kinematics learned from measured movements: Algorithms 1 and 2 of the paper.

:class:`ClassicIK` (Algorithm 1) is one PSOM over all ``n`` joints that maps them to the end pose
``F``. :class:`CompositeIK` (Algorithm 2) cuts the arm at points ``I_1 ... I_c`` of links
``k_1 < ... < k_c`` into ``c + 1`` virtual robots: the first maps joints ``1..k_1`` to ``F_I1``,
each middle one joints ``k_j+1..k_(j+1)`` to ``F_Ij^-1 F_I(j+1)``, the last joints ``k_c+1..n`` to
``F^-1 F_Ic``. A target ``T`` is reached where ``N_1 ... N_c = T N_(c+1)`` (Eq. 4; ``c = 1`` is the
paper's ``NA = T NB``): the solve moves the last PSOM's poses by ``T``, starts at the closest pair
of stored poses and minimises the residual over all joints at once. The classic solve is the
same with nothing on the right: ``N_1 = T``.

Both fit from raw measurements by least squares (:mod:`torch_psom.fit`), choosing their basis
from the data unless told; solve batches of targets of any leading shape on any device in
bounded memory; restart the targets a first start leaves in a false minimum; flag the targets
they cannot reach; measure themselves on held-out movements (:meth:`~_LearnedIK.validate`);
fold new movements in (:meth:`~_LearnedIK.update`); and log to TensorBoard.

What ``converged`` means: the model reaches the target, as far as its own rigidity allows. How
far the model is from the real arm is what :meth:`~_LearnedIK.validate` measures.
"""

from __future__ import annotations

import inspect
import itertools
import math
import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Any, NamedTuple, TypedDict

import torch
from torch import Tensor, nn
from typing_extensions import Self, Unpack

from torch_psom import io
from torch_psom._batch import flatten_batch, unflatten_batch
from torch_psom._checks import (
    check_cuts,
    check_frames,
    check_like,
    check_positive_int,
    check_tensor,
    frame_faults,
)
from torch_psom.basis import basis_from_config
from torch_psom.fit import Axis, FitReport, fit_psom, fold, refit
from torch_psom.grid import grid_points
from torch_psom.logs import SolveLog, write_solve
from torch_psom.pairs import PairIndex
from torch_psom.pose import (
    POSE_DIM,
    compose_vectors,
    frame_errors,
    frame_to_vector,
    invert_frames,
    pose_frames,
    pose_vectors,
    rotate_vectors,
    vector_to_frame,
)
from torch_psom.psom import PSOM
from torch_psom.solve import (
    Iterate,
    LMResult,
    ResidualFn,
    Rules,
    Status,
    default_tolerances,
    finished,
    levenberg_marquardt,
    lm_start,
    lm_step,
    multistart,
    rounding_floor,
)

# Targets solved together. Memory grows with the chunk, not the batch (about 7 kB per target
# for CompositeIK at 512 movements and 18 kB for ClassicIK at 4096), so at most ~300 MB.
_SOLVE_CHUNK = 2**14
# Solver iterations given to a target the start search proves out of reach: enough to return
# the closest solution near the closest pair of stored poses.
_UNREACHABLE_ITERATIONS = 10
# A target is out of reach when its closest pair of stored poses is farther apart than this
# many times the distance within which the stored poses cover the model's reach.
_COVER_SAFETY = 1.25
# A further start stops once a step lowers its cost by less than this fraction: converging to
# a solution gains far more per step, while near a minimum of nonzero cost (a false minimum, a
# target out of reach) the progress is that slow; reached() then judges where it stopped.
_SLOW = 1e-2
# ... when its residual is this many times above what the model's non-rigidity explains.
_FAR = 100.0
# The solver stops within a few times the residual of its rounding floor: so many of those
# count as reached.
_ROUNDING = 32.0
# The solver's first damping (relative to diag(J^T J)) from the closest pairs, and from a
# warm start, which is near its solution.
_COLD_DAMPING = 1e-3
_WARM_DAMPING = 1e-8
# Iterations of the compiled solve's first start (see compile_solver).
_COMPILED_ITERATIONS = 8
# A compiled first start settles a target only this far inside the restart tolerance: compiled
# and eager rounding differ near it, and the eager solve decides the targets at the threshold.
_SETTLE_MARGIN = 1e-6
# Any residual this small is close enough (see reached()).
_CLOSE_ENOUGH = 1e-6
# Further starts are picked among this many times as many closest pairs (see _diverse).
_SPREAD = 4
# Joint values this far outside the learned ranges (relative to the span) are refused.
_RANGE_SLACK = 1e-9
# Targets whose further starts are picked at once (their (r, K, K) comparisons: 16 MB each).
_DIVERSE_ROWS = 1024
# How many context values a model keeps its fixed-context models for.
_KEPT_CONTEXTS = 16


class IKStatus(IntEnum):
    """Why a target's solve ended (``IKResult.status`` holds these as ``long``)."""

    CONVERGED = 0  # the model reaches the target (residual within IKResult.tolerance)
    STALLED = 1  # a stationary point above the tolerance that no further start escaped
    ITERATION_LIMIT = 2  # the best start ran out of iterations above the tolerance
    UNREACHABLE = 3  # out of the model's reach: proven by the start search's bound
    OUT_OF_RANGE = 4  # the closest solution found presses on the learned ranges: the target
    # needs joints outside them, or (rarely) lies in a basin no start reached


@dataclass
class IKResult:
    """Solutions for targets of leading shape ``(...)``.

    Attributes:
        joints: ``(..., n)`` joint values (radians; metres for prismatic joints), inside the
            learned ranges.
        converged: ``(...)`` bool: the learned model reaches the target, its residual within
            ``tolerance``. It says nothing of how far the model is from the real arm: that is
            :meth:`~_LearnedIK.validate`'s measure.
        status: ``(...)`` long, an :class:`IKStatus` per target.
        position_mm: ``(...)`` distance between the model's end frame at ``joints`` and the
            target (mm), as pytorch-kinematics' ``err_pos``.
        orientation_deg: ``(...)`` rotation angle between them (degrees), as its ``err_rot``.
        residual: ``(...)`` weighted pose-vector distance left, ``sqrt(sum p_j r_j^2)`` (metres
            for position, unitless rotation entries).
        tolerance: ``(...)`` the residual below which ``converged`` is True for each target.
        iterations: ``(...)`` long, solver iterations used, summed over the starts tried
            (and, for a target whose compiled first start (:meth:`~_LearnedIK.compile_solver`)
            ran out of its fixed count, that start's too: the eager solve starts it again).
        restarted: ``(...)`` bool: the first start left the target unreached and further
            starts were tried.
    """

    joints: Tensor
    converged: Tensor
    status: Tensor
    position_mm: Tensor
    orientation_deg: Tensor
    residual: Tensor
    tolerance: Tensor
    iterations: Tensor
    restarted: Tensor


@dataclass
class Stats:
    """Summary of errors ``(N,)``: mean, standard deviation, median, 95th percentile, max."""

    mean: float
    std: float
    median: float
    p95: float
    max: float

    @classmethod
    def of(cls, values: Tensor) -> Stats:
        """The statistics of ``values: (N,)``."""
        v = values.double().cpu()
        return cls(
            mean=float(v.mean()),
            std=float(v.std()) if v.numel() > 1 else 0.0,
            median=float(v.median()),
            p95=float(torch.quantile(v, 0.95)),
            max=float(v.max()),
        )

    def __str__(self) -> str:
        return (
            f"mean {self.mean:.3g}, std {self.std:.3g}, median {self.median:.3g}, "
            f"p95 {self.p95:.3g}, max {self.max:.3g}"
        )


class Errors:
    """Per-movement or per-target errors, ``position_mm (N,)`` and ``orientation_deg (N,)``,
    and their :class:`Stats` (a base of :class:`Validation` and of the experiments'
    evaluations)."""

    position_mm: Tensor
    orientation_deg: Tensor

    @property
    def position(self) -> Stats:
        """Statistics of the position errors (mm)."""
        return Stats.of(self.position_mm)

    @property
    def orientation(self) -> Stats:
        """Statistics of the orientation errors (degrees)."""
        return Stats.of(self.orientation_deg)


@dataclass
class Validation(Errors):
    """The learned forward map against measured movements (:meth:`_LearnedIK.validate`).

    Attributes:
        position_mm: ``(M,)`` distance between the model's end frame and the measured ``F``.
        orientation_deg: ``(M,)`` rotation angle between them.
        parts: per virtual robot, ``(position_mm (M,), orientation_deg (M,))`` of its output
            against the measured one, when the frames ``F_I`` were given; else empty.
    """

    position_mm: Tensor
    orientation_deg: Tensor
    parts: list[tuple[Tensor, Tensor]]

    def summary(self) -> str:
        """The statistics as text, one line each."""
        lines = [
            f"{self.position_mm.shape[0]} movements, end frame: position (mm) {self.position}",
            f"{'':>{len(str(self.position_mm.shape[0])) + 22}}orientation (deg) {self.orientation}",
        ]
        for j, (p, o) in enumerate(self.parts):
            lines.append(
                f"virtual robot {j + 1}: position (mm) mean {p.mean():.3g}, max {p.max():.3g}; "
                f"orientation (deg) mean {o.mean():.3g}, max {o.max():.3g}"
            )
        return "\n".join(lines)


class Settings(TypedDict, total=False):
    """Solve settings shared by :class:`ClassicIK` and :class:`CompositeIK`.

    Keys:
        position_weight: weight of the position components (metres) against the six rotation
            entries. 1 balances them (Section III); the default 4 favours position where the
            model cannot match both: at 64-4096 PUMA movements it halves the largest position
            error for 3 % more orientation error, and it changes nothing at 512.
        starts: starting pairs a target may use; the extra ones only for targets the best one
            leaves unreached. Default 32 (the enlarged workspace needs more than 8); 1 is the
            paper's setting.
        max_iterations: solver iterations per start. Default 100.
        residual_tolerance: a fixed residual below which a target counts as reached. Default
            None: per target, the residual the model's own non-rigidity explains (see
            :meth:`_LearnedIK.reached`).
    """

    position_weight: float
    starts: int
    max_iterations: int
    residual_tolerance: float | None


@dataclass
class _Problem:
    """The start search of one chunk of targets.

    Attributes:
        starts: ``(rows, count) -> (joints (r, count', n), distance (r, count'))``: starting
            joints from the closest pairs, best first, and each pair's distance.
        closest: ``(rows) -> (r,)`` squared distance of each target's closest pair.
    """

    starts: Callable[[Tensor, int], tuple[Tensor, Tensor]]
    closest: Callable[[Tensor], Tensor]


class _Constants(NamedTuple):
    """What a solve reads of the model: per PSOM itself, its joints and a contiguous copy of its
    pose weights; the square roots of the pose components' weights ``(9,)``; the learned ranges
    ``lower, upper (n,)``."""

    parts: list[tuple[PSOM, slice, Tensor]]
    root_p: Tensor
    lower: Tensor
    upper: Tensor


class _Verdict(NamedTuple):
    """How a chunk's solve ended, per target (``(b,)`` each): the :class:`IKResult` fields it
    judges, and whether the target counts as reached for the restart decision (``settled``:
    judged with the solve's tighter slack, ``_SETTLE_MARGIN`` inside it)."""

    converged: Tensor
    status: Tensor
    position_mm: Tensor
    orientation_deg: Tensor
    residual: Tensor
    tolerance: Tensor
    settled: Tensor


class _CompiledSolve:
    """Small batches through graphs compiled by ``torch.compile`` (see
    :meth:`_LearnedIK.compile_solver`): the target checks, the first start's ``iterations``
    solver iterations at a fixed count (an iteration leaves a stopped target as it is; with a
    posture, of each of its two solves) and the verdict, then one host sync; batches are padded
    to a power of two so that few graphs serve every size."""

    def __init__(self, max_batch: int, iterations: int) -> None:
        self.max_batch = max_batch
        self.iterations = iterations
        # Compiled on first use, one per device (CPU kernels go through a C++ wrapper) and
        # with and without a posture, each with its own recompile budget.
        self._graphs: dict[tuple[torch.device, bool], Callable[..., tuple[Tensor, ...]]] = {}

    @property
    def sizes(self) -> list[int]:
        """The batch sizes compiled: 1, 2, 4, ... up to ``max_batch`` padded."""
        return [1 << i for i in range((self.max_batch - 1).bit_length() + 1)]

    def solve(
        self,
        model: _LearnedIK,
        targets: Tensor,
        initial: Tensor | None,
        posture: tuple[Tensor, float] | None,
    ) -> tuple[Tensor, ...] | None:
        """The fields of :class:`IKResult` for ``targets (b, 4, 4)`` (checked in the graph)
        from ``initial (b, n)`` or the closest pairs, toward ``posture = (joints (b, n),
        weight)`` if given: the first start compiled, then the eager multistart for the
        targets it leaves unsettled; None if the compiled graph failed (the model then solves
        eagerly)."""
        b = targets.shape[0]
        reachable = None
        if initial is None:  # the start search stays eager: its chunked top-k does not compile
            everyone = torch.arange(b, device=targets.device)
            points, distance = model._problem(targets).starts(everyone, 1)
            x0, reachable = points[:, 0], distance[:, 0] <= _COVER_SAFETY * model._cover()
            damping = _COLD_DAMPING
        else:
            x0, damping = initial, _WARM_DAMPING
        pad = (1 << (b - 1).bit_length()) - b  # to the next power of two

        def padded(t: Tensor) -> Tensor:
            """Contiguous, so that the graph's guards on strides hold for any caller's layout."""
            return torch.cat([t, t[:1].expand(pad, *t.shape[1:])]) if pad else t.contiguous()

        leaning: tuple[Tensor, ...] = ()
        if posture is not None:  # a copy: a posture is often the start too, and an input
            # aliasing another compiles a graph of its own; the weight's root rounded as the
            # eager solve's
            leaning = (padded(posture[0]).clone(), targets.new_tensor(math.sqrt(posture[1])))
        key = (targets.device, posture is not None)
        try:
            if key not in self._graphs:
                self._graphs[key] = _compile(model, self, targets.device)
            out = self._graphs[key](
                padded(x0),
                padded(targets),
                targets.new_tensor(damping),
                model._constants(),
                targets.new_tensor(model.reach_defect()),
                *leaning,
            )
        except Exception as error:  # no compiler toolchain, a backend without support, ...
            text = str(error).strip()
            warnings.warn(
                f"compile_solver: the compiled solve failed ({type(error).__name__}: "
                f"{text.splitlines()[0] if text else ''}); this model solves eagerly from now on",
                RuntimeWarning,
                stacklevel=3,
            )
            model._compiled = None
            return None
        x, *verdict, iterations, settled, valid, cost, grad_norm, status = (t[:b] for t in out)
        if reachable is not None:  # proven out of reach: the eager solve's short solve
            settled = settled & reachable
        all_valid, all_settled = torch.stack([valid.all(), settled.all()]).tolist()  # one sync
        if not all_valid:
            check_frames("targets", targets)  # raises, naming the first bad frame
        restarted = torch.zeros(b, dtype=torch.bool, device=x.device)
        fields = [x, *verdict, iterations, restarted]
        if all_settled:
            return tuple(fields)
        # The others as the eager solve does them: where the first start has stopped, its
        # further starts; else (still running, or proven out of reach) the whole eager solve,
        # whose iterations then add to the compiled start's.
        stopped = status != int(Status.RUNNING)
        if reachable is not None:
            stopped = stopped & reachable
        for rows, first in (
            (~settled & stopped, LMResult(x, cost, grad_norm, iterations, status)),
            (~settled & ~stopped, None),
        ):
            rest = torch.nonzero(rows).squeeze(1)
            if rest.numel() == 0:
                continue
            eager = model._solve_chunk(
                targets[rest],
                None,
                None if initial is None else initial[rest],
                None if posture is None else (posture[0][rest], posture[1]),
                None if first is None else first.rows(rest),
            )
            spent = eager[-2] + (iterations[rest] if first is None else 0)
            fields = [f.index_put((rest,), e) for f, e in zip(fields, eager, strict=True)]
            fields[-2] = fields[-2].index_put((rest,), spent)
        return tuple(fields)


def _compile(
    model: _LearnedIK,
    compiled: _CompiledSolve,
    device: torch.device,
    backend: str | Callable[..., Any] = "inductor",
) -> Callable[..., tuple[Tensor, ...]]:
    """``torch.compile`` of ``model``'s solve block for ``device``, with its own recompile
    budget where torch has one (2.13): a graph per batch size and dtype (with a posture or
    without: each its own ``_compile``), whatever else this process compiles."""
    options: dict[str, Any] = {}
    if backend == "inductor":
        options["options"] = {"cpp_wrapper": device.type == "cpu"}
    if "isolate_recompiles" in inspect.signature(torch.compile).parameters:
        options.update(isolate_recompiles=True, recompile_limit=4 * len(compiled.sizes))
    return torch.compile(
        model._block(compiled.iterations), fullgraph=True, dynamic=False, backend=backend,
        **options,
    )  # fmt: skip


class _LearnedIK(nn.Module):
    """What both algorithms share: the PSOMs of the virtual robots, settings, the fit's
    reports and factors, chunked multistart solving, validation, online updates, saving.

    Args:
        psoms: the PSOMs in joint order; with ``right=True`` the last one is on the right-hand
            side of the relation (moved by the target).
        reports: the fit's :class:`~torch_psom.fit.FitReport` per PSOM, or None.
        factors: the fit's triangular factor per PSOM (for :meth:`update`), or None.
        joint_types: ``"revolute"`` or ``"prismatic"`` per joint (all revolute if None).
        contexts: ``p``, how many of every PSOM's last axes are context inputs (payload,
            temperature, ...) rather than joints; they share one domain across the PSOMs.
        settings: see :class:`Settings`.
    """

    _right = False  # whether the last PSOM is on the right of the relation (CompositeIK)

    def __init__(
        self,
        psoms: Sequence[PSOM],
        *,
        reports: Sequence[FitReport] | None = None,
        factors: Sequence[Tensor] | None = None,
        joint_types: Sequence[str] | None = None,
        contexts: int = 0,
        **settings: Unpack[Settings],
    ) -> None:
        super().__init__()
        unknown = sorted(set(settings) - set(Settings.__annotations__))
        if unknown:
            raise TypeError(
                f"unexpected setting(s) {', '.join(unknown)}; the settings are "
                f"{', '.join(Settings.__annotations__)}"
            )
        weight = settings.get("position_weight", 4.0)
        if not isinstance(weight, (int, float)) or not weight > 0:
            raise ValueError(f"position_weight: expected a positive number, got {weight!r}")
        self.position_weight = float(weight)
        self.starts = check_positive_int("starts", settings.get("starts", 32))
        self.max_iterations = check_positive_int(
            "max_iterations", settings.get("max_iterations", 100)
        )
        tolerance = settings.get("residual_tolerance")
        if tolerance is not None and not (isinstance(tolerance, (int, float)) and tolerance > 0):
            raise ValueError(
                f"residual_tolerance: expected a positive number or None, got {tolerance!r}"
            )
        self._given_tolerance = tolerance
        self.parts = nn.ModuleList(psoms)
        ref = psoms[0].weights
        for j, f in enumerate(factors or [ref.new_zeros(0, 0)] * len(psoms)):
            self.register_buffer(f"factor_{j}", f.detach().clone().to(ref))
        self.reports = list(reports) if reports is not None else []
        if isinstance(contexts, bool) or not isinstance(contexts, int) or contexts < 0:
            raise ValueError(f"contexts: expected an int >= 0, got {contexts!r}")
        if any(p.dim <= contexts for p in psoms):
            raise ValueError(
                f"contexts: every PSOM needs joint axes besides its {contexts} context axes, got "
                f"PSOMs of {[p.dim for p in psoms]} axes"
            )
        self.contexts = contexts
        if contexts:
            domain = torch.stack(psoms[0].bounds(), -1)[-contexts:]
            for j, p in enumerate(psoms[1:], start=1):
                if not torch.equal(torch.stack(p.bounds(), -1)[-contexts:], domain):
                    raise ValueError(
                        f"psoms[{j}]: expected the context axes' domain {domain.tolist()} of "
                        "psoms[0]"
                    )
        n = sum(p.dim - contexts for p in psoms)
        self.joint_types = list(joint_types) if joint_types is not None else ["revolute"] * n
        if len(self.joint_types) != n:
            raise ValueError(f"joint_types: expected {n}, got {len(self.joint_types)}")
        self._cache: dict[str, tuple[tuple[object, ...], Any]] = {}
        self._compiled: _CompiledSolve | None = None

    @property
    def psoms(self) -> tuple[PSOM, ...]:
        """The PSOMs of the model, in joint order."""
        return tuple(self.parts)  # type: ignore[arg-type]

    @property
    def dof(self) -> int:
        """``n``, the number of joints."""
        return len(self.joint_types)

    @property
    def context_ranges(self) -> Tensor:
        """``(p, 2)`` the learned range of each context input (``(0, 2)`` without context)."""
        return torch.stack(self.psoms[0].bounds(), -1)[self.psoms[0].dim - self.contexts :]

    @property
    def joint_ranges(self) -> Tensor:
        """``(n, 2)`` the learned ranges (radians; metres for prismatic joints)."""
        lower, upper = self._bounds()
        return torch.stack([lower, upper], -1)

    def _columns(self) -> list[slice]:
        """The joints of each PSOM."""
        out, start = [], 0
        for p in self.psoms:
            out.append(slice(start, start + p.dim - self.contexts))
            start += p.dim - self.contexts
        return out

    def _bounds(self) -> tuple[Tensor, Tensor]:
        """The joints' learned ranges, ``(lower (n,), upper (n,))``."""
        return self._cached("bounds", self._compute_bounds)

    def _compute_bounds(self) -> tuple[Tensor, Tensor]:
        bounds = [[b[: p.dim - self.contexts] for b in p.bounds()] for p in self.psoms]
        return torch.cat([b[0] for b in bounds]), torch.cat([b[1] for b in bounds])

    def _cached(self, name: str, compute: Callable[[], Any]) -> Any:
        """``compute()``, kept until the weights change (in place, by ``load_state_dict``,
        ``.to()`` or :meth:`update`) or a setting does."""
        key = (
            tuple((p.weights.data_ptr(), p.weights._version, p.weights.device) for p in self.psoms),
            tuple(self._settings().values()),
        )
        if name not in self._cache or self._cache[name][0] != key:
            self._cache[name] = (key, compute())
        return self._cache[name][1]

    def _root_p(self) -> Tensor:
        """``(9,)`` square roots of the pose components' weights."""
        ref = self.psoms[0].weights
        root_p = torch.ones(POSE_DIM, dtype=ref.dtype, device=ref.device)
        root_p[:3] = self.position_weight**0.5
        return root_p

    # ------------------------------------------------------------------ convergence
    def reach_defect(self) -> float:
        """How far the model's reach may differ from the arm's, summed over the PSOMs: the
        larger of an eighth of the largest ``|G - I|`` of a PSOM's rotation columns at the
        centres of its anchor cells (0.005 at 64 PUMA movements on a Lagrange grid, 3e-7 at
        512) and its fit's error estimate (:attr:`~torch_psom.fit.FitReport.error_estimate`:
        rounding for a trigonometric fit of a rigid arm, a quarter of the sensor noise at 512
        noisy movements). See :meth:`reached`."""
        return float(self._cached("defect", self._compute_defect))

    def _compute_defect(self) -> float:
        estimates = [r.error_estimate for r in self.reports] or [0.0] * len(self.psoms)
        return sum(
            max(_orthonormality_defect(p) / 8, e)
            for p, e in zip(self.psoms, estimates, strict=True)
        )

    def reached(
        self,
        left: Tensor,
        right: Tensor,
        residual: Tensor,
        defect: float | Tensor,
        rounding: Tensor,
        slack: float = 4.0,
    ) -> tuple[Tensor, Tensor]:
        """Whether residuals ``(r,)`` between pose vectors ``left, right: (r, 9)`` mean the
        target is reached, and the tolerance they were judged with: ``(r,)`` bool, ``(r,)``.

        The interpolated rotation columns are not exactly orthonormal, and no joint values can
        remove the part of the residual that a rigid motion cannot: for small defects it is
        ``||G_l - G_r||_F / 2``, with ``G = [y z]^T [y z]`` the columns' Gram matrices. At true
        solutions the residual is that value, except near singularities of the arm, where the
        model's reach folds a little differently from the arm's and a target can lie just
        outside it, by about the model's error (``defect``, :meth:`reach_defect`). False minima
        and unreachable targets leave many times more. The solver cannot resolve a residual
        below a few times its rounding (``rounding (r,)``, the residual of the cost floor
        :func:`~torch_psom.solve.rounding_floor`: ``32 eps`` times the size of the values
        compared). And a residual of ``1e-6`` (0.5 micrometre in position at the default
        weight, 6e-5 degrees) is reached whatever the model: a target on the edge of the reach,
        where the arm is singular (stretched out), is only approached slowly. A target is
        reached when

            residual <= max(slack / 2 * (||G_l - G_r||_F + defect) + 32 rounding, 1e-6),

        or below ``residual_tolerance``, if that is set. Solves restart targets above
        ``slack=2`` and report those above ``slack=4`` unconverged.
        """
        if self._given_tolerance is not None:
            tolerance = torch.full_like(residual, self._given_tolerance)
        else:
            cols_l = left[:, 3:9].unflatten(-1, (2, 3))
            cols_r = right[:, 3:9].unflatten(-1, (2, 3))
            mismatch = (cols_l @ cols_l.mT - cols_r @ cols_r.mT).flatten(1).norm(dim=-1)
            model = slack / 2 * (mismatch + defect) + _ROUNDING * rounding
            tolerance = model.clamp_min(_CLOSE_ENOUGH)
        return residual <= tolerance, tolerance

    def _cover(self) -> float:
        """How close the stored poses (anchors) come to every pose of the model's reach, on
        each side of the relation, summed: the largest distance from the model's pose at the
        centre of an anchor cell to the nearest anchor's, in the solve's metric."""
        return float(self._cached("cover", self._compute_cover))

    def _compute_cover(self) -> float:
        root_p = self._root_p()
        sides = [self.psoms[:-1], self.psoms[-1:]] if self._right else [self.psoms]
        total = 0.0
        for parts in sides:
            centres = [_cell_centres(p) for p in parts]
            anchors = _composed_vectors(parts, [p.anchor_points() for p in parts]) * root_p
            samples = _composed_vectors(parts, centres) * root_p
            distance = torch.cdist(samples, anchors).amin(-1)  # (S,)
            total += float(distance.max())
        return total

    # ------------------------------------------------------------------ solving
    def solve(
        self,
        targets: Tensor,
        writer: Any = None,
        *,
        initial: Tensor | None = None,
        posture: Tensor | None = None,
        posture_weight: float = 1e-3,
        context: float | Tensor | None = None,
        fk: Callable[[Tensor], Tensor] | None = None,
        tag: str = "solve",
        global_step: int = 0,
        trace: bool = False,
    ) -> IKResult:
        """Joint values that reach each target frame.

        After :meth:`compile_solver`, a batch of up to its ``max_batch`` targets without
        ``trace`` starts in the compiled graph; the answers are the eager solve's.

        Args:
            targets: ``(..., 4, 4)`` desired end-effector frames (one ``(4, 4)`` frame is a
                batch of one), in the model's dtype and device.
            writer: a ``torch.utils.tensorboard.SummaryWriter`` (or anything with its
                ``add_scalar``/``add_histogram``): logs at ``global_step`` the converged,
                restarted and per-status fractions, the iterations, histograms of the residuals
                against the model (and of the errors against the arm, with ``fk``).
            initial: ``(..., n)`` joints to start from (a controller's previous solution), or
                ``(n,)`` for every target:
                no start search; further starts only where the target is not reached from it.
                Unless ``posture`` is given, the solution nearest ``initial`` is sought (for an
                arm of more than 6 joints, with ``initial`` as the posture); without
                ``initial``, a ``posture`` is where the solve starts.
            posture: ``(..., n)`` (or ``(n,)`` for all) preferred joints: of the solutions (a
                redundant arm has a family of them), one near this posture. A weighted
                regulariser: the solve first minimises ``||r||^2 + posture_weight ||theta -
                posture||^2``, then takes the regulariser away and converges from there, so
                the target is reached exactly, near the regularised optimum. The default weight
                (1e-3) leaves that optimum close to the target, so the second solve moves
                little; a much larger weight pulls the optimum toward the posture but far from
                the target, and the second solve can then land on another solution (0.1 made a
                path step of 0.4 rad on a 7-DOF arm where 1e-3 kept 0.05). For a redundant arm
                tracking a path, give ``posture`` (a home posture) as well as ``initial``:
                with ``initial`` alone each answer is the solution nearest the last one, and
                the arm drifts along its self-motion over a long path.
            posture_weight: the regulariser's weight, per squared radian (metre for prismatic
                joints) against the squared pose residual.
            context: for a model learned with context inputs (``fit(..., context=)``): their
                values at each target, ``(p,)`` for all (a number for one input), ``(...)``
                (one input) or ``(..., p)``; inside the learned ranges (:attr:`context_ranges`),
                never extrapolated. The solve runs over the joints with the context fixed: targets
                that share a context value are solved in one batch, and each distinct value
                costs the set-up of its own start search (about 15 ms on a 2-core CPU), so a
                batch of 1000 distinct payloads runs at about 70 solves/s against 5000/s for
                one; round the values to the resolution that matters (0.1 kg: 51 values
                from 0 to 5 kg, 1000 solves/s at the same accuracy).
            fk: ``joints (B, n) -> frames (B, 4, 4)``, the true forward kinematics, to log the
                position (mm) and orientation (deg) errors of the solutions.
            tag: prefix of the logged series.
            global_step: the step the series are logged at, so that the solves of a training
                loop line up (and two solves into one writer do not overlap).
            trace: also log the residual statistics of every solver iteration of the first
                start under ``{tag}/trace/`` (steps are iterations; 5 bytes per target and
                iteration are kept until the solve ends).

        Returns:
            :class:`IKResult`. A target out of reach gets the closest solution found, with
            ``converged=False`` and status ``UNREACHABLE``; it is never an exception.
        """
        ref = self.psoms[0].weights
        check_tensor("targets", targets, ("...", 4, 4), finite=False)  # check_frames: finite
        flat, batch = flatten_batch(targets, 2)
        check_like("targets", flat, ref, "the model's buffers")
        joints = {}
        for name, value in (("initial", initial), ("posture", posture)):
            if value is not None:  # one per target, or one (n,) for all
                one = isinstance(value, Tensor) and tuple(value.shape) == (self.dof,)
                check_tensor(name, value, (self.dof,) if one else (*batch, self.dof))
                check_like(name, value, ref, "the model's buffers")
                count = math.prod(batch)
                joints[name] = value.expand(count, self.dof) if one else value.reshape(-1, self.dof)
        if not (isinstance(posture_weight, (int, float)) and posture_weight > 0):
            raise ValueError(f"posture_weight: expected a positive number, got {posture_weight!r}")
        values = self._check_context(context, batch)  # (N, p) or None
        # A redundant arm's solutions come in families: from initial, seek its nearest. A
        # 6-joint arm's are isolated: the solver's steps (damped least squares) keep to the one
        # whose basin holds the start, so no regulariser is needed.
        prefer = joints.get("posture", joints.get("initial") if self.dof > 6 else None)
        begin = joints.get("initial", joints.get("posture"))  # a posture is a start too
        log = SolveLog() if writer is not None and trace else None
        weighted = None if prefer is None else (prefer, float(posture_weight))
        fields, compiled = None, self._compiled
        if compiled is not None and len(flat) <= compiled.max_batch and log is None:
            fields = compiled.solve(self, flat, begin, weighted)  # None if compiling failed
        if fields is None:
            check_frames("targets", flat)
            fields = self._solve_batch(flat, values, log, begin, weighted)
        out = IKResult(*fields)
        if writer is not None:
            write_solve(
                writer, tag, out, global_step, None if fk is None else (flat, fk(out.joints))
            )
            if log is not None:
                log.write_trace(writer, tag)
        return IKResult(
            *(unflatten_batch(getattr(out, f), batch) for f in IKResult.__dataclass_fields__)
        )

    def _solve_batch(
        self,
        targets: Tensor,
        context: Tensor | None,
        log: SolveLog | None,
        initial: Tensor | None,
        posture: tuple[Tensor, float] | None,
    ) -> tuple[Tensor, ...]:
        """The fields of :class:`IKResult` for ``targets (N, 4, 4)`` at ``context (N, p)``
        (or None), from ``initial (N, n)`` and toward ``posture`` (as :meth:`_solve_chunk`
        takes them), in chunks of at most ``_SOLVE_CHUNK`` targets of one context value."""
        everyone = torch.arange(targets.shape[0], device=targets.device)
        groups: list[tuple[_LearnedIK, Tensor]] = [(self, everyone)]
        if context is not None:  # one model per context value, the context fixed in its PSOMs
            unique, which = torch.unique(context, dim=0, return_inverse=True)
            groups = [(self._at(v), torch.nonzero(which == g).squeeze(1))
                      for g, v in enumerate(unique)]  # fmt: skip
        solved, order = [], []
        for model, rows in groups:
            for r in rows.split(_SOLVE_CHUNK):
                solved.append(
                    model._solve_chunk(
                        targets[r],
                        log,
                        None if initial is None else initial[r],
                        None if posture is None else (posture[0][r], posture[1]),
                    )
                )
                order.append(r)
        if len(solved) == 1:  # one chunk of one model: the targets in their own order
            return solved[0]
        back = torch.cat(order).argsort()  # the targets' own order
        return tuple(torch.cat(p)[back] for p in zip(*solved, strict=True))

    def _check_context(
        self, context: float | Tensor | None, batch: tuple[int, ...]
    ) -> Tensor | None:
        """Context values for the targets of batch dims ``batch``: ``(N, p)``, checked to lie
        in the learned ranges; None for a model without context inputs."""
        p = self.contexts
        if p == 0:
            if context is not None:
                raise ValueError(
                    "context: this model was learned without context inputs; fit it with "
                    "context= to learn a dependence on payload, temperature, ..."
                )
            return None
        ranges = self.context_ranges
        if context is None:
            raise ValueError(
                f"context: this model was learned with {p} context input(s) over "
                f"{ranges.tolist()}: give their values, "
                + ("a number or one per target" if p == 1 else f"({p},) or ({p},) per target")
            )
        ref = self.psoms[0].weights
        if isinstance(context, Tensor):
            check_like("context", context, ref, "the model's buffers")
            values = check_tensor("context", context)
        elif isinstance(context, (int, float)) and not isinstance(context, bool):
            values = torch.tensor(float(context), dtype=ref.dtype, device=ref.device)
            check_tensor("context", values)
        else:
            raise TypeError(f"context: expected a number or a tensor, got {type(context).__name__}")
        count = math.prod(batch)
        if values.shape == (p,) or (p == 1 and values.shape == ()):
            values = values.reshape(1, p).expand(count, p)
        elif p == 1 and tuple(values.shape) == batch:
            values = values.reshape(count, 1)
        elif tuple(values.shape) == (*batch, p):
            values = values.reshape(count, p)
        else:
            shapes = ["a number", "(1,)"] if p == 1 else [f"({p},)"]
            if batch:  # one value per target
                shapes += [str(batch), str((*batch, p))] if p == 1 else [str((*batch, p))]
            raise ValueError(
                f"context: expected one of {', '.join(shapes)} for {p} context input(s), got "
                f"{tuple(values.shape)}"
            )
        _check_in_ranges("context", values, ranges, "context input")
        return values

    def _at(self, values: Tensor) -> _LearnedIK:
        """The model at context ``values: (p,)``: its PSOMs over the joints only, the context
        axes fixed (:meth:`~torch_psom.psom.PSOM.at`). Kept for the values last asked (the
        least recently used is dropped first)."""
        table: dict[tuple[float, ...], _LearnedIK] = self._cached("at", dict)
        key = tuple(values.tolist())
        if key in table:
            table[key] = table.pop(key)  # the most recently used last
        else:
            if len(table) >= _KEPT_CONTEXTS:
                table.pop(next(iter(table)))
            table[key] = type(self)._build(
                [p.at(values) for p in self.psoms],
                reports=self.reports or None,
                joint_types=self.joint_types,
                **self._settings(),
            )
        return table[key]

    def _settings(self) -> Settings:
        """The solve settings, as the constructor takes them."""
        return Settings(
            position_weight=self.position_weight,
            starts=self.starts,
            max_iterations=self.max_iterations,
            residual_tolerance=self._given_tolerance,
        )

    def _solve_chunk(
        self,
        targets: Tensor,
        log: SolveLog | None,
        initial: Tensor | None,
        posture: tuple[Tensor, float] | None,
        first: LMResult | None = None,
    ) -> tuple[Tensor, ...]:
        """Solve ``targets: (b, 4, 4)`` from ``initial (b, n)`` or the closest pairs, toward
        ``posture = (joints (b, n), weight)`` if given, by multistart Levenberg-Marquardt; the
        fields of :class:`IKResult`. ``first``: the first start's result, already run (by the
        compiled solve; with ``posture``, its two solves')."""
        problem = self._problem(targets)
        consts, defect = self._constants(), self.reach_defect()
        b, n = targets.shape[0], self.dof
        everyone = torch.arange(b, device=targets.device)
        lower, upper = consts.lower, consts.upper

        def pose(x: Tensor, rows: Tensor) -> tuple[Tensor, Tensor]:
            return self._pose_residual(x, targets[rows], consts)

        def judge(x: Tensor, rows: Tensor, slack: float) -> tuple[Tensor, Tensor]:
            left, right, _, _ = self._poses(x, targets[rows], False, consts)
            left_over = (consts.root_p * (left - right)).norm(dim=-1)
            return self.reached(left, right, left_over, defect, rounding[rows], slack)

        floor, rounding = self._floors(targets, consts)
        options: dict[str, Any] = {
            "max_iterations": self.max_iterations,
            # A warm start is near its solution: Gauss-Newton steps from the first.
            "initial_damping": _COLD_DAMPING if initial is None else _WARM_DAMPING,
            **default_tolerances(targets.dtype),
        }
        # Slow progress gives up a further start, far above what interpolation explains.
        explore = {
            "reduction_tolerance": _SLOW,
            "reduction_floor": 0.5 * (_FAR * (defect + _ROUNDING * float(rounding.max()))) ** 2,
            "initial_damping": _COLD_DAMPING,
        }

        # Out of reach: the closest pair of stored poses is farther apart than the stored poses
        # cover the reach of the model. Those get a short solve to their closest solution.
        unreachable = torch.zeros(b, dtype=torch.bool, device=targets.device)
        cover = _COVER_SAFETY * self._cover()
        if initial is None:
            unreachable = problem.closest(everyone).sqrt() > cover
        hopeless = torch.nonzero(unreachable).squeeze(1)
        hopeful = torch.nonzero(~unreachable).squeeze(1)

        def on(rows: Tensor) -> Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]:
            """The pose residual of the targets ``rows`` of the chunk, batch-indexed."""
            return lambda x, index: pose(x, rows[index])

        def starts(rows: Tensor, count: int) -> tuple[Tensor, Tensor]:
            """The starting joints of the targets ``hopeful[rows]`` and which are worth a solve:
            a start farther from the target than the stored poses cover the model's reach
            cannot be the start nearest a solution."""
            if initial is None:
                points, distance = problem.starts(hopeful[rows], count)
                return points, distance <= cover**2
            first = initial[rows, None]
            if count == 1:
                return first, torch.ones_like(first[..., 0], dtype=torch.bool)
            points, distance = problem.starts(rows, count - 1)
            worth = torch.cat([torch.ones_like(distance[:, :1], dtype=torch.bool),
                               distance <= cover**2], 1)  # fmt: skip
            return torch.cat([first, points], 1), worth

        def solved(result: LMResult) -> Tensor:
            done = judge(result.x, hopeful, 2.0)[0]
            if initial is not None:  # no search was needed so far: prove the hopeless now
                lost = torch.nonzero(~done).squeeze(1)
                if lost.numel() > 0:
                    far = problem.closest(hopeful[lost]).sqrt() > cover
                    unreachable[hopeful[lost[far]]] = True
                    done[lost[far]] = True
            return done

        choose = None
        if posture is not None:
            preferred = posture[0]

            def nearest(rows: Tensor, points: Tensor, costs: Tensor) -> Tensor:
                """Of the starts that reach the target, the one nearest the posture; else the
                lowest cost."""
                r, c, m = points.shape
                reached = judge(points.reshape(r * c, m), hopeful[rows].repeat_interleave(c), 2.0)[
                    0
                ].reshape(r, c)
                distance = (points - preferred[hopeful[rows], None]).square().sum(-1)
                score = torch.where(reached, distance, math.inf)
                return torch.where(reached.any(1), score.argmin(1), costs.argmin(1))

            choose = nearest

        callback = None
        if log is not None:
            callback = log.new_chunk(lambda x, cost: judge(x, hopeful, 4.0)[0])
        x = torch.empty(b, n, dtype=targets.dtype, device=targets.device)
        status = torch.empty(b, dtype=torch.long, device=targets.device)
        iterations = torch.zeros(b, dtype=torch.long, device=targets.device)
        restarted = torch.zeros(b, dtype=torch.bool, device=targets.device)
        if hopeful.numel() > 0:
            if first is not None:
                first = first.rows(hopeful)
            elif posture is not None:  # the first start toward the posture, then without it
                toward = self._toward(pose, hopeful, posture[0], math.sqrt(posture[1]))
                x0 = starts(torch.arange(hopeful.numel(), device=targets.device), 1)[0][:, 0]
                leaning = levenberg_marquardt(
                    toward, x0, lower, upper, cost_tolerance=floor[hopeful], callback=callback,
                    **options,
                )  # fmt: skip
                first = levenberg_marquardt(
                    on(hopeful), leaning.x, lower, upper, cost_tolerance=floor[hopeful],
                    **options,
                )  # fmt: skip
                first.iterations += leaning.iterations
            result, again = multistart(
                on(hopeful), starts, self.starts, solved, lower, upper,
                cost_tolerance=floor[hopeful], callback=callback, explore=explore, first=first,
                choose=choose, **options,
            )  # fmt: skip
            x[hopeful], status[hopeful] = result.x, result.status
            iterations[hopeful], restarted[hopeful] = result.iterations, again
        if hopeless.numel() > 0:
            short = levenberg_marquardt(
                on(hopeless), problem.starts(hopeless, 1)[0][:, 0], lower, upper,
                cost_tolerance=floor[hopeless],
                **{**options, "max_iterations": _UNREACHABLE_ITERATIONS},
            )  # fmt: skip
            x[hopeless], status[hopeless] = short.x, short.status
            iterations[hopeless] = short.iterations

        verdict = self._verdict(x, targets, status, unreachable, defect, rounding, consts)
        return (x, *verdict[:-1], iterations, restarted)

    def _verdict(
        self,
        x: Tensor,
        targets: Tensor,
        status: Tensor,
        unreachable: Tensor,
        defect: float | Tensor,
        rounding: Tensor,
        consts: _Constants,
    ) -> _Verdict:
        """How the solve of ``targets (b, 4, 4)`` ended at ``x (b, n)``, from the solver's
        ``status (b,)`` (a :class:`~torch_psom.solve.Status`), the targets proven
        ``unreachable (b,)`` and the residual of each target's cost floor ``rounding (b,)``.
        Pure tensor code (it is part of compiled solves)."""
        left, right, J, end = self._poses(x, targets, True, consts)
        r = consts.root_p * (left - right)
        residual_norm = r.norm(dim=-1)
        converged, tolerance = self.reached(left, right, residual_norm, defect, rounding)
        restart_tolerance = self.reached(left, right, residual_norm, defect, rounding, 2.0)[1]
        settled = residual_norm <= (1 - _SETTLE_MARGIN) * restart_tolerance
        # Pressing on the learned ranges: a joint on a bound that the gradient pushes outward.
        lower, upper = consts.lower, consts.upper
        g = (J.mT @ r[..., None])[..., 0]  # type: ignore[union-attr]
        pressing = (((x <= lower) & (g > 0)) | ((x >= upper) & (g < 0))).any(-1)
        why = torch.where(
            status == int(Status.MAX_ITERATIONS),
            int(IKStatus.ITERATION_LIMIT),
            int(IKStatus.STALLED),
        )
        why = torch.where(pressing, int(IKStatus.OUT_OF_RANGE), why)
        why = torch.where(unreachable, int(IKStatus.UNREACHABLE), why)
        why = torch.where(converged, int(IKStatus.CONVERGED), why)
        model = pose_frames(left)
        if end is not None:  # composite: F = F_Ic (F^-1 F_Ic)^-1
            model = model @ invert_frames(pose_frames(end))
        position_mm, orientation_deg = frame_errors(model, targets)
        return _Verdict(
            converged, why, position_mm, orientation_deg, residual_norm, tolerance, settled
        )

    def _block(self, iterations: int) -> Callable[..., tuple[Tensor, ...]]:
        """The compiled solve's graph (:class:`_CompiledSolve`): ``(x0 (b, n), targets (b, 4,
        4), initial damping (), the model's constants (:meth:`_constants`), reach defect ()
        [, preferred joints (b, n), root of the posture weight ()]) -> (x, the verdict's
        IKResult fields, iterations, settled, valid, cost, grad_norm, solver status)``, each
        ``(b, ...)``;
        ``valid``: the target is a frame :func:`check_frames` accepts. With a posture the first
        start is the eager solve's two (toward it, then without it): a graph of its own. The
        model's tensors are inputs, so an updated model runs in the same graph."""

        def block(
            x0: Tensor,
            targets: Tensor,
            damping: Tensor,
            consts: _Constants,
            defect: Tensor,
            preferred: Tensor | None = None,
            root_weight: Tensor | None = None,
        ) -> tuple[Tensor, ...]:
            rules = Rules(**default_tolerances(x0.dtype))
            count = min(iterations, self.max_iterations)
            b = x0.shape[0]
            floor, rounding = self._floors(targets, consts)
            lower, upper = consts.lower.expand(b, -1), consts.upper.expand(b, -1)
            index = torch.arange(b, device=x0.device)

            def residual(x: Tensor, index: Tensor) -> tuple[Tensor, Tensor]:
                return self._pose_residual(x, targets, consts)

            def run(fn: ResidualFn, start: Tensor) -> Iterate:
                state, limits = lm_start(fn, start, lower, upper, floor, 0.0, damping, rules)
                for _ in range(count):
                    state = lm_step(fn, state, limits, index, rules)
                ended = count == self.max_iterations  # as the eager loop ends it
                return state._replace(status=finished(state.status) if ended else state.status)

            spent, ready = torch.zeros_like(index), torch.ones_like(index, dtype=torch.bool)
            if preferred is not None:  # as eager solves: toward the posture, then without it
                assert root_weight is not None
                leaning = run(self._toward(residual, index, preferred, root_weight), x0)
                x0, spent = leaning.x, leaning.iterations
                ready = leaning.status != int(Status.RUNNING)
            state = run(residual, x0)
            # Still running (in either solve): the eager solve starts again; where the leaning
            # solve runs, the solve after it is one the eager solve never does.
            status = torch.where(ready, state.status, int(Status.RUNNING))
            spent = spent + torch.where(ready, state.iterations, 0)
            unreachable = torch.zeros_like(state.cost, dtype=torch.bool)
            verdict = self._verdict(state.x, targets, status, unreachable, defect, rounding, consts)
            # Settled as the eager solve would leave it: stopped, and reached as its restart
            # decision judges (so it would get no further start), with a margin for rounding:
            # a target at the threshold goes on to the eager solve, which decides.
            settled = (status != int(Status.RUNNING)) & verdict.settled
            valid = ~frame_faults(targets).any
            first = (state.cost, state.grad_norm, status)  # for the eager solve's further starts
            return (state.x, *verdict[:-1], spent, settled, valid, *first)

        return block

    def compile_solver(
        self,
        max_batch: int = 1,
        iterations: int = _COMPILED_ITERATIONS,
        posture: bool | None = None,
    ) -> Self:
        """Solve batches of up to ``max_batch`` targets through one graph compiled by
        ``torch.compile``: a controller's latency path. Per solve the target checks, the first
        start's ``iterations`` solver iterations and the verdict run in compiled code, with one
        host sync (warm-started from ``initial`` a PUMA solve needs 4-5 iterations, from the
        closest pair 5-9); the targets not reached by then go on to the eager multistart (from
        that start's result where it has stopped, from the beginning where it still runs), so
        the joints and flags are the eager solve's whatever the count (the joints to rounding:
        1e-14 rad on the PUMA; where rounding moves a solution more, up to 1e-10 rad at the
        nonzero-residual minimum of a noisy fit and 1e-9 rad along a 7-joint arm's
        self-motion, the end pose within 1e-11 mm).
        A cold solve's start search stays eager. With a ``posture`` (and for the warm starts of
        an arm of more than 6 joints, which seek the solution nearest ``initial``) the first
        start is the eager solve's two solves, toward the posture and then without it: a graph
        of its own, compiled by this call if ``posture`` (None: for arms of more than 6
        joints), else at the first posture solve. Traced solves and larger batches are eager.

        Compiles now, for batch sizes 1, 2, 4, ... up to ``max_batch`` (other sizes are padded
        to the next), so that no solve pays it later: 25-50 s per size on a 2-core CPU the
        first time (4-5 min for a 7-joint arm, with its posture graph), a few seconds once
        torch's compile cache on disk holds it. The model's
        tensors are the graph's inputs: :meth:`update` and ``load_state_dict`` need no new
        graph; ``.to()`` another dtype or device, or a changed setting, compiles one at the
        next small solve (call this again to pay that at once). If compilation fails (no C++
        compiler, a backend without support), a ``RuntimeWarning`` says so and the model
        solves eagerly. ``max_batch=0`` turns the compiled solve off. It is a property of this
        object, not saved with the model.

        Models with context inputs solve eagerly (each context value is a model of its own).

        Returns:
            ``self``.
        """
        check_positive_int("max_batch", max_batch, minimum=0)
        check_positive_int("iterations", iterations)
        if posture is not None and not isinstance(posture, bool):
            raise TypeError(f"posture: expected a bool or None, got {type(posture).__name__}")
        if self.contexts and max_batch:
            raise ValueError(
                "compile_solver: a model with context inputs solves eagerly (each context "
                "value is a model of its own); max_batch must be 0"
            )
        self._compiled = _CompiledSolve(max_batch, iterations) if max_batch else None
        lower, upper = self._bounds()
        middle = (lower + upper) / 2
        target = self.forward_frames(middle)
        # A cold solve compiles the graph warm starts use too (the damping is an input), and
        # a posture solve the posture graph.
        postures = [None, middle] if (self.dof > 6 if posture is None else posture) else [None]
        for size in self._compiled.sizes if self._compiled else []:
            for preferred in postures:  # the largest size is reached by padding max_batch
                batch = target.expand(min(size, max_batch), 4, 4).contiguous()
                self.solve(batch, posture=preferred)
                if self._compiled is None:  # compiling failed (warned)
                    return self
        return self

    def _floors(self, targets: Tensor, consts: _Constants) -> tuple[Tensor, Tensor]:
        """The cost floor of each target ``(b, 4, 4)`` (:func:`~torch_psom.solve.rounding_floor`
        of the values its residual compares) and that floor's residual: ``(b,)`` twice."""
        scale = (consts.root_p.square() * (1 + pose_vectors(targets).square())).sum(-1)
        floor = rounding_floor(scale)
        return floor, (2 * floor).sqrt()

    @staticmethod
    def _toward(
        pose: Callable[[Tensor, Tensor], tuple[Tensor, Tensor]],
        rows: Tensor,
        preferred: Tensor,
        root_w: float | Tensor,
    ) -> Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]:
        """The pose residual of the targets ``rows`` with the regulariser
        ``root_w (x - preferred[rows])`` appended (``root_w``: the root of the posture weight),
        and its Jacobian."""

        def residual(x: Tensor, index: Tensor) -> tuple[Tensor, Tensor]:
            r, J = pose(x, rows[index])
            n = x.shape[1]
            eye = root_w * torch.eye(n, dtype=x.dtype, device=x.device).expand(x.shape[0], n, n)
            toward = root_w * (x - preferred[rows[index]])
            return torch.cat([r, toward], -1), torch.cat([J, eye], 1)

        return residual

    def _poses(
        self, x: Tensor, targets: Tensor, jacobian: bool, consts: _Constants
    ) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
        """The relation's two sides at joints ``x (b, n)`` for ``targets (b, 4, 4)``: the pose
        vectors ``left, right (b, 9)`` whose weighted difference is the residual, ``d(left -
        right)/dx`` with rows scaled by the weights' roots ``(b, 9, n)`` (if ``jacobian``), and
        the last PSOM's vector before the target moves it ``(b, 9)`` (composite; else None).
        Pure tensor code (it is part of compiled solves)."""
        root_p = consts.root_p[:, None]  # (9, 1): scales the Jacobian's rows
        outs = [p._evaluate(x[:, c], jacobian, w) for p, c, w in consts.parts]  # (b, 1 + m_j, 9)
        left_parts = len(outs) - 1 if self._right else len(outs)
        left = outs[0][:, 0]
        slopes = [outs[0][:, 1:]] if jacobian else []
        for out in outs[1:left_parts]:  # N_1 ... N_c, composed left to right
            before = torch.cat(slopes, 1) if jacobian else None
            left, d_before, d_part = compose_vectors(
                left, out[:, 0], before, out[:, 1:] if jacobian else None
            )
            slopes = [d for d in (d_before, d_part) if d is not None]  # none without jacobian
        if not self._right:
            J = torch.cat(slopes, 1).mT * root_p if jacobian else None
            return left, pose_vectors(targets), J, None
        # The last PSOM moved by the target, value and derivative channels at once: the
        # rotation turns every 3-vector of a pose vector, the translation only the value's.
        end = outs[-1]
        moved = rotate_vectors(targets[:, None, :3, :3], end)  # (b, 1 + m, 9)
        right = moved[:, 0] + torch.nn.functional.pad(targets[:, :3, 3], (0, 6))
        J = torch.cat([*slopes, -moved[:, 1:]], 1).mT * root_p if jacobian else None
        return left, right, J, end[:, 0]

    def _pose_residual(
        self, x: Tensor, targets: Tensor, consts: _Constants
    ) -> tuple[Tensor, Tensor]:
        """The weighted residual ``(b, 9)`` at ``x (b, n)`` for ``targets (b, 4, 4)`` and its
        Jacobian ``(b, 9, n)``."""
        left, right, J, _ = self._poses(x, targets, True, consts)
        return consts.root_p * (left - right), J  # type: ignore[return-value]

    def _constants(self) -> _Constants:
        """What a solve reads of the model, gathered once (see :class:`_Constants`)."""
        return self._cached("constants", self._compute_constants)

    def _compute_constants(self) -> _Constants:
        parts = [
            (p, c, p.weights[..., :POSE_DIM].contiguous())
            for p, c in zip(self.psoms, self._columns(), strict=True)
        ]
        return _Constants(parts, self._root_p(), *self._bounds())

    def _problem(self, targets: Tensor) -> _Problem:
        """The start search for ``targets: (b, 4, 4)``: starts and the closest pairs'
        distances."""
        # Every target's closest pairs, searched once, when first asked for (a warm start that
        # reaches its target needs none): the best for all at first, then all the starts a
        # target may use the first time it needs more than one.
        b, most = targets.shape[0], max(self.starts, 1)
        search_state: list[Any] = []

        def prepared() -> list[Any]:
            if not search_state:
                index = self._cached("search", self._search_index)
                scaled = targets.to(dtype=index.a.dtype, copy=True)
                scaled[:, :3, 3] *= self._root_p()[:3].to(index.a.dtype)
                found = torch.zeros(b, dtype=torch.long, device=targets.device)
                pairs_a = torch.zeros(b, most, dtype=torch.long, device=targets.device)
                distance = targets.new_full((b, most), math.inf)
                search_state.extend([index, scaled, found, pairs_a, pairs_a.clone(), distance])
            return search_state

        def search(rows: Tensor, count: int) -> tuple[Tensor, Tensor, Tensor]:
            index, scaled, found, pairs_a, pairs_b, distance = prepared()
            lacking = rows[found[rows] < count]
            if lacking.numel() > 0:
                want = 1 if count == 1 else most
                if want == 1:
                    ia, ib, d2 = index.search(scaled[lacking], 1)
                else:  # further starts: spread over distinct stored poses of each side
                    ia, ib, d2 = _diverse(index.search(scaled[lacking], _SPREAD * want), want)
                pairs_a[lacking, : ia.shape[1]], pairs_b[lacking, : ia.shape[1]] = ia, ib
                distance[lacking, : ia.shape[1]] = d2.to(distance.dtype)
                found[lacking] = want  # all the pairs there are, if fewer
            take = min(count, most)
            return pairs_a[rows, :take], pairs_b[rows, :take], distance[rows, :take]

        def starts(rows: Tensor, count: int) -> tuple[Tensor, Tensor]:
            points = self._cached("anchor_points", self._anchor_joints)
            ia, ib, d2 = search(rows, count)  # (r, count') each
            pairs = (ia, ib)[: len(points)]
            joints = torch.cat([p[i] for p, i in zip(points, pairs, strict=True)], -1)
            return joints, d2.sqrt()

        def closest(rows: Tensor) -> Tensor:
            return search(rows, 1)[2][:, 0]

        return _Problem(starts, closest)

    def _anchor_joints(self) -> list[Tensor]:
        """The joints of the search's stored poses: of every combination of the left side's
        anchors, and of the right side's (composite)."""
        left_parts = len(self.psoms) - 1 if self._right else len(self.psoms)
        points = [_product_points(self.psoms[:left_parts])]
        if self._right:
            points.append(self.psoms[-1].anchor_points())
        return points

    def _search_index(self) -> PairIndex:
        """The start search over the stored poses (anchors), positions scaled as in the cost.
        It scores in float32 for float64 models (it is memory-bound; its start pairs match
        float64's for all 10^4 PUMA targets tried, and the solve refines in the model's dtype)."""
        psoms = self.psoms
        ref = psoms[0].weights
        search = torch.float32 if ref.dtype == torch.float64 else ref.dtype
        scale = self._root_p()  # positions scaled as in the cost
        left_parts = len(psoms) - 1 if self._right else len(psoms)
        left = _composed_vectors(
            psoms[:left_parts], [p.anchor_points() for p in psoms[:left_parts]]
        )
        if self._right:
            right = psoms[-1].anchor_values()[:, :POSE_DIM]
        else:  # nothing on the right: the identity, moved by the target, is the target
            right = frame_to_vector(torch.eye(4, dtype=ref.dtype, device=ref.device))[None]
        return PairIndex.of_grids((left * scale).to(search), (right * scale).to(search))

    # ------------------------------------------------------------------ measuring
    def forward_frames(self, joints: Tensor, context: float | Tensor | None = None) -> Tensor:
        """The learned forward kinematics: the model's end frame at ``joints: (..., n)`` (and
        ``context``, as :meth:`solve` takes it): ``(..., 4, 4)`` (rotations orthonormalised
        from the pose vectors). Joints and context outside the learned ranges are refused,
        not extrapolated."""
        flat, batch = flatten_batch(self._check_joints("joints", joints), 1)
        self._check_inside(flat)
        frames = self._part_frames(flat, self._check_context(context, batch))
        return unflatten_batch(_end_frame(frames, self._right), batch)

    def _part_frames(self, joints: Tensor, context: Tensor | None) -> list[Tensor]:
        """Each PSOM's output as orthonormal frames ``(M, 4, 4)`` at ``joints: (M, n)`` and
        ``context: (M, p)``."""
        return [
            vector_to_frame(p(self._inputs(joints, c, context))[:, :POSE_DIM])
            for p, c in zip(self.psoms, self._columns(), strict=True)
        ]

    @staticmethod
    def _inputs(joints: Tensor, columns: slice, context: Tensor | None) -> Tensor:
        """A PSOM's inputs: its joints ``(M, m)``, then the context ``(M, p)`` if any."""
        own = joints[:, columns]
        return own if context is None else torch.cat([own, context], -1)

    def validate(
        self,
        joints: Tensor,
        end_poses: Tensor,
        mid_poses: Tensor | None = None,
        *,
        context: float | Tensor | None = None,
    ) -> Validation:
        """How far the learned model is from the arm, on held-out movements.

        The movements may be any joint values inside the learned ranges (not a grid): hold out
        some of a log, or move the arm to random poses. On a coarse model of the PUMA's
        enlarged workspace (64 movements) the mean this reports from 300 random movements is
        within a factor 1.5 of the true mean IK error on random targets, so it answers what
        ``converged`` cannot: how good the model is.

        Args:
            joints: ``(M, n)`` joint values of the movements.
            end_poses: ``(M, 4, 4)`` the measured end-effector frames ``F``.
            mid_poses: ``(M, 4, 4)`` (one cut) or ``(M, c, 4, 4)`` the measured ``F_I``: also
                judge each virtual robot against its measured output.
            context: the context inputs of each movement (as :meth:`solve` takes them), for a
                model learned with them.

        Returns:
            :class:`Validation`: per movement ``position_mm (M,)`` and ``orientation_deg (M,)``
            of the model's end frame against ``F``, and their statistics.
        """
        joints = check_tensor("joints", joints, (None, self.dof))
        check_like("joints", joints, self.psoms[0].weights, "the model's buffers")
        self._check_inside(joints)
        M = joints.shape[0]
        F = check_frames("end_poses", end_poses, M)
        check_like("end_poses", F, joints, "joints")
        frames = self._part_frames(joints, self._check_context(context, (M,)))
        position_mm, orientation_deg = frame_errors(_end_frame(frames, self._right), F)
        parts = []
        if mid_poses is not None:
            measured = self._part_outputs(F, self._check_mid(mid_poses, M, joints))
            parts = [frame_errors(a, b) for a, b in zip(frames, measured, strict=True)]
        return Validation(position_mm, orientation_deg, parts)

    def _check_joints(self, name: str, joints: Tensor) -> Tensor:
        check_tensor(name, joints, ("...", self.dof))
        check_like(name, joints, self.psoms[0].weights, "the model's buffers")
        return joints

    def _check_inside(self, joints: Tensor) -> None:
        """Refuse joint values ``(M, n)`` outside the learned ranges, naming the first."""
        _check_in_ranges("joints", joints, self.joint_ranges, "joint")

    def _check_mid(self, mid_poses: Tensor, M: int, joints: Tensor) -> Tensor:
        """``F_I`` as ``(M, c, 4, 4)``, checked."""
        cuts = len(self.psoms) - 1 if self._right else 0
        if cuts == 0:
            raise ValueError("mid_poses: a ClassicIK has no cut points; give end_poses only")
        shape: tuple[int, ...] = (M, 4, 4) if cuts == 1 and mid_poses.ndim == 3 else (M, cuts, 4, 4)
        check_tensor("mid_poses", mid_poses, shape)
        check_like("mid_poses", mid_poses, joints, "joints")
        flat = check_frames("mid_poses", mid_poses.reshape(-1, 4, 4))
        return flat.reshape(M, cuts, 4, 4)

    def _part_outputs(self, F: Tensor, F_I: Tensor) -> list[Tensor]:
        """What each virtual robot outputs, from measured ``F (M, 4, 4)`` and ``F_I (M, c, 4,
        4)``: ``F_I1``, ``F_Ij^-1 F_I(j+1)``, ..., ``F^-1 F_Ic`` (``F`` alone for the classic)."""
        return _virtual_outputs(F, F_I) if self._right else [F]

    # ------------------------------------------------------------------ online updates
    def update(
        self,
        joints: Tensor,
        end_poses: Tensor,
        mid_poses: Tensor | None = None,
        *,
        context: float | Tensor | None = None,
        forget: float = 1.0,
    ) -> Self:
        """Fold new movements into the fitted model, in place (recursive least squares).

        With ``forget=1.0`` a fit followed by an update equals one fit on the union with the
        same basis (the same learned forward map to rounding). ``forget < 1`` scales the old
        information down first, so a model follows an arm that drifts; ``forget=0.0`` keeps
        only the new movements. The basis, ranges and settings stay as fitted.

        Args:
            joints: ``(M, n)`` joint values, inside the learned ranges.
            end_poses: ``(M, 4, 4)`` measured ``F``.
            mid_poses: ``(M, 4, 4)`` or ``(M, c, 4, 4)`` measured ``F_I`` (CompositeIK).
            context: the movements' context inputs (as :meth:`validate` takes them), inside
                the learned ranges, for a model learned with them.
            forget: in ``[0, 1]``.

        Raises:
            ValueError: a model without factors (more than
                :data:`~torch_psom.fit.MAX_FACTOR` basis functions, or built by hand), joints
                outside the ranges, or bad shapes and frames.
        """
        if not (isinstance(forget, (int, float)) and 0.0 <= forget <= 1.0):
            raise ValueError(f"forget: expected a number in [0, 1], got {forget!r}")
        joints = check_tensor("joints", joints, (None, self.dof))
        check_like("joints", joints, self.psoms[0].weights, "the model's buffers")
        self._check_inside(joints)
        M = joints.shape[0]
        F = check_frames("end_poses", end_poses, M)
        check_like("end_poses", F, joints, "joints")
        if not self._right:
            F_I = F[:, None]
        elif mid_poses is None:
            raise ValueError("mid_poses: a CompositeIK learns from F_I too: give it")
        else:
            F_I = self._check_mid(mid_poses, M, joints)
        outputs = self._part_outputs(F, F_I)
        values = self._check_context(context, (M,))
        for j, (psom, c, measured) in enumerate(
            zip(self.psoms, self._columns(), outputs, strict=True)
        ):
            factor = getattr(self, f"factor_{j}")
            if factor.numel() == 0:
                raise ValueError(
                    f"update: PSOM {j + 1} keeps no least-squares factor (it has {psom.size} "
                    "basis functions, or was not built by fit): refit on all movements instead"
                )
            ridge = self.reports[j].ridge if self.reports else 0.0
            design = psom.design(self._inputs(joints, c, values))
            folded = fold(factor, design, frame_to_vector(measured), forget)
            factor.copy_(folded)
            psom.weights.copy_(refit(factor, psom.size, ridge).reshape(psom.weights.shape))
            if self.reports:
                self.reports[j].movements = forget * self.reports[j].movements + M
        return self

    # ------------------------------------------------------------------ state and files
    def get_extra_state(self) -> dict[str, Any]:
        """The settings, joint types and fit reports, carried by ``state_dict()``."""
        return {
            **self._settings(),
            "joint_types": list(self.joint_types),
            "contexts": self.contexts,
            "reports": [r.to_dict() for r in self.reports],
        }

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`get_extra_state` returned."""
        self.position_weight = float(state["position_weight"])
        self.starts = int(state["starts"])
        self.max_iterations = int(state["max_iterations"])
        self._given_tolerance = state["residual_tolerance"]
        self.joint_types = list(state.get("joint_types", self.joint_types))
        if int(state.get("contexts", 0)) != self.contexts:
            raise ValueError(
                f"state_dict: holds a model of {state.get('contexts', 0)} context input(s), this "
                f"one has {self.contexts}"
            )
        self.reports = [FitReport.from_dict(r) for r in state.get("reports", [])]

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
        # Factors are as large as their PSOM's basis allows: take the saved size.
        for j in range(len(self.psoms)):
            key = f"{prefix}factor_{j}"
            if key in state_dict:
                setattr(self, f"factor_{j}", torch.empty_like(state_dict[key]))
        super()._load_from_state_dict(state_dict, prefix, *args)

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the model to ``path`` (:mod:`torch_psom.io`, format version 3): per PSOM its
        bases, reference vectors, fit report and factor, and the joint types, the number of
        context inputs and the settings, as plain tensors and numbers that
        ``torch.load(weights_only=True)`` reads. A crash mid-save leaves any previous model
        there intact."""
        body = {
            "psoms": [
                {
                    "bases": [b.config() for b in p.axes],
                    "weights": p.weights.detach().cpu(),
                    "factor": getattr(self, f"factor_{j}").detach().cpu(),
                }
                for j, p in enumerate(self.psoms)
            ],
            "state": self.get_extra_state(),
        }
        return io.write(path, type(self).__name__, body)

    @classmethod
    def _build(cls, psoms: list[PSOM], **options: Any) -> Self:
        """The model of these PSOMs (each class takes them its own way)."""
        raise NotImplementedError

    @classmethod
    def load(cls, path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> Self:
        """A model written by :meth:`save` (format version 1, 2 or 3), onto ``map_location``;
        its solutions are bit-identical to the saved model's.

        Raises:
            ValueError: the file is missing, truncated or corrupted, is not a torch-psom model,
                holds another kind of model (a ClassicIK file given to ``CompositeIK.load``),
                or was written by a newer version of the format.
        """
        version, body = io.read(path, cls.__name__, "cpu")
        try:
            if version == 1:  # Lagrange nodes; reference vectors (pose, then the joints)
                psoms = [
                    PSOM(p["nodes"], p["weights"][..., :POSE_DIM], p["local"])
                    for p in body["psoms"]
                ]
                model = cls._build(psoms, **body["settings"])
            else:
                psoms, factors = [], []
                for p in body["psoms"]:
                    dtype = p["weights"].dtype
                    bases = [basis_from_config(c, dtype) for c in p["bases"]]
                    psoms.append(PSOM(bases, p["weights"]))
                    factors.append(p["factor"])
                state = body["state"]
                settings = {k: state[k] for k in Settings.__annotations__}
                model = cls._build(
                    psoms,
                    reports=[FitReport.from_dict(r) for r in state["reports"]] or None,
                    factors=factors,
                    joint_types=state["joint_types"],
                    contexts=int(state.get("contexts", 0)),
                    **settings,
                )
        except (KeyError, TypeError, ValueError, AttributeError) as error:
            raise ValueError(f"path: {str(path)!r} holds an inconsistent model: {error}") from None
        return model.to(map_location)


def _virtual_outputs(F: Tensor, F_I: Tensor) -> list[Tensor]:
    """What each virtual robot of a split outputs, from measured end frames ``F (M, 4, 4)`` and
    cut-point frames ``F_I (M, c, 4, 4)``: ``F_I1``, ``F_Ij^-1 F_I(j+1)``, ..., ``F^-1 F_Ic``."""
    outs = [F_I[:, 0]]
    outs += [invert_frames(F_I[:, j]) @ F_I[:, j + 1] for j in range(F_I.shape[1] - 1)]
    outs.append(invert_frames(F) @ F_I[:, -1])
    return outs


def _diverse(pairs: tuple[Tensor, Tensor, Tensor], k: int) -> tuple[Tensor, Tensor, Tensor]:
    """Of each target's closest pairs ``(index_a, index_b, d2)``, ``(n, K)`` each, best first,
    the ``k`` best that repeat no stored pose of a better one on either side (then the others,
    in order): the next best pairs are mostly neighbours of the best and lead to the same
    minimum."""
    ia, ib, d2 = pairs
    K = ia.shape[1]
    earlier = torch.ones(K, K, dtype=torch.bool, device=ia.device).tril(-1)
    orders = []
    for a, b in zip(ia.split(_DIVERSE_ROWS), ib.split(_DIVERSE_ROWS), strict=True):  # (r, K, K)
        repeats = ((a[:, :, None] == a[:, None, :]) | (b[:, :, None] == b[:, None, :])) & earlier
        orders.append(repeats.any(-1).to(torch.int8).argsort(dim=1, stable=True)[:, :k])
    order = torch.cat(orders)
    return ia.gather(1, order), ib.gather(1, order), d2.gather(1, order)


def _end_frame(frames: list[Tensor], right: bool) -> Tensor:
    """The end frame from the PSOMs' output frames: ``F_I1 (F_I1^-1 F_I2) ... (F^-1 F_Ic)^-1``,
    or the classic PSOM's own."""
    out = frames[0]
    for f in frames[1 : len(frames) - 1 if right else len(frames)]:
        out = out @ f
    return out @ invert_frames(frames[-1]) if right else out


def _product_points(psoms: Sequence[PSOM]) -> Tensor:
    """The joints of every combination of the PSOMs' anchors, first PSOM slowest:
    ``(A_1 ... A_k, m_1 + ... + m_k)``."""
    points = psoms[0].anchor_points()
    for p in psoms[1:]:
        more = p.anchor_points()
        points = torch.cat(
            [points.repeat_interleave(more.shape[0], 0), more.repeat(points.shape[0], 1)], 1
        )
    return points


def _composed_vectors(psoms: Sequence[PSOM], points: Sequence[Tensor]) -> Tensor:
    """The pose vectors of ``N_1 ... N_k`` over every combination of the points ``(S_j, m_j)``
    of each PSOM, first PSOM slowest: ``(S_1 ... S_k, 9)``."""
    out = psoms[0](points[0])[:, :POSE_DIM]
    for p, s in zip(psoms[1:], points[1:], strict=True):
        more = p(s)[:, :POSE_DIM]
        out = compose_vectors(
            out.repeat_interleave(more.shape[0], 0), more.repeat(out.shape[0], 1)
        )[0]
    return out


def _cell_centres(psom: PSOM) -> Tensor:
    """The centres of the anchor grid's cells (at most 16 per axis): ``(S, m)``."""
    centres = []
    for a in psom.anchor_axes():
        mid = (a[1:] + a[:-1]) / 2
        centres.append(mid[torch.linspace(0, mid.shape[0] - 1, min(mid.shape[0], 16)).long()])
    return grid_points(centres).reshape(-1, psom.dim)


def _orthonormality_defect(psom: PSOM) -> float:
    """Largest ``|[y z]^T [y z] - I|`` of the interpolated rotation columns at the centres of
    the anchor grid's cells."""
    columns = psom(_cell_centres(psom))[:, 3:9].unflatten(-1, (2, 3))  # (N, 2, 3): y and z
    eye = torch.eye(2, dtype=columns.dtype, device=columns.device)
    return float((columns @ columns.mT - eye).abs().amax())


def _check_in_ranges(name: str, values: Tensor, ranges: Tensor, what: str) -> None:
    """Refuse ``values: (M, k)`` outside ``ranges: (k, 2)`` (to a relative 1e-9), naming the
    first row and column outside and how many rows are."""
    lower, upper = ranges.unbind(-1)
    slack = _RANGE_SLACK * (upper - lower)
    outside = (values < lower - slack) | (values > upper + slack)
    if bool(outside.any()):
        row, j = (int(v) for v in torch.nonzero(outside)[0])
        raise ValueError(
            f"{name}: row {row} has {what} {j + 1} = {float(values[row, j]):.10g}, outside the "
            f"learned range [{float(lower[j]):.10g}, {float(upper[j]):.10g}] "
            f"({int(outside.any(-1).sum())} row(s) outside): refused, not extrapolated"
        )


def _check_psom(name: str, psom: object) -> PSOM:
    if not isinstance(psom, PSOM):
        raise TypeError(f"{name}: expected a PSOM, got {type(psom).__name__}")
    if psom.out_features != POSE_DIM:
        raise ValueError(
            f"{name}: expected reference vectors of {POSE_DIM} components (a pose vector: "
            f"position, then the last two rotation columns), got {psom.out_features}"
        )
    return psom


def _check_measurements(
    joints: object, frames: dict[str, object]
) -> tuple[Tensor, dict[str, Tensor]]:
    joints = check_tensor("joints", joints, (None, None))
    M = joints.shape[0]
    checked = {}
    for name, T in frames.items():
        if isinstance(T, Tensor) and T.ndim >= 3 and T.shape[0] != M:
            raise ValueError(
                f"{name}: expected one frame per row of joints ({M}), got {T.shape[0]}"
            )
        if isinstance(T, Tensor) and T.ndim == 4:  # (M, c, 4, 4): several cut points
            check_tensor(name, T, (M, None, 4, 4))
            check_frames(name, T.reshape(-1, 4, 4))
            checked[name] = T
        else:
            checked[name] = check_frames(name, T, M)
        check_like(name, checked[name], joints, "joints")
    return joints, checked


def _learned_ranges(
    joints: Tensor, ranges: Tensor | Sequence[Sequence[float]] | None, types: Sequence[str]
) -> Tensor:
    """``(n, 2)``: the given ranges (checked to hold every movement) or the joints' spans."""
    n = joints.shape[1]
    if ranges is None:
        low, high = joints.amin(0), joints.amax(0)
        flat = torch.nonzero(high <= low)
        if flat.numel():
            j = int(flat[0, 0])
            raise ValueError(
                f"joints: joint {j + 1} takes one value only ({float(low[j]):.6g}): nothing to "
                "learn along it"
            )
        return torch.stack([low, high], -1)
    table = torch.as_tensor(ranges, dtype=joints.dtype, device=joints.device)
    check_tensor("ranges", table, (n, 2))
    bad = torch.nonzero(table[:, 0] >= table[:, 1])
    if bad.numel():
        j = int(bad[0, 0])
        raise ValueError(f"ranges: expected low < high, got joint {j + 1}: {table[j].tolist()}")
    slack = _RANGE_SLACK * (table[:, 1] - table[:, 0])
    outside = (joints < table[:, 0] - slack) | (joints > table[:, 1] + slack)
    if bool(outside.any()):
        row, j = (int(v) for v in torch.nonzero(outside)[0])
        raise ValueError(
            f"joints: row {row} has joint {j + 1} = {float(joints[row, j]):.6g}, outside the "
            f"given range {table[j].tolist()} ({int(outside.any(-1).sum())} row(s) outside)"
        )
    return table


def _check_fit_context(context: object, joints: Tensor) -> Tensor | None:
    """The movements' context inputs as ``(M, p)``, each taking at least two values."""
    if context is None:
        return None
    M = joints.shape[0]
    values = check_tensor("context", context)
    if values.ndim == 1:
        values = values[:, None]
    check_tensor("context", values, (M, None))
    check_like("context", values, joints, "joints")
    flat = torch.nonzero(values.amax(0) <= values.amin(0))
    if flat.numel():
        i = int(flat[0, 0])
        raise ValueError(
            f"context: input {i + 1} takes one value only ({float(values[0, i]):.6g}): nothing "
            "to learn along it; measure the movements at two or more values"
        )
    return values


def _types(joint_types: Sequence[str] | None, n: int) -> list[str]:
    types = ["revolute"] * n if joint_types is None else list(joint_types)
    if len(types) != n or any(t not in ("revolute", "prismatic") for t in types):
        raise ValueError(
            f"joint_types: expected {n} of 'revolute' or 'prismatic' (one per joint), got {types}"
        )
    return types


def _slice_option(name: str, value: Any, columns: slice, n: int) -> Any:
    """A per-joint option (a sequence of ``n``) cut to one PSOM's joints; others as they are."""
    if isinstance(value, (int, float)) or value is None:
        return value
    values = list(value)
    if len(values) != n:
        raise ValueError(
            f"{name}: expected an int or {n} values (one per joint), got {len(values)}"
        )
    return values[columns]


class _Fit(TypedDict, total=False):
    """The basis options of ``fit`` (see :meth:`CompositeIK.fit`)."""

    basis: str | None
    degree: int | Sequence[int] | None
    context_degree: int | Sequence[int] | None
    nodes: int | Sequence[int] | Sequence[Tensor] | None
    local: int | None
    ridge: float
    tolerance: float


def _fit_parts(
    joints: Tensor,
    outputs: list[Tensor],
    columns: list[slice],
    names: list[str],
    ranges: Tensor,
    types: list[str],
    position_weight: float,
    options: _Fit,
    context: Tensor | None,
) -> tuple[list[PSOM], list[FitReport], list[Tensor]]:
    """Fit one PSOM per virtual robot: joints ``columns[j]`` (and ``context (M, p)``) -> pose
    vectors of ``outputs[j]``."""
    n = joints.shape[1]
    metric = joints.new_ones(POSE_DIM)
    metric[:3] = position_weight
    psoms, reports, factors = [], [], []
    for c, out, name in zip(columns, outputs, names, strict=True):
        axes = [
            Axis(types[j], float(ranges[j, 0]), float(ranges[j, 1]), f"joint {j + 1}")
            for j in range(n)[c]
        ]
        for axis in axes:
            too_wide = axis.kind == "revolute" and axis.high - axis.low > 2 * math.pi + 1e-9
            if too_wide and options.get("basis") == "lagrange":
                raise ValueError(
                    f"ranges: {axis.name} spans {math.degrees(axis.high - axis.low):.0f} deg, "
                    "more than one turn: a Lagrange basis over it would learn the same poses "
                    "again and again; learn at most one turn, or use basis='fourier' (periodic)"
                )
        if context is not None:
            axes += [
                Axis("context", float(v.min()), float(v.max()), f"context {i + 1}")
                for i, v in enumerate(context.unbind(-1))
            ]
        fitted = fit_psom(
            _LearnedIK._inputs(joints, c, context),
            frame_to_vector(out),
            axes,
            what=name,
            metric=metric,
            basis=options.get("basis"),
            degree=_slice_option("degree", options.get("degree"), c, n),
            context_degree=options.get("context_degree"),
            nodes_=_slice_option("nodes", options.get("nodes"), c, n),
            local=options.get("local"),
            ridge=float(options.get("ridge", 0.0)),
            tolerance=float(options.get("tolerance", 1e-6)),
        )
        psoms.append(fitted.psom)
        reports.append(fitted.report)
        factors.append(fitted.factor)
    return psoms, reports, factors


class ClassicIK(_LearnedIK):
    """Algorithm 1: one PSOM over all ``n`` joints mapping them to the end pose ``F``.

    Args:
        psom: a PSOM over the ``n`` joints with pose-vector reference vectors
            ``(P_1, ..., P_n, 9)``.
        reports, factors, joint_types, contexts: see :class:`_LearnedIK` (set by :meth:`fit`).
        settings: see :class:`Settings`.

    Build from measurements with :meth:`fit`.
    """

    def __init__(
        self,
        psom: PSOM,
        *,
        reports: Sequence[FitReport] | None = None,
        factors: Sequence[Tensor] | None = None,
        joint_types: Sequence[str] | None = None,
        contexts: int = 0,
        **settings: Unpack[Settings],
    ) -> None:
        super().__init__(
            [_check_psom("psom", psom)], reports=reports, factors=factors,
            joint_types=joint_types, contexts=contexts, **settings,
        )  # fmt: skip

    @property
    def psom(self) -> PSOM:
        """The PSOM over all joints."""
        return self.psoms[0]

    @classmethod
    def _build(cls, psoms: list[PSOM], **options: Any) -> Self:
        (psom,) = psoms
        return cls(psom, **options)

    @property
    def fit_report(self) -> FitReport | None:
        """How the PSOM was fitted: the basis chosen and the leave-one-out errors."""
        return self.reports[0] if self.reports else None

    @classmethod
    def fit(
        cls,
        joints: Tensor,
        end_poses: Tensor,
        *,
        ranges: Tensor | Sequence[Sequence[float]] | None = None,
        joint_types: Sequence[str] | None = None,
        context: Tensor | None = None,
        **options: Unpack[_FitAndSettings],
    ) -> ClassicIK:
        """Learn from movements of the arm: any set of them (a full grid, a grid with repeats
        or gaps, scattered movements), the end frame measured in each.

        Args:
            joints: ``(M, n)`` joint values of the movements, rows in any order.
            end_poses: ``(M, 4, 4)`` the measured end-effector frames ``F``.
            ranges: ``(n, 2)`` the learned ranges; the joints' spans if None.
            joint_types: ``"revolute"``/``"prismatic"`` per joint; all revolute if None.
            context: ``(M,)`` or ``(M, p)`` context inputs of each movement (see
                :meth:`CompositeIK.fit`).
            options: the basis (see :meth:`CompositeIK.fit`) and :class:`Settings`.

        Raises:
            ValueError: too few or badly placed movements for the basis, bad shapes and frames.
        """
        joints, frames = _check_measurements(joints, {"end_poses": end_poses})
        n = joints.shape[1]
        types = _types(joint_types, n)
        table = _learned_ranges(joints, ranges, types)
        fit_options, settings = _split_options(options)
        weight = float(settings.get("position_weight", 4.0))
        values = _check_fit_context(context, joints)
        psoms, reports, factors = _fit_parts(
            joints, [frames["end_poses"]], [slice(0, n)], ["the arm"], table, types,
            weight, fit_options, values,
        )  # fmt: skip
        return cls(
            psoms[0], reports=reports, factors=factors, joint_types=types,
            contexts=0 if values is None else values.shape[1], **settings,
        )  # fmt: skip


class CompositeIK(_LearnedIK):
    """Algorithm 2: the arm cut at links ``k_1 < ... < k_c`` into ``c + 1`` virtual robots,
    one PSOM each.

    Args:
        psoms: the PSOMs in joint order, pose-vector reference vectors ``(..., 9)``: the first
            maps joints ``1..k_1`` to ``F_I1``, middle ones ``k_j+1..k_(j+1)`` to
            ``F_Ij^-1 F_I(j+1)``, the last ``k_c+1..n`` to ``F^-1 F_Ic``.
        reports, factors, joint_types, contexts: see :class:`_LearnedIK` (set by :meth:`fit`).
        settings: see :class:`Settings`.

    Build from measurements with :meth:`fit`.
    """

    _right = True

    def __init__(
        self,
        *psoms: PSOM,
        reports: Sequence[FitReport] | None = None,
        factors: Sequence[Tensor] | None = None,
        joint_types: Sequence[str] | None = None,
        contexts: int = 0,
        **settings: Unpack[Settings],
    ) -> None:
        if len(psoms) < 2:
            raise ValueError(f"psoms: expected at least 2 PSOMs (one cut), got {len(psoms)}")
        checked = [_check_psom(f"psoms[{j}]", p) for j, p in enumerate(psoms)]
        for j, p in enumerate(checked[1:], start=1):
            check_like(f"psoms[{j}].weights", p.weights, checked[0].weights, "psoms[0].weights")
        super().__init__(
            checked, reports=reports, factors=factors, joint_types=joint_types,
            contexts=contexts, **settings,
        )  # fmt: skip

    @classmethod
    def _build(cls, psoms: list[PSOM], **options: Any) -> Self:
        return cls(*psoms, **options)

    @property
    def psom_a(self) -> PSOM:
        """The first virtual robot's PSOM (joints ``1..k_1``)."""
        return self.psoms[0]

    @property
    def psom_b(self) -> PSOM:
        """The last virtual robot's PSOM (joints ``k_c+1..n``)."""
        return self.psoms[-1]

    @property
    def cuts(self) -> tuple[int, ...]:
        """The links cut, ``(k_1, ..., k_c)``."""
        return tuple(c.stop for c in self._columns()[:-1])

    @property
    def k(self) -> int:
        """The number of joints of the first virtual robot (the single cut's ``k``)."""
        return self.cuts[0]

    @property
    def fit_reports(self) -> list[FitReport]:
        """How each PSOM was fitted: the basis chosen and the leave-one-out errors."""
        return list(self.reports)

    @classmethod
    def fit(
        cls,
        joints: Tensor,
        end_poses: Tensor,
        mid_poses: Tensor,
        k: int | None = None,
        *,
        cuts: Sequence[int] | None = None,
        ranges: Tensor | Sequence[Sequence[float]] | None = None,
        joint_types: Sequence[str] | None = None,
        context: Tensor | None = None,
        **options: Unpack[_FitAndSettings],
    ) -> CompositeIK:
        """Learn every virtual robot from movements of the real arm: any set of them (a paired
        grid, with repeats or gaps, jittered, scattered), ``F`` and ``F_I`` measured in each.

        Args:
            joints: ``(M, n)`` joint values of the movements, rows in any order.
            end_poses: ``(M, 4, 4)`` the measured end-effector frames ``F``.
            mid_poses: ``(M, 4, 4)`` the measured frames ``F_I`` of the point ``I`` on link
                ``k``, or ``(M, c, 4, 4)`` for ``cuts``.
            k: the link cut, ``1 <= k <= n - 1``; or ``cuts=(k_1, ..., k_c)``.
            cuts: strictly increasing links to cut at.
            ranges: ``(n, 2)`` the learned ranges; the joints' spans if None.
            joint_types: ``"revolute"``/``"prismatic"`` per joint; all revolute if None.
            context: ``(M,)`` or ``(M, p)`` inputs that are not joints but change the arm's
                poses (payload in kg, temperature, ...), measured with each movement: every
                virtual robot gets them as its last axes, with a polynomial basis whose degree
                the leave-one-out error chooses per axis (up to one less than the distinct
                values seen along it, at most 3) unless ``context_degree=`` (an int or one per
                context axis) is given. Their learned ranges are the
                values' spans (:attr:`context_ranges`); :meth:`solve`, :meth:`validate` and
                :meth:`update` then take the values of each target or movement.
            options: the basis and the solve settings (:class:`Settings`). The basis:
                ``basis=None`` (default) chooses per virtual robot by leave-one-out error among
                ``"fourier"`` degrees 1-3 and, on a grid, the Lagrange basis of its nodes, and
                records the choice (:attr:`fit_reports`). ``basis="fourier"`` with ``degree=``
                (an int or one per joint): trigonometric on revolute joints, polynomial on
                prismatic ones; degree 1 is exact for a rigid arm. ``basis="lagrange"`` with
                ``nodes=`` (``None``: the grid's own; an int or one per joint: Chebyshev nodes
                over the ranges; or node tensors) and ``local=`` (the paper's LPSOM: 4).
                ``ridge=`` regularises; ``tolerance=`` (radians) groups grid nodes.

        Raises:
            ValueError: too few or badly placed movements (naming the joints or regions that
                lack data, and how many movements the basis needs), cuts out of range, or bad
                shapes and frames.
        """
        joints, frames = _check_measurements(
            joints, {"end_poses": end_poses, "mid_poses": mid_poses}
        )
        n = joints.shape[1]
        chosen = check_cuts(k, cuts, n)
        F, F_I = frames["end_poses"], frames["mid_poses"]
        if F_I.ndim == 3:
            F_I = F_I[:, None]
        if F_I.shape[1] != len(chosen):
            raise ValueError(
                f"mid_poses: expected one frame per cut ({len(chosen)}), got {F_I.shape[1]}"
            )
        types = _types(joint_types, n)
        table = _learned_ranges(joints, ranges, types)
        bounds = [0, *chosen, n]
        columns = [slice(a, b) for a, b in itertools.pairwise(bounds)]
        names = _part_names(len(columns))
        outputs = _virtual_outputs(F, F_I)
        fit_options, settings = _split_options(options)
        weight = float(settings.get("position_weight", 4.0))
        values = _check_fit_context(context, joints)
        psoms, reports, factors = _fit_parts(
            joints, outputs, columns, names, table, types, weight, fit_options, values
        )
        return cls(
            *psoms, reports=reports, factors=factors, joint_types=types,
            contexts=0 if values is None else values.shape[1], **settings,
        )  # fmt: skip


class _FitAndSettings(_Fit, Settings, total=False):
    """The keyword options of ``fit``: the basis (:class:`_Fit`) and :class:`Settings`."""


def _split_options(options: Mapping[str, Any]) -> tuple[_Fit, Settings]:
    """Basis options and solve settings; anything else is refused by the model's constructor."""
    fit_keys = set(_Fit.__annotations__)
    fit = _Fit(**{k: v for k, v in options.items() if k in fit_keys})  # type: ignore[typeddict-item]
    settings = Settings(**{k: v for k, v in options.items() if k not in fit_keys})  # type: ignore[typeddict-item]
    return fit, settings


def _part_names(count: int) -> list[str]:
    """The virtual robots' names: A and B for one cut, numbered otherwise."""
    if count == 2:
        return ["robot A", "robot B"]
    return [f"virtual robot {j + 1}" for j in range(count)]
