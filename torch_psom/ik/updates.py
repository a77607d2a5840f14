"""The update of a fitted model (:meth:`~torch_psom.ik.learned.LearnedIK.update`): its state
with new movements folded in, computed whole (and in the dtype every fit computes in, float64:
:mod:`torch_psom.fit.precision`) before the model takes it, in its own dtype.

A model fitted with its cut frames measured folds the movements into each PSOM's least-squares
factor (:func:`~torch_psom.ik.fitting.update_parts`); one learned from the end frame alone
refits its chain and then its virtual robots (:func:`~torch_psom.ik.end_frames.
update_end_frames`).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from torch import Tensor

from torch_psom.fit import FitReport
from torch_psom.fit.precision import FIT_DTYPE
from torch_psom.ik.chain import LatentChain
from torch_psom.ik.end_frames import update_end_frames
from torch_psom.ik.fitting import Update, part_outputs, update_parts
from torch_psom.ik.relation import build
from torch_psom.psom import PSOM


def check_update(forget: object, residual_kept: bool) -> float:
    """``forget`` as a float, checked before anything else of an update: in ``[0, 1]``, and a
    model whose residual was not kept (``residual_kept``, its
    :attr:`~torch_psom.ik.learned.LearnedIK.residual_kept`).

    Raises:
        ValueError: ``forget`` not a number in ``[0, 1]``; a model whose virtual robots were
            refitted to its log beyond the rigid chain (``residual="auto"``, kept)."""
    if not (isinstance(forget, (int, float)) and 0.0 <= forget <= 1.0):
        raise ValueError(f"forget: expected a number in [0, 1], got {forget!r}")
    if residual_kept:
        raise ValueError(
            "update: this model's virtual robots were refitted to its log beyond the rigid "
            "chain (residual kept, fit_reports[0].residual); an update would refit the chain "
            "alone: fit again on the whole log with residual='auto'"
        )
    return float(forget)


def updated(
    psoms: Sequence[PSOM],
    factors: Sequence[Tensor],
    reports: Sequence[FitReport],
    chain: LatentChain | None,
    *,
    contexts: int,
    position_weight: float,
    right: bool,
    joint_types: Sequence[str],
    joints: Tensor,
    F: Tensor,
    F_I: Tensor | None,
    context: Tensor | None,
    forget: float,
    ranges: Tensor | None = None,
    sessions: tuple[Tensor, Tensor] | None = None,
) -> Update:
    """The state of a model (its PSOMs, factors, reports and chain; ``contexts`` context inputs,
    its ``position_weight``, ``right``: a CompositeIK's relation) after checked movements
    ``joints (M, n)``, ``F (M, 4, 4)``, ``F_I (M, c, 4, 4)`` (or None) and ``context (M, p)``
    are folded in with ``forget`` (and, for a rigid chain, the model given new learned
    ``ranges (n, 2)``; the movements' ``sessions``, as
    :func:`~torch_psom.ik.end_frames.update_end_frames` takes them), in the model's dtype.
    Nothing is changed.

    Raises:
        ValueError: the movements (with what ``forget``, checked by :func:`check_update`,
            leaves of the old information) do not determine the model, or it keeps no factor
            to fold into; new ranges or sessions for a model whose parts hold only where they
            were learned."""
    dtype = psoms[0].weights.dtype

    def wide(t: Tensor | None) -> Tensor | None:
        return None if t is None else t.to(FIT_DTYPE)

    if dtype != FIT_DTYPE:
        psoms = [copy.deepcopy(p).to(FIT_DTYPE) for p in psoms]
        factors = [f.to(FIT_DTYPE) for f in factors]
        chain = None if chain is None else copy.deepcopy(chain).to(FIT_DTYPE)
    relation = build(psoms, contexts, position_weight, right)
    joints, F = joints.to(FIT_DTYPE), F.to(FIT_DTYPE)
    F_I, context = wide(F_I), wide(context)
    if chain is not None:
        spans = torch.stack(psoms[0].bounds(), -1)[psoms[0].dim - contexts :] if contexts else None
        update = update_end_frames(
            relation, reports, chain, joint_types, spans, joints, F, context, forget,
            wide(ranges), sessions,
        )  # fmt: skip
    elif ranges is not None or sessions is not None:
        raise ValueError(
            f"{'ranges' if sessions is None else 'sessions'}: a model learned with F_I holds "
            "only over the ranges and in the frames it was learned in; fit it again on a log "
            "over the new ranges (sessions are a rigid chain's, learned from end frames alone)"
        )
    else:
        update = update_parts(
            relation, factors, reports, joints, part_outputs(right, F, F_I), context, forget
        )
    return Update(
        [w.to(dtype) for w in update.weights],
        [f.to(dtype) for f in update.factors],
        update.reports,
        None if update.chain is None else update.chain.to(dtype),
        None if update.psoms is None else [p.to(dtype) for p in update.psoms],
    )
