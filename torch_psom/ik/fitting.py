"""Fitting a model's PSOMs from measured movements: the checks of a log, the learned ranges, the
basis options, one least-squares fit per virtual robot (:func:`~torch_psom.fit.fit_psom`), and
the fold of new movements into a fitted model (online updates)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple, TypedDict, TypeVar

import torch
from torch import Tensor

from torch_psom._checks import (
    check_frames,
    check_inside,
    check_joint_ranges,
    check_joint_types,
    check_like,
    check_tensor,
    warn,
)
from torch_psom.fit import (
    Axis,
    FarRow,
    FitReport,
    Fitted,
    Undetermined,
    check_outliers,
    farthest_of,
    farthest_row,
    fit_psom,
    fold,
    leave_out_far_rows,
    leverages,
    refit,
    residual_rms,
)
from torch_psom.ik.context import check_context
from torch_psom.ik.relation import part_inputs, virtual_outputs
from torch_psom.ik.settings import Settings, check_settings
from torch_psom.ik.threads import running_on, threads_for
from torch_psom.pose import frame_to_vector, pose_weights
from torch_psom.psom import PSOM

if TYPE_CHECKING:
    from torch_psom.ik.learned import LearnedIK

Model = TypeVar("Model", bound="LearnedIK")


class FitOptions(TypedDict, total=False):
    """The basis options of ``fit`` (see :meth:`~torch_psom.ik.models.CompositeIK.fit`)."""

    basis: str | None
    degree: int | Sequence[int] | None
    context_degree: int | Sequence[int] | None
    nodes: int | Sequence[int] | Sequence[Tensor] | None
    local: int | None
    ridge: float
    tolerance: float
    outliers: str


class FitAndSettings(FitOptions, Settings, total=False):
    """The keyword options of ``fit``: the basis (:class:`FitOptions`) and the solve
    :class:`~torch_psom.ik.settings.Settings`."""


def split_options(options: Mapping[str, Any]) -> tuple[FitOptions, dict[str, Any]]:
    """Basis options and the rest (the solve settings; anything else is refused when the
    settings are checked)."""
    fit_keys = set(FitOptions.__annotations__)
    fit = FitOptions(**{k: v for k, v in options.items() if k in fit_keys})  # type: ignore[typeddict-item]
    check_outliers(fit.get("outliers", "drop"))
    return fit, {k: v for k, v in options.items() if k not in fit_keys}


def check_measurements(
    joints: object, frames: Mapping[str, object]
) -> tuple[Tensor, dict[str, Tensor]]:
    """Joints ``(M, n)`` and frames ``(M, 4, 4)`` (or ``(M, c, 4, 4)`` for several cut
    points), one per row of joints, in the joints' dtype and device."""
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


def learned_ranges(joints: Tensor, ranges: Tensor | Sequence[Sequence[float]] | None) -> Tensor:
    """``(n, 2)``: the given ranges (checked to hold every movement) or the joints' spans (over
    a full turn, where a plan places ``q`` distinct angles, give the turn as ``ranges``)."""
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
    check_joint_ranges(table, n, "ranges")
    check_inside("joints", joints, table, "joint", "the given range", "")
    return table


def check_fit_context(context: object, joints: Tensor) -> Tensor | None:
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


def part_names(count: int) -> list[str]:
    """The virtual robots' names: A and B for one cut, numbered otherwise; "the arm" alone."""
    if count == 1:
        return ["the arm"]
    if count == 2:
        return ["robot A", "robot B"]
    return [f"virtual robot {j + 1}" for j in range(count)]


def slice_option(name: str, value: Any, columns: slice, n: int) -> Any:
    """A per-joint option ``name`` (a sequence of ``n``) cut to one PSOM's joints
    ``columns``; others as they are."""
    if isinstance(value, (int, float)) or value is None:
        return value
    values = list(value)
    if len(values) != n:
        raise ValueError(
            f"{name}: expected an int or {n} values (one per joint), got {len(values)}"
        )
    return values[columns]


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
    options: FitOptions,
    context: Tensor | None,
) -> tuple[list[PSOM], list[FitReport], list[Tensor]]:
    """Fit one PSOM per virtual robot: joints ``columns[j]`` (and ``context (M, p)``) -> pose
    vectors of ``outputs[j] (M, 4, 4)``, over the learned ``ranges (n, 2)``.

    Movements that disagree with the rest far beyond the noise in any part (a joint misread, a
    frame the tracker lost) are left out (:func:`~torch_psom.fit.leave_out_far_rows`;
    ``options["outliers"]``: ``"drop"``, the default, ``"keep"`` or ``"ignore"``); the reports
    and a warning name them (index, residual)."""
    n, M = joints.shape[1], joints.shape[0]
    metric = pose_weights(position_weight, dtype=joints.dtype, device=joints.device)
    for c in columns:
        for axis in part_axes(ranges, types, c, context):
            too_wide = axis.kind == "revolute" and axis.high - axis.low > 2 * math.pi + 1e-9
            if too_wide and options.get("basis") == "lagrange":
                raise ValueError(
                    f"ranges: {axis.name} spans {math.degrees(axis.high - axis.low):.0f} deg, "
                    "more than one turn: a Lagrange basis over it would learn the same poses "
                    "again and again; learn at most one turn, or use basis='fourier' (periodic)"
                )

    def fitted(rows: Tensor) -> list[Fitted]:
        context_rows = None if context is None else context[rows]
        return [
            fit_psom(
                part_inputs(joints[rows], c, context_rows),
                frame_to_vector(out[rows]),
                part_axes(ranges, types, c, context),
                what=name,
                metric=metric,
                basis=options.get("basis"),
                degree=slice_option("degree", options.get("degree"), c, n),
                context_degree=options.get("context_degree"),
                nodes_=slice_option("nodes", options.get("nodes"), c, n),
                local=options.get("local"),
                ridge=float(options.get("ridge", 0.0)),
                tolerance=float(options.get("tolerance", 1e-6)),
            )
            for c, out, name in zip(columns, outputs, part_names(len(columns)), strict=True)
        ]

    parts = fitted(torch.arange(M, device=joints.device))

    def fit_again(rows: Tensor) -> None:
        parts[:] = fitted(rows)

    def farthest(rows: Tensor) -> FarRow | None:
        return farthest_of(farthest_row(f.residuals, f.leverage) for f in parts)

    mode = options.get("outliers", "drop")
    _, named = leave_out_far_rows(M, farthest, fit_again, mode, joints.device)
    for f in parts:
        f.report.name_outliers(named)
    for f, c, name in zip(parts, columns, part_names(len(columns)), strict=True):
        warn_of_unexplained(f.report, c, name, len(columns))
    return [f.psom for f in parts], [f.report for f in parts], [f.factor for f in parts]


class Prepared(NamedTuple):
    """What a fit takes from its arguments, checked: the joint types, the learned ranges
    ``(n, 2)``, the basis options, the solve settings and the context inputs ``(M, p)``."""

    types: list[str]
    ranges: Tensor
    options: FitOptions
    settings: Settings
    context: Tensor | None


def prepare_fit(
    joints: Tensor,
    frames: Sequence[Tensor],
    ranges: Tensor | Sequence[Sequence[float]] | None,
    joint_types: Sequence[str] | None,
    context: object,
    options: Mapping[str, Any],
) -> Prepared:
    """Check a fit's arguments (joints ``(M, n)``, the frames it fits ``(M, 4, 4)`` each) and
    warn of units that look wrong (:func:`warn_of_units`)."""
    types = check_joint_types(joint_types, joints.shape[1])
    warn_of_units(joints, types, frames)
    table = learned_ranges(joints, ranges)
    fit_options, given = split_options(options)
    return Prepared(
        types, table, fit_options, check_settings(given), check_fit_context(context, joints)
    )


# Positions this far from the base (metres) are no arm's: frames in millimetres, most likely.
FAR_POSITION_M = 100.0


def warn_of_units(joints: Tensor, types: Sequence[str], frames: Sequence[Tensor]) -> None:
    """Warn where the movements look measured in other units than the fit takes (radians,
    metres): a revolute joint spanning more than a turn (degrees?), a prismatic one or a
    frame's position over ``FAR_POSITION_M`` (millimetres?)."""
    spans = (joints.amax(0) - joints.amin(0)).tolist() if joints.shape[0] else [0.0] * len(types)
    kinds = list(enumerate(zip(types, spans, strict=True)))
    turns = [j for j, (t, v) in kinds if t == "revolute" and v > 2 * math.pi + 1e-6]
    if turns:
        widest = max(spans[j] for j in turns)
        warn(
            f"joints: {_joints_named(turns)} span(s) up to {widest:.4g} rad "
            f"({math.degrees(widest):.0f} deg), more than a turn: joints are in radians "
            "(were degrees given?); the pose repeats every turn"
        )
    long = [j for j, (t, v) in kinds if t == "prismatic" and v > FAR_POSITION_M]
    if long:
        warn(
            f"joints: prismatic {_joints_named(long)} span(s) more than {FAR_POSITION_M:g} m: "
            "prismatic joints are in metres (were millimetres given?)"
        )
    far = max((float(T[..., :3, 3].norm(dim=-1).amax()) for T in frames if T.numel()), default=0.0)
    if far > FAR_POSITION_M:
        warn(
            f"frames: positions up to {far:.4g} m from their reference: frames are in metres "
            "(were millimetres given?); the solve's targets must be in the same units"
        )


def _joints_named(joints: Sequence[int]) -> str:
    return ", ".join(f"joint {j + 1}" for j in joints)


# A leave-one-out error this large (mean position error in mm, mean error of the rotation
# entries: 0.6 deg) is no pose sensor's noise: the part's output varies with more than its joints.
UNEXPLAINED_MM = 10.0
UNEXPLAINED_ROTATION = 0.01


def warn_of_unexplained(report: FitReport, columns: slice, name: str, parts: int) -> None:
    """Warn where a part's fit leaves more than ``UNEXPLAINED_MM`` (leave-one-out): its
    measured output varies with more than its joints ``columns`` (of ``parts`` parts) explain:
    ``F`` and ``F_I`` swapped, a frame on another link, two base placements mixed."""
    chosen = report.chosen
    if not (chosen.loo_position_mm > UNEXPLAINED_MM or chosen.loo_rotation > UNEXPLAINED_ROTATION):
        return  # nan (undefined) included
    joints = f"joints {columns.start + 1}..{columns.stop}"
    hint = (
        "is F_I the frame of a point on link k, moved by those joints alone (were F and F_I "
        "swapped?), or is the basis too small for the arm?"
        if parts > 1 and columns.start == 0
        else "is the basis too small for the arm (more nodes, a higher degree), or do the "
        "frames come from more than one arm or base placement?"
    )
    warn(
        f"fit: {name}'s output varies with more than {joints} explain: its leave-one-out error "
        f"is {chosen.loo_position_mm:.3g} mm and {chosen.loo_rotation:.3g} per rotation entry "
        f"({report.label}), far beyond a pose sensor's noise; {hint}"
    )


def fit_model(
    cls: type[Model],
    joints: Tensor,
    outputs: Sequence[Tensor],
    columns: Sequence[slice],
    ranges: Tensor | Sequence[Sequence[float]] | None,
    joint_types: Sequence[str] | None,
    context: object,
    options: Mapping[str, Any],
) -> Model:
    """The model of class ``cls`` whose PSOMs map joints ``columns[j]`` (and the context) to
    ``outputs[j] (M, 4, 4)``, fitted with ``options`` (the basis and the settings)."""
    types, table, fit_options, settings, values = prepare_fit(
        joints, outputs, ranges, joint_types, context, options
    )
    with running_on(threads_for(joints.shape[0], settings["threads"])):
        psoms, reports, factors = fit_parts(
            joints, outputs, columns, table, types, settings["position_weight"], fit_options,
            values,
        )  # fmt: skip
    return cls.from_psoms(
        psoms, reports=reports, factors=factors, joint_types=types,
        contexts=0 if values is None else values.shape[1], **settings,
    )  # fmt: skip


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
    weights = refit(folded, psom.size, ridge, f"{what}'s basis", lacking)
    if not bool(torch.isfinite(weights).all()):
        raise Undetermined(f"update: {what}'s folded information gives no finite reference vectors")
    return folded, weights.reshape(psom.weights.shape)


def fold_parts(
    psoms: Sequence[PSOM],
    factors: Sequence[Tensor],
    inputs: Sequence[Tensor],
    outputs: Sequence[Tensor],
    forget: float,
    ridges: Sequence[float],
) -> tuple[list[tuple[Tensor, Tensor]], Tensor, list[tuple[int, float]]]:
    """Every PSOM's fold (:func:`fold_part`) of movements whose inputs are ``inputs[j] (M,
    m_j)`` and outputs ``outputs[j] (M, 4, 4)``, the new movements that disagree with the rest
    far beyond the noise against the folded fit left out
    (:func:`~torch_psom.fit.leave_out_far_rows`). Nothing is changed. Returns the folds
    ``(factor, weights)``, the movements kept and those left out (index, residual in mm)."""
    M = inputs[0].shape[0]
    folds: list[tuple[Tensor, Tensor]] = []

    def fold_again(rows: Tensor) -> None:
        folds[:] = [
            fold_part(p, f, x[rows], y[rows], forget, ridge, f"PSOM {j + 1}")
            for j, (p, f, x, y, ridge) in enumerate(
                zip(psoms, factors, inputs, outputs, ridges, strict=True)
            )
        ]

    def farthest(rows: Tensor) -> FarRow | None:
        found = []
        for p, (factor, weights), x, y in zip(psoms, folds, inputs, outputs, strict=True):
            design = p.design(x[rows])
            residual = frame_to_vector(y[rows]) - design @ weights.reshape(p.size, -1)
            found.append(farthest_row(residual, leverages(factor[: p.size, : p.size], design)))
        return farthest_of(found)

    fold_again(torch.arange(M, device=inputs[0].device))
    rows, named = leave_out_far_rows(M, farthest, fold_again, "drop", inputs[0].device)
    return folds, rows, named


def folded_report(
    report: FitReport, factor: Tensor, weights: Tensor, metric: Tensor, movements: float
) -> None:
    """Refresh ``report`` after an update: the movements it now holds (the old scaled by
    ``forget``), the residual its factor says the new reference vectors leave, one more
    update (its candidates' errors stay the fit's)."""
    report.movements = movements
    report.residual_rms = residual_rms(factor, weights.reshape(-1, weights.shape[-1]), metric,
                                       movements)  # fmt: skip
    report.updates += 1


def checked_movements(
    model: LearnedIK,
    joints: Tensor,
    end_poses: Tensor,
    mid_poses: Tensor | None,
    context: float | Tensor | None,
) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
    """Measured movements for ``model``'s ``validate`` and ``update``, checked: joints ``(M,
    n)`` inside the learned ranges, ``F (M, 4, 4)``, ``F_I (M, c, 4, 4)`` or None, context
    ``(M, p)`` or None."""
    ref = model.psoms[0].weights
    joints = check_tensor("joints", joints, (None, model.dof))
    check_like("joints", joints, ref, "the model's buffers")
    check_inside("joints", joints, model.joint_ranges, "joint")
    M = joints.shape[0]
    F = check_frames("end_poses", end_poses, M)
    check_like("end_poses", F, joints, "joints")
    F_I = None
    if mid_poses is not None and model.chain is not None:
        raise ValueError(
            "mid_poses: this model learned its cut frames from the end frame alone (they "
            "are latent, known up to a constant transform): give end_poses only"
        )
    if mid_poses is not None:
        cuts = len(model.psoms) - 1 if model.right else 0
        if cuts == 0:
            raise ValueError("mid_poses: a ClassicIK has no cut points; give end_poses only")
        shape = (M, 4, 4) if cuts == 1 and mid_poses.ndim == 3 else (M, cuts, 4, 4)
        check_tensor("mid_poses", mid_poses, shape)
        check_like("mid_poses", mid_poses, joints, "joints")
        F_I = check_frames("mid_poses", mid_poses.reshape(-1, 4, 4)).reshape(M, cuts, 4, 4)
    values = check_context(context, (M,), model.context_ranges, ref)
    return joints, F, F_I, values


def part_outputs(model: LearnedIK, F: Tensor, F_I: Tensor | None) -> list[Tensor]:
    """What each of ``model``'s PSOMs outputs, from measured ``F (M, 4, 4)`` and ``F_I (M, c,
    4, 4)``."""
    if not model.right:
        return [F]
    if F_I is None:
        raise ValueError("mid_poses: a CompositeIK learns from F_I too: give it")
    return virtual_outputs(F, F_I)


def update_parts(
    model: LearnedIK,
    joints: Tensor,
    F: Tensor,
    F_I: Tensor | None,
    context: Tensor | None,
    forget: float,
) -> None:
    """Fold checked movements (:func:`checked_movements`) into a model fitted with its cut
    frames measured, in place, all or nothing (:func:`fold_parts` first), its reports
    following."""
    columns = [part.columns for part in model.relation.parts]
    ridges = [r.ridge for r in model.reports] if model.reports else [0.0] * len(columns)
    folds, kept, named = fold_parts(  # every part first: nothing changes if any fails
        model.psoms, model.factors, [part_inputs(joints, c, context) for c in columns],
        part_outputs(model, F, F_I), forget, ridges,
    )  # fmt: skip
    metric = pose_weights(model.position_weight, dtype=joints.dtype, device=joints.device)
    for j, (psom, factor, (folded, weights)) in enumerate(
        zip(model.psoms, model.factors, folds, strict=True)
    ):
        factor.copy_(folded)
        psom.assign(weights)
        if model.reports:
            movements = forget * model.reports[j].movements + kept.shape[0]
            folded_report(model.reports[j], folded, weights, metric, movements)
            model.reports[j].name_outliers(named)
