"""benchmarks/long_run.py's verdicts over a run finished in pieces on different devices."""

from pathlib import Path

from dan_jax.testing import load_script

BENCH = Path(__file__).parents[1] / "benchmarks"
long_run = load_script(BENCH / "long_run.py")


def window(t, process, rss, device_bytes=None):
    h = {
        "t_robot_s": t,
        "agreement": 0.9,
        "loss_nonfinite": 0,
        "learner_nonfinite_arms": 0,
        "bn": {"finite": True, "max_abs_mean": 1.0, "max_var": 2.0, "min_var": 0.5, "median_arm_max_var": 1.5},
        "rss_bytes": rss,
        "process": process,
    }
    if device_bytes is not None:
        h["device_bytes_in_use"] = device_bytes
    return h


def test_overall_mixes_gpu_and_cpu_pieces():
    """A GPU piece (device memory) then a CPU piece (RSS only): each process's growth uses its own key."""
    history = [
        window(60, "gpu", 900, 100),
        window(120, "gpu", 950, 104),
        window(180, "cpu", 2000),
        window(240, "cpu", 2030),
    ]
    o = long_run.overall(history)
    assert o["memory_key"] == "rss_bytes"  # the only key every window has
    assert o["memory_key_per_process"] == {"gpu": "device_bytes_in_use", "cpu": "rss_bytes"}
    assert o["memory_growth_within_processes_bytes"] == {"gpu": 4, "cpu": 30}
    assert o["windows"] == 4 and o["t_robot_s"] == 240


def test_overall_device_memory_when_every_window_has_it():
    """A run wholly on a GPU is judged by device memory."""
    o = long_run.overall([window(60, "gpu", 900, 100), window(120, "gpu", 990, 101)])
    assert o["memory_key"] == "device_bytes_in_use" and o["memory_growth_after_first_window_bytes"] == 1


def test_table_names_where_each_window_ran():
    """The table's 'ran on' column: the GPU model, the CPU, and the host devices the arms were split over."""
    lt = load_script(BENCH / "tools" / "long_run_table.py")
    assert lt.ran_on({"device": "gpu:NVIDIA H100 80GB HBM3"}) == "H100"
    assert lt.ran_on({"device": "gpu:NVIDIA H200"}) == "H200"
    assert lt.ran_on({"device": "cpu:cpu", "n_devices": 2}) == "CPU x2"
    assert lt.ran_on({"device": "cpu:cpu", "n_devices": 1}) == "CPU"
    assert lt.ran_on({}) == "–"  # windows from before devices were recorded


def test_summary_separates_each_process_first_window():
    """Per process: the first window's wall time (its compile) apart from the median of the rest."""
    lt = load_script(BENCH / "tools" / "long_run_table.py")
    ws = [
        dict(window(60 * i, p, 1000), wall_s=w, balanced_accuracy=0.8)
        for i, (p, w) in enumerate([("a", 500), ("a", 200), ("a", 300), ("a", 250), ("b", 90)], 1)
    ]
    out = lt.summary(ws, [h["process"] for h in ws])
    assert (out["a"]["wall_s_first"], out["a"]["wall_s_median_after_first"]) == (500, 250)
    assert out["a"]["windows"] == "1-4" and out["b"]["wall_s_median_after_first"] is None
