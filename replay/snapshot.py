"""Replay checkpoints as one .npz file (numpy arrays and a JSON header; never pickle).

Nested dicts are flattened to "a/b/c" keys; scalars, lists, empty dicts and the rng state go
to the JSON header (an empty dict stays in it: a replay stopped before its first insert writes
empty counters and must find them again). Written with `atomic_write` (temporary file, fsync,
rename), straight into the file: no copy of B_o in memory.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from bher.replay.episode_log import atomic_write

_META = "__meta__"


def _flatten(tree: dict[str, Any], prefix: str, arrays: dict[str, np.ndarray],
             meta: dict[str, Any]) -> None:
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, np.ndarray):
            arrays[name] = value
        elif isinstance(value, dict) and value and not key.endswith("rng"):  # rng: JSON
            _flatten(value, f"{name}/", arrays, meta)
        else:
            meta[name] = value


def save(path: Path, state: dict[str, Any]) -> int:
    arrays: dict[str, np.ndarray] = {}
    meta: dict[str, Any] = {}
    _flatten(state, "", arrays, meta)
    arrays[_META] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    atomic_write(path, lambda fh: np.savez(fh, **arrays))
    return path.stat().st_size


NOT_A_CHECKPOINT = ("it is not a checkpoint the replay wrote (a zip of numpy arrays with a "
                    "JSON header)")


def load(path: Path) -> dict[str, Any]:
    try:
        npz_file = np.load(path, allow_pickle=False)
    except ValueError as exc:
        # numpy takes a file that is not .npy/.npz for a pickle and says so, with advice to
        # load it unsafely: never do that with a file from disk; say what it is instead
        if "pickle" in str(exc).lower():
            raise ValueError(NOT_A_CHECKPOINT) from None
        raise
    if not hasattr(npz_file, "files"):  # a lone .npy array
        raise ValueError(NOT_A_CHECKPOINT)
    with npz_file as npz:
        if _META not in npz.files:
            raise ValueError(f"{NOT_A_CHECKPOINT}: no {_META} header")
        flat: dict[str, Any] = {k: npz[k] for k in npz.files if k != _META}
        flat.update(json.loads(bytes(npz[_META]).decode()))
    tree: dict[str, Any] = {}
    for name, value in flat.items():
        node = tree
        *parents, leaf = name.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return tree
