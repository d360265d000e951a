"""Reference workload of the performance benchmarks (specs/performance.md).

k = 5 inputs, ranks r0 = 2, r_j = 3 (d = 17 parameters), window N = 2000 samples,
hop 20, flight of 200,000 samples (2.8 h at 20 Hz). Built from the VSV simulator: a
ground test calibrated with the paper's pipeline at fixed ranks, then a long
ground-test-like recording of another engine seed monitored with that calibration.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path


REPO = Path(__file__).resolve().parents[2]
WINDOW = 2000
HOP = 20
RANKS = {"r0": 2, "rb": [3, 3, 3, 3, 3]}  # d = 2 + 5 * 3 = 17


def single_thread() -> dict:
    """Pin BLAS to one thread (threadpoolctl when importable; env vars are set by run_all)."""
    info = {"OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
            "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE")}
    try:
        from threadpoolctl import threadpool_info, threadpool_limits

        threadpool_limits(1)
        info["blas"] = [{k: p.get(k) for k in ("internal_api", "num_threads", "architecture", "version")}
                        for p in threadpool_info()]
    except ImportError:  # pragma: no cover - threadpoolctl comes with scipy's test deps usually
        info["blas"] = "threadpoolctl not installed"
    return info


def simulate(plateau: float, seed: int = 0, name: str = "ground-E1"):
    """One simulated ground test (six plateaus of ``plateau`` seconds) as a Recording."""
    from loopwatch.config import load_config
    from loopwatch.recording import recording_from_frame
    from loopwatch.registry import get_registry
    from loopwatch.scenario import simulate_scenario

    scenario = {"scenario": {"name": name, "simulator": "vsv", "sample_rate": 20.0, "seed": seed},
                "recordings": [{"name": name, "kind": "ground-test", "engine": "E1", "plateau": plateau}]}
    sims = simulate_scenario(scenario, seed, get_registry())
    cfg = load_config(REPO / "specs" / "configs" / "paper.toml")
    return recording_from_frame(sims[0].data, cfg.signals, name, "simulator")


def config(window: int = WINDOW, fixed_ranks: bool = True, estimator: dict | None = None,
           order_selector: dict | None = None):
    """paper.toml with window ``window``; fixed ranks d = 17 unless ``fixed_ranks`` is False."""
    from loopwatch.config import load_config

    cfg = load_config(REPO / "specs" / "configs" / "paper.toml")
    stages = dict(cfg.stages)
    if fixed_ranks:
        stages["order_selector"] = {"use": "fixed", **RANKS}
    if order_selector is not None:
        stages["order_selector"] = order_selector
    if estimator is not None:
        stages["estimator"] = estimator
    return dataclasses.replace(cfg, window=window, hop=HOP, stages=stages)


def reference_calibration(estimator: dict | None = None):
    """Calibration of the reference workload (ground test, 6 x 1000 s, ranks d = 17)."""
    from loopwatch.calibration import calibrate
    from loopwatch.registry import get_registry

    return calibrate(config(estimator=estimator), [simulate(1000.0, seed=0)], get_registry())


def reference_flight(n_samples: int = 200_000, seed: int = 1):
    """A recording of at least ``n_samples`` samples (six long plateaus), cut to n_samples."""
    plateau = n_samples / 20.0 / 6.0 + 60.0
    rec = simulate(plateau, seed=seed, name="flight")
    return cut(rec, n_samples)


def cut(rec, n: int):
    """The first n samples of a Recording, as a Recording."""
    from loopwatch.recording import recording_from_frame  # noqa: F401 (kept for symmetry)

    fields = {f.name: getattr(rec, f.name) for f in dataclasses.fields(rec)}
    for key in ("time", "y", "x", "context", "regime_signal"):
        if fields.get(key) is not None:
            fields[key] = fields[key][:n]
    if "parts" in fields:
        fields["parts"] = tuple((a, min(b, n)) for a, b in fields["parts"] if a < n)
    if "gaps" in fields:
        fields["gaps"] = tuple(g for g in fields["gaps"] if g.start < n)
    return dataclasses.replace(rec, **fields)


def piece(rec, a: int, b: int):
    """Samples [a, b) of a gap-free Recording, as a Recording (a slice as
    ``loopwatch.streaming.iter_slices`` gives it: indices its own, times the recording's)."""
    fields = {f.name: getattr(rec, f.name) for f in dataclasses.fields(rec)}
    for key in ("time", "y", "x", "context", "regime_signal"):
        if fields.get(key) is not None:
            fields[key] = fields[key][a:b]
    if rec.gaps or rec.parts != ((0, len(rec)),):
        raise ValueError("workload.piece: the recording has gaps")
    fields["parts"] = ((0, b - a),)
    return dataclasses.replace(rec, **fields)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(0)
