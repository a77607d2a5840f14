"""Fitting a model's PSOMs from measured movements (its arguments checked by
:mod:`~torch_psom.ik.arguments`): one least-squares fit per virtual robot
(:func:`~torch_psom.fit.fit_psom`), the judgement of what a part leaves, and the fold of new
movements into a fitted model (online updates). A fit returns the parts of a
model (:class:`ModelParts`), an update the model's new state (:class:`Update`): nothing here
changes a model."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any, NamedTuple

import torch
from torch import Tensor

from torch_psom._checks import (
    check_frames,
    check_inside,
    check_like,
    check_tensor,
    outside_entries,
    warn,
)
from torch_psom.fit import (
    Axis,
    FarRow,
    FitReport,
    Fitted,
    Undetermined,
    farthest_of,
    farthest_row,
    fit_psom,
    fold,
    leverages,
    refit,
    screen,
)
from torch_psom.ik.arguments import Options, prepare_fit, unexplained_fit
from torch_psom.ik.chain import LatentChain
from torch_psom.ik.context import check_context
from torch_psom.ik.relation import Relation, part_inputs, virtual_outputs
from torch_psom.ik.results import Validation
from torch_psom.ik.settings import Settings
from torch_psom.pose import frame_errors, frame_to_vector, pose_weights
from torch_psom.psom import PSOM


def part_names(count: int) -> list[str]:
    """The virtual robots' names: A and B for one cut, numbered otherwise; "the arm" alone."""
    if count == 1:
        return ["the arm"]
    if count == 2:
        return ["robot A", "robot B"]
    return [f"virtual robot {j + 1}" for j in range(count)]


def part_axes(
    ranges: Tensor, types: Sequence[str], columns: slice, context: Tensor | None
) -> list[Axis]:
    """The axes of a PSOM of joints ``columns`` over the learned ``ranges (n, 2)``, then of the
    context inputs ``(M, p)`` over their measured spans."""
    axes = [
        Axis(types[j], float(ranges[j, 0]), float(ranges[j, 1]), f"joint {j + 1}")
        for j in range(ranges.shape[0])[columns]
    ]
    if context is not None:
        axes += [
            Axis("context", float(v.min()), float(v.max()), f"context {i + 1}")
            for i, v in enumerate(context.unbind(-1))
        ]
    return axes


def fit_parts(
    joints: Tensor,
    outputs: Sequence[Tensor],
    columns: Sequence[slice],
    ranges: Tensor,
    types: Sequence[str],
    position_weight: float,
    options: Options,
    context: Tensor | None,
    source: str = "measured",
) -> tuple[list[PSOM], list[FitReport], list[Tensor]]:
    """Fit one PSOM per virtual robot: joints ``columns[j]`` (and ``context (M, p)``) -> pose
    vectors of ``outputs[j] (M, 4, 4)``, over the learned ``ranges (n, 2)``: the PSOMs, their
    reports and their factors. ``source``: ``"measured"`` outputs (``F``, ``F_I``) or a
    learned ``"chain"``'s, for messages.

    Movements that disagree with the rest far beyond the noise in any part (a joint misread, a
    frame the tracker lost) are left out (:func:`~torch_psom.fit.screen`;
    ``options.outliers``: ``"drop"``, the default, ``"keep"`` or ``"ignore"``); the reports
    and a warning name them (index, residual)."""
    M = joints.shape[0]
    metric = pose_weights(position_weight, dtype=joints.dtype, device=joints.device)
    for c in columns:
        for axis in part_axes(ranges, types, c, context):
            too_wide = axis.kind == "revolute" and axis.high - axis.low > 2 * math.pi + 1e-9
            if too_wide and options.basis.family == "lagrange":
                raise ValueError(
                    f"ranges: {axis.name} spans {math.degrees(axis.high - axis.low):.0f} deg, "
                    "more than one turn: a Lagrange basis over it would learn the same poses "
                    "again and again; learn at most one turn, or use basis='fourier' (periodic)"
                )

    def fitted(rows: Tensor, before: list[Fitted] | None) -> list[Fitted]:
        """Every part fitted on ``rows``; its basis chosen once (``before``: the first fit)."""
        context_rows = None if context is None else context[rows]
        return [fit_part(joints[rows], out[rows], columns, j, ranges, types, metric, options,
                         context_rows, None if before is None else before[j], context)
                for j, (_, out) in enumerate(zip(columns, outputs, strict=True))]  # fmt: skip

    def farthest(parts: list[Fitted], rows: Tensor) -> FarRow | None:
        return farthest_of(farthest_row(f.residuals, f.leverage) for f in parts)

    parts, _, named = screen(M, fitted, farthest, options.outliers, joints.device)
    reports = [f.report.with_outliers(named) for f in parts]
    for j, (fit, c) in enumerate(zip(parts, columns, strict=True)):
        found = unexplained_part(fit, c, part_names(len(columns))[j], len(columns), source)
        if found:
            unexplained_fit(found, options.unexplained)
            reports[j] = replace(reports[j], explained=False, judgement=found)
    return [f.psom for f in parts], reports, [f.factor for f in parts]


def fit_part(
    joints: Tensor,
    output: Tensor,
    columns: Sequence[slice],
    j: int,
    ranges: Tensor,
    types: Sequence[str],
    metric: Tensor,
    options: Options,
    context: Tensor | None,
    again: Fitted | None = None,
    spans: Tensor | None = None,
) -> Fitted:
    """Virtual robot ``j`` of the parts over joints ``columns`` fitted to its ``output (M, 4,
    4)`` at ``joints (M, n)`` (and ``context (M, p)``, whose axes span the values of ``spans
    (S, p)``, ``context`` itself if None), over the learned ``ranges (n, 2)``, in the pose
    ``metric (9,)``: :func:`~torch_psom.fit.fit_psom`, its basis chosen as ``options`` say, or
    the one ``again`` chose fitted again."""
    c = columns[j]
    return fit_psom(
        part_inputs(joints, c, context),
        frame_to_vector(output),
        part_axes(ranges, types, c, context if spans is None else spans),
        what=part_names(len(columns))[j],
        metric=metric,
        options=options.basis.part(c, ranges.shape[0]),
        ridge=options.ridge,
        tolerance=options.tolerance,
        again=again,
    )


# A residual this large at the movements (RMS position error in mm, RMS error of the rotation
# entries: 0.6 deg) is no pose sensor's noise: the part's output varies with more than its joints.
UNEXPLAINED_MM = 10.0
UNEXPLAINED_ROTATION = 0.01


def unexplained_part(fitted: Fitted, columns: slice, name: str, parts: int, source: str) -> str:
    """Why a part's fit is not its virtual robot's, if it is not: a residual at its movements
    above ``UNEXPLAINED_MM`` (or ``UNEXPLAINED_ROTATION``) means its output varies with more
    than its joints ``columns`` (of ``parts`` parts) explain: measured (``source``), ``F`` and
    ``F_I`` swapped, a frame on another link, two base placements mixed; a chain's, a basis too
    small for the chain's outputs. (Its leave-one-out error can be large where the residual is
    not: too few movements for the basis, which the amplification says.) Empty where it is."""
    left = fitted.residuals
    position_mm = float(left[:, :3].norm(dim=-1).square().mean().sqrt()) * 1000
    rotation = float(left[:, 3:9].norm(dim=-1).square().mean().sqrt())
    if not (position_mm > UNEXPLAINED_MM or rotation > UNEXPLAINED_ROTATION):
        return ""
    joints = f"joints {columns.start + 1}..{columns.stop}"
    if source == "chain":
        hint = (
            "the virtual robots' basis does not hold the chain's outputs (a chain of factors "
            "of a higher degree: fit it with fewer groups or a lower degree)"
        )
    elif parts > 1 and columns.start == 0:
        hint = (
            "is F_I the frame of a point on link k, moved by those joints alone (were F and "
            "F_I swapped?), or is the basis too small for the arm?"
        )
    else:
        hint = (
            "is the basis too small for the arm (more nodes, a higher degree), or do the "
            "frames come from more than one arm or base placement?"
        )
    return (
        f"fit: {name}'s output varies with more than {joints} explain: its fit leaves "
        f"{position_mm:.3g} mm and {rotation:.3g} per rotation entry RMS at the movements "
        f"({fitted.report.label}), far beyond a pose sensor's noise; {hint}"
    )


class ModelParts(NamedTuple):
    """What a fit gives a model's constructor: the PSOMs in joint order, their reports and
    factors, the joint types, the number of context inputs, the solve settings and the chain
    of a model learned from the end frame alone (or None)."""

    psoms: list[PSOM]
    reports: list[FitReport]
    factors: list[Tensor] | None
    joint_types: list[str]
    contexts: int
    settings: Settings
    chain: LatentChain | None = None

    def options(self) -> dict[str, Any]:
        """The model constructor's keyword options (all but the PSOMs)."""
        return {
            "reports": self.reports or None,
            "factors": self.factors,
            "joint_types": self.joint_types,
            "contexts": self.contexts,
            "chain": self.chain,
            **self.settings,
        }


class Update(NamedTuple):
    """A model's state after an update, computed whole before the model takes it (so that an
    update that fails changes nothing): per PSOM its reference vectors, factor and report, the
    chain of a model learned from the end frame alone (or None), and new PSOMs where the
    update gave the model new ranges (None: the model's own, with the new weights)."""

    weights: list[Tensor]
    factors: list[Tensor]
    reports: list[FitReport]
    chain: LatentChain | None = None
    psoms: list[PSOM] | None = None


def fit_model(
    joints: Tensor,
    outputs: Sequence[Tensor],
    columns: Sequence[slice],
    ranges: Tensor | Sequence[Sequence[float]] | None,
    joint_types: Sequence[str] | None,
    context: object,
    options: Mapping[str, Any],
) -> ModelParts:
    """The parts of a model whose PSOMs map joints ``columns[j]`` (and the context) to
    ``outputs[j] (M, 4, 4)``, fitted with ``options`` (the basis and the settings)."""
    types, table, fit_options, settings, values = prepare_fit(
        joints, outputs, ranges, joint_types, context, options
    )
    if fit_options.residual != "off":
        raise ValueError(
            "residual: only for a fit from the end frame alone (CompositeIK.fit without F_I), "
            "whose virtual robots a rigid chain gives; here they are fitted to their measured "
            "outputs already"
        )
    psoms, reports, factors = fit_parts(
        joints, outputs, columns, table, types, settings["position_weight"], fit_options, values
    )
    contexts = 0 if values is None else values.shape[1]
    return ModelParts(psoms, reports, factors, types, contexts, settings)


def check_factors(psoms: Sequence[PSOM], factors: Sequence[Tensor] | None) -> list[Tensor]:
    """A model's factors, one per PSOM: each ``(P + d, P + d)`` (the PSOM's functions and
    outputs) or ``(0, 0)`` (none kept); all ``(0, 0)`` where ``factors`` is None."""
    if factors is None:
        return [p.weights.new_zeros(0, 0) for p in psoms]
    if len(factors) != len(psoms):
        raise ValueError(f"factors: expected one per PSOM ({len(psoms)}), got {len(factors)}")
    for j, (p, f) in enumerate(zip(psoms, factors, strict=True)):
        side = p.size + p.out_features
        if f.numel() and tuple(f.shape) != (side, side):
            raise ValueError(
                f"factors[{j}]: expected ({side}, {side}) (PSOM {j + 1}'s functions and "
                f"outputs) or (0, 0), got {tuple(f.shape)}"
            )
    return list(factors)


def fold_part(
    psom: PSOM,
    factor: Tensor,
    inputs: Tensor,
    measured: Tensor,
    forget: float,
    ridge: float,
    what: str,
) -> tuple[Tensor, Tensor]:
    """The factor and reference vectors of ``psom`` with movements folded in: its inputs
    ``(M, m)`` and measured outputs ``(M, 4, 4)``, the old information scaled by ``forget``
    first. ``what`` names the PSOM in messages. Nothing is changed.

    Raises:
        ValueError: the PSOM keeps no factor; an :class:`~torch_psom.fit.Undetermined` where
            the folded information does not determine the basis (fewer movements than
            functions with ``forget=0``, say)."""
    if factor.numel() == 0:
        raise ValueError(
            f"update: {what} keeps no least-squares factor (it has {psom.size} basis functions, "
            "or was not built by fit): refit on all movements instead"
        )
    folded = fold(factor, psom.design(inputs), frame_to_vector(measured), forget)
    count = f"the {inputs.shape[0]} movements folded in"
    lacking = (
        f"with forget=0 {count} alone must determine it" if forget == 0
        else f"{count} and the old information (scaled by forget={forget:g}) lack it"
    )  # fmt: skip
    weights = refit(folded, psom.axes, ridge, f"{what}'s basis", lacking)
    if not bool(torch.isfinite(weights).all()):
        raise Undetermined(f"update: {what}'s folded information gives no finite reference vectors")
    return folded, weights.reshape(psom.weights.shape)


def update_parts(
    relation: Relation,
    factors: Sequence[Tensor],
    reports: Sequence[FitReport],
    joints: Tensor,
    outputs: Sequence[Tensor],
    context: Tensor | None,
    forget: float,
) -> Update:
    """A model fitted with its cut frames measured (its ``relation``, ``factors`` and
    ``reports``; empty where built by hand) after checked movements (:func:`checked_movements`)
    are folded in: every PSOM's fold (:func:`fold_part`) of the movements' inputs and measured
    ``outputs[j] (M, 4, 4)``, the movements that disagree with the rest far beyond the noise
    against the folded fit left out (:func:`~torch_psom.fit.screen`). Nothing is changed."""
    parts = relation.parts
    inputs = [part_inputs(joints, part.columns, context) for part in parts]
    ridges = [r.ridge for r in reports] if reports else [0.0] * len(parts)

    def folded(rows: Tensor, _: list[tuple[Tensor, Tensor]] | None) -> list[tuple[Tensor, Tensor]]:
        return [
            fold_part(part.psom, f, x[rows], y[rows], forget, ridge, f"PSOM {j + 1}")
            for j, (part, f, x, y, ridge) in enumerate(
                zip(parts, factors, inputs, outputs, ridges, strict=True)
            )
        ]

    def farthest(folds: list[tuple[Tensor, Tensor]], rows: Tensor) -> FarRow | None:
        found = []
        for part, (factor, weights), x, y in zip(parts, folds, inputs, outputs, strict=True):
            p = part.psom
            design = p.design(x[rows])
            residual = frame_to_vector(y[rows]) - design @ weights.reshape(p.size, -1)
            found.append(farthest_row(residual, leverages(factor[: p.size, : p.size], design)))
        return farthest_of(found)

    folds, kept, named = screen(joints.shape[0], folded, farthest, "drop", joints.device)
    metric = relation.root_p.square()
    updated = []
    for report, part, (_, weights), x, y in zip(reports, parts, folds, inputs, outputs,
                                                strict=False):  # none: built by hand  # fmt: skip
        p = part.psom
        left = frame_to_vector(y[kept]) - p.design(x[kept]) @ weights.reshape(p.size, -1)
        rms = float((left.square() * metric).sum(-1).mean().sqrt())
        updated.append(report.updated(forget * report.movements + kept.shape[0], rms, named))
    return Update([w for _, w in folds], [f for f, _ in folds], updated)


def checked_movements(
    joints: Tensor,
    end_poses: Tensor,
    mid_poses: Tensor | None,
    context: float | Tensor | None,
    *,
    ref: Tensor,
    ranges: Tensor,
    context_ranges: Tensor,
    cuts: int,
    latent: bool,
    inside: bool = True,
) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
    """Measured movements for a model's ``validate`` and ``update``, checked: joints ``(M, n)``
    inside the learned ``ranges (n, 2)``, ``F (M, 4, 4)``, ``F_I (M, c, 4, 4)`` or None,
    context ``(M, p)`` (inside ``context_ranges (p, 2)``) or None, in the dtype and on the
    device of the model's buffers ``ref``. ``cuts``: the cut frames a movement of the model
    measures (0 for a ClassicIK); ``latent``: the model learned them from the end frame alone;
    ``inside=False`` leaves the ranges to the caller.
    """
    joints = check_tensor("joints", joints, (None, ranges.shape[0]))
    check_like("joints", joints, ref, "the model's buffers")
    if inside:
        check_inside("joints", joints, ranges, "joint")
    M = joints.shape[0]
    F = check_frames("end_poses", end_poses, M)
    check_like("end_poses", F, joints, "joints")
    F_I = None
    if mid_poses is not None and latent:
        raise ValueError(
            "mid_poses: this model learned its cut frames from the end frame alone (they "
            "are latent, known up to a constant transform): give end_poses only"
        )
    if mid_poses is not None:
        if cuts == 0:
            raise ValueError("mid_poses: a ClassicIK has no cut points; give end_poses only")
        shape = (M, 4, 4) if cuts == 1 and mid_poses.ndim == 3 else (M, cuts, 4, 4)
        check_tensor("mid_poses", mid_poses, shape)
        check_like("mid_poses", mid_poses, joints, "joints")
        F_I = check_frames("mid_poses", mid_poses.reshape(-1, 4, 4)).reshape(M, cuts, 4, 4)
    values = check_context(context, (M,), context_ranges, ref, inside)
    return joints, F, F_I, values


def part_outputs(right: bool, F: Tensor, F_I: Tensor | None) -> list[Tensor]:
    """What each PSOM of a model outputs, from measured ``F (M, 4, 4)`` and ``F_I (M, c, 4,
    4)``: ``F`` alone for a model with nothing on the right of its relation (ClassicIK)."""
    if not right:
        return [F]
    if F_I is None:
        raise ValueError("mid_poses: a CompositeIK learns from F_I too: give it")
    return virtual_outputs(F, F_I)


def validated(
    relation: Relation,
    right: bool,
    joints: Tensor,
    F: Tensor,
    F_I: Tensor | None,
    context: Tensor | None,
    ranges: Tensor,
    context_ranges: Tensor,
    placed: tuple[Tensor, Tensor] | None = None,
) -> Validation:
    """The learned forward map of ``relation`` (``right``: a CompositeIK's) against measured
    movements (:func:`checked_movements`, ``inside=False``; measured in the sessions whose base
    and tool frames ``(M, 4, 4)`` are ``placed``, :func:`~torch_psom.ik.sessions.
    session_frames`): the movements inside the learned ``ranges (n, 2)`` and ``context_ranges
    (p, 2)`` judged, the others (NaN errors) named in a warning and in
    :attr:`~torch_psom.ik.results.Validation.outside`.

    Raises:
        ValueError: no movement lies inside the learned ranges."""
    outside = outside_entries(joints, ranges).any(-1)
    if context is not None:
        outside |= outside_entries(context, context_ranges).any(-1)
    rows = torch.nonzero(~outside).squeeze(1)
    if rows.numel() == 0:
        check_inside("joints", joints, ranges, "joint")  # raises, naming the first row outside
        check_inside("context", context, context_ranges, "context input")  # type: ignore[arg-type]
    named = torch.nonzero(outside).squeeze(1)
    if named.numel():
        listed = ", ".join(str(i) for i in named[:8].tolist()) + (
            ", ..." if named.numel() > 8 else ""
        )
        warn(
            f"validate: {named.numel()} of the {joints.shape[0]} movements lie outside the learned "
            f"ranges (rows {listed}): not judged (the model is not extrapolated), their errors "
            "NaN; the others judged"
        )
    kept = joints[rows], None if context is None else context[rows]
    position_mm = F.new_full((joints.shape[0],), math.nan)
    orientation_deg = position_mm.clone()
    reached = relation.end_frames(*kept)
    if placed is not None:
        reached = placed[0][rows] @ reached @ placed[1][rows]
    position_mm[rows], orientation_deg[rows] = frame_errors(reached, F[rows])
    parts = []
    if F_I is not None:
        measured = part_outputs(right, F[rows], F_I[rows])
        for frames, truth in zip(relation.part_frames(*kept), measured, strict=True):
            part_mm, part_deg = position_mm.clone(), orientation_deg.clone()
            part_mm[rows], part_deg[rows] = frame_errors(frames, truth)
            parts.append((part_mm, part_deg))
    return Validation(position_mm, orientation_deg, parts, named)
