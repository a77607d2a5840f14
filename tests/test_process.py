"""A library leaves the process as it found it: no call changes torch's thread count, default
dtype or flags, or the warnings filters (in torch 2.13 any ``torch.set_num_threads`` breaks the
process's multi-threaded batched LU for good: ``linalg.solve`` of 16 SPD 324x324 systems then
raises or returns garbage). Checked in fresh interpreters, where nothing ran before, after every
public call (the warnings filters by reading the source: torch's own lazy imports add some);
and with two Python threads solving at once."""

from __future__ import annotations

import re
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import torch

from torch_psom import CompositeIK, plan

PACKAGE = Path(__file__).resolve().parent.parent / "torch_psom"

# A user's own batched solve, after each of the library's public calls, in one fresh process.
USER_SOLVE = """
import warnings
import torch
from torch_psom import ClassicIK, CompositeIK, plan, robots
from torch_psom.virtual import VirtualSplit

def users_solve(after):
    g = torch.Generator().manual_seed(0)
    A = torch.randn(16, 324, 324, generator=g, dtype=torch.float64)
    A = A @ A.mT + 324 * torch.eye(324, dtype=torch.float64)
    b = torch.randn(16, 324, 1, generator=g, dtype=torch.float64)
    residual = float((A @ torch.linalg.solve(A, b) - b).abs().max())
    assert residual < 1e-10, f"after {after}: the user's batched solve left {residual:.3g}"
    state = (torch.get_num_threads(), torch.get_num_interop_threads(), torch.get_default_dtype())
    assert state == BEFORE, f"after {after}: {state} != {BEFORE}"
    print("ok", after)

BEFORE = (torch.get_num_threads(), torch.get_num_interop_threads(), torch.get_default_dtype())
warnings.simplefilter("ignore")  # the library's warnings are not what is tested here
users_solve("nothing")
puma = robots.load("puma560")
moves = plan.paired_grid(puma.joint_ranges, 3, 3)
F, F_I = VirtualSplit(puma, 3).measure(moves)
model = CompositeIK.fit(moves, F, F_I, 3)
users_solve("CompositeIK.fit with F_I")
random = puma.random_joints(40, torch.Generator().manual_seed(1))
chain = CompositeIK.fit(random, puma.fk(random), ranges=puma.joint_ranges)
users_solve("CompositeIK.fit from end frames (a rigid chain)")
grouped = CompositeIK.fit(random, puma.fk(random), groups=(2, 4), ranges=puma.joint_ranges)
users_solve("CompositeIK.fit from end frames (grouped factors)")
grid = plan.full_grid(puma.joint_ranges, 3)
classic = ClassicIK.fit(grid, puma.fk(grid))
users_solve("ClassicIK.fit")
targets = puma.fk(puma.random_joints(300, torch.Generator().manual_seed(2)))
model.solve(targets)
users_solve("solve")
chain.solve(targets[:3], initial=random[:3])
users_solve("solve from initial")
model.solve_path(targets[:3], random[0], max_step=0.2)
users_solve("solve_path")
model.update(random[:20], *VirtualSplit(puma, 3).measure(random[:20]))
users_solve("update")
chain.update(random[:20], puma.fk(random[:20]))
users_solve("update of an end-frame model")
model.validate(random[:20], *VirtualSplit(puma, 3).measure(random[:20]))
users_solve("validate")
if COMPILE:
    model.compile_solver(keep_slower=True)
    model.solve(targets[:1])
    users_solve("compile_solver")
"""


def run_fresh(code: str) -> str:
    """Run ``code`` in a fresh interpreter (nothing of this test process's state in it)."""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-4000:]
    return out.stdout


def test_a_users_batched_solve_stays_exact_after_every_public_call() -> None:
    printed = run_fresh("COMPILE = False\n" + USER_SOLVE)
    assert printed.count("ok") == 11


@pytest.mark.slow
def test_a_users_batched_solve_stays_exact_after_compile_solver() -> None:
    assert "ok compile_solver" in run_fresh("COMPILE = True\n" + USER_SOLVE)


def test_no_library_code_changes_process_wide_state() -> None:
    changes = re.compile(
        r"torch\.(set_num_threads|set_num_interop_threads|set_default_dtype|"
        r"set_default_device|use_deterministic_algorithms|set_flush_denormal)\(|"
        r"warnings\.(simplefilter|filterwarnings|resetwarnings)\("
    )
    found = [
        f"{path.relative_to(PACKAGE)}:{i}"
        for path in PACKAGE.rglob("*.py")
        for i, line in enumerate(path.read_text().splitlines(), start=1)
        if changes.search(line.split("#")[0])
    ]
    assert not found, found


def test_two_python_threads_solving_at_once_give_one_threads_answers(puma) -> None:
    from torch_psom.virtual import VirtualSplit

    moves = plan.paired_grid(puma.joint_ranges, 3, 3)
    model = CompositeIK.fit(moves, *VirtualSplit(puma, 3).measure(moves), k=3)
    batches = [puma.fk(puma.random_joints(300, torch.Generator().manual_seed(s))) for s in (1, 2)]
    alone = [model.solve(b) for b in batches]
    before = torch.get_num_threads()
    answers: dict[int, torch.Tensor] = {}

    def solve(i: int) -> None:
        for _ in range(3):
            answers[i] = model.solve(batches[i]).joints

    workers = [threading.Thread(target=solve, args=(i,)) for i in (0, 1)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    assert torch.get_num_threads() == before
    for i in (0, 1):
        assert torch.equal(answers[i], alone[i].joints)
