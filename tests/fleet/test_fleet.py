"""loopwatch fleet (specs/fleet.md): same results whatever the executor, a killed worker,
reruns, failed flights, partitioned datasets, calibrations per engine, refused input."""

from __future__ import annotations

import os
import shutil
import signal
import threading

import pandas as pd
import pytest

from fleet_helpers import BASELINE, fleet_run, history_rows, record_files


def _flight_count(tiny_fleet) -> int:
    return len(list(tiny_fleet["flights"].glob("*.parquet")))


def test_reference_run_stores_every_flight_once_and_scores_both_engines(tiny_fleet, reference_run):
    result, out = reference_run
    n = _flight_count(tiny_fleet)
    assert n == 24 and result.done == n and result.skipped == 0 and result.failures == []
    rows = history_rows(out / "history.sqlite")
    assert len(rows) == n and len({(r[0], r[1]) for r in rows}) == n
    assert sorted(record_files(out)) == sorted(f"engine={e}/cycle-{e}-c{c:03d}.parquet"
                                               for e in ("E1", "E2") for c in range(1, 13))
    flights = pd.read_parquet(out / "flights.parquet")
    assert list(flights.groupby("engine")["cycle"].apply(list)) == [list(range(1, 13))] * 2
    # E2 leaks from cycle 10 to severity 0.8 at cycle 12: its last flight alarms, E1's do not
    last = flights.groupby("engine").tail(1).set_index("engine")
    assert bool(last.loc["E2", "alarm"]) and not flights[flights["engine"] == "E1"]["alarm"].any()
    records = pd.read_parquet(out / "records" / "engine=E2" / "cycle-E2-c012.parquet")
    assert set(records["recording"]) == {"cycle-E2-c012"} and len(records) > 0


def test_dask_local_cluster_gives_bitwise_the_records_and_history_of_the_in_process_run(
        tiny_fleet, reference_run, tmp_path):
    pytest.importorskip("distributed", reason="distributed not installed: pip install 'loopwatch[dask]'")
    _, ref = reference_run
    result = fleet_run(tiny_fleet, tmp_path / "out", jobs=2, scheduler="local")
    assert result.executor.startswith("dask LocalCluster (2 workers")
    assert record_files(tmp_path / "out") == record_files(ref)
    assert history_rows(tmp_path / "out" / "history.sqlite") == history_rows(ref / "history.sqlite")


@pytest.mark.parametrize("per_job", [1, 2], ids=["one-flight-per-job", "two-flights-per-job"])
def test_a_process_pool_of_two_with_a_worker_killed_mid_run_gives_bitwise_the_in_process_results(
        tiny_fleet, reference_run, tmp_path, capsys, per_job):
    """One run for two properties (a pool costs seconds to spawn): the records, history
    and flight table of a 2-process pool are the in-process run's, byte for byte, and a
    worker killed mid-run loses no flight and stores none twice (its lost flights are run
    again on a fresh pool)."""
    _, ref = reference_run
    killed = []

    def kill_once(res):
        if not killed:  # the worker that returned the first job dies; 22 or more flights are still to come
            killed.append(res["pid"])
            os.kill(res["pid"], signal.SIGKILL)

    result = fleet_run(tiny_fleet, tmp_path / "out", jobs=2, on_result=kill_once, flights_per_job=per_job)
    assert result.executor.startswith("process pool (2 workers")
    assert len({pid for pid, _ in result.worker_samples}) >= 2  # flights done by more than one worker
    assert killed and result.failures == []
    assert "lost with a worker" in capsys.readouterr().err
    assert result.done == _flight_count(tiny_fleet)
    assert killed[0] not in {pid for pid, _ in result.worker_samples[per_job:]}  # it never came back
    assert history_rows(tmp_path / "out" / "history.sqlite") == history_rows(ref / "history.sqlite")
    assert record_files(tmp_path / "out") == record_files(ref)
    assert (tmp_path / "out" / "flights.parquet").read_bytes() == (ref / "flights.parquet").read_bytes()


def test_a_rerun_skips_the_stored_flights_and_a_partial_run_resumes_to_the_same_results(
        tiny_fleet, reference_run, tmp_path):
    _, ref = reference_run
    out = tmp_path / "out"
    first = fleet_run(tiny_fleet, out, jobs=1, pattern="*-c00[1-5].parquet")  # a run "crashed" after 5 cycles
    assert first.done == 10 and first.skipped == 0
    second = fleet_run(tiny_fleet, out, jobs=1)
    assert second.skipped == 10 and second.done == 14
    assert history_rows(out / "history.sqlite") == history_rows(ref / "history.sqlite")
    assert record_files(out) == record_files(ref)
    stamps = {p: p.stat().st_mtime_ns for p in (out / "records").rglob("*.parquet")}
    third = fleet_run(tiny_fleet, out, jobs=1)
    assert third.skipped == 24 and third.done == 0
    assert {p: p.stat().st_mtime_ns for p in (out / "records").rglob("*.parquet")} == stamps
    assert history_rows(out / "history.sqlite") == history_rows(ref / "history.sqlite")


def test_a_run_after_a_scored_run_resumes_the_engine_scores_to_the_results_of_one_run(
        tiny_fleet, reference_run, tmp_path):
    # cycles 1-9 first: the baseline of 9, so each engine is scored and its rows keyed
    _, ref = reference_run
    out = tmp_path / "out"
    first = fleet_run(tiny_fleet, out, jobs=1, pattern="*-c00[1-9].parquet")
    assert first.done == 18 and all(s is not None and s.resumed == 0 for s in first.scoring.values())
    second = fleet_run(tiny_fleet, out, jobs=1)
    assert second.done == 6
    # the nine stored flights of each engine kept, the three new ones scored from their state
    assert {e: (s.resumed, len(s.rows)) for e, s in second.scoring.items()} == {"E1": (9, 3), "E2": (9, 3)}
    assert history_rows(out / "history.sqlite") == history_rows(ref / "history.sqlite")
    assert (out / "flights.parquet").read_bytes() == (ref / "flights.parquet").read_bytes()
    third = fleet_run(tiny_fleet, out, jobs=1)  # nothing new: every flight kept, nothing rewritten
    assert {e: (s.resumed, len(s.rows)) for e, s in third.scoring.items()} == {"E1": (12, 0), "E2": (12, 0)}
    assert history_rows(out / "history.sqlite") == history_rows(ref / "history.sqlite")
    assert (out / "flights.parquet").read_bytes() == (ref / "flights.parquet").read_bytes()


def test_loopwatch_cycles_run_in_two_parts_resumes_to_the_history_of_one_run(tiny_fleet, tmp_path):
    from loopwatch.cycles import run_cycles
    from loopwatch.registry import get_registry

    files = sorted(str(p) for p in tiny_fleet["flights"].glob("*.parquet"))
    cal, reg = str(tiny_fleet["calibration"]), get_registry(autoload=False)
    one = run_cycles(cal, str(tmp_path / "one.sqlite"), files, baseline=BASELINE, quiet=True, registry=reg)
    early = [f for f in files if int(f[-11:-8]) <= 10]
    run_cycles(cal, str(tmp_path / "two.sqlite"), early, baseline=BASELINE, quiet=True, registry=reg)
    two = run_cycles(cal, str(tmp_path / "two.sqlite"), [f for f in files if f not in early], baseline=BASELINE,
                     quiet=True, registry=reg)
    assert {e: s.resumed for e, s in two.items()} == {"E1": 10, "E2": 10}
    assert history_rows(tmp_path / "two.sqlite") == history_rows(tmp_path / "one.sqlite")
    for e in one:
        pd.testing.assert_frame_equal(two[e].table, one[e].table, check_exact=True)


def test_a_bad_flight_file_is_reported_and_the_others_go_on(tiny_fleet, tmp_path):
    flights = tmp_path / "flights"
    shutil.copytree(tiny_fleet["flights"], flights)
    bad = flights / "cycle-E1-c013.parquet"
    bad.write_bytes(b"PAR1 this is not a parquet file")
    out = tmp_path / "out"
    result = fleet_run(tiny_fleet, out, source=flights, jobs=1)
    assert result.done == 24
    assert [(f["engine"], f["flight"], f["file"], f["stage"]) for f in result.failures] == \
        [("E1", "cycle-E1-c013", str(bad), "reading")]
    table = pd.read_csv(out / "failures.csv")
    assert table["file"].tolist() == [str(bad)] and "cycle-E1-c013" in table["flight"].tolist()
    assert str(bad) in (out / "report.html").read_text()
    assert not (out / "records" / "engine=E1" / "cycle-E1-c013.parquet").exists()
    again = fleet_run(tiny_fleet, out, source=flights, jobs=1)  # a failed flight is not stored: tried again
    assert again.skipped == 24 and [f["flight"] for f in again.failures] == ["cycle-E1-c013"]


def test_several_flights_per_job_give_bitwise_the_one_flight_per_job_results(tiny_fleet, reference_run, tmp_path):
    _, ref = reference_run
    result = fleet_run(tiny_fleet, tmp_path / "out", jobs=1, flights_per_job=5)  # 24 = 4 x 5 + 4
    assert result.done == 24 and result.failures == [] and len(result.worker_samples) == 24
    assert history_rows(tmp_path / "out" / "history.sqlite") == history_rows(ref / "history.sqlite")
    assert record_files(tmp_path / "out") == record_files(ref)
    assert (tmp_path / "out" / "flights.parquet").read_bytes() == (ref / "flights.parquet").read_bytes()


def test_a_bad_flight_inside_a_job_of_several_fails_alone(tiny_fleet, tmp_path):
    flights = tmp_path / "flights"
    shutil.copytree(tiny_fleet["flights"], flights)
    bad = flights / "cycle-E1-c003.parquet"
    bad.write_bytes(b"PAR1 this is not a parquet file")
    result = fleet_run(tiny_fleet, tmp_path / "out", source=flights, jobs=1, flights_per_job=5)
    assert result.done == 23
    assert [(f["flight"], f["stage"]) for f in result.failures] == [("cycle-E1-c003", "reading")]


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="names the file being synced through /proc/self/fd")
def test_a_records_commit_that_fails_on_the_background_thread_fails_its_flight_alone_and_leaves_no_file(
        tiny_fleet, reference_run, tmp_path, monkeypatch):
    # run_flights commits each records file (fsync, rename) on a thread while the next
    # flight is computed; the disk refusing one must be that flight's failure, as a
    # failed write in the flight itself is, with nothing under its records' name.
    import loopwatch.artifact as artifact_module

    real_fsync = os.fsync
    doomed = {}

    def fsync(fd):
        target = str(tmp_path / "out" / "records" / "engine=E1" / ".cycle-E1-c004.")
        if os.readlink(f"/proc/self/fd/{fd}").startswith(target):
            doomed["thread"] = threading.current_thread().name
            raise OSError(5, "Input/output error")
        real_fsync(fd)

    monkeypatch.setattr(artifact_module.os, "fsync", fsync)
    result = fleet_run(tiny_fleet, tmp_path / "out", jobs=1, flights_per_job=5)
    assert doomed["thread"].startswith("records-commit")
    assert result.done == 23
    assert [(f["flight"], f["stage"]) for f in result.failures] == [("cycle-E1-c004", "writing records")]
    assert "Input/output error" in result.failures[0]["error"]
    records = tmp_path / "out" / "records" / "engine=E1"
    assert not (records / "cycle-E1-c004.parquet").exists()
    assert [p.name for p in records.iterdir() if p.name.startswith(".")] == []
    _, ref = reference_run
    files = record_files(tmp_path / "out")
    assert files == {k: v for k, v in record_files(ref).items() if k != "engine=E1/cycle-E1-c004.parquet"}


def test_the_default_job_size_keeps_small_fleets_at_one_flight_per_job_and_bounds_large_ones():
    from loopwatch.fleet_run import MAX_FLIGHTS_PER_JOB, MIN_JOBS, flight_batches

    assert [len(b.flights) for b in flight_batches(list(range(24)))] == [1] * 24
    sizes = [len(b.flights) for b in flight_batches(list(range(400)))]
    assert sum(sizes) == 400 and len(sizes) >= MIN_JOBS and max(sizes) <= MAX_FLIGHTS_PER_JOB
    assert max(len(b.flights) for b in flight_batches(list(range(100_000)))) == MAX_FLIGHTS_PER_JOB


def test_a_partitioned_dataset_gives_the_history_of_the_flat_folder(tiny_fleet, reference_run, tmp_path):
    _, ref = reference_run
    dataset = tmp_path / "dataset"
    for f in sorted(tiny_fleet["flights"].glob("*.parquet")):
        engine = f.stem.split("-")[1]
        frame = pd.read_parquet(f)
        half = len(frame) // 2  # a flight in two parts, read in name order
        part = dataset / f"engine={engine}" / f"flight={f.stem}"
        part.mkdir(parents=True)
        frame.iloc[:half].to_parquet(part / "part-0.parquet", index=False)
        frame.iloc[half:].to_parquet(part / "part-1.parquet", index=False)
    out = tmp_path / "out"
    result = fleet_run(tiny_fleet, out, source=dataset, jobs=1)
    assert result.done == 24 and result.failures == []
    # every stored value the same; only the source named in `extra` is the partition folder
    assert history_rows(out / "history.sqlite", drop=("recorded", "extra")) == \
        history_rows(ref / "history.sqlite", drop=("recorded", "extra"))
    flights = pd.read_parquet(out / "flights.parquet")
    assert flights.equals(pd.read_parquet(ref / "flights.parquet"))


def test_calibrations_folder_gives_each_engine_its_own_file_or_its_types(tiny_fleet, tmp_path, registry):
    from loopwatch.fleet_inputs import discover_flights, engine_calibrations

    cals = tmp_path / "cals"
    cals.mkdir()
    shutil.copy(tiny_fleet["calibration"], cals / "E1.lwcal")
    shutil.copy(tiny_fleet["calibration"], cals / "T1.lwcal")
    (cals / "engine-types.csv").write_text("engine,type\nE2,T1\n")
    flights = discover_flights(tiny_fleet["flights"])
    chosen = engine_calibrations(flights, registry, calibrations=cals)
    assert chosen["E1"].path == str(cals / "E1.lwcal") and chosen["E2"].path == str(cals / "T1.lwcal")
    assert chosen["E1"].regime == chosen["E2"].regime
    (cals / "engine-types.csv").write_text("engine,type\n")
    with pytest.raises(Exception, match="engine E2: no calibration"):
        engine_calibrations(flights, registry, calibrations=cals)


# ------------------------------------------------------------------ refused input (CLI, exit 2)


def _cli(args, capsys):
    from loopwatch.cli import main

    code = main(args)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


def test_a_missing_input_folder_is_refused_naming_it(tiny_fleet, tmp_path, capsys):
    missing = tmp_path / "no-such-folder"
    code, err = _cli(["fleet", str(missing), "--calibration", str(tiny_fleet["calibration"]),
                      "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and f"loopwatch fleet: error: fleet input {missing}: no such folder" in err


def test_a_calibration_for_other_signals_is_refused_naming_it_and_a_flight(tiny_fleet, tmp_path, capsys):
    flights = tmp_path / "flights"
    flights.mkdir()
    for f in sorted(tiny_fleet["flights"].glob("cycle-E1-*.parquet"))[:2]:
        pd.read_parquet(f).rename(columns={"LVDT": "POSITION"}).to_parquet(flights / f.name, index=False)
    code, err = _cli(["fleet", str(flights), "--calibration", str(tiny_fleet["calibration"]),
                      "--out", str(tmp_path / "out")], capsys)
    assert code == 2
    assert f"calibration {tiny_fleet['calibration']}: no flight of its 2 has the columns" in err
    assert "missing column(s) 'LVDT'" in err and str(flights / "cycle-E1-c001.parquet") in err
    assert not (tmp_path / "out").exists()


def test_a_partition_path_without_engine_is_refused_naming_it(tiny_fleet, tmp_path, capsys):
    part = tmp_path / "dataset" / "flight=F1"
    part.mkdir(parents=True)
    shutil.copy(next(tiny_fleet["flights"].glob("*.parquet")), part / "part-0.parquet")
    code, err = _cli(["fleet", str(tmp_path / "dataset"), "--calibration", str(tiny_fleet["calibration"]),
                      "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and f"{part / 'part-0.parquet'}: partition path flight=F1 has no engine=" in err


def test_an_output_folder_inside_the_input_is_refused(tiny_fleet, tmp_path, capsys):
    flights = tmp_path / "flights"
    shutil.copytree(tiny_fleet["flights"], flights)
    code, err = _cli(["fleet", str(flights), "--calibration", str(tiny_fleet["calibration"]),
                      "--out", str(flights / "results")], capsys)
    assert code == 2 and f"--out {flights / 'results'} is inside the fleet input {flights}" in err
    assert sorted(p.name for p in flights.iterdir()) == sorted(p.name for p in tiny_fleet["flights"].iterdir())


def test_a_missing_calibration_file_is_refused_naming_it(tiny_fleet, tmp_path, capsys):
    code, err = _cli(["fleet", str(tiny_fleet["flights"]), "--calibration", str(tmp_path / "none.lwcal"),
                      "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and f"--calibration {tmp_path / 'none.lwcal'}: no such file" in err


def test_the_command_prints_progress_and_the_outputs(tiny_fleet, tmp_path, capsys):
    from loopwatch.cli import main

    out = tmp_path / "out"
    code = main(["fleet", str(tiny_fleet["flights"]), "--calibration", str(tiny_fleet["calibration"]),
                 "--out", str(out), "--jobs", "1", "--baseline", str(BASELINE), "--glob", "cycle-E2-*"])
    cap = capsys.readouterr()
    assert code == 0
    assert "fleet: 12/12 done" in cap.err and "0 failed" in cap.err and "flights/s" in cap.err
    assert "fleet: 12 flight(s) done, 0 skipped" in cap.out and str(out / "report.html") in cap.out


def test_the_api_facade_runs_the_fleet_as_the_cli_does(tiny_fleet, reference_run, tmp_path):
    import loopwatch as lw

    _, ref = reference_run
    result = lw.fleet(tiny_fleet["flights"], tmp_path / "out", calibration=tiny_fleet["calibration"], jobs=1,
                      pattern="cycle-E1-*", baseline=BASELINE, progress=False, quiet=True)
    assert result.done == 12 and result.failures == [] and result.scoring["E1"] is not None
    assert history_rows(tmp_path / "out" / "history.sqlite") == \
        [r for r in history_rows(ref / "history.sqlite") if r[0] == "E1"]
    with pytest.raises(lw.ConfigError, match="baseline: expected a whole number >= 2"):
        lw.fleet(tiny_fleet["flights"], tmp_path / "out2", calibration=tiny_fleet["calibration"], baseline=1)


def test_a_negative_retry_count_is_refused_before_any_work(tiny_fleet, tmp_path, capsys):
    code, err = _cli(["fleet", str(tiny_fleet["flights"]), "--calibration", str(tiny_fleet["calibration"]),
                      "--out", str(tmp_path / "out"), "--retries", "-1"], capsys)
    assert code == 2 and "--retries: expected a whole number >= 0 and <= 100, got -1" in err
    assert not (tmp_path / "out").exists()


def test_a_fleet_command_killed_mid_run_resumes_to_the_results_of_an_uninterrupted_run(
        tiny_fleet, reference_run, tmp_path):
    import subprocess
    import sys

    _, ref = reference_run
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "loopwatch", "fleet", str(tiny_fleet["flights"]), "--calibration",
                             str(tiny_fleet["calibration"]), "--out", str(out), "--jobs", "1", "--baseline",
                             str(BASELINE)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stderr:  # one progress line per flight (not a TTY)
            if line.startswith("fleet: 5/24 done"):
                proc.kill()  # SIGKILL: no clean-up of any kind
                break
    finally:
        proc.kill()
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    stored = len(history_rows(out / "history.sqlite"))
    assert 5 <= stored < 24
    resumed = fleet_run(tiny_fleet, out, jobs=1)
    assert resumed.skipped == stored and resumed.done == 24 - stored and resumed.failures == []
    assert history_rows(out / "history.sqlite") == history_rows(ref / "history.sqlite")
    assert record_files(out) == record_files(ref)  # a temporary a kill mid-write leaves is a dot-file: ignored


def test_the_records_read_as_one_dataset_partitioned_by_engine(reference_run):
    import pyarrow.dataset as ds

    _, out = reference_run
    table = ds.dataset(out / "records", format="parquet", partitioning="hive").to_table().to_pandas()
    per_file = {name: pd.read_parquet(out / "records" / name) for name in record_files(out)}
    assert len(table) == sum(len(f) for f in per_file.values())
    engines = table.groupby("recording")["engine"].unique()
    assert all(list(engines[f.split("/")[1][:-len(".parquet")]]) == [f.split("/")[0][len("engine="):]]
               for f in per_file)




TRANSITION_SCENARIO = {
    "scenario": {"name": "fleet-ramps", "simulator": "vsv", "sample_rate": 10.0, "seed": 0},
    "recordings": [
        # the engine's own ground test: another unit of the type has another jack, whose ramp
        # gains differ by more than a ramp's error (each engine is calibrated on its own)
        {"name": "ground", "kind": "ground-test", "engine": "E1", "regimes": ["climb", "cruise", "descent"],
         "plateau": 120.0, "cruise_altitude": 3000.0},
        {"name": "cycle-E1", "kind": "flight", "engine": "E1", "cycles": 2, "cruise_altitude": 3000.0,
         "durations": {"ground-idle": 20.0, "take-off": 20.0, "climb": 60.0, "cruise": 120.0, "descent": 60.0,
                       "approach": 20.0, "reverse": 20.0}},
        {"name": "leak-E1", "kind": "flight", "engine": "E1", "cruise_altitude": 3000.0,
         "durations": {"ground-idle": 20.0, "take-off": 20.0, "climb": 60.0, "cruise": 120.0, "descent": 60.0,
                       "approach": 20.0, "reverse": 20.0},
         "fault": {"type": "leakage", "severity": 0.5, "onset": 30.0}},
    ],
}


def test_every_flight_row_says_what_the_transition_test_did(reference_run, tmp_path):
    from loopwatch.calibration import calibrate, save_calibration
    from loopwatch.config import load_config, parse_config
    from loopwatch.history import HistoryStore
    from loopwatch.recording import load_recording
    from loopwatch.registry import get_registry
    from loopwatch.scenario import simulate_scenario, write_recordings

    from fleet_helpers import CONFIG

    # without a transition test (the tiny config): nothing tested, nothing alarmed
    with HistoryStore(reference_run[1] / "history.sqlite") as store:
        plain = [r for e in store.engines() for r in store.flights(e)]
    assert plain and all(r.extra["transition_tests"] == 0 and r.extra["transition_alarms"] == [] for r in plain)
    # with one, on flights whose climb > cruise > descent ramps the ground test holds
    reg = get_registry(autoload=False)
    recs = simulate_scenario(TRANSITION_SCENARIO, 0, reg)
    write_recordings([r for r in recs if r.truth["kind"] == "flight"], tmp_path / "flights", fmt="parquet")
    ground = write_recordings([r for r in recs if r.truth["kind"] == "ground-test"], tmp_path / "ground",
                              fmt="parquet")[0]
    raw = dict(load_config(CONFIG).raw)
    raw["pipeline"] = dict(raw["pipeline"], transition_test={"use": "ramp-gain", "command": "DMD"})
    cfg = parse_config(raw, source="tiny-config.toml + transition_test")
    cal = calibrate(cfg, [load_recording(ground, cfg.signals)], reg)
    assert len(cal.transition_test.references_) == 2  # climb > cruise > descent (regimes named by level)
    save_calibration(cal, tmp_path / "tt.lwcal")
    fleet_run({"flights": tmp_path / "flights", "calibration": tmp_path / "tt.lwcal"}, tmp_path / "out", jobs=1,
              baseline=2)  # two flights per engine: scored or not, the rows say what the test did
    with HistoryStore(tmp_path / "out" / "history.sqlite") as store:
        rows = [r for e in store.engines() for r in store.flights(e)]
    assert len(rows) == 3 and all(r.extra["transition_tests"] == 2 for r in rows)
    healthy = [r for r in rows if r.flight.startswith("cycle-")]
    leaking = [r.extra["transition_alarms"] for r in rows if r.flight.startswith("leak-")]
    assert len(healthy) == 2 and not any(r.extra["transition_alarms"] for r in healthy)
    assert leaking and all(lines and all(" (z -" in line for line in lines) for lines in leaking), leaking


def test_each_flights_records_are_those_loopwatch_monitor_writes_for_its_file(tiny_fleet, reference_run, tmp_path):
    # The worker builds its records table without pandas (streaming.records_table): the
    # same columns, types and values as `loopwatch monitor` on the same files.
    from loopwatch.cli import run_monitor

    _, out = reference_run
    files = sorted(tiny_fleet["flights"].glob("cycle-E2-*.parquet"))[:3]
    run_monitor(str(tiny_fleet["calibration"]), [str(f) for f in files], str(tmp_path / "m.parquet"), quiet=True,
                stream=True)
    monitored = pd.read_parquet(tmp_path / "m.parquet")
    fleet = pd.concat([pd.read_parquet(out / "records" / "engine=E2" / f.name) for f in files], ignore_index=True)
    pd.testing.assert_frame_equal(fleet, monitored)
