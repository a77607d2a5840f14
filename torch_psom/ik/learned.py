"""What :class:`~torch_psom.ik.models.ClassicIK` and :class:`~torch_psom.ik.models.CompositeIK`
share: a module of PSOMs with settings, fit reports and factors, and the public methods that
solve, compile, measure, update and save it. The work is done in :mod:`torch_psom.ik`'s other
modules: ``requests`` (a solve's arguments), ``relation``, ``criteria``, ``starts``, ``driver``,
``compiled``, ``context``, ``fitting`` (the movements' checks), ``updates`` and ``saved``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn
from typing_extensions import Self, Unpack

from torch_psom import io
from torch_psom._batch import flatten_batch, unflatten_batch
from torch_psom._checks import (
    check_device_available,
    check_frames,
    check_inside,
    check_joint_ranges,
    check_joint_types,
    check_like,
    check_positive_int,
    check_tensor,
)
from torch_psom.fit import FitReport
from torch_psom.ik import saved
from torch_psom.ik.chain import LatentChain
from torch_psom.ik.compiled import ITERATIONS, CompiledSolve, compiled_solve
from torch_psom.ik.context import ContextSetups, check_context, check_contexts
from torch_psom.ik.criteria import reach_defect
from torch_psom.ik.driver import Setup, check_joints, solve_batch
from torch_psom.ik.fitting import (
    ModelParts,
    Update,
    check_factors,
    checked_movements,
    validated,
)
from torch_psom.ik.path import PathResult, solve_path
from torch_psom.ik.relation import Relation, build
from torch_psom.ik.requests import Request, solve_request
from torch_psom.ik.results import IKResult, Validation
from torch_psom.ik.sessions import check_sessions, session_frames
from torch_psom.ik.settings import Settings, check_settings, default_starts
from torch_psom.ik.updates import check_update, updated
from torch_psom.logs import SolveLog, write_solve
from torch_psom.psom import PSOM


class LearnedIK(nn.Module):
    """What both algorithms share: the PSOMs of the virtual robots, settings, the fit's
    reports and factors, chunked multistart solving, validation, online updates, saving.

    Args:
        psoms: the PSOMs in joint order; in a :class:`~torch_psom.ik.models.CompositeIK` the
            last one is on the right-hand side of the relation (moved by the target).
        reports: the fit's :class:`~torch_psom.fit.FitReport` per PSOM, or None.
        factors: the fit's triangular factor per PSOM (for :meth:`update`), or None.
        joint_types: ``"revolute"`` or ``"prismatic"`` per joint (all revolute if None).
        contexts: ``p``, how many of every PSOM's last axes are context inputs (payload,
            temperature, ...) rather than joints; they share one domain across the PSOMs.
        chain: for a model learned from the end frame alone, the chain learned
            (:class:`~torch_psom.ik.chain.LatentChain`), which its PSOMs were fitted to and
            :meth:`update` refits.
        settings: see :class:`~torch_psom.ik.settings.Settings`.
    """

    right = False  # whether the last PSOM is on the right of the relation (CompositeIK)

    def __init__(
        self,
        psoms: Sequence[PSOM],
        *,
        reports: Sequence[FitReport] | None = None,
        factors: Sequence[Tensor] | None = None,
        joint_types: Sequence[str] | None = None,
        contexts: int = 0,
        chain: LatentChain | None = None,
        **settings: Unpack[Settings],
    ) -> None:
        super().__init__()
        self._take_settings(check_settings(settings))
        self.parts = nn.ModuleList(psoms)
        ref = psoms[0].weights
        if reports is not None and len(reports) != len(psoms):
            raise ValueError(f"reports: expected one per PSOM ({len(psoms)}), got {len(reports)}")
        for j, f in enumerate(check_factors(psoms, factors)):
            self.register_buffer(f"factor_{j}", f.detach().clone().to(ref))
        self.reports = list(reports) if reports is not None else []
        self.contexts = check_contexts(psoms, contexts)
        self.joint_types = check_joint_types(joint_types, sum(p.dim - contexts for p in psoms))
        self.chain = chain
        self._cache: dict[str, tuple[tuple[object, ...], Any]] = {}
        self._compiled: CompiledSolve | None = None

    @classmethod
    def from_psoms(cls, psoms: list[PSOM], **options: Any) -> Self:
        """The model of these PSOMs in joint order, with the constructor's keyword
        ``options`` (each class takes its PSOMs its own way)."""
        raise NotImplementedError

    @classmethod
    def from_parts(cls, parts: ModelParts) -> Self:
        """The model a fit's parts make (:class:`~torch_psom.ik.fitting.ModelParts`)."""
        return cls.from_psoms(parts.psoms, **parts.options())

    def to(self, *args: Any, **kwargs: Any) -> Self:
        """``nn.Module.to``; a device this machine lacks is a clear ``ValueError``."""
        for value in (*args, kwargs.get("device")):
            if isinstance(value, (str, torch.device)):
                check_device_available("device", value)
        return super().to(*args, **kwargs)

    # ------------------------------------------------------------------ what it holds
    @property
    def psoms(self) -> tuple[PSOM, ...]:
        """The PSOMs of the model, in joint order."""
        return tuple(self.parts)  # type: ignore[arg-type]

    @property
    def factors(self) -> list[Tensor]:
        """The fit's triangular factor per PSOM (``(0, 0)`` where it keeps none)."""
        return [getattr(self, f"factor_{j}") for j in range(len(self.parts))]

    @property
    def dof(self) -> int:
        """``n``, the number of joints."""
        return len(self.joint_types)

    @property
    def context_ranges(self) -> Tensor:
        """``(p, 2)`` the learned range of each context input (``(0, 2)`` without context)."""
        return self._context_ranges().clone()  # the caller's copy is its own

    def _context_ranges(self) -> Tensor:
        """:attr:`context_ranges`, kept for the solves' checks."""
        first = self.psoms[0]
        return self._cached(
            "context_ranges", lambda: torch.stack(first.bounds(), -1)[first.dim - self.contexts :]
        )

    @property
    def joint_ranges(self) -> Tensor:
        """``(n, 2)`` the learned ranges (radians; metres for prismatic joints)."""
        relation = self.relation
        return torch.stack([relation.lower, relation.upper], -1)

    def _take_settings(self, checked: Settings) -> None:
        """Hold ``checked`` settings (:func:`~torch_psom.ik.settings.check_settings`'s)."""
        self.position_weight = checked["position_weight"]
        self._given_starts = checked["starts"]
        self.max_iterations = checked["max_iterations"]
        self._given_tolerance = checked["residual_tolerance"]

    def _settings(self) -> Settings:
        """The solve settings, as the constructor takes them."""
        return Settings(
            position_weight=self.position_weight, starts=self._given_starts,
            max_iterations=self.max_iterations, residual_tolerance=self._given_tolerance,
        )  # fmt: skip

    def _cached(self, name: str, compute: Callable[[], Any]) -> Any:
        """``compute()``, kept until a PSOM's buffers change (:attr:`PSOM.generation
        <torch_psom.psom.PSOM.generation>`: ``load_state_dict``, ``.to()``, :meth:`update`, an
        edit of its ``weights`` in place) or a setting does."""
        key = (tuple(p.generation for p in self.psoms), tuple(self._settings().values()))
        if name not in self._cache or self._cache[name][0] != key:
            self._cache[name] = (key, compute())
        return self._cache[name][1]

    @property
    def relation(self) -> Relation:
        """The relation the solve minimises (:class:`~torch_psom.ik.relation.Relation`)."""
        return self._cached(
            "relation",
            lambda: build(self.psoms, self.contexts, self.position_weight, self.right),
        )

    @property
    def starts(self) -> int:
        """The starting pairs a target may use (the ``starts`` setting, or where it is None
        :func:`~torch_psom.ik.settings.default_starts` of the learned ranges)."""
        if self._given_starts is None:
            return default_starts(self.joint_ranges, self.joint_types)
        return self._given_starts

    @starts.setter
    def starts(self, value: int | None) -> None:
        self._given_starts = None if value is None else check_positive_int("starts", value)

    def _solve_settings(self) -> Settings:
        """The settings a solve runs with: the starts resolved."""
        return Settings(**{**self._settings(), "starts": self.starts})

    def _setup(self) -> Setup:
        """What a solve of a model without context inputs reads of it."""
        return self._cached(
            "setup", lambda: Setup.of(self.relation, self.reports, self._solve_settings())
        )

    def _contexts(self) -> ContextSetups:
        """The solve setups at context values, kept for the values last asked."""
        return self._cached(
            "at",
            lambda: ContextSetups(self.psoms, self.reports, self._solve_settings(), self.right),
        )

    @property
    def sessions(self) -> tuple[int, ...]:
        """The labels of the sessions whose frames the model learned (``fit(...,
        sessions=)``; ``(0,)`` for a rigid chain fitted without), empty for other models."""
        labels = getattr(self.chain, "labels", None)
        return () if labels is None else tuple(int(v) for v in labels.tolist())

    @property
    def explained(self) -> bool:
        """Whether the fit's residuals are what the model can hold: False for a model kept with
        ``unexplained="keep"`` (its solves are then never ``converged``)."""
        return all(r.explained for r in self.reports)

    @property
    def residual_kept(self) -> bool:
        """Whether the virtual robots are a residual model refitted to the log (``fit(...,
        residual="auto")``, kept where it beat the rigid chain on held-out movements): they
        then hold more than :attr:`chain`, and a rigid description of the chain is not the
        model that solves."""
        return any(r.residual_kept for r in self.reports)

    # ------------------------------------------------------------------ convergence
    def reach_defect(self) -> float:
        """How far the model's reach may differ from the arm's
        (:func:`~torch_psom.ik.criteria.reach_defect`)."""
        return float(self._cached("defect", lambda: reach_defect(self.psoms, self.reports)))

    # ------------------------------------------------------------------ solving
    def solve(
        self,
        targets: Tensor,
        writer: Any = None,
        *,
        initial: Tensor | None = None,
        posture: Tensor | None = None,
        posture_weight: float = 1e-3,
        context: float | Tensor | None = None,
        session: int | None = None,
        fk: Callable[[Tensor], Tensor] | None = None,
        tag: str = "solve",
        global_step: int = 0,
        trace: bool = False,
    ) -> IKResult:
        """Joint values that reach each target frame.

        After :meth:`compile_solver`, a batch of up to its ``max_batch`` targets without
        ``trace`` (nor tensors that ask for gradients) starts in the compiled graph; the
        answers are the eager solve's.

        Args:
            targets: ``(..., 4, 4)`` desired end-effector frames (one ``(4, 4)`` frame is a
                batch of one), in the model's dtype and device.
            writer, fk, tag, global_step, trace: TensorBoard logging
                (:func:`~torch_psom.logs.write_solve`): a ``SummaryWriter`` (or anything with
                its ``add_scalar``/``add_histogram``), the true forward kinematics ``joints (B,
                n) -> (B, 4, 4)`` for errors against the arm, the series' prefix, the step
                they are logged at, and whether to log every iteration of the first start.
            initial: ``(..., n)`` joints to start from (a controller's previous solution), or
                ``(n,)`` for every target: no start search; further starts only where the
                target is not reached from it.
                Unless ``posture`` is given, the solution nearest ``initial`` is sought (for an
                arm of more than 6 joints, with ``initial`` as the posture); without
                ``initial``, a ``posture`` is where the solve starts.
            posture: ``(..., n)`` (or ``(n,)`` for all) preferred joints: of the solutions (a
                redundant arm has a family of them), one near this posture. A weighted
                regulariser: the solve first minimises ``||r||^2 + posture_weight ||theta -
                posture||^2``, then takes the regulariser away and converges from there, so
                the target is reached (the second solve stops once the residual is what the
                model explains), near the regularised optimum. The default weight (1e-3) leaves
                that optimum close to the target; a much larger one pulls it toward the posture
                but far from the target, and the second solve can land on another solution.
                A path: :meth:`solve_path`.
            posture_weight: the regulariser's weight, per squared radian (metre for prismatic
                joints) against the squared pose residual.
            context: for a model learned with context inputs (``fit(..., context=)``): their
                values at each target, ``(p,)`` for all (a number for one input), ``(...)``
                (one input) or ``(..., p)``; inside the learned ranges (:attr:`context_ranges`),
                never extrapolated. Targets that share a value are solved in one batch; each
                distinct value costs its own start search's set-up (about 15 ms on a 2-core
                CPU): round the values to the resolution that matters.
            session: the label of the session (``fit(..., sessions=)``) whose frames the
                targets are in (its tracker's placement, its tool); None: the first session's.
                ``position_mm`` and ``orientation_deg`` are then in those frames too.

        Returns:
            :class:`~torch_psom.ik.results.IKResult`. A target out of reach gets the closest
            solution found, with ``converged=False`` (and status ``BEYOND_COVER`` where it is
            far from every pair of stored poses); it is never an exception. A model whose fit
            said it is not the arm (kept, :attr:`explained` False) converges on no target.
        """
        asked = solve_request(
            targets, initial, posture, posture_weight, context, session,
            ref=self.psoms[0].weights, n=self.dof, context_ranges=self._context_ranges(),
            chain=self.chain,
        )  # fmt: skip
        log = SolveLog() if writer is not None and trace else None
        out = self._solve_flat(asked, log)
        if asked.placed is not None:
            reached = self.relation.end_frames(out.joints, asked.context)
            out = out.measured(asked.placed[0] @ reached @ asked.placed[1], asked.given)
        if not self.explained:
            out = out.unfit()
        if writer is not None:
            judged = None if fk is None else (asked.targets, fk(out.joints))
            write_solve(writer, tag, out, global_step, judged)
            if log is not None:
                log.write_trace(writer, tag)
        return out.reshaped(asked.batch)

    def solve_path(
        self,
        targets: Tensor,
        initial: Tensor,
        *,
        max_step: float = 0.2,
        context: float | Tensor | None = None,
    ) -> PathResult:
        """Solve a path ``targets (T, 4, 4)`` in order, each target from the last answer (the
        first from ``initial (n,)``, the arm's joints now), keeping the steps continuous: a
        step larger than ``max_step`` (radians; metres for prismatic joints) is followed
        through the poses between, each from the last (the arm's branch), halving a sub-step
        too large down to 1/16 of the way; a long continuous step is kept, and ``jumped``
        flags one whose sub-steps stay larger (the arm must move that far at once).

        Args:
            targets: ``(T, 4, 4)`` the path's end frames, in order.
            initial: ``(n,)`` the joints the path starts from.
            max_step: the largest joint change taken at once; a larger step is followed.
            context: as :meth:`solve` takes it for ``T`` targets (``(p,)``: one for all).

        Returns:
            :class:`~torch_psom.ik.path.PathResult`: each target's ``IKResult``, step, jump.
        """
        return solve_path(self.solve, self.forward_frames, targets, initial, max_step, context,
                          self.context_ranges, self.dof)  # fmt: skip

    def _solve_flat(self, asked: Request, log: SolveLog | None) -> IKResult:
        """Solve the checked request's targets ``(N, 4, 4)``: compiled where a graph takes
        them, else eager, one setup per context value."""
        flat, values, begin, weighted = asked.targets, asked.context, asked.begin, asked.weighted
        mode = (begin is not None, weighted is not None)
        if self._compiled is not None and self._compiled.failed:
            self._compiled = None  # compiling failed (warned): eager from now on
        compiled = self._compiled
        if (
            compiled is not None
            and log is None
            and compiled.takes(len(flat), mode, flat, *asked.joints.values())
        ):
            out = compiled.solve(
                self._setup(), flat, begin, weighted,
                lambda: check_joints(asked.joints, self.joint_ranges),
            )  # fmt: skip
            if out is not None:
                return out
        check_frames("targets", flat)
        if asked.joints:
            check_joints(asked.joints, self.joint_ranges)
        if values is None:
            groups = [(self._setup(), torch.arange(flat.shape[0], device=flat.device))]
        else:  # one setup per context value, the context fixed
            groups = self._contexts().groups(values)
        steps = None if compiled is None or compiled.failed else compiled.steps
        return solve_batch(groups, flat, log, begin, weighted, steps)

    def compile_solver(
        self,
        max_batch: int = 1,
        iterations: int = ITERATIONS,
        posture: bool | None = None,
        keep_slower: bool = False,
        steps: bool | None = None,
    ) -> Self:
        """Solve batches of up to ``max_batch`` targets through one graph compiled by inductor
        (:mod:`torch_psom.ik.compiled`: traced once per batch size, then called without
        ``torch.compile``'s per-call guards): a controller's latency path. The
        target checks (the frames; ``initial`` and ``posture`` finite and in the learned
        ranges), the first start's ``iterations`` solver iterations and the verdict run in
        compiled code, with one host sync (a warm PUMA solve needs 3-5 iterations, a cold one
        4-9); the targets not reached by then go on to the eager multistart, so the joints and
        flags are the eager solve's whatever the count (the joints to rounding: 1e-14 rad on
        the PUMA, up to 1e-10 rad at the nonzero-residual minimum of a noisy fit and 1e-9 rad
        along a 7-joint arm's self-motion, the end pose within 1e-11 mm). A cold solve's start
        search stays eager. With a ``posture`` (and for the warm starts of an arm of more than 6
        joints, which seek the solution nearest ``initial``) the first start's two solves are a
        graph of their own, compiled by this call if ``posture`` (None: for arms of more than
        6 joints), else at the first posture solve. Traced solves, larger batches and solves
        whose targets, start or posture ask for gradients run the eager solve; models with
        context inputs solve eagerly throughout.

        ``steps`` (None: True where the model has no context inputs) also compiles the
        solver's iteration for every solve, any batch, first starts and further ones alike
        (:class:`~torch_psom.ik.compiled.Steps`): a Levenberg-Marquardt step of a few targets
        costs ~1.2 ms eagerly on a 2-core CPU, ~0.4 ms compiled, and a batch's solve lasts as
        long as its longest chains of such steps (1000 random targets over the datasheet
        ranges: 1.3-1.4x the eager throughput measured on the repository's arms). Two graphs
        (one row; two or more), compiled by this call (40-60 s the first time, ~14 s from
        torch's compile cache); working sets larger than a PSOM evaluates in one product step
        eagerly. The answers are the eager solve's to rounding, but a chaotic trajectory can
        end on another solution (0-4 of 1000 targets of a 7-joint arm, all converged).

        Compiles now, for batch sizes 1, 2, 4, ... up to ``max_batch`` (others are padded to
        the next): 25-50 s per size on a 2-core CPU the first time (4-5 min for a 7-joint arm,
        with its posture graph), seconds once torch's compile cache on disk holds it. The
        model's tensors are the graph's inputs: :meth:`update` and ``load_state_dict`` need no
        new graph; ``.to()`` another dtype or device, or a changed setting, compiles one at
        the next small solve. If compilation fails (no C++ compiler, a backend without
        support), a ``RuntimeWarning`` says so and the model solves eagerly. ``max_batch=0,
        steps=False`` turns it off. It is a property of this object, not saved with the model.
        Then it times batch-1 solves of 8 targets compiled and eager, per mode: where the
        compiled ones are not faster on this model and machine, a ``RuntimeWarning`` gives both
        times and those solves stay eager (``keep_slower=True`` skips the timing and keeps the
        graphs).

        Returns:
            ``self``.
        """
        self._compiled = compiled_solve(max_batch, iterations, posture, steps, self.contexts)
        if self._compiled is not None:
            self._compiled.warm_up(
                self.solve, self.forward_frames, self._setup().relation, self.joint_ranges,
                self.dof > 6 if posture is None else posture, keep_slower,
            )  # fmt: skip
            if self._compiled.failed:  # warned
                self._compiled = None
        return self

    # ------------------------------------------------------------------ measuring
    def forward_frames(self, joints: Tensor, context: float | Tensor | None = None) -> Tensor:
        """The learned forward kinematics: the model's end frame at ``joints: (..., n)`` (and
        ``context``, as :meth:`solve` takes it): ``(..., 4, 4)`` (rotations orthonormalised
        from the pose vectors). Joints and context outside the learned ranges are refused,
        not extrapolated."""
        check_tensor("joints", joints, ("...", self.dof))
        check_like("joints", joints, self.psoms[0].weights, "the model's buffers")
        flat, batch = flatten_batch(joints, 1)
        check_inside("joints", flat, self.joint_ranges, "joint")
        values = check_context(context, batch, self.context_ranges, self.psoms[0].weights)
        return unflatten_batch(self.relation.end_frames(flat, values), batch)

    def validate(
        self,
        joints: Tensor,
        end_poses: Tensor,
        mid_poses: Tensor | None = None,
        *,
        context: float | Tensor | None = None,
        sessions: object = None,
    ) -> Validation:
        """How far the learned model is from the arm, on held-out movements: any joint values
        inside the learned ranges (hold out some of a log, or move the arm to random poses).
        On a coarse model of the PUMA (64 movements, enlarged workspace) its mean from 300
        random movements is within a factor 1.5 of the true mean IK error: it answers what
        ``converged`` cannot, how good the model is.

        Args:
            joints: ``(M, n)`` joint values of the movements.
            end_poses: ``(M, 4, 4)`` the measured end-effector frames ``F``.
            mid_poses: ``(M, 4, 4)`` (one cut) or ``(M, c, 4, 4)`` the measured ``F_I``: also
                judge each virtual robot against its measured output.
            context: the context inputs of each movement (as :meth:`solve` takes them), for a
                model learned with them.
            sessions: the session of each movement (``(M,)`` labels, or one for all, as
                ``fit(..., sessions=)`` named them): the model's frames measured in it.

        Returns:
            :class:`~torch_psom.ik.results.Validation`: per movement ``position_mm (M,)`` and
            ``orientation_deg (M,)`` of the model's end frame against ``F``, and their
            statistics. Movements outside the learned ranges are not judged (NaN), named in
            ``outside`` and a warning.
        """
        movements = self._movements(joints, end_poses, mid_poses, context, inside=False)
        placed = session_frames(self.chain, sessions, movements[0].shape[0], movements[1])
        ranges = (self.joint_ranges, self.context_ranges)
        return validated(self.relation, self.right, *movements, *ranges, placed)

    # ------------------------------------------------------------------ online updates
    def update(
        self,
        joints: Tensor,
        end_poses: Tensor,
        mid_poses: Tensor | None = None,
        *,
        context: float | Tensor | None = None,
        forget: float = 1.0,
        ranges: Tensor | Sequence[Sequence[float]] | None = None,
        sessions: object = None,
    ) -> Self:
        """Fold new movements into the fitted model, in place (recursive least squares).

        With ``forget=1.0`` a fit followed by an update is one fit on the union (the same
        basis; to rounding); ``forget < 1`` scales the old information down first, so a model
        follows an arm that drifts; ``forget=0.0`` keeps only the new movements. A model learned
        from the end frame alone refits its chain (the union's fit to first order in the
        change), then its virtual robots. The new state is computed whole first
        (:mod:`~torch_psom.ik.updates`): an update that raises leaves the model as it was.

        Args:
            joints: ``(M, n)`` joint values, inside the learned ranges.
            end_poses: ``(M, 4, 4)`` measured ``F``.
            mid_poses: ``(M, 4, 4)`` or ``(M, c, 4, 4)`` measured ``F_I`` (a CompositeIK
                fitted with them).
            context: the movements' context inputs (as :meth:`validate` takes them), inside
                the learned ranges, for a model learned with them.
            forget: in ``[0, 1]``.
            ranges: ``(n, 2)`` new learned ranges (the movements inside them), for a rigid
                chain learned from end frames, which holds beyond them: new virtual robots.
            sessions: ``(M,)`` the movements' session labels, for a rigid chain learned from
                end frames (as ``fit`` takes them; a new label adds a session, its frames
                learned); None: the first session's.

        Raises:
            ValueError: a model without factors (more than :data:`~torch_psom.fit.MAX_FACTOR`
                functions, or built by hand), a model whose residual was kept
                (:attr:`residual_kept`: refit it on the whole log), joints outside the ranges,
                bad shapes and frames.
        """
        forget = check_update(forget, self.residual_kept)
        ref = self.psoms[0].weights
        table = None if ranges is None else check_joint_ranges(
            torch.as_tensor(ranges, dtype=ref.dtype, device=ref.device), self.dof, "ranges"
        )  # fmt: skip
        joints, F, F_I, values = self._movements(joints, end_poses, mid_poses, context, table)
        update = updated(
            self.psoms, self.factors, self.reports, self.chain, contexts=self.contexts,
            position_weight=self.position_weight, right=self.right,
            joint_types=self.joint_types, joints=joints, F=F, F_I=F_I, context=values,
            forget=forget, ranges=table,
            sessions=None if sessions is None else check_sessions(sessions, len(F), F.device),
        )  # fmt: skip
        self._take(update)
        return self

    def _movements(
        self,
        joints: Tensor,
        end_poses: Tensor,
        mid_poses: Tensor | None,
        context: float | Tensor | None,
        ranges: Tensor | None = None,
        inside: bool = True,
    ) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
        """:func:`~torch_psom.ik.fitting.checked_movements` of this model (its joints inside
        ``ranges``, the learned ones if None)."""
        return checked_movements(
            joints, end_poses, mid_poses, context, ref=self.psoms[0].weights,
            ranges=self.joint_ranges if ranges is None else ranges,
            context_ranges=self.context_ranges, cuts=len(self.psoms) - 1 if self.right else 0,
            latent=self.chain is not None, inside=inside,
        )  # fmt: skip

    def _take(self, update: Update) -> None:
        """Assign an update's new state, computed whole before (nothing here can fail)."""
        if update.psoms is not None:  # new ranges: new virtual robots
            self.parts = nn.ModuleList(update.psoms)
            self._cache.clear()
        for j, (psom, weights) in enumerate(zip(self.psoms, update.weights, strict=True)):
            psom.assign(weights)
            setattr(self, f"factor_{j}", update.factors[j])
        self.reports = list(update.reports)
        self.chain = update.chain

    # ------------------------------------------------------------------ state and files
    def get_extra_state(self) -> dict[str, Any]:
        """The settings, joint types and fit reports, carried by ``state_dict()``."""
        return saved.extra_state(self._settings(), self.joint_types, self.contexts, self.reports)

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`get_extra_state` returned."""
        if int(state.get("contexts", 0)) != self.contexts:
            raise ValueError(
                f"state_dict: holds a model of {state.get('contexts', 0)} context input(s), this "
                f"one has {self.contexts}"
            )
        self._take_settings(saved.settings_of(state))
        self.joint_types = list(state.get("joint_types", self.joint_types))
        self.reports = [FitReport.from_dict(r) for r in state.get("reports", [])]

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
        # Factors are as large as their PSOM's basis allows: take the saved size, in this
        # model's dtype and on its device (the file's are the file's).
        for j, factor in enumerate(self.factors):
            key = f"{prefix}factor_{j}"
            if key in state_dict:
                setattr(self, f"factor_{j}", factor.new_empty(state_dict[key].shape))
        super()._load_from_state_dict(state_dict, prefix, *args)

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the model to ``path`` (:mod:`torch_psom.io`, format version 6): per PSOM its
        bases, reference vectors, fit report and factor, and the joint types, the number of
        context inputs, the settings and the chain of a model learned from the end frame
        alone, as plain tensors and numbers that
        ``torch.load(weights_only=True)`` reads. A crash mid-save leaves any previous model
        there intact."""
        state = saved.body(self.psoms, self.factors, self.get_extra_state(), self.chain)
        return io.write(path, type(self).__name__, state)

    @classmethod
    def load(cls, path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> Self:
        """A model written by :meth:`save` (format version 1 to 6), onto ``map_location``;
        its solutions are bit-identical to the saved model's.

        Raises:
            ValueError: the file is missing, truncated or corrupted, is not a torch-psom model,
                holds another kind of model (a ClassicIK file given to ``CompositeIK.load``),
                or was written by a newer version of the format.
        """
        version, body = io.read(path, cls.__name__, "cpu")
        try:
            model = cls.from_parts(saved.parse(version, body))
        except (KeyError, TypeError, ValueError, AttributeError) as error:
            raise ValueError(f"path: {str(path)!r} holds an inconsistent model: {error}") from None
        return model.to(map_location)
