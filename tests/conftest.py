"""Shared fixtures: devices (CUDA skipped cleanly when absent), dtypes and their tolerances."""

from __future__ import annotations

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
