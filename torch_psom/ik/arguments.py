"""A fit's arguments, checked: its options (the basis, resolved once,
:class:`~torch_psom.fit.BasisOptions`; the ridge; what to do with bad rows, with a residual no
model of these joints leaves, and beyond a rigid chain), the log (joints, frames, context
inputs, in the fit's dtype), the learned ranges, and the units the movements look measured
in."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple, TypedDict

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
    BasisOptions,
    check_outliers,
)
from torch_psom.fit.precision import FIT_DTYPE
from torch_psom.ik.settings import Settings, check_settings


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
    unexplained: str
    residual: str


class FitAndSettings(FitOptions, Settings, total=False):
    """The keyword options of ``fit``: the basis (:class:`FitOptions`) and the solve
    :class:`~torch_psom.ik.settings.Settings`."""


class Options(NamedTuple):
    """A fit's options, checked: the basis (resolved, :class:`~torch_psom.fit.BasisOptions`),
    the ridge, the tolerance that groups grid nodes, what to do with bad rows, with a fit
    whose residual says it is not the arm (``"refuse"``, or ``"keep"`` it: its solves then
    say so, :attr:`~torch_psom.ik.results.IKStatus.UNFIT`), and whether a fit from end
    frames tries what its rigid chain leaves (``residual``: ``"off"`` or ``"auto"``,
    :mod:`~torch_psom.ik.residual`)."""

    basis: BasisOptions = BasisOptions()
    ridge: float = 0.0
    tolerance: float = 1e-6
    outliers: str = "drop"
    unexplained: str = "refuse"
    residual: str = "off"


def split_options(options: Mapping[str, Any]) -> tuple[Options, dict[str, Any]]:
    """The fit's options (checked, the basis resolved) and the rest (the solve settings;
    anything else is refused when the settings are checked)."""
    fit_keys = set(FitOptions.__annotations__)
    given = {k: v for k, v in options.items() if k in fit_keys}
    basis = BasisOptions.of(
        given.get("basis"), given.get("degree"), given.get("context_degree"),
        given.get("nodes"), given.get("local"),
    )  # fmt: skip
    checked = Options(
        basis,
        float(given.get("ridge", 0.0)),
        float(given.get("tolerance", 1e-6)),
        check_outliers(given.get("outliers", "drop")),
        check_unexplained(given.get("unexplained", "refuse")),
        check_residual(given.get("residual", "off")),
    )
    return checked, {k: v for k, v in options.items() if k not in fit_keys}


def check_unexplained(mode: object) -> str:
    """``mode``, what a fit does where its residual says the model is not the arm:
    ``"refuse"`` (a ``ValueError``) or ``"keep"`` (else a ``ValueError`` naming
    ``unexplained``)."""
    if mode not in ("refuse", "keep"):
        raise ValueError(f"unexplained: expected 'refuse' or 'keep', got {mode!r}")
    return str(mode)


def check_residual(mode: object) -> str:
    """``mode``, whether a fit from end frames tries a residual beyond its rigid chain:
    ``"off"`` or ``"auto"`` (else a ``ValueError`` naming ``residual``)."""
    if mode not in ("off", "auto"):
        raise ValueError(f"residual: expected 'off' or 'auto', got {mode!r}")
    return str(mode)


def unexplained_fit(message: str, mode: str) -> None:
    """Refuse a fit whose residual says it is not the arm (``message`` says why), or, with
    ``mode="keep"``, warn that its solves will say so."""
    said = message if message.endswith(("?", ".", ")")) else message + "."
    if mode == "refuse":
        raise ValueError(
            f"{said} Refused: the model would not be the arm (unexplained='keep' keeps it, and "
            "its solves come back not converged, status UNFIT)"
        )
    warn(f"{said} Kept (unexplained='keep'): its solves come back not converged (UNFIT)")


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


def in_fit_dtype(
    joints: Tensor, frames: Mapping[str, Tensor], context: Tensor | None
) -> tuple[Tensor, dict[str, Tensor], Tensor | None]:
    """A checked log (:func:`check_measurements`) in the dtype every fit computes in (float64,
    :data:`~torch_psom.fit.precision.FIT_DTYPE`): its joints, frames and context (if a tensor,
    of the joints' dtype and device)."""
    if isinstance(context, Tensor):
        check_like("context", context, joints, "joints")
    wide = {name: T.to(FIT_DTYPE) for name, T in frames.items()}
    values = context.to(FIT_DTYPE) if isinstance(context, Tensor) else context
    return joints.to(FIT_DTYPE), wide, values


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


class Prepared(NamedTuple):
    """What a fit takes from its arguments, checked: the joint types, the learned ranges
    ``(n, 2)``, the basis options, the solve settings and the context inputs ``(M, p)``."""

    types: list[str]
    ranges: Tensor
    options: Options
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
    refuse or warn of units that look wrong (:func:`check_units`)."""
    types = check_joint_types(joint_types, joints.shape[1])
    table = learned_ranges(joints, ranges)
    check_units(joints, types, frames, table if ranges is not None else None)
    fit_options, given = split_options(options)
    return Prepared(
        types, table, fit_options, check_settings(given), check_fit_context(context, joints)
    )


# Positions this far from the base (metres) are no arm's: frames in millimetres, most likely.
FAR_POSITION_M = 100.0
# No arm's joint turns this many turns (datasheets stop at +/-360 deg, two turns; a joint read
# in degrees spans that many "radians" once it moves 20 degrees).
DEGREES_TURNS = 3


def check_units(
    joints: Tensor, types: Sequence[str], frames: Sequence[Tensor], ranges: Tensor | None = None
) -> None:
    """Refuse or warn where the movements look measured in other units than the fit takes
    (radians, metres): a revolute joint's given range (``ranges (n, 2)``) spanning more than
    ``DEGREES_TURNS`` turns, which no arm's joint does, is refused (degrees?); a joint of the
    log that spans so much (without ``ranges``), a prismatic one or a frame's position over
    ``FAR_POSITION_M`` (millimetres?) is warned about.

    Raises:
        ValueError: ``ranges`` given of a revolute joint spanning more than ``DEGREES_TURNS``
            turns."""
    table = ranges if ranges is not None else torch.stack([joints.amin(0), joints.amax(0)], -1)
    spans = (table[:, 1] - table[:, 0]).tolist()
    kinds = list(enumerate(zip(types, spans, strict=True)))
    turns = [j for j, (t, v) in kinds if t == "revolute" and v > DEGREES_TURNS * 2 * math.pi]
    if turns:
        widest = max(spans[j] for j in turns)
        spanned = (
            f"{_joints_named(turns)} span(s) up to {widest:.4g} rad "
            f"({widest / (2 * math.pi):.0f} turns), more than any arm's joint turns"
        )
        if ranges is not None:  # a range no arm has is a unit, not a measurement
            raise ValueError(
                f"ranges: the ranges given for {spanned}: ranges are in radians (were degrees "
                "given?)"
            )
        warn(f"joints: {spanned}: joints are in radians (were degrees given?)")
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
