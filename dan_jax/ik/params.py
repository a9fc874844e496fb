"""The prioritized IK's hyperparameters, :class:`IKParams`, validated when built and
shared by :func:`dan_jax.ik.solve` and :func:`dan_jax.ik.solve_avoiding`; ``static``
marks the fields that shape the compiled program (iteration counts, variants), the
rest are traced leaves.
"""

from __future__ import annotations

import jax
import numpy as np
from flax import struct

static = lambda default: struct.field(pytree_node=False, default=default)  # noqa: E731


@struct.dataclass
class IKParams:
    """Hyperparameters of the prioritized IK (traced leaves unless marked static).

    Attributes:
      tolerance: [m] level-1 error at which the target counts as reached (status).
      damping: ridge on every level's step, ``1/2 damping |dtheta|^2`` [m^2/rad^2];
        the Levenberg-Marquardt damping of level 1 and the tie-breaker below.
      max_step: [rad] trust region per Gauss-Newton step (hard, every level).
      d: [rad] distance to keep from each avoidance posture (paper: 0.2).
      p_threshold: danger above which a posture is stored and re-solved (paper: 0.1).
      p_target: ``level2="gradient"`` only: the linearised danger bound, below
        ``p_threshold`` for margin [ours].
      avoid_tol: [rad] slack when judging ``|theta - theta_a| >= d`` satisfied.
      step_tol: [rad] Gauss-Newton stops once ``max |dtheta|`` is below this.
      rank_tol: singular value [task units / rad] below which a frozen equality
        direction counts as null (free for lower levels).
      iterations: static, maximum Gauss-Newton iterations per solve.
      qp_iterations: static, interior-point iterations per level QP.
      max_tries: static, solves in :func:`solve_avoiding` (1 + re-solves); also the
        avoidance-set capacity.
      level2: static, ``"posture"`` (the paper) or ``"gradient"`` (posture rows plus
        the linearised DAN danger) [ours].
      level1: static, ``"exact"`` (the paper: reach ``x_ref``) or ``"box"`` [ours]:
        reach within ``target_slack`` of it, so lower levels get that freedom.
      target_slack: [m] ``level1="box"`` only (``>= 0``): reached means inside the box
        of half-width ``target_slack / sqrt(k)`` per axis around ``x_ref`` (so within
        ``target_slack`` of it, Euclidean), up to ``tolerance`` [m] outside the box.
    """

    tolerance: float = 1e-3
    damping: float = 1e-4
    max_step: float = 0.2
    d: float = 0.2
    p_threshold: float = 0.1
    p_target: float = 0.05
    avoid_tol: float = 1e-3
    step_tol: float = 1e-4
    rank_tol: float = 1e-5
    iterations: int = static(100)
    qp_iterations: int = static(20)
    max_tries: int = static(4)
    level2: str = static("posture")
    target_slack: float = 0.0
    level1: str = static("exact")

    def __post_init__(self):
        for name in ("iterations", "qp_iterations", "max_tries"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"IKParams.{name} must be an int >= 1, got {v!r}")
        if self.level2 not in ("posture", "gradient"):
            raise ValueError(f"IKParams.level2 must be 'posture' or 'gradient', got {self.level2!r}")
        if self.level1 not in ("exact", "box"):
            raise ValueError(f"IKParams.level1 must be 'exact' or 'box', got {self.level1!r}")
        if not isinstance(self.target_slack, jax.core.Tracer):
            try:
                slack = np.asarray(self.target_slack, np.float64)
            except (TypeError, ValueError):
                slack = None  # sentinels placed by jax tree utilities
            if slack is not None:
                if not (np.all(np.isfinite(slack)) and np.all(slack >= 0)):
                    raise ValueError(f"IKParams.target_slack must be a finite [m] >= 0, got {self.target_slack!r}")
                if self.level1 == "exact" and np.any(slack != 0):
                    raise ValueError("IKParams.target_slack > 0 needs level1='box' (exact reaching ignores it)")
        for name in ("tolerance", "damping", "max_step", "d", "step_tol", "rank_tol", "avoid_tol"):
            v = getattr(self, name)
            if not isinstance(v, jax.core.Tracer):
                try:
                    a = np.asarray(v, np.float64)
                except (TypeError, ValueError):
                    continue  # e.g. sentinels placed by jax tree utilities
                if not (np.all(np.isfinite(a)) and np.all(a > 0)):
                    raise ValueError(f"IKParams.{name} must be > 0, got {v!r}")
