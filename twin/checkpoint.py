"""Saving nested run state (dicts of arrays, numbers and generator states) without pickle.

Arrays go into one ``.npz`` file, everything else (numbers, strings, the
integer states of the random generators) into JSON beside it; a state tree
round-trips exactly. Files are written to a temporary name and moved into
place, so an interrupted write never leaves a half checkpoint; the previous
checkpoint is kept beside the newest, for a newest that is damaged later.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from twin.errors import TwinError
from twin.results import MARKER, is_own, remove_own, require_own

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


class CheckpointError(TwinError, ValueError):
    """A checkpoint file that is missing, truncated or corrupt; the message names the file."""


def save_state(directory: str | Path, state: Any, *, keep_previous: bool = False) -> Path:
    """Write ``state`` into ``directory``; ``keep_previous``: keep the copy it replaces as ``.old``.

    The new copy is written complete under ``<directory>.tmp`` and moved into
    place, so at every moment a whole copy exists: ``directory``, or ``.old``
    (where a crash hit between the two moves). Each folder carries twin's
    marker (:mod:`twin.results`); a folder of these names without it is
    never written over or removed.
    """
    directory = Path(directory)
    tmp = directory.with_name(directory.name + ".tmp")
    old = directory.with_name(directory.name + ".old")
    for folder in (tmp, directory, old):
        require_own(folder)
    remove_own(tmp)
    tmp.mkdir(parents=True)
    (tmp / MARKER).write_text("written by twin: a checkpoint of a run; twin removes it when "
                              "the run ends\n", encoding="utf-8")
    arrays: dict[str, np.ndarray] = {}
    tree = _split(state, arrays, "")
    # numpy's stub gives savez a keyword allow_pickle: bool, which a **dict of arrays "could" fill
    np.savez(tmp / "arrays.npz", **arrays)  # type: ignore[arg-type]
    (tmp / "state.json").write_text(json.dumps(tree), encoding="utf-8")
    if directory.exists():
        remove_own(old)
        os.replace(directory, old)
    os.replace(tmp, directory)
    if not keep_previous:
        remove_own(old)
    return directory


def load_state(directory: str | Path, log=None) -> Any:
    """Read what :func:`save_state` wrote; a missing or broken copy falls back to ``.old``.

    ``log`` is told when the fallback is taken and why. Raises
    ``FileNotFoundError`` where neither copy exists, and :class:`CheckpointError`
    naming each file and what is wrong with it where neither is whole.
    """
    directory = Path(directory)
    old = directory.with_name(directory.name + ".old")
    if not directory.exists() and not old.exists():
        raise FileNotFoundError(f"no checkpoint in {directory}")
    try:
        return _read(directory)
    except CheckpointError as first:
        if not old.exists():
            raise
        try:
            state = _read(old)
        except CheckpointError as second:
            raise CheckpointError(f"{first}; and the previous copy: {second}") from None
        if log is not None:
            log(f"{first}; using the previous checkpoint, {old}")
        return state


def _read(directory: Path) -> Any:
    if not directory.is_dir():
        raise CheckpointError(f"{directory}: missing")
    if not is_own(directory):
        raise CheckpointError(f"{directory}: not a checkpoint twin wrote (no {MARKER})")
    path = directory / "state.json"
    try:
        tree = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing") from None
    except (OSError, ValueError) as exc:          # JSONDecodeError, UnicodeDecodeError
        raise CheckpointError(f"{path}: truncated or corrupt ({exc})") from None
    path = directory / "arrays.npz"
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        return _join(tree, arrays)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing") from None
    except (OSError, ValueError, EOFError, KeyError, TypeError, zipfile.BadZipFile) as exc:
        raise CheckpointError(f"{path}: truncated or corrupt ({type(exc).__name__}: "
                              f"{exc})") from None


def remove_checkpoints(directory: str | Path) -> None:
    """Remove the checkpoint folders of ``directory`` twin wrote (see :mod:`twin.results`)."""
    directory = Path(directory)
    for suffix in ("", ".old", ".tmp"):
        remove_own(directory.with_name(directory.name + suffix))
