"""The rigid chain a model learned from end frames, written as a URDF for other tools.

The chain ``F = G_1 Z_1(theta_1 - c_1) ... G_n Z_n(theta_n - c_n) G_(n+1)`` is a URDF as it
stands: joint ``i``'s origin (its frame in the frame of the link before it, at joint value 0)
is ``O_i = G_i Z_i(-c_i)`` (a turn about, or shift along, the joint's own ``z`` axis commutes
with its motion), its axis ``z``, its limits the learned ranges; the tool ``G_(n+1)`` a fixed
joint. The numbers are written as Python's ``repr`` of each float64, the shortest string that
reads back to the same float, so a float64 reader (:meth:`torch_psom.robot.Robot.from_urdf`)
rebuilds the chain to rounding; pytorch-kinematics' own loader reads them in float32.

Plain XML from tensors: nothing here needs pytorch-kinematics or the robot side.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TypedDict
from xml.sax.saxutils import quoteattr

import torch
from torch import Tensor

from torch_psom._checks import (
    check_frames,
    check_joint_ranges,
    check_joint_types,
    check_tensor,
    warn,
)
from torch_psom.ik.chain import FactorChain
from torch_psom.ik.learned import LearnedIK
from torch_psom.ik.rigid import RigidChain, joint_motions
from torch_psom.pose import invert_frames


class URDFOptions(TypedDict, total=False):
    """What :meth:`CompositeIK.urdf <torch_psom.ik.models.CompositeIK.urdf>` takes."""

    base: Tensor | None
    tool: Tensor | None
    joint_names: Sequence[str] | None
    link_names: Sequence[str] | None
    root_link: str | None
    name: str


def rigid_chain(model: LearnedIK) -> RigidChain:
    """The rigid chain ``model`` learned, refused where it has none.

    A chain that leaves at its movements what no rigid chain of its joints should (kept with
    ``unexplained="keep"``), or a model whose virtual robots hold a residual beyond it
    (:attr:`~torch_psom.ik.learned.LearnedIK.residual_kept`), is returned with a warning that
    says so: the rigid chain is all a URDF can hold.

    Raises:
        ValueError: a model learned with ``F_I`` (its virtual robots hold no chain), or one
            whose chain is of factors (another basis, a ridge, ``groups=`` or context inputs),
            saying what to fit instead.
    """
    chain = model.chain
    if chain is None:
        raise ValueError(
            f"model: a {type(model).__name__} learned with F_I (or by one PSOM) holds no chain of "
            "its joints, only its virtual robots; learn the arm from the end frames alone, "
            "CompositeIK.fit(joints, F, ranges=...), to describe it as a serial arm"
        )
    if isinstance(chain, FactorChain):
        context = " and context inputs" if chain.contexts else ""
        raise ValueError(
            f"model: its chain is of {len(chain.columns)} factor PSOM(s){context}, which hold "
            "couplings and shapes no serial arm of rigid links has: refit with the default "
            "basis (no basis=, degree=, ridge=, groups= or context=) for a rigid chain"
        )
    if not isinstance(chain, RigidChain):
        raise TypeError(f"model.chain: expected a RigidChain, got {type(chain).__name__}")
    left = [r.judgement for r in model.reports if not r.explained]
    if left:
        warn(
            f"model: the rigid chain is kept although {left[0]}; what it leaves at the "
            "movements is not in the chain, nor in anything written of it"
        )
    if model.residual_kept:
        warn(
            "model: its virtual robots hold a residual beyond the rigid chain (fit with "
            f"residual='auto': {model.reports[0].residual}); this is the rigid chain alone, "
            "without it"
        )
    return chain


def joint_origins(chain: RigidChain) -> Tensor:
    """``(n + 1, 4, 4)``: joint ``i``'s frame in the frame of the link before it at joint
    value 0, ``G_i Z_i(-c_i)``, then the tool ``G_(n+1)``; ``F(theta) = O_1 Z_1(theta_1) ...
    O_n Z_n(theta_n) O_(n+1)``."""
    Z = joint_motions(-chain.centre, chain.revolute)  # (n, 4, 4)
    return torch.cat([chain.links[:-1] @ Z, chain.links[-1:]])


def placed_origins(origins: Tensor, base: Tensor | None, tool: Tensor | None) -> Tensor:
    """``origins (n + 1, 4, 4)`` of a chain in the tracker's frame, put in the robot's base
    frame (``base (4, 4)``: the base in the tracker's frame) and given another tool
    (``tool (4, 4)``: the new tool in the frame of the old one)."""
    placed = origins.clone()
    if base is not None:
        placed[0] = invert_frames(_frame("base", base).to(origins)[None])[0] @ placed[0]
    if tool is not None:
        placed[-1] = placed[-1] @ _frame("tool", tool).to(origins)
    return placed


def _frame(name: str, T: object) -> Tensor:
    return check_frames(name, check_tensor(name, T, (4, 4))[None])[0]


def rpy(R: Tensor) -> tuple[float, float, float]:
    """URDF's ``(roll, pitch, yaw)`` of a rotation ``(3, 3)``, ``R = Rz(yaw) Ry(pitch)
    Rx(roll)``, exact to rounding even at pitch +/- 90 deg: yaw first, then roll and pitch
    from ``Rz(-yaw) R = Ry(pitch) Rx(roll)``, whose entries hold them well at any pitch."""
    m = R.double().tolist()
    yaw = math.atan2(m[1][0], m[0][0])
    c, s = math.cos(yaw), math.sin(yaw)

    def unturned(i: int, j: int) -> float:  # (Rz(-yaw) R)[i][j], rows 0 and 1 turned
        return (c * m[0][j] + s * m[1][j]) if i == 0 else (-s * m[0][j] + c * m[1][j])

    roll = math.atan2(-unturned(1, 2), unturned(1, 1))
    pitch = math.atan2(-m[2][0], unturned(0, 0))
    return roll, pitch, yaw


def _numbers(values: Sequence[float]) -> str:
    return " ".join(repr(float(v)) for v in values)


def _origin(T: Tensor) -> str:
    return f'<origin xyz="{_numbers(T[:3, 3].tolist())}" rpy="{_numbers(rpy(T[:3, :3]))}"/>'


def _names(name: str, given: Sequence[str] | None, default: list[str]) -> list[str]:
    chosen = default if given is None else [str(v) for v in given]
    if len(chosen) != len(default):
        raise ValueError(f"{name}: expected {len(default)} names, got {len(chosen)}")
    return chosen


def urdf_text(
    origins: Tensor,
    joint_ranges: Tensor,
    joint_types: Sequence[str],
    *,
    joint_names: Sequence[str] | None = None,
    link_names: Sequence[str] | None = None,
    root_link: str = "tracker",
    tool_link: str = "tool",
    name: str = "learned_arm",
) -> str:
    """A URDF of the serial arm ``F(theta) = O_1 Z_1(theta_1) ... O_n Z_n(theta_n) O_(n+1)``.

    Args:
        origins: ``(n + 1, 4, 4)`` (:func:`joint_origins`).
        joint_ranges: ``(n, 2)`` the joints' limits (radians, metres).
        joint_types: ``"revolute"`` or ``"prismatic"`` per joint.
        joint_names: ``n`` names; ``joint_1 ... joint_n`` if None.
        link_names: the ``n`` links the joints move; ``link_1 ... link_n`` if None.
        root_link: the link the chain hangs from (the frame the origins are in).
        tool_link: the link of the tool frame ``O_(n+1)``, after a fixed joint.
        name: the robot's name.

    Returns:
        The URDF; every joint limit's ``effort`` and ``velocity``, which no kinematic log
        measures, are written as 0 (urdfdom requires them).
    """
    n = origins.shape[0] - 1
    check_frames("origins", origins, n + 1)
    ranges = check_joint_ranges(joint_ranges, n)
    types = check_joint_types(joint_types, n)
    joints = _names("joint_names", joint_names, [f"joint_{i}" for i in range(1, n + 1)])
    links = [
        root_link,
        *_names("link_names", link_names, [f"link_{i}" for i in range(1, n + 1)]),
        tool_link,
    ]
    if len(set(links)) != len(links) or len(set(joints)) != n:
        raise ValueError(f"link_names, joint_names: expected distinct names, got {links}, {joints}")
    lines = [
        '<?xml version="1.0"?>',
        f"<!-- {name}: a rigid serial chain learned by torch-psom from measured end frames. "
        "Joint limits are the learned ranges; effort and velocity are not measured (0). -->",
        f"<robot name={quoteattr(name)}>",
        *(f"  <link name={quoteattr(link)}/>" for link in links),
    ]
    for i in range(n):
        lower, upper = ranges[i].tolist()
        lines += [
            f"  <joint name={quoteattr(joints[i])} type={quoteattr(types[i])}>",
            f"    <parent link={quoteattr(links[i])}/>",
            f"    <child link={quoteattr(links[i + 1])}/>",
            f"    {_origin(origins[i])}",
            '    <axis xyz="0 0 1"/>',
            f'    <limit lower="{lower!r}" upper="{upper!r}" effort="0" velocity="0"/>',
            "  </joint>",
        ]
    lines += [
        f'  <joint name={quoteattr(tool_link + "_fixed")} type="fixed">',
        f"    <parent link={quoteattr(links[n])}/>",
        f"    <child link={quoteattr(tool_link)}/>",
        f"    {_origin(origins[n])}",
        "  </joint>",
        "</robot>",
        "",
    ]
    return "\n".join(lines)
