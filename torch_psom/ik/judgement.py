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
from typing import NamedTuple

import torch
from torch import Tensor

from torch_psom._checks import warn
from torch_psom.fit.coverage import WARN_AMPLIFICATION, coverage
from torch_psom.ik.arguments import unexplained_fit
from torch_psom.ik.chain import LatentChain
from torch_psom.ik.rigid import RigidChain
from torch_psom.pose import frame_errors, pose_vectors, pose_weights

# A chain that leaves more than this at its own movements (RMS) is not a rigid chain of these
# joints: refused unless kept.
WARN_POSITION_MM = 0.5
WARN_ORIENTATION_DEG = 0.05


class Log(NamedTuple):
    """The log of a chain fit: joints ``(M, n)``, context ``(M, p)`` or None, end frames ``(M,
    4, 4)``, each movement's session index ``(M,)`` or None (in the order a chain's
    :meth:`~torch_psom.ik.chain.LatentChain.residual` takes them)."""

    joints: Tensor
    context: Tensor | None
    F: Tensor
    sessions: Tensor | None = None

    def rows(self, index: Tensor) -> Log:
        """The movements ``index`` of the log."""
        context, sessions = self.context, self.sessions
        return Log(
            self.joints[index],
            None if context is None else context[index],
            self.F[index],
            None if sessions is None else sessions[index],
        )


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


def _session_of(chain: LatentChain, direction: Tensor) -> int | None:
    """The label of the session whose base and tool motions hold most of ``direction (P,)``
    (more than half its square), or None: a direction of the chain itself."""
    if not isinstance(chain, RigidChain) or chain.sessions == 1:
        return None
    later = direction[-12 * (chain.sessions - 1) :].reshape(-1, 12).square().sum(-1)
    s = int(later.argmax())
    if float(later[s]) <= 0.5 * float(direction.square().sum()):
        return None
    return int(chain.labels[s + 1])


def judge_chain(
    chain: LatentChain,
    x: Tensor,
    information: Tensor,
    count: float,
    log: Log,
    sample: Tensor,
    sample_context: Tensor | None,
    types: Sequence[str],
    unexplained: str,
    hint: str = "",
) -> tuple[float, float, float, float, str, bool]:
    """The chain at parameters ``x (P,)`` against the movements of ``log``: the residual
    (weighted RMS, mm, deg), the amplification of the log whose ``information (P + 1, P + 1)``
    (the triangular factor of ``[J r]``) holds ``count`` movements, against movements spread
    over the learned ranges (``sample (S, n)``, ``sample_context``; in every session's frames,
    for a log in sessions), what it leaves poorly determined (warned about where it matters),
    and whether the residual is one a rigid chain of these joints leaves: where not, the fit is
    refused or kept as ``unexplained`` says (:func:`~torch_psom.ik.arguments.unexplained_fit`;
    ``hint`` added to its message). Nothing is changed.

    Raises:
        ValueError: a direction of the chain the log does not determine, named; a residual no
            rigid chain of these joints leaves, with ``unexplained="refuse"``."""
    joints, context, F, sessions = log
    reached = chain.frames_at(x, joints, context, sessions)
    p = pose_weights(chain.position_weight, dtype=F.dtype, device=F.device)
    left = (p * (pose_vectors(reached) - pose_vectors(F)).square()).sum(-1)
    residual_rms = float(left.mean().sqrt())
    position_mm, orientation_deg = frame_errors(reached, F)
    position_rms = float(position_mm.square().mean().sqrt())
    orientation_rms = float(orientation_deg.square().mean().sqrt())
    P = information.shape[0] - 1
    R = information[:P, :P]
    spread = None if sessions is None else (
        torch.arange(sample.shape[0], device=sample.device) % chain.sessions
    )  # fmt: skip
    model = chain.frames_at(x, sample, sample_context, spread)
    J = chain.residual(x[None], sample, sample_context, model, spread)[1][0]
    seen = coverage(R.mT @ R / count, J.mT @ J / sample.shape[0])
    step = 1e-6 / max(float(seen.direction.abs().max()), 1e-300)

    def shown(points: Tensor, values: Tensor | None, at: Tensor | None) -> Tensor:
        """How far the worst direction moves the end frame at ``points (S, n)`` (in sessions
        ``at``): ``(S,)``."""
        moved = chain.frames_at(x + step * seen.direction, points, values, at)
        return (moved - chain.frames_at(x, points, values, at))[:, :3, :].flatten(1).norm(dim=-1)

    worst = _named(sample[int(shown(sample, sample_context, spread).argmax())], types)
    # The joints that show it: each moved over its range alone, the others as in the log.
    scattered = sample[torch.arange(joints.shape[0], device=joints.device) % sample.shape[0]]
    by_joint = []
    for j in range(joints.shape[1]):
        alone = joints.clone()
        alone[:, j] = scattered[:, j]
        by_joint.append(shown(alone, context, sessions).mean())
    effect = torch.stack(by_joint)
    culprits = torch.nonzero(effect >= 0.25 * effect.max())[:, 0].tolist()
    named = _listed([f"joint {j + 1}" for j in culprits]) if float(effect.max()) > 0 else (
        "the joints' combinations"
    )  # fmt: skip
    movements = f"{count:.0f} movements" if count != 1 else "1 movement"
    session = _session_of(chain, seen.direction)
    if not seen.determined and session is not None:
        raise ValueError(
            f"sessions: the {movements} do not determine session {session}'s base and tool "
            "frames: they could change without changing any end frame measured; its movements "
            "must turn the tool in several orientations (about at least two axes)"
        )
    if not seen.determined:
        raise ValueError(
            f"joints: the {movements} do not determine the chain at {named}: it could change "
            "there without changing any end frame measured; move those joints over more of "
            f"their ranges and in other combinations (for instance near joints {worst})"
        )
    judgement = ""
    if seen.amplification > WARN_AMPLIFICATION and session is None:
        judgement = (
            f"the {movements} determine the chain {seen.amplification:.0f} times worse "
            f"over the learned ranges than at the movements ({named} the least): errors at "
            f"the movements (now {position_rms:.3g} mm RMS) can grow that much elsewhere; add "
            f"movements away from the log's tasks, for instance near joints {worst}"
        )
    elif seen.amplification > WARN_AMPLIFICATION:  # the worst direction is a session's frames
        assert isinstance(chain, RigidChain) and log.sessions is not None
        rows = int((log.sessions == chain.labels.tolist().index(session)).sum())
        judgement = (
            f"the {movements} determine session {session}'s base and tool frames "
            f"{seen.amplification:.0f} times worse over the learned ranges than at its "
            f"movements: its answers (solve(session={session}), validate) can be that much "
            f"further off than the residual (now {position_rms:.3g} mm RMS); give session "
            f"{session} more movements ({rows} now), turning the tool about several axes"
        )
    if judgement:
        warn(f"fit from end frames: {judgement}")
    explained = position_rms <= WARN_POSITION_MM and orientation_rms <= WARN_ORIENTATION_DEG
    if not explained:
        residual = (
            f"the chain leaves {position_rms:.3g} mm and {orientation_rms:.3g} deg RMS at its "
            "own movements: frames that no rigid chain of these joints produces (the tracker "
            "moved or the tool remounted during the log: pass sessions=, a label per "
            "movement; a joint read in another convention, as a FANUC's J3 against the "
            f"horizon, which J3 + J2 undoes; a bent link?){hint}"
        )
        unexplained_fit(f"fit from end frames: {residual}", unexplained)
        judgement = "; ".join(filter(None, [judgement, residual]))
    return residual_rms, position_rms, orientation_rms, seen.amplification, judgement, explained
