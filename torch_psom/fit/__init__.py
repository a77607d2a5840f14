"""Least squares of a PSOM's reference vectors from measured samples, and the choice of basis.

A PSOM ``w(s) = design(s) @ W`` is linear in its reference vectors ``W``, so fitting it to
samples ``(s_i, y_i)`` is least squares: ``min ||Phi W - Y||^2 (+ ridge ||W||^2)`` with the design
``Phi`` evaluated at the measured ``s_i`` (nothing is snapped to a grid). It takes any set of
movements: an exact grid, a grid with repeats or gaps, jittered or scattered movements.

The package, one job a module:

==============  =================================================================================
module          holds
==============  =================================================================================
reports         ``Axis``, ``Candidate``, ``FitReport`` (frozen), ``Fitted``, ``Session``
bases           the basis options, resolved in one place (``BasisOptions``), and the bases
checks          the log's checks: feasibility, gaps, rank, coverage of the ranges
coverage        how well a log determines a model over its ranges (the amplification)
least_squares   the triangular factor, grid means, fold, refit, leave-one-out, leverages
screening       bad rows: found, named and left out (one mechanism for every fit)
precision       the dtype policy of every diagnostic's limits
selection       ``fit_psom``: one PSOM fitted, its basis chosen by leave-one-out error
==============  =================================================================================
"""

from torch_psom.fit.bases import BasisOptions, basis_of
from torch_psom.fit.checks import Undetermined, range_information
from torch_psom.fit.coverage import Coverage, coverage
from torch_psom.fit.least_squares import (
    MAX_FACTOR,
    fold,
    leverages,
    refit,
    triangular_factor,
)
from torch_psom.fit.reports import Axis, Candidate, FitReport, Fitted, Session
from torch_psom.fit.screening import FarRow, check_outliers, farthest_of, farthest_row, screen
from torch_psom.fit.selection import fit_psom

__all__ = [
    "MAX_FACTOR",
    "Axis",
    "BasisOptions",
    "Candidate",
    "Coverage",
    "FarRow",
    "FitReport",
    "Fitted",
    "Session",
    "Undetermined",
    "basis_of",
    "check_outliers",
    "coverage",
    "farthest_of",
    "farthest_row",
    "fit_psom",
    "fold",
    "leverages",
    "range_information",
    "refit",
    "screen",
    "triangular_factor",
]
