"""The simulator's fault metadata (plugins/simulator/metadata.py) that the evaluation reads."""

from __future__ import annotations

import loopwatch.evaluation as evaluation
from loopwatch.evaluation_metrics import isolation_expected
from loopwatch.plugins.simulator import faults, metadata


def test_fault_signals_agree_with_the_signal_the_simulators_write_into_the_truth():
    kinds = {**faults.FAULT_KINDS, **faults.PLANT_B_FAULT_KINDS}
    for fault, signal in metadata.FAULT_SIGNALS.items():
        assert fault in kinds, fault
        assert kinds[fault].signal == signal, fault


def test_every_fault_signal_has_an_expected_isolation():
    assert set(metadata.FAULT_SIGNALS.values()) <= set(metadata.ISOLATION_EXPECTED)


def test_loopwatch_evaluation_still_exports_the_simulator_metadata():
    # The core no longer imports the simulator plugin (specs/layout.md, layers): it
    # collects what the registered simulators declare, the same mappings by value.
    from loopwatch.evaluation import FAULT_SIGNALS, ISOLATION_EXPECTED

    assert FAULT_SIGNALS == metadata.FAULT_SIGNALS
    assert ISOLATION_EXPECTED == metadata.ISOLATION_EXPECTED
    assert evaluation.ISOLATION_EXPECTED == metadata.ISOLATION_EXPECTED


def test_isolation_expected_reads_the_simulator_metadata():
    assert isolation_expected("lvdt") == ("loss_ratio",)
    assert isolation_expected("command") == ("spectral_energy[DMD]",)
    assert isolation_expected("") is None
    assert isolation_expected("no-such-signal") is None
