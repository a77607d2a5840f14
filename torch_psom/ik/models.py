"""Algorithms 1 and 2 of the paper as models: :class:`ClassicIK` (one PSOM over all joints)
and :class:`CompositeIK` (the arm cut into virtual robots), each with its ``fit`` from measured
movements."""

from __future__ import annotations

import itertools
import os
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from torch import Tensor
from typing_extensions import Self, Unpack

from torch_psom._checks import check_cuts, check_like
from torch_psom.fit import FitReport, Undetermined
from torch_psom.ik.arguments import FitAndSettings, check_measurements, in_fit_dtype
from torch_psom.ik.chain import LatentChain
from torch_psom.ik.changes import what_changed
from torch_psom.ik.end_frames import fit_end_frames
from torch_psom.ik.fitting import fit_model
from torch_psom.ik.learned import LearnedIK
from torch_psom.ik.nominal import Nominal, read_ranges, registered, started_from
from torch_psom.ik.relation import virtual_outputs
from torch_psom.ik.sessions import check_sessions
from torch_psom.ik.settings import Settings
from torch_psom.ik.urdf import (
    URDFOptions,
    joint_origins,
    placed_origins,
    rigid_chain,
    urdf_text,
)
from torch_psom.pose import POSE_DIM
from torch_psom.psom import PSOM


def _check_psom(name: str, psom: object) -> PSOM:
    if not isinstance(psom, PSOM):
        raise TypeError(f"{name}: expected a PSOM, got {type(psom).__name__}")
    if psom.out_features != POSE_DIM:
        raise ValueError(
            f"{name}: expected reference vectors of {POSE_DIM} components (a pose vector: "
            f"position, then the last two rotation columns), got {psom.out_features}"
        )
    return psom


class ClassicIK(LearnedIK):
    """Algorithm 1: one PSOM over all ``n`` joints mapping them to the end pose ``F``.

    Args:
        psom: a PSOM over the ``n`` joints with pose-vector reference vectors
            ``(P_1, ..., P_n, 9)``.
        reports, factors, joint_types, contexts: see
            :class:`~torch_psom.ik.learned.LearnedIK` (set by :meth:`fit`).
        settings: see :class:`~torch_psom.ik.settings.Settings`.

    Build from measurements with :meth:`fit`.
    """

    def __init__(
        self,
        psom: PSOM,
        *,
        reports: Sequence[FitReport] | None = None,
        factors: Sequence[Tensor] | None = None,
        joint_types: Sequence[str] | None = None,
        contexts: int = 0,
        **settings: Unpack[Settings],
    ) -> None:
        super().__init__(
            [_check_psom("psom", psom)], reports=reports, factors=factors,
            joint_types=joint_types, contexts=contexts, **settings,
        )  # fmt: skip

    @classmethod
    def from_psoms(cls, psoms: list[PSOM], **options: Any) -> Self:
        (psom,) = psoms
        return cls(psom, **options)

    @property
    def psom(self) -> PSOM:
        """The PSOM over all joints."""
        return self.psoms[0]

    @property
    def fit_report(self) -> FitReport | None:
        """How the PSOM was fitted: the basis chosen and the leave-one-out errors."""
        return self.reports[0] if self.reports else None

    @classmethod
    def fit(
        cls,
        joints: Tensor,
        end_poses: Tensor,
        *,
        ranges: Tensor | Sequence[Sequence[float]] | None = None,
        joint_types: Sequence[str] | None = None,
        context: Tensor | None = None,
        **options: Unpack[FitAndSettings],
    ) -> ClassicIK:
        """Learn from movements of the arm: any set of them (a full grid, a grid with repeats
        or gaps, scattered movements), the end frame measured in each.

        Args:
            joints: ``(M, n)`` joint values of the movements, rows in any order.
            end_poses: ``(M, 4, 4)`` the measured end-effector frames ``F``.
            ranges: ``(n, 2)`` the learned ranges; the joints' spans if None.
            joint_types: ``"revolute"``/``"prismatic"`` per joint; all revolute if None.
            context: ``(M,)`` or ``(M, p)`` context inputs of each movement (see
                :meth:`CompositeIK.fit`).
            options: the basis (see :meth:`CompositeIK.fit`) and
                :class:`~torch_psom.ik.settings.Settings`.

        Raises:
            ValueError: too few or badly placed movements for the basis (a
                :class:`~torch_psom.fit.Undetermined`, which points to learning from the end
                frame alone with :meth:`CompositeIK.fit`), bad shapes and frames.
        """
        joints, frames = check_measurements(joints, {"end_poses": end_poses})
        dtype, n = joints.dtype, joints.shape[1]
        joints, frames, context = in_fit_dtype(joints, frames, context)
        try:
            parts = fit_model(
                joints, [frames["end_poses"]], [slice(0, n)], ranges, joint_types, context,
                options,
            )  # fmt: skip
        except Undetermined as error:
            raise Undetermined(
                f"{error}. A log of tasks, or a few tens of movements of any kind, determines "
                "the arm as a chain of its joints: learn from the end frame alone with "
                "CompositeIK.fit(joints, end_poses)"
            ) from None
        return cls.from_parts(parts).to(dtype)


class CompositeIK(LearnedIK):
    """Algorithm 2: the arm cut at links ``k_1 < ... < k_c`` into ``c + 1`` virtual robots,
    one PSOM each.

    Args:
        psoms: the PSOMs in joint order, pose-vector reference vectors ``(..., 9)``: the first
            maps joints ``1..k_1`` to ``F_I1``, middle ones ``k_j+1..k_(j+1)`` to
            ``F_Ij^-1 F_I(j+1)``, the last ``k_c+1..n`` to ``F^-1 F_Ic``.
        reports, factors, joint_types, contexts, chain: see
            :class:`~torch_psom.ik.learned.LearnedIK` (set by :meth:`fit`).
        settings: see :class:`~torch_psom.ik.settings.Settings`.

    Build from measurements with :meth:`fit`.
    """

    right = True

    def __init__(
        self,
        *psoms: PSOM,
        reports: Sequence[FitReport] | None = None,
        factors: Sequence[Tensor] | None = None,
        joint_types: Sequence[str] | None = None,
        contexts: int = 0,
        chain: LatentChain | None = None,
        **settings: Unpack[Settings],
    ) -> None:
        if len(psoms) < 2:
            raise ValueError(f"psoms: expected at least 2 PSOMs (one cut), got {len(psoms)}")
        checked = [_check_psom(f"psoms[{j}]", p) for j, p in enumerate(psoms)]
        for j, p in enumerate(checked[1:], start=1):
            check_like(f"psoms[{j}].weights", p.weights, checked[0].weights, "psoms[0].weights")
        super().__init__(
            checked, reports=reports, factors=factors, joint_types=joint_types,
            contexts=contexts, chain=chain, **settings,
        )  # fmt: skip

    @classmethod
    def from_psoms(cls, psoms: list[PSOM], **options: Any) -> Self:
        return cls(*psoms, **options)

    @property
    def psom_a(self) -> PSOM:
        """The first virtual robot's PSOM (joints ``1..k_1``)."""
        return self.psoms[0]

    @property
    def psom_b(self) -> PSOM:
        """The last virtual robot's PSOM (joints ``k_c+1..n``)."""
        return self.psoms[-1]

    @property
    def cuts(self) -> tuple[int, ...]:
        """The links cut, ``(k_1, ..., k_c)``."""
        return tuple(part.columns.stop for part in self.relation.parts[:-1])

    @property
    def k(self) -> int:
        """The number of joints of the first virtual robot (the single cut's ``k``)."""
        return self.cuts[0]

    @property
    def fit_reports(self) -> list[FitReport]:
        """How each PSOM was fitted: the basis chosen and the leave-one-out errors."""
        return list(self.reports)

    def urdf(
        self,
        *,
        base: Tensor | None = None,
        tool: Tensor | None = None,
        joint_names: Sequence[str] | None = None,
        link_names: Sequence[str] | None = None,
        root_link: str | None = None,
        name: str = "learned_arm",
    ) -> str:
        """The learned rigid chain as a URDF (:mod:`torch_psom.ik.urdf`): the arm the model
        learned from end frames, for other tools. In the tracker's frame (root link
        ``"tracker"``), the probe its tool (link ``"tool"``), unless told otherwise.

        Args:
            base: ``(4, 4)`` the robot's base in the tracker's frame
                (:class:`~torch_psom.ik.changes.Placement`): the URDF is then in the base frame
                (root link ``"base"``).
            tool: ``(4, 4)`` another tool (a gripper's TCP) in the frame of the probe.
            joint_names: ``n`` names (a nominal robot's, :attr:`Robot.joint_names
                <torch_psom.robot.Robot.joint_names>`); ``joint_1 ... joint_n`` if None.
            link_names: the ``n`` links the joints move; ``link_1 ... link_n`` if None.
            root_link: the root link's name, if not ``"tracker"`` / ``"base"``.
            name: the robot's name.

        Raises:
            ValueError: a model with no rigid chain (learned with ``F_I``, or a chain of
                factors), saying what to fit instead; bad frames or names.
        """
        chain = rigid_chain(self)
        return urdf_text(
            placed_origins(joint_origins(chain), base, tool), self.joint_ranges,
            chain.joint_types, joint_names=joint_names, link_names=link_names,
            root_link=root_link or ("tracker" if base is None else "base"), name=name,
        )  # fmt: skip

    def to_urdf(self, path: str | os.PathLike[str], **options: Unpack[URDFOptions]) -> Path:
        """Write :meth:`urdf` (same ``options``) to ``path``; returns the path."""
        text = self.urdf(**options)
        path = Path(path)
        path.write_text(text)
        return path

    @classmethod
    def fit(
        cls,
        joints: Tensor,
        end_poses: Tensor,
        mid_poses: Tensor | None = None,
        k: int | None = None,
        *,
        cuts: Sequence[int] | None = None,
        groups: Sequence[int] | None = None,
        ranges: Tensor | Sequence[Sequence[float]] | None = None,
        joint_types: Sequence[str] | None = None,
        context: Tensor | None = None,
        sessions: Tensor | Sequence[int] | None = None,
        nominal: Nominal | None = None,
        **options: Unpack[FitAndSettings],
    ) -> CompositeIK:
        """Learn every virtual robot from movements of the real arm: any set of them (a paired
        grid, with repeats or gaps, jittered, scattered, the log of a factory's tasks), ``F``
        and, where a sensor sees the cut points, ``F_I`` measured in each.

        With ``F_I`` each virtual robot is fitted to its measured output. Without it
        (:mod:`torch_psom.ik.end_frames`) the cut frames are latent: the end frame is learned as a
        product of factors, one per joint (or per group of joints, ``groups``), by alternating
        least squares and a Levenberg-Marquardt polish; a factor per joint of the default basis
        is a rigid chain (a twist per joint), exact for a rigid arm from a few tens of
        movements of any kind. The virtual robots (split at ``k``/``cuts``, or at ``n // 2``)
        are then fitted to that chain's own outputs, and :attr:`fit_reports` record the chain's
        residual, iterations and how well the log determines it over the learned ranges.

        Args:
            joints: ``(M, n)`` joint values of the movements, rows in any order.
            end_poses: ``(M, 4, 4)`` the measured end-effector frames ``F``.
            mid_poses: ``(M, 4, 4)`` the measured frames ``F_I`` of the point ``I`` on link
                ``k``, or ``(M, c, 4, 4)`` for ``cuts``; None to learn from ``F`` alone.
            k: the link cut, ``1 <= k <= n - 1``; or ``cuts=(k_1, ..., k_c)``. Without
                ``F_I`` it places the virtual robots only (``n // 2`` if None).
            cuts: strictly increasing links to cut at.
            groups: without ``F_I``, the links at which the chain's factors end, strictly
                increasing (``(3,)``: one factor of joints 1-3, one of 4-6): factors over
                groups of joints hold what a chain of one-joint factors cannot (a coupling of
                the joints), at the price of many more unknowns; None: a factor per joint, a
                rigid chain with the default basis. The cuts must end a group (without
                ``k``/``cuts``, the virtual robots are split at the groups).
            ranges: ``(n, 2)`` the learned ranges; the joints' spans if None.
            joint_types: ``"revolute"``/``"prismatic"`` per joint; all revolute if None.
            context: ``(M,)`` or ``(M, p)`` inputs that are not joints but change the arm's
                poses (payload in kg, temperature, ...), measured with each movement: every
                virtual robot gets them as its last axes, with a polynomial basis whose degree
                the leave-one-out error chooses per axis (up to one less than the distinct
                values seen along it, at most 3) unless ``context_degree=`` (an int or one per
                context axis) is given. Their learned ranges are the
                values' spans (:attr:`context_ranges`); :meth:`solve`, :meth:`validate` and
                :meth:`update` then take the values of each target or movement. Without
                ``F_I`` every factor gets them (degree 1 unless ``context_degree=``).
            sessions: ``(M,)`` an integer label per movement, for a log recorded in sessions
                (the tracker moved, the tool remounted between them), learned from ``F``
                alone by a rigid chain: one chain, a base and a tool frame per session
                (:attr:`fit_reports` give each session's, relative to the first: the lowest
                label), the virtual robots in the first session's frames; :meth:`solve`
                (``session=``), :meth:`validate` and :meth:`update` (``sessions=``) take the
                labels.
            nominal: the arm's nominal model (a :class:`~torch_psom.robot.Robot` from its
                URDF or DH table), for a fit from ``F`` alone: the rigid chain starts from it
                (registered on the log: the robot's base in the tracker's frame, the probe in
                the flange's, the joints' reading, :func:`~torch_psom.ik.nominal.register`)
                instead of relaxed starts, and is held toward it by a prior (each link within
                about 1 mm and 0.1 deg of the nominal's, against movements measured to 0.001 mm
                and 0.0001 deg), so that a few movements determine it; ``ranges`` and
                ``joint_types`` default to the nominal's (as the log reads its joints).
                :attr:`fit_reports` then hold what changed against it
                (:func:`~torch_psom.ik.changes.what_changed`, as a table).
            options: the basis and the solve settings
                (:class:`~torch_psom.ik.settings.Settings`). The basis:
                ``basis=None`` (default) chooses per virtual robot by leave-one-out error among
                ``"fourier"`` degrees 1-3 and, on a grid, the Lagrange basis of its nodes, and
                records the choice (:attr:`fit_reports`). ``basis="fourier"`` with ``degree=``
                (an int or one per joint; ``degree=`` alone means this basis):
                trigonometric on revolute joints, polynomial on prismatic ones; degree 1 is
                exact for a rigid arm. ``basis="lagrange"`` with ``nodes=`` (``None``: the
                grid's own; an int or one per joint: Chebyshev nodes over the ranges; or node
                tensors) and ``local=`` (the paper's LPSOM: 4); either alone means this basis.
                ``ridge=`` regularises; ``tolerance=`` (radians) groups grid nodes. Without
                ``F_I`` the options are the factors' (``fourier`` degree 1 by default; any other
                basis, a ridge or context inputs keep the factors as fitted rather than rigid).
                ``residual="auto"`` (without ``F_I`` only; default ``"off"``): the virtual
                robots then refitted to the log beyond the chain, kept only where they predict
                held-out movements better than it (:mod:`~torch_psom.ik.residual`;
                :attr:`fit_reports` say what was tried and why, :attr:`residual_kept` whether
                it was kept).

        Raises:
            ValueError: too few or badly placed movements (naming the joints or regions that
                lack data, and how many movements the basis needs), a log that leaves the chain
                undetermined (naming the joints), cuts out of range, ``residual=`` other than
                ``"off"``/``"auto"`` or with ``F_I``, or bad shapes and frames.
        """
        if mid_poses is None:
            joints, frames = check_measurements(joints, {"end_poses": end_poses})
            dtype, n = joints.dtype, joints.shape[1]
            joints, frames, context = in_fit_dtype(joints, frames, context)
            labelled = (
                None if sessions is None
                else check_sessions(sessions, joints.shape[0], joints.device)
            )  # fmt: skip
            grouped = None if groups is None else check_cuts(None, groups, n, name="groups")
            split = (
                check_cuts(k, cuts, n) if k is not None or cuts is not None
                else grouped or (n // 2,)
            )  # fmt: skip
            if grouped is not None and not set(split) <= set(grouped):
                raise ValueError(
                    f"cuts: a chain of factors over the groups {grouped} is cut only where a "
                    f"factor ends; got {split}"
                )
            start = None
            if nominal is not None:  # registered on the (largest session's) movements
                own = labelled[0] == labelled[0].bincount().argmax() if labelled else slice(None)
                placement = registered(nominal, joints[own], frames["end_poses"][own])
                ranges = read_ranges(nominal, placement.reading) if ranges is None else ranges
                joint_types = _nominal_types(nominal, joint_types)
                start = nominal, placement
            parts = fit_end_frames(
                joints, frames["end_poses"], split, grouped, ranges, joint_types, context, options,
                labelled, start,
            )  # fmt: skip
            model = cls.from_parts(parts)
            if nominal is not None:
                table, source = what_changed(model, nominal).table(), started_from(nominal)
                model.reports = [
                    replace(r, changes=table, source=f"{r.source}, {source}") for r in model.reports
                ]
            return model.to(dtype)
        if nominal is not None:
            raise ValueError(
                "nominal: a fit from a nominal model learns the rigid chain from the end frames "
                "alone (mid_poses=None); with F_I the virtual robots are fitted to them directly"
            )
        if groups is not None or sessions is not None:
            raise ValueError(
                f"{'groups' if sessions is None else 'sessions'}: only for a fit from the end "
                "frame alone (its chain's factors, a rigid chain's frames per session); with "
                "F_I each virtual robot is fitted to its measured output"
            )
        joints, frames = check_measurements(
            joints, {"end_poses": end_poses, "mid_poses": mid_poses}
        )
        dtype, n = joints.dtype, joints.shape[1]
        joints, frames, context = in_fit_dtype(joints, frames, context)
        chosen = check_cuts(k, cuts, n)
        F, F_I = frames["end_poses"], frames["mid_poses"]
        if F_I.ndim == 3:
            F_I = F_I[:, None]
        if F_I.shape[1] != len(chosen):
            raise ValueError(
                f"mid_poses: expected one frame per cut ({len(chosen)}), got {F_I.shape[1]}"
            )
        columns = [slice(a, b) for a, b in itertools.pairwise([0, *chosen, n])]
        outputs = virtual_outputs(F, F_I)
        return cls.from_parts(
            fit_model(joints, outputs, columns, ranges, joint_types, context, options)
        ).to(dtype)


def _nominal_types(nominal: Nominal, joint_types: Sequence[str] | None) -> list[str]:
    """The joint types of a fit from ``nominal``: its own, or ``joint_types`` where they agree."""
    if joint_types is not None and list(joint_types) != list(nominal.joint_types):
        raise ValueError(
            f"joint_types: expected the nominal model's {nominal.joint_types} ({nominal.name}), "
            f"got {list(joint_types)}"
        )
    return list(nominal.joint_types)
