"""Scenario files: load, validate and normalise them; expand them into recordings; write
simulated recordings to disk. The format is documented in specs/simulator.md.
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from loopwatch.errors import ConfigError

from .faults import FAULT_KINDS, PLANT_B_FAULT_KINDS, FaultKind
from .profile import PLANT_B_REGIMES, VSV_REGIMES, RegimeCatalogue

KINDS = ("ground-test", "flight")
SENSORS = ("N1", "N2", "PS3", "WFM", "DMD", "LVDT", "ALT", "T_AMB")
# White sensor noise std, in each column's unit (% rpm, kPa, kg/h, mA, mm, m, K).
DEFAULT_SENSOR_NOISE = {"N1": 0.05, "N2": 0.02, "PS3": 2.0, "WFM": 5.0, "DMD": 0.005, "LVDT": 0.02, "ALT": 2.0, "T_AMB": 0.1}
COLUMNS = ("time", "N1", "N2", "PS3", "WFM", "DMD", "LVDT", "ALT", "T_AMB")

SCENARIO_KEYS = ("name", "simulator", "sample_rate", "seed", "description", "lvdt_channels")
RECORDING_KEYS = (
    "name", "kind", "engine", "count", "cycles", "degradation", "fault", "durations", "levels",
    "regimes", "plateau", "cruise_altitude", "altitude", "test_cell", "isa_offset", "sensor_noise",
)
FAULT_KEYS = ("type", "severity", "onset", "ramp")
DEGRADATION_KEYS = ("type", "law", "start_cycle", "final_severity", "growth", "onset", "ramp")
LAWS = ("linear", "exponential")
DEFAULT_RAMP = 600.0  # s, duration of the Figure 8 error ramps (and drift time scale)
# s, ground-test plateau per regime: 600 s gives ~20 independent 30 s windows per
# regime for learning the score covariance (eq. 8); 180 s gave fewer than 6.
DEFAULT_PLATEAU = 600.0
DEFAULT_CRUISE_ALTITUDE = 10000.0  # m
ISA_OFFSET_RANGE = 10.0  # K, a random day is ISA +/- this
# Size limits, checked before anything is allocated (specs/robustness.md). The default
# rate is the simulators' (their ``sample_rate`` parameter, 20 Hz); a scenario's wins.
DEFAULT_SAMPLE_RATE = 20.0
SAMPLE_RATE_RANGE = (1.0, 10_000.0)  # Hz: 1e-320 or 1e9 reached numpy's limits (exit 1, MemoryError)
MAX_RECORDINGS = 100_000  # after expansion (engines x count x cycles)
MAX_SAMPLES_PER_RECORDING = 5e7  # ~29 days at 20 Hz
MAX_SAMPLES_PER_SCENARIO = 1e8
BYTES_PER_SAMPLE = 200  # what simulating one sample holds at its peak (profile, states, noise, frame), about
TRANSITION_ALLOWANCE = 60.0  # s per regime change, above the plateaus' own durations (the estimate's margin)


@dataclass(frozen=True)
class ScenarioFormat:
    """What a scenario's ``simulator`` key selects: its regimes (names, default levels and
    durations, ground test) and the fault types it may name. The normalised scenario is
    self-contained (every default filled in), so any simulator can read it."""

    regimes: RegimeCatalogue
    fault_kinds: Mapping[str, FaultKind]

    @property
    def fault_types(self) -> tuple[str, ...]:
        return tuple(self.fault_kinds)


SCENARIO_FORMATS: dict[str, ScenarioFormat] = {
    "vsv": ScenarioFormat(VSV_REGIMES, FAULT_KINDS),
    "vsv-b": ScenarioFormat(PLANT_B_REGIMES, PLANT_B_FAULT_KINDS),
}


class _Checker:
    """Builds ConfigError messages as '<file>: <key path>: expected ..., got ...'."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, path: str, message: str) -> ConfigError:
        return ConfigError(f"{self.source}: {path}: {message}" if path else f"{self.source}: {message}")

    def table(self, value: Any, path: str, valid: Sequence[str]) -> dict:
        if not isinstance(value, Mapping):
            raise self.fail(path, f"expected a table, got {value!r}")
        for key in value:
            if key not in valid:
                raise self.fail(path, f"unknown key {key!r}; valid keys: {', '.join(valid)}")
        return dict(value)

    def number(self, value: Any, path: str, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False) -> float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        if ok:
            ok = (lo is None or (value > lo if lo_open else value >= lo)) and (hi is None or value <= hi)
        if not ok:
            if lo is not None and hi is not None:
                what = f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}]"
            elif lo is not None:
                what = "a positive number" if (lo == 0 and lo_open) else f"a number >= {lo:g}"
            else:
                what = "a number"
            raise self.fail(path, f"expected {what}, got {value!r}")
        return float(value)

    def integer(self, value: Any, path: str, lo: int) -> int:
        if not isinstance(value, int) or isinstance(value, bool) or value < lo:
            raise self.fail(path, f"expected an integer >= {lo}, got {value!r}")
        return int(value)

    def file_name(self, value: Any, path: str) -> str:
        """A name (``loopwatch.paths.check_name``): recording names (and the engine ids
        appended to them) name the simulated files, which must stay inside ``--out``."""
        from loopwatch.paths import check_name

        where = f"{self.source}: {path}:" if path else f"{self.source}:"
        return check_name(self.string(value, path), where)

    def string(self, value: Any, path: str, choices: Sequence[str] | None = None) -> str:
        if not isinstance(value, str) or not value or (choices is not None and value not in choices):
            what = f"one of {', '.join(choices)}" if choices is not None else "a non-empty string"
            raise self.fail(path, f"expected {what}, got {value!r}")
        return value


def load_scenario(path: str | Path) -> dict:
    """Read a scenario TOML file, validate it and return its normalised dict.

    Raises ConfigError whose message starts with the file name and the key path, e.g.
    ``paper-figure8.toml: recordings[2].fault.severity: expected a number in [0, 1], got 'high'``.
    """
    path = Path(path)
    try:
        with path.open("rb") as fh:
            raw = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path.name}: no such scenario file ({path})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path.name}: invalid TOML: {exc}") from None
    return validate_scenario(raw, source=path.name)


def validate_scenario(raw: Mapping[str, Any], source: str = "<scenario>") -> dict:
    """Validate a scenario mapping and fill every default; idempotent on its own output."""
    ck = _Checker(source)
    top = ck.table(raw, "", ("scenario", "recordings"))
    head = ck.table(top.get("scenario", {}), "scenario", SCENARIO_KEYS)
    sample_rate = head.get("sample_rate")
    name = ck.string(head.get("name", Path(source).stem), "scenario.name")
    if any(ord(c) < 32 or ord(c) == 127 for c in name):  # it labels reports and their rows
        raise ck.fail("scenario.name", f"expected a name without control characters, got {name!r}")
    scenario = {
        "name": name,
        "simulator": ck.string(head.get("simulator", "vsv"), "scenario.simulator", tuple(SCENARIO_FORMATS)),
        "sample_rate": None if sample_rate is None else ck.number(sample_rate, "scenario.sample_rate", 0, None, lo_open=True),
        "seed": ck.integer(head.get("seed", 0), "scenario.seed", 0),
        "description": str(head.get("description", "")),
        "lvdt_channels": _lvdt_channels(ck, head.get("lvdt_channels", 1)),
    }
    if sample_rate is not None and not SAMPLE_RATE_RANGE[0] <= scenario["sample_rate"] <= SAMPLE_RATE_RANGE[1]:
        raise ck.fail("scenario.sample_rate", f"expected a sampling rate in [{SAMPLE_RATE_RANGE[0]:g}, "
                                              f"{SAMPLE_RATE_RANGE[1]:g}] Hz, got {sample_rate!r}")
    recs = top.get("recordings")
    if not isinstance(recs, list) or not recs:
        raise ck.fail("recordings", f"expected a non-empty array of tables ([[recordings]]), got {recs!r}")
    fmt = SCENARIO_FORMATS[scenario["simulator"]]
    recordings = [_recording(ck, r, f"recordings[{i}]", fmt) for i, r in enumerate(recs)]
    _refuse_oversized(ck, recordings, scenario["sample_rate"] or DEFAULT_SAMPLE_RATE)
    names = [e["name"] for e in expand_recordings({"scenario": scenario, "recordings": recordings})]
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise ck.fail("recordings", f"two recordings expand to the same name {name!r}")
        seen.add(name)
    return {"scenario": scenario, "recordings": recordings}


def _lvdt_channels(ck: _Checker, value: Any) -> int:
    """1 (the in-control LVDT only) or 2 (also the other FADEC channel's coil, LVDT_B)."""
    if type(value) is not int or value not in (1, 2):
        raise ck.fail("scenario.lvdt_channels", f"expected 1 or 2 (2 records the second channel LVDT_B), got {value!r}")
    return value


def _refuse_oversized(ck: _Checker, recordings: Sequence[Mapping[str, Any]], fs: float) -> None:
    """Estimate what the scenario asks for before anything is allocated, and refuse it
    with the figure when it cannot fit (count = 10**9 or a 1e9 s phase ran into
    MemoryError): recordings after expansion, samples per recording and in total."""
    n_recordings = sum(len(r["engine"]) * r["count"] * max(r["cycles"], 1) for r in recordings)
    if n_recordings > MAX_RECORDINGS:
        raise ck.fail("recordings", f"expands to {n_recordings} recordings (engines x count x cycles); "
                                    f"at most {MAX_RECORDINGS} per scenario")
    total = 0.0
    for i, r in enumerate(recordings):
        regimes = r["regimes"] if r["kind"] == "ground-test" else list(r["durations"])
        seconds = sum(r["durations"][k] for k in regimes) + TRANSITION_ALLOWANCE * len(regimes)
        samples = seconds * fs
        copies = len(r["engine"]) * r["count"] * max(r["cycles"], 1)
        total += samples * copies
        if samples > MAX_SAMPLES_PER_RECORDING:
            raise ck.fail(f"recordings[{i}]", f"asks for about {samples:.3g} samples per recording ({seconds:.3g} s "
                                              f"at {fs:g} Hz, ~{samples * BYTES_PER_SAMPLE / 1e9:.3g} GB to simulate); "
                                              f"at most {MAX_SAMPLES_PER_RECORDING:.0e}")
    if total > MAX_SAMPLES_PER_SCENARIO:
        raise ck.fail("recordings", f"asks for about {total:.3g} samples in all (~{total * BYTES_PER_SAMPLE / 1e9:.3g} "
                                    f"GB to simulate and hold); at most {MAX_SAMPLES_PER_SCENARIO:.0e} per scenario")


def _recording(ck: _Checker, raw: Any, path: str, fmt: ScenarioFormat) -> dict:
    r = ck.table(raw, path, RECORDING_KEYS)
    if "name" not in r:
        raise ck.fail(f"{path}.name", "missing (every recording needs a name)")
    kind = ck.string(r.get("kind", "flight"), f"{path}.kind", KINDS)
    engine = r.get("engine", "E1")
    engines = [engine] if isinstance(engine, str) else engine
    if not isinstance(engines, list) or not engines:
        raise ck.fail(f"{path}.engine", f"expected an engine id or a list of them, got {engine!r}")
    engines = [ck.file_name(e, f"{path}.engine[{i}]" if not isinstance(engine, str) else f"{path}.engine") for i, e in enumerate(engines)]
    out: dict[str, Any] = {
        "name": ck.file_name(r["name"], f"{path}.name"),
        "kind": kind,
        "engine": engines,
        "count": ck.integer(r.get("count", 1), f"{path}.count", 1),
        "cycles": ck.integer(r.get("cycles", 0), f"{path}.cycles", 0),
    }
    cat = fmt.regimes
    levels = ck.table(r.get("levels", {}), f"{path}.levels", cat.names)
    out["levels"] = {k: ck.number(levels.get(k, v), f"{path}.levels.{k}", 0, 120, lo_open=True) for k, v in cat.levels.items()}
    plateau = ck.number(r.get("plateau", DEFAULT_PLATEAU), f"{path}.plateau", 20, None)
    out["plateau"] = plateau
    test_cell = ck.string(r.get("test_cell", "altitude"), f"{path}.test_cell", ("altitude", "sea-level"))
    if kind == "flight":
        base = dict(cat.flight_durations)
    else:
        base = {k: plateau for k in cat.names}
        if test_cell == "altitude" and "plateau" not in r:
            # In the altitude cell, climb, descent and approach ramp the altitude as in
            # flight: their default duration is the flight's, so the context drifts at
            # the flight's rate (at half the rate, the loop's lagged response to the
            # drift differs and healthy flight climbs were scored as faults: 32 false
            # alarm episodes per flight hour on physical-faults, 6 with matched rates).
            base.update({k: cat.flight_durations[k] for k in cat.ramped_regimes})
    durations = ck.table(r.get("durations", {}), f"{path}.durations", cat.names)
    # 20 s minimum: a plateau must outlast the 10 s settling of the spool lags.
    out["durations"] = {k: ck.number(durations.get(k, v), f"{path}.durations.{k}", 20, None) for k, v in base.items()}
    regimes = r.get("regimes")
    if kind == "flight":
        if regimes is not None:
            raise ck.fail(f"{path}.regimes", "only a ground-test takes a regimes list (a flight follows Figure 4)")
        out["regimes"] = None
    else:
        regimes = list(cat.ground_test_regimes) if regimes is None else regimes
        if not isinstance(regimes, list) or not regimes:
            raise ck.fail(f"{path}.regimes", f"expected a non-empty list of regime names, got {regimes!r}")
        out["regimes"] = [ck.string(x, f"{path}.regimes[{i}]", cat.names) for i, x in enumerate(regimes)]
    out["cruise_altitude"] = ck.number(r.get("cruise_altitude", DEFAULT_CRUISE_ALTITUDE), f"{path}.cruise_altitude", 1500, 13000)
    out["altitude"] = ck.number(r.get("altitude", 0.0), f"{path}.altitude", 0, 5000)
    out["test_cell"] = test_cell
    # Default: a standard day (ISA + 0). "random" draws the day in +/-ISA_OFFSET_RANGE:
    # the VSV schedule runs on corrected N2, so the day's temperature moves the loop's
    # operating point; calibration data must then cover the days monitored.
    isa = r.get("isa_offset", 0.0)
    out["isa_offset"] = None if isa == "random" else ck.number(isa, f"{path}.isa_offset", -40, 40)
    noise = ck.table(r.get("sensor_noise", {}), f"{path}.sensor_noise", SENSORS)
    out["sensor_noise"] = {k: ck.number(noise.get(k, v), f"{path}.sensor_noise.{k}", 0, None) for k, v in DEFAULT_SENSOR_NOISE.items()}
    if "fault" in r and r["fault"] is not None:
        out["fault"] = _fault(ck, r["fault"], f"{path}.fault", FAULT_KEYS, fmt)
    else:
        out["fault"] = None
    if "degradation" in r and r["degradation"] is not None:
        if out["cycles"] < 1:
            raise ck.fail(f"{path}.degradation", "needs cycles >= 1 (a degradation grows over a sequence of flight cycles)")
        if out["fault"] is not None:
            raise ck.fail(f"{path}.degradation", "a recording takes either fault or degradation, not both")
        out["degradation"] = _fault(ck, r["degradation"], f"{path}.degradation", DEGRADATION_KEYS, fmt)
    else:
        out["degradation"] = None
    return out


def _fault(ck: _Checker, raw: Any, path: str, keys: Sequence[str], fmt: ScenarioFormat) -> dict:
    f = ck.table(raw, path, keys)
    if "type" not in f:
        raise ck.fail(f"{path}.type", f"missing; expected one of {', '.join(fmt.fault_types)}")
    ftype = ck.string(f["type"], f"{path}.type", fmt.fault_types)
    out: dict[str, Any] = {"type": ftype}
    sev_key = "final_severity" if "law" in keys else "severity"
    out[sev_key] = ck.number(f.get(sev_key, fmt.fault_kinds[ftype].default_severity), f"{path}.{sev_key}", 0, 1)
    onset = f.get("onset")
    out["onset"] = None if onset is None else ck.number(onset, f"{path}.onset", 0, None)
    out["ramp"] = ck.number(f.get("ramp", DEFAULT_RAMP), f"{path}.ramp", 0, None, lo_open=True)
    if "law" in keys:
        out["law"] = ck.string(f.get("law", "linear"), f"{path}.law", LAWS)
        out["start_cycle"] = ck.integer(f.get("start_cycle", 1), f"{path}.start_cycle", 1)
        out["growth"] = ck.number(f.get("growth", 0.05), f"{path}.growth", 0, None, lo_open=True)
        if out["onset"] is None:
            out["onset"] = 0.0  # a degradation is present from the start of each cycle
    return out


def degradation_severity(deg: Mapping[str, Any], cycle: int, last_cycle: int) -> float:
    """Severity at flight cycle ``cycle`` (1-based): 0 before start_cycle, then growing
    linearly or exponentially (rate ``growth`` per cycle) to final_severity at the last."""
    start, final = deg["start_cycle"], deg["final_severity"]
    if cycle < start:
        return 0.0
    if last_cycle <= start:
        return float(final)
    k, span = cycle - start, last_cycle - start
    if deg["law"] == "linear":
        return float(final * k / span)
    g = deg["growth"]
    return float(final * math.expm1(g * k) / math.expm1(g * span))


def expand_recordings(scenario: Mapping[str, Any]) -> list[dict]:
    """One entry per simulated recording: engines x count x cycles, with its own name,
    engine, cycle index (0 outside sequences) and concrete fault (or None)."""
    out = []
    for rec in scenario["recordings"]:
        engines = rec["engine"]
        cycles = list(range(1, rec["cycles"] + 1)) if rec["cycles"] else [0]
        for engine in engines:
            for i in range(rec["count"]):
                for cycle in cycles:
                    name = rec["name"]
                    if len(engines) > 1:
                        name += f"-{engine}"
                    if rec["count"] > 1:
                        name += f"-{i + 1:02d}"
                    if cycle:
                        name += f"-c{cycle:03d}"
                    fault = rec["fault"]
                    if rec["degradation"] is not None:
                        deg = rec["degradation"]
                        fault = {"type": deg["type"], "severity": degradation_severity(deg, cycle, cycles[-1]),
                                 "onset": deg["onset"], "ramp": deg["ramp"]}
                    out.append({**rec, "name": name, "engine": engine, "cycle": cycle, "fault": fault})
    return out


def stable_int(text: str) -> int:
    """A 64-bit integer from a string, stable across processes (unlike hash())."""
    return int.from_bytes(hashlib.sha256(text.encode("utf-8")).digest()[:8], "little")


def write_recordings(recordings: Iterable[Any], out_dir: str | Path, fmt: str = "csv") -> list[Path]:
    """Write one file per recording and ``truth.json`` (see ``loopwatch.scenario.write_recordings``)."""
    from loopwatch.scenario import write_recordings as _write

    return _write(recordings, out_dir, fmt)
