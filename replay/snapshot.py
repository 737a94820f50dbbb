"""Replay checkpoints as one .npz file (numpy arrays and a JSON header; never pickle).

Nested dicts are flattened to "a/b/c" keys; scalars, lists, empty dicts and the rng state go
to the JSON header (an empty dict stays in it: a replay stopped before its first insert writes
empty counters and must find them again). Written with `atomic_write` (temporary file, fsync,
rename), straight into the file: no copy of B_o in memory.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any, BinaryIO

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
    atomic_write(path, lambda fh: _savez(fh, arrays))
    return path.stat().st_size


WRITE_CHUNK = 1 << 20
"""Bytes per write of an array into the checkpoint (see `_savez`)."""


def _savez(fh: BinaryIO, arrays: dict[str, np.ndarray]) -> None:
    """What `np.savez` writes (an uncompressed zip of .npy files, read back by `np.load`),
    from each array's own memory in 1 MB writes. np.savez copies each array to bytes in 16 MB
    chunks while it holds the GIL: beside the replay's serve thread (the checkpoint writer
    is a thread of it) that held the serve loop for up to 60 ms on busy cores (HandReach,
    docs/scaling.md); a write and its CRC release the GIL."""
    with zipfile.ZipFile(fh, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, arr in arrays.items():
            if not arr.flags.c_contiguous:  # (np.ascontiguousarray would make a 0-d one 1-d)
                arr = arr.copy(order="C")
            with zf.open(f"{name}.npy", "w", force_zip64=True) as out:
                np.lib.format.write_array_header_1_0(
                    out, np.lib.format.header_data_from_array_1_0(arr))
                raw = memoryview(arr.reshape(-1).view(np.uint8))
                for start in range(0, len(raw), WRITE_CHUNK):
                    out.write(raw[start:start + WRITE_CHUNK])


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
