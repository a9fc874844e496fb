"""The eager peer for many arms: the paper's loop as a PyTorch user would write it for N arms.

What is compared
----------------
``benchmarks/peer.py`` runs the paper's closed loop for ONE arm, one step at a time; its
docstring lists the algorithm and every constant. This script runs the same algorithm, with
the same constants, arm and kind of commands, for N arms at once, batched the way a PyTorch
user would batch it:

* physics: N arms of MuJoCo C, one ``MjData`` each on the ``MjModel`` of
  ``sims.mjcf.prepare()`` (shared, read only), split into one contiguous chunk of arms per
  worker thread (``--physics-threads``, default one per core). Each substep is peer.py's
  (``mj_step1``, muscle law, ``ctrl = -force``, ``mj_step2``): the chunks run ``mj_step1``
  of all arms in parallel (``mj_step1``/``mj_step2`` release the GIL), then the NumPy
  muscle law (``sims.mjc.Physics.muscle``) runs ONCE over all N arms' tendon lengths, then
  the chunks set ``ctrl`` and run ``mj_step2`` (fused with the next substep's ``mj_step1``:
  5 threaded stages per control step). (``mujoco.rollout`` steps precomputed controls: it
  has no hook for a muscle law that reads each substep's tendon lengths.) Measured tension
  = last substep's tension + N(0, 1 N) noise.
* DAN: every arm has its own network, as in ``dan_jax``. The N networks' parameters are
  stacked tensors (leading axis: the arm), each layer one ``torch.baddbmm`` over the arms
  taking part, BatchNorm written out: running statistics for predictions (eval mode),
  batch statistics and ``nn.BatchNorm1d``'s running-average update when training.
* prediction: one batched forward of all N arms' ``l_ref`` per control step.
* modification: only for the flagged arms (h(l_ref) > 0.1), all of them in one batch: per
  iteration one autograd gradient of the summed per-arm losses, the 10 candidates of every
  flagged arm in one forward. An arm whose best candidate does not lower L leaves the batch:
  it would stay put in every later iteration (same gradient, same candidates), so the result
  is that of peer.py's 30 fixed iterations.
* safety mechanism and label: NumPy over the (N, m) tensions.
* online learning: the keep rule over all arms at once, (N, 100, m) ring buffers; the update
  runs only for the arms whose learner triggered, in one batch: each arm its own shuffle,
  mini-batches of 10 (the last wrapped around), 3 epochs; an arm with fewer rows leaves the
  batch after its last mini-batch. Momentum SGD is written out per arm (``torch.optim``
  over the stacked tensors would keep moving untriggered arms by their momentum).

Fair, as peer.py: same algorithm and constants; arm ``i`` gets the random-motion commands
of seed ``seed + i`` (arm 0's are peer.py's), generated ONCE up front in JAX and not timed;
every arm's initial DAN is copied from the JAX DAN pretrained on the geometric model; the
peer branches (modification only for flagged arms, updates only for triggered ones),
where the jitted, vmapped ``dan_jax`` path computes masked work.

Device: the DAN runs on ``cuda`` if available (``--device auto``), else on the CPU; the
physics always runs in CPU threads, so every control step moves the commands sent to the
host and the labels back.

Measured (time.perf_counter, after a warm-up on throw-away arms), for each ``--arms`` N,
as arm-steps/s = N x ``--steps`` / time:

* physics only: MuJoCo C substeps + muscle law, commands sent as is (median of repeats);
* closed loop: everything on, with a per-phase breakdown [ms per control step]
  (predict, modify, physics, safety, learn_keep, learn_update);
* one batched update of all N arms on full buffers [ms] (short runs may trigger none).

Usage::

    python benchmarks/strong_peer.py --arms 1 16 64 256 --out runs/strong_peer
    python benchmarks/strong_peer.py --arms 1 16 --steps 200 --pretrain-epochs 5 --device cpu

Writes ``DIR/strong_peer.json``. Needs ``torch`` (benchmark-only extra: ``pip install -e '.[peer]'``).
"""

from __future__ import annotations

import os
import shlex
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import mujoco
import numpy as np

from dan_jax import cli

#: PyTorch, imported by `load_torch` once the command line is checked (an optional extra)
torch = None

PHASES = ("predict", "modify", "physics", "safety", "learn_keep", "learn_update")


def load_torch():
    """PyTorch, imported on first use; exits with one line where it is not installed."""
    global torch
    if torch is None:
        try:
            import torch as t
        except ImportError:
            sys.exit("benchmarks/strong_peer.py needs PyTorch: pip install -e '.[peer]'")
        torch = t
    return torch


# ----------------------------------------------------------------------------- physics (MuJoCo C, threads)


class Arms:
    """N arms of MuJoCo C with the NumPy muscle law: MuJoCo over chunks of arms in threads, the law over all N."""

    def __init__(self, mj_model, info, muscle, theta0, wire0, n_arms: int, seed: int, pool, n_workers: int):
        from sims.mjc import Physics

        arms = [Physics(mj_model, info, muscle, theta0, wire0, seed + i) for i in range(n_arms)]
        self.law = arms[0]  # the muscle constants, the same for every arm
        self.model, self.data = mj_model, [a.d for a in arms]
        # MjData's arrays are views of its buffers: cached once, read and written in place
        self._len = [d.ten_length for d in self.data]
        self._vel = [d.ten_velocity for d in self.data]
        self._ctrl = [d.ctrl for d in self.data]
        self.ten_len = np.empty((n_arms, mj_model.ntendon))
        self.ten_vel = np.empty((n_arms, mj_model.ntendon))
        self.wire = np.stack([a.wire for a in arms])
        self.substeps = info.substeps
        self.rng = np.random.default_rng(seed)
        bounds = np.linspace(0, n_arms, min(n_workers, n_arms) + 1).round().astype(int)
        self.chunks = [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]
        self.pool = pool

    def _stage(self, rows: slice, ctrl, start: bool):
        m = self.model
        for i in range(rows.start, rows.stop):
            d = self.data[i]
            if ctrl is not None:
                self._ctrl[i][:] = ctrl[i]
                mujoco.mj_step2(m, d)  # actuation, constraints, implicitfast integration of the last substep
            if start:
                mujoco.mj_step1(m, d)  # kinematics, tendons, velocities at the current state

    def _all(self, ctrl, start: bool):
        # the main thread takes the first chunk itself: one hand-off fewer per stage
        futures = [self.pool.submit(self._stage, rows, ctrl, start) for rows in self.chunks[1:]]
        self._stage(self.chunks[0], ctrl, start)
        for f in futures:
            f.result()

    def step(self, cmd):
        """One 8 ms control period of every arm: (N, m) commands [mm] -> (N, m) measured tension [N].

        Each substep is peer.py's (``mj_step1``, muscle law, ``ctrl``, ``mj_step2``); one
        threaded stage per substep finishes the previous substep and starts this one, so the
        law runs once per substep over all N arms (its cost is NumPy's per-call overhead,
        which would otherwise be paid once per chunk).
        """
        ctrl = None
        for _ in range(self.substeps):
            self._all(ctrl, start=True)
            np.concatenate(self._len, out=self.ten_len.reshape(-1))
            np.concatenate(self._vel, out=self.ten_vel.reshape(-1))
            self.wire, ctrl, tension = self.law.muscle(self.wire, cmd, self.ten_len, self.ten_vel)
        self._all(ctrl, start=False)
        return tension + self.law.tension_noise * self.rng.standard_normal(tension.shape)


# ----------------------------------------------------------------------------- the DANs of N arms (PyTorch)


class BatchedDAN:
    """N arms' DANs (the layers of ``dan_jax.network``) as stacked tensors, leading axis the arm.

    A network's parameters are the list ``take(arms)``: kernels, biases, BatchNorm scales,
    BatchNorm biases; ``arms`` is an index tensor (None: every arm).
    """

    def __init__(self, variables, device, config=None):
        """``variables``: Flax DAN variables whose leaves have a leading arm axis (as dan_jax batches them)."""
        load_torch()
        from dan_jax.params import DANConfig

        config = config or DANConfig()
        self.eps = float(config.bn_epsilon)
        self.bn_momentum = 1.0 - float(config.bn_momentum)  # Flax's weight of the old average -> torch's
        t = lambda x: torch.as_tensor(np.array(x), dtype=torch.float32, device=device).contiguous()  # noqa: E731
        P, S, norm = variables["params"], variables["batch_stats"], variables["norm"]
        self.n_hidden = len(S)
        self.mean, self.scale = t(norm["mean"]), t(norm["scale"])
        H = self.n_hidden
        kernels = [t(P[f"Dense_{i}"]["kernel"]) for i in range(H + 1)]
        biases = [t(P[f"Dense_{i}"]["bias"]) for i in range(H + 1)]
        bn_scale = [t(P[f"BatchNorm_{i}"]["scale"]) for i in range(H)]
        bn_bias = [t(P[f"BatchNorm_{i}"]["bias"]) for i in range(H)]
        self.run_mean = [t(S[f"BatchNorm_{i}"]["mean"]) for i in range(H)]
        self.run_var = [t(S[f"BatchNorm_{i}"]["var"]) for i in range(H)]
        self.params = kernels + biases + bn_scale + bn_bias
        self.velocity = [torch.zeros_like(p) for p in self.params]  # momentum SGD, one per arm
        self.n_arms = int(self.mean.shape[0])

    def take(self, arms):
        return list(self.params) if arms is None else [p[arms] for p in self.params]

    def logit(self, prm, arms, x, train: bool = False):
        """(k, B) logits of (k, B, m) inputs [mm], with the parameters ``prm`` of ``arms``.

        ``train``: BatchNorm on the batch's statistics, and these arms' running averages
        updated as ``nn.BatchNorm1d`` does (unbiased variance); else eval mode.
        """
        H = self.n_hidden
        W, b, g, beta = prm[: H + 1], prm[H + 1 : 2 * H + 2], prm[2 * H + 2 : 3 * H + 2], prm[3 * H + 2 :]
        rows = (lambda v: v) if arms is None else (lambda v: v[arms])
        h = (x - rows(self.mean)[:, None]) / rows(self.scale)[:, None]
        for i in range(H):
            h = torch.baddbmm(b[i][:, None], h, W[i])
            if train:
                mu, var = h.mean(1), h.var(1, unbiased=False)
                n, k = h.shape[1], self.bn_momentum
                with torch.no_grad():
                    idx = slice(None) if arms is None else arms
                    self.run_mean[i][idx] = (1 - k) * self.run_mean[i][idx] + k * mu
                    self.run_var[i][idx] = (1 - k) * self.run_var[i][idx] + k * var * (n / (n - 1))
                mu, var = mu[:, None], var[:, None]
            else:
                mu, var = rows(self.run_mean[i])[:, None], rows(self.run_var[i])[:, None]
            h = torch.relu((h - mu) * torch.rsqrt(var + self.eps) * g[i][:, None] + beta[i][:, None])
        return torch.baddbmm(b[H][:, None], h, W[H])[..., 0]

    def predict(self, l, arms=None):
        """p in eval mode for (k, m) commands (one per arm of ``arms``) or (k, B, m) batches of them."""
        with torch.no_grad():
            x = l[:, None] if l.ndim == 2 else l
            p = torch.sigmoid(self.logit(self.take(arms), arms, x))
        return p[:, 0] if l.ndim == 2 else p

    def sgd(self, arms, grads, lr: float, momentum: float):
        """One momentum-SGD step of ``arms`` (torch.optim.SGD's rule, dampening 0)."""
        with torch.no_grad():
            for p, v, g in zip(self.params, self.velocity, grads):
                v_a = momentum * v[arms] + g
                v[arms] = v_a
                p[arms] = p[arms] - lr * v_a


# ----------------------------------------------------------------------------- the controller of N arms


class Controller:
    """Safety mechanism, modification and online learning of N arms, each batched over the arms that need it."""

    def __init__(self, dan: BatchedDAN, m: int, device, seed: int, sp, op, mp):
        from sims.peer import relaxation  # needs torch: imported once it is loaded

        self._relaxation = relaxation
        n = dan.n_arms
        self.dan, self.sp, self.op, self.mp, self.device = dan, sp, op, mp, device
        self.dl = np.zeros((n, m))
        self.buf_l = torch.zeros(n, op.n_max, m, device=device)
        self.buf_p = torch.zeros(n, op.n_max, device=device)
        self.head = torch.zeros(n, dtype=torch.long, device=device)
        self.count = torch.zeros(n, dtype=torch.long, device=device)
        self.last_l = torch.zeros(n, m, device=device)
        self.has_last = torch.zeros(n, dtype=torch.bool, device=device)
        self.gen = torch.Generator(device=device).manual_seed(seed)
        self.gammas = (
            float(mp.gamma_max) * torch.arange(1, mp.n_batch + 1, dtype=torch.float32, device=device) / mp.n_batch
        )
        self.n_updates = 0  # arm updates, summed over arms

    # --- modification (dan_jax/modify.py), flagged arms only
    def _loss(self, prm, arms, l, l_ref):
        """L of (k, B, m) candidates l for (k, m) l_ref: (k, B)."""
        x = (l_ref[:, None] - l) / float(self.mp.length_unit)
        dist = torch.sqrt(torch.clamp((x * x).sum(-1), min=1e-24))  # optax.safe_norm(x, 1e-12)
        return torch.sigmoid(self.dan.logit(prm, arms, l)).abs() + float(self.mp.c_loss) * dist

    def search(self, arms, l_ref, l_start):
        """The line search of the flagged ``arms`` from their current commands, in one batch."""
        mp = self.mp
        prm = self.dan.take(arms)
        l = l_start.clone()
        live = torch.arange(len(arms), device=self.device)  # rows still improving
        unit2 = float(mp.length_unit) ** 2
        for _ in range(mp.n_iter):
            sub = prm if len(live) == len(arms) else [p[live] for p in prm]
            sub_arms, ref = arms[live], l_ref[live]
            x = l[live].requires_grad_(True)
            L0 = self._loss(sub, sub_arms, x[:, None], ref)[:, 0]
            (g,) = torch.autograd.grad(L0.sum(), x)  # the arms' losses are independent: per-arm gradients
            with torch.no_grad():
                g = torch.where(torch.isfinite(g).all(-1, keepdim=True), g, 0.0)
                moves = -self.gammas[None, :, None] * g[:, None, :] * unit2
                norms = torch.linalg.vector_norm(moves, dim=-1, keepdim=True)
                moves = moves * torch.clamp(float(mp.max_step) / torch.clamp(norms, min=1e-12), max=1.0)
                cands = x.detach()[:, None, :] + moves
                Ls = self._loss(sub, sub_arms, cands, ref)
                Ls = torch.where(torch.isfinite(Ls), Ls, torch.inf)
                best_L, best = Ls.min(-1)
                better = best_L < torch.where(torch.isfinite(L0), L0, torch.inf)
                l[live[better]] = cands[better, best[better]]
                live = live[better]
            if len(live) == 0:
                break
        return l

    def modify(self, l_ref, l_cur, p_ref):
        """(l_target, p_target, flagged) of every arm; the search runs for the flagged arms only."""
        flagged = p_ref > float(self.mp.p_threshold)
        arms = flagged.nonzero()[:, 0]
        if len(arms) == 0:
            return l_ref, p_ref, flagged
        l_t, p_t = l_ref.clone(), p_ref.clone()
        l_t[arms] = self.search(arms, l_ref[arms], l_cur[arms])
        p_t[arms] = self.dan.predict(l_t[arms], arms)
        return l_t, p_t, flagged

    # --- safety mechanism (dan_jax/safety.py), NumPy over (N, m)
    def safety(self, f):
        self.dl = self._relaxation(self.dl, f, self.sp)
        return np.any(self.dl > 0.0, axis=1).astype(np.float32)

    # --- online learning (dan_jax/online.py)
    def keep(self, l, p, p_pred):
        """Buffer every arm's datum the rule keeps; returns (kept (N,) bool, indices of the triggered arms)."""
        op = self.op
        danger = p > 0.5
        mismatch = (danger & (p_pred < float(op.p_high))) | (~danger & (p_pred > float(op.p_low)))
        far = ~self.has_last | (torch.linalg.vector_norm(l - self.last_l, dim=-1) > float(op.c_diff))
        kept = mismatch & far
        arms = kept.nonzero()[:, 0]
        if len(arms) == 0:
            return kept, arms
        self.buf_l[arms, self.head[arms]] = l[arms]
        self.buf_p[arms, self.head[arms]] = p[arms]
        self.head[arms] = (self.head[arms] + 1) % op.n_max
        self.count[arms] = torch.clamp(self.count[arms] + 1, max=op.n_max)
        self.last_l[arms] = l[arms]
        self.has_last[arms] = True
        return kept, arms[self.count[arms] > float(op.n_thre)]

    def update(self, arms):
        """The update of the triggered ``arms`` on their whole buffers, in one batch."""
        op, bs, n_max = self.op, self.op.batch_size, self.op.n_max
        # most rows first, so the arms still training at mini-batch j are a prefix
        n = self.count[arms]
        n, order = torch.sort(n, descending=True)
        arms = arms[order]
        n_live = ((n + bs - 1) // bs).tolist()
        live_at = [sum(1 for c in n_live if c > j) for j in range(n_live[0])]
        n_slots = -(-n_max // bs)
        valid = torch.arange(n_max, device=self.device)[None] < n[:, None]
        wrap = torch.arange(n_slots * bs, device=self.device)[None] % n[:, None]  # the last batch wraps around
        lr, mom = float(op.learning_rate), float(op.momentum)
        for _ in range(op.epochs):
            r = torch.rand(len(arms), n_max, generator=self.gen, device=self.device)
            rows = torch.gather(torch.argsort(torch.where(valid, r, 2.0), dim=1), 1, wrap)
            for j, k in enumerate(live_at):
                a = arms[:k]
                b = rows[:k, j * bs : (j + 1) * bs]
                x, y = self.buf_l[a[:, None], b], self.buf_p[a[:, None], b]
                if float(op.noise_std) > 0:
                    x = x + float(op.noise_std) * torch.randn(x.shape, generator=self.gen, device=self.device)
                prm = [p.requires_grad_(True) for p in self.dan.take(a)]
                logits = self.dan.logit(prm, a, x, train=True)
                loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, y, reduction="none").mean(-1)
                grads = torch.autograd.grad(loss.sum(), prm)
                self.dan.sgd(a, grads, lr, mom)
        self.n_updates += len(arms)

    # --- one control step of every arm
    def step(self, l_ref, l_cur, plant, sync):
        """``plant((N, m) sent) -> (N, m) tension``; returns (l_target, (p, flagged, kept, n_triggered), phase times)."""
        ts = [time.perf_counter()]

        def mark():
            sync()
            ts.append(time.perf_counter())

        p_ref = self.dan.predict(l_ref)
        mark()
        l_t, p_t, flagged = self.modify(l_ref, l_cur, p_ref)
        mark()
        sent = l_t.cpu().numpy().astype(np.float64) + self.dl
        tension = plant(sent)
        mark()
        p = self.safety(tension)
        mark()
        kept, triggered = self.keep(l_t, torch.from_numpy(p).to(self.device), p_t)
        mark()
        if len(triggered):
            self.update(triggered)
        mark()
        return l_t, (p, flagged, kept, len(triggered)), np.diff(ts)


# ----------------------------------------------------------------------------- benchmarks


def run_closed_loop(arms: Arms, ctl: Controller, l0, l_refs, sync):
    """Everything on over (T, N, m) commands; returns (seconds, per-step times, phase sums, counters)."""
    L = torch.from_numpy(l_refs).to(ctl.device)
    l_cur = torch.from_numpy(l0).to(ctl.device)
    T, n = l_refs.shape[:2]
    step_t, phases = np.empty(T), np.zeros(len(PHASES))
    n_mod = torch.zeros((), dtype=torch.long, device=ctl.device)
    n_kept = torch.zeros((), dtype=torch.long, device=ctl.device)
    n_danger = steps_with_updates = 0
    sync()
    t_start = time.perf_counter()
    for t in range(T):
        a = time.perf_counter()
        l_cur, (p, flagged, kept, trig), ph = ctl.step(L[t], l_cur, arms.step, sync)
        step_t[t] = time.perf_counter() - a
        phases += ph
        n_mod += flagged.sum()
        n_kept += kept.sum()
        n_danger += int((p > 0.5).sum())
        steps_with_updates += trig > 0
    total = time.perf_counter() - t_start
    rec = dict(
        modified_fraction=int(n_mod) / (T * n),
        danger_fraction=n_danger / (T * n),
        n_added=int(n_kept),
        n_updates=ctl.n_updates,
        steps_with_updates=steps_with_updates,
    )
    return total, step_t, phases, rec


def run_physics_only(arms: Arms, l_refs):
    cmds = l_refs.astype(np.float64)
    t_start = time.perf_counter()
    for c in cmds:
        arms.step(c)
    return time.perf_counter() - t_start


def time_full_update(ctl: Controller, l_refs, sync, repeats: int = 3):
    """One update of every arm at once on full buffers (n_max recorded commands each) [s], per repeat."""
    n_max, T, n = ctl.op.n_max, l_refs.shape[0], l_refs.shape[1]
    rows = torch.from_numpy(l_refs[np.arange(n_max) % T]).to(ctl.device)  # (n_max, N, m)
    ctl.buf_l[:] = rows.transpose(0, 1)
    ctl.buf_p[:] = (torch.arange(n_max, device=ctl.device) % 2).float()
    ctl.count[:] = n_max
    arms = torch.arange(n, device=ctl.device)
    ctl.update(arms)  # warm-up
    out = []
    for _ in range(repeats):
        sync()
        a = time.perf_counter()
        ctl.update(arms)
        sync()
        out.append(time.perf_counter() - a)
    return np.asarray(out)


def build_parser():
    ap = cli.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--arms", type=cli.arms, nargs="+", default=[1, 16, 64, 256], help="arm counts N, timed in turn")
    ap.add_argument("--steps", type=cli.count(1, 10**7), default=2000, help="timed control steps per arm count")
    ap.add_argument("--warmup", type=cli.count(0, 10**6), default=50, help="untimed warm-up steps (throw-away arms)")
    ap.add_argument("--physics-repeats", type=cli.count(1, 1000), default=3, help="physics-only repeats (median)")
    ap.add_argument(
        "--pretrain-epochs",
        type=cli.count(1, 10**5),
        default=100,
        help="epochs of the initial training on the geometric model (JAX, untimed)",
    )
    ap.add_argument(
        "--flag-share",
        type=cli.real(0.0, 1.0),
        default=None,
        help="set the modification threshold so that the initial DAN flags this share of the timed commands, as "
        "benchmarks/throughput.py's flag does; default the paper's p_threshold 0.1, which the pretrained DAN seldom "
        "passes in the first steps from rest, so a short run times modification on its unflagged path only",
    )
    ap.add_argument(
        "--device", type=cli.choice("auto", "cpu", "cuda"), default="auto", help="the DAN's device (auto: cuda if any)"
    )
    ap.add_argument(
        "--torch-threads",
        type=cli.count(0, 1024),
        default=1,
        help="torch.set_num_threads (default 1, as peer.py: the physics threads take the cores; 0: torch default)",
    )
    ap.add_argument(
        "--physics-threads",
        type=cli.count(0, 1024),
        default=0,
        help="worker threads of the MuJoCo C physics (0: one per usable CPU core)",
    )
    ap.add_argument("--seed", type=cli.seed, default=0)
    ap.add_argument("--out", type=cli.out_dir(), default=None, help="directory for strong_peer.json")
    return ap


def parse_args(argv=None):
    """Every flag checked before anything is built or compiled."""
    return build_parser().parse_args(argv)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    load_torch()
    if args.device == "cuda" and not torch.cuda.is_available():
        sys.exit("benchmarks/strong_peer.py: --device cuda, but torch sees no CUDA device")
    device = torch.device("cuda" if args.device != "cpu" and torch.cuda.is_available() else "cpu")
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    n_cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    n_workers = args.physics_threads or n_cores

    import jax
    import jax.numpy as jnp

    from dan_jax import network, pretrain
    from dan_jax.params import ModifyParams, OnlineParams, PretrainParams, SafetyParams
    from sims import bench
    from sims import peer as peer_lib
    from sims.arm import make_arm
    from sims.config import ArmConfig
    from sims.mjcf import prepare
    from sims.peer import make_commands

    # ---- setup, untimed: arm, every arm's commands and the initial DAN (JAX), the MjModel
    t0 = time.perf_counter()
    cfg = ArmConfig()
    arm = make_arm(None, cfg)
    mj_model, info = prepare(None, cfg)
    n_most = max(args.arms)
    l0_all, l_refs_all = make_commands(arm, args.steps, args.seed, n_arms=n_most)  # (N, m), (T, N, m)
    t_cmd = time.perf_counter() - t0
    t0 = time.perf_counter()
    variables, _ = jax.jit(lambda k: pretrain.pretrain(k, arm.geometric, PretrainParams(epochs=args.pretrain_epochs)))(
        jax.random.key(args.seed + 1)
    )
    variables = jax.device_get(variables)
    t_pre = time.perf_counter() - t0
    stacked = lambda n: jax.tree.map(lambda x: np.broadcast_to(x, (n,) + np.shape(x)), variables)  # noqa: E731

    # the copies are the same network: every arm's batched prediction against the JAX DAN
    probe = np.swapaxes(l_refs_all[:8], 0, 1)  # (N, 8, m)
    p_torch = BatchedDAN(stacked(n_most), device).predict(torch.from_numpy(probe).to(device)).cpu().numpy()
    p_jax = np.asarray(network.predict(variables, jnp.asarray(probe)))
    copy_err = float(np.max(np.abs(p_torch - p_jax)))

    sp, op = SafetyParams(), OnlineParams()
    mp = ModifyParams()
    m = info.n_muscles
    theta0, wire0 = np.asarray(arm.theta0), np.asarray(arm.wire0)
    rows = []
    # impure: the result is written after every arm count, so a run stopped by a time limit keeps the finished rows
    facts = bench.facts()
    res = {
        **facts,
        "jax_device": facts["device"],  # JAX only generated the commands and the initial DAN
        "device": f"{device.type}:{torch.cuda.get_device_name(device) if device.type == 'cuda' else peer_lib.cpu_name()}",
        "cpu": peer_lib.cpu_name(),
        "usable_cpu_cores": n_cores,
        "physics_threads": n_workers,
        "torch_threads": torch.get_num_threads(),
        "versions": peer_lib.versions(),
        "command": shlex.join(["python", "benchmarks/strong_peer.py", *argv]),
        "config": {
            "arms": args.arms,
            "steps": args.steps,
            "warmup": args.warmup,
            "physics_repeats": args.physics_repeats,
            "pretrain_epochs": args.pretrain_epochs,
            "flag_share": args.flag_share,
            "seed": args.seed,
            "n_muscles": m,
            "substeps": info.substeps,
            "control_dt_s": info.control_dt,
        },
        "setup_s": {"commands_jax": t_cmd, "pretrain_jax": t_pre},
        "dan_copy_max_abs_err": copy_err,
        "rows": rows,
    }
    with ThreadPoolExecutor(max(1, n_workers - 1), thread_name_prefix="physics") as pool:
        print(
            f"strong peer: torch {torch.__version__} eager on {device}, {torch.get_num_threads()} torch threads, "
            f"MuJoCo C {mujoco.__version__} on {n_workers} physics threads; {args.steps} timed steps"
        )
        print(
            f"{'arms':>6} {'physics arm-steps/s':>20} {'loop arm-steps/s':>17} {'x physics time':>15} "
            f"{'modified':>9} {'updates':>8}"
        )
        for n in args.arms:
            l0, l_refs = np.ascontiguousarray(l0_all[:n]), np.ascontiguousarray(l_refs_all[:, :n])
            v = stacked(n)
            run_mp = mp
            if args.flag_share is not None:
                p_ref = BatchedDAN(v, device).predict(torch.from_numpy(np.swapaxes(l_refs, 0, 1)).to(device))
                thr = float(torch.quantile(p_ref.double().flatten(), 1.0 - args.flag_share))
                run_mp = mp.replace(p_threshold=thr)

            def make_arms(n=n):
                return Arms(mj_model, info, arm.muscle, theta0, wire0, n, args.seed, pool, n_workers)

            def make_controller(v=v, run_mp=run_mp):
                return Controller(BatchedDAN(v, device), m, device, args.seed, sp, op, run_mp)

            warm = l_refs[: max(1, args.warmup)]
            run_closed_loop(make_arms(), make_controller(), l0, warm, sync)
            run_physics_only(make_arms(), warm)
            t_loop, step_t, phases, rec = run_closed_loop(make_arms(), make_controller(), l0, l_refs, sync)
            t_phys = float(np.median([run_physics_only(make_arms(), l_refs) for _ in range(args.physics_repeats)]))
            upd = time_full_update(make_controller(), l_refs, sync)
            arm_steps = n * args.steps
            rows.append(
                {
                    "arms": n,
                    "physics_threads_used": min(n_workers, n),
                    "p_threshold": float(run_mp.p_threshold),
                    "physics": {"seconds": t_phys, "arm_steps_per_s": arm_steps / t_phys},
                    "closed_loop": {
                        "seconds": t_loop,
                        "arm_steps_per_s": arm_steps / t_loop,
                        "step_ms_median": float(np.median(step_t) * 1e3),
                        "step_ms_p99": float(np.percentile(step_t, 99) * 1e3),
                        "breakdown_ms_per_step": {k: float(x / args.steps * 1e3) for k, x in zip(PHASES, phases)},
                        **rec,
                    },
                    "overhead_ratio": t_loop / t_phys,  # time closed loop / time physics only
                    "update_all_arms_full_buffer_ms_median": float(np.median(upd) * 1e3),
                }
            )
            print(
                f"{n:>6} {arm_steps / t_phys:>20,.0f} {arm_steps / t_loop:>17,.0f} {t_loop / t_phys:>15.2f} "
                f"{rec['modified_fraction']:>9.2f} {rec['n_updates']:>8}",
                flush=True,
            )
            for k, x in zip(PHASES, phases):
                print(f"         {k:>12} {x / args.steps * 1e3:9.3f} ms/step")
            print(f"         one update of all {n} arms on full buffers: {np.median(upd) * 1e3:.1f} ms")
            bench.write(args.out, "strong_peer.json", res)

    path = bench.write(args.out, "strong_peer.json", res)
    if path:
        print(f"wrote {path}")
    return res


if __name__ == "__main__":
    main()
