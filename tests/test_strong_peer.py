"""The many-arm eager peer (benchmarks/strong_peer.py): a tiny run's figures, and its batched DAN."""

import json
import math
from pathlib import Path

import jax
import numpy as np
import pytest

from dan_jax import network
from dan_jax.testing import load_script

torch = pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[1]


def _script():
    return load_script(ROOT / "benchmarks" / "strong_peer.py")


def test_tiny_run_writes_finite_positive_figures(tmp_path):
    """Two arms, a few steps: every throughput and phase time in the JSON is finite and positive."""
    argv = ["--arms", "2", "--steps", "3", "--warmup", "1", "--physics-repeats", "1", "--pretrain-epochs", "1"]
    _script().main(argv + ["--device", "cpu", "--out", str(tmp_path)])
    res = json.loads((tmp_path / "strong_peer.json").read_text())
    (row,) = res["rows"]
    loop = row["closed_loop"]
    figures = [
        row["physics"]["arm_steps_per_s"],
        loop["arm_steps_per_s"],
        row["overhead_ratio"],
        row["update_all_arms_full_buffer_ms_median"],
        *loop["breakdown_ms_per_step"].values(),
    ]
    assert row["arms"] == 2 and res["command"].endswith("--out " + str(tmp_path))
    assert all(math.isfinite(x) and x > 0 for x in figures), figures


def test_batched_prediction_is_each_arms_eager_dan():
    """Two arms with different networks: the stacked eval-mode forward is peer.py's torch DAN of each arm."""
    from sims.peer import dan_from_flax

    rng = np.random.default_rng(0)
    arms = []
    for i in range(2):
        v = network.init(jax.random.key(i), 10, l_mean=rng.normal(300, 20, 10), l_scale=rng.uniform(10, 30, 10))
        stats = {k: {"mean": rng.normal(0, 1, 64), "var": rng.uniform(0.5, 2, 64)} for k in v["batch_stats"]}
        arms.append({**v, "batch_stats": stats})
    stacked = jax.tree.map(lambda *x: np.stack([np.asarray(a, np.float32) for a in x]), *arms)
    l = rng.normal(300, 20, (2, 7, 10)).astype(np.float32)
    got = _script().BatchedDAN(stacked, "cpu").predict(torch.from_numpy(l)).numpy()
    with torch.no_grad():
        want = np.stack([torch.sigmoid(dan_from_flax(v)(torch.from_numpy(x))).numpy() for v, x in zip(arms, l)])
    assert got.shape == (2, 7) and np.abs(want[0] - want[1]).max() > 1e-3  # two different networks
    np.testing.assert_allclose(got, want, atol=1e-6)
