"""What a rigid chain leaves, learned where the log shows it: a fit from end frames
(``residual="auto"``) refits its virtual robots to the log itself, and keeps them only where
they predict held-out movements better than the chain.

A rigid chain holds a stiff arm exactly, but not one whose joints yield under its load, nor gear
and encoder errors: what it leaves at the movements varies smoothly with the joints. The
virtual robots are maps of their own joints (``N_1 ... N_c = F N_(c+1)``,
:mod:`~torch_psom.ik.relation`), not a chain: fitted to the log they hold any such smooth
map, up to what crosses a cut. They are refitted by alternating least squares from the chain's
virtual robots: each in turn fitted (:func:`~torch_psom.ik.fitting.fit_part`, its basis chosen
by leave-one-out error) to the frames the measured ``F`` and the others' give it, until the
log's residual stops falling. Each target is a product of rigid frames, so the gauge the parts
share (``N_j G``, ``G^-1 N_(j+1)``) stays where the chain's virtual robots put it.

Judged as the chain was: the refitted virtual robots' held-out position error (``FOLDS``-fold,
their bases chosen once on every movement, refitted per fold) against the chain's
leave-one-out error (from its leverages, closed form); kept only below ``KEEP`` times the
chain's, by more than the noise of the comparison (``SIGMAS`` standard errors of the paired
difference), with an amplification the judgement would not warn about. Otherwise the model
keeps the chain's virtual robots, and its reports say why.
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import replace

import torch
from torch import Tensor

from torch_psom.fit import FitReport, Fitted
from torch_psom.fit.coverage import WARN_AMPLIFICATION
from torch_psom.ik.arguments import Options
from torch_psom.ik.chain import LatentChain
from torch_psom.ik.chain_fit import ChainFit
from torch_psom.ik.fitting import fit_part
from torch_psom.ik.relation import part_inputs
from torch_psom.ik.sessions import session_frames
from torch_psom.pose import invert_frames, pose_frames, pose_vectors, pose_weights
from torch_psom.psom import PSOM

# Rounds of alternating least squares, at most; a round that lowers the log's residual by less
# than STALL of it ends them.
ROUNDS = 4
STALL = 0.01
# The held-out judgement: folds, the fraction of the chain's error to beat, and by how many
# standard errors of the paired difference of squared errors.
FOLDS = 5
KEEP = 0.8
SIGMAS = 2.0

# A part refitted to its target frames ``(m, 4, 4)``: the fit and its frames at the rows.
PartFit = Callable[[int, Tensor], tuple[Fitted, Tensor]]


def _product(frames: Sequence[Tensor], like: Tensor) -> Tensor:
    """``frames[0] @ ... @ frames[-1]`` ``(m, 4, 4)``; the identity for none."""
    eye = torch.eye(4, dtype=like.dtype, device=like.device).expand_as(like)
    return functools.reduce(torch.matmul, frames, eye)


def end_frames(frames: Sequence[Tensor]) -> Tensor:
    """The model's end frame ``N_1 ... N_c N_(c+1)^-1`` ``(m, 4, 4)`` from its parts' frames."""
    return _product(frames[:-1], frames[-1]) @ invert_frames(frames[-1])


def part_target(frames: Sequence[Tensor], j: int, F: Tensor) -> Tensor:
    """What part ``j`` must output ``(m, 4, 4)`` for the others' ``frames`` to give the end
    frames ``F (m, 4, 4)``: ``F^-1 N_1 ... N_c`` for the last, else ``(N_1 ... N_(j-1))^-1 F
    N_(c+1) (N_(j+1) ... N_c)^-1``."""
    last = len(frames) - 1
    if j == last:
        return invert_frames(F) @ _product(frames[:last], F)
    before = invert_frames(_product(frames[:j], F))
    return before @ F @ frames[last] @ invert_frames(_product(frames[j + 1 : last], F))


def _cost(frames: Sequence[Tensor], F: Tensor, metric: Tensor) -> float:
    """RMS of the weighted pose-vector residual of the parts' end frames against ``F``."""
    left = pose_vectors(end_frames(frames)) - pose_vectors(F)
    return float((left.square() * metric).sum(-1).mean().sqrt())


def alternate(
    F: Tensor, frames: list[Tensor], fit: PartFit, metric: Tensor, rounds: int
) -> tuple[list[Fitted], int, float]:
    """The parts refitted to ``F (m, 4, 4)`` in turn, from their ``frames (m, 4, 4)`` each, for
    at most ``rounds`` rounds, until the residual (in the pose ``metric (9,)``) stops falling by
    ``STALL``: the best round's fits, the rounds it took and its residual."""
    best: list[Fitted] = []
    cost, used = math.inf, 0
    for count in range(1, rounds + 1):
        fits = []
        for j in range(len(frames)):
            fitted, frames[j] = fit(j, part_target(frames, j, F))
            fits.append(fitted)
        now = _cost(frames, F, metric)
        if now >= cost:
            break
        best, used, falling, cost = fits, count, now < (1 - STALL) * cost, now
        if not falling:
            break
    return best, used, cost


def chain_loo_mm(
    chain: LatentChain,
    joints: Tensor,
    context: Tensor | None,
    F: Tensor,
    sessions: Tensor | None,
) -> Tensor:
    """The chain's leave-one-out position error ``(M,)`` (mm) at its movements (``sessions
    (M,)`` their session indices): each residual over one less its leverage."""
    residual, leverage = chain.movements(
        chain.flat(), chain.information, joints, context, F, sessions
    )  # (M, 12): the weighted top rows, position in the last column
    position = residual[:, 3::4] / chain.position_weight**0.5
    return 1000 * position.norm(dim=-1) / (1 - leverage)


def _decision(rigid_mm: Tensor, residual_mm: Tensor, amplification: float) -> str:
    """Why the residual model is refused (empty where it is kept), from the chain's
    leave-one-out and its held-out errors ``(M,)`` (mm) and its amplification."""
    rigid, kept = rigid_mm.square(), residual_mm.square()
    gain = rigid - kept
    noise = float(gain.std() / math.sqrt(gain.shape[0]))
    if float(kept.mean().sqrt()) >= KEEP * float(rigid.mean().sqrt()):
        return f"refused: not below {KEEP:g} times the rigid chain's"
    if float(gain.mean()) <= SIGMAS * noise:
        return (
            f"refused: the gain in mean squared error ({float(gain.mean()):.3g} mm^2) is within "
            f"{SIGMAS:g} standard errors of it ({noise:.3g} mm^2)"
        )
    if amplification > WARN_AMPLIFICATION:
        return (
            f"refused: the log determines it {amplification:.0f} times worse over the learned "
            f"ranges than at the movements (above {WARN_AMPLIFICATION:g})"
        )
    return ""


def refit_to_log(
    chain: LatentChain,
    psoms: Sequence[PSOM],
    columns: Sequence[slice],
    reports: Sequence[FitReport],
    fitted: ChainFit,
    joints: Tensor,
    F: Tensor,
    context: Tensor | None,
    sessions: tuple[Tensor, Tensor] | None,
    ranges: Tensor,
    types: Sequence[str],
) -> tuple[list[PSOM], list[FitReport]]:
    """The virtual robots of a fit from end frames (``psoms`` of the joints ``columns``, fitted
    to its ``chain``, with their ``reports``; the chain's fit ``fitted``) refitted to the log,
    ``joints (M, n)``, ``F (M, 4, 4)``, ``context (M, p)`` or None, in ``sessions`` (movement
    indices and labels, or None), the bad rows the chain fit named left out, over the learned
    ``ranges (n, 2)``: those PSOMs and their reports where they are kept, else ``psoms`` and
    their reports, each saying what was tried and why
    (:attr:`~torch_psom.fit.FitReport.residual`)."""
    rows = torch.ones(joints.shape[0], dtype=torch.bool, device=joints.device)
    rows[list(fitted.outliers)] = False
    joints, F = joints[rows], F[rows]
    context = None if context is None else context[rows]
    index = None if sessions is None else sessions[0][rows]
    rigid_mm = chain_loo_mm(chain, joints, context, F, index)
    measured = F
    placed = None if sessions is None else session_frames(
        chain, sessions[1][index], F.shape[0], F
    )  # fmt: skip
    if placed is not None:  # the first session's frames: the chain's and the parts'
        F = invert_frames(placed[0]) @ F @ invert_frames(placed[1])
    metric = pose_weights(chain.position_weight, dtype=F.dtype, device=F.device)

    def fitter(at: Tensor, again: Sequence[Fitted] | None) -> PartFit:
        def fit(j: int, target: Tensor) -> tuple[Fitted, Tensor]:
            values = None if context is None else context[at]
            part = fit_part(
                joints[at], target, columns, j, ranges, types, metric, Options(), values,
                None if again is None else again[j], context,
            )  # fmt: skip
            return part, pose_frames(part.psom(part_inputs(joints[at], columns[j], values)))

        return fit

    def frames_at(parts: Sequence[PSOM], at: Tensor) -> list[Tensor]:
        values = None if context is None else context[at]
        return [pose_frames(p(part_inputs(joints[at], c, values)))
                for p, c in zip(parts, columns, strict=True)]  # fmt: skip

    every = torch.arange(F.shape[0], device=F.device)
    fold = every % FOLDS
    tried = "virtual robots refitted to the log"
    try:
        with warnings.catch_warnings(record=True):  # intermediate targets: judged below
            fits, used, cost = alternate(F, frames_at(psoms, every), fitter(every, None), metric,
                                         ROUNDS)  # fmt: skip
            held_mm = F.new_empty(F.shape[0])
            for f in range(FOLDS):
                train, test = every[fold != f], every[fold == f]
                parts, _, _ = alternate(F[train], frames_at(psoms, train),
                                        fitter(train, fits), metric, used)  # fmt: skip
                reached = end_frames(frames_at([p.psom for p in parts], test))
                if placed is not None:  # as its session measures it, as the chain's error
                    reached = placed[0][test] @ reached @ placed[1][test]
                off = reached[:, :3, 3] - measured[test, :3, 3]
                held_mm[test] = 1000 * off.norm(dim=-1)
    except ValueError as error:
        said = f"{tried}: refused: {error}"
        return list(psoms), [replace(r, residual=said) for r in reports]
    judged = [p.report.amplification for p in fits if not math.isnan(p.report.amplification)]
    amplification = max(judged, default=math.nan)  # nan: a grid's, spread by construction
    labels = ", ".join(p.report.label for p in fits)
    numbers = (
        f"{tried} ({labels}; {used} round(s) of alternating least squares): held-out "
        f"{_rms(held_mm):.3g} mm RMS ({FOLDS}-fold) vs the rigid chain's {_rms(rigid_mm):.3g} "
        "mm (leave-one-out)"
    )
    refused = _decision(rigid_mm, held_mm, amplification)
    if refused:
        return list(psoms), [replace(r, residual=f"{numbers}: {refused}") for r in reports]
    kept = [
        replace(
            report,
            source=f"{report.source}; the virtual robots then refitted to the log",
            label=part.report.label,
            candidates=part.report.candidates,
            residual_rms=cost,
            amplification=part.report.amplification,
            unknowns=part.report.unknowns,
            equations=part.report.equations,
            residual=f"{numbers}: kept",
            residual_kept=True,
        )
        for report, part in zip(reports, fits, strict=True)
    ]
    return [p.psom for p in fits], kept


def _rms(values: Tensor) -> float:
    return float(values.square().mean().sqrt())
