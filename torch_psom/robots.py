"""The robots shipped in ``robots/``, and ``load`` for them or any description file.

A description is a TOML file: a DH table (``kind = "dh"``) or a URDF/MJCF file beside it
(``kind = "urdf"`` / ``"mjcf"``), with named joint-range sets, and optionally the arm's
elastostatics (masses, centres of mass, joint stiffness) for :func:`load_flexible`. The files
travel as package data (``torch_psom._robot_files``), so ``load`` works from a wheel as from a
source checkout.
"""

from __future__ import annotations

import contextlib
import math
import sys
from collections.abc import Iterator
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from torch_psom.flexible import STANDARD_GRAVITY, Body, FlexibleRobot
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
    with _description(name_or_path) as (spec, folder):
        return _robot(spec, folder, joint_ranges, dtype, device)


def load_flexible(
    name_or_path: str | Path,
    joint_ranges: str | None = None,
    *,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str = "cpu",
) -> FlexibleRobot:
    """The robot of :func:`load` with its joints yielding under gravity and payload, from the
    description's ``[elastostatics]`` table:

    - ``stiffness``: one per joint, N m/rad (N/m for prismatic joints) whatever the file's angle
      unit;
    - the links' masses (kg) and centres of mass: ``bodies = [[frame, mass, [x, y, z]], ...]``
      in the file's length unit, each in the named frame of the chain
      (``robot.chain.frame_to_idx``; for a DH table ``link{i}`` is DH frame ``i`` and
      ``joint{i}`` the frame that joint ``i`` turns, at DH frame ``i - 1``), or ``inertials =
      "urdf"`` for the URDF's ``<inertial>`` elements;
    - ``payload_point`` (optional, the file's length unit, in the end frame) and ``gravity``
      (optional, m/s^2 in the base frame; ``[0, 0, -9.80665]``).

    Raises:
        ValueError: a description without the table, or a table missing or malformed entries
            (named).
    """
    with _description(name_or_path) as (spec, folder):
        robot = _robot(spec, folder, joint_ranges, dtype, device)
        table: dict[str, Any] | None = spec.get("elastostatics")
        if table is None:
            raise ValueError(
                f"name_or_path: the description of {spec['name']} has no [elastostatics] table; "
                "flexible ones: " + ", ".join(n for n in available() if _is_flexible(n))
            )
        for key in ("stiffness", *(() if table.get("inertials") == "urdf" else ("bodies",))):
            if key not in table:
                raise ValueError(
                    f"name_or_path: the [elastostatics] table of {spec['name']} has no {key!r}"
                )
        length = _length_unit(spec)
        options: dict[str, Any] = {
            "payload_point": [v * length for v in table.get("payload_point", [0.0, 0.0, 0.0])],
            "gravity": table.get("gravity", [0.0, 0.0, -STANDARD_GRAVITY]),
        }
        if table.get("inertials") == "urdf":
            if spec.get("kind") != "urdf":
                raise ValueError(
                    f"name_or_path: inertials = 'urdf' in the [elastostatics] table of "
                    f"{spec['name']}, a {spec.get('kind')!r} description: give bodies instead"
                )
            return FlexibleRobot.from_urdf_inertials(
                robot, folder / spec["file"], table["stiffness"], **options
            )
        bodies = []
        for entry in table["bodies"]:
            if not (isinstance(entry, list) and len(entry) == 3 and isinstance(entry[0], str)
                    and isinstance(entry[1], (int, float)) and isinstance(entry[2], list)
                    and len(entry[2]) == 3
                    and all(isinstance(v, (int, float)) for v in entry[2])):  # fmt: skip
                raise ValueError(
                    f"name_or_path: expected bodies of [frame, mass, [x, y, z]] in the "
                    f"[elastostatics] table of {spec['name']}, got {entry!r}"
                )
            frame, mass, com = entry
            bodies.append(Body(frame, float(mass), tuple(v * length for v in com)))
        return FlexibleRobot(robot, bodies, table["stiffness"], **options)


def _is_flexible(name: str) -> bool:
    with _description(name) as (spec, _):
        return "elastostatics" in spec


@contextlib.contextmanager
def _description(name_or_path: str | Path) -> Iterator[tuple[dict[str, Any], Path]]:
    """The parsed TOML of a shipped robot or description file, and the folder beside it (valid
    within the block)."""
    path = Path(name_or_path)
    if path.suffix == ".toml":
        if not path.is_file():
            raise ValueError(f"name_or_path: no such description file: {path}")
        yield tomllib.loads(path.read_text()), path.parent
        return
    name = str(name_or_path)
    if name not in available():
        raise ValueError(f"name_or_path: unknown robot {name!r}; available: {available()}")
    with resources.as_file(resources.files(_PACKAGE)) as folder:
        yield tomllib.loads((folder / f"{name}.toml").read_text()), folder


def _length_unit(spec: dict[str, Any]) -> float:
    return 1e-3 if spec.get("length_unit", "m") == "mm" else 1.0


def _robot(
    spec: dict[str, Any],
    folder: Path,
    ranges_name: str | None,
    dtype: torch.dtype,
    device: torch.device | str,
) -> Robot:
    sets: dict[str, list[list[float]]] = spec.get("joint_ranges", {})
    chosen = ranges_name or spec.get("default_ranges")
    if chosen not in sets:
        raise ValueError(f"joint_ranges: expected one of {sorted(sets)}, got {chosen!r}")
    angle = math.pi / 180 if spec.get("angle_unit", "deg") == "deg" else 1.0
    length = _length_unit(spec)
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
