"""The layering of the design: the learner, shared numerics and ``plan`` never import the robot
side, pytorch-kinematics, matplotlib or tensorboard; the robot side never imports the learner.
Checked statically against explicit lists (every import statement of every module, at any
depth), by importing the learner in a fresh interpreter, and for underscore names read across
modules."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "torch_psom"
# Shared numerics: both sides may use them.
SHARED = {
    "_batch", "_checks", "_progress", "axes", "distance", "multistart", "pose", "solve", "tracker"
}  # fmt: skip
# The learner: learns from measurements alone.
LEARNER = {
    "basis", "grid", "io", "logs", "pairs", "psom",
    "fit", "fit.bases", "fit.checks", "fit.coverage", "fit.least_squares", "fit.precision",
    "fit.reports", "fit.screening", "fit.selection",
    "ik", "ik.arguments", "ik.chain", "ik.chain_fit", "ik.chain_starts", "ik.changes",
    "ik.compiled", "ik.context", "ik.criteria", "ik.driver", "ik.end_frames", "ik.fitting",
    "ik.judgement", "ik.learned", "ik.models", "ik.nominal", "ik.path", "ik.relation",
    "ik.requests", "ik.residual", "ik.results", "ik.rigid", "ik.saved", "ik.sessions",
    "ik.settings",
    "ik.starts", "ik.stats", "ik.updates", "ik.urdf",
}  # fmt: skip
# Movement plans: torch and the learner's node layouts and grids only.
PLAN = {"plan"}
# The robot side: simulates sensors, calibrates, judges and draws.
ROBOT = {"calibration", "dh", "flexible", "robot", "robots", "virtual"}
# What joins both sides: the evaluation protocol, its figures, the lazy re-exports.
JOIN = {"experiments", "export", "figures", "__init__"}
ALLOWED = {
    "shared": SHARED,
    "learner": LEARNER | SHARED,
    "plan": PLAN | LEARNER | SHARED,
    "robot": ROBOT | SHARED,
}
LAYERS = {"shared": SHARED, "learner": LEARNER, "plan": PLAN, "robot": ROBOT}
HEAVY = ("pytorch_kinematics", "matplotlib", "tensorboard", "torch.utils.tensorboard", "mujoco")


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE).with_suffix("").parts
    return ".".join(parts[:-1]) if parts[-1] == "__init__" and len(parts) > 1 else ".".join(parts)


MODULES = {module_name(p): p for p in PACKAGE.rglob("*.py")}


def imports(path: Path) -> set[str]:
    """Every module an ``import`` or ``from ... import`` in ``path`` names, absolute."""
    package = module_name(path).rpartition(".")[0] if path.name != "__init__.py" else ""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative to this module's package
                base = ".".join(
                    ["torch_psom", *filter(None, [package]), *filter(None, [node.module])]
                )
            else:
                base = node.module or ""
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)
    return names


def own(names: set[str]) -> set[str]:
    """The package's modules among imported names (``torch_psom.ik.relation`` -> ``ik.relation``;
    a name imported from a module counts as that module)."""
    found = set()
    for name in names:
        if name == "torch_psom" or not name.startswith("torch_psom."):
            continue
        parts = name.split(".")[1:]
        while parts and ".".join(parts) not in MODULES:
            parts.pop()
        if parts:
            found.add(".".join(parts))
    return found


def test_every_module_is_in_exactly_one_layer() -> None:
    listed = [m for layer in (SHARED, LEARNER, PLAN, ROBOT, JOIN) for m in layer]
    assert sorted(listed) == sorted(set(listed)), "a module is listed twice"
    unlisted, gone = set(MODULES) - set(listed), set(listed) - set(MODULES)
    assert not unlisted and not gone, f"unlisted: {sorted(unlisted)}; gone: {sorted(gone)}"


@pytest.mark.parametrize(
    ("layer", "module"), [(layer, m) for layer, ms in LAYERS.items() for m in sorted(ms)]
)
def test_a_module_imports_only_what_its_layer_may(layer: str, module: str) -> None:
    names = imports(MODULES[module])
    outside = own(names) - ALLOWED[layer] - {module}
    heavy = {n for n in names if n.startswith(HEAVY)} if layer != "robot" else set()
    assert not outside and not heavy, f"{module} ({layer}) imports {sorted(outside | heavy)}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_module_reads_another_modules_underscore_names(module: str) -> None:
    tree = ast.parse(MODULES[module].read_text())
    aliases = {}  # local name -> one of our modules
    read = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("torch_psom"):
            read += [a.name for a in node.names if a.name.startswith("_")]
            for a in node.names:
                if own({f"{node.module}.{a.name}"}) == {f"{node.module}.{a.name}"[11:]}:
                    aliases[a.asname or a.name] = a.name
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("torch_psom") and a.asname:
                    aliases[a.asname] = a.name
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
            if node.value.id in aliases and node.attr.startswith("_"):
                read.append(f"{node.value.id}.{node.attr}")
    assert not read, f"{module} reads {read}"


def test_importing_the_learner_and_plan_loads_nothing_heavy() -> None:
    code = (
        "import sys, torch_psom, torch_psom.plan, torch_psom.ik\n"
        "from torch_psom import PSOM, ClassicIK, CompositeIK, nodes, levenberg_marquardt\n"
        f"print([m for m in {HEAVY!r} if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
