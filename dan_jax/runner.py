"""Host loop around a compiled rollout — the impure boundary (progress bar, checkpoints, I/O).

:func:`run` calls a jitted ``fn(state, model, params, n_steps)`` (e.g.
:func:`dan_jax.loop.batched`) chunk by chunk, so a long run shows a tqdm bar,
keeps memory bounded (each chunk's records are reduced on the host by
``reduce``), and can be checkpointed and resumed bit-exactly: the state after
each chunk is exactly what the next chunk starts from, saved or not.

Nothing here runs under ``jit``.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys
from typing import Any, Callable

import jax
import numpy as np
from tqdm.auto import tqdm

from dan_jax import checkpoint


def environment(**extra) -> dict:
    """Where a figure was measured: device, versions, date and the command line."""
    dev = jax.devices()[0]
    return {
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', dev.platform)}",
        "n_devices": jax.device_count(),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join(["python"] + sys.argv),
        **extra,
    }


def to_host(tree):
    """Device arrays to NumPy (blocks until they are computed)."""
    return jax.tree.map(np.asarray, tree)


def run(
    fn: Callable,
    state: Any,
    model: Any,
    params: Any,
    n_steps: int,
    chunk: int = 1250,
    reduce: Callable[[Any], Any] | None = to_host,
    checkpoint_dir=None,
    checkpoint_every: int = 1,
    progress: bool = True,
    desc: str = "control steps",
    config: dict | None = None,
    on_chunk: Callable[[int, Any], None] | None = None,
):
    """Run ``n_steps`` control steps in chunks of ``chunk``.

    Args:
      fn: compiled ``(state, model, params, n) -> (state, records)``.
      state, model, params: as ``fn`` takes them (batched over arms as needed).
      n_steps: total steps; must be a multiple of ``chunk``.
      chunk: steps per compiled call (fixes the compiled scan length).
      reduce: maps one chunk's records to what is kept on the host (``None``
        drops them); the list of reduced chunks is returned.
      checkpoint_dir: if given, resume from its latest checkpoint and save the
        state after every ``checkpoint_every`` chunks (never overwriting).
      progress: show a tqdm progress bar.
      config: JSON-able description of the run (hyperparameters, seeds, arm
        set) saved with every checkpoint; resuming from a checkpoint written with
        another config raises ``ValueError`` naming the differing keys (shapes
        are checked anyway, this catches same-shape changes such as ``f_thre``).
      on_chunk: ``(steps_done, state)`` called after every chunk (and its
        checkpoint), e.g. to log, or to stop a run by raising.

    Returns:
      ``(state, kept)`` with ``kept`` the list of ``reduce`` outputs of the chunks
      run in this call (resumed chunks are not re-run).
    """
    if n_steps % chunk:
        raise ValueError(f"n_steps ({n_steps}) must be a multiple of chunk ({chunk})")
    done = 0
    meta = None if config is None else {"config": json.loads(json.dumps(config, default=str))}
    if checkpoint_dir is not None and checkpoint.steps(checkpoint_dir):
        if meta is not None:
            saved = checkpoint.metadata(checkpoint_dir).get("config")
            if saved != meta["config"]:
                keys = sorted(
                    k for k in set(saved or {}) | set(meta["config"]) if (saved or {}).get(k) != meta["config"].get(k)
                )
                raise ValueError(
                    f"checkpoint in {checkpoint_dir} was written with another config "
                    f"(differs in {keys or 'everything'}); refusing to resume from it"
                )
        done, state = checkpoint.restore(checkpoint_dir, state)
        if done > n_steps or done % chunk:
            raise ValueError(f"checkpoint at step {done} does not fit n_steps={n_steps}, chunk={chunk}")
        state = jax.device_put(state)
    kept = []
    bar = tqdm(total=n_steps, initial=done, desc=desc, disable=not progress, unit="step")
    n_chunks_done = 0
    while done < n_steps:
        state, records = fn(state, model, params, chunk)
        if reduce is not None:
            kept.append(reduce(records))
        done += chunk
        n_chunks_done += 1
        bar.update(chunk)
        if checkpoint_dir is not None and (n_chunks_done % checkpoint_every == 0 or done == n_steps):
            checkpoint.save(checkpoint_dir, done, state, meta)
        if on_chunk is not None:
            on_chunk(done, state)
    bar.close()
    return state, kept


def concat(kept: list, axis: int = 1):
    """Join per-chunk NumPy records along the time axis (axis 1 for (arms, T) records)."""
    if not kept:
        return None
    return jax.tree.map(lambda *xs: np.concatenate(xs, axis=axis), *kept)
