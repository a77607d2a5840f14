"""The solve settings shared by :class:`~torch_psom.ik.models.ClassicIK` and
:class:`~torch_psom.ik.models.CompositeIK`, their defaults and their checks."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, TypedDict

from torch import Tensor

from torch_psom._checks import check_positive_int
from torch_psom.pose import POSITION_WEIGHT

# Starting pairs a target may use, by default: over ranges of at most half a turn, and over
# wider ones, where more false minima wait (on the PUMA over +-160 deg: 98.3 % converged with
# 32, 99.9 % with 128; only the targets a start leaves unreached pay for more).
STARTS = 32
WIDE_STARTS = 128
MAX_ITERATIONS = 100


class Settings(TypedDict, total=False):
    """Solve settings shared by :class:`~torch_psom.ik.models.ClassicIK` and
    :class:`~torch_psom.ik.models.CompositeIK`.

    Keys:
        position_weight: weight of the position components (metres) against the six rotation
            entries. 1 balances them (Section III); the default 4
            (:data:`~torch_psom.pose.POSITION_WEIGHT`) favours position where the model cannot
            match both: at 64-4096 PUMA movements it halves the largest position error for 3 %
            more orientation error, and it changes nothing at 512.
        starts: starting pairs a target may use, the first included; the extra ones only for
            targets the best one leaves unreached. Default None: 32, or 128 where a revolute
            joint's learned range spans more than half a turn (:func:`default_starts`); 1 is
            the paper's setting.
        max_iterations: solver iterations per start. Default 100.
        residual_tolerance: a fixed residual below which a target counts as reached. Default
            None: per target, the residual the model's own non-rigidity explains (see
            :meth:`~torch_psom.ik.learned.LearnedIK.reached`).
    """

    position_weight: float
    starts: int | None
    max_iterations: int
    residual_tolerance: float | None


def check_settings(settings: Mapping[str, Any]) -> Settings:
    """Every setting, checked, the defaults filled in; unknown keys are a ``TypeError``."""
    if "threads" in settings:
        raise TypeError(
            "threads: no longer a setting: the library never changes torch's process-wide "
            "thread count (in torch 2.13 any torch.set_num_threads breaks batched LU solves "
            "for the rest of the process); to run on one thread, start Python with "
            "OMP_NUM_THREADS=1"
        )
    unknown = sorted(set(settings) - set(Settings.__annotations__))
    if unknown:
        raise TypeError(
            f"unexpected setting(s) {', '.join(unknown)}; the settings are "
            f"{', '.join(Settings.__annotations__)}"
        )
    weight = settings.get("position_weight", POSITION_WEIGHT)
    if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not weight > 0:
        raise ValueError(f"position_weight: expected a positive number, got {weight!r}")
    tolerance = settings.get("residual_tolerance")
    if tolerance is not None and not (isinstance(tolerance, (int, float)) and tolerance > 0):
        raise ValueError(
            f"residual_tolerance: expected a positive number or None, got {tolerance!r}"
        )
    return Settings(
        position_weight=float(weight),
        starts=None
        if settings.get("starts") is None
        else check_positive_int("starts", settings["starts"]),
        max_iterations=check_positive_int(
            "max_iterations", settings.get("max_iterations", MAX_ITERATIONS)
        ),
        residual_tolerance=None if tolerance is None else float(tolerance),
    )


def default_starts(ranges: Tensor, joint_types: Sequence[str]) -> int:
    """The starts a solve may use when not set: ``STARTS``, or ``WIDE_STARTS`` where a revolute
    joint's learned range (``ranges (n, 2)``) spans more than half a turn."""
    spans = (ranges[:, 1] - ranges[:, 0]).tolist()
    wide = any(
        t == "revolute" and span > math.pi for t, span in zip(joint_types, spans, strict=True)
    )
    return WIDE_STARTS if wide else STARTS
