"""Checkpoint files that load without running code: `torch.load(path, weights_only=True)` reads them.

A state (nested dicts, lists and tuples of tensors, numpy arrays, numbers, strings, None) is saved
with each numpy array stored as a tensor under a tag, so the file holds only what torch's weights-only
unpickler accepts; `load` refuses anything else (a pickle that would import or call code) with
`UnsafeCheckpoint`, and gives the numpy arrays back as numpy arrays.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

_NUMPY = "__numpy__"


class UnsafeCheckpoint(ValueError):
    """A file that is not a weights-only checkpoint (it would need to run code to load)."""


def _pack(obj: Any) -> Any:
    import torch

    if isinstance(obj, np.ndarray):
        return {_NUMPY: torch.from_numpy(np.ascontiguousarray(obj).copy())}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: _pack(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_pack(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_pack(v) for v in obj)
    return obj


def _unpack(obj: Any) -> Any:
    if isinstance(obj, dict):
        if set(obj) == {_NUMPY}:
            return obj[_NUMPY].numpy()
        return {k: _unpack(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_unpack(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_unpack(v) for v in obj)
    return obj


def save(state: Any, path: Path) -> Path:
    """Writes `state` atomically (a crash mid-write leaves the previous file)."""
    import torch

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(_pack(state), tmp)
    tmp.replace(path)
    return path


def load(path: Path, map_location: Any = None) -> Any:
    """The state saved at `path`; UnsafeCheckpoint for a file that would run code to load."""
    import torch

    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        text = str(e)
        if "weights_only" in text or "Unsupported global" in text or "WeightsUnpickler" in text:
            why = next((line.strip() for line in text.splitlines() if "Unsupported" in line), "")
            raise UnsafeCheckpoint(f"{path} is not a weights-only checkpoint; refusing to unpickle it "
                                   f"(it could run code){': ' + why[:160] if why else ''}") from None
        raise
    return _unpack(state)
