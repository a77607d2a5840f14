"""Input checks for the public boundary: each raises with the argument's name, what was expected
and what arrived. Internals trust their inputs."""

from __future__ import annotations

import inspect
import itertools
import warnings
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

# An entry of a shape pattern: a fixed size, None for any size, or "..." for any leading dims.
ShapeEntry = int | None | str


def _fmt(pattern: Sequence[ShapeEntry]) -> str:
    inner = ", ".join("..." if p == "..." else ("*" if p is None else str(p)) for p in pattern)
    return f"({inner}{',' if len(pattern) == 1 else ''})"


def check_tensor(
    name: str,
    x: object,
    shape: Sequence[ShapeEntry] | None = None,
    *,
    finite: bool = True,
    nonempty: bool = True,
) -> Tensor:
    """Check that ``x`` is a floating tensor of the given shape pattern, finite, non-empty.

    ``shape`` is matched from the right when it starts with ``"..."``, exactly otherwise.
    """
    if not isinstance(x, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")
    if shape is not None:
        leading = len(shape) > 0 and shape[0] == "..."
        fixed = list(shape[1:] if leading else shape)
        ok = x.ndim >= len(fixed) if leading else x.ndim == len(fixed)
        if ok:
            tail = x.shape[x.ndim - len(fixed) :]
            ok = all(p is None or p == n for p, n in zip(fixed, tail, strict=True))
        if not ok:
            raise ValueError(f"{name}: expected shape {_fmt(shape)}, got {tuple(x.shape)}")
    if nonempty and x.numel() == 0:
        raise ValueError(f"{name}: expected a non-empty tensor, got shape {tuple(x.shape)}")
    if finite and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name}: expected finite values, got NaN or inf")
    return x


def check_like(name: str, x: Tensor, ref: Tensor, ref_name: str) -> None:
    """Check that ``x`` has the dtype and device of ``ref`` (no silent casts or copies)."""
    if x.device != ref.device or x.dtype != ref.dtype:
        raise ValueError(
            f"{name}: expected dtype {ref.dtype} on {ref.device} (as {ref_name}), "
            f"got dtype {x.dtype} on {x.device}"
        )


def check_nodes(name: str, a: object) -> Tensor:
    """Check a node vector: floating, ``(q,)`` with ``q >= 2``, finite, strictly increasing."""
    a = check_tensor(name, a, (None,))
    if a.shape[0] < 2:
        raise ValueError(f"{name}: expected at least 2 nodes, got {a.shape[0]}")
    steps = a[1:] - a[:-1]
    if not bool((steps > 0).all()):
        i = int(torch.nonzero(steps <= 0)[0, 0])
        raise ValueError(
            f"{name}: expected strictly increasing nodes, got {a[i].item()!r} "
            f"followed by {a[i + 1].item()!r} at index {i + 1}"
        )
    return a


def check_joint_ranges(
    joint_ranges: object, dof: int | None = None, name: str = "joint_ranges"
) -> Tensor:
    """Check a joint-range table: ``(n, 2)`` floating, finite, ``low < high`` on every row."""
    ranges = check_tensor(name, joint_ranges, (dof, 2))
    bad = torch.nonzero(ranges[:, 0] >= ranges[:, 1])
    if bad.numel():
        i = int(bad[0, 0])
        raise ValueError(
            f"{name}: expected low < high for every joint, got joint {i + 1}: "
            f"[{ranges[i, 0].item()}, {ranges[i, 1].item()}]"
        )
    return ranges


# Values this far outside a range (relative to its span) count as inside it: rounding.
RANGE_SLACK = 1e-9


def outside_entries(values: Tensor, ranges: Tensor) -> Tensor:
    """``(M, k)`` bool: the entries of ``values (M, k)`` outside ``ranges (k, 2)`` (by more than
    ``RANGE_SLACK`` of each span)."""
    lower, upper = ranges.unbind(-1)
    slack = RANGE_SLACK * (upper - lower)
    return (values < lower - slack) | (values > upper + slack)


def check_inside(
    name: str,
    values: Tensor,
    ranges: Tensor,
    what: str,
    where: str = "the learned range",
    then: str = ": refused, not extrapolated",
    refuse: bool = True,
) -> None:
    """Refuse ``values: (M, k)`` outside ``ranges: (k, 2)`` (to ``RANGE_SLACK`` of each span),
    naming the first row and column outside (``what`` names a column: ``"joint"``), the range
    (``where``) and how many rows are outside; or, with ``refuse=False``, warn so."""
    lower, upper = ranges.unbind(-1)
    outside = outside_entries(values, ranges)
    if bool(outside.any()):
        row, j = (int(v) for v in torch.nonzero(outside)[0])
        message = (
            f"{name}: row {row} has {what} {j + 1} = {float(values[row, j]):.10g}, outside "
            f"{where} [{float(lower[j]):.10g}, {float(upper[j]):.10g}] "
            f"({int(outside.any(-1).sum())} row(s) outside){then}"
        )
        if refuse:
            raise ValueError(message)
        warn(message)


def check_device_available(name: str, device: str | torch.device) -> torch.device:
    """``device`` as a ``torch.device``, refused (``ValueError``) where this machine or this
    torch build has no such device (CUDA asked of a CPU build or a machine without a GPU)."""
    try:
        chosen = torch.device(device)
    except RuntimeError as error:
        raise ValueError(f"{name}: expected a torch device, got {device!r}") from error
    if chosen.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0 or (chosen.index is not None and chosen.index >= count):
            raise ValueError(
                f"{name}: {str(chosen)!r} asked, but this machine has {count} CUDA device(s) "
                f"(torch {torch.__version__}, CUDA build: {torch.version.cuda is not None}); "
                "stay on 'cpu' or install a CUDA build of torch"
            )
    return chosen


JOINT_TYPES = ("revolute", "prismatic")


def check_joint_types(joint_types: Sequence[str] | None, n: int) -> list[str]:
    """``"revolute"`` or ``"prismatic"`` per joint (all revolute if None), ``n`` of them."""
    types = ["revolute"] * n if joint_types is None else list(joint_types)
    if len(types) != n or any(t not in JOINT_TYPES for t in types):
        raise ValueError(
            f"joint_types: expected {n} of 'revolute' or 'prismatic' (one per joint), got {types}"
        )
    return types


def check_positive_int(name: str, value: object, minimum: int = 1) -> int:
    """Check that ``value`` is an int ``>= minimum`` (bools refused)."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name}: expected an int, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value}")
    return value


# Frames from sensors or FK are orthonormal to rounding; this much deviation is refused.
FRAME_TOLERANCE = 1e-6
# How far a frame read back from a file of few decimals (6: entries off by up to 5e-7) may be
# from a rotation and still be one rounded (torch_psom.tracker.orthonormalised makes it exact).
ROUNDED_TOLERANCE = 1e-4


class FrameFaults(NamedTuple):
    """Per frame ``(N,)``: not finite, a bottom row other than ``[0, 0, 0, 1]``, a rotation
    off ``R^T R = I, det R = 1`` by more than ``FRAME_TOLERANCE`` (bool), and the largest
    ``|R^T R - I|`` and the determinant (float)."""

    nonfinite: Tensor
    bottom: Tensor
    rotation: Tensor
    defect: Tensor
    det: Tensor

    @property
    def any(self) -> Tensor:
        """``(N,)`` bool: the frame has a fault."""
        return self.nonfinite | self.bottom | self.rotation


def frame_faults(T: Tensor) -> FrameFaults:
    """What is wrong with each frame of ``T (N, 4, 4)`` (pure tensor code, no host sync: for
    compiled solves, which check their targets inside the graph)."""
    nonfinite = ~torch.isfinite(T).flatten(1).all(-1)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=T.dtype, device=T.device)
    bad_bottom = (T[:, 3] - bottom).abs().amax(-1) > FRAME_TOLERANCE
    R = T[:, :3, :3]
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    defect = (R.mT @ R - eye).abs().flatten(1).amax(-1)
    det = (torch.linalg.cross(R[..., 0], R[..., 1], dim=-1) * R[..., 2]).sum(-1)  # of columns
    bad_rotation = (defect > FRAME_TOLERANCE) | ((det - 1).abs() > FRAME_TOLERANCE)
    return FrameFaults(nonfinite, bad_bottom, bad_rotation, defect, det)


def check_frames(name: str, T: object, count: int | None = None) -> Tensor:
    """Check homogeneous frames ``(N, 4, 4)`` (``N == count`` if given): finite, bottom rows
    ``[0, 0, 0, 1]``, rotations orthonormal with determinant +1 within ``FRAME_TOLERANCE``.
    One host sync when they are (the checks run at every solve)."""
    T = check_tensor(name, T, (count, 4, 4), finite=False)
    faults = frame_faults(T)
    if bool(faults.any.any()):
        if bool(faults.nonfinite.any()):
            raise ValueError(f"{name}: expected finite values, got NaN or inf")
        if bool(faults.bottom.any()):
            i = int(torch.nonzero(faults.bottom)[0, 0])
            raise ValueError(
                f"{name}: expected bottom rows [0, 0, 0, 1], got {T[i, 3].tolist()} in frame {i}"
            )
        i = int(torch.nonzero(faults.rotation)[0, 0])
        off = max(float(faults.defect[i]), abs(float(faults.det[i]) - 1))
        hint = (
            " (a frame rounded in a file: make it exact with torch_psom.tracker.orthonormalised)"
            if off <= ROUNDED_TOLERANCE
            else ""
        )
        raise ValueError(
            f"{name}: expected rotations (R^T R = I, det R = 1 within {FRAME_TOLERANCE:g}), "
            f"got |R^T R - I| = {faults.defect[i].item():.3g} and det R = "
            f"{faults.det[i].item():.6g} in frame {i}{hint}"
        )
    return T


def check_cuts(
    k: int | None, cuts: Sequence[int] | None, n: int, name: str = "cuts"
) -> tuple[int, ...]:
    """The links cut: ``k`` (one cut) or ``cuts`` (strictly increasing, in ``1..n-1``; named
    ``name`` in messages)."""
    if (k is None) == (cuts is None):
        raise ValueError("k, cuts: expected one of them (k for one cut, cuts for several)")
    if k is not None:
        check_positive_int("k", k)
        if not 1 <= k <= n - 1:
            raise ValueError(f"k: expected 1 <= k <= {n - 1} for {n} joints, got {k}")
        return (k,)
    chosen = tuple(cuts)  # type: ignore[arg-type]
    for value in chosen:
        check_positive_int(name, value)
    increasing = all(a < b for a, b in itertools.pairwise(chosen))
    if not chosen or not increasing or chosen[0] < 1 or chosen[-1] > n - 1:
        raise ValueError(
            f"{name}: expected strictly increasing links in 1..{n - 1} for {n} joints, got {chosen}"
        )
    return chosen


def warn(message: str, category: type[Warning] = UserWarning) -> None:
    """``warnings.warn`` at the user's call: the first frame outside this package, however deep
    the library's own calls run (so the warning names the user's line, and filters on it)."""
    frame, level = inspect.currentframe(), 1
    while frame is not None and str(frame.f_globals.get("__name__", "")).startswith("torch_psom"):
        frame, level = frame.f_back, level + 1
    warnings.warn(message, category, stacklevel=level)
