"""A model learned from the end frame alone: the chain fitted to the log
(:mod:`~torch_psom.ik.chain_fit`), then virtual robots fitted to the chain's own outputs, and
the reports that say how; an update refits the chain and then the virtual robots. Nothing here
changes a model: a fit returns its parts, an update its new state.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

import torch
from torch import Tensor

from torch_psom._checks import warn
from torch_psom._progress import stages
from torch_psom.basis import nodes
from torch_psom.fit import FitReport
from torch_psom.grid import grid_points, paired_points
from torch_psom.ik.arguments import Options, prepare_fit
from torch_psom.ik.chain import FactorChain, LatentChain
from torch_psom.ik.chain_fit import STAGES, ChainFit, fit_chain, refit_chain
from torch_psom.ik.fitting import ModelParts, Update, fit_parts
from torch_psom.ik.nominal import Nominal, Placement, nominal_start
from torch_psom.ik.relation import Relation, part_inputs, virtual_outputs
from torch_psom.ik.residual import refit_to_log
from torch_psom.pose import frame_to_vector, invert_frames


def _degree(chain: LatentChain) -> int:
    """The highest degree along a joint of the chain's factors (1 for a rigid chain)."""
    if not isinstance(chain, FactorChain):
        return 1
    degrees = [
        getattr(b, "degree", b.size - 1)
        for p, g in zip(chain.psoms, chain.columns, strict=True)
        for b in p.axes[: g.stop - g.start]
    ]
    return max(degrees, default=1)


def virtual_samples(
    chain: LatentChain, cuts: Sequence[int], ranges: Tensor, context_ranges: Tensor | None
) -> tuple[Tensor, Tensor | None, list[Tensor]]:
    """Where the virtual robots of a split at ``cuts`` are fitted to a chain, and what they
    output there: the paired grid of ``4 d + 1`` Chebyshev nodes per joint over the learned
    ``ranges (n, 2)`` (``d`` the chain's degree: enough for a part's inverse), times 5 values
    of each context input over ``context_ranges (p, 2)``; joints ``(S, n)``, context ``(S, p)``
    or None, and each virtual robot's output ``(S, 4, 4)``. The latent cut point on each cut
    link is put where it moves least as seen from both sides (near the joints between the
    virtual robots, where a sensor on the link would be): that keeps both robots' stored
    poses compact."""
    q = 4 * _degree(chain) + 1
    axes = [nodes(float(lo), float(hi), q, dtype=ranges.dtype, device=ranges.device)
            for lo, hi in ranges.tolist()]  # fmt: skip
    joints = paired_points(axes, (0, *cuts, ranges.shape[0]))
    context = None
    if context_ranges is not None:
        values = grid_points([
            nodes(float(lo), float(hi), 5, dtype=ranges.dtype, device=ranges.device)
            for lo, hi in context_ranges.tolist()
        ]).reshape(-1, context_ranges.shape[0])  # fmt: skip
        rows = joints.shape[0]
        joints, context = joints.repeat(values.shape[0], 1), values.repeat_interleave(rows, 0)
    F = chain.frames(joints, context)
    F_I = torch.stack([chain.cut_frames(joints, context, c) for c in cuts], 1)  # (S, c, 4, 4)
    # min_p sum |R p + t - mean(R p + t)|^2 of the point F_I p seen from the base and the end.
    views = torch.stack([F_I, invert_frames(F)[:, None] @ F_I])  # (2, S, c, 4, 4)
    rotation, position = views[..., :3, :3], views[..., :3, 3]
    A = (rotation - rotation.mean(1, keepdim=True)).transpose(0, 2).flatten(1, 3)  # (c, 6 S, 3)
    b = (position.mean(1, keepdim=True) - position).transpose(0, 2).flatten(1, 3)  # (c, 6 S)
    point = torch.eye(4, dtype=F.dtype, device=F.device).repeat(len(cuts), 1, 1)
    point[:, :3, 3] = torch.linalg.lstsq(A, b[..., None]).solution[..., 0]
    return joints, context, virtual_outputs(F, F_I @ point)


def chain_reports(
    reports: Sequence[FitReport], chain: LatentChain, fitted: ChainFit
) -> list[FitReport]:
    """The virtual robots' reports (their fits to the chain's outputs) with the chain's fit:
    what a report of a model learned from the end frame says."""
    described = (
        f"the end frames: a rigid chain of {len(chain.columns)} joints (a unit axis each)"
        if chain.kind == "rigid"
        else f"the end frames: a chain of {len(chain.columns)} factor(s)"
    )
    return [
        replace(
            report,
            source=described,
            movements=fitted.movements,
            residual_rms=fitted.residual_rms,
            iterations=fitted.iterations,
            converged=fitted.converged,
            amplification=fitted.amplification,
            judgement=fitted.judgement,
            unknowns=fitted.unknowns,
            equations=fitted.equations,
            outliers=fitted.outliers,
            outlier_residuals=fitted.outlier_residuals,
            explained=fitted.explained and report.explained,
            sessions=fitted.sessions,
        )
        for report in reports
    ]


def fit_end_frames(
    joints: Tensor,
    F: Tensor,
    split: Sequence[int],
    groups: Sequence[int] | None,
    ranges: Tensor | Sequence[Sequence[float]] | None,
    joint_types: Sequence[str] | None,
    context: object,
    options: Mapping[str, Any],
    sessions: tuple[Tensor, Tensor] | None = None,
    nominal: tuple[Nominal, Placement] | None = None,
) -> ModelParts:
    """The parts of a composite model learned from end frames ``F (M, 4, 4)`` alone: the chain
    (:func:`~torch_psom.ik.chain_fit.fit_chain`, a factor per joint, or per group of joints
    ending at the links ``groups``), then its virtual robots, split at ``split``, fitted to the
    chain's own outputs (:func:`virtual_samples`; :func:`~torch_psom.ik.fitting.fit_parts`,
    which chooses their basis: exact for a rigid chain). A log in ``sessions`` (the movements'
    indices and the labels, :func:`~torch_psom.ik.sessions.check_sessions`): a base and tool
    frame per session, the virtual robots the first session's. From a ``nominal`` model (and
    its placement on the log, :func:`~torch_psom.ik.nominal.registered`) the rigid chain
    starts from it and is held toward it (:func:`~torch_psom.ik.nominal.nominal_start`). With
    ``residual="auto"`` the virtual robots are then refitted to the log, and kept where they
    beat the chain on held-out movements (:func:`~torch_psom.ik.residual.refit_to_log`)."""
    n = joints.shape[1]
    types, table, fit_options, settings, values = prepare_fit(
        joints, [F], ranges, joint_types, context, options
    )
    factors = [slice(a, b) for a, b in itertools.pairwise([0, *(groups or range(1, n)), n])]
    weight = settings["position_weight"]
    spans = None if values is None else torch.stack([values.amin(0), values.amax(0)], -1)
    columns = [slice(a, b) for a, b in itertools.pairwise((0, *split, n))]
    start = None if nominal is None else nominal_start(*nominal, table.mean(-1), weight)
    residual = fit_options.residual == "auto"
    with stages("fit from end frames", len(STAGES) + 1 + residual) as step:
        chain, fitted = fit_chain(
            joints, F, factors, types, table, values, fit_options, weight, step, sessions, start
        )
        step("virtual robots")
        rows, row_context, outputs = virtual_samples(chain, split, table, spans)
        psoms, reports, _ = fit_parts(  # the chain's own outputs: no movement to judge
            rows, outputs, columns, table, types, weight,
            Options(outliers="ignore", unexplained=fit_options.unexplained), row_context,
            "chain",
        )  # fmt: skip
        reports = chain_reports(reports, chain, fitted)
        if residual:
            step("residual")
            psoms, reports = refit_to_log(
                chain, psoms, columns, reports, fitted, joints, F, values, sessions, table, types
            )
    if ranges is None and nominal is None and chain.kind == "rigid":
        widths = (table[:, 1] - table[:, 0]).tolist()
        turned = ", ".join(
            f"{math.degrees(w):.0f} deg" if t == "revolute" else f"{1000 * w:.0f} mm"
            for w, t in zip(widths, types, strict=True)
        )
        warn(
            "fit from end frames: no ranges= given, so the learned ranges are the log's span "
            f"({turned} per joint): a target that needs joints outside them comes back "
            "OUT_OF_RANGE, though the rigid chain holds there; pass the arm's limits as ranges= "
            "(Robot.joint_ranges, its URDF or datasheet), or widen them later with update(..., "
            "ranges=)"
        )
    contexts = 0 if values is None else values.shape[1]
    return ModelParts(psoms, reports, None, types, contexts, settings, chain)


def update_end_frames(
    relation: Relation,
    reports: Sequence[FitReport],
    chain: LatentChain,
    joint_types: Sequence[str],
    context_ranges: Tensor | None,
    joints: Tensor,
    F: Tensor,
    context: Tensor | None,
    forget: float,
    ranges: Tensor | None = None,
    sessions: tuple[Tensor, Tensor] | None = None,
) -> Update:
    """A model learned from end frames (its ``relation``, ``reports`` and ``chain``) after
    checked movements ``joints (M, n)``, ``F (M, 4, 4)`` (``context (M, p)``) are folded in:
    the chain refitted to the new movements and its old information, scaled by ``forget``
    (:func:`~torch_psom.ik.chain_fit.refit_chain`), then the virtual robots refitted to the
    chain in their own bases, or, with new learned ``ranges (n, 2)`` (a rigid chain holds
    beyond the ranges it was learned over), virtual robots fitted anew over those; the
    movements in ``sessions`` (as :func:`fit_end_frames`; a new one added). Nothing is
    changed.

    Raises:
        ValueError: what the old information (scaled by ``forget``) and the new movements
            leave undetermined (for ``forget=0``, the new movements alone), named; new ranges
            for a chain of factors (which holds only where it was learned)."""
    if ranges is not None and chain.kind != "rigid":
        raise ValueError(
            "ranges: a chain of factors holds only over the ranges it was learned over; fit "
            "it again on a log over the new ranges (a rigid chain, the default, takes them)"
        )
    held = reports[0].movements if reports else 0.0
    learned = torch.stack([relation.lower, relation.upper], -1) if ranges is None else ranges
    kept = "keep" if not all(r.explained for r in reports) else "refuse"  # as the fit was
    updated, fitted = refit_chain(
        chain,
        joints,
        F,
        context,
        forget,
        held,
        joint_types,
        learned,
        context_ranges,
        kept,
        sessions,
    )
    cuts = [part.columns.stop for part in relation.parts[:-1]]
    points, point_context, outputs = virtual_samples(updated, cuts, learned, context_ranges)
    psoms = None
    if ranges is None:
        weights = []
        for part, out in zip(relation.parts, outputs, strict=True):
            design = part.psom.design(part_inputs(points, part.columns, point_context))
            fitted_weights = torch.linalg.lstsq(design, frame_to_vector(out)).solution
            weights.append(fitted_weights.reshape(part.psom.weights.shape))
    else:  # virtual robots over the new ranges, their basis chosen as a fit's
        options = Options(outliers="ignore", unexplained=kept)
        columns = [part.columns for part in relation.parts]
        psoms, reports, _ = fit_parts(
            points, outputs, columns, ranges, joint_types, chain.position_weight, options,
            point_context, "chain",
        )  # fmt: skip
        weights = [p.weights for p in psoms]
    new_reports = [
        replace(r, updates=r.updates + 1) for r in chain_reports(reports, updated, fitted)
    ]
    factors = [w.new_zeros(0, 0) for w in weights]
    return Update(weights, factors, new_reports, updated, psoms)
