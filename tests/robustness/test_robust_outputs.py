"""Outputs never replace inputs, each other, or something that is not a regular file
(issue 17, item 1; specs/robustness.md, "Outputs never replace inputs").

Every command is probed with every output it takes (records, coverage table, calibration,
checkpoint, signatures, plots, history, simulated files, evaluation reports) pointed at
one of its inputs: directly, through a symbolic link and through a hard link. Each is
refused with exit 2 and one line naming both options, before any work, and the input's
bytes are unchanged.
"""

from __future__ import annotations

import gzip
import os
import shutil
from pathlib import Path

import pandas as pd
import pytest

from loopwatch.cli import main
from loopwatch.jobs import write_table
from loopwatch.paths import PathError
from robust_support import assert_one_line_error


@pytest.fixture
def files(demo, tmp_path):
    """Copies of the session's inputs in this test's folder (so a failure cannot spoil them)."""
    names = {"flight": demo.flight_csv, "ground": demo.ground_csv, "cal": demo.artifact, "config": demo.config_path}
    out = {k: tmp_path / Path(v).name for k, v in names.items()}
    for k, v in names.items():
        shutil.copyfile(v, out[k])
    out["state"] = tmp_path / "state.csv"  # a state file named so that --out may name it too
    out["state"].write_bytes(b"a state file")
    out["sigs"] = tmp_path / "sigs.json"
    out["sigs"].write_text("{}")
    out["scenario"] = tmp_path / "scenario.toml"
    out["scenario"].write_text('[scenario]\nname = "s"\n[[recordings]]\nname = "f"\ndurations = { cruise = 30.0 }\n')
    return out


def _cases(f):
    """name: (argv, the input that must stay unchanged, words of the message)."""
    cal, flight, ground, cfg = str(f["cal"]), str(f["flight"]), str(f["ground"]), str(f["config"])
    mon = ["monitor", "--calibration", cal]
    cyc = ["cycles", "--calibration", cal]
    return {
        "monitor --out FILE": ([*mon, "--out", flight, flight], "flight", ["--out", "FILE"]),
        "monitor --checkpoint --calibration": ([*mon, "--out", "o.csv", "--checkpoint", cal, flight], "cal",
                                               ["--checkpoint", "--calibration"]),
        "monitor --checkpoint FILE": ([*mon, "--out", "o.csv", "--checkpoint", flight, flight], "flight",
                                      ["--checkpoint", "FILE"]),
        "monitor --resume FILE": ([*mon, "--out", "o.csv", "--resume", flight, flight], "flight",
                                  ["--resume", "FILE"]),
        "monitor --out --resume": ([*mon, "--out", str(f["state"]), "--resume", str(f["state"]), flight], "state",
                                   ["--out", "--resume"]),
        "monitor --checkpoint --signatures": ([*mon, "--out", "o.csv", "--checkpoint", str(f["sigs"]),
                                               "--signatures", str(f["sigs"]), flight], "sigs",
                                              ["--checkpoint", "--signatures"]),
        "calibrate --out FILE": (["calibrate", "--config", cfg, "--out", ground, ground], "ground", ["--out", "FILE"]),
        "calibrate --out --config": (["calibrate", "--config", cfg, "--out", cfg, ground], "config",
                                     ["--out", "--config"]),
        "cycles --history FILE": ([*cyc, "--history", flight, flight], "flight", ["--history", "FILE"]),
        "cycles --history --calibration": ([*cyc, "--history", cal, flight], "cal", ["--history", "--calibration"]),
        "cycles --out FILE": ([*cyc, "--history", "h.db", "--out", flight, flight], "flight", ["--out", "FILE"]),
        "signatures --out --calibration": (["signatures", "--calibration", cal, "--scenario", str(f["scenario"]),
                                            "--out", cal], "cal", ["--out", "--calibration"]),
        "signatures --out --scenario": (["signatures", "--calibration", cal, "--scenario", str(f["scenario"]),
                                         "--out", str(f["scenario"])], "scenario", ["--out", "--scenario"]),
    }


CASES = list(_cases({k: Path(k) for k in ("cal", "flight", "ground", "config", "state", "sigs", "scenario")}))


def _unchanged_and_refused(capsys, f, argv, needles):
    before = {k: p.read_bytes() for k, p in f.items()}
    line = assert_one_line_error(capsys, main(argv), *needles)
    assert "same file" in line
    assert {k: p.read_bytes() for k, p in f.items()} == before
    return line


@pytest.mark.parametrize("case", CASES)
def test_an_output_naming_an_input_is_refused_and_the_input_kept(files, capsys, monkeypatch, tmp_path, case):
    monkeypatch.chdir(tmp_path)
    argv, keep, needles = _cases(files)[case]
    line = _unchanged_and_refused(capsys, files, argv, [*needles, str(files[keep])])
    assert str(files[keep]) in line and "same file" in line  # the input it would have replaced, named


@pytest.mark.parametrize("link", ["symlink", "hardlink"])
@pytest.mark.parametrize("case", ["monitor --out FILE", "calibrate --out FILE", "monitor --checkpoint --calibration",
                                  "cycles --history FILE", "signatures --out --calibration"])
def test_an_output_linked_to_an_input_is_refused_and_the_input_kept(files, capsys, monkeypatch, tmp_path, case,
                                                                    link):
    """The same file after resolving links: a symbolic or hard link to an input is that input."""
    monkeypatch.chdir(tmp_path)
    argv, keep, needles = _cases(files)[case]
    target = str(files[keep])
    alias = tmp_path / f"alias{Path(target).suffix}"
    (os.symlink if link == "symlink" else os.link)(target, alias)
    option = needles[0]  # the output option: its value becomes the alias
    i = argv.index(option) + 1
    argv = [*argv[:i], str(alias), *argv[i + 1:]]
    _unchanged_and_refused(capsys, files, argv, [option, str(alias), target])


def test_a_plot_that_would_replace_an_input_is_refused(files, capsys, tmp_path):
    plots = tmp_path / "plots"
    plots.mkdir()
    disguised = plots / "control-chart-flight-short.png"  # a calibration named like the chart
    shutil.copyfile(files["cal"], disguised)
    before = disguised.read_bytes()
    assert_one_line_error(capsys, main(["monitor", "--calibration", str(disguised), "--out", str(tmp_path / "o.csv"),
                                        "--plot", str(plots), str(files["flight"])]),
                          "--plot", "--calibration", "same file")
    assert disguised.read_bytes() == before and not (tmp_path / "o.csv").exists()


def test_simulate_into_the_folder_of_its_scenario_refuses_to_replace_it(files, capsys, tmp_path):
    scenario = tmp_path / "truth.json"  # TOML content, named like simulate's truth file
    scenario.write_text(files["scenario"].read_text())
    before = scenario.read_bytes()
    assert_one_line_error(capsys, main(["simulate", str(scenario), "--out", str(tmp_path)]),
                          "--out", "SCENARIO", "same file")
    assert scenario.read_bytes() == before and not (tmp_path / "f.csv").exists()


def test_evaluate_refuses_an_input_where_it_writes_its_reports(files, capsys, tmp_path):
    out = tmp_path / "eval"
    out.mkdir()
    config = out / "summary.md"
    shutil.copyfile(files["config"], config)
    assert_one_line_error(capsys, main(["evaluate", "--configs", str(config), "--scenarios", str(files["scenario"]),
                                        "--out", str(out)]), "--out", "--configs", "same file")
    assert config.read_bytes() == files["config"].read_bytes()


def test_two_outputs_of_one_command_that_are_the_same_file_are_refused(files, capsys, tmp_path):
    out = tmp_path / "o.csv"
    assert_one_line_error(capsys, main(["monitor", "--calibration", str(files["cal"]), "--out", str(out),
                                        "--checkpoint", str(out), str(files["flight"])]),
                          "--out", "--checkpoint", "same file")
    assert_one_line_error(capsys, main(["cycles", "--calibration", str(files["cal"]), "--history", str(out),
                                        "--out", str(out), str(files["flight"])]),
                          "--history", "--out", "same file")
    assert not out.exists()


def _fifo(tmp_path, name):
    path = tmp_path / name
    os.mkfifo(path)
    return path


@pytest.mark.parametrize("what", ["fifo", "directory"])
@pytest.mark.parametrize("command", ["monitor --out", "monitor --checkpoint", "calibrate --out", "cycles --history",
                                     "cycles --out", "signatures --out"])
def test_an_output_that_is_not_a_regular_file_is_refused_not_replaced(files, capsys, tmp_path, command, what):
    """As root, `--out /dev/null` would have become a zip; a FIFO and a folder stand in for
    the device node here (same check: the target exists and is not a regular file)."""
    suffix = {"monitor --out": ".csv", "cycles --out": ".csv"}.get(command, ".bin")
    target = tmp_path / f"target{suffix}"
    if what == "fifo":
        os.mkfifo(target)
    else:
        target.mkdir()
    cal, flight = str(files["cal"]), str(files["flight"])
    argv = {
        "monitor --out": ["monitor", "--calibration", cal, "--out", str(target), flight],
        "monitor --checkpoint": ["monitor", "--calibration", cal, "--out", str(tmp_path / "o.csv"), "--checkpoint",
                                 str(target), flight],
        "calibrate --out": ["calibrate", "--config", str(files["config"]), "--out", str(target), str(files["ground"])],
        "cycles --history": ["cycles", "--calibration", cal, "--history", str(target), flight],
        "cycles --out": ["cycles", "--calibration", cal, "--history", str(tmp_path / "h.db"), "--out", str(target),
                         flight],
        "signatures --out": ["signatures", "--calibration", cal, "--scenario", str(files["scenario"]), "--out",
                             str(target)],
    }[command]
    kind = "a FIFO" if what == "fifo" else "a directory"
    assert_one_line_error(capsys, main(argv), command.split()[1], str(target), f"exists and is {kind}")
    assert (target.is_fifo() if what == "fifo" else target.is_dir())
    assert not (tmp_path / "o.csv").exists() and not (tmp_path / "h.db").exists()


@pytest.mark.parametrize("command", ["simulate", "demo", "reproduce", "evaluate", "calibrate --plot",
                                     "monitor --plot"])
def test_an_output_folder_that_is_a_file_is_refused(files, capsys, tmp_path, command):
    """`simulate --out an-existing-file` raised FileExistsError (exit 1)."""
    blocker = tmp_path / "blocker"
    blocker.write_text("not a folder")
    argv = {
        "simulate": ["simulate", str(files["scenario"]), "--out", str(blocker)],
        "demo": ["demo", "--out", str(blocker)],
        "reproduce": ["reproduce", "figure7", "--out", str(blocker)],
        "evaluate": ["evaluate", "--configs", str(files["config"]), "--scenarios", str(files["scenario"]),
                     "--out", str(blocker)],
        "calibrate --plot": ["calibrate", "--config", str(files["config"]), "--out", str(tmp_path / "c.lwcal"),
                             "--plot", str(blocker), str(files["ground"])],
        "monitor --plot": ["monitor", "--calibration", str(files["cal"]), "--out", str(tmp_path / "o.csv"),
                           "--plot", str(blocker), str(files["flight"])],
    }[command]
    assert_one_line_error(capsys, main(argv), str(blocker), "is not a directory")
    assert blocker.read_text() == "not a folder"


def test_atomic_write_refuses_a_fifo_and_writes_through_a_symbolic_link(tmp_path):
    from loopwatch.artifact import atomic_write_bytes

    fifo = _fifo(tmp_path, "pipe.csv")
    with pytest.raises(PathError, match="exists and is a FIFO"):
        atomic_write_bytes(fifo, b"data")
    assert fifo.is_fifo()
    real = tmp_path / "real.csv"
    real.write_bytes(b"old")
    link = tmp_path / "link.csv"
    link.symlink_to(real)
    atomic_write_bytes(link, b"new")
    assert link.is_symlink() and real.read_bytes() == b"new"


def test_csv_gz_output_is_gzip_compressed_and_byte_stable(tmp_path):
    """`cycles --out r.csv.gz` wrote plain CSV under a .gz name (issue 17, item 9)."""
    frame = pd.DataFrame({"a": [1.5, 2.5], "b": ["x", "y"]})
    path = write_table(frame, tmp_path / "r.csv.gz")
    first = path.read_bytes()
    assert first[:2] == b"\x1f\x8b"
    assert gzip.decompress(first).decode() == "a,b\n1.5,x\n2.5,y\n"
    pd.testing.assert_frame_equal(pd.read_csv(path), frame)
    assert write_table(frame, tmp_path / "r.csv.gz").read_bytes() == first
    with pytest.raises(Exception, match=r"r\.gz: output must end in \.csv, \.csv\.gz or \.parquet"):
        write_table(frame, tmp_path / "r.gz")


@pytest.mark.parametrize("command", ["monitor FILE", "monitor --calibration", "monitor --signatures", "calibrate FILE",
                                     "calibrate --config", "cycles FILE", "signatures --scenario", "simulate",
                                     "config check"])
def test_an_input_that_is_a_fifo_is_refused_instead_of_blocking(files, capsys, tmp_path, command):
    """Found by the CLI fuzz test: reading a FIFO waits forever for a writer."""
    fifo = _fifo(tmp_path, "pipe.csv")
    cal, flight, out = str(files["cal"]), str(files["flight"]), str(tmp_path / "o.csv")
    argv = {
        "monitor FILE": ["monitor", "--calibration", cal, "--out", out, str(fifo)],
        "monitor --calibration": ["monitor", "--calibration", str(fifo), "--out", out, flight],
        "monitor --signatures": ["monitor", "--calibration", cal, "--out", out, "--signatures", str(fifo), flight],
        "calibrate FILE": ["calibrate", "--config", str(files["config"]), "--out", str(tmp_path / "c.lwcal"), str(fifo)],
        "calibrate --config": ["calibrate", "--config", str(fifo), "--out", str(tmp_path / "c.lwcal"),
                               str(files["ground"])],
        "cycles FILE": ["cycles", "--calibration", cal, "--history", str(tmp_path / "h.db"), str(fifo)],
        "signatures --scenario": ["signatures", "--calibration", cal, "--scenario", str(fifo), "--out",
                                  str(tmp_path / "s.json")],
        "simulate": ["simulate", str(fifo), "--out", str(tmp_path / "sim")],
        "config check": ["config", "check", str(fifo)],
    }[command]
    assert_one_line_error(capsys, main(argv), str(fifo), "is a FIFO, expected a regular file")


def test_the_loaders_refuse_a_fifo_through_the_api_too(demo, tmp_path):
    from loopwatch.artifact import read_artifact
    from loopwatch.errors import ArtifactError, DataError
    from loopwatch.recording import load_recording

    fifo = _fifo(tmp_path, "pipe.csv")
    with pytest.raises(DataError, match="not a regular file"):
        load_recording(fifo, demo.config.signals)
    with pytest.raises(ArtifactError, match="not a regular file"):
        read_artifact(fifo)


@pytest.mark.parametrize("command", ["calibrate", "monitor", "monitor --checkpoint", "cycles"])
def test_a_plot_folder_that_is_also_an_output_file_is_refused_before_any_work(files, capsys, tmp_path, command):
    """Found by the CLI fuzz test: `calibrate --out x --plot x` wrote the calibration, then
    failed to make the folder (FileExistsError, exit 1)."""
    same = str(tmp_path / "x.csv")
    cal, flight = str(files["cal"]), str(files["flight"])
    argv = {
        "calibrate": ["calibrate", "--config", str(files["config"]), "--out", same, "--plot", same,
                      str(files["ground"])],
        "monitor": ["monitor", "--calibration", cal, "--out", same, "--plot", same, flight],
        "monitor --checkpoint": ["monitor", "--calibration", cal, "--out", str(tmp_path / "o.csv"), "--checkpoint",
                                 same, "--plot", same, flight],
        "cycles": ["cycles", "--calibration", cal, "--history", same, "--plot", same, flight],
    }[command]
    assert_one_line_error(capsys, main(argv), f"--plot {same} is also", "a folder cannot be a file too")
    assert not (tmp_path / "x.csv").exists() and not (tmp_path / "o.csv").exists()
