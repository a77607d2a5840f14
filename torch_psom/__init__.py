"""torch-psom: learn a robot arm's inverse kinematics from a few measured movements.

The learner (PSOM, solver, pose vectors, ``ClassicIK``, ``CompositeIK``) imports only torch. The
robot side (``Robot``, ``FlexibleRobot``, ``VirtualSplit``, ``plan``, ``robots``, ``figures``,
``experiments``)
builds on pytorch-kinematics and is imported on first use, so a user with a real arm and no
model never loads it.
"""

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version
from typing import Any

from torch_psom.basis import lagrange, nodes
from torch_psom.ik import ClassicIK, CompositeIK, IKResult, IKStatus
from torch_psom.pose import (
    frame_to_vector,
    orientation_error_deg,
    position_error_mm,
    transform_vectors,
    vector_to_frame,
)
from torch_psom.psom import PSOM, Completion
from torch_psom.solve import LMResult, LMState, levenberg_marquardt

try:
    __version__ = version("torch-psom")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"

_LAZY = {
    "Robot": ("torch_psom.robot", "Robot"),
    "FlexibleRobot": ("torch_psom.flexible", "FlexibleRobot"),
    "VirtualSplit": ("torch_psom.virtual", "VirtualSplit"),
    "plan": ("torch_psom.plan", None),
    "robots": ("torch_psom.robots", None),
    "figures": ("torch_psom.figures", None),
    "experiments": ("torch_psom.experiments", None),
    "learned_robot": ("torch_psom.export", "learned_robot"),
}


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'torch_psom' has no attribute {name!r}")
    module_name, attribute = _LAZY[name]
    module = import_module(module_name)
    return module if attribute is None else getattr(module, attribute)


__all__ = [
    "PSOM",
    "ClassicIK",
    "Completion",
    "CompositeIK",
    "FlexibleRobot",
    "IKResult",
    "IKStatus",
    "LMResult",
    "LMState",
    "Robot",
    "VirtualSplit",
    "__version__",
    "experiments",
    "figures",
    "frame_to_vector",
    "lagrange",
    "learned_robot",
    "levenberg_marquardt",
    "nodes",
    "orientation_error_deg",
    "plan",
    "position_error_mm",
    "robots",
    "transform_vectors",
    "vector_to_frame",
]
