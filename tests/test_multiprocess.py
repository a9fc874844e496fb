"""Past one process: two JAX processes (jax.distributed, CPU, gloo) of 2 devices each run a
population and a sweep bit-identical to one process of 4 devices (tests/multiprocess_worker.py)."""

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).parents[1]
WORKER = Path(__file__).with_name("multiprocess_worker.py")
TIMEOUT_S = 300  # all three together; ~30 s on 2 idle cores


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _load(path):
    """``(leaf paths, {(leaf, first row, end row): array})``: the shards one process wrote."""
    with np.load(path) as f:
        return list(f["paths"]), {tuple(map(int, k.split(":"))): f[k] for k in f.files if k != "paths"}


def _assemble(files):
    """``{leaf path: array}`` from the shards of every file: the rows tile the arm axis with no
    gap or overlap, and copies of one shard (a replicated leaf) are equal."""
    names, pieces = files[0][0], {}
    for n, shards in files:
        assert n == names
        for at, data in shards.items():
            np.testing.assert_array_equal(pieces.setdefault(at, data), data, err_msg=f"copies of {names[at[0]]}")
    out = {}
    for i, name in enumerate(names):
        parts = sorted(((a, b), d) for (j, a, b), d in pieces.items() if j == i)
        assert [a for (a, _), _ in parts] == [0] + [b for (_, b), _ in parts[:-1]], (name, [r for r, _ in parts])
        out[name] = np.concatenate([d for _, d in parts]) if len(parts) > 1 else parts[0][1]
    return out


def _assert_bits_equal(multi, single):
    """Same leaves, dtypes, shapes and bytes (NaN payloads and the sign of zero included)."""
    assert list(multi) == list(single)
    for name, want in single.items():
        got = multi[name]
        assert (got.dtype, got.shape) == (want.dtype, want.shape), name
        if got.tobytes() != want.tobytes():
            np.testing.assert_array_equal(got, want, err_msg=name)  # shows where the values differ
            raise AssertionError(f"{name}: equal values, different bits (a zero's sign or a NaN's payload)")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """``{"multi": dir, "single": dir}``: the two processes' files and the one process's."""
    out = tmp_path_factory.mktemp("multiprocess")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    port = _free_port()
    two = [str(out / "multi"), "--devices", "2", "--processes", "2", "--port", str(port)]
    cmds = {f"multi{i}": [*two, "--process-id", str(i)] for i in range(2)}
    cmds["single"] = [str(out / "single"), "--devices", "4"]
    procs = {}
    for name, args in cmds.items():
        # output to files: a pipe nobody reads while waiting on the peers could fill and block a worker
        with open(out / f"{name}.log", "w") as log:
            procs[name] = subprocess.Popen(
                [sys.executable, str(WORKER), *args], cwd=ROOT, env=env, stdout=log, stderr=log
            )
    deadline = time.monotonic() + TIMEOUT_S
    try:
        # a worker that failed leaves its peer waiting on it: stop at the first failure
        while time.monotonic() < deadline and not all(p.poll() == 0 for p in procs.values()):
            if any(p.poll() not in (None, 0) for p in procs.values()):
                break
            time.sleep(0.2)
    finally:
        killed = [n for n, p in procs.items() if p.poll() is None]
        for n in killed:
            procs[n].kill()
        for p in procs.values():
            p.wait()
    logs = {n: (out / f"{n}.log").read_text() for n in procs}
    failed = [n for n, p in procs.items() if p.returncode != 0 or "WORKER_OK" not in logs[n]]
    failed.sort(key=lambda n: n in killed)  # the one that failed first, then the peers it left waiting
    assert not failed, "\n".join(
        f"{n}: rc {procs[n].returncode}{' (killed)' * (n in killed)}\n{logs[n][-4000:]}" for n in failed
    )
    return {"multi": out / "multi", "single": out / "single"}


def _case(runs, case):
    """``(two processes' leaves, one process's leaves, what each of the two wrote)``."""
    files = [_load(p) for p in sorted(runs["multi"].glob(f"{case}_*.npz"))]
    return _assemble(files), _assemble([_load(runs["single"] / f"{case}_0.npz")]), files


@pytest.mark.parametrize("case", ["population", "sweep"])
def test_each_process_holds_its_own_arms(runs, case):
    """Process 0 wrote arms 0-3 and process 1 arms 4-7 of every per-arm leaf, nothing else."""
    multi, _, files = _case(runs, case)
    assert len(files) == 2
    for i, name in enumerate(multi):
        rows = [sorted((a, b) for j, a, b in shards if j == i) for _, shards in files]
        # records constant on the toy plant (`finite`, `modified`): XLA replicates them
        if rows == [[(0, 8)], [(0, 8)]]:
            assert name.startswith("['records']"), name
            continue
        assert rows == [[(0, 2), (2, 4)], [(4, 6), (6, 8)]], (name, rows)


def test_population_equals_one_process(runs):
    """A learning population's per-device loop (shard_map, 2 calls): final state and records bit-identical."""
    multi, single, _ = _case(runs, "population")
    rec = {k: single[f"['records'].{k}"] for k in ("label", "updated")}
    assert rec["label"].sum() > 0 and rec["updated"].sum() > 0, "no label or update: nothing learned to compare"
    _assert_bits_equal(multi, single)


def test_sweep_equals_one_process(runs):
    """A sweep (2 stacked configs x the same 4 arms, placed per process): state and records bit-identical."""
    multi, single, _ = _case(runs, "sweep")
    label = single["['records'].label"]
    assert not np.array_equal(label[:4], label[4:]), "both configs gave the same labels: the sweep is not seen"
    _assert_bits_equal(multi, single)
