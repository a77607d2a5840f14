"""torch-psom: learn a robot arm's inverse kinematics from a few measured movements."""

from importlib.metadata import PackageNotFoundError, version

from torch_psom.basis import lagrange, nodes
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

__all__ = [
    "PSOM",
    "Completion",
    "LMResult",
    "LMState",
    "__version__",
    "frame_to_vector",
    "lagrange",
    "levenberg_marquardt",
    "nodes",
    "orientation_error_deg",
    "position_error_mm",
    "transform_vectors",
    "vector_to_frame",
]
