"""The precision of fits and of their diagnostics: one policy, in one place.

Every fit computes in float64, whatever the dtype of the log: a float32 log is cast up, fitted,
and the model cast back to float32 (its rounding is then float32's evaluation, not a float32
least squares over a basis whose design condition reaches 1e7, nor a diagnostic that mistakes
float32's rounding for a direction the log leaves undetermined). So every diagnostic (the rank
of a design, a sample's leverage, a bad row's residual, the coverage of a log) judges the log
in float64, and each limit here is float64's.
"""

from __future__ import annotations

import math

import torch

# The dtype every fit and diagnostic computes in.
FIT_DTYPE = torch.float64
_EPS = torch.finfo(FIT_DTYPE).eps
# Residual components below this (metres, unit rotation entries: a micrometre, 0.2
# arcseconds) are below any pose sensor's resolution, no sample's fault.
ROW_FLOOR = 1e-6
# A sample of leverage at least this is interpolated by the fit: its leave-one-out residual is
# undefined.
LEVERAGE_LIMIT = 1 - 1e-8
# An amplification above this (0.01 / sqrt(eps): 7e5) is a direction the log does not
# determine: rounding decides it.
UNDETERMINED_AMPLIFICATION = 0.01 / math.sqrt(_EPS)
# Eigenvalues of a model's range information below this fraction of its largest are a gauge
# (directions that change no output anywhere).
GAUGE = 1e-10
