"""Shared benchmark plumbing (impure: timing, printing, files)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import jax
import numpy as np


def facts() -> dict:
    import mujoco

    from dan_jax.runner import environment

    return environment(mujoco=mujoco.__version__)


def timed(fn, *args, repeats: int = 3):
    """Median wall time [s] of ``fn(*args)`` (blocked), after one warm-up call."""
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), ts


def peak_memory_bytes():
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # CPU backends may not report
        return None
    return None if not stats else stats.get("peak_bytes_in_use")


def write(out: str | None, name: str, obj) -> Path | None:
    if out is None:
        return None
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    p = d / name
    tmp = p.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=lambda o: o.item() if hasattr(o, "item") else str(o)))
    os.replace(tmp, p)
    return p
