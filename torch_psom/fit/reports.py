"""What a fit says of itself: the inputs it saw (:class:`Axis`), the bases it tried
(:class:`Candidate`) and its report (:class:`FitReport`), and a fitted PSOM with them
(:class:`Fitted`). Reports are frozen: a later stage (an update, the rows a screening named)
makes a new one with :func:`dataclasses.replace`, so a field means one thing in every model.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any, NamedTuple

from torch import Tensor

from torch_psom.psom import PSOM


@dataclass(frozen=True)
class Axis:
    """One input of a PSOM as the fit sees it.

    Attributes:
        kind: ``"revolute"`` (radians), ``"prismatic"`` (metres) or ``"context"`` (the user's
            unit: payload, temperature, ...).
        low, high: the learned range.
        name: for messages, e.g. ``"joint 3"``.
    """

    kind: str
    low: float
    high: float
    name: str


@dataclass(frozen=True)
class Candidate:
    """One basis the fit tried.

    Attributes:
        label: e.g. ``"fourier degree 1"``, ``"lagrange 8x8x8 (the grid's nodes)"``.
        functions: ``P``, the number of tensor-product functions.
        loo_rms: RMS over the movements of the weighted leave-one-out residual, in the solve's
            metric (metres for position, scaled by the position weight's square root, and
            rotation entries); ``inf`` where it is undefined (a basis that interpolates).
        loo_position_mm: mean leave-one-out position error (mm); ``nan`` where undefined.
        loo_rotation: mean leave-one-out error of the six rotation entries; ``nan`` likewise.
        note: why the candidate was not usable, if it was not.
    """

    label: str
    functions: int
    loo_rms: float = math.inf
    loo_position_mm: float = math.nan
    loo_rotation: float = math.nan
    note: str = ""


@dataclass(frozen=True)
class Session:
    """One session of a log (a setup: the tracker's placement, the tool's mounting) as a rigid
    chain learned it from end frames: a movement of this session measures ``base @ F @ tool``,
    ``F`` the end frame in the first session's frames (the chain's own).

    Attributes:
        label: the session's label (``fit(..., sessions=)``).
        movements: its movements kept.
        base, tool: ``(4, 4)`` frames as nested tuples, relative to the first session's (the
            identity for the first).
        position_mm, orientation_deg: RMS residual of the chain at its movements.
    """

    label: int
    movements: int
    base: tuple[tuple[float, ...], ...]
    tool: tuple[tuple[float, ...], ...]
    position_mm: float
    orientation_deg: float

    @property
    def moved(self) -> tuple[float, float, float, float]:
        """How far its base and tool are from the first session's: base mm and deg, tool mm
        and deg."""
        out = []
        for frame in (self.base, self.tool):
            R = [row[:3] for row in frame[:3]]
            sine = math.hypot(R[2][1] - R[1][2], R[0][2] - R[2][0], R[1][0] - R[0][1]) / 2
            angle = math.atan2(sine, (R[0][0] + R[1][1] + R[2][2] - 1) / 2)
            out += [1000 * math.hypot(*(row[3] for row in frame[:3])), math.degrees(angle)]
        return out[0], out[1], out[2], out[3]


@dataclass(frozen=True)
class FitReport:
    """How one PSOM was fitted: the basis chosen from ``candidates`` and why.

    Attributes:
        label: the chosen basis.
        movements: how many movements its information holds: those it was fitted to, bad rows
            left out (an update adds the rows it kept to the old, scaled by ``forget``).
        ridge: the ridge factor used (relative to the mean of ``diag(Phi^T Phi)``).
        residual_rms: RMS of the weighted residual the model leaves (the solve's metric) at the
            movements it was last given, the rows kept (the fit's, or the last update's):
            sensor noise, what the basis cannot represent, and rounding.
        candidates: every basis tried, in order of preference.
        source: what the PSOM was fitted to: empty for the measured outputs of its virtual
            robot; for a model learned from the end frame alone, the chain learned (whose
            residual, iterations and judgement the following fields hold), the PSOM then
            being fitted to that chain's own outputs (``candidates``).
        iterations: the chain fit's alternating sweeps and solver iterations, all its solves
            (and its bad rows' refits) summed; an update's, likewise (0: a linear fit).
        converged: the chain fit's solver stopped on a tolerance, not its iteration limit.
        amplification: how many times worse the log determines the model over the learned
            ranges than at its movements (:func:`~torch_psom.fit.coverage.coverage`; nan: not
            judged).
        judgement: what the log leaves poorly determined, or what the fit leaves that it
            should not (empty where nothing).
        unknowns, equations: the parameters the fit determines (beyond their gauge) and the
            independent numbers its movements give the residual (as many as ``movements``
            hold): a linear fit's functions times the pose vector's 9 components, and its
            movements times 9; a rigid chain's ``4 n_R + 2 n_P + 6`` and 6 per frame (a rigid
            frame's degrees of freedom); a chain of factors' coefficients beyond the gauge and
            12 per frame (every entry of a frame's top rows, which affine factors can miss).
        updates: how many updates were folded in since the fit (``movements`` and
            ``residual_rms`` follow them; the candidates' errors are the fit's).
        outliers: the movements (rows of the log, or of the last update's) that disagreed
            with the rest far beyond the noise, left out unless the fit was told to keep them.
        outlier_residuals: their leave-one-out position residuals when found (mm).
        explained: False where the fit's residual says the model is not the arm (a chain
            leaving more at its movements than a rigid chain of these joints should, a part
            whose output varies with more than its joints), kept only because the fit was
            told to (``unexplained="keep"``); its solves then come back not converged.
        sessions: for a rigid chain fitted to a log in sessions (``fit(..., sessions=)``),
            each session's frames and residual (:class:`Session`); empty otherwise.
        changes: for a rigid chain fitted from a nominal model (``fit(..., nominal=)``), what
            changed against it, as a table (:meth:`Changes.table
            <torch_psom.ik.changes.Changes.table>`); empty otherwise.
        residual: for a fit from end frames with ``residual="auto"``, what was tried beyond
            the rigid chain, its held-out error against the chain's, and the decision
            (:mod:`~torch_psom.ik.residual`); empty where nothing was tried.
        residual_kept: the virtual robots are that residual model's, refitted to the log,
            not the chain's outputs (``label``, ``candidates``, ``residual_rms``,
            ``amplification``, ``unknowns`` and ``equations`` are then theirs).
    """

    label: str
    movements: float
    ridge: float
    residual_rms: float
    candidates: tuple[Candidate, ...] = ()
    source: str = ""
    iterations: int = 0
    converged: bool = True
    amplification: float = math.nan
    judgement: str = ""
    unknowns: int = 0
    equations: int = 0
    updates: int = 0
    outliers: tuple[int, ...] = ()
    outlier_residuals: tuple[float, ...] = ()
    explained: bool = True
    sessions: tuple[Session, ...] = ()
    changes: str = ""
    residual: str = ""
    residual_kept: bool = False

    def with_outliers(self, named: Sequence[tuple[int, float]]) -> FitReport:
        """This report naming the movements a fit found far beyond the noise: ``(index,
        leave-one-out position residual in mm)`` each
        (:func:`~torch_psom.fit.screening.screen`)."""
        return replace(
            self,
            outliers=tuple(i for i, _ in named),
            outlier_residuals=tuple(mm for _, mm in named),
        )

    def updated(
        self, movements: float, residual_rms: float, named: Sequence[tuple[int, float]]
    ) -> FitReport:
        """The report of a linear fit after one more update: the movements its information
        now holds (the old scaled by ``forget``), the residual left at the update's rows kept,
        the rows it named; the candidates' errors stay the fit's."""
        per_movement = self.equations / max(self.movements, 1.0)
        return replace(
            self.with_outliers(named),
            movements=movements,
            residual_rms=residual_rms,
            equations=round(per_movement * movements),
            updates=self.updates + 1,
        )

    @property
    def chosen(self) -> Candidate:
        """The candidate that was chosen."""
        return next(c for c in self.candidates if c.label == self.label)

    @property
    def error_estimate(self) -> float:
        """The model's expected RMS error at the movements, in the solve's metric: the fit's
        residual times ``sqrt(P / (M - P))``, the standard error of a least-squares fit of
        ``P`` functions to ``M`` samples (``M - P`` taken as 1 for an interpolating fit, whose
        residual is rounding); for a chain, ``sqrt(unknowns / (equations - unknowns))``."""
        if self.unknowns:
            ratio = self.unknowns / max(self.equations - self.unknowns, 1.0)
        else:  # a linear fit's report written before it counted its unknowns
            P = self.chosen.functions
            ratio = P / max(self.movements - P, 1.0)
        return self.residual_rms * math.sqrt(ratio)

    def to_dict(self) -> dict[str, Any]:
        """Plain numbers, strings and lists, for saved models."""
        data = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in data.items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FitReport:
        """The report of :meth:`to_dict` (or of an older release, with fewer fields)."""
        known = {f: data[f] for f in cls.__dataclass_fields__ if f in data}
        for name in ("outliers", "outlier_residuals"):
            if name in known:
                known[name] = tuple(known[name])
        candidates = tuple(Candidate(**c) for c in data["candidates"])
        sessions = tuple(
            Session(**{**s, "base": _frame(s["base"]), "tool": _frame(s["tool"])})
            for s in data.get("sessions", [])
        )
        return cls(**{**known, "candidates": candidates, "sessions": sessions})


def _frame(rows: Sequence[Sequence[float]]) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(v) for v in row) for row in rows)


class Fitted(NamedTuple):
    """A fitted PSOM, its report and its factor.

    Attributes:
        psom: the PSOM.
        report: :class:`FitReport`.
        factor: ``(P + d, P + d)`` the triangular factor of ``[Phi Y]``, or ``(0, 0)`` when
            ``P > MAX_FACTOR`` (no online updates).
        residuals: ``(M, d)`` what the fit leaves at each sample.
        leverage: ``(M,)`` each sample's leverage (1: the fit interpolates it).
    """

    psom: PSOM
    report: FitReport
    factor: Tensor
    residuals: Tensor
    leverage: Tensor
