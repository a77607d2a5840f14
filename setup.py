"""What pyproject.toml cannot say: the packages, found (every package under ``torch_psom/``,
so that a new subpackage is in the wheel), and the robot descriptions of ``robots/`` among
them as ``torch_psom._robot_files`` (``package-dir`` in pyproject.toml maps it)."""

from setuptools import find_packages, setup

setup(packages=[*find_packages(include=["torch_psom", "torch_psom.*"]), "torch_psom._robot_files"])
