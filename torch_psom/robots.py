"""The robots shipped in ``robots/``, and ``load`` for them or any description file.

A description is a TOML file: a DH table (``kind = "dh"``) or a URDF/MJCF file beside it
(``kind = "urdf"`` / ``"mjcf"``), with named joint-range sets. The files travel as package data
(``torch_psom._robot_files``), so ``load`` works from a wheel as from a source checkout.
"""

from __future__ import annotations

import math
import sys
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from torch_psom.robot import Robot

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

_PACKAGE = "torch_psom._robot_files"


def available() -> list[str]:
    """Names of the shipped robots."""
    files = resources.files(_PACKAGE)
    return sorted(Path(f.name).stem for f in files.iterdir() if f.name.endswith(".toml"))


def load(
    name_or_path: str | Path,
    joint_ranges: str | None = None,
    *,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str = "cpu",
) -> Robot:
    """A shipped robot by name (see :func:`available`) or a TOML description.

    Args:
        name_or_path: a name from :func:`available` or the path of a ``.toml`` description.
        joint_ranges: the name of a joint-range set of the file (e.g. ``"enlarged"`` for the
            PUMA's Fig. 4 workspace); ``None`` for the file's default.
    """
    path = Path(name_or_path)
    if path.suffix == ".toml":
        if not path.is_file():
            raise ValueError(f"name_or_path: no such description file: {path}")
        return _from_description(path.read_text(), path.parent, joint_ranges, dtype, device)
    name = str(name_or_path)
    if name not in available():
        raise ValueError(f"name_or_path: unknown robot {name!r}; available: {available()}")
    with resources.as_file(resources.files(_PACKAGE)) as folder:
        text = (folder / f"{name}.toml").read_text()
        return _from_description(text, folder, joint_ranges, dtype, device)


def _from_description(
    text: str,
    folder: Path,
    ranges_name: str | None,
    dtype: torch.dtype,
    device: torch.device | str,
) -> Robot:
    spec: dict[str, Any] = tomllib.loads(text)
    sets: dict[str, list[list[float]]] = spec.get("joint_ranges", {})
    chosen = ranges_name or spec.get("default_ranges")
    if chosen not in sets:
        raise ValueError(f"joint_ranges: expected one of {sorted(sets)}, got {chosen!r}")
    angle = math.pi / 180 if spec.get("angle_unit", "deg") == "deg" else 1.0
    length = 1e-3 if spec.get("length_unit", "m") == "mm" else 1.0
    table = sets[chosen]
    types = spec.get("joint_types", ["revolute"] * len(table))
    if len(types) != len(table):
        raise ValueError(
            f"joint_types: expected one per joint ({len(table)}) in the description, got "
            f"{len(types)}"
        )
    # Revolute ranges are in the file's angle unit, prismatic ones in its length unit.
    unit = [angle if kind == "revolute" else length for kind in types]
    ranges = torch.tensor(table, dtype=dtype) * torch.tensor(unit, dtype=dtype)[:, None]
    kind = spec.get("kind")
    if kind == "dh":
        dh = [[a * length, alpha * angle, d * length, theta * angle]
              for a, alpha, d, theta in spec["dh"]]  # fmt: skip
        return Robot.from_dh(
            dh, ranges, convention=spec.get("convention", "standard"), joint_types=types,
            name=spec["name"], dtype=dtype, device=device,
        )  # fmt: skip
    if kind in ("urdf", "mjcf"):
        build = Robot.from_urdf if kind == "urdf" else Robot.from_mjcf
        robot = build(
            folder / spec["file"], spec["end_link"], spec.get("root_link", ""), ranges,
            dtype=dtype, device=device,
        )  # fmt: skip
        robot.name = spec["name"]
        return robot
    raise ValueError(f"kind: expected 'dh', 'urdf' or 'mjcf' in the description, got {kind!r}")
