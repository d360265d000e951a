"""Streaming state: a monitor saved mid-recording and restored gives the uninterrupted
records; `loopwatch monitor --resume STATE` after a killed run gives the same file."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from loopwatch.artifact import ArrayStore, decode, encode
from loopwatch.calibration import load_calibration
from loopwatch.checkpoint import load_checkpoint
from loopwatch.cli import main
from loopwatch.confirmation import AlarmConfirmation
from loopwatch.errors import DataError
from loopwatch.monitor import Monitor
from loopwatch.recording import load_recording
from loopwatch.streaming import spool_folder

from robust_support import kill_when
from test_robust_atomic import LONG_FLIGHT


def _feed(monitor, rec, a, b):
    return monitor.feed(rec.time[a:b], rec.y[a:b], rec.x[a:b], rec.context[a:b], rec.regime_signal[a:b])


@pytest.mark.parametrize("confirm", [None, AlarmConfirmation(2, 4)], ids=["unconfirmed", "2-of-4"])
@pytest.mark.parametrize("cut", [650, 9_001, 21_377])
def test_a_monitor_saved_mid_recording_and_restored_gives_the_uninterrupted_records(demo, registry, cut, confirm):
    cal = load_calibration(demo.artifact, registry)
    rec = load_recording(demo.flight_csv, cal.config.signals)
    whole = Monitor(cal, recording="r", confirm=confirm).feed_recording(rec)
    first = Monitor(cal, recording="r", confirm=confirm)
    part1 = _feed(first, rec, 0, cut)
    store = ArrayStore()
    saved = json.loads(json.dumps(encode(first.get_state(), store, "state")))  # through JSON, as on disk
    second = Monitor(cal, recording="r", confirm=confirm)
    second.set_state(decode(saved, store))
    part2 = _feed(second, rec, cut, len(rec))
    assert pd.DataFrame(part1 + part2).equals(pd.DataFrame(whole))
    uninterrupted = Monitor(cal, recording="r", confirm=confirm)
    uninterrupted.feed_recording(rec)
    assert uninterrupted.transitions and pd.DataFrame(second.transitions).equals(
        pd.DataFrame(uninterrupted.transitions))


def test_monitor_resume_after_a_kill_writes_the_same_records_as_an_uninterrupted_run(demo, tmp_path):
    scenario = tmp_path / "long.toml"
    scenario.write_text(LONG_FLIGHT)
    assert main(["simulate", str(scenario), "--out", str(tmp_path / "data")]) == 0
    long_csv = str(tmp_path / "data" / "flight-long.csv")
    again = tmp_path / "data" / "flight-long-again.csv"  # a file is monitored once per run: a copy
    again.write_bytes((tmp_path / "data" / "flight-long.csv").read_bytes())
    files = [long_csv, str(demo.flight_csv), str(again)]
    reference = tmp_path / "reference.csv"
    assert main(["monitor", "--calibration", str(demo.artifact), "--out", str(reference), *files]) == 0

    state, out = tmp_path / "run.lwstate", tmp_path / "records.csv"
    # killed inside the second file, after at least one checkpoint
    kill_when(["monitor", "--calibration", str(demo.artifact), "--out", str(out), "--checkpoint", str(state),
               "--chunk", "3000", *files], "1/3 done", delay=0.2)
    assert not out.exists()  # the killed run never presented a partial result
    cp = load_checkpoint(state)
    # the state holds no record: the records written so far are in pieces beside it
    assert 1 <= cp.file_index < 3 and not cp.records and cp.sinks["pieces"] > 0
    assert len(list(spool_folder(state).iterdir())) >= cp.sinks["pieces"]
    assert main(["monitor", "--calibration", str(demo.artifact), "--out", str(out), "--resume", str(state), *files]) == 0
    assert out.read_bytes() == reference.read_bytes()
    assert not spool_folder(state).exists()  # the records are in the output: the pieces are gone
    # the transition test's table too: the files done before the kill are in the checkpoint
    assert (tmp_path / "records.transitions.csv").read_bytes() == (tmp_path / "reference.transitions.csv").read_bytes()


def test_resume_refuses_other_files_than_the_checkpoints(demo, tmp_path, capsys):
    state = tmp_path / "s.lwstate"
    assert main(["monitor", "--calibration", str(demo.artifact), "--out", str(tmp_path / "a.csv"),
                 "--checkpoint", str(state), str(demo.flight_csv)]) == 0
    other = tmp_path / "other.csv"
    frame = pd.read_csv(demo.flight_csv).iloc[:-10]
    frame.to_csv(other, index=False)
    code = main(["monitor", "--calibration", str(demo.artifact), "--out", str(tmp_path / "b.csv"),
                 "--resume", str(state), str(other)])
    assert code == 2
    assert "monitoring state is for the files" in capsys.readouterr().err
    with pytest.raises(DataError):
        from loopwatch.checkpoint import check_resumable

        check_resumable(load_checkpoint(state), state, demo.artifact, [other])


def test_resume_refuses_another_file_of_the_same_name_and_size(demo, tmp_path, capsys):
    """Issue 17, item 7: files are identified by content hash, as the calibration is."""
    data = tmp_path / "data"
    data.mkdir()
    flight = data / "flight.csv"
    flight.write_bytes(demo.flight_csv.read_bytes())
    state = tmp_path / "s.lwstate"
    assert main(["monitor", "--calibration", str(demo.artifact), "--out", str(tmp_path / "a.csv"), "--chunk", "4000",
                 "--checkpoint", str(state), str(flight)]) == 0
    text = flight.read_text()
    i = text.index("\n", 1000) + 1  # one digit changed in a data row: same name, same size
    j = i + text[i:].index("\n") - 1  # the row's last digit (T_AMB), not its time
    assert text[j].isdigit()
    flight.write_text(text[:j] + ("1" if text[j] != "1" else "2") + text[j + 1:])
    assert flight.stat().st_size == demo.flight_csv.stat().st_size
    out = tmp_path / "b.csv"
    code = main(["monitor", "--calibration", str(demo.artifact), "--out", str(out), "--resume", str(state),
                 str(flight)])
    assert code == 2
    err = capsys.readouterr().err
    assert f"FILE {flight} has the name and size" in err and "other content" in err
    assert not out.exists()


class _Killed(BaseException):
    """A crash of the run (a BaseException: no handler of the run's code takes it)."""


def _streamed(demo, files, out, **options):
    from loopwatch.jobs import run_monitor

    return run_monitor(str(demo.artifact), files, str(out), quiet=True, stream=True, **options)


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_a_streamed_run_killed_at_any_checkpoint_and_resumed_writes_an_uninterrupted_runs_files(
        demo, tmp_path, monkeypatch, suffix):
    """The streaming path with --checkpoint: killed right after its k-th state (k = 1,
    2, ... every one), resumed: records, coverage and transitions byte for byte those of
    a run without checkpoint. Slices of 5,000 samples (the file is read again up to the
    position: the open slice of the coverage is replayed) and chunks of 1,700."""
    import loopwatch.streaming as streaming

    monkeypatch.setattr(streaming, "SLICE_SAMPLES", 5_000)
    half = tmp_path / "half.csv"  # a second file: a kill in it resumes past a finished one
    pd.read_csv(demo.flight_csv).iloc[:9_000].to_csv(half, index=False, float_format="%.9g")
    files = [str(demo.flight_csv), str(half)]
    reference = tmp_path / f"reference{suffix}"
    _streamed(demo, files, reference, chunk=1_700)
    tables = [reference, reference.with_name(f"reference.coverage{suffix}"),
              reference.with_name(f"reference.transitions{suffix}")]
    saves = []
    real_save = streaming.StreamCheckpoint.save

    def counting(self, *args):
        real_save(self, *args)
        saves.append(args[0])

    monkeypatch.setattr(streaming.StreamCheckpoint, "save", counting)
    out, state = tmp_path / f"out{suffix}", tmp_path / "run.lwstate"
    _streamed(demo, files, out, chunk=1_700, checkpoint=str(state))
    total = len(saves)
    assert total > 8 and [out.read_bytes()] == [reference.read_bytes()]
    for k in [1, 2, total // 2, total - 1, total]:  # total: killed once every file is done, before the outputs
        out.unlink()
        calls = []

        def killing(self, *args):
            real_save(self, *args)
            calls.append(1)
            if len(calls) == k:
                raise _Killed

        monkeypatch.setattr(streaming.StreamCheckpoint, "save", killing)
        with pytest.raises(_Killed):
            _streamed(demo, files, out, chunk=1_700, checkpoint=str(state))
        assert not out.exists() and not load_checkpoint(state).records
        monkeypatch.setattr(streaming.StreamCheckpoint, "save", real_save)
        _streamed(demo, files, out, chunk=1_700, resume=str(state))
        for ref in tables:
            got = out.with_name(ref.name.replace("reference", "out"))
            assert got.read_bytes() == ref.read_bytes(), (k, got.name)
        assert not streaming.spool_folder(state).exists()


def test_a_completed_state_or_one_whose_records_are_gone_is_refused(demo, tmp_path, capsys):
    state, out = tmp_path / "s.lwstate", tmp_path / "a.csv"
    assert main(["monitor", "--calibration", str(demo.artifact), "--out", str(out), "--chunk", "4000",
                 "--checkpoint", str(state), str(demo.flight_csv)]) == 0
    capsys.readouterr()
    code = main(["monitor", "--calibration", str(demo.artifact), "--out", str(tmp_path / "b.csv"), "--resume",
                 str(state), str(demo.flight_csv)])
    assert code == 2
    err = capsys.readouterr().err
    assert "records of this monitoring state are incomplete" in err and str(state) in err
    assert not (tmp_path / "b.csv").exists()


def test_a_plot_of_a_checkpointed_run_is_drawn_from_its_records_pieces(demo, tmp_path):
    plots = tmp_path / "plots"
    assert main(["monitor", "--calibration", str(demo.artifact), "--out", str(tmp_path / "a.parquet"),
                 "--chunk", "4000", "--checkpoint", str(tmp_path / "s.lwstate"), "--plot", str(plots),
                 str(demo.flight_csv)]) == 0
    assert [p.name for p in plots.iterdir()] == ["control-chart-flight-short.png"]


def test_a_records_folder_holding_a_users_file_is_refused_and_the_file_kept(demo, tmp_path, capsys):
    state = tmp_path / "s.lwstate"
    mine = spool_folder(state) / "notes.txt"
    mine.parent.mkdir()
    mine.write_text("mine")
    code = main(["monitor", "--calibration", str(demo.artifact), "--out", str(tmp_path / "a.csv"),
                 "--checkpoint", str(state), str(demo.flight_csv)])
    assert code == 2
    err = capsys.readouterr().err
    assert "holds files loopwatch did not write (notes.txt)" in err and str(mine.parent) in err
    assert mine.read_text() == "mine" and not (tmp_path / "a.csv").exists()


def test_the_in_memory_path_takes_no_checkpoint(demo, tmp_path):
    from loopwatch.errors import ParamError
    from loopwatch.jobs import run_monitor

    with pytest.raises(ParamError, match="only on the streaming path"):
        run_monitor(str(demo.artifact), [str(demo.flight_csv)], None, quiet=True,
                    checkpoint=str(tmp_path / "s.lwstate"))
    assert not (tmp_path / "s.lwstate").exists()
