"""The long-run table of docs/reliability.md from a ``long_run.py`` output folder (impure: reads files, prints).

    python benchmarks/tools/long_run_table.py runs/long_run_hour            # the markdown table
    python benchmarks/tools/long_run_table.py runs/long_run_hour --summary  # and the per-process facts

A run finished in pieces is several processes, each with its own memory baseline
and first-window compile. Windows that record their ``process`` give the boundaries; for
windows without it they come from the ``resumed at step N`` lines of the folder's
``log*.txt`` files (window ``N / steps-per-window`` is the last one before a restart).
"""

from __future__ import annotations

import json
import re
import statistics
from pathlib import Path

from dan_jax import cli


def process_of_windows(run: Path, history: list, dt: float, window_s: float) -> list:
    """A process label per window: its recorded one, else the one implied by the logs."""
    starts = set()
    for log in sorted(run.glob("log*.txt")):
        for m in re.finditer(r"resumed at step (\d+)", log.read_text(errors="replace")):
            starts.add(int(round(int(m.group(1)) * dt / window_s)))  # windows done before that restart
    labels, current = [], 0
    for i, h in enumerate(history):
        if i in starts:
            current += 1
        labels.append(h.get("process", f"process {current + 1} (from logs)"))
    return labels


def fmt(x, spec):
    return "–" if x is None else format(x, spec)


def ran_on(h: dict) -> str:
    """Where a window ran: 'H100', 'CPU', 'CPU x2' (arms split over 2 host devices); '–' for a window that does not record its device."""
    dev = h.get("device")
    if dev is None:
        return "–"
    name = dev.split(":", 1)[-1]
    name = "CPU" if name == "cpu" else next((w for w in name.split() if w[:1] in "ABHLV" and w[1:2].isdigit()), name)
    return name + (f" x{h['n_devices']}" if h.get("n_devices", 1) > 1 else "")


def table(history: list) -> str:
    rows = [
        "| t [s] | ran on | wall [s] | agreement | balanced acc. | data kept | updates | loss mean / max | BN max \\|mean\\| "
        "| BN var range | median arm's max var | RSS [MiB] | RSS after trim [MiB] |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for h in history:
        bn = h["bn"]
        loss = f"{fmt(h['loss_mean'], '.3f')} / {fmt(h['loss_max'], '.3f')}"
        rows.append(
            f"| {h['t_robot_s']:.0f} | {ran_on(h)} | {h['wall_s']:.0f} | {h['agreement']:.3f} | {h['balanced_accuracy']:.3f} "
            f"| {h['data_kept']} | {h['updates']} | {loss} | {bn['max_abs_mean']:.2f} "
            f"| {bn['min_var']:.3f}–{bn['max_var']:.2f} | {fmt(bn.get('median_arm_max_var'), '.2f')} "
            f"| {h['rss_bytes'] / 2**20:.0f} "
            f"| {fmt(h['rss_after_trim_bytes'] / 2**20 if 'rss_after_trim_bytes' in h else None, '.0f')} |"
        )
    return "\n".join(rows)


def summary(history: list, labels: list) -> dict:
    procs: dict = {}
    for h, lab in zip(history, labels):
        procs.setdefault(lab, []).append(h)
    out = {}
    for lab, ws in procs.items():
        out[lab] = {
            "windows": f"{history.index(ws[0]) + 1}-{history.index(ws[-1]) + 1}",
            # older windows do not record it (in long_run_hour those all ran on the CPU)
            "device": ws[0].get("device", "not recorded"),
            "rss_first_MiB": round(ws[0]["rss_bytes"] / 2**20),
            "rss_last_MiB": round(ws[-1]["rss_bytes"] / 2**20),
            "rss_growth_MiB": round((ws[-1]["rss_bytes"] - ws[0]["rss_bytes"]) / 2**20),
            **(
                {"rss_after_trim_first_last_MiB": [round(t[0] / 2**20), round(t[-1] / 2**20)]}
                if (t := [h["rss_after_trim_bytes"] for h in ws if "rss_after_trim_bytes" in h])
                else {}
            ),
            "wall_s": round(sum(h["wall_s"] for h in ws)),
            # a process's first window includes its compile
            "wall_s_first": round(ws[0]["wall_s"]),
            "wall_s_median_after_first": round(statistics.median(h["wall_s"] for h in ws[1:])) if ws[1:] else None,
        }
    late = [h for h in history if h["t_robot_s"] > 120]
    out["since t > 120 s"] = {
        "agreement": [min(h["agreement"] for h in late), max(h["agreement"] for h in late)] if late else None,
        "balanced_accuracy": [min(h["balanced_accuracy"] for h in late), max(h["balanced_accuracy"] for h in late)]
        if late
        else None,
        "all_finite": all(
            h["loss_nonfinite"] == 0 and h["learner_nonfinite_arms"] == 0 and h["bn"]["finite"] for h in history
        ),
    }
    return out


def build_parser():
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "run", type=cli.directory(containing="long_run.json"), help="long_run.py --out folder (long_run.json, log*.txt)"
    )
    p.add_argument("--summary", action="store_true", help="also print per-process memory and wall time")
    return p


def parse_args(argv=None):
    """Every flag checked before anything is built or compiled."""
    p = build_parser()
    args = p.parse_args(argv)
    args.run = Path(args.run)
    return args


def main(argv=None):
    args = parse_args(argv)
    d = json.loads((args.run / "long_run.json").read_text())
    history = d["windows"]
    steps_per_window = None
    if len(history) and d["timing"].get("arm_steps"):
        steps_per_window = d["timing"]["arm_steps"] / len(history) / d["config"]["arms"]
    dt = d["config"]["window"] / steps_per_window if steps_per_window else 0.008
    print(table(history))
    if args.summary:
        labels = process_of_windows(args.run, history, dt, d["config"]["window"])
        print(json.dumps(summary(history, labels), indent=1))


if __name__ == "__main__":
    main()
