"""A model's saved form (the body :mod:`torch_psom.io` writes, versioned, checksummed): built
from a model, and parsed back into one, older versions migrated.

Version 6 is version 5 whose fit reports say whether a residual was tried and kept
(:attr:`~torch_psom.fit.FitReport.residual`, ``residual_kept``) and what changed against a
nominal model (``changes``); an older report reads as none tried, nothing compared.
Version 5 holds per PSOM its bases' configurations
(:meth:`~torch_psom.basis.Basis.config`), its reference vectors and its least-squares factor,
the model's state (:meth:`~torch_psom.ik.learned.LearnedIK.get_extra_state`: settings, joint
types, the number of context inputs, fit reports), and the chain of a model learned from the
end frame alone (:class:`~torch_psom.ik.chain.LatentChain`: its kind and extra state, its
buffers, a rigid chain's sessions among them, a factor chain's PSOMs), or None. Version 4
held a rigid chain as twists and a home frame: it loads as the chain of unit axes nearest it
(:meth:`~torch_psom.ik.rigid.RigidChain.from_twists`), its virtual robots (what a solve reads)
as saved, without the information an update folds into (that was of the twists).
Version 3 is version 4 without a chain; version 2 is version 3 without context inputs;
version 1 held per PSOM its Lagrange nodes, reference vectors (pose, then the joints) and
``local``, and the settings.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from torch import Tensor

from torch_psom._checks import check_joint_types
from torch_psom.basis import basis_from_config
from torch_psom.fit import FitReport
from torch_psom.ik.chain import FactorChain, LatentChain
from torch_psom.ik.fitting import ModelParts
from torch_psom.ik.rigid import RigidChain
from torch_psom.ik.settings import Settings, check_settings
from torch_psom.pose import POSE_DIM
from torch_psom.psom import PSOM


def body(
    psoms: Sequence[PSOM],
    factors: Sequence[Tensor],
    state: dict[str, Any],
    chain: LatentChain | None,
) -> dict[str, Any]:
    """What :func:`torch_psom.io.write` saves of a model of ``psoms``, their ``factors``, its
    ``state`` (:meth:`~torch_psom.ik.learned.LearnedIK.get_extra_state`) and ``chain``: plain
    tensors (on the CPU), numbers and strings."""
    return {
        "psoms": [
            {**_psom_body(p), "factor": factor.detach().cpu()}
            for p, factor in zip(psoms, factors, strict=True)
        ],
        "state": state,
        "chain": None if chain is None else _chain_body(chain),
    }


def extra_state(
    settings: Settings, joint_types: Sequence[str], contexts: int, reports: Sequence[FitReport]
) -> dict[str, Any]:
    """What ``state_dict()`` carries of a model beside its buffers
    (:meth:`~torch_psom.ik.learned.LearnedIK.get_extra_state`): its settings, joint types,
    number of context inputs and fit reports, as plain numbers and strings."""
    return {
        **settings,
        "joint_types": list(joint_types),
        "contexts": contexts,
        "reports": [r.to_dict() for r in reports],
    }


def settings_of(state: dict[str, Any]) -> Settings:
    """The settings an :func:`extra_state` holds, checked (the defaults where it has none)."""
    return check_settings({k: state[k] for k in Settings.__annotations__ if k in state})


def _psom_body(psom: PSOM) -> dict[str, Any]:
    return {"bases": [b.config() for b in psom.axes], "weights": psom.weights.detach().cpu()}


def _psom_of(body: dict[str, Any]) -> PSOM:
    dtype = body["weights"].dtype
    return PSOM([basis_from_config(c, dtype) for c in body["bases"]], body["weights"])


def _chain_body(chain: LatentChain) -> dict[str, Any]:
    buffers = {name: t.detach().cpu() for name, t in chain.named_buffers(recurse=False)}
    factors = chain.psoms if isinstance(chain, FactorChain) else []
    return {**chain.get_extra_state(), **buffers, "factors": [_psom_body(p) for p in factors]}


def _chain_of(body: dict[str, Any], joint_types: Sequence[str]) -> LatentChain:
    columns = [slice(int(a), int(b)) for a, b in body["columns"]]
    weight = float(body["position_weight"])
    if body["kind"] == "factors":
        factors = [_psom_of(f) for f in body["factors"]]
        return FactorChain(factors, columns, int(body["contexts"]), weight, body["information"])
    if "links" in body:
        sessions = {k: body[k] for k in ("bases", "tools", "labels") if k in body}
        return RigidChain(body["links"], body["centre"], body["joint_types"], weight,
                          body["information"], **sessions)  # fmt: skip
    # Version 4: twists and a home frame; their information is of the twists.
    none = body["home"].new_zeros(0, 0)
    return RigidChain.from_twists(body["twists"], body["home"], body["centre"], joint_types,
                                  weight, none)  # fmt: skip


def parse(version: int, saved: dict[str, Any]) -> ModelParts:
    """The parts of the model that ``saved`` (the body of a file of format ``version``)
    holds, on the CPU.

    Raises:
        KeyError, TypeError, ValueError, AttributeError: the body is inconsistent.
    """
    if version == 1:  # Lagrange nodes; reference vectors (pose, then the joints)
        psoms = [PSOM(p["nodes"], p["weights"][..., :POSE_DIM], p["local"]) for p in saved["psoms"]]
        types = check_joint_types(None, sum(p.dim for p in psoms))
        return ModelParts(psoms, [], None, types, 0, check_settings(saved["settings"]))
    state = saved["state"]
    chain = saved.get("chain")  # versions 2 and 3 have none
    contexts = int(state.get("contexts", 0))
    psoms = [_psom_of(p) for p in saved["psoms"]]
    return ModelParts(
        psoms,
        [FitReport.from_dict(r) for r in state["reports"]],
        [p["factor"] for p in saved["psoms"]],
        check_joint_types(state["joint_types"], sum(p.dim - contexts for p in psoms)),
        contexts,
        settings_of(state),
        None if chain is None else _chain_of(chain, state["joint_types"]),
    )
