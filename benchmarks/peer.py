"""A sequential peer, as a researcher would first write it.

What is compared
----------------
``dan_jax`` runs the paper's closed loop (command -> modification -> safety mechanism ->
physics substeps -> danger label -> online learning) as one jitted, vmapped ``lax.scan``.
This script is the baseline it must beat: the SAME loop written the obvious way, one arm,
one step at a time, in the paper's era stack:

* physics: MuJoCo's C engine on the ``mujoco.MjModel`` prepared by ``sims.mjcf.prepare()``
  (same MJCF, same timestep 2 ms, 4 substeps per 8 ms control step, implicitfast, Newton
  solver settings, one ``<motor tendon>`` per muscle). Each substep is
  ``mj_step1`` (position + velocity stages: ``data.ten_length`` / ``ten_velocity`` at the
  CURRENT state), then the muscle law of ``sims/muscle.py`` re-written in NumPy
  (``motor_step`` + ``forces``, including the pulley jam), ``data.ctrl = -force``, then
  ``mj_step2`` (actuation, constraint solve, integration). ``mj_step1 + mj_step2`` is
  exactly ``mj_step`` with the control set in between, i.e. the same stage order as the
  MJX plant in ``sims/arm.py`` (force from this substep's tendon lengths, no one-substep
  lag, no second forward pass). Measured tension = last substep's tension + N(0, 1 N)
  noise, as in ``sims/arm.py``.
* safety mechanism: the paper's equation in NumPy (``dan_jax/safety.py``; f_thre 200 N,
  C_minus 0.001, C_plus 0.003, C_gain 2.0 mm/N); label p = any(dl > 0).
* DAN: PyTorch eager ``nn.Sequential(Linear(10,64), BatchNorm1d, ReLU, Linear(64,64),
  BatchNorm1d, ReLU, Linear(64,1))`` + sigmoid, with the same fixed input normalisation as
  ``dan_jax.network``; its initial weights are COPIED from the JAX DAN (pretrained on the
  geometric model by ``dan_jax.pretrain``), so both start from the same network.
* online learning (``dan_jax/online.py``): keep (l, p) if (p=1 and p_pred<0.9) or
  (p=0 and p_pred>0.1) and ||l - l_prev_kept|| > 20 mm; FIFO buffer of 100; once it holds
  more than 30 rows every kept datum triggers an update on the whole buffer: shuffled
  mini-batches of 10 (last one wrapped around), 3 epochs, momentum SGD lr 0.01 m 0.9,
  optimizer state kept across updates.
* modification (``dan_jax/modify.py``): only if h(l_ref) > 0.1; from the previous command,
  30 iterations of: g = dL/dl for L = h(l) + 0.01 * ||l_ref - l|| / 1000 mm; try
  gamma_k = 0.1 k / 10 (k = 1..10), move = -gamma_k g 1000^2 clipped to 5 mm norm; keep the
  best candidate if it lowers L, else stay. The learner sees (l_target, h(l_target)).

Fair: same algorithm, same constants, same arm, same commands, same initial network. The
peer does not pay for what ``dan_jax`` pays for by design: it BRANCHES (modification only
when h(l_ref) > 0.1, updates only when triggered), whereas the jitted vmapped path computes
masked work every step; and it uses MuJoCo C (float64, no JAX overhead) for physics.

Not timed: the random-motion commands. ``l_ref`` (the paper's random joint targets along
minimum-jerk profiles with random target tensions, ``dan_jax.commands`` + the geometric
model of ``sims.arm``) is generated ONCE up front in JAX and fed to the peer as a
precomputed (T, m) array; the peer times only its control loop.

Measured (time.perf_counter, after warm-up on a throw-away copy of the state):

(a) closed-loop throughput, control steps/s over ``--steps`` steps with everything on, and
    physics only (MuJoCo C substeps + NumPy muscle law, commands sent as is) over the same
    commands; their ratio is the overhead of the eager DAN path. Also a per-phase breakdown.
(b) single-arm control-step latency WITHOUT physics (modification + safety + online step):
    median and p99 over ``--latency-steps`` steps, fed with the l_ref and measured tensions
    recorded in (a) (cycled if fewer), starting from a fresh learner so the buffer fills as
    it would on the robot.

Usage::

    python benchmarks/peer.py --quick --out runs/peer
    python benchmarks/peer.py --out runs/peer               # 2000 steps, 10000 latency steps
    python benchmarks/peer.py --threads 1 --out runs/peer1  # torch.set_num_threads(1)

Writes ``DIR/peer.json``. Needs ``torch`` (benchmark-only extra: ``pip install torch==2.13.0``).
"""

from __future__ import annotations

import copy
import datetime
import json
import os
import sys
import time

import jax  # noqa: E402  (setup only: commands and the initial DAN)
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np

try:
    import torch
    from torch import nn
except ImportError:  # the peer is an optional extra: one line, not a traceback
    sys.exit("benchmarks/peer.py needs PyTorch: pip install -e '.[peer]'")

from dan_jax import cli, pretrain  # noqa: E402
from dan_jax.params import ModifyParams, OnlineParams, PretrainParams, SafetyParams  # noqa: E402
from sims import peer as peer_lib  # noqa: E402  (shared with benchmarks/strong_peer.py)
from sims.arm import make_arm  # noqa: E402
from sims.config import ArmConfig  # noqa: E402
from sims.mjc import Physics  # noqa: E402  (MuJoCo C + the NumPy muscle law, shared with the stand-in robot)
from sims.mjcf import prepare  # noqa: E402
from sims.peer import DAN, dan_from_flax, make_commands  # noqa: E402

# ----------------------------------------------------------------------------- the peer


class Controller:
    """Safety mechanism + eager DAN online learning + modification for one arm."""

    def __init__(self, dan: DAN, m: int, seed: int, sp=SafetyParams(), op=OnlineParams(), mp=ModifyParams()):
        self.dan = dan
        self.sp, self.op, self.mp = sp, op, mp
        self.dl = np.zeros(m)
        self.opt = torch.optim.SGD(dan.parameters(), lr=float(op.learning_rate), momentum=float(op.momentum))
        self.buf_l = torch.zeros(op.n_max, m)
        self.buf_p = torch.zeros(op.n_max)
        self.count = self.head = self.n_updates = 0
        self.last_l = None
        self.gen = torch.Generator().manual_seed(seed)
        self.gammas = float(mp.gamma_max) * torch.arange(1, mp.n_batch + 1, dtype=torch.float32) / mp.n_batch

    # --- DAN
    def h(self, l):
        """p for one (m,) or a batch (B, m) of commands, eval mode."""
        return torch.sigmoid(self.dan(l.reshape(-1, l.shape[-1])))

    # --- modification (dan_jax/modify.py)
    def _loss(self, l, l_ref):
        x = (l_ref - l) / float(self.mp.length_unit)
        dist = torch.sqrt(torch.clamp((x * x).sum(-1), min=1e-24))  # optax.safe_norm(x, 1e-12)
        return self.h(l).abs() + float(self.mp.c_loss) * dist

    def modify(self, l_ref, l_cur):
        """Returns (l_target, p_ref, p_target, modified)."""
        mp = self.mp
        with torch.no_grad():
            p_ref = float(self.h(l_ref))
        if not p_ref > float(mp.p_threshold):
            return l_ref, p_ref, p_ref, False
        l = l_cur.clone()
        unit2 = float(mp.length_unit) ** 2
        for _ in range(mp.n_iter):
            x = l.clone().requires_grad_(True)
            L0 = self._loss(x, l_ref)[0]
            (g,) = torch.autograd.grad(L0, x)
            if not torch.isfinite(g).all():
                g = torch.zeros_like(g)
            with torch.no_grad():
                moves = -self.gammas[:, None] * g[None, :] * unit2
                norms = torch.linalg.vector_norm(moves, dim=-1, keepdim=True)
                moves = moves * torch.clamp(float(mp.max_step) / torch.clamp(norms, min=1e-12), max=1.0)
                cands = l[None, :] + moves
                Ls = self._loss(cands, l_ref)
                Ls = torch.where(torch.isfinite(Ls), Ls, torch.inf)
                best = int(torch.argmin(Ls))
                L0 = float(L0)
                if float(Ls[best]) < (L0 if np.isfinite(L0) else np.inf):
                    l = cands[best]
        with torch.no_grad():
            p_t = float(self.h(l))
        return l, p_ref, p_t, True

    # --- safety mechanism (dan_jax/safety.py)
    def safety(self, f):
        self.dl = peer_lib.relaxation(self.dl, f, self.sp)
        return float(np.any(self.dl > 0.0))

    # --- online learning (dan_jax/online.py)
    def online(self, l, p, p_pred):
        """Returns (added, updated)."""
        op = self.op
        danger = p > 0.5
        mismatch = (danger and p_pred < float(op.p_high)) or (not danger and p_pred > float(op.p_low))
        if not mismatch:
            return False, False
        if self.last_l is not None and float(torch.linalg.vector_norm(l - self.last_l)) <= float(op.c_diff):
            return False, False
        self.buf_l[self.head] = l
        self.buf_p[self.head] = p
        self.head = (self.head + 1) % op.n_max
        self.count = min(self.count + 1, op.n_max)
        self.last_l = l.clone()
        if self.count <= float(op.n_thre):
            return True, False
        self.update()
        return True, True

    def update(self):
        op, bs, n = self.op, self.op.batch_size, self.count
        n_live = -(-n // bs)
        self.dan.train()
        for _ in range(op.epochs):
            order = torch.randperm(n, generator=self.gen)
            idx = order[torch.arange(n_live * bs) % n]  # last batch wraps around
            for j in range(n_live):
                b = idx[j * bs : (j + 1) * bs]
                x = self.buf_l[b]
                if float(op.noise_std) > 0:
                    x = x + float(op.noise_std) * torch.randn(x.shape, generator=self.gen)
                loss = nn.functional.binary_cross_entropy_with_logits(self.dan(x), self.buf_p[b])
                self.opt.zero_grad()
                loss.backward()
                self.opt.step()
        self.dan.eval()
        self.n_updates += 1

    # --- one control step without physics: modify, send, (plant), safety + label, learn
    def step(self, l_ref, l_cur, plant):
        """``plant(sent np.ndarray) -> tension``; returns (l_target, info dict, phase times)."""
        t0 = time.perf_counter()
        l_t, p_ref, p_t, modified = self.modify(l_ref, l_cur)
        t1 = time.perf_counter()
        sent = l_t.detach().numpy().astype(np.float64) + self.dl
        tension = plant(sent)
        t2 = time.perf_counter()
        p = self.safety(tension)
        t3 = time.perf_counter()
        added, updated = self.online(l_t, p, p_t)
        t4 = time.perf_counter()
        return l_t, (p, modified, added, updated, tension), (t1 - t0, t2 - t1, t3 - t2, t4 - t3)


# ----------------------------------------------------------------------------- benchmarks


def run_closed_loop(make_physics, make_controller, l0, l_refs):
    """Everything on; returns (steps/s, per-step times, phase sums, records)."""
    phys, ctl = make_physics(), make_controller()
    L = torch.from_numpy(l_refs)
    l_cur = torch.from_numpy(l0)
    step_t, phases = np.empty(len(L)), np.zeros(4)
    tensions = np.empty((len(L), l_refs.shape[1]))
    n_mod = n_danger = n_added = 0
    t_start = time.perf_counter()
    for t in range(len(L)):
        a = time.perf_counter()
        l_cur, (p, mod, added, _, f), ph = ctl.step(L[t], l_cur, phys.step)
        step_t[t] = time.perf_counter() - a
        phases += ph
        tensions[t] = f
        n_mod += mod
        n_danger += p > 0.5
        n_added += added
    total = time.perf_counter() - t_start
    rec = dict(
        modified_fraction=n_mod / len(L),
        danger_fraction=n_danger / len(L),
        n_added=int(n_added),
        n_updates=ctl.n_updates,
        buffer_count=ctl.count,
    )
    return len(L) / total, step_t, phases, tensions, rec


def run_physics_only(make_physics, l_refs):
    phys = make_physics()
    step_t = np.empty(len(l_refs))
    cmds = l_refs.astype(np.float64)
    t_start = time.perf_counter()
    for t in range(len(cmds)):
        a = time.perf_counter()
        phys.step(cmds[t])
        step_t[t] = time.perf_counter() - a
    return len(cmds) / (time.perf_counter() - t_start), step_t


def run_latency(make_controller, l0, l_refs, tensions, n_steps):
    """modification + safety + online step per control period, recorded tensions as plant."""
    ctl = make_controller()
    L = torch.from_numpy(l_refs)
    T = len(L)
    l_cur = torch.from_numpy(l0)
    lat = np.empty(n_steps)
    n_mod = 0
    for t in range(n_steps):
        f = tensions[t % T]
        a = time.perf_counter()
        l_cur, (_, mod, _, _, _), _ = ctl.step(L[t % T], l_cur, lambda sent, f=f: f)
        lat[t] = time.perf_counter() - a
        n_mod += mod
    return lat, dict(modified_fraction=n_mod / n_steps, n_updates=ctl.n_updates, buffer_count=ctl.count)


def time_full_update(make_controller, l_refs, repeats: int = 5):
    """One online update on a full buffer (n_max rows of recorded commands) [s], per repeat.

    Short runs may keep too few data to pass n_thre, so (a)/(b) can contain no update;
    this is the cost each kept datum pays once the buffer is full.
    """
    ctl = make_controller()
    n = ctl.op.n_max
    rows = torch.from_numpy(l_refs[np.arange(n) % len(l_refs)])
    ctl.buf_l[:] = rows
    ctl.buf_p[:] = (torch.arange(n) % 2).float()
    ctl.count = n
    ctl.update()  # warm-up
    out = []
    for _ in range(repeats):
        a = time.perf_counter()
        ctl.update()
        out.append(time.perf_counter() - a)
    return np.asarray(out)


def ms(x):
    return float(np.median(x) * 1e3), float(np.percentile(x, 99) * 1e3)


def build_parser():
    ap = cli.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="300 steps, 1000 latency steps, short pretraining")
    ap.add_argument(
        "--steps", type=cli.count(1, 10**7), default=None, help="closed-loop steps (default 2000; quick 300)"
    )
    ap.add_argument(
        "--latency-steps", type=cli.count(1, 10**7), default=None, help="latency steps (default 10000; quick 1000)"
    )
    ap.add_argument("--warmup", type=cli.count(0, 10**6), default=50, help="untimed warm-up steps (throw-away state)")
    ap.add_argument("--physics-repeats", type=cli.count(1, 1000), default=3, help="physics-only repeats (median)")
    ap.add_argument(
        "--pretrain-epochs",
        type=cli.count(1, 10**5),
        default=None,
        help="epochs of the initial training on the geometric model (default 100; quick 5)",
    )
    ap.add_argument(
        "--threads",
        type=cli.count(0, 1024),
        default=1,
        help="torch.set_num_threads (default 1: a tiny MLP gains nothing from more "
        "threads, and on oversubscribed cores 2 threads ran 5-30x slower; 0: torch default)",
    )
    ap.add_argument("--seed", type=cli.seed, default=0)
    ap.add_argument("--out", type=cli.out_dir(), default=None, help="directory for peer.json")
    return ap


def parse_args(argv=None):
    """Every flag checked before anything is built or compiled."""
    ap = build_parser()
    args = ap.parse_args(argv)
    return args


def main(argv=None):
    args = parse_args(argv)
    n_steps = args.steps or (300 if args.quick else 2000)
    n_lat = args.latency_steps or (1000 if args.quick else 10000)
    epochs = args.pretrain_epochs or (5 if args.quick else 100)
    if args.threads > 0:
        torch.set_num_threads(args.threads)

    # ---- setup, untimed: arm, commands and the initial DAN (JAX), the peer's MjModel
    t0 = time.perf_counter()
    cfg = ArmConfig()
    arm = make_arm(None, cfg)
    mj_model, info = prepare(None, cfg)
    l0, l_refs = make_commands(arm, n_steps, args.seed)
    t_cmd = time.perf_counter() - t0
    t0 = time.perf_counter()
    variables, _ = jax.jit(lambda k: pretrain.pretrain(k, arm.geometric, PretrainParams(epochs=epochs)))(
        jax.random.key(args.seed + 1)
    )
    variables = jax.device_get(variables)
    t_pre = time.perf_counter() - t0
    dan0 = dan_from_flax(variables)
    with torch.no_grad():  # the copy is the same network
        p_torch = torch.sigmoid(dan0(torch.from_numpy(l_refs[:64]))).numpy()
    from dan_jax import network

    p_jax = np.asarray(network.predict(variables, jnp.asarray(l_refs[:64])))
    copy_err = float(np.max(np.abs(p_torch - p_jax)))

    m = info.n_muscles
    make_physics = lambda: Physics(mj_model, info, arm.muscle, arm.theta0, arm.wire0, args.seed)  # noqa: E731
    make_controller = lambda: Controller(copy.deepcopy(dan0), m, args.seed)  # noqa: E731
    # warm-up runs the first steps of the same commands on throw-away states
    warm, timed, l0_timed = l_refs[: max(1, args.warmup)], l_refs, l0

    # ---- (a) closed loop and physics only
    run_closed_loop(make_physics, make_controller, l0, warm)
    run_physics_only(make_physics, warm)
    cl_sps, cl_t, phases, tensions, rec = run_closed_loop(make_physics, make_controller, l0_timed, timed)
    ph_runs = [run_physics_only(make_physics, timed) for _ in range(args.physics_repeats)]
    ph_sps = float(np.median([r[0] for r in ph_runs]))
    ph_t = np.concatenate([r[1] for r in ph_runs])

    # ---- (b) latency without physics, recorded tensions
    run_latency(make_controller, l0_timed, timed, tensions, min(args.warmup, n_lat))
    lat, lat_rec = run_latency(make_controller, l0_timed, timed, tensions, n_lat)

    upd = time_full_update(make_controller, timed)

    names = ("modify", "physics", "safety", "online")
    res = {
        "device": "cpu",
        "cpu": peer_lib.cpu_name(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "versions": peer_lib.versions(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
        "config": {
            "steps": n_steps,
            "latency_steps": n_lat,
            "warmup": args.warmup,
            "physics_repeats": args.physics_repeats,
            "pretrain_epochs": epochs,
            "seed": args.seed,
            "n_muscles": m,
            "substeps": info.substeps,
            "control_dt_s": info.control_dt,
        },
        "setup_s": {"commands_jax": t_cmd, "pretrain_jax": t_pre},
        "dan_copy_max_abs_err": copy_err,
        "closed_loop": {
            "steps_per_s": cl_sps,
            "step_ms_median": ms(cl_t)[0],
            "step_ms_p99": ms(cl_t)[1],
            "breakdown_ms_per_step": {k: float(v / n_steps * 1e3) for k, v in zip(names, phases)},
            **rec,
        },
        "update_full_buffer_ms_median": float(np.median(upd) * 1e3),
        "physics_only": {"steps_per_s": ph_sps, "step_ms_median": ms(ph_t)[0], "step_ms_p99": ms(ph_t)[1]},
        "overhead_ratio": ph_sps / cl_sps,  # time closed loop / time physics only
        "latency_no_physics": {
            "median_ms": ms(lat)[0],
            "p99_ms": ms(lat)[1],
            "mean_ms": float(np.mean(lat) * 1e3),
            "max_ms": float(np.max(lat) * 1e3),
            "n": n_lat,
            **lat_rec,
        },
    }

    print(
        f"peer (torch {torch.__version__} eager, {torch.get_num_threads()} threads; "
        f"MuJoCo C {mujoco.__version__}); {n_steps} closed-loop steps, {n_lat} latency steps"
    )
    print(f"{'measure':44s} {'value':>12s}")
    rows = [
        ("(a) closed loop, steps/s", f"{cl_sps:12.1f}"),
        ("(a) closed loop, step median / p99 [ms]", f"{ms(cl_t)[0]:6.2f}/{ms(cl_t)[1]:.2f}"),
        *[(f"    {k} [ms/step]", f"{v / n_steps * 1e3:12.3f}") for k, v in zip(names, phases)],
        ("(a) physics only, steps/s", f"{ph_sps:12.1f}"),
        ("(a) overhead ratio closed / physics (time)", f"{ph_sps / cl_sps:12.2f}"),
        ("    modified / danger fraction", f"{rec['modified_fraction']:5.2f}/{rec['danger_fraction']:.3f}"),
        ("    data kept / updates", f"{rec['n_added']:5d}/{rec['n_updates']}"),
        ("    one update on a full buffer [ms]", f"{np.median(upd) * 1e3:12.2f}"),
        ("(b) latency no physics, median [ms]", f"{ms(lat)[0]:12.3f}"),
        ("(b) latency no physics, p99 [ms]", f"{ms(lat)[1]:12.3f}"),
        ("    modified fraction / updates", f"{lat_rec['modified_fraction']:5.2f}/{lat_rec['n_updates']}"),
    ]
    for k, v in rows:
        print(f"{k:44s} {v:>12s}")
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        path = os.path.join(args.out, "peer.json")
        with open(path, "w") as fh:
            json.dump(res, fh, indent=2)
        print(f"wrote {path}")
    return res


if __name__ == "__main__":
    main()
