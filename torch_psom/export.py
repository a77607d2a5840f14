"""The learned arm leaves the library: a model learned from end frames as the library's
:class:`~torch_psom.robot.Robot` (pytorch-kinematics underneath), read from the URDF the model
writes (:meth:`CompositeIK.urdf <torch_psom.ik.models.CompositeIK.urdf>`), so that the robot and
the file are one description; its DH table is :func:`torch_psom.dh.robot_dh` of it.

This joins the learner and the robot side: the learner writes plain XML and never imports a
robot.
"""

from __future__ import annotations

from torch import Tensor

from torch_psom.ik.models import CompositeIK
from torch_psom.ik.urdf import rigid_chain
from torch_psom.robot import Robot


def learned_robot(
    model: CompositeIK,
    nominal: Robot | None = None,
    *,
    base: Tensor | None = None,
    tool: Tensor | None = None,
) -> Robot:
    """The rigid chain ``model`` learned, as a :class:`~torch_psom.robot.Robot` whose joint
    ranges are the learned ones and whose end link (``"tool"``) is the probe's frame (or
    ``tool``'s).

    Args:
        model: a model learned from end frames alone (a rigid chain).
        nominal: the arm's nominal model: its joint names, and the names of the links the
            joints move, are kept (its root link's too, when ``base`` is given).
        base: ``(4, 4)`` the robot's base in the tracker's frame
            (:attr:`Placement.base <torch_psom.ik.changes.Placement.base>`): the robot's
            frames are then in its base frame; in the tracker's (root ``"tracker"``) if None.
        tool: ``(4, 4)`` another tool in the probe's frame (:meth:`Placement.tcp_in_probe
            <torch_psom.ik.changes.Placement.tcp_in_probe>` of a TCP given in the flange
            frame).

    Raises:
        ValueError: a model without a rigid chain, or a nominal robot of another joint count.
    """
    chain = rigid_chain(model)
    if nominal is not None and nominal.dof != model.dof:
        raise ValueError(
            f"nominal: expected a robot of the model's {model.dof} joints, got {nominal.dof} "
            f"({nominal.name})"
        )
    name = "learned_arm" if nominal is None else f"{nominal.name} (learned)"
    text = model.urdf(
        base=base, tool=tool, name=name,
        joint_names=None if nominal is None else nominal.joint_names,
        link_names=None if nominal is None else nominal.link_names,
        root_link=None if nominal is None or base is None else nominal.root_link,
    )  # fmt: skip
    return Robot.from_urdf_text(
        text, "tool", name=name, dtype=chain.links.dtype, source="the learned arm's URDF"
    )
