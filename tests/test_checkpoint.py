"""Saved state: damaged or mismatched checkpoints are refused and never overwritten; killed runs resume bit-exactly."""

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp
import pytest

from dan_jax import OnlineParams, checkpoint, network, online, runner
from dan_jax import testing as R

M = 4
# orbax/tensorstore leave an asyncio callback behind after a failed read; it is noise.
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")


def learner_state(m=M, n_max=20, seed=0):
    """A small state with every kind of leaf a run saves: floats, ints, bools, a PRNG key."""
    v = network.init(jax.random.key(seed), m)
    s = online.init(jax.random.key(seed + 1), v, OnlineParams(n_max=n_max, batch_size=5))
    return s._replace(buffer_l=s.buffer_l + jnp.arange(n_max * m, dtype=jnp.float32).reshape(n_max, m) + seed)


def files(directory) -> dict:
    """Every file under ``directory`` and a hash of its bytes."""
    d = Path(directory)
    return {
        str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.rglob("*")) if p.is_file()
    }


def data_files(step_dir: Path) -> list[Path]:
    """orbax's array data files of one checkpoint, largest first."""
    return sorted(
        (p for p in step_dir.rglob("*") if p.is_file() and p.parent.name == "d"), key=lambda p: -p.stat().st_size
    )


@pytest.fixture
def saved(tmp_path):
    s = learner_state()
    checkpoint.save(tmp_path, 7, s)
    return tmp_path, s


def test_roundtrip_is_bit_exact(saved):
    """Restore gives back every leaf, PRNG key included, bit for bit."""
    d, s = saved
    step, r = checkpoint.restore(d, learner_state(seed=5))
    assert step == 7
    R.assert_trees_equal(s, r)


def test_zero_size_leaves_roundtrip(tmp_path):
    """Leaves with no elements (an MJX arm's empty activation vector) save and restore."""
    s = {"act": jnp.zeros((4, 0)), "qpos": jnp.arange(3.0), "empty_int": jnp.zeros((0,), jnp.int32)}
    checkpoint.save(tmp_path, 1, s)
    R.assert_trees_equal(checkpoint.restore(tmp_path, s)[1], s)


def test_digest_tells_one_flipped_bit_and_reads_prng_keys():
    """digest is equal for equal trees (keys included) and changes with one flipped bit."""
    s = learner_state(seed=5)
    assert checkpoint.digest(s) == checkpoint.digest(learner_state(seed=5))
    assert checkpoint.digest(s) != checkpoint.digest(learner_state(seed=6))
    x = jnp.arange(4.0)
    flipped = jax.lax.bitcast_convert_type(jax.lax.bitcast_convert_type(x, jnp.int32).at[2].add(1), jnp.float32)
    assert checkpoint.digest({"x": x}) != checkpoint.digest({"x": flipped})
    assert checkpoint.digest({"k": jax.random.key(0)}) == checkpoint.digest(
        {"k": jax.random.key_data(jax.random.key(0))}
    )


@pytest.mark.parametrize("like,what", [(dict(m=M + 1), "muscle count"), (dict(n_max=30), "buffer size")])
def test_mismatched_state_is_refused_and_untouched(saved, like, what):
    """A checkpoint of another muscle count or buffer size is refused by its fingerprint; files unchanged."""
    d, _ = saved
    before = files(d)
    with pytest.raises(ValueError, match="does not match the expected state"):
        checkpoint.restore(d, learner_state(**like))
    assert files(d) == before, what


def truncate(step_dir: Path) -> None:
    """Cut every array data file in half (a copy or a disk that stopped midway)."""
    for f in data_files(step_dir):
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])


def test_truncated_data_is_refused(saved):
    """Data files cut in half are refused with a clear error, and nothing is rewritten."""
    d, s = saved
    truncate(d / "step_7")
    before = files(d)
    with pytest.raises(ValueError, match="truncated or corrupted|corrupted"):
        checkpoint.restore(d, s)
    assert files(d) == before


def test_truncated_fingerprint_is_refused(saved):
    """A cut-off dan_jax.json is refused as unreadable."""
    d, s = saved
    meta = d / "step_7" / "dan_jax.json"
    meta.write_text(meta.read_text()[:20])
    with pytest.raises(ValueError, match="unreadable"):
        checkpoint.restore(d, s)


def test_flipped_bytes_are_refused(saved):
    """Bytes flipped inside a data file are caught (by orbax or by the saved SHA-256)."""
    d, s = saved
    f = data_files(d / "step_7")[0]
    b = bytearray(f.read_bytes())
    mid = len(b) // 2
    b[mid : mid + 8] = bytes(x ^ 0xFF for x in b[mid : mid + 8])
    f.write_bytes(bytes(b))
    with pytest.raises(ValueError, match="corrupted"):
        checkpoint.restore(d, s)


def test_consistent_but_foreign_data_is_refused(tmp_path):
    """Valid orbax data of another state swapped in under the fingerprint is caught by the digest."""
    a, b = tmp_path / "a", tmp_path / "b"
    checkpoint.save(a, 1, learner_state(seed=0))
    checkpoint.save(b, 1, learner_state(seed=3))  # same shapes, other values
    meta = (a / "step_1" / "dan_jax.json").read_bytes()
    os.rename(a / "step_1", tmp_path / "old")
    os.rename(b / "step_1", a / "step_1")
    (a / "step_1" / "dan_jax.json").write_bytes(meta)
    with pytest.raises(ValueError, match="SHA-256"):
        checkpoint.restore(a, learner_state())


def test_save_never_overwrites(saved):
    """Saving a step that exists raises and leaves the good checkpoint byte for byte."""
    d, s = saved
    before = files(d)
    with pytest.raises(FileExistsError):
        checkpoint.save(d, 7, learner_state(seed=9))
    assert files(d) == before


def test_crash_after_data_before_fingerprint(saved, monkeypatch):
    """A save that dies after orbax wrote its data leaves no listed checkpoint; the next save of that step works."""
    d, s = saved
    before = files(d)
    with monkeypatch.context() as mp:
        mp.setattr(checkpoint, "digest", lambda tree: (_ for _ in ()).throw(RuntimeError("power cut")))
        with pytest.raises(RuntimeError):
            checkpoint.save(d, 8, learner_state(seed=1))
    assert checkpoint.steps(d) == [7]
    assert {k: v for k, v in files(d).items() if k.startswith("step_7/")} == before
    checkpoint.save(d, 8, learner_state(seed=1))  # the half-written folder is moved aside, not in the way
    assert checkpoint.steps(d) == [7, 8] and (d / "step_8.incomplete").is_dir()
    R.assert_trees_equal(checkpoint.restore(d, s)[1], learner_state(seed=1))


def test_crash_inside_orbax_leaves_no_checkpoint(saved, monkeypatch):
    """If orbax itself fails mid-save, the step is not listed and the older checkpoint restores."""
    d, s = saved
    monkeypatch.setattr(
        ocp.StandardCheckpointer, "save", lambda self, *a, **k: (_ for _ in ()).throw(OSError("disk full"))
    )
    with pytest.raises(OSError):
        checkpoint.save(d, 9, learner_state(seed=2))
    assert checkpoint.steps(d) == [7]
    R.assert_trees_equal(checkpoint.restore(d, s)[1], s)


# --- killed runs (toy closed loop) --------------------------------------------------------------------

CONFIG = {"f_thre": 200.0, "seed": 11}


@pytest.fixture(scope="module", autouse=True)
def child(tmp_path_factory):
    """A run in another process, started when the module starts (it compiles while the other tests run)."""
    d = tmp_path_factory.mktemp("killed")
    script = d / "child.py"
    script.write_text(CHILD.format(ckpt=str(d / "ckpt"), config=CONFIG))
    # PYTHONPATH: the child imports dan_jax from this checkout whether or not it is installed
    root = str(Path(__file__).resolve().parents[1])
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])),
    }
    proc = subprocess.Popen([sys.executable, str(script)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    yield proc, d / "ckpt"
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()


@pytest.fixture(scope="module")
def toy():
    fn, models = R.toy_loop()
    return fn, models, R.toy_states(11)


def run(toy, n_steps, **kw):
    fn, models, s0 = toy
    return runner.run(fn, s0, models, R.TOY_PARAMS, n_steps, chunk=R.TOY_CHUNK, progress=False, **kw)


def test_runner_refuses_other_config(toy, tmp_path):
    """Resuming with another (same-shape) config is refused by name; the checkpoints are untouched."""
    run(toy, R.TOY_CHUNK, checkpoint_dir=tmp_path, config=CONFIG)
    before = files(tmp_path)
    with pytest.raises(ValueError, match="f_thre"):
        run(toy, 2 * R.TOY_CHUNK, checkpoint_dir=tmp_path, config={**CONFIG, "f_thre": 150.0})
    assert files(tmp_path) == before


def test_runner_refuses_corrupted_checkpoint(toy, tmp_path):
    """A damaged latest checkpoint stops the run with a clear error instead of resuming from garbage."""
    run(toy, R.TOY_CHUNK, checkpoint_dir=tmp_path, config=CONFIG)
    truncate(tmp_path / f"step_{R.TOY_CHUNK}")
    before = files(tmp_path)
    with pytest.raises(ValueError, match="corrupted"):
        run(toy, 2 * R.TOY_CHUNK, checkpoint_dir=tmp_path, config=CONFIG)
    assert files(tmp_path) == before


def test_run_stopped_by_an_exception_resumes_bit_exactly(toy, tmp_path):
    """A run that dies right after its 2nd checkpoint resumes to exactly the uninterrupted result."""
    n = 4 * R.TOY_CHUNK
    full, _ = run(toy, n)

    def die(done, state):
        if done == 2 * R.TOY_CHUNK:
            raise KeyboardInterrupt("operator stopped the run")

    with pytest.raises(KeyboardInterrupt):
        run(toy, n, checkpoint_dir=tmp_path, config=CONFIG, on_chunk=die)
    assert checkpoint.steps(tmp_path) == [R.TOY_CHUNK, 2 * R.TOY_CHUNK]
    resumed, kept = run(toy, n, checkpoint_dir=tmp_path, config=CONFIG)
    assert len(kept) == 2
    R.assert_trees_equal(full, resumed)


# The child naps after each chunk's checkpoint to leave the CPU to the other tests; the
# kill can still land anywhere: computing, saving, or napping.
CHILD = """
import time
from dan_jax import testing as R
from dan_jax import runner
fn, models = R.toy_loop()
runner.run(fn, R.toy_states(11), models, R.TOY_PARAMS, R.TOY_CHUNK * 100000, chunk=R.TOY_CHUNK,
           checkpoint_dir={ckpt!r}, config={config!r}, progress=False, on_chunk=lambda done, s: time.sleep(0.2))
"""


def test_sigkilled_run_resumes_from_its_last_checkpoint(toy, child):
    """A run in another process killed with SIGKILL resumes from its last complete checkpoint, bit-exactly."""
    proc, ckpt = child
    try:
        deadline = time.time() + 240
        while len(checkpoint.steps(ckpt)) < 3:
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.time() < deadline, "child made no checkpoints"
            time.sleep(0.05)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    last = checkpoint.steps(ckpt)[-1]
    n = last + 2 * R.TOY_CHUNK
    resumed, kept = run(toy, n, checkpoint_dir=ckpt, config=CONFIG)
    assert len(kept) == 2  # only the steps after the last complete checkpoint ran
    full, _ = run(toy, n)
    R.assert_trees_equal(full, resumed)
