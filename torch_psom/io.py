"""The saved-model format: versioned, checksummed, written atomically.

A file is a dict of plain tensors, numbers and strings that ``torch.load(weights_only=True)``
reads: ``format``, ``version``, ``kind`` (the model class), ``body`` (the model's own content)
and ``sha256``, a digest of the body's tensors (dtype, shape and bytes) and values. It is
written to a temporary file beside the target, flushed to disk and renamed over it, so a crash
mid-save leaves any previous model intact.

Versions: 1 held per PSOM its Lagrange nodes, reference vectors (pose and joints) and ``local``;
2 holds per PSOM its bases' configurations, reference vectors (pose), fit report and factor,
and the model's cuts, joint types and settings; 3 adds the number of context inputs (the last
axes of every PSOM), which a reader of version 2 would take for joints; 4 adds the chain of a
model learned from the end frame alone (which a reader of version 3 would drop, and then
could not update the model); 5 holds a rigid chain as its fixed frames between unit joint axes
(a reader of version 4 would look for twists); 6 adds to the fit reports whether the virtual
robots are a residual model refitted to the log (``residual_kept``: a reader of version 5 would
drop it, and an update would then silently replace them by the chain's) and what changed
against a nominal model. This version reads all
six.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

FORMAT = "torch-psom model"
VERSION = 6


def write(path: str | os.PathLike[str], kind: str, body: dict[str, Any]) -> Path:
    """Write ``body`` (plain data) as a model of ``kind`` to ``path``, atomically."""
    path = Path(path)
    content = {
        "format": FORMAT,
        "version": VERSION,
        "kind": kind,
        "body": body,
        "sha256": checksum(body),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as f:
            torch.save(content, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def read(
    path: str | os.PathLike[str], kind: str, map_location: str | torch.device
) -> tuple[int, dict[str, Any]]:
    """``(version, body)`` of the model of ``kind`` saved at ``path``.

    Raises:
        ValueError: the file is missing, truncated or corrupted (checksum), is not a torch-psom
            model, holds another kind, or was written by a newer version of the format.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"path: no model file at {str(path)!r}")
    try:
        content = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # torch raises many kinds for bad bytes
        raise ValueError(
            f"path: {str(path)!r} is not a readable torch-psom model file (truncated, "
            f"corrupted or another kind of file): {type(error).__name__}: {error}"
        ) from None
    if not isinstance(content, dict) or content.get("format") != FORMAT:
        raise ValueError(f"path: {str(path)!r} is a torch file but not a torch-psom model")
    version = content.get("version")
    if not isinstance(version, int) or not 1 <= version <= VERSION:
        raise ValueError(
            f"path: {str(path)!r} has format version {version!r}; this torch-psom reads "
            f"versions up to {VERSION}: upgrade torch-psom to load it"
        )
    if content.get("kind") != kind:
        raise ValueError(
            f"path: {str(path)!r} holds a {content.get('kind')!r}, not a {kind}; "
            f"load it with {content.get('kind')}.load"
        )
    try:
        if version == 1:  # its checksum covered the PSOMs and the settings
            body = {"psoms": content["psoms"], "settings": content["settings"]}
            intact = content["sha256"] == checksum_v1(body["psoms"], body["settings"])
        else:
            body = content["body"]
            intact = content["sha256"] == checksum(body)
    except (KeyError, TypeError, AttributeError) as error:
        raise ValueError(f"path: {str(path)!r} holds an inconsistent model: {error}") from None
    if not intact:
        raise ValueError(
            f"path: {str(path)!r} holds an inconsistent model: its checksum does not match its "
            "contents (corrupted)"
        )
    return version, body


def checksum(value: Any) -> str:
    """SHA-256 of plain data: tensors by dtype, shape and bytes, everything else by ``repr``,
    dicts in key order."""
    digest = hashlib.sha256()
    _digest(digest, value)
    return digest.hexdigest()


def _digest(digest: Any, value: Any) -> None:
    if isinstance(value, Tensor):
        digest.update(f"tensor{value.dtype}{tuple(value.shape)}".encode())
        digest.update(value.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
    elif isinstance(value, dict):
        digest.update(b"{")
        for key in sorted(value):
            digest.update(repr(key).encode())
            _digest(digest, value[key])
        digest.update(b"}")
    elif isinstance(value, (list, tuple)):
        digest.update(b"[")
        for item in value:
            _digest(digest, item)
        digest.update(b"]")
    else:
        digest.update(repr(value).encode())


def checksum_v1(psoms: list[dict[str, Any]], settings: dict[str, Any]) -> str:
    """The digest of format version 1: per PSOM its node and weight tensors (dtype, shape,
    bytes) and ``local``, then the sorted settings."""
    digest = hashlib.sha256()
    for p in psoms:
        for t in [*p["nodes"], p["weights"]]:
            digest.update(f"{t.dtype}{tuple(t.shape)}".encode())
            digest.update(t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
        digest.update(repr(p["local"]).encode())
    digest.update(repr(sorted(settings.items())).encode())
    return digest.hexdigest()
