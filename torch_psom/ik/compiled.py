"""The compiled small-batch solve (:meth:`~torch_psom.ik.learned.LearnedIK.compile_solver`): a
controller's latency path.

Per solve, the target checks, the first start's solver iterations at a fixed count
(:func:`~torch_psom.solve.fixed_iterations`: an iteration leaves a stopped target as it is) and
the verdict run in one compiled graph (:class:`Traced`), then one host sync; the targets it leaves
unsettled go on to the eager multistart (:func:`~torch_psom.ik.driver.solve_chunk`). The
model's tensors (:class:`~torch_psom.ik.relation.Relation`, the reach defect) are inputs of the
graph, so an updated model runs in the same graph. Batches are padded to a power of two so that
few graphs serve every size.

Every solve, any batch, can also run the solver's iteration compiled (:class:`Steps`): the eager
solve's code path, each Levenberg-Marquardt step one graph call.
"""

from __future__ import annotations

import inspect
import math
import statistics
import threading
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import torch
from torch import Tensor
from torch.fx.experimental.proxy_tensor import make_fx
from torch.utils._pytree import tree_flatten, tree_unflatten

from torch_psom._checks import (
    check_frames,
    check_positive_int,
    frame_faults,
    outside_entries,
    warn,
)
from torch_psom.ik.criteria import (
    COVER_SAFETY,
    Criteria,
    explained_cost,
    floors,
    slow_progress,
    verdict,
)
from torch_psom.ik.driver import (
    COLD_DAMPING,
    WARM_DAMPING,
    Posture,
    Setup,
    pose_residual,
    solve_chunk,
    toward,
)
from torch_psom.ik.relation import Relation
from torch_psom.ik.results import IKResult
from torch_psom.solve import (
    LMResult,
    Status,
    StepFn,
    default_tolerances,
    fixed_iterations,
    iterate,
    levenberg_marquardt,
)

# Iterations of the compiled solve's first start (a warm PUMA solve needs 3-5, a cold one 4-9).
ITERATIONS = 8

Graph = Callable[..., tuple[Tensor, ...]]
# A graph's compiler: (graph, example inputs) -> a callable of the same inputs.
Compiler = Callable[[torch.fx.GraphModule, list[Any]], Callable[..., Any]]
# A relation of one structure with other tensors in its place.
Rebuild = Callable[[list[Tensor]], Relation]
# A solve's mode: (warm-started, through the posture graph).
Mode = tuple[bool, bool]
MODE_NAMES = {
    (False, False): "cold",
    (True, False): "warm-started",
    (True, True): "posture (and redundant warm-started)",
}
# Targets and rounds of the timing that decides whether compiled solves pay off, per mode.
TIMED = 8
TIMED_ROUNDS = 3


def block(iterations: int, max_iterations: int, given: float | None, patient: bool) -> Graph:
    """The compiled solve's graph: ``(x0 (b, n), targets (b, 4, 4), scalars (2,) or (3,),
    reachable (b,), relation [, preferred joints (b, n)]) -> (x, the verdict's IKResult
    fields, iterations, restarted, settled, cost, grad_norm, solver status, flags)``, each
    ``(b, ...)`` but ``flags (3,)``. ``scalars``: the initial damping, the reach defect [, the
    root of the posture weight]; ``reachable``: the start lies in the cover (a cold solve
    beyond it is the eager solve's). ``flags``: all targets are frames
    :func:`~torch_psom._checks.check_frames` accepts; ``x0`` and the preferred joints are all
    finite and in the learned ranges (:func:`~torch_psom._checks.outside_entries`, as the
    eager solve judges a given start or posture); all are settled, as the eager first start
    leaves them (no further start). With a posture the first start is the eager solve's two
    (toward it, then without it): a graph of its own. ``patient``: the first start gives up
    on slow progress, as the eager one does (:attr:`~torch_psom.ik.driver.Setup.patient`)."""

    def graph(
        x0: Tensor,
        targets: Tensor,
        scalars: Tensor,
        reachable: Tensor,
        relation: Relation,
        preferred: Tensor | None = None,
    ) -> tuple[Tensor, ...]:
        b = x0.shape[0]
        damping, defect = scalars[0], scalars[1]
        floor, rounding = floors(targets, relation.root_p)
        ranges = torch.stack([relation.lower, relation.upper], -1)

        def within(joints: Tensor) -> Tensor:
            """``(b,)``: the rows of ``joints (b, n)`` finite and in the learned ranges."""
            return torch.isfinite(joints).all(-1) & ~outside_entries(joints, ranges).any(-1)

        sound = within(x0) if preferred is None else within(x0) & within(preferred)
        lower, upper = relation.lower.expand(b, -1), relation.upper.expand(b, -1)

        def residual(x: Tensor, index: Tensor) -> tuple[Tensor, Tensor]:
            return relation.residual(x, targets)

        def run(
            fn: Callable[[Tensor, Tensor], tuple[Tensor, Tensor]],
            start: Tensor,
            stop: Tensor,
            reduction_tolerance: float = 0.0,
            reduction_floor: float | Tensor = 0.0,
        ) -> LMResult:
            return fixed_iterations(
                fn, start, lower, upper, iterations=iterations, max_iterations=max_iterations,
                cost_tolerance=stop, rounding_cost=floor, initial_damping=damping,
                reduction_tolerance=reduction_tolerance, reduction_floor=reduction_floor,
                **default_tolerances(x0.dtype),
            )  # fmt: skip

        criteria = Criteria(defect, given)
        spent = torch.zeros(b, dtype=torch.long, device=x0.device)
        ready = torch.ones(b, dtype=torch.bool, device=x0.device)
        stop = floor
        if preferred is not None:  # as eager solves: toward the posture, then without it
            leaning = run(toward(residual, preferred, scalars[2]), x0, floor)
            x0, spent = leaning.x, leaning.iterations
            ready = leaning.status != int(Status.RUNNING)
            stop = explained_cost(relation, criteria, x0, targets, floor, rounding)
        # As the eager first start: given up on slow progress where further starts may follow
        # (``patient``), never toward a posture.
        if preferred is None and patient:
            state = run(residual, x0, stop, **slow_progress(defect, rounding))
        else:
            state = run(residual, x0, stop)
        # Still running (in either solve): the eager solve starts again; where the leaning
        # solve runs, the solve after it is one the eager solve never does.
        status = torch.where(ready, state.status, int(Status.RUNNING))
        spent = spent + torch.where(ready, state.iterations, 0)
        beyond = torch.zeros_like(state.cost, dtype=torch.bool)
        judged = verdict(relation, criteria, state.x, targets, status, beyond, rounding)
        # Settled as the eager solve would leave it: stopped, and reached as its restart
        # decision judges (so it would get no further start), with a margin for rounding: a
        # target at the threshold goes on to the eager solve, which decides; and in the cover.
        settled = (status != int(Status.RUNNING)) & judged.settled & reachable
        valid = ~frame_faults(targets).any
        flags = torch.stack([valid.all(), sound.all(), settled.all()])
        return (
            state.x, *judged[:-1], spent, beyond, settled, state.cost, state.grad_norm,
            status, flags,
        )  # fmt: skip

    return graph


def compile_graph(
    setup: Setup, iterations: int, device: torch.device, backend: Compiler | None = None
) -> Graph:
    """:func:`block` for ``setup``'s settings on ``device``, compiled per batch size and dtype
    (:class:`Traced`): by inductor, or by ``backend`` (of a ``torch.compile`` backend's
    signature, ``(graph, example inputs) -> callable``)."""
    graph = block(iterations, setup.max_iterations, setup.criteria.given, setup.patient)
    if backend is not None:
        return Traced(graph, backend)
    import torch._inductor  # here: importing inductor takes a second and a half

    options = _inductor_options(device, small=True)
    return Traced(graph, lambda gm, inputs: torch._inductor.compile(gm, inputs, options))


def compile_step(device: torch.device, backend: str | Compiler = "inductor") -> Callable[..., Any]:
    """``torch.compile`` of :func:`relation_step` on ``device``: one graph for every batch
    size from 2 (dynamic), one for a single row, per dtype, with their own recompile budget
    where torch has one (2.13). CPU kernels go through a C++ wrapper."""
    options: dict[str, Any] = {}
    if backend == "inductor":
        options["options"] = _inductor_options(device, small=False)
    if "isolate_recompiles" in inspect.signature(torch.compile).parameters:
        options.update(isolate_recompiles=True, recompile_limit=8)
    return torch.compile(relation_step, fullgraph=True, dynamic=True, backend=backend, **options)


def _inductor_options(device: torch.device, small: bool) -> dict[str, Any]:
    """Inductor's settings for a graph on ``device``: CPU kernels through a C++ wrapper, and
    inductor's ``decompose_mm_pass``, which makes the CPU's matrix products of one problem (a
    batch-1 graph's) fused arithmetic instead of library calls (a warm PUMA solve's graph:
    0.46 -> 0.43 ms; their rounding is then not the library's, as compiled answers are the
    eager ones' to rounding). In a graph of ``small`` batches every concatenation (the poses'
    and Jacobians' ``cat``/``stack``) is written by the kernels that read it
    (``force_pointwise_cat``, where this torch has it) instead of into a buffer through views
    the wrapper makes per call (that graph: 0.38 -> 0.31 ms); a graph of any batch keeps the
    buffers (each reader recomputed them: 1000 targets of the iiwa and the Panda solved
    through compiled steps fell below their eager solves, 3,717 and 2,526 against 4,002 and
    2,974 /s in one run)."""
    options: dict[str, Any] = {
        "cpp_wrapper": device.type == "cpu",
        "post_grad_fusion_options": _decompose_mm(),
    }
    if small and _has_inductor_option("force_pointwise_cat"):
        options["force_pointwise_cat"] = True
    return options


class Traced:
    """A graph function ``fn(x0, targets, scalars, reachable, relation[, preferred])`` (see
    :func:`block`) compiled once per signature of its inputs (the batch size and dtype, the
    scalars' count, whether a posture is given, and the relation's structure: its tensors'
    shapes, strides, dtypes and devices, its other fields; one ``Traced`` serves one device)
    and then called without ``torch.compile``'s layers: ``make_fx`` traces ``fn`` on fake
    tensors into one graph of the inputs' tensors, which ``compiler`` compiles (inductor's).
    ``torch.compile`` would check some 600 guards on its 15 input tensors and pass through its
    wrappers on every call: a warm PUMA solve's graph 0.33 ms a call against 0.20 ms so (one
    process, the same kernels, the same answers to the bit). In return the caller keeps to
    what the graph holds fixed and no guard checks: the tensors given for ``x0``, ``targets``,
    ``scalars``, ``reachable`` and ``preferred`` are dense (contiguous, no stride 0), of the
    relation's dtype and device (:meth:`CompiledSolve.solve` makes them so). They may alias
    one another (a start that is the posture too): the graph writes none of them, and is
    traced on a view of each (``make_fx`` makes one input of a tensor given twice). Tracing and
    compiling hold a lock (two threads asking for the same graph compile it once)."""

    _compiling = threading.Lock()

    def __init__(self, fn: Graph, compiler: Compiler) -> None:
        self._fn = fn
        self._compiler = compiler
        self._graphs: dict[tuple[object, ...], Callable[..., Any]] = {}
        self._structures: dict[tuple[object, ...], int] = {}
        # The last relation: its tensors, what rebuilds it, its structure's number.
        self._relation: tuple[Relation, list[Tensor], Rebuild, int] | None = None

    def __call__(
        self,
        x0: Tensor,
        targets: Tensor,
        scalars: Tensor,
        reachable: Tensor,
        relation: Relation,
        preferred: Tensor | None = None,
    ) -> tuple[Tensor, ...]:
        entry = self._relation  # read once: another thread may replace it
        if entry is None or entry[0] is not relation:
            tensors, rebuild, structure = _flattened(relation)
            with self._compiling:
                number = self._structures.setdefault(structure, len(self._structures))
            entry = self._relation = (relation, tensors, rebuild, number)
        _, tensors, rebuild, number = entry
        inputs = [x0, targets, scalars, reachable, *tensors]
        if preferred is not None:
            inputs.append(preferred)
        key = (x0.shape, x0.dtype, scalars.shape, preferred is None, number)
        graph = self._graphs.get(key)
        if graph is None:
            with self._compiling:
                graph = self._graphs.get(key) or self._trace(key, inputs, rebuild, len(tensors))
        return tuple(graph(*inputs))

    def _trace(
        self, key: tuple[object, ...], inputs: list[Tensor], rebuild: Rebuild, count: int
    ) -> Callable[..., Any]:
        """The graph of ``key``, traced and compiled on views of ``inputs`` (distinct tensors of
        the same strides; the relation's ``count`` tensors after the first four, which
        ``rebuild`` puts in place), kept."""

        def flat(x0: Tensor, targets: Tensor, scalars: Tensor, reachable: Tensor,
                 *rest: Tensor) -> tuple[Tensor, ...]:  # fmt: skip
            return self._fn(x0, targets, scalars, reachable, rebuild(list(rest[:count])),
                            *rest[count:])  # fmt: skip

        examples = [t.view_as(t) for t in inputs]
        graph = self._compiler(make_fx(flat, tracing_mode="fake")(*examples), examples)
        self._graphs[key] = graph
        return graph


def _flattened(relation: Relation) -> tuple[list[Tensor], Rebuild, tuple[object, ...]]:
    """``relation``'s tensors, what puts others in their place (a relation of the same
    structure), and that structure: its tensors' shapes, strides, dtypes and devices, its
    other fields (the PSOM modules by type: the graph reads their tensors only)."""
    leaves, spec = tree_flatten(relation)
    at = [i for i, leaf in enumerate(leaves) if isinstance(leaf, Tensor)]

    def rebuild(tensors: list[Tensor]) -> Relation:
        filled = list(leaves)
        for i, tensor in zip(at, tensors, strict=True):
            filled[i] = tensor
        return tree_unflatten(filled, spec)

    def static(leaf: object) -> object:
        if isinstance(leaf, Tensor):
            return (tuple(leaf.shape), leaf.stride(), leaf.dtype, leaf.device)
        if isinstance(leaf, slice):
            return (leaf.start, leaf.stop, leaf.step)
        return type(leaf) if isinstance(leaf, torch.nn.Module) else leaf

    return [leaves[i] for i in at], rebuild, (spec, *map(static, leaves))


def _has_inductor_option(name: str) -> bool:
    """Whether this torch's inductor has the option ``name`` (one it lacks fails the
    compile)."""
    import torch._inductor.config

    return hasattr(torch._inductor.config, name)


def _decompose_mm() -> dict[str, dict[str, Any]]:
    """Inductor's ``decompose_mm_pass`` where this torch has it (a pass it lacks would fail
    the compile), else nothing."""
    try:
        from torch._inductor.fx_passes.split_cat import POST_GRAD_PATTERNS
    except ImportError:
        return {}
    return {"decompose_mm_pass": {}} if "decompose_mm_pass" in POST_GRAD_PATTERNS else {}


def relation_step(
    state: Any, limits: Any, index: Tensor, rules: Any, relation: Relation, targets: Tensor
) -> Any:
    """:func:`~torch_psom.solve.iterate` on the pose residual of ``relation`` for the targets
    ``(b, 4, 4)`` of the working set (its rows ``index (b,)``): the graph :class:`Steps`
    compiles."""

    def residual(x: Tensor, rows: Tensor) -> tuple[Tensor, Tensor]:
        return relation.residual(x, targets)

    return iterate(residual, state, limits, index, rules)


class Steps:
    """The solver's iteration compiled for a model's solves (:meth:`on`), whatever their size:
    a Levenberg-Marquardt step of a few targets costs ~1.2 ms eagerly on a 2-core CPU (some
    540 operations), ~0.4 ms compiled, and a batch's solve lasts as long as its longest chains
    of such steps. Working sets larger than a PSOM evaluates in one product stay eager (their
    per-operation costs are shared by many rows, and the chunked evaluation would compile
    per size). Compiled on first use, per device; if compiling fails, a ``RuntimeWarning``
    says so and the iterations are eager from then on."""

    def __init__(self) -> None:
        self._graphs: dict[str, Callable[..., Any]] = {}
        self.failed = False

    def on(self, relation: Relation, targets: Tensor) -> StepFn:
        """The iteration of a solve of ``targets (B, 4, 4)`` (its batch's rows), as
        :func:`~torch_psom.solve.levenberg_marquardt` takes it."""
        limit = min(p.terms.rows_at_once(True, p.weights.shape[-1]) for p in relation.parts)
        rules_seen: list[Any] = [None, None]  # the rules and their tensors, converted once
        eager = pose_residual(relation, targets)

        def step(state: Any, limits: Any, index: Tensor, rules: Any) -> Any:
            if self.failed or index.numel() > limit:
                return iterate(eager, state, limits, index, rules)
            if rules_seen[0] is not rules:  # tensors, so that no setting compiles a graph
                rules_seen[:] = [rules, _tensor_rules(rules, state.x)]
            # Contiguous, so that the graph's guards on strides hold for every layout (the
            # solver's constants are expanded, its working set compacted).
            inputs = (
                type(state)(*map(_dense, state)), type(limits)(*map(_dense, limits)), index,
                rules_seen[1], relation, targets[index],
            )  # fmt: skip
            try:
                device = targets.device.type
                if device not in self._graphs:
                    self._graphs[device] = compile_step(targets.device)
                return self._graphs[device](*inputs)
            except Exception as error:
                # The compiler's failure only if the same step runs uncompiled: anything else
                # is raised as it is, never hidden.
                out = relation_step(*inputs)
                self.failed = True
                compiler_failed(error)
                return out

        return step

    def warm_up(self, relation: Relation, target: Tensor) -> None:
        """Compile both graphs now (two rows, then one) on a step toward ``target (4, 4)``
        from a quarter of the way along the learned ranges."""
        start = relation.lower + 0.25 * (relation.upper - relation.lower)
        for rows in (2, 1):
            targets = target.expand(rows, 4, 4).contiguous()
            levenberg_marquardt(
                pose_residual(relation, targets), start.expand(rows, -1), relation.lower,
                relation.upper, max_iterations=1, step=self.on(relation, targets),
                **default_tolerances(target.dtype),
            )  # fmt: skip


def compiler_failed(error: Exception) -> None:
    """Say (a ``RuntimeWarning``) that compiling failed with ``error``, and that the model
    solves eagerly from now on (whichever graph failed, none is compiled again)."""
    text = str(error).strip()
    warn(
        f"compile_solver: the compiled solve failed ({type(error).__name__}: "
        f"{text.splitlines()[0] if text else ''}); this model solves eagerly from now on",
        RuntimeWarning,
    )


def _dense(t: Tensor) -> Tensor:
    """``t`` with contiguous strides, also along dimensions of size 1 (an expanded ``()`` or
    ``(m,)`` tensor has stride 0 there, and a compiled graph holds its inputs' strides)."""
    if t.is_contiguous() and 0 not in t.stride():
        return t
    return t.clone(memory_format=torch.contiguous_format)


def _tensor_rules(rules: Any, like: Tensor) -> Any:
    """The solver's scalar settings (``solve._Rules``) as ``()`` tensors of ``like``'s dtype and
    device (as eager code compares them with its tensors)."""

    def scalar(value: float) -> Tensor:
        return torch.tensor(value, dtype=like.dtype, device=like.device)

    *tolerances, (floor, ceiling) = rules
    return type(rules)(*(scalar(v) for v in tolerances), (scalar(floor), scalar(ceiling)))


def compiled_solve(
    max_batch: int, iterations: int, posture: bool | None, steps: bool | None, contexts: int
) -> CompiledSolve | None:
    """The :class:`CompiledSolve` that :meth:`~torch_psom.ik.learned.LearnedIK.compile_solver`
    asks for (None for ``max_batch=0`` without ``steps``), of a model of ``contexts`` context
    inputs; ``steps`` None: compiled steps where the model has no context inputs.

    Raises:
        ValueError: a negative ``max_batch``, ``iterations`` below 1, a model with context
            inputs (each context value is a model of its own) and ``max_batch > 0`` or
            ``steps=True``.
        TypeError: ``posture`` or ``steps`` neither a bool nor None."""
    check_positive_int("max_batch", max_batch, minimum=0)
    check_positive_int("iterations", iterations)
    for name, value in (("posture", posture), ("steps", steps)):
        if value is not None and not isinstance(value, bool):
            raise TypeError(f"{name}: expected a bool or None, got {type(value).__name__}")
    if contexts and (max_batch or steps):
        raise ValueError(
            "compile_solver: a model with context inputs solves eagerly (each context value is "
            "a model of its own); max_batch must be 0 and steps not True"
        )
    stepped = not contexts if steps is None else steps
    if not max_batch and not stepped:
        return None
    return CompiledSolve(max_batch, iterations, Steps() if stepped else None)


class CompiledSolve:
    """Small batches through compiled graphs: one per device, with and without a posture, and
    per value of the settings a graph holds (each a :class:`Traced`: per batch size), compiled on
    first use; and the solver's step of every solve (:class:`Steps`), if given.

    Args:
        max_batch: the largest batch solved this way (0: none).
        iterations: the first start's solver iterations (of each of a posture's two solves).
        steps: the compiled solver step, or None.
    """

    def __init__(self, max_batch: int, iterations: int, steps: Steps | None) -> None:
        self.max_batch = max_batch
        self.iterations = iterations
        self.steps = steps
        self._graphs: dict[tuple[object, ...], Graph] = {}
        self._kept_inputs: dict[object, tuple[tuple[object, ...], Tensor]] = {}
        self.eager_modes: set[Mode] = set()
        self._failed = False

    @property
    def failed(self) -> bool:
        """Whether compiling a graph or the solver step failed (warned): solve eagerly."""
        return self._failed or (self.steps is not None and self.steps.failed)

    def warm_up(
        self,
        solve: Callable[..., IKResult],
        forward_frames: Callable[[Tensor], Tensor],
        relation: Relation,
        ranges: Tensor,
        posture: bool,
        keep_slower: bool,
    ) -> None:
        """Compile now: the solver step (:meth:`Steps.warm_up`) for the model's ``relation``,
        and, through the model's ``solve``, a batch of every size (1, 2, 4, ... up to
        ``max_batch``) of the model's pose (``forward_frames``) at the middle of its ``ranges
        (n, 2)``, cold (whose graph warm starts share: the damping is an input) and, with
        ``posture``, toward a posture; then, unless ``keep_slower``, time the compiled solves
        against eager ones (:meth:`keep_faster`). Stops where compiling failed."""
        middle = ranges.mean(-1)
        target = forward_frames(middle)
        if self.steps is not None:
            self.steps.warm_up(relation, target)
        if not self.max_batch or self.failed:
            return
        postures = [None, middle] if posture else [None]
        for size in self.sizes:
            for preferred in postures:  # the largest size is reached by padding max_batch
                solve(target.expand(min(size, self.max_batch), 4, 4).contiguous(),
                      posture=preferred)  # fmt: skip
                if self.failed:  # warned
                    return
        if not keep_slower:  # where it does not pay off, say so
            self.keep_faster(timed_solves(solve, forward_frames, ranges, posture), TIMED)

    def takes(self, batch: int, mode: Mode, *given: Tensor) -> bool:
        """Whether a solve of ``batch`` targets in ``mode`` goes through the graph: small
        enough, a mode the compiled solve was not found slower in (:meth:`keep_faster`), and
        none of the ``given`` tensors (its targets, starts, posture) asks for gradients (the
        graph is compiled for inference; the eager solve records autograd's graph)."""
        if torch.is_grad_enabled() and any(t.requires_grad for t in given):
            return False
        return batch <= self.max_batch and mode not in self.eager_modes

    def keep_faster(self, runs: dict[Mode, Callable[[int], object]], count: int) -> None:
        """Time each mode's batch-1 solves ``runs[mode](i)`` of ``count`` targets, compiled
        and eager (``TIMED_ROUNDS`` rounds each, alternating; the medians compared): the modes
        where the compiled solve is not faster solve eagerly from now on, and a warning says
        so with both times."""
        for mode, run in runs.items():
            seconds: dict[bool, list[float]] = {True: [], False: []}
            for _ in range(TIMED_ROUNDS):
                for compiled in (True, False):
                    if not compiled:
                        self.eager_modes.add(mode)
                    start = time.perf_counter()
                    for i in range(count):
                        run(i)
                    seconds[compiled].append((time.perf_counter() - start) / count)
                    self.eager_modes.discard(mode)
            fast, slow = (statistics.median(seconds[c]) * 1000 for c in (True, False))
            if fast >= slow:
                self.eager_modes.add(mode)
                warn(
                    f"compile_solver: on this model the compiled {MODE_NAMES[mode]} solves took "
                    f"{fast:.3g} ms against {slow:.3g} ms eager (batch 1, measured now): those "
                    "solve eagerly",
                    RuntimeWarning,
                )

    def _kept(self, role: object, key: tuple[object, ...], make: Callable[[], Tensor]) -> Tensor:
        """A constant input of the graphs, ``make()``, kept for its ``role`` until its ``key``
        changes (a graph's inputs are never written, and an updated model's reach defect
        replaces the last one)."""
        if role not in self._kept_inputs or self._kept_inputs[role][0] != key:
            self._kept_inputs[role] = (key, make())
        return self._kept_inputs[role][1]

    @property
    def sizes(self) -> list[int]:
        """The batch sizes compiled: 1, 2, 4, ... up to ``max_batch`` padded."""
        return [1 << i for i in range((self.max_batch - 1).bit_length() + 1)]

    def solve(
        self,
        setup: Setup,
        targets: Tensor,
        initial: Tensor | None,
        posture: Posture | None,
        check_joints: Callable[[], None],
    ) -> IKResult | None:
        """The flat :class:`IKResult` of ``targets (b, 4, 4)`` (checked in the graph) from
        ``initial (b, n)`` or the closest pairs, toward ``posture = (joints (b, n), weight)``
        if given: the first start compiled, then the eager multistart for the targets it leaves
        unsettled; ``check_joints()`` checks ``initial`` and the posture as the eager solve does
        (raises if not finite, warns outside the learned ranges), called where the graph finds
        one that is not finite or not inside. None if the compiled graph failed (warned): the
        caller solves eagerly."""
        b = targets.shape[0]
        reachable = None
        if initial is None:  # the start search stays eager: its chunked top-k does not compile
            search = setup.stored.search(targets, setup.relation.root_p, setup.starts)
            points, distance = search.starts(torch.arange(b, device=targets.device), 1)
            x0, reachable = points[:, 0], distance[:, 0] <= COVER_SAFETY * setup.cover
            damping = COLD_DAMPING
        else:
            x0, damping = initial, WARM_DAMPING
        pad = (1 << (b - 1).bit_length()) - b  # to the next power of two

        def padded(t: Tensor) -> Tensor:
            """Dense, so that the graph's fixed strides hold for any caller's layout."""
            return torch.cat([t, t[:1].expand(pad, *t.shape[1:])]) if pad else _dense(t)

        # The damping, the reach defect and the posture weight's root (rounded as the eager
        # solve's) as one (k,) input, kept while they stay.
        scalars = [damping, float(setup.criteria.defect)]
        leaning: tuple[Tensor, ...] = ()
        if posture is not None:
            leaning = (padded(posture[0]),)
            scalars.append(math.sqrt(posture[1]))
        like = (targets.dtype, targets.device)
        size = b + pad
        inputs = (
            padded(x0), padded(targets),
            self._kept(("scalars", initial is None, posture is None), (*scalars, *like),
                       lambda: targets.new_tensor(scalars)),
            self._kept("reachable", (size, *like),
                       lambda: torch.ones(size, dtype=torch.bool, device=targets.device))
            if reachable is None else padded(reachable),
            setup.relation, *leaning,
        )  # fmt: skip
        key = (
            targets.device, posture is not None, setup.max_iterations, setup.criteria.given,
            setup.patient,
        )  # fmt: skip
        try:
            if key not in self._graphs:
                self._graphs[key] = compile_graph(setup, self.iterations, targets.device)
            out = self._graphs[key](*inputs)
        except Exception as error:
            # The compiler's failure (no toolchain, a backend without support, ...) only if the
            # same block runs uncompiled: anything else is raised as it is, never hidden.
            block(self.iterations, setup.max_iterations, setup.criteria.given, setup.patient)(
                *inputs
            )
            self._failed = True
            compiler_failed(error)
            return None
        *fields, flags = out
        if pad:
            fields = [t[:b] for t in fields]  # the padding dropped
        x, converged, why, position_mm, orientation_deg, residual, tolerance = fields[:7]
        iterations, restarted, settled, cost, grad_norm, status = fields[7:]
        all_valid, all_sound, all_settled = flags.tolist()  # the one sync
        if not all_valid:
            check_frames("targets", targets)  # raises, naming the first bad frame
        if not all_sound:
            check_joints()
        result = IKResult(
            x, converged, why, position_mm, orientation_deg, residual, tolerance, iterations,
            restarted,
        )  # fmt: skip
        if all_settled:
            return result
        # The others as the eager solve does them: where the first start has stopped, its
        # further starts; else (still running, or beyond the cover) the whole eager solve,
        # whose iterations then add to the compiled start's.
        stopped = status != int(Status.RUNNING)
        if reachable is not None:
            stopped = stopped & reachable
        for rows, first in (
            (~settled & stopped, LMResult(x, cost, grad_norm, iterations, status)),
            (~settled & ~stopped, None),
        ):
            rest = torch.nonzero(rows).squeeze(1)
            if rest.numel() == 0:
                continue
            eager = solve_chunk(
                setup,
                targets[rest],
                None,
                None if initial is None else initial[rest],
                None if posture is None else (posture[0][rest], posture[1]),
                None if first is None else first.rows(rest),
                self.steps,
            )
            if first is None:
                eager.iterations = eager.iterations + iterations[rest]
            result = result.put(rest, eager)
        return result


def timed_solves(
    solve: Callable[..., IKResult],
    forward_frames: Callable[[Tensor], Tensor],
    ranges: Tensor,
    posture: bool,
) -> dict[Mode, Callable[[int], object]]:
    """Batch-1 solves (``solve``, the model's) of ``TIMED`` targets (``forward_frames`` of
    random joints of the learned ``ranges (n, 2)``) per mode that compiling serves
    (:meth:`CompiledSolve.keep_faster`): cold, warm-started 0.01 rad away and, with ``posture``,
    toward the middle of the ranges. A warm start of an arm of more than 6 joints is a posture
    solve (toward ``initial``): that mode's run is then both solves."""
    low, high = ranges.unbind(-1)
    n = ranges.shape[0]
    g = torch.Generator(device=low.device).manual_seed(0)
    fractions = torch.rand(TIMED, n, generator=g, dtype=low.dtype, device=low.device)
    joints = low + (high - low) * (0.1 + 0.8 * fractions)
    targets = forward_frames(joints)
    near = torch.minimum(joints + 0.01, high)
    middle = (low + high) / 2
    solves: dict[Mode, list[Callable[[int], object]]] = {
        (False, False): [lambda i: solve(targets[i : i + 1])]
    }
    solves.setdefault((True, n > 6), []).append(
        lambda i: solve(targets[i : i + 1], initial=near[i : i + 1])
    )
    if posture:
        solves.setdefault((True, True), []).append(
            lambda i: solve(targets[i : i + 1], posture=middle)
        )
    return {mode: partial(_each, runs) for mode, runs in solves.items()}


def _each(runs: list[Callable[[int], object]], i: int) -> list[object]:
    """Every one of ``runs`` on row ``i``."""
    return [run(i) for run in runs]
