"""The evaluation grid: identical metrics on every executor, failed jobs, outputs."""

from __future__ import annotations

import base64
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from loopwatch.evaluation import (
    METRIC_COLUMNS,
    TIMING_COLUMNS,
    evaluate,
    read_plan,
    run_evaluation,
    run_evaluation_plan,
)
from loopwatch.evaluation_jobs import recorded_entries
from loopwatch.errors import LoopwatchError

HERE = Path(__file__).parent
CONFIG = HERE / "tiny-config.toml"
SCENARIO = HERE / "tiny-scenario.toml"
BROKEN = HERE / "broken-scenario.toml"  # names a simulator that does not exist


def comparable(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.drop(columns=list(TIMING_COLUMNS)).reset_index(drop=True)


@pytest.fixture(scope="module")
def in_process(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval-inprocess")
    return evaluate([CONFIG], [SCENARIO, BROKEN], 2, out, jobs=1, progress=False, learning_seeds=2), out


def test_grid_has_one_row_per_config_scenario_seed_fault_sorted(in_process):
    result, _ = in_process
    m = result.metrics
    assert list(m.columns) == list(METRIC_COLUMNS)
    ok = m[m["scenario"] == "tiny"]
    # per seed: the healthy stretches + the two faulty flights' (fault, severity)
    assert ok.groupby("seed")["fault"].apply(list).to_dict() == {
        0: ["none", "command-error", "leakage"], 1: ["none", "command-error", "leakage"]}
    assert (ok["error"] == "").all()
    keys = list(zip(m["config"], m["scenario"], m["seed"]))
    assert keys == sorted(keys)
    none = ok[ok["fault"] == "none"]
    assert (none["n_flights"] == 1).all()
    assert (none["exposure_h"] > 0).all()
    assert (ok["monitoring_cpu_s_per_h"] > 0).all() and (ok["calibration_cpu_s_per_h"] > 0).all()
    faulty = ok[ok["fault"] != "none"]
    assert faulty["detection_rate"].between(0, 1).all()
    assert faulty["auc"].dropna().between(0, 1).all()
    assert set(faulty["isolation_expected"]) == {"spectral_energy[DMD]"}


def test_metrics_summary_and_report_have_the_coverage_of_the_flights(in_process):
    result, out = in_process
    ok = result.metrics[result.metrics["scenario"] == "tiny"]
    for col in ("scored_fraction", "scored_fraction_min", "plateau_scored_fraction", "plateau_scored_fraction_min"):
        assert ok[col].between(0.0, 1.0).all(), col
    assert (ok["scored_fraction_min"] <= ok["scored_fraction"]).all()
    healthy = ok[ok["fault"] == "none"]
    job = next(j for j in result.jobs if j["scenario"] == "tiny" and j["seed"] == 0)
    flight = next(t for t in job["traces"] if t.name == "flight-healthy")
    assert healthy["scored_fraction"].iloc[0] == flight.coverage.scored_fraction
    assert flight.coverage.duration_s == pytest.approx(flight.duration_s, rel=1e-9)
    row = "| coverage (scored % of flight / of plateau time) | "
    tiny = (out / "summary.md").read_text().split("\n## tiny\n", 1)[1].split("\n## ", 1)[0]
    line = next(x for x in tiny.splitlines() if x.startswith(row))
    mean = healthy["scored_fraction"].mean() * 100
    assert line.startswith(f"{row}{mean:.0f} ± ") and " % / " in line
    assert "coverage, worst flight (scored % of flight / of plateau time)" in (out / "summary.md").read_text()
    assert tiny.count(row) == 3  # the healthy stretches and the two faults' tables
    assert "<td>coverage (scored % of flight / of plateau time)</td>" in (out / "report.html").read_text()


def test_failing_job_is_reported_and_does_not_abort_the_others(in_process):
    result, out = in_process
    m = result.metrics
    broken = m[m["scenario"] == "broken"]
    assert len(broken) == 2  # one row per seed (its faults are unknown: it never simulated)
    assert broken["error"].str.contains("no-such-simulator").all()
    assert (m[m["scenario"] == "tiny"]["error"] == "").all()
    assert [(j["scenario"], j["seed"]) for j in result.failures] == [("broken", 0), ("broken", 1)]
    summary = (out / "summary.md").read_text()
    failed_section = summary.split("## Failed jobs", 1)[1]
    assert failed_section.count("| tiny-config | broken |") == 2
    assert "no-such-simulator" in (out / "report.html").read_text()


def test_outputs_exist_and_agree_with_the_metrics(in_process):
    result, out = in_process
    csv = pd.read_csv(out / "metrics.csv", keep_default_na=False, na_values=[""])
    parquet = pd.read_parquet(out / "metrics.parquet")
    assert len(csv) == len(parquet) == len(result.metrics)
    np.testing.assert_allclose(parquet["far_per_h"].to_numpy(float), result.metrics["far_per_h"].to_numpy(float),
                               rtol=0, atol=0)
    np.testing.assert_allclose(csv["auc"].to_numpy(float), parquet["auc"].to_numpy(float), rtol=1e-12)
    assert list(csv["fault"]) == list(parquet["fault"])
    pngs = sorted(p.name for p in (out / "plots").glob("*.png"))
    assert pngs == ["chart-command-error.png", "chart-leakage.png", "overview-delay-tiny.png",
                    "overview-roc-tiny.png", "roc-tiny-config.png"]
    for p in (out / "plots").glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    page = (out / "report.html").read_text()
    embedded = re.findall(r"src=['\"]data:image/png;base64,([A-Za-z0-9+/=]+)['\"]", page)
    assert len(embedded) == len(pngs)
    assert {base64.b64decode(e) for e in embedded} == {p.read_bytes() for p in (out / "plots").glob("*.png")}
    assert "http://" not in page and "https://" not in page  # readable offline
    summary = (out / "summary.md").read_text()
    # the healthy false-alarm rate of seeds 0 and 1, as mean ± std, in the summary
    far = result.metrics.query("scenario == 'tiny' and fault == 'none'")["far_per_h"].to_numpy()
    assert "| false alarms / flight h |" in summary
    assert ("± " in summary) and ("| tiny-config (2 seed(s)) |" in summary)
    assert np.isfinite(far).all()


def test_process_pool_gives_identical_metrics(in_process, tmp_path):
    result, _ = in_process
    pool = evaluate([CONFIG], [SCENARIO, BROKEN], 2, tmp_path, jobs=2, progress=False, learning_seeds=2)
    assert pool.executor.startswith("process pool")
    pd.testing.assert_frame_equal(comparable(pool.metrics), comparable(result.metrics), check_exact=True)


def test_dask_local_cluster_gives_identical_metrics(in_process, tmp_path):
    pytest.importorskip("distributed", reason="distributed not installed: pip install 'loopwatch[dask]'")
    result, _ = in_process
    dask = evaluate([CONFIG], [SCENARIO, BROKEN], 2, tmp_path, jobs=2, scheduler="local", progress=False,
                    learning_seeds=2)
    assert dask.executor.startswith("dask LocalCluster")
    pd.testing.assert_frame_equal(comparable(dask.metrics), comparable(result.metrics), check_exact=True)


def test_recorded_scenario_reads_files_with_their_truth(tmp_path):
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario, simulate_scenario

    recs = simulate_scenario(read_scenario(SCENARIO), 0, get_registry())
    data = tmp_path / "data"
    data.mkdir()
    lines = ["[scenario]", 'name = "tiny-recorded"', ""]
    for r in recs:
        r.data.to_parquet(data / f"{r.name}.parquet", index=False)
        t = r.truth
        truth = f'kind = "{t["kind"]}", fault = "{t["fault"]}", severity = {t["severity"]}'
        if t["onset_time"] is not None:
            truth += f', onset_time = {t["onset_time"]}'
        lines += ["[[recordings]]", f'file = "data/{r.name}.parquet"', f"truth = {{ {truth} }}", ""]
    sc = tmp_path / "recorded.toml"
    sc.write_text("\n".join(lines))
    entries = recorded_entries(read_scenario(sc))
    assert [e["name"] for e in entries] == [r.name for r in recs]
    assert entries[2]["truth"]["signal"] == "leakage"  # from the fault type
    res = evaluate([CONFIG], [sc, SCENARIO], 3, tmp_path / "out", jobs=1, progress=False, learning_seeds=2)
    m = res.metrics
    rec = m[m["scenario"] == "tiny-recorded"]
    assert set(rec["seed"]) == {0}  # recorded data does not depend on the seed: one job
    sim = m[(m["scenario"] == "tiny") & (m["seed"] == 0)]
    # the same recordings, simulated or read back, give the same metrics
    cols = ["fault", "severity", "windows", "false_alarms", "far_per_h", "detection_rate", "delay_s", "auc"]
    pd.testing.assert_frame_equal(rec[cols].reset_index(drop=True), sim[cols].reset_index(drop=True))


def test_recorded_scenario_with_unknown_truth_key_is_refused(tmp_path):
    sc = tmp_path / "bad.toml"
    sc.write_text('[[recordings]]\nfile = "x.csv"\ntruth = { kind = "flight", onset = 3.0 }\n')
    with pytest.raises(LoopwatchError, match=r"recordings\[0\]\.truth: unknown key\(s\) \['onset'\]"):
        evaluate([CONFIG], [sc], 1, tmp_path / "out", jobs=1, progress=False)


def test_user_errors_raise_loopwatch_errors(tmp_path):
    with pytest.raises(LoopwatchError, match="no such config"):
        evaluate([tmp_path / "missing.toml"], [SCENARIO], 1, tmp_path, jobs=1, progress=False)
    with pytest.raises(LoopwatchError, match="^seeds: "):
        evaluate([CONFIG], [SCENARIO], 0, tmp_path, jobs=1, progress=False)
    with pytest.raises(LoopwatchError, match="^jobs: "):
        evaluate([CONFIG], [SCENARIO], 1, tmp_path, jobs=0, progress=False)


def test_cli_evaluate_writes_outputs_and_prints_progress_lines(tmp_path, capsys):
    from loopwatch.cli import main

    rc = main(["evaluate", "--configs", str(CONFIG), "--scenarios", str(SCENARIO), "--seeds", "1",
               "--out", str(tmp_path), "--jobs", "1", "--learning-seeds", "2"])
    assert rc == 0
    captured = capsys.readouterr()
    assert "evaluate: 1/1 done" in captured.err
    assert "evaluated 1 job(s) on in-process" in captured.out
    assert (tmp_path / "metrics.parquet").exists() and (tmp_path / "report.html").exists()


def test_run_evaluation_takes_values_not_a_namespace(tmp_path):
    result = run_evaluation([str(CONFIG)], [str(SCENARIO)], 1, str(tmp_path), jobs=1, signatures=None,
                            isolator=None, learning_seeds=None, learning_severities=None)
    assert set(result.metrics["fault"]) == {"none", "command-error", "leakage"}


def test_bundled_paper_plan_names_existing_files():
    from loopwatch.reproduce import bundled

    plan = read_plan(bundled("evaluations", "paper.toml"))
    assert [Path(p).name for p in plan["configs"]] == ["paper.toml", "loss-ratio.toml", "kalman.toml", "baseline.toml"]
    assert [Path(p).name for p in plan["scenarios"]] == ["paper-figure8.toml", "physical-faults.toml",
                                                         "plant-b-physical-faults.toml", "healthy-fleet.toml",
                                                         "plant-b-healthy-fleet.toml"]
    assert all(Path(p).exists() for p in plan["configs"] + plan["scenarios"])
    assert plan["seeds"] >= 1 and plan["target_far"] == 0.1


def test_run_evaluation_plan_resolves_paths_relative_to_the_plan(tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text(f'[evaluation]\nconfigs = ["{CONFIG}"]\nscenarios = ["{SCENARIO}"]\nseeds = 1\n'
                    'target_far = 0.5\n')
    result = run_evaluation_plan(plan, tmp_path / "out", jobs=1, progress=False)
    assert len(result.jobs) == 1 and not result.failures


def test_scheduler_without_distributed_says_how_to_install_it(monkeypatch, tmp_path):
    import sys

    from loopwatch.executors import make_executor

    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(LoopwatchError, match=r"pip install 'loopwatch\[dask\]'"):
        with make_executor(jobs=2, scheduler="local"):
            pass


def _worker_config() -> tuple:
    import dask

    return tuple(dask.config.get(k) for k in ("distributed.worker.profile.enabled", "distributed.admin.tick.interval",
                                              "distributed.admin.system-monitor.interval"))


def test_the_local_cluster_runs_without_the_statistical_profiler_and_slow_ticks_and_the_callers_config_is_kept():
    import dask
    import distributed  # noqa: F401  (registers its configuration defaults)

    from loopwatch.executors import DaskExecutor

    before = _worker_config()
    with DaskExecutor("local", workers=1) as executor:
        assert list(executor._client.run(_worker_config).values()) == [(False, "1s", "5s")]
        # the scheduler runs in this process: its periodic callbacks were made under it (ms)
        callbacks = executor._cluster.scheduler.periodic_callbacks
        assert (callbacks["tick"].callback_time, callbacks["monitor"].callback_time) == (1000, 5000)
    assert _worker_config() == before


def test_single_threaded_blas_restores_the_thread_count():
    import scipy.linalg  # noqa: F401

    from loopwatch.executors import _loaded_openblas, single_threaded_blas

    libs = _loaded_openblas()
    before = [get() for _, get in libs]
    with single_threaded_blas():
        assert all(get() == 1 for _, get in libs)
        with single_threaded_blas():  # re-entrant
            assert all(get() == 1 for _, get in libs)
    assert [get() for _, get in libs] == before


def test_calibration_flights_are_calibrated_on_and_not_scored(tmp_path):
    """--calibration-flights 1: the engine's first healthy flight joins the ground test in
    calibration (its plateaus become regimes), and no metric is computed on it."""
    result = evaluate([CONFIG], [SCENARIO], 1, tmp_path, jobs=1, progress=False, calibration_flights=1,
                      signatures="none")
    job = result.jobs[0]
    assert job["error"] is None
    assert [t.name for t in job["traces"]] == ["flight-leak", "flight-command"]
    none = result.metrics.query("fault == 'none'")
    assert (none["n_flights"] == 0).all()
    assert "--calibration-flights 1" in (tmp_path / "summary.md").read_text()


def test_calibration_flights_take_each_engines_first_healthy_flights_in_order():
    from loopwatch.evaluation import calibration_flights

    flights = [("a", {"engine": "E1", "fault": "none"}), ("b", {"engine": "E1", "fault": "leakage"}),
               ("c", {"engine": "E2", "fault": "none"}), ("d", {"engine": "E1", "fault": "none"}),
               ("e", {"engine": "E2", "fault": "none"})]
    extra, rest = calibration_flights(flights, 1)
    assert [r for r, _ in extra] == ["a", "c"] and [r for r, _ in rest] == ["b", "d", "e"]
    extra, rest = calibration_flights(flights, 0)
    assert extra == [] and [r for r, _ in rest] == ["a", "b", "c", "d", "e"]


def test_a_negative_number_of_calibration_flights_is_refused():
    with pytest.raises(LoopwatchError, match="^calibration_flights: expected a whole number >= 0, got -1$"):
        evaluate([CONFIG], [SCENARIO], 1, "unused", jobs=1, progress=False, calibration_flights=-1)


class _FakeBlas:
    """A stand-in for one loaded OpenBLAS: its thread count and every set call."""

    def __init__(self, n: int):
        self.n, self.calls = n, []

    def set(self, n: int) -> None:
        self.calls.append(n)
        self.n = n

    def get(self) -> int:
        return self.n


def test_single_threaded_blas_changes_only_what_is_not_one_thread_and_puts_back_what_it_found(monkeypatch):
    from loopwatch import blas as executors  # loopwatch.executors re-exports it

    busy, idle = _FakeBlas(4), _FakeBlas(1)
    monkeypatch.setattr(executors, "_loaded_openblas", lambda: [(busy.set, busy.get), (idle.set, idle.get)])
    with pytest.raises(RuntimeError):
        with executors.single_threaded_blas():
            assert (busy.n, idle.n) == (1, 1)
            raise RuntimeError("a job that fails")
    assert (busy.n, busy.calls, idle.calls) == (4, [1, 4], [])  # restored on the way out; 1 never touched
    with executors.single_threaded_blas():
        busy.set(2)  # someone else's change inside the block is left as it is
    assert busy.n == 2


def test_the_command_line_runs_at_one_blas_thread_unless_the_user_chose_a_count(monkeypatch):
    """``one_thread_for_the_command``: the CLI's process at one BLAS thread (its numbers a
    pool worker's on any machine), the variables set for libraries loaded later and child
    processes; the process not marked a worker (scoped blocks keep restoring); a count the
    user set (any of the variables) kept."""
    from loopwatch import blas as executors

    blas = _FakeBlas(4)
    monkeypatch.setattr(executors, "_loaded_openblas", lambda: [(blas.set, blas.get)])
    monkeypatch.setattr(executors, "_blas_worker", False)
    for var in executors._BLAS_THREAD_VARS:
        monkeypatch.delenv(var, raising=False)
    assert executors.one_thread_for_the_command() is True
    assert blas.calls == [1] and not executors._blas_worker
    assert all(os.environ[var] == "1" for var in executors._BLAS_THREAD_VARS)

    chosen = _FakeBlas(3)
    monkeypatch.setattr(executors, "_loaded_openblas", lambda: [(chosen.set, chosen.get)])
    for var in executors._BLAS_THREAD_VARS:
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert executors.one_thread_for_the_command() is False
    assert chosen.calls == [] and "OPENBLAS_NUM_THREADS" not in os.environ


def test_a_command_run_leaves_every_loaded_openblas_at_one_thread():
    """A fresh interpreter without the variables: after ``main`` every OpenBLAS loaded
    (numpy's, and scipy's loaded after the command started) runs one thread."""
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                                                            "MKL_NUM_THREADS")}
    code = ("from loopwatch.cli import main\n"
            "assert main(['plugins']) == 0\n"
            "import scipy.linalg\n"
            "from loopwatch.blas import _loaded_openblas\n"
            "import sys\n"
            "print('threads', [get() for _, get in _loaded_openblas()], file=sys.stderr)")
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    counts = json.loads(done.stderr.strip().splitlines()[-1].split(" ", 1)[1])
    assert counts and set(counts) == {1}


def test_a_pool_worker_sets_one_blas_thread_once_and_jobs_leave_it(monkeypatch):
    from loopwatch import blas as executors

    blas = _FakeBlas(4)
    monkeypatch.setattr(executors, "_loaded_openblas", lambda: [(blas.set, blas.get)])
    monkeypatch.setattr(executors, "_blas_worker", False)
    for var in executors._BLAS_THREAD_VARS:
        monkeypatch.setenv(var, "8")
    executors.limit_worker_threads()
    assert executors._blas_worker and blas.calls == [1]
    assert all(os.environ[var] == "1" for var in executors._BLAS_THREAD_VARS)
    with executors.single_threaded_blas():
        pass
    assert blas.calls == [1] and blas.n == 1  # the worker's count, for its lifetime
