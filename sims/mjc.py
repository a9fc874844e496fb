"""The built-in arm in MuJoCo's C engine (plain ``mujoco``, not MJX), and a real-time stand-in robot.

:class:`Physics` steps one arm with the same MJCF, timestep, substeps, solver and muscle
law as the MJX plant (:mod:`sims.arm`, :mod:`sims.muscle`), in NumPy and float64: each
substep is ``mj_step1`` (tendon lengths and velocities at the current state), the
muscle law, ``ctrl = -force``, ``mj_step2``. It is the physics of the PyTorch peers
(``benchmarks/peer.py``; ``benchmarks/strong_peer.py`` runs :meth:`Physics.muscle` over
many arms at once) and of the stand-in robot.

:class:`RealTimeArm` (impure: a thread and the wall clock) runs :class:`Physics` at
real time, one control period per ``dt``, and implements :class:`dan_jax.driver.Robot`:
``read()`` blocks for the newest measurement, ``write(l)`` sets the next command. At
each period boundary it takes the latest command; if none arrived since the previous
measurement, the period counts as a missed deadline and the previous command is held,
as a motor driver would.
"""

from __future__ import annotations

import threading
import time

import mujoco
import numpy as np


class Physics:
    """One arm in MuJoCo C with the NumPy muscle law (mirror of sims/arm.py + sims/muscle.py)."""

    def __init__(self, mj_model, info, muscle, theta0, wire0, seed: int):
        self.m = mj_model
        self.d = mujoco.MjData(mj_model)
        self.d.qpos[np.asarray(info.qpos_adr)] = np.asarray(theta0, np.float64)
        mujoco.mj_forward(self.m, self.d)
        self.wire = np.asarray(wire0, np.float64).copy()
        self.mt = np.asarray(info.muscle_tendon)
        self.pt = np.asarray(info.prox_tendon)
        self.jam_idx = np.asarray(info.jam_muscles, dtype=np.int64)
        self.substeps = info.substeps
        self.dt = info.control_dt / info.substeps
        f = lambda x: np.asarray(x, np.float64)  # noqa: E731
        self.k_lin, self.k_quad, self.damping = f(muscle.k_lin), f(muscle.k_quad), f(muscle.damping)
        self.offset, self.jam_length = f(muscle.offset), f(muscle.jam_length)
        self.k_jam, self.v_max, self.f_max = float(muscle.k_jam), float(muscle.v_max), float(muscle.f_max)
        self.tension_noise = float(muscle.tension_noise)
        self.length_noise = float(muscle.length_noise)
        self.rng = np.random.default_rng(seed)

    def _elastic(self, s):
        s = np.maximum(s, 0.0)
        return self.k_lin * s + self.k_quad * s * s

    def _stretch_for(self, f):
        f = np.maximum(f, 0.0)
        k1, k2 = self.k_lin, self.k_quad
        return 2.0 * f / (k1 + np.sqrt(k1 * k1 + 4.0 * k2 * f))

    def muscle(self, wire, cmd, ten_length, ten_velocity):
        """The muscle law of one substep: ``(new wire [mm], ctrl, tension [N])``.

        ``wire``, ``cmd``: (..., m) [mm]; ``ten_length``, ``ten_velocity``: (..., n_tendons)
        [m, m/s] of the substep's current state (``mj_step1``). Leading axes broadcast,
        so several arms of one model go through it at once.
        """
        ten_len = ten_length * 1e3
        ten_vel = ten_velocity * 1e3
        path, prox = ten_len[..., self.mt], ten_len[..., self.pt]
        path_rate, prox_rate = ten_vel[..., self.mt], ten_vel[..., self.pt]
        # motor_step: speed limit, back-driven at f_max
        wire_cmd = wire + np.clip(cmd - wire, -self.v_max * self.dt, self.v_max * self.dt)
        l_free = path - self.offset - self._stretch_for(self.f_max)
        jam_at = prox + self.jam_length - self.offset
        cap = path - prox - self.jam_length
        l_jam = jam_at - np.maximum(self.f_max - self._elastic(cap), 0.0) / self.k_jam
        new_wire = np.maximum(wire_cmd, np.where(l_free >= jam_at, l_free, l_jam))
        wire_rate = (new_wire - wire) / self.dt
        # forces: elastic unit (+ pulley jam)
        free = path - new_wire - self.offset
        jammed = free > cap
        stretch = np.minimum(free, cap)
        rate = np.where(jammed, path_rate - prox_rate, path_rate - wire_rate)
        f_el = self._elastic(stretch) + self.damping * rate
        f_el = np.where(stretch > 0.0, np.maximum(f_el, 0.0), 0.0)
        f_jam = np.where(
            jammed, np.maximum(self.k_jam * (free - cap) + self.damping * (prox_rate - wire_rate), 0.0), 0.0
        )
        ctrl = -np.concatenate([f_el, f_jam[..., self.jam_idx]], axis=-1)  # negative pulls
        return new_wire, ctrl, f_el + f_jam

    def step(self, cmd):
        """One 8 ms control period; returns the measured tension (m,) [N]."""
        m, d = self.m, self.d
        for _ in range(self.substeps):
            mujoco.mj_step1(m, d)  # kinematics, tendons, velocities at the current state
            self.wire, d.ctrl[:], tension = self.muscle(self.wire, cmd, d.ten_length, d.ten_velocity)
            mujoco.mj_step2(m, d)  # actuation, constraints, implicitfast integration
        return tension + self.tension_noise * self.rng.standard_normal(tension.shape)

    def measured_length(self) -> np.ndarray:
        """(m,) [mm] the wire lengths the winding motors' encoders report now (with their noise)."""
        return self.wire + self.length_noise * self.rng.standard_normal(self.wire.shape)

    @property
    def theta(self) -> np.ndarray:
        """(n,) [rad] true joint angles (evaluation only; a controller never sees them)."""
        return self.d.qpos.copy()


def physics_of(arm, seed: int = 0) -> Physics:
    """:class:`Physics` of a :class:`sims.arm.Arm` (its MjModel, nominal muscles, initial posture)."""
    return Physics(arm.mj_model, arm.info, arm.muscle, np.asarray(arm.theta0), np.asarray(arm.wire0), seed)


class RealTimeArm:
    """A stand-in robot: :class:`Physics` stepped at real time in its own thread (impure).

    Implements :class:`dan_jax.driver.Robot`. Period ``k`` (every ``dt`` of wall time):
    take the latest command (counted in ``missed`` if none came since measurement
    ``k - 1`` was published; the previous command is held), simulate ``dt`` of physics,
    publish the tension. Computing the period's physics at its start rather than over
    it is the stand-in's one shortcut: the measurement a driver reads is the result of
    the command it wrote one period earlier, as on the robot.

    Counters (read after :meth:`stop`): ``periods``, ``missed`` (commands that came too
    late), ``overruns`` (periods whose physics itself took longer than ``dt``),
    ``wake_late_s`` (how late the thread woke at each boundary).

    ``wire=True``: each measurement is the pair ``(tension [N], wire length [mm])``, the
    lengths from :meth:`Physics.measured_length`, for a controller whose DAN sees the wire
    travel (``ControllerConfig(dan_input="length+tension+wire")``).
    """

    def __init__(self, physics: Physics, dt: float = 0.008, l_initial=None, wire: bool = False):
        self.physics = physics
        self.reads_wire = bool(wire)
        self.n_muscles = int(physics.wire.shape[0])
        self.dt = float(dt)
        self._cmd = np.array(physics.wire if l_initial is None else l_initial, np.float64)
        self._fresh = True
        self._cv = threading.Condition()
        self._meas: np.ndarray | None = None
        self._seq = 0
        self._read_seq = 0
        self._running = False
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self.periods = 0
        self.missed = 0
        self.overruns = 0
        self.skipped_reads = 0
        self.wake_late_s: list[float] = []
        self.theta_log: list[np.ndarray] = []

    # --- Robot interface
    def start(self) -> None:
        """Start the physics thread; the first measurement comes one period later."""
        if self._thread is not None:
            raise RuntimeError("RealTimeArm.start() called twice")
        self._running = True
        self._thread = threading.Thread(target=self._loop, name="realtime-arm", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def read(self, timeout: float = 1.0):
        """The newest measurement not read yet: (m,) tension [N], or with ``wire`` the pair
        ``(tension [N], wire length [mm])`` (blocks up to ``timeout`` s)."""
        with self._cv:
            if not self._cv.wait_for(lambda: self._seq > self._read_seq or self._error is not None, timeout):
                raise TimeoutError(f"no measurement from the arm within {timeout} s")
            if self._error is not None:
                raise RuntimeError("the arm's physics thread failed") from self._error
            self.skipped_reads += self._seq - self._read_seq - 1
            self._read_seq = self._seq
            if self.reads_wire:
                return self._meas[0].astype(np.float32), self._meas[1].astype(np.float32)
            return self._meas.astype(np.float32)

    def write(self, lengths: np.ndarray) -> None:
        """Command for the next period: (m,) muscle lengths [mm] (never blocks on physics)."""
        cmd = np.asarray(lengths, np.float64)
        if cmd.shape != (self.n_muscles,):
            raise ValueError(f"command must have shape ({self.n_muscles},) [mm], got {cmd.shape}")
        with self._cv:
            self._cmd = cmd
            self._fresh = True

    # --- the thread
    def _loop(self) -> None:
        try:
            t_next = time.perf_counter()
            while self._running:
                t_next += self.dt
                while (left := t_next - time.perf_counter()) > 0:  # impure: wall clock
                    time.sleep(left)
                now = time.perf_counter()
                self.wake_late_s.append(now - t_next)
                with self._cv:
                    cmd, fresh = self._cmd, self._fresh
                    self._fresh = False
                if not fresh:
                    self.missed += 1
                f = self.physics.step(cmd)
                if self.reads_wire:
                    f = (f, self.physics.measured_length())
                self.theta_log.append(self.physics.theta)
                with self._cv:
                    self._meas = f
                    self._seq += 1
                    self._cv.notify_all()
                self.periods += 1
                if time.perf_counter() > t_next + self.dt:
                    self.overruns += 1
                    t_next = time.perf_counter()  # re-align rather than burst to catch up
        except BaseException as e:  # surfaced to the driver by read()
            with self._cv:
                self._error = e
                self._cv.notify_all()


def randomized_physics(arm, models, i: int, seed: int = 0) -> Physics:
    """:class:`Physics` of actual arm ``i`` of a batch from :func:`sims.randomize.randomize`.

    Copies the arm's randomized ``mjx.Model`` fields (:data:`sims.randomize.MJX_FIELDS`)
    into a copy of the nominal ``MjModel`` and uses its muscle parameters, so the C engine
    steps the same actual arm as the MJX plant.
    """
    import copy

    from sims.randomize import MJX_FIELDS

    mj = copy.deepcopy(arm.mj_model)
    for f in MJX_FIELDS:
        v = np.asarray(getattr(models.mjx, f))
        nominal = getattr(mj, f)
        v = v[i] if v.ndim > nominal.ndim else v
        nominal[...] = v
    muscle = jax_tree_index(models.muscle, i, arm.muscle)
    return Physics(mj, arm.info, muscle, np.asarray(arm.theta0), np.asarray(arm.wire0), seed)


def jax_tree_index(batched, i: int, like):
    """Leaf ``i`` of every batched leaf of ``batched`` (leaves shaped like ``like``'s are shared)."""
    import jax

    return jax.tree.map(lambda b, n: np.asarray(b)[i] if np.ndim(b) > np.ndim(n) else np.asarray(b), batched, like)
