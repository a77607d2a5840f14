"""The two virtual robots of a split (Section II of the paper), as pytorch-kinematics sub-chains.

Cutting the arm at a point I rigidly attached to link ``k`` gives robot A (joints 1..k, output
``F_I = T_1 ... T_k T_c``) and robot B (joints k+1..n, output ``F^-1 F_I``): ``F_I = F (F^-1 F_I)``.
One movement of the real arm yields one sample of each.
"""

from __future__ import annotations

import math

import pytorch_kinematics as pk
import torch
from torch import Tensor

from torch_psom._checks import check_positive_int, check_tensor
from torch_psom.pose import invert_frames
from torch_psom.robot import Robot, rotation_matrix


class VirtualSplit:
    """The split of ``robot`` at link ``k``, with the cut point's offset ``T_c``.

    Args:
        robot: the arm, ``n`` joints.
        k: the link cut, ``1 <= k <= n - 1``; robot A has ``k`` joints, robot B ``n - k``.
        offset: ``T_c: (4, 4)``, the frame of the point I in link ``k``'s frame; identity if None.

    Attributes:
        chain_a: ``SerialChain`` base -> link ``k`` (robot A before ``T_c``).
        chain_b: ``SerialChain`` link ``k`` -> end effector (its FK is ``T_(k+1) ... T_n``).
    """

    def __init__(self, robot: Robot, k: int, offset: Tensor | None = None) -> None:
        check_positive_int("k", k)
        if not 1 <= k <= robot.dof - 1:
            raise ValueError(
                f"k: expected 1 <= k <= {robot.dof - 1} for {robot.dof} joints, got {k}"
            )
        self.robot, self.k = robot, k
        if offset is None:
            offset = torch.eye(4, dtype=robot.dtype, device=robot.device)
        check_tensor("offset", offset, (4, 4))
        self.offset = offset.to(dtype=robot.dtype, device=robot.device)
        cut = robot.link_names[k - 1]
        self.cut_link = cut
        kwargs = {"dtype": robot.dtype}
        self.chain_a = pk.SerialChain(robot.chain, cut, **kwargs).to(device=robot.device)
        self.chain_b = pk.SerialChain(robot.chain, robot.end_link, cut, **kwargs).to(
            device=robot.device
        )

    def __repr__(self) -> str:
        return f"VirtualSplit({self.robot.name!r}, k={self.k}, cut_link={self.cut_link!r})"

    def fk_a(self, zeta: Tensor) -> Tensor:
        """Robot A's output ``F_I``: joints ``zeta (..., k)`` -> ``T_base_I (..., 4, 4)``."""
        zeta = check_tensor("zeta", zeta, ("...", self.k))
        T_base_cut = self.chain_a.forward_kinematics_tensor(zeta.reshape(-1, self.k))
        T_base_cut = T_base_cut[self.chain_a._serial_eef_frame_idx]
        return (T_base_cut @ self.offset).reshape(*zeta.shape[:-1], 4, 4)

    def fk_b(self, mu: Tensor) -> Tensor:
        """Robot B's output ``F^-1 F_I``: joints ``mu (..., n - k)`` (joints k+1..n, in the
        robot's order) -> ``T_ee_I (..., 4, 4)``."""
        m = self.robot.dof - self.k
        mu = check_tensor("mu", mu, ("...", m))
        T_cut_ee = self.chain_b.forward_kinematics_tensor(mu.reshape(-1, m))
        T_cut_ee = T_cut_ee[self.chain_b._serial_eef_frame_idx]
        return (invert_frames(T_cut_ee) @ self.offset).reshape(*mu.shape[:-1], 4, 4)

    def measure(
        self,
        joints: Tensor,
        position_sigma_mm: float = 0.0,
        rotation_sigma_deg: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor]:
        """What a sensor system would report for movements ``joints: (M, n)``.

        Returns ``(end_poses, mid_poses)``: ``F (M, 4, 4)`` and ``F_I (M, 4, 4)``, each with
        independent Gaussian sensor noise when asked: the position off by ``N(0, sigma)`` mm per
        axis, the rotation by ``Exp(omega)`` with ``omega ~ N(0, sigma)`` degrees per axis.
        """
        joints = self.robot.check_joints(joints)
        frames = self.robot.frames(joints)
        end = frames[self.robot.end_link]
        mid = frames[self.cut_link] @ self.offset
        if position_sigma_mm > 0 or rotation_sigma_deg > 0:
            if generator is None:
                raise ValueError("generator: expected a torch.Generator for noisy measurements")
            end = add_sensor_noise(end, position_sigma_mm, rotation_sigma_deg, generator)
            mid = add_sensor_noise(mid, position_sigma_mm, rotation_sigma_deg, generator)
        return end, mid


def add_sensor_noise(
    T: Tensor, position_sigma_mm: float, rotation_sigma_deg: float, generator: torch.Generator
) -> Tensor:
    """Frames ``T: (..., 4, 4)`` with Gaussian noise: ``t + N(0, sigma_p)`` per axis (mm) and
    ``R @ Exp(N(0, sigma_r))`` per axis of the rotation vector (degrees)."""
    shape = (*T.shape[:-2], 3)
    dt = torch.randn(shape, generator=generator, dtype=T.dtype).to(T.device)
    dw = torch.randn(shape, generator=generator, dtype=T.dtype).to(T.device)
    noisy = T.clone()
    noisy[..., :3, 3] += dt * position_sigma_mm / 1e3
    noisy[..., :3, :3] = T[..., :3, :3] @ rotation_matrix(dw * math.radians(rotation_sigma_deg))
    return noisy
