"""What a log of end frames determines of a chain learned from it: the judgement of the
end-frame fit (:mod:`torch_psom.ik.chain_fit`).

The coverage (:func:`~torch_psom.fit.coverage.coverage`) of the chain's parameters by the log,
against movements spread over the learned ranges: a direction the log leaves undetermined is
refused, naming the joints it moves and where movements would add it; one whose errors grow
more than ``WARN_AMPLIFICATION`` times beyond the movements is warned about; a chain that
leaves more than ``WARN_POSITION_MM`` / ``WARN_ORIENTATION_DEG`` at its own movements (frames
no rigid chain of these joints produces) is refused unless kept.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from torch_psom._checks import warn
from torch_psom.fit.coverage import WARN_AMPLIFICATION, coverage
from torch_psom.ik.chain import LatentChain
from torch_psom.ik.fitting import unexplained_fit
from torch_psom.pose import frame_errors, pose_vectors, pose_weights

# A chain that leaves more than this at its own movements (RMS) is not a rigid chain of these
# joints: refused unless kept.
WARN_POSITION_MM = 0.5
WARN_ORIENTATION_DEG = 0.05


def rows_of(
    rows: Tensor, joints: Tensor, context: Tensor | None, F: Tensor
) -> tuple[Tensor, Tensor | None, Tensor]:
    """The movements ``rows`` of a log: joints, context (or None), end frames."""
    return joints[rows], None if context is None else context[rows], F[rows]


def _listed(names: Sequence[str]) -> str:
    """``"a"``, ``"a and b"``, ``"a, b and c"``, single joints merged (``"joints 2, 3 and the
    end frame"``)."""
    single = [name[6:] for name in names if name.startswith("joint ")]
    rest = [name for name in names if not name.startswith("joint ")]
    if len(single) > 1:
        single[0] = "joints " + single[0]
    elif single:
        single[0] = "joint " + single[0]
    names = single + rest
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def _named(values: Tensor, types: Sequence[str]) -> str:
    """Joint values ``(n,)`` for messages: degrees for revolute joints, mm for prismatic."""
    return "[" + ", ".join(
        f"{math.degrees(float(v)):.0f} deg" if t == "revolute" else f"{1000 * float(v):.0f} mm"
        for v, t in zip(values, types, strict=True)
    ) + "]"  # fmt: skip


def judge_chain(
    chain: LatentChain,
    x: Tensor,
    information: Tensor,
    count: float,
    joints: Tensor,
    context: Tensor | None,
    F: Tensor,
    sample: Tensor,
    sample_context: Tensor | None,
    types: Sequence[str],
    unexplained: str,
    hint: str = "",
) -> tuple[float, float, float, float, str, bool]:
    """The chain at parameters ``x (P,)`` against its movements: the residual (weighted RMS,
    mm, deg), the amplification of the log whose ``information (P + 1, P + 1)`` (the
    triangular factor of ``[J r]``) holds ``count`` movements, what it leaves poorly
    determined (warned about where it matters), and whether the residual is one a rigid chain
    of these joints leaves: where not, the fit is refused or kept as ``unexplained`` says
    (:func:`~torch_psom.ik.fitting.unexplained_fit`; ``hint`` added to its message). Nothing
    is changed.

    Raises:
        ValueError: a direction of the chain the log does not determine, named; a residual no
            rigid chain of these joints leaves, with ``unexplained="refuse"``."""
    reached = chain.frames_at(x, joints, context)
    p = pose_weights(chain.position_weight, dtype=F.dtype, device=F.device)
    left = (p * (pose_vectors(reached) - pose_vectors(F)).square()).sum(-1)
    residual_rms = float(left.mean().sqrt())
    position_mm, orientation_deg = frame_errors(reached, F)
    position_rms = float(position_mm.square().mean().sqrt())
    orientation_rms = float(orientation_deg.square().mean().sqrt())
    P = information.shape[0] - 1
    R = information[:P, :P]
    model = chain.frames_at(x, sample, sample_context)
    J = chain.residual(x[None], sample, sample_context, model)[1][0]
    seen = coverage(R.mT @ R / count, J.mT @ J / sample.shape[0])
    step = 1e-6 / max(float(seen.direction.abs().max()), 1e-300)

    def shown(points: Tensor, values: Tensor | None) -> Tensor:
        """How far the worst direction moves the end frame at ``points (S, n)``: ``(S,)``."""
        moved = chain.frames_at(x + step * seen.direction, points, values)
        return (moved - chain.frames_at(x, points, values))[:, :3, :].flatten(1).norm(dim=-1)

    worst = _named(sample[int(shown(sample, sample_context).argmax())], types)
    # The joints that show it: each moved over its range alone, the others as in the log.
    spread = sample[torch.arange(joints.shape[0], device=joints.device) % sample.shape[0]]
    by_joint = []
    for j in range(joints.shape[1]):
        alone = joints.clone()
        alone[:, j] = spread[:, j]
        by_joint.append(shown(alone, context).mean())
    effect = torch.stack(by_joint)
    culprits = torch.nonzero(effect >= 0.25 * effect.max())[:, 0].tolist()
    named = _listed([f"joint {j + 1}" for j in culprits]) if float(effect.max()) > 0 else (
        "the joints' combinations"
    )  # fmt: skip
    movements = f"{count:.0f} movements" if count != 1 else "1 movement"
    if not seen.determined:
        raise ValueError(
            f"joints: the {movements} do not determine the chain at {named}: it could change "
            "there without changing any end frame measured; move those joints over more of "
            f"their ranges and in other combinations (for instance near joints {worst})"
        )
    judgement = ""
    if seen.amplification > WARN_AMPLIFICATION:
        judgement = (
            f"the {movements} determine the chain {seen.amplification:.0f} times worse "
            f"over the learned ranges than at the movements ({named} the least): errors at "
            f"the movements (now {position_rms:.3g} mm RMS) can grow that much elsewhere; add "
            f"movements away from the log's tasks, for instance near joints {worst}"
        )
    if judgement:
        warn(f"fit from end frames: {judgement}")
    explained = position_rms <= WARN_POSITION_MM and orientation_rms <= WARN_ORIENTATION_DEG
    if not explained:
        residual = (
            f"the chain leaves {position_rms:.3g} mm and {orientation_rms:.3g} deg RMS at its "
            "own movements: frames that no rigid chain of these joints produces (a base or "
            "tool moved during the log, a joint read in another convention, as a FANUC's J3 "
            f"against the horizon, which J3 + J2 undoes, a bent link?){hint}"
        )
        unexplained_fit(f"fit from end frames: {residual}", unexplained)
        judgement = "; ".join(filter(None, [judgement, residual]))
    return residual_rms, position_rms, orientation_rms, seen.amplification, judgement, explained
