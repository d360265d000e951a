"""Requests too large to fit, and inputs that ended in exit 1 ("internal error") where
exit 2 is promised (issue 17, items 14 and 15; specs/robustness.md)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from loopwatch.cli import main
from robust_support import assert_one_line_error


def _scenario(tmp_path, head="", recording=""):
    path = tmp_path / "big.toml"
    path.write_text(f'[scenario]\nname = "big"\n{head}\n[[recordings]]\nname = "f"\n{recording}\n')
    return path


@pytest.mark.parametrize("head,recording,key,needle", [
    ("", "count = 1000000000", "recordings", "expands to 1000000000 recordings"),
    ("", 'engine = ["E1", "E2"]\ncount = 1000\ncycles = 1000', "recordings", "expands to 2000000 recordings"),
    ("", "durations = { cruise = 1e9 }", "recordings[0]", "about 2e+10 samples per recording (1e+09 s at 20 Hz"),
    ("sample_rate = 1e9", "", "scenario.sample_rate", "expected a sampling rate in [1, 10000] Hz, got 1000000000.0"),
    ("sample_rate = 1e-320", "", "scenario.sample_rate", "got 1e-320"),
    ("", "count = 900\ndurations = { cruise = 8000.0 }", "recordings", "samples in all"),
])
def test_a_scenario_too_large_to_simulate_is_refused_with_the_figure_before_allocating(tmp_path, capsys, head,
                                                                                       recording, key, needle):
    """They ran into MemoryError (or numpy's limits) after minutes."""
    path = _scenario(tmp_path, head, recording)
    assert_one_line_error(capsys, main(["simulate", str(path), "--out", str(tmp_path / "out")]),
                          f"big.toml: {key}: ", needle)
    assert not (tmp_path / "out").exists()


def test_the_bundled_scenarios_fit_the_size_limits():
    from loopwatch.plugins.simulator.scenario import load_scenario
    from shared_paths import SCENARIOS

    paths = sorted(SCENARIOS.glob("*.toml"))
    assert paths
    for p in paths:
        assert load_scenario(p)["recordings"]


def test_stdout_closed_early_ends_quietly_without_an_internal_error(tmp_path):
    """`loopwatch plugins --markdown | head -1`: BrokenPipeError was an internal error (exit 1)."""
    proc = subprocess.Popen([sys.executable, "-m", "loopwatch", "plugins", "--markdown"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before anything is written
    err = proc.stderr.read().decode()
    proc.stderr.close()
    assert proc.wait(timeout=120) == 141
    assert err == ""


@pytest.mark.parametrize("address", ["not a url", "http://", "tcp://host", "host port", "tcp://host:port"])
def test_a_scheduler_that_is_not_an_address_is_refused_before_anything_starts(tmp_path, capsys, address):
    from shared_paths import CONFIGS

    path = _scenario(tmp_path)
    out = tmp_path / "eval"
    assert_one_line_error(capsys, main(["evaluate", "--configs", str(CONFIGS / "paper.toml"), "--scenarios",
                                        str(path), "--out", str(out), "--scheduler", address]),
                          "--scheduler", "expected \"local\" or a Dask scheduler address")
    assert not out.exists()


@pytest.mark.parametrize("address", ["local", "tcp://10.0.0.5:8786", "scheduler.example:8786", "tls://[::1]:8786"])
def test_a_well_formed_scheduler_address_passes_the_check(address):
    from loopwatch.cli import check_scheduler_address

    assert check_scheduler_address(address) is None


@pytest.mark.parametrize("content", ["binary", "version text", "version list"])
def test_a_binary_or_badly_versioned_signature_file_exits_2_naming_it(demo, tmp_path, capsys, content):
    from loopwatch.isolation import SIGNATURE_FORMAT

    sigs = tmp_path / "sigs.json"
    if content == "binary":
        sigs.write_bytes(bytes(range(128, 256)) * 20)
    else:
        sigs.write_text(json.dumps({"format": SIGNATURE_FORMAT,
                                    "version": "two" if content == "version text" else [2]}))
    out = tmp_path / "o.csv"
    assert_one_line_error(capsys, main(["monitor", "--calibration", str(demo.artifact), "--out", str(out),
                                        "--signatures", str(sigs), str(demo.flight_csv)]),
                          f"--signatures {sigs}", "not a readable signature file")
    assert not out.exists()


def test_a_scenario_name_with_a_control_character_is_refused_at_its_key(tmp_path, capsys):
    path = tmp_path / "nul.toml"
    path.write_text('[scenario]\nname = "a\\u0000b"\n[[recordings]]\nname = "f"\n')
    assert_one_line_error(capsys, main(["simulate", str(path), "--out", str(tmp_path / "out")]),
                          "nul.toml: scenario.name: expected a name without control characters")
    assert not (tmp_path / "out").exists()


def test_a_plot_that_cannot_be_written_names_the_file_and_the_reason(demo, tmp_path, capsys, monkeypatch):
    """A full or read-only --plot folder (as root, permissions do not stop us: the
    failure is injected where matplotlib writes)."""
    import errno

    import loopwatch.plots as plots

    def full(frame, recording, path, transitions=None):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(plots, "plot_control_chart", full)
    chart = tmp_path / "plots" / "control-chart-flight-short.png"
    assert_one_line_error(capsys, main(["monitor", "--calibration", str(demo.artifact), "--out",
                                        str(tmp_path / "o.csv"), "--plot", str(tmp_path / "plots"),
                                        str(demo.flight_csv)]),
                          f"--plot {chart}: cannot write: No space left on device")


def _children(pid: int) -> set[int]:
    try:
        text = open(f"/proc/{pid}/task/{pid}/children").read()
    except OSError:
        return set()
    return {int(c) for c in text.split()}


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_sigterm_to_evaluate_ends_its_pool_workers_with_it(tmp_path):
    """Item 16: the workers (~350 MB each) stayed orphaned for minutes."""
    import signal
    import time

    from shared_paths import REPO

    ev = REPO / "tests" / "evaluation"
    proc = subprocess.Popen([sys.executable, "-m", "loopwatch", "evaluate", "--configs", str(ev / "tiny-config.toml"),
                             "--scenarios", str(ev / "tiny-scenario.toml"), "--seeds", "4", "--jobs", "2",
                             "--signatures", "none", "--out", str(tmp_path / "eval")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 90
        workers: set[int] = set()
        while time.monotonic() < deadline and len(workers) < 2 and proc.poll() is None:
            workers = _children(proc.pid)
            time.sleep(0.2)
        assert len(workers) >= 2, "the pool never started"
        time.sleep(1.0)  # the workers are busy with jobs
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 128 + signal.SIGTERM
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and any(_alive(w) for w in workers):
            time.sleep(0.2)
        assert not [w for w in workers if _alive(w)], "pool workers outlived evaluate"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
