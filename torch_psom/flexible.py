"""An arm whose joints yield under gravity and payload: the elastostatic model on a rigid chain.

Industrial arms are far stiffer in their links than in their joints (gearboxes, belts, harmonic
drives), so the usual elastostatic model keeps the links rigid and gives each joint a torsional
(or, prismatic, linear) stiffness ``k_j``. Under the weight of the links and of a payload at the
tool the commanded joints ``theta`` become the configuration ``theta*`` at which the joint
springs balance gravity,

    K (theta* - theta) = tau(theta*),     tau_j = sum_b z_j . ((p_b - o_j) x m_b g)

(revolute; ``z_j . (m_b g)`` summed for a prismatic joint), with ``z_j`` and ``o_j`` joint
``j``'s axis and origin and the sum over the bodies ``b`` (links and payload) beyond the joint,
each at its centre of mass ``p_b``. This ``tau`` is the gravity term of the link Jacobians,
``sum_b J_b^T m_b g``, and ``-dV/dtheta`` of the potential ``V = -g . sum_b m_b p_b``. The fixed
point ``theta* = theta + K^-1 tau(theta*)`` is found by iteration; it contracts quickly whenever
the arm is stiff enough to hold its load. Everything measured on the arm (``fk``, ``frames``,
:meth:`torch_psom.virtual.VirtualSplit.measure`) is the rigid chain at ``theta*``.

The learner never sees this model: it is the arm that a library user would measure.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ElementTree
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pytorch_kinematics as pk
import torch
from torch import Tensor

from torch_psom._batch import flatten_batch, unflatten_batch
from torch_psom._checks import check_like, check_tensor
from torch_psom.robot import DHTable, Robot

# The fixed point is iterated until no joint moves by more than this many units of the dtype's
# rounding (relative to 1 + |theta|), or refused after _MAX_ITERATIONS.
_FIXED_POINT_ULPS = 100.0
_MAX_ITERATIONS = 100
STANDARD_GRAVITY = 9.80665


@dataclass(frozen=True)
class Body:
    """A rigid body of the arm: ``mass`` (kg) with its centre of mass ``com`` (m) in the frame
    ``frame`` of the chain (a link's frame name)."""

    frame: str
    mass: float
    com: tuple[float, float, float]


class FlexibleRobot(Robot):
    """A :class:`~torch_psom.robot.Robot` whose joints yield under gravity and a payload.

    Args:
        robot: the rigid arm (chain, joint ranges, names).
        bodies: the links' masses and centres of mass (:class:`Body`), each attached to a frame of
            the serial chain; a body before the first joint carries no joint's load.
        stiffness: ``(n,)`` joint stiffness, N m/rad for revolute joints and N/m for prismatic
            ones; ``inf`` for a joint that does not yield.
        payload_point: ``(3,)`` where the payload's centre of mass sits in the end frame (m).
        gravity: ``(3,)`` the gravitational acceleration in the base frame (m/s^2).
        name: a label; the rigid arm's with " (flexible)" if None.

    Attributes:
        rigid: the same chain without compliance (the nominal model of the arm).

    ``fk``, ``frames`` and :meth:`deflected` take a ``payload`` (kg): a number, or one per
    movement (broadcast against the joints' batch dims). With every stiffness infinite the arm
    is the rigid one exactly.
    """

    def __init__(
        self,
        robot: Robot,
        bodies: Sequence[Body],
        stiffness: Sequence[float] | Tensor,
        *,
        payload_point: Sequence[float] | Tensor = (0.0, 0.0, 0.0),
        gravity: Sequence[float] | Tensor = (0.0, 0.0, -STANDARD_GRAVITY),
        name: str | None = None,
    ) -> None:
        super().__init__(
            robot.chain, robot.joint_ranges, robot.link_names,
            name or f"{robot.name} (flexible)", robot.dh,
        )  # fmt: skip
        self.rigid: Robot = robot.rigid if isinstance(robot, FlexibleRobot) else robot
        dtype, device = self.dtype, self.device
        k = torch.as_tensor(stiffness, dtype=dtype, device=device)
        k = check_tensor("stiffness", k, (self.dof,), finite=False)
        if bool(torch.isnan(k).any()) or not bool((k > 0).all()):
            raise ValueError(
                f"stiffness: expected {self.dof} positive values (or inf), got {k.tolist()}"
            )
        self.stiffness = k
        self.compliance = torch.where(torch.isinf(k), torch.zeros_like(k), 1 / k)  # (n,)
        point = torch.as_tensor(payload_point, dtype=dtype, device=device)
        self.payload_point = check_tensor("payload_point", point, (3,))
        g = torch.as_tensor(gravity, dtype=dtype, device=device)
        self.gravity = check_tensor("gravity", g, (3,))
        serial = [f.name for f in self.chain._serial_frames]
        self.bodies = list(bodies)
        for b in self.bodies:
            if b.frame not in serial:
                raise ValueError(
                    f"bodies: {b.frame!r} is not a frame of the serial chain; expected one of "
                    f"{serial}"
                )
            if not (math.isfinite(b.mass) and b.mass >= 0):
                raise ValueError(f"bodies: expected a mass >= 0 kg for {b.frame!r}, got {b.mass}")
            if len(b.com) != 3 or not all(math.isfinite(float(v)) for v in b.com):
                raise ValueError(
                    f"bodies: expected a centre of mass (x, y, z) for {b.frame!r}, got {b.com}"
                )
        moving = [f for f in self.chain._serial_frames if f.joint.joint_type != "fixed"]
        index = self.chain.frame_to_idx
        self._joint_frames = torch.tensor([int(index[f.name]) for f in moving])  # (n,)
        self._body_frames = torch.tensor(
            [int(index[b.frame]) for b in self.bodies], dtype=torch.long
        )  # (b,)
        self._end_frame = int(index[self.end_link])
        self._axes = torch.stack([f.joint.axis.to(dtype=dtype, device=device) for f in moving])
        self._revolute = torch.tensor([t == "revolute" for t in self.joint_types], device=device)
        self._masses = torch.tensor([b.mass for b in self.bodies], dtype=dtype, device=device)
        coms = torch.tensor([b.com for b in self.bodies], dtype=dtype, device=device)
        self._coms = coms.reshape(-1, 3)  # (b, 3)
        # beyond[j, b]: body b moves with joint j (its frame comes at or after the joint's).
        position = {name: i for i, name in enumerate(serial)}
        joint_at = torch.tensor([position[f.name] for f in moving])
        body_at = torch.tensor([position[b.frame] for b in self.bodies], dtype=torch.long)
        self._beyond = (body_at[None, :] >= joint_at[:, None]).to(dtype=dtype, device=device)

    @classmethod
    def from_urdf_inertials(
        cls,
        robot: Robot,
        path: str | Path,
        stiffness: Sequence[float] | Tensor,
        **options: object,
    ) -> FlexibleRobot:
        """The arm with the masses and centres of mass of the ``<inertial>`` elements of the URDF
        file ``path`` (for the links of ``robot``'s serial chain); ``options`` as the
        constructor's."""
        tree = ElementTree.fromstring(Path(path).read_bytes())
        serial = {f.name for f in robot.chain._serial_frames}
        bodies = []
        for link in tree.iter("link"):
            inertial = link.find("inertial")
            if inertial is None or link.get("name") not in serial:
                continue
            mass = inertial.find("mass")
            if mass is None:
                raise ValueError(f"path: the <inertial> of link {link.get('name')!r} has no mass")
            origin = inertial.find("origin")
            # The centre of mass is the origin's xyz; its rpy only turns the inertia's axes.
            xyz = "0 0 0" if origin is None else origin.get("xyz", "0 0 0")
            x, y, z = (float(v) for v in xyz.split())
            bodies.append(Body(str(link.get("name")), float(mass.get("value", "nan")), (x, y, z)))
        if not bodies:
            raise ValueError(f"path: no <inertial> elements for the links of {robot.name}")
        return cls(robot, bodies, stiffness, **options)  # type: ignore[arg-type]

    def _like(
        self, chain: pk.SerialChain, joint_ranges: Tensor, name: str, dh: DHTable | None
    ) -> Robot:
        rigid = Robot._like(self, chain, joint_ranges, name, dh)
        flexible = FlexibleRobot(
            rigid, self.bodies, self.stiffness, payload_point=self.payload_point,
            gravity=self.gravity, name=name,
        )  # fmt: skip
        flexible.rigid.name = self.rigid.name
        return flexible

    def __repr__(self) -> str:
        return (
            f"FlexibleRobot(name={self.name!r}, dof={self.dof}, bodies={len(self.bodies)}, "
            f"mass={float(self._masses.sum()):.3g} kg)"
        )

    # ------------------------------------------------------------------ statics
    def _payload(self, payload: float | Tensor, batch: tuple[int, ...]) -> Tensor:
        """The payload per movement, ``(N,)`` for joints of batch dims ``batch``."""
        mass = torch.as_tensor(payload, dtype=self.dtype)
        mass = check_tensor("payload", mass, None, nonempty=True).to(self.device)
        if isinstance(payload, Tensor):
            check_like("payload", payload, self.joint_ranges, "the robot")
        if bool((mass < 0).any()):
            raise ValueError(f"payload: expected masses >= 0 kg, got {mass.min().item():.6g}")
        try:
            return mass.expand(batch).reshape(-1)
        except RuntimeError:
            raise ValueError(
                f"payload: expected a number or a shape that broadcasts to the joints' batch "
                f"{batch}, got {tuple(mass.shape)}"
            ) from None

    def _centres(self, T_world_frames: Tensor) -> tuple[Tensor, Tensor]:
        """The bodies' centres of mass ``(b, N, 3)`` and the payload's ``(N, 3)`` in the base
        frame, from the chain's frames ``(F, N, 4, 4)``."""
        T_world_body = T_world_frames[self._body_frames]  # (b, N, 4, 4)
        p_body = (T_world_body[..., :3, :3] @ self._coms[:, None, :, None])[..., 0]
        T_world_end = T_world_frames[self._end_frame]  # (N, 4, 4)
        p_load = T_world_end[:, :3, :3] @ self.payload_point + T_world_end[:, :3, 3]
        return p_body + T_world_body[..., :3, 3], p_load

    def _moments(self, T_world_frames: Tensor, payload: Tensor) -> tuple[Tensor, Tensor]:
        """Per joint the mass beyond it ``(N, n)`` and its first moment ``(N, n, 3)`` (kg m), from
        the chain's frames ``(F, N, 4, 4)`` and the payload ``(N,)``."""
        p_body, p_load = self._centres(T_world_frames)
        weighted = self._beyond * self._masses  # (n, b)
        mass = weighted.sum(-1) + payload[:, None]  # (N, n): the payload is beyond every joint
        moment = torch.einsum("jb,bnc->njc", weighted, p_body)  # (N, n, 3)
        return mass, moment + payload[:, None, None] * p_load[:, None]

    def gravity_torques(self, joints: Tensor, payload: float | Tensor = 0.0) -> Tensor:
        """The joint torques (forces, prismatic) of gravity at the configuration ``joints:
        (..., n)`` itself, links and ``payload`` (kg): ``(..., n)`` in N m (N), positive where
        gravity turns the joint positively."""
        flat, batch = flatten_batch(self.check_joints(joints), 1)
        return unflatten_batch(self._torques(flat, self._payload(payload, batch)), batch)

    def _torques(self, joints: Tensor, payload: Tensor) -> Tensor:
        T_world_frames = self.chain.forward_kinematics_tensor(joints)  # (F, N, 4, 4)
        mass, moment = self._moments(T_world_frames, payload)
        T_world_joint = T_world_frames[self._joint_frames]  # (n, N, 4, 4)
        z = (T_world_joint[..., :3, :3] @ self._axes[:, None, :, None])[..., 0].transpose(0, 1)
        o = T_world_joint[..., :3, 3].transpose(0, 1)  # (N, n, 3) each
        arm = moment - mass[..., None] * o  # (N, n, 3): mass times (centre of mass - origin)
        revolute = (z * torch.linalg.cross(arm, self.gravity.expand_as(arm))).sum(-1)
        prismatic = mass * (z @ self.gravity)
        return torch.where(self._revolute, revolute, prismatic)

    def potential_energy(self, joints: Tensor, payload: float | Tensor = 0.0) -> Tensor:
        """The gravitational potential ``-g . sum_b m_b p_b`` (J) of the links and ``payload`` at
        the configuration ``joints: (..., n)``: ``(...)``. Its negative gradient is
        :meth:`gravity_torques`."""
        flat, batch = flatten_batch(self.check_joints(joints), 1)
        mass = self._payload(payload, batch)
        p_body, p_load = self._centres(self.chain.forward_kinematics_tensor(flat))
        moment = (self._masses[:, None, None] * p_body).sum(0) + mass[:, None] * p_load  # (N, 3)
        return unflatten_batch(-(moment @ self.gravity), batch)

    def deflected(self, joints: Tensor, payload: float | Tensor = 0.0) -> Tensor:
        """The configuration ``theta*: (..., n)`` the arm takes when commanded to ``joints:
        (..., n)`` carrying ``payload`` (kg): the fixed point ``theta + K^-1 tau(theta*)``.

        Raises:
            ValueError: the iteration does not settle (joints too compliant for the load: the
                arm would fold under it).
        """
        flat, batch = flatten_batch(self.check_joints(joints), 1)
        return unflatten_batch(self._deflected(flat, self._payload(payload, batch)), batch)

    def _deflected(self, joints: Tensor, payload: Tensor) -> Tensor:
        if not bool(self.compliance.any()):
            return joints.clone()
        tolerance = _FIXED_POINT_ULPS * torch.finfo(joints.dtype).eps
        current = joints
        for _ in range(_MAX_ITERATIONS):
            after = joints + self.compliance * self._torques(current, payload)
            moved = ((after - current).abs() / (1 + joints.abs())).amax()
            current = after
            if float(moved) <= tolerance:
                return current
        raise ValueError(
            f"stiffness: the fixed point theta + K^-1 tau(theta*) does not settle within "
            f"{_MAX_ITERATIONS} iterations (last change {float(moved):.3g}): the iteration "
            "needs joints stiff against how the load's torque changes with them"
        )

    # ------------------------------------------------------------------ kinematics
    def fk(self, joints: Tensor, link: str | None = None, payload: float | Tensor = 0.0) -> Tensor:
        """The frame of the end effector (or of ``link``) with the arm commanded to ``joints:
        (..., n)`` under ``payload`` (kg, a number or one per movement): ``(..., 4, 4)``."""
        flat, batch = flatten_batch(self.check_joints(joints), 1)
        settled = self._deflected(flat, self._payload(payload, batch))
        return Robot.fk(self, unflatten_batch(settled, batch), link)

    def frames(self, joints: Tensor, payload: float | Tensor = 0.0) -> dict[str, Tensor]:
        """All frames of the chain, commanded to ``joints: (..., n)`` under ``payload`` (kg):
        name -> ``(..., 4, 4)``."""
        flat, batch = flatten_batch(self.check_joints(joints), 1)
        settled = self._deflected(flat, self._payload(payload, batch))
        return Robot.frames(self, unflatten_batch(settled, batch))
