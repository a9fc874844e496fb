"""Shared pieces of the PyTorch peers (``benchmarks/peer.py``, ``benchmarks/strong_peer.py``).

The paper's random-motion commands, generated once in JAX (``dan_jax.commands`` + the
geometric model of :mod:`sims.arm`) so every peer is fed the very commands ``dan_jax``
would make, and the paper's DAN as a PyTorch module whose weights are copied from the Flax
DAN of :mod:`dan_jax.network`, so a peer starts from the same network.

Needs ``torch`` (benchmark-only extra: ``pip install -e '.[peer]'``); nothing in the
library imports this module.
"""

from __future__ import annotations

import platform

import jax
import mujoco
import numpy as np
import torch
from torch import nn

from dan_jax import commands
from dan_jax.params import CommandParams, SafetyParams


def make_commands(arm, n_steps: int, seed: int, n_arms: int | None = None):
    """(m,) initial command l_sent and (T, m) l_ref [mm] of the paper's random motion.

    With ``n_arms``: (N, m) and (T, N, m), arm ``i`` getting the stream of seed ``seed + i``
    (arm 0's is the single-arm stream of ``seed``).
    """
    geo, params = arm.geometric, CommandParams()

    def gen(k_init, keys):
        s0 = commands.init(k_init, geo, params)
        l0 = geo.muscle_length(s0.theta_from, s0.f_from)

        def body(s, k):
            s, cmd = commands.step(k, s, geo, params, arm.plant.dt)
            return s, cmd.l_ref

        _, l_refs = jax.lax.scan(body, s0, keys)
        return l0, l_refs

    def split(seed):
        k_init, k_steps = jax.random.split(jax.random.key(seed))
        return k_init, jax.random.split(k_steps, n_steps)

    if n_arms is None:
        l0, l_refs = jax.jit(gen)(*split(seed))
        return np.array(l0, np.float32), np.array(l_refs, np.float32)  # writable copies
    seeds = seed + np.arange(n_arms)
    l0, l_refs = jax.jit(lambda s: jax.vmap(gen)(*jax.vmap(split)(s)))(seeds)
    return np.array(l0, np.float32), np.array(np.swapaxes(l_refs, 0, 1), np.float32)


class DAN(nn.Module):
    """The paper's DAN with dan_jax's fixed input normalisation; returns the logit."""

    def __init__(self, m: int, mean, scale):
        super().__init__()
        self.register_buffer("mean", torch.tensor(np.array(mean), dtype=torch.float32))
        self.register_buffer("scale", torch.tensor(np.array(scale), dtype=torch.float32))
        # Flax BatchNorm momentum 0.9 (weight of the old average) == torch momentum 0.1.
        self.net = nn.Sequential(
            nn.Linear(m, 64),
            nn.BatchNorm1d(64, eps=1e-5, momentum=0.1),
            nn.ReLU(),
            nn.Linear(64, 64),
            nn.BatchNorm1d(64, eps=1e-5, momentum=0.1),
            nn.ReLU(),
            nn.Linear(64, 1),
        )

    def forward(self, l):
        return self.net((l - self.mean) / self.scale)[:, 0]


def dan_from_flax(variables) -> DAN:
    """Copy Flax DAN variables (Dense_i, BatchNorm_i, norm) into the torch module."""
    norm = variables["norm"]
    m = int(norm["mean"].shape[-1])
    dan = DAN(m, norm["mean"], norm["scale"])
    P, S = variables["params"], variables["batch_stats"]
    lin = [dan.net[0], dan.net[3], dan.net[6]]
    bns = [dan.net[1], dan.net[4]]
    t = lambda x: torch.as_tensor(np.array(x), dtype=torch.float32)  # noqa: E731
    with torch.no_grad():
        for i, layer in enumerate(lin):
            layer.weight.copy_(t(P[f"Dense_{i}"]["kernel"]).T)
            layer.bias.copy_(t(P[f"Dense_{i}"]["bias"]))
        for i, bn in enumerate(bns):
            bn.weight.copy_(t(P[f"BatchNorm_{i}"]["scale"]))
            bn.bias.copy_(t(P[f"BatchNorm_{i}"]["bias"]))
            bn.running_mean.copy_(t(S[f"BatchNorm_{i}"]["mean"]))
            bn.running_var.copy_(t(S[f"BatchNorm_{i}"]["var"]))
    return dan.eval()


def relaxation(dl, f, sp: SafetyParams):
    """The safety mechanism (:mod:`dan_jax.safety`) in NumPy for one arm (m,) or many (N, m):
    the relaxation ``dl`` [mm] after the measured tension ``f`` [N] (non-finite: ``f_fault``)."""
    f = np.where(np.isfinite(f), f, float(sp.f_fault))
    over = f > float(sp.f_thre)
    d = np.abs(f - float(sp.f_thre))
    target = np.where(over, float(sp.c_gain) * d, 0.0)
    return dl + np.maximum(-float(sp.c_minus) * d, np.minimum(target - dl, float(sp.c_plus) * d))


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def versions() -> dict:
    """The versions a peer's figures depend on."""
    return {
        "torch": torch.__version__,
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        "jax": jax.__version__,
        "python": platform.python_version(),
    }
