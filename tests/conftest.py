"""Shared fixtures: devices (CUDA skipped cleanly when absent), dtypes and their tolerances;
compiled solves recorded instead of built."""

from __future__ import annotations

import functools

import pytest
import torch

DEVICES = [
    "cpu",
    pytest.param(
        "cuda",
        marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"),
    ),
]

# Absolute tolerances for quantities of order one, by dtype.
TOLERANCE = {torch.float64: 1e-10, torch.float32: 1e-4}


@pytest.fixture(params=DEVICES)
def device(request: pytest.FixtureRequest) -> torch.device:
    return torch.device(request.param)


@pytest.fixture
def cuda() -> torch.device:
    """A CUDA device, for tests that compare it with the CPU (skipped without one: on the CPU
    they would compare the CPU with itself)."""
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    return torch.device("cuda")


@pytest.fixture(params=[torch.float64, torch.float32], ids=["float64", "float32"])
def dtype(request: pytest.FixtureRequest) -> torch.dtype:
    return request.param


@pytest.fixture
def generator() -> torch.Generator:
    return torch.Generator().manual_seed(20261213)


@pytest.fixture(scope="session")
def puma():  # -> Robot; the robot side is imported only by the tests that use it
    from torch_psom import robots

    return robots.load("puma560")


def _record(name: str, monkeypatch: pytest.MonkeyPatch) -> list[torch.fx.GraphModule]:
    """Compile through ``torch_psom.ik.compiled.<name>`` without inductor, recording each
    graph: dynamo (the solver steps) or ``make_fx`` (the small-batch graphs) traces it whole in
    a second or two, so the logic around it is tested without a C++ build per case."""
    import torch_psom.ik.compiled

    compiled: list[torch.fx.GraphModule] = []

    def record(gm: torch.fx.GraphModule, example_inputs: object) -> object:
        compiled.append(gm)
        return gm.forward

    compile_with = functools.partial(getattr(torch_psom.ik.compiled, name), backend=record)
    monkeypatch.setattr(torch_psom.ik.compiled, name, compile_with)
    return compiled


@pytest.fixture
def step_graphs(monkeypatch: pytest.MonkeyPatch) -> list[torch.fx.GraphModule]:
    """The compiled solver steps' graphs (``compile_step``), recorded."""
    return _record("compile_step", monkeypatch)


@pytest.fixture
def graphs(
    monkeypatch: pytest.MonkeyPatch, step_graphs: list[torch.fx.GraphModule]
) -> list[torch.fx.GraphModule]:
    """The compiled solves' graphs (``compile_graph``), recorded; their solver steps too
    (``step_graphs``)."""
    return _record("compile_graph", monkeypatch)
