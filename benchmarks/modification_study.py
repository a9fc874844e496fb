"""Which muscle-length modification settings reduce danger without harm? (paper Sec. IV-C)

The study behind ``benchmarks/results/modification_study_cpu.{json,md}``. It runs the
experiment of ``examples/muscle_modification.py`` (same arms, same learned DANs, same
random motion, networks frozen) for many modification settings at once: every setting
is a row of a stacked, traced :class:`StudyParams`, and ``S`` settings x ``N`` arms run
as ``S * N`` arms of **one** compiled closed loop (arm ``i`` of setting ``j`` is batch
element ``j * N + i``, with arm ``i``'s model, start state, network and random motion).
Setting 0 is always "off" (no modification), so the baseline shares the program and
every per-step comparison (danger prevented / introduced, deviation of the motion) is
exact.

:func:`study_modify` is :func:`dan_jax.modify.modify` with extra traced knobs [ours, for
this study only]:

* ``n_iter``: iterations actually used (at most the static ``StudyParams.max_iter`` = 30);
* ``start_ref``: 1 starts the search from ``l_ref`` instead of ``l_ref_current``;
* ``cap`` [mm]: every iterate is projected onto ``||l - l_ref|| <= cap``;
* ``elongate``: 1 projects every iterate onto ``l >= l_ref`` (only lengthen muscles:
  the paper's Fig. 8 shows the modified command *elongated*);
* ``approach``: 1 replaces the gradient search by the paper's prose ("l_safe approaches
  l_ref from l_current, but when p_pred increases, the update is stopped"): walk the
  segment ``l_current -> l_ref`` in ``max_iter`` equal steps and keep the last point of
  the safe prefix (``h <= p_threshold``); if ``l_current`` itself is flagged, the point of
  the segment with the smallest ``h``;
* ``hold``: 1 sends ``l_ref_current`` again while ``l_ref`` is flagged (the paper's "decide
  whether to move it or not");
* ``normalized``: 1 makes the line search real: candidate ``k`` moves ``k / n_batch *
  max_step`` along ``-dL/dl``. With ``length_unit = 1000`` and the paper's ``gamma_max``,
  ``gamma_k |dh/dl| length_unit^2`` is hundreds of mm for the learned DANs, so in the
  library all ``n_batch`` candidates are clipped to the same ``max_step`` move;
* ``slew`` [mm per step]: the command sent moves at most this far from ``l_ref_current`` on
  every step (``l_ref`` itself moves < 2 mm per step in the random motion), so neither the
  search nor the snap back to ``l_ref`` when the flag clears can jump.

The gradient search is the library's :func:`dan_jax.modify.descend` (this study adds the
projection for ``elongate`` / ``cap`` and sweeps ``n_iter`` and ``normalized`` as traced leaves),
the walk is :func:`dan_jax.modify.approach`. With the defaults (``n_iter = 30``, everything else
off) it is the library's modify step
(checked at start-up against :func:`dan_jax.modify.modify`). The closed loop runs it as its
pluggable modification (``LoopConfig(modifier=study_modify)``, with the stacked
:class:`StudyParams` as ``LoopParams.modify``).

    # one batch ("off" is prepended); on a 2-core CPU keep it to ~4 settings (~2 min each)
    python benchmarks/modification_study.py --dan out/online_learning_v3/dan \
        --settings '[{}, {"c_loss": 1.0}, {"slew": 2.0, "approach": 1.0}]' --out out/modstudy/b1.json
    # all batches -> one JSON + markdown table
    python benchmarks/modification_study.py --merge out/modstudy/b*.json \
        --out benchmarks/results/modification_study_cpu.json --md table.md

``--grid main`` (65 settings, incl. the C_loss x max_step x p_threshold factorial) is meant for
an accelerator.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from flax import struct  # noqa: E402

from dan_jax import ModifyParams, SafetyParams, checkpoint, cli, experiments, loop, modify, network, runner  # noqa: E402
from dan_jax.loop import LoopConfig, LoopParams  # noqa: E402
from dan_jax.modify import ModifyInfo  # noqa: E402
from sims import scripts as common  # noqa: E402  (the examples' shared setup)

static = lambda default: struct.field(pytree_node=False, default=default)  # noqa: E731


@struct.dataclass
class StudyParams:
    """ModifyParams plus this study's knobs; every number is a traced leaf."""

    enabled: Any = 1.0  # 0: no modification (the baseline)
    c_loss: Any = 0.01
    gamma_max: Any = 0.1
    p_threshold: Any = 0.1
    length_unit: Any = 1000.0
    max_step: Any = 5.0
    n_iter: Any = 30.0
    start_ref: Any = 0.0
    cap: Any = math.inf
    elongate: Any = 0.0
    approach: Any = 0.0
    hold: Any = 0.0  # 1: a flagged command is not sent; l_ref_current is repeated
    normalized: Any = 0.0  # 1: candidate k moves (k / n_batch) * max_step along -dL/dl (a real line search)
    slew: Any = math.inf  # [mm per control step] ||l_sent - l_ref_current|| <= slew on every step
    n_batch: int = static(10)
    max_iter: int = static(30)


def _project(l, l_ref, sp):
    """Onto {l >= l_ref} (if elongate), then onto the ball ||l - l_ref|| <= cap: for a
    cone with apex l_ref and a ball centred there this is the projection onto the
    intersection."""
    d = l - l_ref
    d = jnp.where(sp.elongate > 0.5, jnp.maximum(d, 0.0), d)
    n = jnp.linalg.norm(d)
    d = d * jnp.minimum(1.0, sp.cap / jnp.maximum(n, 1e-12))
    return l_ref + d


def _line_search(h, l_ref, l_start, sp):
    """The library's search (:func:`dan_jax.modify.descend`) with this study's projection,
    traced ``n_iter`` and ``normalized`` candidates."""
    return modify.descend(
        lambda x: modify.loss(h, x, l_ref, sp),
        _project(l_start, l_ref, sp),
        sp.length_unit**2,
        sp.max_step,
        sp,
        project=lambda c: _project(c, l_ref, sp),
        normalized=sp.normalized > 0.5,
    )


def _approach(h, l_ref, l_start, sp):
    """The library's ``method="approach"`` walk, with this study's grid size and threshold."""
    return modify.approach(h, l_ref, l_start, ModifyParams(p_threshold=sp.p_threshold, n_iter=sp.max_iter))


def study_modify(h, l_ref, l_current, sp: StudyParams):
    """:func:`dan_jax.modify.modify` with this study's knobs (same signature/outputs)."""
    l_ref = jnp.asarray(l_ref, jnp.float32)
    l_current = jnp.asarray(l_current, jnp.float32)
    ref_ok = jnp.all(jnp.isfinite(l_ref))
    cur_ok = jnp.all(jnp.isfinite(l_current))
    start = jnp.where(cur_ok, l_current, l_ref)
    target = jnp.where(ref_ok, l_ref, start)
    start = jnp.where(sp.start_ref > 0.5, target, start)
    p_ref = h(target)
    run = (~(p_ref <= sp.p_threshold)) & (ref_ok | cur_ok) & (sp.enabled > 0.5)

    def search():
        grad_out = _line_search(h, target, start, sp)
        appr_out = _approach(h, target, start, sp)
        return jnp.where(sp.hold > 0.5, start, jnp.where(sp.approach > 0.5, appr_out, grad_out))

    out = jax.lax.cond(run, search, lambda: target)
    out = jnp.where(jnp.all(jnp.isfinite(out)), out, start)
    # slew: the sent command moves at most `slew` mm per step from the previous one (modified
    # or not), so neither the search nor the return to l_ref after a flag can jump.
    current = jnp.where(cur_ok, l_current, target)
    d = out - current
    slewed = current + d * jnp.minimum(1.0, sp.slew / jnp.maximum(jnp.linalg.norm(d), 1e-12))
    out = jnp.where(sp.enabled > 0.5, slewed, out)
    p_safe = h(out)
    dist = optax.safe_norm((target - out) / sp.length_unit, 1e-12)
    info = ModifyInfo(
        p_ref=p_ref,
        p_safe=p_safe,
        modified=run,
        loss=jnp.abs(p_safe) + sp.c_loss * dist,
        finite=jnp.all(jnp.isfinite(out)),
    )
    return out, info


def check_equivalence():
    """study_modify with default knobs == dan_jax.modify.modify (random toy networks)."""
    key = jax.random.key(7)
    worst = 0.0
    for i in range(20):
        k1, k2, k3, key = jax.random.split(key, 4)
        w = jax.random.normal(k1, (10,)) * 0.5
        h = lambda l, w=w: jax.nn.sigmoid(jnp.dot(w, (l - 100.0)) / 5.0 + jnp.sin(l[0] / 7.0))  # noqa: E731
        l_ref = 100.0 + 20.0 * jax.random.normal(k2, (10,))
        l_cur = l_ref + 10.0 * jax.random.normal(k3, (10,))
        a, ia = modify.modify(h, l_ref, l_cur, ModifyParams())
        b, ib = study_modify(h, l_ref, l_cur, StudyParams())
        worst = max(worst, float(jnp.max(jnp.abs(a - b))))
        assert bool(ia.modified) == bool(ib.modified)
    if worst > 1e-3:
        raise AssertionError(f"study_modify differs from dan_jax.modify.modify by {worst} mm")
    return worst


# --------------------------------------------------------------------------- settings


def grid(name: str) -> list[dict]:
    """Named lists of settings (dicts of StudyParams fields); 'off' is prepended by main."""
    if name == "smoke":
        return [
            dict(),
            dict(c_loss=1.0),
            dict(approach=1.0),
            dict(hold=1.0),
            dict(elongate=1.0, start_ref=1.0, cap=10.0),
        ]
    if name == "units":
        # the paper's search as written, the loss's length unit (mm / m) swept with the step cap: in
        # metres the 10 rates' moves are hundreds of mm and all clip to max_step; in millimetres
        # they differ (gamma_max scaled so the largest rate's move is of the cap's order)
        out = []
        for unit, gamma in ((1.0, 100.0), (1.0, 1000.0), (1000.0, 0.1)):
            for step, c in itertools.product((2.0, 5.0, 20.0), (0.01, 0.1, 1.0)):
                out.append(dict(length_unit=unit, gamma_max=gamma, max_step=step, c_loss=c))
        for step in (2.0, 5.0, 20.0):
            out.append(dict(normalized=1.0, max_step=step))
        return out
    if name == "thresholds":
        # the DAN's p_threshold for approach / hold with a slew limit: run once on a validation
        # motion (--motion-seed) to choose, once on the compared motion to report
        out = [dict()]
        out += [dict(approach=1.0, slew=2.0, p_threshold=t) for t in (0.02, 0.05, 0.1, 0.2)]
        out += [dict(hold=1.0, slew=2.0, p_threshold=t) for t in (0.05, 0.1)]
        out += [dict(approach=1.0, slew=1.0, p_threshold=t) for t in (0.05, 0.1)]
        return out
    if name not in ("main", "factorial", "structural"):
        raise ValueError(f"unknown grid {name!r}")
    out = []
    if name in ("main", "factorial"):
        for c, s, t in itertools.product((0.01, 0.1, 0.3, 1.0, 3.0), (1.0, 2.0, 5.0), (0.1, 0.3, 0.5)):
            out.append(dict(c_loss=c, max_step=s, p_threshold=t))
    if name in ("main", "structural"):
        for c in (0.01, 0.3, 1.0):  # search from l_ref
            out.append(dict(c_loss=c, start_ref=1.0))
        for cap in (5.0, 10.0, 20.0):  # hard cap on the move
            out.append(dict(cap=cap))
            out.append(dict(cap=cap, start_ref=1.0))
        for c in (0.01, 1.0):  # only lengthen muscles
            out.append(dict(c_loss=c, elongate=1.0))
            out.append(dict(c_loss=c, elongate=1.0, start_ref=1.0))
        out.append(dict(elongate=1.0, start_ref=1.0, cap=10.0))
        for t in (0.1, 0.3, 0.5):  # the paper's prose: walk l_current -> l_ref, stop before danger
            out.append(dict(approach=1.0, p_threshold=t))
        out.append(dict(n_iter=10.0))  # fewer iterations, smaller step size
        out.append(dict(gamma_max=0.01))
        out.append(dict(gamma_max=0.01, n_iter=10.0))
    return out


_NUMBERS = {
    "c_loss": "c",
    "max_step": "step",
    "p_threshold": "thr",
    "gamma_max": "gamma",
    "n_iter": "iters",
    "cap": "cap",
    "slew": "slew",
    "length_unit": "unit",
}
_SWITCHES = {
    "start_ref": "from_ref",
    "elongate": "elongate",
    "approach": "approach",
    "hold": "hold",
    "normalized": "normalized",
}


def label(s: dict) -> str:
    """Short name of a setting: c, step, thr always; other knobs only where not default."""
    if not s.get("enabled", 1.0):
        return "off"
    d = StudyParams()
    parts = []
    for f, short in _NUMBERS.items():
        v = s.get(f, getattr(d, f))
        if f in ("c_loss", "max_step", "p_threshold") or v != getattr(d, f):
            parts.append(f"{short}={v:g}")
    parts += [short for f, short in _SWITCHES.items() if s.get(f, 0.0)]
    return " ".join(parts)


def stack_params(settings: list[dict], n_arms: int, base: LoopParams) -> LoopParams:
    """LoopParams with a leading batch axis of len(settings) * n_arms."""
    rows = [StudyParams(**s) for s in settings]
    study = jax.tree.map(lambda *x: jnp.repeat(jnp.asarray(x, jnp.float32), n_arms), *rows)
    B = len(settings) * n_arms
    rest = jax.tree.map(
        lambda x: jnp.broadcast_to(jnp.asarray(x), (B,) + jnp.shape(x)), base.replace(modify=ModifyParams())
    )
    return rest.replace(modify=study)


# --------------------------------------------------------------------------- metrics


class Collector:
    """Keeps per-step labels/flags/moves (bool/float16) and per-arm sums of tracking terms."""

    def __init__(self, S: int, N: int):
        self.S, self.N = S, N
        self.label, self.mod, self.dist, self.p_safe, self.tension = [], [], [], [], []
        self.track_sq = np.zeros((S, N))  # sum over steps of ||theta - theta_ref||^2 / n_joints [rad^2]
        self.dev_sq = np.zeros((S, N))  # sum over steps of ||theta - theta_off||^2 / n_joints [rad^2]
        self.dev_max = np.zeros((S, N))  # max over steps of max_j |theta - theta_off| [rad]
        self.nonfinite = np.zeros((S, N))
        self.elong = np.zeros((S, N))  # muscle components lengthened (l_target > l_ref + 0.01 mm) on modified steps
        self.short = np.zeros((S, N))  # ... shortened
        self.signed = np.zeros((S, N))  # sum of sum_k (l_target - l_ref)_k on modified steps [mm]

    def __call__(self, rec):
        rec = runner.to_host(rec)
        r = lambda x: np.asarray(x).reshape((self.S, self.N) + np.shape(x)[1:])  # noqa: E731
        self.label.append(r(rec.label) > 0.5)
        self.mod.append(r(rec.modified))
        self.dist.append(r(rec.mod_dist).astype(np.float32))
        self.p_safe.append(r(rec.p_pred).astype(np.float16))
        self.tension.append(r(rec.tension_max).astype(np.float32))
        th, ref = r(rec.vectors["theta"]), r(rec.vectors["theta_ref"])
        self.track_sq += np.nan_to_num(((th - ref) ** 2).mean(-1)).sum(-1)
        dev = th - th[:1]
        self.dev_sq += np.nan_to_num((dev**2).mean(-1)).sum(-1)
        self.dev_max = np.maximum(self.dev_max, np.nan_to_num(np.abs(dev).max(-1)).max(-1))
        self.nonfinite += (~r(rec.finite)).sum(-1)
        d = r(rec.vectors["l_target"]) - r(rec.vectors["l_ref"])
        m = r(rec.modified)[..., None]
        self.elong += ((d > 0.01) & m).sum((-1, -2))
        self.short += ((d < -0.01) & m).sum((-1, -2))
        self.signed += np.nan_to_num(d * m).sum((-1, -2))
        return None

    def results(self, settings, eval_s: float, dt: float) -> list[dict]:
        lab = np.concatenate(self.label, -1)  # (S, N, T)
        mod = np.concatenate(self.mod, -1)
        dist = np.nan_to_num(np.concatenate(self.dist, -1))
        psafe = np.concatenate(self.p_safe, -1).astype(np.float32)
        ten = np.concatenate(self.tension, -1)
        T = lab.shape[-1]
        base = lab[0]
        prev = np.concatenate([np.zeros(lab.shape[:2] + (1,), bool), lab[..., :-1]], -1)
        episodes = (lab & ~prev).sum(-1)
        # "danger soon": the baseline is in danger at some step of [t, t + W]
        W = int(round(0.5 / dt))
        c = np.concatenate([np.zeros((self.N, 1)), np.cumsum(base, -1)], -1)
        idx = np.arange(T)
        soon = (c[:, np.minimum(idx + W + 1, T)] - c[:, idx]) > 0
        # modified at some step of [t - W, t]
        cm = np.concatenate([np.zeros(mod.shape[:2] + (1,)), np.cumsum(mod, -1)], -1)
        recent = (cm[..., idx + 1] - cm[..., np.maximum(idx - W, 0)]) > 0
        rad2deg = 180.0 / np.pi
        out = []
        for j, s in enumerate(settings):
            m = mod[j]
            nm = m.sum()
            frac = lab[j].mean(-1)
            row = {
                "label": label(s),
                "setting": {
                    **{
                        f: getattr(StudyParams(), f)
                        for f in StudyParams.__dataclass_fields__
                        if f not in ("n_batch", "max_iter")
                    },
                    **s,
                },
                "danger_fraction": float(lab[j].mean()),
                "danger_fraction_per_arm": frac.tolist(),
                "episodes_per_300s": float(episodes[j].mean() * 300.0 / eval_s),
                "episodes_per_300s_per_arm": (episodes[j] * 300.0 / eval_s).tolist(),
                "modified_fraction": float(m.mean()),
                "move_mm_modified_mean": float(dist[j][m].mean()) if nm else None,
                "move_mm_modified_p90": float(np.percentile(dist[j][m], 90)) if nm else None,
                "move_mm_max": float(dist[j].max()),
                "move_mm_all_steps_mean": float(dist[j].mean()),
                "p_pred_sent_modified_mean": float(psafe[j][m].mean()) if nm else None,
                "flag_precision_same_step": float((m & base).sum() / nm) if nm else None,
                "flag_precision_within_0.5s": float((m & soon).sum() / nm) if nm else None,
                "flag_recall": float((m & base).sum() / max(base.sum(), 1)),
                "danger_prevented_steps": int((base & ~lab[j]).sum()),
                "danger_introduced_steps": int((~base & lab[j]).sum()),
                "introduced_while_modified": float((~base & lab[j] & m).sum() / max((~base & lab[j]).sum(), 1)),
                "prevented_while_modified": float((base & ~lab[j] & m).sum() / max((base & ~lab[j]).sum(), 1)),
                "move_mm_unmodified_steps_mean": float(dist[j][~m].mean()) if (~m).any() else None,
                # as muscle_modification.py's mod_dist_safe_steps_mean: per arm over the steps the off
                # run is safe at, then the mean over arms
                "move_mm_safe_steps_mean": experiments.spread(experiments.masked_mean(dist[j], ~base))["mean"],
                "introduced_within_0.5s_of_modification": float(
                    (~base & lab[j] & recent[j]).sum() / max((~base & lab[j]).sum(), 1)
                ),
                "elongated_component_fraction": float(
                    self.elong[j].sum() / max(self.elong[j].sum() + self.short[j].sum(), 1)
                ),
                "signed_move_sum_mm_modified_mean": float(self.signed[j].sum() / nm) if nm else None,
                "baseline_danger_steps": int(base.sum()),
                "arms_worse": int((frac > lab[0].mean(-1) + 1e-9).sum()),
                "arms_better": int((frac < lab[0].mean(-1) - 1e-9).sum()),
                "peak_tension_mean": float(np.nan_to_num(ten[j], nan=np.inf).max(-1).mean()),
                "tension_p99": float(np.percentile(ten[j], 99)),
                "tracking_rms_deg": float(np.sqrt(self.track_sq[j].sum() / (self.N * T)) * rad2deg),
                "deviation_from_off_rms_deg": float(np.sqrt(self.dev_sq[j].sum() / (self.N * T)) * rad2deg),
                "deviation_from_off_max_deg": float(self.dev_max[j].max() * rad2deg),
                "nonfinite_steps": int(self.nonfinite[j].sum()),
            }
            out.append(row)
        return out


# --------------------------------------------------------------------------- merge


def _pm(x, digits=1, scale=1.0):
    return "–" if x is None else f"{scale * x:.{digits}f}"


def merge(paths: list[str], out: str, md: str | None):
    """Combine batch JSONs (each with its own 'off' row) into one JSON and a markdown table."""
    batches, rows = [], []
    for p in paths:
        d = json.loads(Path(p).read_text())
        off = d["results"][0]
        name = Path(p).stem
        batches.append(
            {k: d[k] for k in d if k != "results"}
            | {"batch": name, "file": str(p), "off_danger_fraction": off["danger_fraction"]}
        )
        for r in d["results"][1:]:
            rows.append(
                {
                    "batch": name,
                    "motion_seed": d.get("motion_seed", d["seed"] + 3),
                    **r,
                    "off": {
                        k: off[k]
                        for k in (
                            "danger_fraction",
                            "episodes_per_300s",
                            "tracking_rms_deg",
                            "peak_tension_mean",
                            "tension_p99",
                            "danger_fraction_per_arm",
                            "baseline_danger_steps",
                        )
                    },
                }
            )
    by_motion = {}
    for b in batches:
        by_motion.setdefault(b.get("motion_seed", b["seed"] + 3), set()).add(round(b["off_danger_fraction"], 9))
    merged = {
        "experiment": batches[0]["experiment"],
        "dan": batches[0]["dan"],
        "arms": batches[0]["arms"],
        "eval_seconds": batches[0]["eval_seconds"],
        "off_danger_fraction_per_batch": {b["batch"]: b["off_danger_fraction"] for b in batches},
        "off_identical_across_batches_of_one_motion": all(len(v) == 1 for v in by_motion.values()),
        "batches": batches,
        "results": rows,
        "merge_command": " ".join(["python"] + sys.argv),
    }

    def fix(o):
        return (
            {k: fix(v) for k, v in o.items()}
            if isinstance(o, dict)
            else [fix(v) for v in o]
            if isinstance(o, list)
            else None
            if isinstance(o, float) and not math.isfinite(o)
            else o
        )

    merged = fix(merged)  # strict JSON: inf (no cap / no slew) -> null
    common.write_json(Path(out), merged)
    if md:
        lines = [
            "| # | motion | setting | danger % off → with | episodes / 300 s off → with | modified % | move mean / p90 / max [mm] "
            "| prevented / introduced steps | arms better / worse | tracking RMS [deg] off → with | dev. from off RMS [deg] |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for i, r in enumerate(rows, 1):
            o = r["off"]
            lines.append(
                f"| {i} | {r['motion_seed']} | {r['label']} | {100 * o['danger_fraction']:.2f} → **{100 * r['danger_fraction']:.2f}** "
                f"| {o['episodes_per_300s']:.1f} → {r['episodes_per_300s']:.1f} | {100 * r['modified_fraction']:.1f} "
                f"| {_pm(r['move_mm_modified_mean'])} / {_pm(r['move_mm_modified_p90'])} / {r['move_mm_max']:.0f} "
                f"| {r['danger_prevented_steps']} / {r['danger_introduced_steps']} | {r['arms_better']} / {r['arms_worse']} "
                f"| {o['tracking_rms_deg']:.2f} → {r['tracking_rms_deg']:.2f} | {r['deviation_from_off_rms_deg']:.2f} |"
            )
        lines += [
            "",
            "| p_threshold | modified % of steps | flag precision (off run in danger same step / within 0.5 s) "
            "| flag recall (off-run danger steps flagged) |",
            "|---|---|---|---|",
        ]
        seen = set()
        for r in rows:
            t = r["setting"]["p_threshold"]
            if t in seen or r["flag_precision_same_step"] is None:
                continue
            seen.add(t)
            lines.append(
                f"| {t:g} | {100 * r['modified_fraction']:.1f} | {100 * r['flag_precision_same_step']:.0f} % / "
                f"{100 * r['flag_precision_within_0.5s']:.0f} % | {100 * r['flag_recall']:.0f} % |"
            )
        Path(md).write_text("\n".join(lines) + "\n")
    return merged


# --------------------------------------------------------------------------- main


def _settings(text: str) -> list[dict]:
    fields = {f.name for f in dataclasses.fields(StudyParams)}
    obj = json.loads(text)
    if not isinstance(obj, list) or not obj or not all(isinstance(d, dict) for d in obj):
        raise ValueError("not a non-empty JSON list of objects")
    for d in obj:
        unknown = set(d) - fields
        if unknown:
            raise ValueError(f"unknown StudyParams field(s) {sorted(unknown)}")
        bad = [
            k
            for k, v in d.items()
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v))
        ]
        if bad:
            raise ValueError(f"{bad} must be finite numbers")
    return obj


#: ``--settings``: a JSON list of StudyParams dicts
SETTINGS = cli.ArgType(
    _settings,
    "a JSON list of StudyParams dicts",
    ["abc", "[]", '[{"bogus": 1}]', '[{"c_loss": "x"}]'],
    '[{"c_loss": 0.1}]',
)


def build_parser():
    p = cli.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--arms", type=cli.arms, default=8)
    p.add_argument("--seed", type=cli.seed, default=0, help="as examples/muscle_modification.py (motion from seed + 3)")
    p.add_argument(
        "--dan", type=cli.checkpoint_dir(), default=None, help="checkpoint folder of learned DANs (latest step)"
    )
    p.add_argument(
        "--motion-seed",
        type=cli.seed,
        default=None,
        help="seed of the compared random motion (default: seed + 3, as the example); arms stay those of --seed",
    )
    p.add_argument("--eval-seconds", type=cli.seconds, default=60.0)
    p.add_argument(
        "--grid",
        type=cli.choice("main", "factorial", "structural", "smoke", "units", "thresholds"),
        default="main",
        help="main | factorial | structural | smoke | units (the loss's length unit x step cap x C_loss) | "
        "thresholds (the DAN's p_threshold for approach / hold with slew)",
    )
    p.add_argument("--settings", type=SETTINGS, default=None, help="JSON list of StudyParams dicts (replaces --grid)")
    p.add_argument("--f-thre", type=cli.positive(1e5), default=SafetyParams().f_thre)
    p.add_argument("--chunk", type=cli.count(1, 10**6), default=250)
    p.add_argument("--out", type=cli.out_file(), required=True, help="JSON file to write")
    p.add_argument(
        "--max-wall", type=cli.positive(), default=None, help="stop after this many seconds (partial results)"
    )
    p.add_argument(
        "--cache",
        type=cli.out_dir(),
        default="out/jax_cache_modification_study",
        help="persistent compilation cache (equal-sized runs compile once)",
    )
    p.add_argument(
        "--merge",
        type=cli.json_file(),
        nargs="+",
        default=None,
        help="batch JSONs to combine into --out (and --md); runs nothing",
    )
    p.add_argument("--md", type=cli.out_file(), default=None, help="with --merge: markdown table to write")
    return p


def parse_args(argv=None):
    """Every flag checked before anything is built or compiled."""
    p = build_parser()
    args = p.parse_args(argv)
    if args.merge:
        return args
    if not args.dan:
        p.error("--dan is required (unless --merge)")
    if args.eval_seconds < args.chunk * 0.008:
        p.error(f"--eval-seconds {args.eval_seconds:g} is less than one --chunk ({args.chunk} steps of 8 ms)")
    return args


def main(argv=None):
    args = parse_args(argv)
    if args.merge:
        merge(args.merge, args.out, args.md)
        print(f"wrote {args.out}" + (f" and {args.md}" if args.md else ""))
        return
    t_start = time.perf_counter()
    if args.cache:
        jax.config.update("jax_compilation_cache_dir", args.cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    facts = common.device_facts()
    print(f"study_modify == dan_jax.modify.modify at defaults: max |diff| {check_equivalence():.2e} mm", flush=True)

    settings = [dict(enabled=0.0)] + (args.settings if args.settings else grid(args.grid))
    S, N = len(settings), args.arms
    print(f"{S} settings x {N} arms = {S * N} arms in one program", flush=True)

    cargs = argparse.Namespace(model=None, seed=args.seed, arms=N)
    arm, models, axes = common.make_arms(cargs, max_batch=S * N)
    dt = arm.plant.dt
    base = LoopParams(safety=SafetyParams(f_thre=args.f_thre, f_fault=max(400.0, 2 * args.f_thre)))
    # Only a template for the checkpoint (its values are replaced by the learned DANs).
    v0 = common.broadcast(network.init(jax.random.key(0), arm.geometric.n_muscles), N)
    step, variables = checkpoint.restore(args.dan, v0)
    motion_seed = args.seed + 3 if args.motion_seed is None else args.motion_seed
    state0 = common.init_states(arm, v0, models, axes, base, motion_seed, N)
    state = experiments.tile_state(state0, S)
    state = loop.set_variables(state, jax.tree.map(lambda x: jnp.concatenate([jnp.asarray(x)] * S), variables))
    tiled_models = experiments._tile(models, S, axes)
    params = stack_params(settings, N, base)

    cfg = LoopConfig(learn=False, modify=True, record_vectors=True, modifier=study_modify)
    fn = loop.batched_rollout(arm.plant, arm.geometric, cfg, model_axes=axes, params_axes=0)
    n_steps = int(round(args.eval_seconds / dt))
    n_steps -= n_steps % args.chunk
    col = Collector(S, N)
    t0 = time.perf_counter()
    t_compile = None
    done = 0
    while done < n_steps:
        state, rec = fn(state, tiled_models, params, args.chunk)
        col(rec)
        done += args.chunk
        el = time.perf_counter() - t0
        if t_compile is None:
            t_compile = el
            t0 = time.perf_counter()
            el = 0.0
        print(f"  {done * dt:6.1f} / {n_steps * dt:.0f} s robot time, {el:6.0f} s wall", flush=True)
        if args.max_wall and time.perf_counter() - t_start > args.max_wall:
            print("stopping early (--max-wall)", flush=True)
            break
    print(f"compiled programs: {fn.n_compiled}", flush=True)
    t_run = time.perf_counter() - t0
    eval_s = done * dt
    rows = col.results(settings, eval_s, dt)
    result = {
        "experiment": "muscle-length modification settings study (paper Sec. IV-C), same motion with/without",
        "dan": f"{args.dan} step {step}",
        "arms": N,
        "eval_seconds": eval_s,
        "complete": done == n_steps,
        "seed": args.seed,
        "motion_seed": motion_seed,
        "f_thre": args.f_thre,
        "n_settings": S,
        "wall_s": {"compile_and_first_chunk": t_compile, "run": t_run, "total": time.perf_counter() - t_start},
        "steps_per_s_all_arms": (done - args.chunk) * S * N / max(t_run, 1e-9),
        "n_compiled": fn.n_compiled,
        "notes": "setting 0 is 'off' (no modification); danger_* counts compare per step with it. "
        "flag_precision_* = fraction of modified steps at which the OFF run is in danger "
        "(same step / within the next 0.5 s). tracking_rms_deg: RMS over joints and steps of "
        "theta - theta_ref (the random motion's joint target); deviation_from_off: theta - theta of "
        "the off run.",
        **facts,
        "results": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    common.write_json(Path(args.out), result)
    print(
        f"{'setting':48s} {'danger%':>8s} {'ep/300s':>8s} {'mod%':>6s} {'move':>6s} {'max':>6s} "
        f"{'prev':>6s} {'intro':>6s} {'track':>6s} {'dev':>6s}"
    )
    for r in rows:
        f = lambda x: float("nan") if x is None else x  # noqa: E731
        print(
            f"{r['label']:48s} {100 * r['danger_fraction']:8.2f} {r['episodes_per_300s']:8.1f} "
            f"{100 * r['modified_fraction']:6.1f} {f(r['move_mm_modified_mean']):6.1f} {r['move_mm_max']:6.1f} "
            f"{r['danger_prevented_steps']:6d} {r['danger_introduced_steps']:6d} {r['tracking_rms_deg']:6.2f} "
            f"{r['deviation_from_off_rms_deg']:6.2f}"
        )
    print(f"wrote {args.out}; wall {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
