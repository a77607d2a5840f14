"""Context inputs (payload, temperature, ...): the values a solve, a validation or an update
takes, checked against the learned ranges, and the solve setups at fixed values.

A model learned with ``p`` context inputs has them as the last ``p`` axes of every PSOM. Targets
that share a value are solved on the PSOMs with the context fixed
(:meth:`~torch_psom.psom.PSOM.at`): each distinct value is a setup of its own, kept for the
values last asked.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence

import torch
from torch import Tensor

from torch_psom._checks import check_inside, check_like, check_tensor
from torch_psom.fit import FitReport
from torch_psom.ik.driver import Setup
from torch_psom.ik.relation import build
from torch_psom.ik.settings import Settings
from torch_psom.psom import PSOM

# How many context values a model keeps its fixed-context setups for.
KEPT_CONTEXTS = 16


def check_contexts(psoms: Sequence[PSOM], contexts: object) -> int:
    """``p``, how many of every PSOM's last axes are context inputs: an int ``>= 0``, each
    PSOM with joint axes besides them, and one domain of the context axes across the PSOMs."""
    if isinstance(contexts, bool) or not isinstance(contexts, int) or contexts < 0:
        raise ValueError(f"contexts: expected an int >= 0, got {contexts!r}")
    if any(p.dim <= contexts for p in psoms):
        raise ValueError(
            f"contexts: every PSOM needs joint axes besides its {contexts} context axes, got "
            f"PSOMs of {[p.dim for p in psoms]} axes"
        )
    if contexts:
        domain = torch.stack(psoms[0].bounds(), -1)[-contexts:]
        for j, p in enumerate(psoms[1:], start=1):
            if not torch.equal(torch.stack(p.bounds(), -1)[-contexts:], domain):
                raise ValueError(
                    f"psoms[{j}]: expected the context axes' domain {domain.tolist()} of psoms[0]"
                )
    return contexts


def check_context(
    context: float | Tensor | None,
    batch: tuple[int, ...],
    ranges: Tensor,
    ref: Tensor,
    inside: bool = True,
) -> Tensor | None:
    """Context values for the targets (or movements) of batch dims ``batch``: ``(N, p)``,
    checked to lie in the learned ``ranges (p, 2)`` (unless ``inside`` is False: the caller
    judges which do; ``p = 0``: a model without context, which takes none: None), in the dtype
    and device of ``ref``. ``context`` is ``(p,)`` for all (a number for one input), ``batch``
    (one input) or ``(*batch, p)``."""
    p = ranges.shape[0]
    if p == 0:
        if context is not None:
            raise ValueError(
                "context: this model was learned without context inputs; fit it with "
                "context= to learn a dependence on payload, temperature, ..."
            )
        return None
    if context is None:
        raise ValueError(
            f"context: this model was learned with {p} context input(s) over "
            f"{ranges.tolist()}: give their values, "
            + ("a number or one per target" if p == 1 else f"({p},) or ({p},) per target")
        )
    if isinstance(context, Tensor):
        check_like("context", context, ref, "the model's buffers")
        values = check_tensor("context", context)
    elif isinstance(context, (int, float)) and not isinstance(context, bool):
        values = torch.tensor(float(context), dtype=ref.dtype, device=ref.device)
        check_tensor("context", values)
    else:
        raise TypeError(f"context: expected a number or a tensor, got {type(context).__name__}")
    count = math.prod(batch)
    if values.shape == (p,) or (p == 1 and values.shape == ()):
        values = values.reshape(1, p).expand(count, p)
    elif p == 1 and tuple(values.shape) == batch:
        values = values.reshape(count, 1)
    elif tuple(values.shape) == (*batch, p):
        values = values.reshape(count, p)
    else:
        shapes = ["a number", "(1,)"] if p == 1 else [f"({p},)"]
        if batch:  # one value per target
            shapes += [str(batch), str((*batch, p))] if p == 1 else [str((*batch, p))]
        raise ValueError(
            f"context: expected one of {', '.join(shapes)} for {p} context input(s), got "
            f"{tuple(values.shape)}"
        )
    if inside:
        check_inside("context", values, ranges, "context input")
    return values


class ContextSetups:
    """The solve setups of a model at fixed context values, the least recently used dropped
    first once ``KEPT_CONTEXTS`` are kept.

    Args:
        psoms: the model's PSOMs, context axes last.
        reports: their fit reports.
        settings: the model's settings.
        right: whether the last PSOM is on the right of the relation.
    """

    def __init__(
        self, psoms: Sequence[PSOM], reports: Sequence[FitReport], settings: Settings, right: bool
    ) -> None:
        self._psoms = list(psoms)
        self._reports = list(reports)
        self._settings = settings
        self._right = right
        self._kept: OrderedDict[tuple[float, ...], Setup] = OrderedDict()

    def at(self, values: Tensor) -> Setup:
        """The setup at context ``values: (p,)``: the PSOMs over the joints only, the context
        axes fixed."""
        key = tuple(values.tolist())
        if key in self._kept:
            self._kept.move_to_end(key)
        else:
            if len(self._kept) >= KEPT_CONTEXTS:
                self._kept.popitem(last=False)
            fixed = [p.at(values) for p in self._psoms]
            relation = build(fixed, 0, self._settings["position_weight"], self._right)
            self._kept[key] = Setup.of(relation, self._reports, self._settings)
        return self._kept[key]

    def groups(self, values: Tensor) -> list[tuple[Setup, Tensor]]:
        """The targets of context ``values (N, p)`` grouped by value: per distinct value its
        setup (:meth:`at`) and the rows ``(r,)`` that have it."""
        unique, which = torch.unique(values, dim=0, return_inverse=True)
        return [(self.at(v), torch.nonzero(which == g).squeeze(1)) for g, v in enumerate(unique)]
