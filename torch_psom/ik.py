"""Inverse kinematics learned from measured movements: Algorithms 1 and 2 of the paper.

:class:`ClassicIK` (Algorithm 1) is one PSOM over all ``n`` joints whose data vectors are the
end pose ``F`` and the joints. :class:`CompositeIK` (Algorithm 2) cuts the arm at a point ``I``
of link ``k`` into two virtual robots: NA over joints ``1..k`` stores ``(F_I, zeta)``, NB over
joints ``k+1..n`` stores ``(F^-1 F_I, mu)``. A target ``T`` is reached where
``NA(zeta) = T NB(mu)`` (Eq. 4): the solve moves NB's poses by ``T`` (NB'), starts at the closest
pair of stored nodes and minimises ``||NA(zeta) - NB'(mu)||^2`` over both at once.

Both fit from raw measurements (they find the grid themselves), solve batches of targets on any
device in bounded memory, restart the targets a first start leaves in a false minimum from the
next-best starts, and log their iterations to TensorBoard when given a ``SummaryWriter``.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypedDict

import torch
from torch import Tensor, nn
from typing_extensions import Self, Unpack

from torch_psom._checks import check_frames, check_like, check_positive_int, check_tensor
from torch_psom.grid import find_nodes, grid_mean, grid_points
from torch_psom.logs import SolveLog
from torch_psom.pairs import PairIndex
from torch_psom.pose import POSE_DIM, frame_to_vector, invert_frames, transform_vectors
from torch_psom.psom import PSOM
from torch_psom.solve import (
    ResidualFn,
    StartsFn,
    default_tolerances,
    multistart,
    rounding_floor,
)

# Saved models: what the file says it is, and the newest layout this version reads.
FILE_FORMAT = "torch-psom model"
FILE_VERSION = 1

# Targets solved together. Memory grows with the chunk, not the batch: measured peaks are about
# 7 kB per target for CompositeIK at 512 movements and 18 kB for ClassicIK at 4096 (whose coarse
# model restarts more), so at most ~300 MB for any batch.
_SOLVE_CHUNK = 2**14


@dataclass
class IKResult:
    """Solutions for ``B`` targets.

    Attributes:
        joints: ``(B, n)`` joint values (radians), inside the learned ranges.
        converged: ``(B,)`` bool: the target is reached as closely as the learned model allows
            (:meth:`~_LearnedIK.reached`). False for unreachable targets and false minima.
        residual: ``(B,)`` weighted pose-vector distance left, ``sqrt(sum p_j r_j^2)`` (metres
            for position, unitless rotation entries).
        iterations: ``(B,)`` long, solver iterations used, summed over the starts tried.
    """

    joints: Tensor
    converged: Tensor
    residual: Tensor
    iterations: Tensor


class Settings(TypedDict, total=False):
    """Solve settings shared by :class:`ClassicIK` and :class:`CompositeIK`.

    Keys:
        position_weight: weight of the position components (metres) against the six rotation
            entries. 1 balances them (Section III); the default 4 favours position where the
            model cannot match both: at 64-4096 PUMA movements it halves the largest position
            error for 3 % more orientation error, and it changes nothing at 512.
        starts: starting nodes (pairs) a target may use; the extra ones only for targets the
            best one leaves unreached. Default 32 (the enlarged workspace needs more than 8); 1 is
            the paper's setting.
        max_iterations: solver iterations per start. Default 100.
        residual_tolerance: a fixed residual below which a target counts as reached. Default
            None: per target, the residual the model's own non-rigidity explains (see
            :meth:`_LearnedIK.reached`).
    """

    position_weight: float
    starts: int
    max_iterations: int
    residual_tolerance: float | None


@dataclass
class _Problem:
    """One chunk of targets as least squares (see :func:`torch_psom.solve.multistart`).

    Attributes:
        residual: the residuals and their Jacobian at ``x (r, n)`` for targets ``rows (r,)``.
        starts: ``(rows, count) -> (r, count, n)`` starting joints, best first.
        compared: ``(x, rows) -> (left (r, 9), right (r, 9))``, the two pose vectors whose
            weighted difference is the residual.
    """

    residual: ResidualFn
    starts: StartsFn
    compared: Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]


class _LearnedIK(nn.Module):
    """What both algorithms share: settings, checks, chunked multistart solving, logging."""

    def __init__(self, **settings: Unpack[Settings]) -> None:
        super().__init__()
        unknown = sorted(set(settings) - set(Settings.__annotations__))
        if unknown:
            raise TypeError(
                f"unexpected setting(s) {', '.join(unknown)}; the settings are "
                f"{', '.join(Settings.__annotations__)}"
            )
        weight = settings.get("position_weight", 4.0)
        if not isinstance(weight, (int, float)) or not weight > 0:
            raise ValueError(f"position_weight: expected a positive number, got {weight!r}")
        self.position_weight = float(weight)
        self.starts = check_positive_int("starts", settings.get("starts", 32))
        self.max_iterations = check_positive_int(
            "max_iterations", settings.get("max_iterations", 100)
        )
        tolerance = settings.get("residual_tolerance")
        if tolerance is not None and not (isinstance(tolerance, (int, float)) and tolerance > 0):
            raise ValueError(
                f"residual_tolerance: expected a positive number or None, got {tolerance!r}"
            )
        self._given_tolerance = tolerance
        self._defect: tuple[tuple[object, ...], float] | None = None  # (weights' identity, value)

    @property
    def psoms(self) -> tuple[PSOM, ...]:
        """The PSOMs of the model, in joint order."""
        raise NotImplementedError

    def _problem(self, targets: Tensor) -> _Problem:
        """Residuals and starts for the targets ``(b, 4, 4)`` of one chunk."""
        raise NotImplementedError

    @property
    def dof(self) -> int:
        """``n``, the number of joints."""
        return sum(p.dim for p in self.psoms)

    @property
    def joint_ranges(self) -> Tensor:
        """``(n, 2)`` the learned ranges: first and last node of each joint (radians)."""
        lower, upper = self._bounds()
        return torch.stack([lower, upper], -1)

    def reach_defect(self) -> float:
        """How far the model's reach may differ from a rigid arm's: an eighth of the largest
        ``|G - I|`` of its interpolated rotation columns at the centres of the grid cells
        (0.005 at 64 PUMA movements, 3e-7 at 512). See :meth:`reached`. Cached until the
        weights change (in place, by ``load_state_dict``, or by ``.to()``)."""
        key = tuple(
            (p.weights.data_ptr(), p.weights._version, p.weights.device) for p in self.psoms
        )
        if self._defect is None or self._defect[0] != key:
            self._defect = (key, max(_orthonormality_defect(p) for p in self.psoms) / 8)
        return self._defect[1]

    def reached(
        self, left: Tensor, right: Tensor, residual: Tensor, defect: float, slack: float = 4.0
    ) -> Tensor:
        """Whether residuals ``(r,)`` between pose vectors ``left, right: (r, 9)`` mean the
        target is reached: ``(r,)`` bool.

        The interpolated rotation columns are not exactly orthonormal, and no joint values can
        remove the part of the residual that a rigid motion cannot: for small defects it is
        ``||G_l - G_r||_F / 2``, with ``G = [y z]^T [y z]`` the columns' Gram matrices. At true
        solutions the residual is that value, except near singularities of the arm, where the
        model's reach folds a little differently from the arm's and a target can lie just
        outside it, by about the model's error (``defect``, :meth:`reach_defect`). False minima
        and unreachable targets leave many times more. A target is reached when

            residual <= slack / 2 * (||G_l - G_r||_F + defect) + 100 eps,

        or when its residual is below ``residual_tolerance``, if that is set. Solves restart
        targets above ``slack=2`` and report those above ``slack=4`` unconverged.
        """
        if self._given_tolerance is not None:
            return residual <= self._given_tolerance
        cols_l, cols_r = left[:, 3:9].unflatten(-1, (2, 3)), right[:, 3:9].unflatten(-1, (2, 3))
        mismatch = (cols_l @ cols_l.mT - cols_r @ cols_r.mT).flatten(1).norm(dim=-1)
        eps = torch.finfo(residual.dtype).eps
        return residual <= slack / 2 * (mismatch + defect) + 100 * eps

    def _bounds(self) -> tuple[Tensor, Tensor]:
        bounds = [p.bounds() for p in self.psoms]
        return torch.cat([b[0] for b in bounds]), torch.cat([b[1] for b in bounds])

    def _root_p(self) -> Tensor:
        """``(9,)`` square roots of the pose components' weights."""
        ref = self.psoms[0].weights
        root_p = torch.ones(POSE_DIM, dtype=ref.dtype, device=ref.device)
        root_p[:3] = self.position_weight**0.5
        return root_p

    def _pose_weights(self, psom: PSOM) -> Tensor:
        """A contiguous copy of the pose components of ``psom``'s reference vectors."""
        return psom.weights[..., :POSE_DIM].contiguous()

    def get_extra_state(self) -> dict[str, Any]:
        """The settings, carried by ``state_dict()``."""
        return {
            "position_weight": self.position_weight,
            "starts": self.starts,
            "max_iterations": self.max_iterations,
            "residual_tolerance": self._given_tolerance,
        }

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Restore the settings of :meth:`get_extra_state`."""
        self.position_weight = float(state["position_weight"])
        self.starts = int(state["starts"])
        self.max_iterations = int(state["max_iterations"])
        self._given_tolerance = state["residual_tolerance"]

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the model to ``path``: the PSOMs' nodes, reference vectors and ``local``, the
        settings, the model's kind and a format version, as plain tensors and numbers that
        ``torch.load(weights_only=True)`` reads.

        The file is written next to ``path`` under a temporary name, flushed to disk and then
        renamed over ``path``: a crash mid-save leaves any previous model there intact.
        """
        path = Path(path)
        psoms = [
            {
                "nodes": [a.detach().cpu() for a in p.nodes],
                "weights": p.weights.detach().cpu(),
                "local": p.local,
            }
            for p in self.psoms
        ]
        settings = self.get_extra_state()
        content = {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "kind": type(self).__name__,
            "psoms": psoms,
            "settings": settings,
            "sha256": _checksum(psoms, settings),
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
        try:
            with os.fdopen(handle, "wb") as f:
                torch.save(content, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(temporary, path)
        except BaseException:
            Path(temporary).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> Self:
        """A model written by :meth:`save`, onto ``map_location``; its solutions are
        bit-identical to the saved model's.

        Raises:
            ValueError: the file is missing, truncated or corrupted, is not a torch-psom model,
                holds another kind of model (a ClassicIK file given to ``CompositeIK.load``),
                or was written by a newer version of the format.
        """
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"path: no model file at {str(path)!r}")
        try:
            content = torch.load(path, map_location=map_location, weights_only=True)
        except Exception as error:  # torch raises many kinds for bad bytes
            raise ValueError(
                f"path: {str(path)!r} is not a readable torch-psom model file (truncated, "
                f"corrupted or another kind of file): {type(error).__name__}: {error}"
            ) from None
        if not isinstance(content, dict) or content.get("format") != FILE_FORMAT:
            raise ValueError(f"path: {str(path)!r} is a torch file but not a torch-psom model")
        version = content.get("version")
        if not isinstance(version, int) or not 1 <= version <= FILE_VERSION:
            raise ValueError(
                f"path: {str(path)!r} has format version {version!r}; this torch-psom reads "
                f"versions up to {FILE_VERSION}: upgrade torch-psom to load it"
            )
        if content.get("kind") != cls.__name__:
            raise ValueError(
                f"path: {str(path)!r} holds a {content.get('kind')!r}, not a {cls.__name__}; "
                f"load it with {content.get('kind')}.load"
            )
        try:
            intact = content["sha256"] == _checksum(content["psoms"], content["settings"])
            if not intact:
                raise ValueError("its checksum does not match its contents (corrupted)")
            psoms = [PSOM(p["nodes"], p["weights"], p["local"]) for p in content["psoms"]]
            model = cls(*psoms, **content["settings"])
        except (KeyError, TypeError, ValueError, AttributeError) as error:
            raise ValueError(f"path: {str(path)!r} holds an inconsistent model: {error}") from None
        return model.to(map_location)

    def solve(
        self,
        targets: Tensor,
        writer: Any = None,
        *,
        fk: Callable[[Tensor], Tensor] | None = None,
        tag: str = "solve",
    ) -> IKResult:
        """Joint values that reach each target frame.

        Args:
            targets: ``(B, 4, 4)`` desired end-effector frames, in the model's dtype and device.
            writer: a ``torch.utils.tensorboard.SummaryWriter`` (or anything with its
                ``add_scalar``/``add_histogram``); logs per iteration the mean, median and max
                residual and the fraction converged, and at the end histograms of the residuals
                (and of the errors, with ``fk``). Keeps 5 bytes per target and iteration.
            fk: ``joints (B, n) -> frames (B, 4, 4)``, the true forward kinematics, to log the
                position (mm) and orientation (deg) errors of the solutions.
            tag: prefix of the logged series.

        Returns:
            :class:`IKResult`. A target out of reach gets the closest solution found, with
            ``converged=False``; it is never an exception.
        """
        ref = self.psoms[0].weights
        targets = check_frames("targets", targets)
        check_like("targets", targets, ref, "the model's buffers")
        log = SolveLog() if writer is not None else None
        defect = self.reach_defect()
        parts = [self._solve_chunk(chunk, defect, log) for chunk in targets.split(_SOLVE_CHUNK)]
        joints, converged, residual, iterations, restarted = (
            torch.cat(p) for p in zip(*parts, strict=True)
        )
        out = IKResult(joints, converged, residual, iterations)
        if writer is not None and log is not None:
            log.write(writer, tag, out, restarted, None if fk is None else (targets, fk(joints)))
        return out

    def _solve_chunk(
        self, targets: Tensor, defect: float, log: SolveLog | None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Solve ``targets: (b, 4, 4)``: joints, converged, residual, iterations, restarted."""
        problem = self._problem(targets)
        everyone = torch.arange(targets.shape[0], device=targets.device)

        def reached(x: Tensor, cost: Tensor, slack: float = 4.0) -> Tensor:
            residual = (2 * cost).sqrt()
            return self.reached(*problem.compared(x, everyone), residual, defect, slack)

        root_p = self._root_p()
        scale = (root_p.square() * (1 + frame_to_vector(targets).square())).sum(-1)
        lower, upper = self._bounds()
        result, restarted = multistart(
            problem.residual,
            problem.starts,
            self.starts,
            lambda r: reached(r.x, r.cost, slack=2.0),
            lower,
            upper,
            cost_tolerance=rounding_floor(scale),
            callback=None if log is None else log.new_chunk(targets.shape[0], reached),
            max_iterations=self.max_iterations,
            **default_tolerances(targets.dtype),
        )
        converged = reached(result.x, result.cost)
        residual = (2 * result.cost).sqrt()
        return result.x, converged, residual, result.iterations, restarted


def _orthonormality_defect(psom: PSOM) -> float:
    """Largest ``|[y z]^T [y z] - I|`` of the interpolated rotation columns at the centres of
    the grid cells (at most 16 per axis)."""
    centres = []
    for a in psom.nodes:
        mid = (a[1:] + a[:-1]) / 2
        centres.append(mid[torch.linspace(0, mid.shape[0] - 1, min(mid.shape[0], 16)).long()])
    s = grid_points(centres).reshape(-1, psom.dim)
    columns = psom(s)[:, 3:9].unflatten(-1, (2, 3))  # (N, 2, 3): y and z
    eye = torch.eye(2, dtype=columns.dtype, device=columns.device)
    return float((columns @ columns.mT - eye).abs().amax())


def _checksum(psoms: list[dict[str, Any]], settings: dict[str, Any]) -> str:
    """SHA-256 of a saved model's tensors (dtype, shape and bytes), LPSOM sizes and settings."""
    digest = hashlib.sha256()
    for p in psoms:
        for t in [*p["nodes"], p["weights"]]:
            digest.update(f"{t.dtype}{tuple(t.shape)}".encode())
            digest.update(t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
        digest.update(repr(p["local"]).encode())
    digest.update(repr(sorted(settings.items())).encode())
    return digest.hexdigest()


def _check_measurements(
    joints: object, frames: dict[str, object]
) -> tuple[Tensor, dict[str, Tensor]]:
    joints = check_tensor("joints", joints, (None, None))
    M = joints.shape[0]
    checked = {}
    for name, T in frames.items():
        if isinstance(T, Tensor) and T.ndim == 3 and T.shape[0] != M:
            raise ValueError(
                f"{name}: expected one frame per row of joints ({M}), got {T.shape[0]}"
            )
        checked[name] = check_frames(name, T, M)
        check_like(name, checked[name], joints, "joints")
    return joints, checked


def _data_vectors(
    index: Tensor,
    nodes: list[Tensor],
    poses: Tensor,
    joint_numbers: list[int],
    what: str,
) -> Tensor:
    """The PSOM weights ``(q_1, ..., q_m, 9 + m)``: pose vectors averaged per node, then the
    node's joint values."""
    pose = grid_mean(index, nodes, frame_to_vector(poses), joint_numbers, what)
    return torch.cat([pose, grid_points(nodes)], -1)


def _check_psom(name: str, psom: object) -> PSOM:
    if not isinstance(psom, PSOM):
        raise TypeError(f"{name}: expected a PSOM, got {type(psom).__name__}")
    if psom.out_features != POSE_DIM + psom.dim:
        raise ValueError(
            f"{name}: expected reference vectors of {POSE_DIM + psom.dim} components (a pose "
            f"vector, then the {psom.dim} joints), got {psom.out_features}"
        )
    return psom


class ClassicIK(_LearnedIK):
    """Algorithm 1: one PSOM over all ``n`` joints, data vectors ``(pose of F, joints)``.

    Args:
        psom: a PSOM over the ``n`` joints with reference vectors ``(q_1, ..., q_n, 9 + n)``.
        settings: see :class:`Settings`.

    Build from measurements with :meth:`fit`.
    """

    def __init__(self, psom: PSOM, **settings: Unpack[Settings]) -> None:
        super().__init__(**settings)
        self.psom = _check_psom("psom", psom)

    @property
    def psoms(self) -> tuple[PSOM, ...]:
        return (self.psom,)

    @classmethod
    def fit(
        cls,
        joints: Tensor,
        end_poses: Tensor,
        local: int | None = None,
        *,
        tolerance: float = 1e-6,
        **settings: Unpack[Settings],
    ) -> ClassicIK:
        """Learn from movements on a full grid of the ``n`` joints.

        Args:
            joints: ``(M, n)`` the joint values of the movements, rows in any order.
            end_poses: ``(M, 4, 4)`` the measured end-effector frames ``F``.
            local: ``None`` for a whole-grid PSOM, ``n'`` for an LPSOM (the paper: 4).
            tolerance: joint values closer than this (radians) are one grid node.
            settings: see :class:`Settings`.

        Raises:
            ValueError: the rows do not form a full grid (naming the joint and values at
                fault), or bad shapes and frames.
        """
        joints, frames = _check_measurements(joints, {"end_poses": end_poses})
        nodes, index = find_nodes(joints, tolerance)
        numbers = list(range(1, joints.shape[1] + 1))
        weights = _data_vectors(index, nodes, frames["end_poses"], numbers, "the joint grid")
        return cls(PSOM(nodes, weights, local), **settings)

    def _problem(self, targets: Tensor) -> _Problem:
        psom, n = self.psom, self.dof
        W = self._pose_weights(psom)
        root_p = self._root_p()
        goal = frame_to_vector(targets)  # (b, 9)

        def residual(x: Tensor, rows: Tensor) -> tuple[Tensor, Tensor]:
            T = psom._evaluate(x, jacobian=True, weights=W)  # (r, 1 + n, 9)
            return root_p * (T[:, 0] - goal[rows]), root_p[:, None] * T[:, 1:].mT

        def compared(x: Tensor, rows: Tensor) -> tuple[Tensor, Tensor]:
            return psom._evaluate(x, jacobian=False, weights=W)[:, 0], goal[rows]

        p = torch.cat([root_p.square(), root_p.new_zeros(n)])
        query = torch.cat([goal, goal.new_zeros(goal.shape[0], n)], -1)

        def starts(rows: Tensor, count: int) -> Tensor:
            return psom.node_coordinates(psom._nearest_nodes(query[rows], p, count)[0])

        return _Problem(residual, starts, compared)


class CompositeIK(_LearnedIK):
    """Algorithm 2: the arm cut at link ``k`` into virtual robots A and B, one PSOM each.

    Args:
        psom_a: NA over joints ``1..k``, reference vectors ``(..., 9 + k)``: pose of ``F_I``,
            then the joints.
        psom_b: NB over joints ``k+1..n``, reference vectors ``(..., 9 + n - k)``: pose of
            ``F^-1 F_I``, then the joints.
        settings: see :class:`Settings`.

    Build from measurements with :meth:`fit`.
    """

    def __init__(self, psom_a: PSOM, psom_b: PSOM, **settings: Unpack[Settings]) -> None:
        super().__init__(**settings)
        self.psom_a = _check_psom("psom_a", psom_a)
        self.psom_b = _check_psom("psom_b", psom_b)
        check_like("psom_b.weights", psom_b.weights, psom_a.weights, "psom_a.weights")

    @property
    def psoms(self) -> tuple[PSOM, ...]:
        return (self.psom_a, self.psom_b)

    @property
    def k(self) -> int:
        """The number of joints of virtual robot A."""
        return self.psom_a.dim

    @classmethod
    def fit(
        cls,
        joints: Tensor,
        end_poses: Tensor,
        mid_poses: Tensor,
        k: int,
        local: int | None = None,
        *,
        tolerance: float = 1e-6,
        **settings: Unpack[Settings],
    ) -> CompositeIK:
        """Learn both virtual robots from movements of the real arm.

        Args:
            joints: ``(M, n)`` joint values of the movements, rows in any order; joints
                ``1..k`` must run through a full grid and so must joints ``k+1..n``
                (:func:`torch_psom.plan.paired_grid` plans the fewest such movements).
                Repeated nodes are averaged.
            end_poses: ``(M, 4, 4)`` the measured end-effector frames ``F``.
            mid_poses: ``(M, 4, 4)`` the measured frames ``F_I`` of the point ``I`` on link
                ``k``.
            k: the link cut, ``1 <= k <= n - 1``.
            local: ``None`` for whole-grid PSOMs, ``n'`` for LPSOMs (the paper: 4).
            tolerance: joint values closer than this (radians) are one grid node.
            settings: see :class:`Settings`.

        Raises:
            ValueError: either half of the joints does not form a full grid (naming the joint
                and values at fault), ``k`` out of range, or bad shapes and frames.
        """
        joints, frames = _check_measurements(
            joints, {"end_poses": end_poses, "mid_poses": mid_poses}
        )
        n = joints.shape[1]
        check_positive_int("k", k)
        if not 1 <= k <= n - 1:
            raise ValueError(f"k: expected 1 <= k <= {n - 1} for {n} joints, got {k}")
        nodes, index = find_nodes(joints, tolerance)
        F, F_I = frames["end_poses"], frames["mid_poses"]
        numbers = list(range(1, n + 1))
        weights_a = _data_vectors(index[:, :k], nodes[:k], F_I, numbers[:k], "robot A's grid")
        weights_b = _data_vectors(
            index[:, k:], nodes[k:], invert_frames(F) @ F_I, numbers[k:], "robot B's grid"
        )
        return cls(PSOM(nodes[:k], weights_a, local), PSOM(nodes[k:], weights_b, local), **settings)

    def _problem(self, targets: Tensor) -> _Problem:
        psom_a, psom_b, k = self.psom_a, self.psom_b, self.k
        W_a, W_b = self._pose_weights(psom_a), self._pose_weights(psom_b)
        root_p = self._root_p()

        def residual(x: Tensor, rows: Tensor) -> tuple[Tensor, Tensor]:
            A = psom_a._evaluate(x[:, :k], jacobian=True, weights=W_a)  # (r, 1 + k, 9)
            B = psom_b._evaluate(x[:, k:], jacobian=True, weights=W_b)  # (r, 1 + n - k, 9)
            T = targets[rows]
            moved = transform_vectors(T, B[:, 0])  # NB'(mu)
            moved_jacobian = transform_vectors(T[:, None], B[:, 1:], translate=False)
            J = torch.cat([A[:, 1:], -moved_jacobian], 1).mT  # (r, 9, n)
            return root_p * (A[:, 0] - moved), root_p[:, None] * J

        def compared(x: Tensor, rows: Tensor) -> tuple[Tensor, Tensor]:
            A = psom_a._evaluate(x[:, :k], jacobian=False, weights=W_a)[:, 0]
            B = psom_b._evaluate(x[:, k:], jacobian=False, weights=W_b)[:, 0]
            return A, transform_vectors(targets[rows], B)

        # The search weighs position like the cost: scale positions, and the targets' shifts.
        # It scores in float32 (a third faster: it is memory-bound); its start pairs match
        # float64's for all 10^4 PUMA targets tried, and the solve refines in the model's dtype.
        search = torch.float32 if W_a.dtype == torch.float64 else W_a.dtype
        scale = root_p[:3]
        index = PairIndex.of_grids(
            _scale_positions(W_a, scale).to(search), _scale_positions(W_b, scale).to(search)
        )
        scaled_targets = targets.to(dtype=search, copy=True)
        scaled_targets[:, :3, 3] *= scale.to(search)

        def starts(rows: Tensor, count: int) -> Tensor:
            ia, ib, _ = index.search(scaled_targets[rows], count)
            return torch.cat([psom_a.node_coordinates(ia), psom_b.node_coordinates(ib)], -1)

        return _Problem(residual, starts, compared)


def _scale_positions(vectors: Tensor, scale: Tensor) -> Tensor:
    out = vectors.clone()
    out[..., :3] *= scale
    return out
