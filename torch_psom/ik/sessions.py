"""Sessions of a log: the setups its movements were recorded in (the tracker's placement, the
tool's mounting). A movement of session ``s`` measures the arm's end frame ``F`` as ``B_s F
T_s``; a rigid chain learns ``B_s`` and ``T_s`` per session with the chain shared
(:class:`~torch_psom.ik.rigid.RigidChain`).

Here: the labels checked (:func:`check_sessions`), the closed-form start of a session's frames
(:func:`hand_eye`), what a fit says of its sessions (:func:`session_reports`), and of rows it
left out that agree among themselves up to one rigid transform (:func:`session_hint`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from torch_psom._checks import warn
from torch_psom.fit import Session
from torch_psom.ik.chain import LatentChain
from torch_psom.ik.judgement import Log
from torch_psom.ik.rigid import RigidChain
from torch_psom.pose import frame_errors, invert_frames, nearest_rotation, rotation_vector

# Rows whose frames hand_eye pairs, at most (their pairs' rotations give the base's).
PAIRED_ROWS = 64
# Rotations between two rows beyond this (radians) are left out of the pairs: near a half turn
# a rotation vector's direction is ill-defined.
PAIR_ANGLE = 2.5
# Rows left out as bad that fit one rigid transform of the chain this many times closer than
# they fitted the chain are a session, not bad rows (at least SESSION_ROWS of them).
SESSION_GAIN = 10.0
SESSION_ROWS = 4


def check_sessions(sessions: object, M: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """``sessions``, an integer label per movement (``(M,)``: a tensor of an integer dtype, or a
    sequence of ints), as the session index of each movement ``(M,)`` (long, on ``device``) and
    the labels ``(S,)`` sorted: index ``s`` is label ``labels[s]``; the first the lowest.

    Raises:
        TypeError: not integers.
        ValueError: not one label per movement."""
    if isinstance(sessions, Tensor):
        labels = sessions
    elif isinstance(sessions, Sequence) and all(
        isinstance(v, int) and not isinstance(v, bool) for v in sessions
    ):
        labels = torch.tensor(list(sessions), dtype=torch.long)
    else:
        raise TypeError(
            f"sessions: expected an int per movement (a sequence or an integer tensor), got "
            f"{type(sessions).__name__}"
        )
    if labels.dtype.is_floating_point or labels.dtype.is_complex or labels.dtype == torch.bool:
        raise TypeError(f"sessions: expected integer labels, got dtype {labels.dtype}")
    if labels.shape != (M,):
        raise ValueError(
            f"sessions: expected one label per movement, shape ({M},), got {tuple(labels.shape)}"
        )
    unique, index = torch.unique(labels.to(device).long(), sorted=True, return_inverse=True)
    return index, unique


def hand_eye(C: Tensor, F: Tensor) -> tuple[Tensor, Tensor]:
    """The base ``B`` and tool ``T`` ``(4, 4)`` that fit ``F ~ B C T`` over frames ``C``, ``F``
    ``(m, 4, 4)``, in closed form (a start for the least squares): each pair of rows gives
    ``F_i F_j^-1 = B C_i C_j^-1 B^-1``, so ``B``'s rotation carries the pair's rotation vector
    in ``C`` to its rotation vector in ``F`` (Kabsch, over pairs of up to ``PAIRED_ROWS``
    rows); ``T``'s rotation is then the mean of ``C_i^-1 B^-1 F_i``'s, and both translations
    the least squares of ``p_F - R_B p_C = R_B R_C t_T + t_B``. Where the rows do not turn the
    tool (no pair's rotation), ``B``'s rotation is the identity."""
    m = C.shape[0]
    rows = torch.linspace(0, m - 1, min(m, PAIRED_ROWS), device=C.device).round().long()
    i, j = torch.triu_indices(rows.shape[0], rows.shape[0], 1, device=C.device)
    Rc, Rf = C[rows, :3, :3], F[rows, :3, :3]
    a = rotation_vector(Rc[i] @ Rc[j].mT)  # (pairs, 3)
    b = rotation_vector(Rf[i] @ Rf[j].mT)
    kept = (a.norm(dim=-1) < PAIR_ANGLE) & (b.norm(dim=-1) < PAIR_ANGLE)
    H = (b[kept, :, None] * a[kept, None, :]).sum(0)  # sum b a^T: R_B maximises tr(R^T H)
    eye = torch.eye(3, dtype=C.dtype, device=C.device)
    R_B = nearest_rotation(H) if float(H.norm()) > 0 else eye
    R_T = nearest_rotation((C[:, :3, :3].mT @ R_B.mT @ F[:, :3, :3]).mean(0))
    A = torch.cat([R_B @ C[:, :3, :3], eye.expand(m, 3, 3)], -1).reshape(3 * m, 6)
    y = (F[:, :3, 3] - C[:, :3, 3] @ R_B.mT).reshape(3 * m, 1)
    t = torch.linalg.lstsq(A, y).solution[:, 0]
    B = torch.eye(4, dtype=C.dtype, device=C.device).repeat(2, 1, 1)
    B[0, :3, :3], B[0, :3, 3] = R_B, t[3:]
    B[1, :3, :3], B[1, :3, 3] = R_T, t[:3]
    return B[0], B[1]


def placed_sessions(
    chain: RigidChain, joints: Tensor, F: Tensor, sessions: Tensor, seed: int, labels: Tensor
) -> RigidChain:
    """The rigid ``chain`` fitted to session ``seed``'s movements, with every session's base
    and tool placed by :func:`hand_eye` on its movements ``joints (M, n)``, ``F (M, 4, 4)``
    (``sessions (M,)`` their indices into ``labels (S,)``), and the chain re-referenced to the
    first session's frames (``B_0 = T_0 = I``)."""
    C = chain.frames(joints)
    eye = torch.eye(4, dtype=F.dtype, device=F.device)
    placed = [eye.expand(2, 4, 4) if s == seed else torch.stack(hand_eye(C[rows], F[rows]))
              for s in range(labels.shape[0])
              for rows in [torch.nonzero(sessions == s)[:, 0]]]  # fmt: skip
    B, T = torch.stack(placed).unbind(1)  # (S, 4, 4) each
    links = chain.links.clone()
    links[0], links[-1] = B[0] @ links[0], links[-1] @ T[0]
    return RigidChain(
        links, chain.centre, chain.joint_types, chain.position_weight, chain.information,
        bases=B @ invert_frames(B[0]), tools=invert_frames(T[0]) @ T, labels=labels,
    )  # fmt: skip


def session_reports(chain: LatentChain, log: Log) -> tuple[Session, ...]:
    """Each session's frames (relative to the first) and residual at its movements in ``log``
    (NaN for a session with none there): empty for a chain of one session."""
    if not isinstance(chain, RigidChain) or chain.sessions == 1:
        return ()
    sessions = log.sessions if log.sessions is not None else log.joints.new_zeros(
        log.joints.shape[0], dtype=torch.long
    )  # fmt: skip
    reached = chain.frames_at(chain.flat(), log.joints, None, sessions)
    position_mm, orientation_deg = frame_errors(reached, log.F)
    out = []
    for s, label in enumerate(chain.labels.tolist()):
        rows = sessions == s
        out.append(Session(
            int(label), int(rows.sum()), _nested(chain.bases[s]), _nested(chain.tools[s]),
            float(position_mm[rows].square().mean().sqrt()),
            float(orientation_deg[rows].square().mean().sqrt()),
        ))  # fmt: skip
    return tuple(out)


def joined_sessions(
    chain: LatentChain, joints: Tensor, F: Tensor, index: Tensor, labels: Tensor
) -> tuple[LatentChain, Tensor]:
    """``chain`` with the sessions of movements ``joints (M, n)``, ``F (M, 4, 4)`` (``index
    (M,)`` into ``labels (S,)``) that it does not know added, each placed by :func:`hand_eye`
    on its movements, and the movements' indices into its sessions ``(M,)``.

    Raises:
        ValueError: sessions for a chain of factors."""
    if not isinstance(chain, RigidChain):
        raise ValueError(
            "sessions: a chain of factors takes none; sessions are a rigid chain's (its base "
            "and tool frames per session)"
        )
    known = chain.labels.to(labels.device)
    new = [s for s, label in enumerate(labels.tolist()) if label not in known.tolist()]
    if new:
        C = chain.frames(joints)
        placed = torch.stack([torch.stack(hand_eye(C[index == s], F[index == s])) for s in new])
        chain = chain.with_sessions(labels[new], placed[:, 0], placed[:, 1])
    table = chain.labels.to(labels.device)
    return chain, (labels[:, None] == table[None]).long().argmax(-1)[index]


def _nested(frame: Tensor) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(v) for v in row) for row in frame.tolist())


def session_hint(chain: LatentChain, x: Tensor, log: Log, named: Sequence[int]) -> str:
    """Where the rows ``named`` of ``log`` (left out as disagreeing with the rest) agree among
    themselves up to one rigid transform of the chain at parameters ``x`` (``SESSION_GAIN``
    times closer than to the chain), a warning that they are a session, not bad rows (the
    rows, the transform's size), and its text; else empty."""
    if len(named) < SESSION_ROWS or not isinstance(chain, RigidChain):
        return ""
    joints, _, F, sessions = log.rows(torch.tensor(list(named), device=log.joints.device))
    C = chain.frames_at(x, joints, None, sessions)
    before = frame_errors(C, F)[0].square().mean().sqrt()
    B, T = hand_eye(C, F)
    after = frame_errors(B @ C @ T, F)[0].square().mean().sqrt()
    if float(after) * SESSION_GAIN > float(before):
        return ""
    moved = [(float(M[:3, 3].norm()) * 1000, math.degrees(float(rotation_vector(M[:3, :3]).norm())))
             for M in (B, T)]  # fmt: skip
    text = (
        f"the {len(named)} movements left out ({_rows(named)}), {float(before):.3g} mm RMS "
        f"from the chain, agree among themselves to {float(after):.3g} mm RMS after one base "
        f"frame ({moved[0][0]:.3g} mm, {moved[0][1]:.3g} deg) and tool frame ({moved[1][0]:.3g} "
        f"mm, {moved[1][1]:.3g} deg): a session of their own (the tracker moved, the tool "
        "remounted), not bad rows; fit with sessions= (a label per movement) to keep them"
    )
    warn(f"fit from end frames: {text}")
    return text


def _rows(rows: Sequence[int]) -> str:
    """Rows as runs: ``"3-7, 12"``."""
    ordered = sorted(rows)
    runs: list[list[int]] = []
    for r in ordered:
        if runs and r == runs[-1][-1] + 1:
            runs[-1].append(r)
        else:
            runs.append([r])
    shown = [f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]) for run in runs[:6]]
    return "rows " + ", ".join(shown) + (", ..." if len(runs) > 6 else "")


def session_frames(
    chain: LatentChain | None, sessions: object, count: int, ref: Tensor
) -> tuple[Tensor, Tensor] | None:
    """The base and tool frames ``(count, 4, 4)`` each of ``count`` targets or movements in
    ``sessions`` (one label for all, or a label each, as ``fit(..., sessions=)`` named them), in
    the dtype and on the device of ``ref``; None for None.

    Raises:
        TypeError: labels that are not integers.
        ValueError: a label the model learned no session of (the known ones named), or a model
            without sessions (learned with ``F_I``, or a chain of factors)."""
    if sessions is None:
        return None
    if not isinstance(chain, RigidChain):
        raise ValueError(
            "sessions: only a rigid chain learned from end frames has sessions (its base and "
            "tool frames per session); this model's frames are the ones it was fitted in"
        )
    if isinstance(sessions, int) and not isinstance(sessions, bool):
        sessions = [sessions] * count
    index, labels = check_sessions(sessions, count, ref.device)
    known = chain.labels.tolist()
    unknown = [label for label in labels.tolist() if label not in known]
    if unknown:
        raise ValueError(
            f"sessions: the model learned sessions {known}, got label(s) {unknown} (a new "
            "session's frames are learned by update(..., sessions=) with some of its movements)"
        )
    rows = (labels[:, None] == chain.labels.to(ref.device)[None]).long().argmax(-1)[index]
    return chain.bases.to(ref)[rows], chain.tools.to(ref)[rows]
