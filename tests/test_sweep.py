"""The sweep (eval.sweep): its estimate of the time left, its progress lines, and the Ray backend
on a real local cluster whose first run loses its worker process (no mocks: the task is retried)."""

from __future__ import annotations

import pandas as pd
import pytest

from eval.configs import load_experiment
from eval.runs import plan_runs, run_cost
from eval.sweep import SweepProgress
from fault_injection import ray_runtime_env
from helpers import QUICK_SLICE, metrics_table


def test_sweep_eta_waits_for_a_run_then_prices_the_rest_by_planned_cost():
    config = load_experiment(quick=True)
    specs = plan_runs(config, algorithms=config["algorithms"])
    rate = {"qcp": 0.03, "td-search": 0.01, "vanilla-uct": 0.02, "random-uct": 0.015, "qcp-q0": 0.025, "qcp-paper": 0.035,  # s per cost
            "dqn": 0.004, "ppo": 0.002, "ppo-shared": 0.003}
    progress = SweepProgress(specs, workers=2, disable=True)
    assert progress.seconds_left() is None, "no estimate before a run has finished"
    for i, spec in enumerate(specs):
        progress.update(spec, run_cost(spec) * rate[spec.algo])
        rest = specs[i + 1:]
        if {s.algo for s in rest} <= {s.algo for s in specs[:i + 1]}:  # every algorithm of the rest measured
            truth = sum(run_cost(s) * rate[s.algo] for s in rest) / min(2, max(len(rest), 1))
            assert progress.seconds_left() == pytest.approx(truth)
    # the first estimate: the other runs' planned cost at the first run's rate, over the 2 workers
    # (tqdm's was the elapsed time, worker start-up included, times 23 runs)
    progress = SweepProgress(specs, workers=2, disable=True)
    progress.update(specs[0], run_cost(specs[0]) * rate[specs[0].algo])
    assert progress.seconds_left() == pytest.approx(sum(map(run_cost, specs[1:])) * rate[specs[0].algo] / 2)


def test_sweep_progress_is_lines_when_not_on_a_terminal(capsys):
    config = load_experiment(quick=True)
    specs = plan_runs(config, algorithms=["qcp", "random-uct"], games=["coopnav"])  # 4 runs
    progress = SweepProgress(specs, workers=2)  # pytest's stderr is no terminal
    for spec in specs:
        progress.update(spec, run_cost(spec) * 0.01)
    progress.close()
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = err.strip().splitlines()
    assert lines[0].startswith("runs: 1/4 (25%)") and lines[-1].startswith("runs: 4/4 (100%)") and len(lines) == 4


@pytest.mark.slow
def test_ray_backend_on_a_local_cluster_retries_a_lost_worker(quick, tmp_path):
    ray = pytest.importorskip("ray")
    from eval.__main__ import main

    marker = tmp_path / "fault-marker"
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env=ray_runtime_env(marker, OMP_NUM_THREADS="1"))
    try:
        out = tmp_path / "results"
        assert main(["paper", "--quick", "--out", str(out), "--backend", "ray", "--no-progress", *QUICK_SLICE]) == 0
    finally:
        ray.shutdown()
    assert marker.exists(), "no worker was killed: the retry path was not exercised"
    sliced = metrics_table(quick, lambda f: (f["game"] == "handover") & f["algo"].isin(["random-uct", "td-search"]))
    pd.testing.assert_frame_equal(metrics_table(out), sliced)  # same numbers as local
