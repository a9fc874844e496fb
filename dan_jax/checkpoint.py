"""Save and restore run state with orbax-checkpoint (impure: file I/O, never under jit).

A checkpoint is a folder ``<dir>/step_<N>`` written by orbax (which writes to a
temporary folder and renames it when complete) plus a ``dan_jax.json`` fingerprint
of every leaf's shape and dtype and a SHA-256 digest of the saved bytes, written
last (temporary file, then rename): only a folder with it counts as a checkpoint,
so a crash at any point never leaves a partial checkpoint that :func:`steps` lists.
Restoring checks the fingerprint against the state you expect and refuses a
mismatch (other muscle count, other buffer size, other arm count) with a clear
``ValueError``, and refuses data whose digest differs (a truncated or corrupted
file). Complete checkpoints are never overwritten or deleted; an incomplete folder
left by a crash under the name being saved is moved aside to
``step_<N>.incomplete[.k]`` (kept, never deleted) so a resumed run can save again.

PRNG keys are stored as their raw key data and re-wrapped on restore, so a resumed
run continues bit-exactly.

Example::

    >>> import tempfile, jax.numpy as jnp
    >>> from dan_jax import checkpoint
    >>> d = tempfile.mkdtemp()
    >>> path = checkpoint.save(d, 3, {"w": jnp.ones(2)})
    >>> checkpoint.restore(d, {"w": jnp.zeros(2)})[1]["w"].tolist()
    [1.0, 1.0]
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

_META = "dan_jax.json"
_STEP = re.compile(r"^step_(\d+)$")


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _to_saveable(tree):
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def _payload(tree) -> dict:
    """The leaves orbax stores: ``{"00007": array}`` by leaf index, zero-size leaves left out
    (orbax refuses to save them, e.g. ``mjx.Data.act`` of an arm without activations;
    they carry no data and are rebuilt from the expected state's shapes)."""
    leaves = jax.tree.leaves(_to_saveable(tree))
    return {f"{i:05d}": x for i, x in enumerate(leaves) if np.size(x) > 0}


def _fingerprint(tree) -> list[list]:
    leaves = jax.tree.leaves(_to_saveable(tree))
    return [[list(np.shape(x)), str(np.asarray(x).dtype if not hasattr(x, "dtype") else x.dtype)] for x in leaves]


def digest(tree) -> str:
    """SHA-256 over every leaf's shape, dtype and bytes, in tree order (host copies).

    Typed PRNG keys count as their key data. Two trees with the same digest are
    bit-identical; it is what a checkpoint stores to catch corruption, and what
    ``benchmarks/determinism.py`` compares across processes.

    >>> digest({"a": jnp.zeros(3)}) == digest({"a": jnp.zeros(3)})
    True
    """
    h = hashlib.sha256()
    for x in jax.tree.leaves(_to_saveable(tree)):
        a = np.ascontiguousarray(np.asarray(x))
        h.update(f"{a.shape}{a.dtype.str};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _move_aside(path: Path) -> None:
    """Rename an incomplete checkpoint folder out of the way (never delete anything)."""
    k = 0
    while True:
        dest = path.with_name(path.name + (".incomplete" if k == 0 else f".incomplete.{k}"))
        if not dest.exists():
            os.replace(path, dest)
            return
        k += 1


def steps(directory) -> list[int]:
    """Complete checkpoints in ``directory``, oldest first."""
    d = Path(directory)
    if not d.is_dir():
        return []
    found = []
    for p in d.iterdir():
        m = _STEP.match(p.name)
        if m and (p / _META).is_file():
            found.append(int(m.group(1)))
    return sorted(found)


def save(directory, step: int, tree: Any, metadata: dict | None = None) -> Path:
    """Write ``tree`` as ``<directory>/step_<step>``; refuses to overwrite a complete one.

    Raises:
      FileExistsError: a complete checkpoint of that step exists (left untouched).
    """
    directory = Path(directory).absolute()
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"step_{int(step)}"
    if path.exists():
        if (path / _META).is_file():
            raise FileExistsError(f"checkpoint {path} exists; refusing to overwrite it")
        _move_aside(path)  # a crash between the data and the fingerprint left it
    saveable = jax.device_get(_payload(tree))
    ckpt = ocp.StandardCheckpointer()
    try:
        ckpt.save(path, saveable)
        ckpt.wait_until_finished()
    finally:
        ckpt.close()
    meta = {
        "step": int(step),
        "format": 2,
        "leaves": _fingerprint(tree),
        "sha256": digest(saveable),
        "user": metadata or {},
    }
    tmp = path / (_META + ".tmp")
    tmp.write_text(json.dumps(meta))
    os.replace(tmp, path / _META)  # the fingerprint marks the checkpoint complete
    return path


def restore(directory, like: Any, step: int | None = None) -> tuple[int, Any]:
    """Restore the latest (or given) step into the structure of ``like``.

    Raises:
      FileNotFoundError: no complete checkpoint.
      ValueError: the checkpoint's leaves differ from ``like``'s, or it is corrupt.
    """
    available = steps(directory)
    if not available:
        raise FileNotFoundError(f"no complete checkpoint in {directory}")
    step = available[-1] if step is None else int(step)
    if step not in available:
        raise FileNotFoundError(f"no checkpoint step_{step} in {directory} (have {available})")
    path = Path(directory).absolute() / f"step_{step}"
    try:
        meta = json.loads((path / _META).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"checkpoint {path} has an unreadable {_META}: {e}") from e
    want = _fingerprint(like)
    if meta.get("leaves") != want:
        have = meta.get("leaves", [])
        diff = next((i for i, (a, b) in enumerate(zip(have, want)) if a != b), min(len(have), len(want)))
        raise ValueError(
            f"checkpoint {path} does not match the expected state: {len(have)} leaves vs {len(want)}, "
            f"first difference at leaf {diff}: saved {have[diff] if diff < len(have) else None}, "
            f"expected {want[diff] if diff < len(want) else None}"
        )
    flat = meta.get("format", 1) >= 2  # format 1: the tree itself (older checkpoints)
    spec = lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype)  # noqa: E731
    target = jax.tree.map(spec, _payload(like) if flat else _to_saveable(like))
    ckpt = ocp.StandardCheckpointer()
    try:
        raw = ckpt.restore(path, target)
    except Exception as e:  # orbax raises many types for damaged files
        raise ValueError(f"checkpoint {path} could not be read (truncated or corrupted?): {e}") from e
    finally:
        ckpt.close()
    if "sha256" in meta and digest(raw) != meta["sha256"]:
        raise ValueError(f"checkpoint {path} is corrupted: its data does not match the SHA-256 digest saved with it")
    if flat:
        leaves, treedef = jax.tree.flatten(_to_saveable(like))
        raw = treedef.unflatten([raw.get(f"{i:05d}", np.zeros(np.shape(x), x.dtype)) for i, x in enumerate(leaves)])
    restored = jax.tree.map(
        lambda r, x: (
            jax.random.wrap_key_data(jnp.asarray(r), impl=jax.random.key_impl(x)) if _is_key(x) else jnp.asarray(r)
        ),
        raw,
        like,
    )
    return step, restored


def metadata(directory, step: int | None = None) -> dict:
    """The user metadata saved with a checkpoint."""
    available = steps(directory)
    if not available:
        raise FileNotFoundError(f"no complete checkpoint in {directory}")
    step = available[-1] if step is None else step
    path = Path(directory) / f"step_{step}" / _META
    try:
        return json.loads(path.read_text())["user"]
    except (OSError, json.JSONDecodeError, KeyError) as e:
        raise ValueError(f"checkpoint {path.parent} has an unreadable {_META}: {e}") from e
