"""When a target counts as reached, when it is out of reach, and how a solve ended: the
convergence criteria and their constants, and the verdict on a solve.

A learned model is not exactly rigid: interpolated rotation columns are not exactly
orthonormal, and a fit has an error. So a target is reached when what is left is what the
model's non-rigidity and error explain, not when it is zero (:meth:`Criteria.tolerance`). How
far apart the stored poses may be at a reachable target is the model's *cover*
(:func:`cover`); farther is out of reach.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple, TypedDict

import torch
from torch import Tensor

from torch_psom.fit import FitReport
from torch_psom.grid import grid_points
from torch_psom.ik.relation import Relation, composed_vectors
from torch_psom.ik.results import IKStatus
from torch_psom.pose import frame_errors, pose_vectors
from torch_psom.psom import PSOM
from torch_psom.solve import Status, rounding_floor

# A target is judged out of reach (beyond the cover) when its closest pair of stored poses is
# farther apart than this many times the distance within which the stored poses were seen to
# cover the model's reach: a safety on a sampled measure, not a bound.
COVER_SAFETY = 1.25
# A start stops once a step lowers its cost by less than this fraction: converging to a
# solution gains far more per step, while near a minimum of nonzero cost (a false minimum, a
# target out of reach, a joint held at its limit) the progress is that slow; the verdict then
# judges where it stopped, and further starts follow where it is not reached. At 1e-2, starts
# drawn to a Panda's singular false minima crept on for dozens of iterations each, in chains of
# rounds that set its batch's time (1000 targets over its limits, one process: 1,777 against
# 2,988 solves/s at 0.1, 13.3 % of targets given further starts against 11.4 %).
SLOW = 0.1
# ... when its residual is this many times above what the model's non-rigidity explains.
FAR = 100.0
# The solver stops within a few times the residual of its rounding floor: so many of those
# count as reached.
ROUNDING = 32.0
# Any residual this small is close enough (see Criteria.tolerance).
CLOSE_ENOUGH = 1e-6
# A compiled first start settles a target only this far inside the restart tolerance: compiled
# and eager rounding differ near it, and the eager solve decides the targets at the threshold.
SETTLE_MARGIN = 1e-6
# The slack of the restart decision and of the reported verdict (see Criteria.tolerance).
RESTART_SLACK = 2.0
REPORT_SLACK = 4.0
# Cell centres per axis at which a PSOM's defect and cover are measured, at most, and the
# distances the cover holds at once (32 MB).
_CENTRES = 16
_COVER_ELEMENTS = 2**22


class Criteria(NamedTuple):
    """The convergence criteria of a model.

    Attributes:
        defect: how far the model's reach may differ from the arm's (:func:`reach_defect`),
            a float or a ``()`` tensor (an input of compiled graphs).
        given: a fixed residual tolerance (the ``residual_tolerance`` setting), or None.
    """

    defect: float | Tensor
    given: float | None

    def tolerance(
        self,
        left: Tensor,
        right: Tensor,
        rounding: Tensor,
        slack: float = REPORT_SLACK,
        close_enough: float = CLOSE_ENOUGH,
    ) -> Tensor:
        """The residual ``(r,)`` below which targets whose sides are the pose vectors
        ``left, right: (r, 9)`` count as reached.

        The interpolated rotation columns are not exactly orthonormal, and no joint values can
        remove the part of the residual that a rigid motion cannot: for small defects it is
        ``||G_l - G_r||_F / 2``, with ``G = [y z]^T [y z]`` the columns' Gram matrices. At true
        solutions the residual is that value, except near singularities of the arm, where the
        model's reach folds a little differently from the arm's and a target can lie just
        outside it, by about the model's error (``defect``). False minima and unreachable
        targets leave many times more. The solver cannot resolve a residual below a few times
        its rounding (``rounding (r,)``, the residual of the cost floor
        :func:`~torch_psom.solve.rounding_floor`: ``32 eps`` times the size of the values
        compared). And a residual of ``1e-6`` (0.5 micrometre in position at the default
        weight, 6e-5 degrees) is reached whatever the model: a target on the edge of the
        reach, where the arm is singular (stretched out), is only approached slowly. So

            tolerance = max(slack / 2 * (||G_l - G_r||_F + defect) + 32 rounding, 1e-6),

        or ``given``, if set. Solves restart targets above ``slack=2`` and report those above
        ``slack=4`` unconverged.
        """
        if self.given is not None:
            return torch.full_like(rounding, self.given)
        cols_l = left[:, 3:9].unflatten(-1, (2, 3))
        cols_r = right[:, 3:9].unflatten(-1, (2, 3))
        mismatch = (cols_l @ cols_l.mT - cols_r @ cols_r.mT).flatten(1).norm(dim=-1)
        model = slack / 2 * (mismatch + self.defect) + ROUNDING * rounding
        return model.clamp_min(close_enough)

    def reached(
        self,
        relation: Relation,
        x: Tensor,
        targets: Tensor,
        rounding: Tensor,
        slack: float = REPORT_SLACK,
    ) -> Tensor:
        """Whether joints ``x (r, n)`` reach ``targets (r, 4, 4)``: ``(r,)`` bool."""
        left, right, _, _ = relation.poses(x, targets, False)
        residual = (relation.root_p * (left - right)).norm(dim=-1)
        return residual <= self.tolerance(left, right, rounding, slack)


def explained_cost(
    relation: Relation, criteria: Criteria, x: Tensor, targets: Tensor, floor: Tensor,
    rounding: Tensor,
) -> Tensor:  # fmt: skip
    """The cost ``(r,)`` at which the solve after a posture's (from its end ``x (r, n)``)
    stops: the residual the model's non-rigidity and error explain (:meth:`Criteria.tolerance`
    with slack 1 and no floor of its own), at least the rounding floor ``floor (r,)``. Below it
    only the part of the residual that no joint values remove goes down, and chasing it slides a
    redundant arm along its self-motion (on a noisy iiwa model: a median 0.18 rad from where
    the posture solve put it, against 1e-4 rad with this stop); on an exact model it is the
    rounding floor."""
    left, right, _, _ = relation.poses(x, targets, False)
    explained = criteria.tolerance(left, right, rounding, slack=1.0, close_enough=0.0)
    return torch.maximum(floor, 0.5 * explained.square())


class Patience(TypedDict):
    """Keyword arguments of :func:`~torch_psom.solve.levenberg_marquardt` set by
    :func:`slow_progress`."""

    reduction_tolerance: float
    reduction_floor: Tensor


def slow_progress(defect: float | Tensor, rounding: Tensor) -> Patience:
    """The solver's options that give up a start making slow progress (``SLOW``) far above
    what interpolation explains for each target and what counts as reached at the least:
    ``FAR`` times the model's ``defect`` and its own ``rounding (b,)`` (:func:`floors`; so its
    flags cannot depend on its batch-mates), at least ``FAR`` times ``CLOSE_ENOUGH`` (below
    it a start goes on to its rounding floor however slowly: one stopped there, near a
    singularity, is reached but 5e-4 mm off), as keyword arguments of
    :func:`~torch_psom.solve.levenberg_marquardt`."""
    explained = (defect + ROUNDING * rounding).clamp_min(CLOSE_ENOUGH)
    return Patience(reduction_tolerance=SLOW, reduction_floor=0.5 * (FAR * explained).square())


def floors(targets: Tensor, root_p: Tensor) -> tuple[Tensor, Tensor]:
    """The cost floor of each target ``(b, 4, 4)`` (:func:`~torch_psom.solve.rounding_floor`
    of the pose vectors its residual compares, weighted by ``root_p (9,)`` squared) and that
    floor's residual: ``(b,)`` twice."""
    floor = rounding_floor(pose_vectors(targets), root_p.square())
    return floor, (2 * floor).sqrt()


class Verdict(NamedTuple):
    """How a chunk's solve ended, per target (``(b,)`` each): the
    :class:`~torch_psom.ik.results.IKResult` fields it judges, and whether the target counts
    as reached for the restart decision (``settled``: judged with the restart slack,
    ``SETTLE_MARGIN`` inside it)."""

    converged: Tensor
    status: Tensor
    position_mm: Tensor
    orientation_deg: Tensor
    residual: Tensor
    tolerance: Tensor
    settled: Tensor


def verdict(
    relation: Relation,
    criteria: Criteria,
    x: Tensor,
    targets: Tensor,
    status: Tensor,
    beyond: Tensor,
    rounding: Tensor,
) -> Verdict:
    """How the solve of ``targets (b, 4, 4)`` ended at ``x (b, n)``, from the solver's
    ``status (b,)`` (a :class:`~torch_psom.solve.Status`), the targets ``beyond (b,)`` the
    cover and the residual of each target's cost floor ``rounding (b,)``. Pure tensor code (it
    is part of compiled solves)."""
    left, right, J, end = relation.poses(x, targets, True)
    r = relation.root_p * (left - right)
    residual = r.norm(dim=-1)
    tolerance = criteria.tolerance(left, right, rounding)
    converged = residual <= tolerance
    restart = criteria.tolerance(left, right, rounding, RESTART_SLACK)
    settled = residual <= (1 - SETTLE_MARGIN) * restart
    # Pressing on the learned ranges: a joint on a bound that the gradient pushes outward.
    g = (J.mT @ r[..., None])[..., 0]  # type: ignore[union-attr]
    pressing = (((x <= relation.lower) & (g > 0)) | ((x >= relation.upper) & (g < 0))).any(-1)
    why = torch.where(
        status == int(Status.MAX_ITERATIONS),
        int(IKStatus.ITERATION_LIMIT),
        int(IKStatus.STALLED),
    )
    why = torch.where(pressing, int(IKStatus.OUT_OF_RANGE), why)
    why = torch.where(beyond, int(IKStatus.BEYOND_COVER), why)
    why = torch.where(converged, int(IKStatus.CONVERGED), why)
    position_mm, orientation_deg = frame_errors(relation.frame(left, end), targets)
    return Verdict(converged, why, position_mm, orientation_deg, residual, tolerance, settled)


def reach_defect(psoms: Sequence[PSOM], reports: Sequence[FitReport]) -> float:
    """How far a model's reach may differ from the arm's, summed over its PSOMs: the larger of
    an eighth of the largest ``|G - I|`` of a PSOM's rotation columns at the centres of its
    anchor cells (0.005 at 64 PUMA movements on a Lagrange grid, 3e-7 at 512) and its fit's
    error estimate (:attr:`~torch_psom.fit.FitReport.error_estimate`: rounding for a
    trigonometric fit of a rigid arm, a quarter of the sensor noise at 512 noisy movements)."""
    estimates = [r.error_estimate for r in reports] or [0.0] * len(psoms)
    return sum(max(orthonormality_defect(p) / 8, e) for p, e in zip(psoms, estimates, strict=True))


def cell_centres(psom: PSOM) -> Tensor:
    """The points of the domain farthest from the anchors along each axis, combined (at most
    16 per axis): ``(S, m)``. Along an axis, the middles between anchors and, where a limit is
    no anchor, the limit (the farthest point of the stretch from it to the nearest anchor); on
    an axis that turns a full period, the middle from its last anchor round to its first."""
    centres = []
    for basis, a in zip(psom.axes, psom.anchor_axes(), strict=True):
        mid = (a[1:] + a[:-1]) / 2
        low, high = basis.low.reshape(1), basis.high.reshape(1)
        if basis.period is not None and bool(high - low >= basis.period):
            mid = torch.cat([mid, a[-1:] + (basis.period - (a[-1] - a[0])) / 2])
        else:
            mid = torch.cat([low[a[:1] > low], mid, high[a[-1:] < high]])
        pick = torch.linspace(0, mid.shape[0] - 1, min(mid.shape[0], _CENTRES)).long()
        centres.append(mid[pick])
    return grid_points(centres).reshape(-1, psom.dim)


def orthonormality_defect(psom: PSOM) -> float:
    """Largest ``|[y z]^T [y z] - I|`` of the interpolated rotation columns at the centres of
    the anchor grid's cells."""
    columns = psom(cell_centres(psom))[:, 3:9].unflatten(-1, (2, 3))  # (N, 2, 3): y and z
    eye = torch.eye(2, dtype=columns.dtype, device=columns.device)
    return float((columns @ columns.mT - eye).abs().amax())


def cover(relation: Relation) -> float:
    """How close the stored poses (anchors) come to the poses of the model's reach, on each
    side of the relation, summed: the largest distance from the model's pose at a point of
    :func:`cell_centres` (an anchor cell's centre or a joint limit, at most 16 per axis) to the
    nearest anchor's, in the solve's metric. A measure at sample points, not a bound: between
    them a pose can lie farther (the status it supports, ``BEYOND_COVER``, takes 1.25 times it,
    and is tested never to flag a reachable target on coarse, noisy and wide models)."""
    psoms = [part.psom for part in relation.parts]
    sides = [psoms[: relation.left_parts], psoms[relation.left_parts :]]
    total = 0.0
    for side in (s for s in sides if s):
        centres = [cell_centres(p) for p in side]
        anchors = composed_vectors(side, [p.anchor_points() for p in side]) * relation.root_p
        samples = composed_vectors(side, centres) * relation.root_p
        chunk = max(1, _COVER_ELEMENTS // anchors.shape[0])  # (chunk, A) distances at a time
        nearest = torch.cat([torch.cdist(part, anchors).amin(-1) for part in samples.split(chunk)])
        total += float(nearest.max())
    return total
