"""How well a log of movements determines a model over the ranges it will be used in.

A model fitted by (linearised) least squares to movements has, over its parameters, the
information ``A_log = J_log^T J_log / M`` of the log's ``M`` rows (``J``: the derivative of the
model's outputs at a movement by the parameters). A parameter error ``d`` moves the outputs at
the movements by ``sqrt(d^T A_log d)`` (RMS) and over the learned ranges by ``sqrt(d^T A_range
d)``, ``A_range`` the same information for movements spread uniformly over the ranges. Their
largest ratio, the *amplification* ``sqrt(max_d d^T A_range d / d^T A_log d)``, is what an error
at the movements (sensor noise, what the model cannot hold) becomes at worst elsewhere: about 1
for a log spread over the ranges, tens for a log of one task (a surface, a line), infinite where
the log leaves a direction undetermined. Directions that change no output anywhere (a gauge of
the parameters) are left out: they are in the null space of ``A_range`` too.

The worst direction says what is missing: the parameters it moves (which joints), and where in
the ranges it shows most (which movements would add it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from torch_psom.fit.precision import GAUGE, UNDETERMINED_AMPLIFICATION

# A log whose errors can grow more than this many times beyond its movements is warned about.
WARN_AMPLIFICATION = 10.0


@dataclass(frozen=True)
class Coverage:
    """What a log determines of a model.

    Attributes:
        amplification: the largest ratio of a parameter error's RMS effect over the ranges to
            its effect at the movements; ``inf`` where the log leaves a direction undetermined.
        direction: ``(P,)`` that parameter direction (unit norm).
    """

    amplification: float
    direction: Tensor

    @property
    def determined(self) -> bool:
        """Every direction beyond the gauge is determined by the log."""
        return math.isfinite(self.amplification)


def coverage(log: Tensor, range_: Tensor) -> Coverage:
    """The coverage of a model of ``P`` parameters by a log, from the information of the log's
    movements ``log: (P, P)`` and of movements spread uniformly over the learned ranges
    ``range_: (P, P)``, each ``J^T J / rows`` (``J``: the derivative of every weighted output
    of every movement by the parameters)."""
    e, V = torch.linalg.eigh(range_)
    keep = e > GAUGE * e.max()
    whiten = V[:, keep] / e[keep].sqrt()  # (P, K): range information = identity
    seen, U = torch.linalg.eigh(whiten.mT @ log @ whiten)  # ascending
    least = float(seen[0])
    limit = UNDETERMINED_AMPLIFICATION
    amplification = math.inf if least <= limit**-2 else 1 / math.sqrt(least)
    direction = whiten @ U[:, 0]
    return Coverage(amplification, direction / direction.norm())
