"""The layering of DESIGN.md: the learner and ``plan`` never import the robot side,
pytorch-kinematics, matplotlib or tensorboard. Checked statically (every import statement of
every such module, at any depth) and by importing them in a fresh interpreter."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "torch_psom"
ROBOT_SIDE = {"robot", "virtual", "flexible", "calibration", "robots", "figures", "experiments"}
HEAVY = ("pytorch_kinematics", "matplotlib", "tensorboard", "torch.utils.tensorboard", "mujoco")
# Every module that is not on the robot side (plan included) is the learner's, but __init__,
# which re-exports the robot side lazily.
LEARNER = sorted(p.stem for p in PACKAGE.glob("*.py") if p.stem not in ROBOT_SIDE | {"__init__"})


def imported_modules(path: Path) -> set[str]:
    """Every module an ``import`` or ``from ... import`` in ``path`` names, absolute."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module is not None:
            base = "torch_psom" if node.level else ""
            module = f"{base}.{node.module}" if base else node.module
            names.add(module)
            names.update(f"{module}.{alias.name}" for alias in node.names)
    return names


def test_the_learner_list_is_what_design_md_names() -> None:
    for module in ("basis", "psom", "fit", "solve", "pose", "grid", "pairs", "ik", "io", "plan"):
        assert module in LEARNER


@pytest.mark.parametrize("module", LEARNER)
def test_no_learner_module_imports_the_robot_side_or_heavy_packages(module: str) -> None:
    names = imported_modules(PACKAGE / f"{module}.py")
    robot = {n for n in names if n.split(".")[:2] in [["torch_psom", r] for r in ROBOT_SIDE]}
    heavy = {n for n in names if n.startswith(HEAVY)}
    assert not robot and not heavy, f"{module} imports {sorted(robot | heavy)}"


def test_importing_the_learner_and_plan_loads_nothing_heavy() -> None:
    code = (
        "import sys, torch_psom, torch_psom.plan\n"
        "from torch_psom import PSOM, ClassicIK, CompositeIK, nodes, levenberg_marquardt\n"
        f"print([m for m in {HEAVY!r} if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
