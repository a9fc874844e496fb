"""dan_jax: online learning of danger avoidance for tendon-driven robots, in JAX.

Pure-function cores of Kawaharazuka et al., "Online Learning of Danger Avoidance
for Complex Structures of Musculoskeletal Humanoids and Its Applications":

* :mod:`dan_jax.safety`   — the safety mechanism (relax above a tension threshold)
* :mod:`dan_jax.labels`   — danger labels (the paper's, tension, your own)
* :mod:`dan_jax.network`  — the Danger Avoidance Network (Flax, BatchNorm MLP)
* :mod:`dan_jax.pretrain` — initial training on the geometric model
* :mod:`dan_jax.online`   — online learning with a fixed-shape ring buffer
* :mod:`dan_jax.fused`    — the learner's update as one fused GPU kernel per arm [ours]
* :mod:`dan_jax.replay`   — online learners replayed on a recorded stream, event by event
* :mod:`dan_jax.kernel`   — a peer learner: Fastron-style online kernel perceptron
* :mod:`dan_jax.modify`   — muscle-length modification by line-search descent
* :mod:`dan_jax.commands` — the paper's random-motion protocol
* :mod:`dan_jax.metrics`  — agreement, balanced accuracy, precision, recall, ROC-AUC, PR-AUC
* :mod:`dan_jax.ik`       — prioritized inverse kinematics avoiding predicted danger
* :mod:`dan_jax.plant`    — the plant / geometric-model contract
* :mod:`dan_jax.faults`   — fault injection around any plant (sensors, motors, wires, payload)
* :mod:`dan_jax.controller` — the control step a robot's driver calls every 8 ms (pure, jitted)
* :mod:`dan_jax.driver`   — the robot interface, the asynchronous learner, the driver loop (impure)

Every hyperparameter lives in :mod:`dan_jax.params` with the paper's default.

Not imported here: :mod:`dan_jax.cli` (the scripts' argument types and chunk fitting)
and :mod:`dan_jax.testing` (the toy plant and helpers of the tests and benchmarks).
"""

from dan_jax import (
    commands,
    faults,
    fused,
    ik,
    kernel,
    labels,
    metrics,
    modify,
    network,
    online,
    params,
    plant,
    pretrain,
    qp,
    replay,
    safety,
)
from dan_jax.params import (
    CommandParams,
    DANConfig,
    FitParams,
    ModifyParams,
    OnlineParams,
    PretrainParams,
    SafetyParams,
    stack,
)
from dan_jax.plant import GeometricModel, Measurement, Plant

__version__ = "0.1.0"

__all__ = [
    "commands",
    "faults",
    "fused",
    "ik",
    "kernel",
    "qp",
    "replay",
    "labels",
    "metrics",
    "modify",
    "network",
    "online",
    "params",
    "plant",
    "pretrain",
    "safety",
    "CommandParams",
    "DANConfig",
    "FitParams",
    "ModifyParams",
    "OnlineParams",
    "PretrainParams",
    "SafetyParams",
    "stack",
    "GeometricModel",
    "Measurement",
    "Plant",
]
