"""The solve driver: batches in bounded chunks, the first start and the further starts of each
target (multistart Levenberg-Marquardt), the posture phases, and the short solve of targets
beyond the stored poses' cover.

A chunk's first start is the closest pair of stored poses (or the caller's ``initial``); a
target it leaves unreached gets further starts spread over distinct stored poses. Where such
may follow, every start is given up once its progress is slow
(:data:`~torch_psom.ik.criteria.SLOW`). With a posture
the first start is two solves: toward the posture with a regulariser, then without it from
there (both run to their end).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from torch_psom._checks import check_inside, check_like, check_tensor
from torch_psom.fit import FitReport
from torch_psom.ik.criteria import (
    COVER_SAFETY,
    RESTART_SLACK,
    Criteria,
    cover,
    explained_cost,
    floors,
    reach_defect,
    slow_progress,
    verdict,
)
from torch_psom.ik.relation import Relation
from torch_psom.ik.results import IKResult
from torch_psom.ik.settings import Settings
from torch_psom.ik.starts import StoredPoses
from torch_psom.logs import SolveLog
from torch_psom.multistart import multistart
from torch_psom.solve import (
    LMResult,
    ResidualFn,
    StepFn,
    default_tolerances,
    levenberg_marquardt,
)

if TYPE_CHECKING:
    from torch_psom.ik.compiled import Steps

# Targets solved together. Memory grows with the chunk, not the batch (about 7 kB per target
# for CompositeIK at 512 movements and 18 kB for ClassicIK at 4096), so at most ~300 MB.
SOLVE_CHUNK = 2**14
# Solver iterations given to a target beyond the stored poses' cover: enough to return the
# closest solution near the closest pair of stored poses.
BEYOND_COVER_ITERATIONS = 10
# The solver's first damping (relative to diag(J^T J)) from the closest pairs, and from a
# warm start, which is near its solution.
COLD_DAMPING = 1e-3
WARM_DAMPING = 1e-8

# A posture: preferred joints (b, n) and the regulariser's weight.
Posture = tuple[Tensor, float]


@dataclass
class Setup:
    """What a solve reads of a model, gathered once per state of its PSOMs (and per context
    value): the relation, the criteria, the settings, and, when first needed, the stored poses
    and the cover."""

    relation: Relation
    criteria: Criteria
    starts: int
    max_iterations: int

    @classmethod
    def of(cls, relation: Relation, reports: Sequence[FitReport], settings: Settings) -> Setup:
        """The setup of ``relation`` whose PSOMs were fitted as ``reports`` say (empty: built
        by hand), with ``settings`` whose starts are resolved (an int)."""
        defect = reach_defect([part.psom for part in relation.parts], reports)
        starts = settings["starts"]
        assert starts is not None
        return cls(
            relation,
            Criteria(defect, settings["residual_tolerance"]),
            starts,
            settings["max_iterations"],
        )

    @cached_property
    def stored(self) -> StoredPoses:
        """The stored poses, searched for starts."""
        return StoredPoses.of(self.relation)

    @cached_property
    def cover(self) -> float:
        """:func:`~torch_psom.ik.criteria.cover` of the relation."""
        return cover(self.relation)

    @property
    def patient(self) -> bool:
        """Whether starts give up on slow progress: where further starts may follow (with one
        start, as the paper's, it runs to its end)."""
        return self.starts > 1


def solve_batch(
    groups: Sequence[tuple[Setup, Tensor]],
    targets: Tensor,
    log: SolveLog | None,
    initial: Tensor | None,
    posture: Posture | None,
    steps: Steps | None = None,
) -> IKResult:
    """Solve ``targets (N, 4, 4)``, the rows of each group with its setup (one per context
    value), from ``initial (N, n)`` and toward ``posture`` (as :func:`solve_chunk` takes them,
    and its compiled ``steps``), in chunks of at most ``SOLVE_CHUNK`` targets: a flat
    :class:`IKResult`."""
    solved, order = [], []
    for setup, rows in groups:
        for r in rows.split(SOLVE_CHUNK):
            solved.append(
                solve_chunk(
                    setup,
                    targets[r],
                    log,
                    None if initial is None else initial[r],
                    None if posture is None else (posture[0][r], posture[1]),
                    steps=steps,
                )
            )
            order.append(r)
    if len(solved) == 1:  # one chunk of one group: the targets in their own order
        return solved[0]
    return IKResult.cat(solved, torch.cat(order).argsort())


def target_joints(name: str, value: object, batch: tuple[int, ...], n: int, ref: Tensor) -> Tensor:
    """Joints given with targets of batch dims ``batch`` (a start, a posture) for an arm of
    ``n`` joints: ``(N, n)``, from ``(*batch, n)`` or one ``(n,)`` for all, in the dtype and on
    the device of ``ref``. Whether they are finite and lie in the learned ranges is checked
    where they are solved (:func:`check_joints`)."""
    one = isinstance(value, Tensor) and tuple(value.shape) == (n,)
    checked = check_tensor(name, value, (n,) if one else (*batch, n), finite=False)
    check_like(name, checked, ref, "the model's buffers")
    return checked.expand(math.prod(batch), n) if one else checked.reshape(-1, n)


def check_joints(joints: dict[str, Tensor], ranges: Tensor) -> None:
    """Refuse any of the named ``joints`` ``(N, n)`` (``initial``, ``posture``) that are not
    finite, and warn where they lie outside the learned ``ranges (n, 2)``, which the solve
    keeps to."""
    for name, values in joints.items():
        check_tensor(name, values)
        check_inside(
            name, values, ranges, "joint",
            then=": the solve keeps to the learned ranges (radians? a turn off?)", refuse=False,
        )  # fmt: skip


def pose_residual(relation: Relation, targets: Tensor) -> ResidualFn:
    """The pose residual of ``relation`` for ``targets (B, 4, 4)``, batch-indexed: rows
    ``index`` of ``x (b, n)`` are targets ``index`` (the solver's working set)."""
    return lambda x, index: relation.residual(x, targets[index])


def toward(residual: ResidualFn, preferred: Tensor, root_w: float | Tensor) -> ResidualFn:
    """``residual`` with the regulariser ``root_w (x - preferred[index])`` appended
    (``root_w``: the root of the posture weight, ``preferred (B, n)``), and its Jacobian."""

    def leaning(x: Tensor, index: Tensor) -> tuple[Tensor, Tensor]:
        r, J = residual(x, index)
        n = x.shape[1]
        eye = root_w * torch.eye(n, dtype=x.dtype, device=x.device).expand(x.shape[0], n, n)
        return torch.cat([r, root_w * (x - preferred[index])], -1), torch.cat([J, eye], 1)

    return leaning


def solve_chunk(
    setup: Setup,
    targets: Tensor,
    log: SolveLog | None,
    initial: Tensor | None,
    posture: Posture | None,
    first: LMResult | None = None,
    steps: Steps | None = None,
) -> IKResult:
    """Solve ``targets: (b, 4, 4)`` from ``initial (b, n)`` or the closest pairs, toward
    ``posture = (joints (b, n), weight)`` if given, by multistart Levenberg-Marquardt: a flat
    :class:`IKResult`. ``first``: the first start's result, already run (by the compiled solve;
    with ``posture``, its two solves'). ``steps``: the solver's iteration compiled (the
    regularised solve toward a posture stays eager); None: eager."""
    relation, criteria = setup.relation, setup.criteria
    search = setup.stored.search(targets, relation.root_p, setup.starts)
    b, n = targets.shape[0], relation.lower.shape[0]
    everyone = torch.arange(b, device=targets.device)
    lower, upper = relation.lower, relation.upper
    floor, rounding = floors(targets, relation.root_p)
    options: dict[str, Any] = {
        "max_iterations": setup.max_iterations,
        # A warm start is near its solution: Gauss-Newton steps from the first.
        "initial_damping": COLD_DAMPING if initial is None else WARM_DAMPING,
        **default_tolerances(targets.dtype),
    }
    defect = float(criteria.defect)

    # Beyond the cover: the closest pair of stored poses is farther apart than the stored
    # poses cover the reach of the model. Those get a short solve to their closest solution.
    beyond = torch.zeros(b, dtype=torch.bool, device=targets.device)
    reach = COVER_SAFETY * setup.cover
    if initial is None:
        beyond = search.closest(everyone) > reach
    hopeless = torch.nonzero(beyond).squeeze(1)
    hopeful = torch.nonzero(~beyond).squeeze(1)
    # Every start gives up on slow progress where further starts may follow (a first start
    # held at a joint limit ran to the iteration limit: over a Panda's limits, 37 of 1000
    # did); the further ones start cold.
    patience: dict[str, Any] = {}
    if setup.patient:
        patience.update(slow_progress(defect, rounding[hopeful]))
    explore = {"initial_damping": COLD_DAMPING}

    def on(rows: Tensor) -> ResidualFn:
        """The pose residual of the targets ``rows`` of the chunk, batch-indexed."""
        return pose_residual(relation, targets[rows])

    def stepped(rows: Tensor) -> StepFn | None:
        """The solver's iteration of the targets ``rows`` of the chunk, compiled (or None)."""
        return None if steps is None else steps.on(relation, targets[rows])

    def reached(x: Tensor, rows: Tensor, slack: float) -> Tensor:
        return criteria.reached(relation, x, targets[rows], rounding[rows], slack)

    def starts(rows: Tensor, count: int) -> tuple[Tensor, Tensor]:
        """The starting joints of the targets ``hopeful[rows]`` and which are worth a solve:
        a start farther from the target than the stored poses cover the model's reach
        cannot be the start nearest a solution."""
        if initial is None:
            points, distance = search.starts(hopeful[rows], count)
            return points, distance <= reach
        warm = initial[rows, None]
        if count == 1:
            return warm, torch.ones_like(warm[..., 0], dtype=torch.bool)
        points, distance = search.starts(rows, count - 1)
        worth = torch.cat([torch.ones_like(distance[:, :1], dtype=torch.bool),
                           distance <= reach], 1)  # fmt: skip
        return torch.cat([warm, points], 1), worth

    def solved(result: LMResult, rows: Tensor) -> Tensor:
        """Whether ``result`` solves the targets ``hopeful[rows]``: it reaches them, or they
        lie beyond the cover (judged here where warm starts made no search so far)."""
        done = reached(result.x, hopeful[rows], RESTART_SLACK)
        if initial is not None:
            lost = torch.nonzero(~done).squeeze(1)
            if lost.numel() > 0:
                far = search.closest(hopeful[rows[lost]]) > reach
                beyond[hopeful[rows[lost[far]]]] = True
                done[lost[far]] = True
        return done

    choose = None
    if posture is not None:
        preferred = posture[0]

        def nearest(rows: Tensor, points: Tensor, costs: Tensor) -> Tensor:
            """Of the starts that reach the target, the one nearest the posture; else the
            lowest cost."""
            r, c, m = points.shape
            near = reached(points.reshape(r * c, m), hopeful[rows].repeat_interleave(c),
                           RESTART_SLACK).reshape(r, c)  # fmt: skip
            distance = (points - preferred[hopeful[rows], None]).square().sum(-1)
            score = torch.where(near, distance, math.inf)
            return torch.where(near.any(1), score.argmin(1), costs.argmin(1))

        choose = nearest

    callback = None
    if log is not None:
        callback = log.new_chunk(lambda x, cost: reached(x, hopeful, 4.0))
    x = torch.empty(b, n, dtype=targets.dtype, device=targets.device)
    status = torch.empty(b, dtype=torch.long, device=targets.device)
    iterations = torch.zeros(b, dtype=torch.long, device=targets.device)
    restarted = torch.zeros(b, dtype=torch.bool, device=targets.device)
    if hopeful.numel() > 0:
        if first is not None:
            first = first.rows(hopeful)
        elif posture is not None:  # the first start toward the posture, then without it
            everyone_hopeful = torch.arange(hopeful.numel(), device=targets.device)
            x0 = starts(everyone_hopeful, 1)[0][:, 0]
            leaning = levenberg_marquardt(
                toward(on(hopeful), posture[0][hopeful], math.sqrt(posture[1])), x0, lower,
                upper, cost_tolerance=floor[hopeful], callback=callback, **options,
            )  # fmt: skip
            settle = explained_cost(
                relation, criteria, leaning.x, targets[hopeful], floor[hopeful], rounding[hopeful]
            )
            first = levenberg_marquardt(
                on(hopeful), leaning.x, lower, upper, cost_tolerance=settle,
                rounding_cost=floor[hopeful], step=stepped(hopeful), **options,
            )  # fmt: skip
            first.iterations += leaning.iterations
        result, again = multistart(
            on(hopeful), starts, setup.starts, solved, lower, upper,
            cost_tolerance=floor[hopeful], callback=callback, explore=explore, first=first,
            choose=choose, steps=lambda rows: stepped(hopeful[rows]),
            **options, **patience,
        )  # fmt: skip
        x[hopeful], status[hopeful] = result.x, result.status
        iterations[hopeful], restarted[hopeful] = result.iterations, again
    if hopeless.numel() > 0:
        short = levenberg_marquardt(
            on(hopeless), search.starts(hopeless, 1)[0][:, 0], lower, upper,
            cost_tolerance=floor[hopeless], step=stepped(hopeless),
            **{**options, "max_iterations": BEYOND_COVER_ITERATIONS},
        )  # fmt: skip
        x[hopeless], status[hopeless] = short.x, short.status
        iterations[hopeless] = short.iterations

    judged = verdict(relation, criteria, x, targets, status, beyond, rounding)
    return IKResult(x, *judged[:-1], iterations, restarted)
