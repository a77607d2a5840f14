"""Robots on pytorch-kinematics: serial chains with joint ranges, from DH tables, URDF or MJCF.

The learner never needs a robot model; this side of the library simulates the sensors of a real
arm, plans its movements, judges learned answers by the true forward kinematics and draws it.

Chains are built in the robot's dtype from the start (float64 by default): a chain parsed in
float32 and cast afterwards keeps the float32 rounding of its transforms (~1e-8 m on the PUMA).
"""

from __future__ import annotations

import contextlib
import copy
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import pytorch_kinematics as pk
import torch
from pytorch_kinematics.frame import Frame, Joint, Link
from pytorch_kinematics.urdf_parser_py.xml_reflection import core as urdf_reflection
from torch import Tensor

from torch_psom._batch import flatten_batch, unflatten_batch
from torch_psom._checks import (
    JOINT_TYPES,
    check_device_available,
    check_frames,
    check_joint_ranges,
    check_joint_types,
    check_like,
    check_tensor,
    warn,
)
from torch_psom.pose import rotation_matrix

Conventions = ("standard", "modified")


def _transform(matrix: Tensor) -> pk.Transform3d:
    return pk.Transform3d(matrix=matrix[None], dtype=matrix.dtype, device=matrix.device)


def _frames(root: Frame) -> Iterator[Frame]:
    yield root
    for child in root.children:
        yield from _frames(child)


def dh_transform(a: Tensor, alpha: Tensor, d: Tensor, theta: Tensor, convention: str) -> Tensor:
    """The fixed part of DH links as ``(..., 4, 4)`` matrices (the joint motion excluded), from
    parameters of shapes that broadcast to ``(...)``; differentiable.

    ``standard``: ``T_i = Rz(theta_i) Tz(d) Tx(a) Rx(alpha)``; returned: ``Rz(theta) Tz(d) Tx(a)
    Rx(alpha)`` for the joint's constant offset ``theta``. ``modified`` (Craig):
    ``T_i = Rx(alpha_(i-1)) Tx(a_(i-1)) Rz(theta_i) Tz(d_i)``; returned: ``Rx(alpha) Tx(a)
    Rz(theta)`` (``Tz(d)`` commutes with the joint's motion and is added by the caller).
    """
    a, alpha, d, theta = torch.broadcast_tensors(a, alpha, d, theta)
    ca, sa, ct, st = torch.cos(alpha), torch.sin(alpha), torch.cos(theta), torch.sin(theta)
    zero, one = torch.zeros_like(a), torch.ones_like(a)
    if convention == "standard":
        rows = [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [zero, sa, ca, d],
        ]
    else:
        rows = [
            [ct, -st, zero, a],
            [st * ca, ct * ca, -sa, zero],
            [st * sa, ct * sa, ca, zero],
        ]
    rows.append([zero, zero, zero, one])
    return torch.stack([torch.stack(row, -1) for row in rows], -2)


@contextlib.contextmanager
def _quiet_urdf_parser() -> Iterator[None]:
    """pytorch-kinematics' URDF parser prints every tag it does not know (``<transmission>``'s
    ``hardwareInterface``, Gazebo's): none of them is kinematics, so those are dropped; anything
    else it reports becomes a warning."""

    def report(message: str) -> None:
        if not message.startswith(("Unknown tag", "Unknown attribute")):
            warn(f"URDF: {message}")

    printing, urdf_reflection.on_error = urdf_reflection.on_error, report
    try:
        yield
    finally:
        urdf_reflection.on_error = printing


@dataclass(frozen=True, eq=False)
class DHTable:
    """The Denavit–Hartenberg description an arm was built from (:meth:`Robot.from_dh`).

    Attributes:
        rows: ``(n, 4)`` per joint ``(a [m], alpha [rad], d [m], theta offset [rad])``.
        convention: ``"standard"`` or ``"modified"``.
        joint_types: ``"revolute"`` or ``"prismatic"`` per joint.
        base: ``(4, 4)`` the frame before the first link.
        tool: ``(4, 4)`` the frame after the last link.
    """

    rows: Tensor
    convention: str
    joint_types: tuple[str, ...]
    base: Tensor
    tool: Tensor

    def fk(self, joints: Tensor) -> Tensor:
        """The end frames ``(M, 4, 4)`` at ``joints: (M, n)`` as the product of the links' DH
        matrices, differentiable in the table's entries (calibration identifies them)."""
        return chain_product(self.base, self.links(joints).unbind(1), self.tool)

    def links(self, joints: Tensor) -> Tensor:
        """The links' DH matrices ``(M, n, 4, 4)`` at ``joints: (M, n)``, the joints' motion
        included, differentiable in the table's entries."""
        a, alpha, d, offset = self.rows.unbind(-1)
        prismatic = torch.tensor([t == "prismatic" for t in self.joint_types], device=joints.device)
        theta = offset + torch.where(prismatic, torch.zeros_like(joints), joints)  # (M, n)
        length = d + torch.where(prismatic, joints, torch.zeros_like(joints))
        if self.convention == "standard":
            links = dh_transform(a, alpha, length, theta, "standard")  # (M, n, 4, 4)
        else:  # Rx(alpha) Tx(a) Rz(theta), then Tz(d): the last column gains d times z
            fixed = dh_transform(a, alpha, torch.zeros_like(length), theta, "modified")
            column = fixed[..., 2] * length[..., None]  # (M, n, 4)
            links = fixed + torch.stack([torch.zeros_like(column)] * 3 + [column], -1)
        return links


def chain_product(base: Tensor, links: Sequence[Tensor], tool: Tensor) -> Tensor:
    """``base @ links[0] @ ... @ tool``: the end frames ``(M, 4, 4)`` of a ``(4, 4)`` base and
    tool and ``(M, 4, 4)`` links."""
    T = base.expand(links[0].shape[0], 4, 4)
    for link in links:
        T = T @ link
    return T @ tool


class Robot:
    """A serial arm: a pytorch-kinematics ``SerialChain`` plus joint ranges.

    Args:
        chain: the serial chain from the base to the end effector, in ``dtype``; revolute and
            prismatic joints.
        joint_ranges: ``(n, 2)`` ``[low, high]`` per joint: radians for a revolute joint, metres
            for a prismatic one.
        link_names: the ``n`` frame names attached to links 1..n (the frame each joint moves,
            after its fixed offset), where a virtual-robot split may cut.
        name: a label for printing and figures.
        dh: the DH table the chain was built from (:meth:`from_dh` sets it), or None.

    Besides these: ``joint_names`` and ``joint_types`` (``n`` each), ``root_link`` and
    ``end_link`` (the chain's first and last frames).

    A revolute range may be wider than one turn, as real wrists' are (a Yaskawa GP8's T axis
    turns +/-360 deg): the pose repeats every turn, and the solutions a turn apart are all the
    arm's.

    Use :meth:`from_dh`, :meth:`from_urdf`, :meth:`from_mjcf` or :func:`torch_psom.robots.load`.
    """

    def __init__(
        self,
        chain: pk.SerialChain,
        joint_ranges: Tensor,
        link_names: Sequence[str],
        name: str,
        dh: DHTable | None = None,
    ) -> None:
        self.chain = chain
        self.name = name
        self.dh = dh
        self.link_names = list(link_names)
        self.end_link = chain._serial_frames[-1].name
        dof = len(chain.get_joint_parameter_names())
        ranges = check_joint_ranges(joint_ranges, dof)
        self.joint_ranges = ranges.to(dtype=chain.dtype, device=chain.device)
        if len(self.link_names) != dof:
            raise ValueError(
                f"link_names: expected {dof} names (one per joint), got {len(self.link_names)}"
            )
        for link in self.link_names:
            self._frame_index(link)
        moving = [f for f in chain._serial_frames if f.joint.joint_type != "fixed"]
        self.joint_types = [f.joint.joint_type for f in moving]
        self.joint_names = [str(f.joint.name) for f in moving]
        self.root_link = chain._serial_frames[0].name
        # The frames the joints move (their origins on the axes) and the axes in them.
        self._moving_frames = [f.name for f in moving]
        self._axes = torch.stack([f.joint.axis for f in moving]).to(chain.dtype)  # (n, 3)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_dh(
        cls,
        dh: Sequence[Sequence[float]] | Tensor,
        joint_ranges: Sequence[Sequence[float]] | Tensor,
        tool: Tensor | None = None,
        convention: str = "standard",
        joint_types: Sequence[str] | None = None,
        *,
        base: Tensor | None = None,
        name: str = "dh_robot",
        dtype: torch.dtype = torch.float64,
        device: torch.device | str = "cpu",
    ) -> Robot:
        """An arm from its Denavit–Hartenberg table.

        Args:
            dh: ``(n, 4)`` rows ``(a [m], alpha [rad], d [m], theta_offset [rad])``; in the
                ``modified`` convention row ``i`` holds ``a_(i-1), alpha_(i-1), d_i, theta_i``.
            joint_ranges: ``(n, 2)``: radians for revolute joints, metres for prismatic ones.
            tool: optional ``(4, 4)`` constant frame after the last link.
            convention: ``"standard"`` or ``"modified"`` (Craig).
            joint_types: ``"revolute"`` or ``"prismatic"`` per joint; all revolute if None. A
                revolute joint's value adds to the row's theta, a prismatic joint's (metres) to
                its d; the other stays the row's constant.
            base: optional ``(4, 4)`` constant frame before the first link.

        The chain has frames ``base``, then per joint ``joint{i}`` (the joint's motion along or
        about its z axis) and ``link{i}`` (DH frame ``i``), then ``tool`` when given.
        """
        if convention not in Conventions:
            raise ValueError(f"convention: expected one of {Conventions}, got {convention!r}")
        table = torch.as_tensor(dh, dtype=torch.float64).cpu()  # the chain is built on the CPU
        check_tensor("dh", table, (None, 4))
        types = check_joint_types(joint_types, len(table))
        check_device_available("device", device)
        eye = torch.eye(4, dtype=dtype)
        frames = {}
        for label, frame in (("base", base), ("tool", tool)):
            if frame is not None:
                check_tensor(label, frame, (4, 4))
                frames[label] = check_frames(label, frame.to(dtype=dtype, device="cpu")[None])[0]
        root = Frame("base", link=Link("base"), joint=Joint(dtype=dtype))
        parent = root
        table = table.to(dtype)
        a, alpha, d, theta = table.unbind(-1)
        fixed_parts = dh_transform(a, alpha, d, theta, convention)  # (n, 4, 4)
        for i, (fixed, kind) in enumerate(zip(fixed_parts, types, strict=True), start=1):
            # Rz(q) and Tz(q) both commute with the row's Rz(theta) Tz(d): the joint's motion can
            # come first (standard) or after Rx(alpha) Tx(a) Rz(theta) (modified).
            before, after = (eye, fixed) if convention == "standard" else (fixed, eye.clone())
            if convention == "modified":
                after[2, 3] = table[i - 1, 2]
            if i == 1 and "base" in frames:
                before = frames["base"] @ before
            joint = Frame(
                f"joint{i}",
                link=Link(f"joint{i}"),
                joint=Joint(f"q{i}", offset=_transform(before), joint_type=kind, dtype=dtype),
            )
            link = Frame(
                f"link{i}",
                link=Link(f"link{i}", offset=_transform(after)),
                joint=Joint(f"link{i}_fixed", dtype=dtype),
            )
            parent.add_child(joint)
            joint.add_child(link)
            parent = link
        end = parent.name
        if "tool" in frames:
            tool_frame = Frame(
                "tool",
                link=Link("tool", offset=_transform(frames["tool"])),
                joint=Joint("tool_fixed", dtype=dtype),
            )
            parent.add_child(tool_frame)
            end = "tool"
        chain = pk.SerialChain(pk.Chain(root, dtype=dtype), end, dtype=dtype).to(device=device)
        ranges = torch.as_tensor(joint_ranges, dtype=dtype)
        description = DHTable(
            table.to(device), convention, tuple(types), frames.get("base", eye).to(device),
            frames.get("tool", eye).to(device),
        )  # fmt: skip
        names = [f"link{i}" for i in range(1, len(table) + 1)]
        return cls(chain, ranges, names, name, description)

    @classmethod
    def from_urdf(
        cls,
        path: str | Path,
        end_link: str,
        root_link: str = "",
        joint_ranges: Sequence[Sequence[float]] | Tensor | None = None,
        *,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str = "cpu",
    ) -> Robot:
        """A serial arm from a URDF file, ``root_link`` to ``end_link``.

        Revolute (and continuous) and prismatic joints. Joint ranges come from the file's
        ``<limit>`` tags unless given (``(n, 2)``, radians and metres). The file is read as
        bytes, so an ``<?xml ... encoding="utf-8"?>`` declaration (as xacro writes) is fine. The
        transforms are rebuilt in ``dtype`` from the file's numbers (pytorch-kinematics parses
        in float32).
        """
        data = Path(path).read_bytes()
        if Path(path).suffix == ".xacro" or b"xmlns:xacro" in data or b"<xacro:" in data:
            urdf = Path(path).name.removesuffix(".xacro").removesuffix(".urdf") + ".urdf"
            raise ValueError(
                f"path: {path} is a xacro file (URDF macros), not a URDF: expand it first, e.g. "
                f"pip install xacro, then xacro {Path(path).name} > {urdf} (with the macro's "
                "arguments name:=value), and load the .urdf"
            )
        return cls.from_urdf_text(
            data, end_link, root_link, joint_ranges, name=Path(path).stem, dtype=dtype,
            device=device, source=str(path),
        )  # fmt: skip

    @classmethod
    def from_urdf_text(
        cls,
        text: str | bytes,
        end_link: str,
        root_link: str = "",
        joint_ranges: Sequence[Sequence[float]] | Tensor | None = None,
        *,
        name: str = "urdf_robot",
        dtype: torch.dtype = torch.float64,
        device: torch.device | str = "cpu",
        source: str = "the URDF",
    ) -> Robot:
        """:meth:`from_urdf` of a URDF's text (a learned arm's:
        :func:`torch_psom.export.learned_robot`);
        ``source`` names it in messages."""
        data = text.encode() if isinstance(text, str) else text
        with _quiet_urdf_parser():
            tree = pk.build_chain_from_urdf(data)
        links = tree.get_frame_names(exclude_fixed=False)
        for label, link in (("end_link", end_link), ("root_link", root_link)):
            if link and link not in links:
                raise ValueError(
                    f"{label}: {source} has no link {link!r}; its links: {', '.join(links)}"
                )
        chain = pk.SerialChain(tree, end_link, root_link)
        return cls._from_parsed(chain, joint_ranges, name, dtype, device, data)

    @classmethod
    def from_mjcf(
        cls,
        path: str | Path,
        end_link: str,
        root_link: str = "",
        joint_ranges: Sequence[Sequence[float]] | Tensor | None = None,
        *,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str = "cpu",
    ) -> Robot:
        """A serial arm from a MuJoCo MJCF file; needs the optional ``mujoco`` package.

        pytorch-kinematics' MJCF parser builds float32 transforms; they are cast to ``dtype``
        and keep that rounding (~1e-8 m). Use a DH table or URDF where sub-micrometre FK matters.
        """
        try:
            import mujoco  # noqa: F401
        except ImportError as error:
            raise ModuleNotFoundError(
                "Robot.from_mjcf needs the optional dependency 'mujoco': pip install mujoco"
            ) from error
        from pytorch_kinematics import mjcf

        # pytorch-kinematics keys its joint-type map by MuJoCo enums, which numpy ints from the
        # model arrays do not match (pk 0.10, numpy 2): key it by plain ints, which they do.
        mjcf.JOINT_TYPE_MAP = {int(key): kind for key, kind in mjcf.JOINT_TYPE_MAP.items()}
        chain = mjcf.build_serial_chain_from_mjcf(Path(path).read_text(), end_link, root_link)
        return cls._from_parsed(chain, joint_ranges, Path(path).stem, dtype, device, None)

    @classmethod
    def _from_parsed(
        cls,
        chain: pk.SerialChain,
        joint_ranges: Sequence[Sequence[float]] | Tensor | None,
        name: str,
        dtype: torch.dtype,
        device: torch.device | str,
        urdf: bytes | None,
    ) -> Robot:
        check_device_available("device", device)
        if urdf is not None:
            _rebuild_urdf_offsets(chain, urdf, dtype)
        root = chain._root.to(device="cpu", dtype=dtype)  # casts what was not rebuilt (MJCF)
        chain = pk.SerialChain(pk.Chain(root, dtype=dtype), chain._serial_frames[-1].name,
                               dtype=dtype).to(device=device)  # fmt: skip
        joints = [f for f in chain._serial_frames if f.joint.joint_type != "fixed"]
        other = [f.joint.name for f in joints if f.joint.joint_type not in JOINT_TYPES]
        if other:
            raise ValueError(f"the chain: expected revolute or prismatic joints, got {other}")
        if joint_ranges is None:
            missing = [f.joint.name for f in joints if f.joint.limits is None]
            if missing:
                raise ValueError(
                    f"joint_ranges: not given, and the file has no limits for {missing}"
                )
            joint_ranges = [list(map(float, f.joint.limits)) for f in joints]
        ranges = torch.as_tensor(joint_ranges, dtype=dtype)
        return cls(chain, ranges, [f.name for f in joints], name)

    # ------------------------------------------------------------------ properties
    @property
    def dof(self) -> int:
        """``n``, the number of joints."""
        return int(self.joint_ranges.shape[0])

    @property
    def dtype(self) -> torch.dtype:
        """The dtype of the chain's transforms."""
        return self.chain.dtype

    @property
    def device(self) -> torch.device:
        """The device of the chain's transforms."""
        return torch.device(self.chain.device)

    def __repr__(self) -> str:
        return f"Robot(name={self.name!r}, dof={self.dof}, end_link={self.end_link!r})"

    def _frame_index(self, link: str) -> int:
        if link not in self.chain.frame_to_idx:
            names = list(self.chain.frame_to_idx)
            raise ValueError(f"link: expected one of {names}, got {link!r}")
        return int(self.chain.frame_to_idx[link])

    # ------------------------------------------------------------------ kinematics
    def check_joints(self, joints: object, name: str = "joints") -> Tensor:
        """Check joint vectors ``(..., n)`` of this robot's dtype and device."""
        joints = check_tensor(name, joints, ("...", self.dof))
        check_like(name, joints, self.joint_ranges, "the robot")
        return joints

    def fk(self, joints: Tensor, link: str | None = None) -> Tensor:
        """Frames of the end effector (or of ``link``) in the base frame.

        Args:
            joints: ``(..., n)`` radians.
            link: a frame name of the chain (``robot.chain.frame_to_idx``); ``None`` for the end.

        Returns:
            ``T_base_link: (..., 4, 4)``.
        """
        flat, batch = flatten_batch(self.check_joints(joints), 1)
        index = self._frame_index(self.end_link if link is None else link)
        T_world_frames = self.chain.forward_kinematics_tensor(flat)  # (frames, N, 4, 4)
        return unflatten_batch(T_world_frames[index], batch)

    def joint_axes(self, joints: Tensor) -> tuple[Tensor, Tensor]:
        """Each joint's axis in the base frame at ``joints: (..., n)``: a point on it ``(...,
        n, 3)`` (the origin of the frame the joint moves) and its unit direction ``(..., n,
        3)``, the sense in which the joint's value turns (right-handed) or slides."""
        flat, batch = flatten_batch(self.check_joints(joints), 1)
        T_world_frames = self.chain.forward_kinematics_tensor(flat)  # (frames, N, 4, 4)
        T = T_world_frames[[self._frame_index(f) for f in self._moving_frames]].transpose(0, 1)
        axes = self._axes.to(device=T.device)
        directions = (T[..., :3, :3] @ axes[..., None])[..., 0]  # (N, n, 3)
        return unflatten_batch(T[..., :3, 3], batch), unflatten_batch(directions, batch)

    def frames(self, joints: Tensor) -> dict[str, Tensor]:
        """All frames of the chain at ``joints: (..., n)``: name -> ``(..., 4, 4)``."""
        flat, batch = flatten_batch(self.check_joints(joints), 1)
        T_world_frames = self.chain.forward_kinematics_tensor(flat)
        return {
            name: unflatten_batch(T_world_frames[i], batch)
            for name, i in self.chain.frame_to_idx.items()
        }

    def random_joints(self, count: int, generator: torch.Generator) -> Tensor:
        """``(count, n)`` joint vectors drawn uniformly in the joint ranges."""
        u = torch.rand(count, self.dof, generator=generator, dtype=self.dtype)
        lo, hi = self.joint_ranges.cpu().unbind(-1)
        return (lo + (hi - lo) * u).to(self.device)

    def perturbed(
        self, seed: int, length_mm: float = 1.0, angle_deg: float = 0.1, name: str | None = None
    ) -> Robot:
        """The same arm with every fixed offset off by a random rigid motion.

        Each link and joint offset ``T`` of the chain becomes ``T @ Exp(delta)`` with the
        translation of ``delta`` drawn per axis from ``N(0, length_mm)`` and its rotation vector
        from ``N(0, angle_deg)``: every length and angle parameter of the model is wrong, as in a
        real arm whose nominal model is off (manufacturing tolerances, wear, deformation).
        """
        generator = torch.Generator().manual_seed(seed)
        root = copy.deepcopy(self.chain._root)
        for frame in list(_frames(root))[1:]:
            for part in (frame.joint, frame.link):
                if part.offset is None:
                    continue
                delta = torch.eye(4, dtype=self.dtype)
                rotvec = torch.randn(3, generator=generator, dtype=self.dtype)
                delta[:3, :3] = rotation_matrix(rotvec * math.radians(angle_deg))
                delta[:3, 3] = (
                    torch.randn(3, generator=generator, dtype=self.dtype) * length_mm / 1e3
                )
                part.offset = _transform(part.offset.get_matrix()[0].cpu() @ delta)
        chain = pk.SerialChain(pk.Chain(root, dtype=self.dtype), self.end_link, dtype=self.dtype)
        return self._like(
            chain.to(device=self.device),
            self.joint_ranges,
            name or f"{self.name} (perturbed, seed {seed})",
            None,  # no DH table describes the perturbed offsets
        )

    def with_joint_ranges(self, joint_ranges: Sequence[Sequence[float]] | Tensor) -> Robot:
        """The same arm with other joint ranges ``(n, 2)`` radians."""
        ranges = torch.as_tensor(joint_ranges, dtype=self.dtype, device=self.device)
        return self._like(self.chain, ranges, self.name, self.dh)

    def _like(
        self, chain: pk.SerialChain, joint_ranges: Tensor, name: str, dh: DHTable | None
    ) -> Robot:
        """An arm of this kind on another chain or ranges (a flexible arm stays flexible)."""
        return Robot(chain, joint_ranges, self.link_names, name, dh)


def _rebuild_urdf_offsets(chain: pk.SerialChain, urdf: bytes, dtype: torch.dtype) -> None:
    """Replace the float32 joint origins pytorch-kinematics parsed by ones built in ``dtype``."""
    from pytorch_kinematics.urdf_parser_py.urdf import URDF
    from pytorch_kinematics.urdf_parser_py.xml_reflection import core

    # pytorch-kinematics' own parse has already reported the file's unknown tags: once is enough.
    with _silenced(core):
        robot = URDF.from_xml_string(urdf)
    origins = {j.name: j.origin for j in robot.joints}
    axes = {j.name: j.axis for j in robot.joints if j.axis is not None}
    link_origins = {link.name: link.origin for link in robot.links}
    for frame in _frames(chain._root):
        for part, origin in (
            (frame.joint, origins.get(frame.joint.name)),
            (frame.link, link_origins.get(frame.link.name)),
        ):
            if part.offset is None:
                continue
            part.offset = _transform(_origin_matrix(origin, dtype))
        axis = torch.tensor(axes.get(frame.joint.name, [0.0, 0.0, 1.0]), dtype=dtype)
        frame.joint.axis = axis / axis.norm()


@contextlib.contextmanager
def _silenced(core: object) -> Iterator[None]:
    """Mute the URDF parser's messages (its module-level ``on_error``) within the block."""
    report = core.on_error  # type: ignore[attr-defined]
    core.on_error = lambda message: None  # type: ignore[attr-defined]
    try:
        yield
    finally:
        core.on_error = report  # type: ignore[attr-defined]


def _origin_matrix(origin: object, dtype: torch.dtype) -> Tensor:
    """``(4, 4)`` of a URDF origin (xyz, rpy with R = Rz(yaw) Ry(pitch) Rx(roll))."""
    T = torch.eye(4, dtype=dtype)
    if origin is None:
        return T
    xyz = getattr(origin, "xyz", None) or [0.0, 0.0, 0.0]
    rpy = getattr(origin, "rpy", None) or [0.0, 0.0, 0.0]
    roll, pitch, yaw = (float(v) for v in rpy)
    about = torch.eye(3, dtype=dtype)  # rows: the x, y and z axes
    T[:3, :3] = (
        rotation_matrix(yaw * about[2])
        @ rotation_matrix(pitch * about[1])
        @ rotation_matrix(roll * about[0])
    )
    T[:3, 3] = torch.tensor([float(v) for v in xyz], dtype=dtype)
    return T
