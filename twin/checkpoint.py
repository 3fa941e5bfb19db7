"""Saving nested run state (dicts of arrays, numbers and generator states) without pickle.

Arrays go into one ``.npz`` file, everything else (numbers, strings, the
integer states of the random generators) into JSON beside it; a state tree
round-trips exactly. Files are written to a temporary name and moved into
place, so an interrupted write never leaves a half checkpoint.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

_ARRAY = "__array__"
_TUPLE = "__tuple__"


def _split(obj: Any, arrays: dict[str, np.ndarray], path: str) -> Any:
    if isinstance(obj, np.ndarray):
        key = f"a{len(arrays)}"
        arrays[key] = obj
        return {_ARRAY: key}
    if isinstance(obj, dict):
        for k in obj:
            if not isinstance(k, str):
                raise TypeError(f"state key {k!r} at {path or 'top'} is not a string")
        return {k: _split(v, arrays, f"{path}.{k}") for k, v in obj.items()}
    if isinstance(obj, tuple):
        return {_TUPLE: [_split(v, arrays, f"{path}[{i}]") for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_split(v, arrays, f"{path}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"cannot save a {type(obj).__name__} at {path or 'top'} in a checkpoint")


def _join(obj: Any, arrays) -> Any:
    if isinstance(obj, dict):
        if _ARRAY in obj:
            return arrays[obj[_ARRAY]]
        if _TUPLE in obj:
            return tuple(_join(v, arrays) for v in obj[_TUPLE])
        return {k: _join(v, arrays) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_join(v, arrays) for v in obj]
    return obj


def save_state(directory: str | Path, state: Any) -> Path:
    """Write ``state`` into ``directory`` (created; replaced atomically if it exists)."""
    directory = Path(directory)
    tmp = directory.with_name(directory.name + ".tmp")
    if tmp.exists():
        _remove_tree(tmp)
    tmp.mkdir(parents=True)
    arrays: dict[str, np.ndarray] = {}
    tree = _split(state, arrays, "")
    np.savez(tmp / "arrays.npz", **arrays)
    (tmp / "state.json").write_text(json.dumps(tree), encoding="utf-8")
    old = directory.with_name(directory.name + ".old")
    if directory.exists():
        if old.exists():
            _remove_tree(old)
        os.replace(directory, old)
    os.replace(tmp, directory)
    if old.exists():
        _remove_tree(old)
    return directory


def load_state(directory: str | Path) -> Any:
    """Read what :func:`save_state` wrote (falls back to the previous copy of an interrupted save)."""
    directory = Path(directory)
    if not (directory / "state.json").is_file():
        old = directory.with_name(directory.name + ".old")
        if (old / "state.json").is_file():
            directory = old
        else:
            raise FileNotFoundError(f"no checkpoint in {directory}")
    tree = json.loads((directory / "state.json").read_text(encoding="utf-8"))
    with np.load(directory / "arrays.npz", allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    return _join(tree, arrays)


def _remove_tree(path: Path) -> None:
    for p in sorted(path.rglob("*"), reverse=True):
        p.rmdir() if p.is_dir() else p.unlink()
    path.rmdir()
