"""The real-data comparison of issue 26: loopwatch's configs against the peers a user
would pick instead, on the measured data of ../shared/data (specs/examples.md, section 3).

    python specs/examples/realdata_peers.py [--data DIR] [--only hydraulic|emps]

prints the tables of specs/examples.md, section 3, as markdown (DIR: $LOOPWATCH_DATA, else
../shared/data beside the repository). tests/realdata/test_realdata_peers.py runs the same
functions and pins the acceptance.

Protocol (fixed before any run; nothing here is tuned to a result):

- Hydraulic: calibrate on the first half of actuator 1's strokes by stroke number (52 of
  104), score its 52 other strokes (held-out healthy) and the 105 strokes of actuator 4
  (internal seal leak, same butterfly load). The data holds no other healthy unit with
  that load. A stroke's score is the mean Z^2 of its scored windows; a stroke *alarms*
  when one of its scored windows exceeds the threshold.
- EMPS: calibrate on DATA_EMPS.mat, score the windows of DATA_EMPS_PULSES.mat: "pulse"
  when ``pulses_N`` is on over more than half the window, healthy ("pulse-free") when off
  over all of it; the others (an edge) are left out (as tests/realdata/test_emps.py).
- Configs: the data set's loopwatch config (hydraulic.toml, emps.toml) as bundled, and the
  peers baseline.toml, peer-mcd.toml, peer-iforest.toml. A peer keeps its own features
  (window statistics), normaliser, orders, scorer and alarm-rule method; it takes the data
  set's [signals], [monitor] and regime detector, so that every detector scores the same
  windows of the same strokes (the peers' own rule, "same windows": their file headers),
  and its feature names are mapped as a user would: ``LVDT`` (the controlled output) ->
  the output, ``DMD`` (the loop's command) -> the command (EMPS: ``qg``; hydraulic, which
  records no command: the first driving input, ``PG_1``).
- The same threshold rule: every detector alarms a window whose score exceeds the 1 - alpha
  quantile of its law for a new healthy window (specs/evaluation.md, "Against the peers"),
  at one alpha, that of the data set's loopwatch config (quantile 0.99: alpha = 0.01).
  The peers' bundled alpha 2.8e-5 is 0.1 false alarm per flight hour at one window a
  second of a 20 Hz flight recording, which these data are not; it is the one setting
  changed besides names. Exceedances are counted before confirmation: a stroke gives 3 to
  5 scored windows, fewer than any confirmation rule needs.
- Held-out healthy rate: observed fraction of exceeding windows against the nominal alpha,
  with the one-sided 95 % Clopper-Pearson upper bound on the effective number of windows
  (the sum over strokes, or over runs of consecutive pulse-free windows, of
  ``effective_sample_size`` of their Z^2: overlapping windows are not independent draws);
  per stroke, fraction of held-out strokes that alarm, its bound on the stroke count
  (strokes are separate recordings), against nominal 1 - (1 - alpha)^k (k the mean
  number of scored windows per stroke: independent windows; overlapping ones alarm less).
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SPECS = Path(__file__).resolve().parents[1]
CONFIGS = SPECS / "configs"
PEERS = ("baseline", "peer-mcd", "peer-iforest")
N_HEALTHY = 104  # actuator 1's strokes
#: Command signal a peer's window statistics read in place of the VSV's DMD.
COMMAND = {"hydraulic": "PG_1", "emps": "qg"}


def data_dir() -> Path:
    env = os.environ.get("LOOPWATCH_DATA")
    return Path(env) if env else SPECS.parents[0].parent / "shared" / "data"


def _rename(value, names: dict[str, str]):
    if isinstance(value, str):
        return names.get(value, value)
    if isinstance(value, list):
        return [_rename(v, names) for v in value]
    if isinstance(value, dict):
        return {k: _rename(v, names) for k, v in value.items()}
    return value


def nominal_alpha(raw: dict) -> float:
    rule = raw["pipeline"]["alarm_rule"]
    return round(1.0 - float(rule["quantile"]), 12) if rule.get("method") == "quantile" else float(rule["alpha"])


def peer_config(peer: str, data_raw: dict, command: str) -> dict:
    """The peer's bundled config on the data set: the data config's signals, windows and
    regimes; the peer's features with LVDT -> output and DMD -> ``command``; alpha of the
    data config (module doc)."""
    from loopwatch.config import load_config

    raw = copy.deepcopy(dict(load_config(CONFIGS / f"{peer}.toml").raw))
    raw["signals"] = copy.deepcopy(data_raw["signals"])
    raw["monitor"] = copy.deepcopy(data_raw["monitor"])
    pipe = raw["pipeline"]
    pipe["regime_detector"] = copy.deepcopy(data_raw["pipeline"]["regime_detector"])
    pipe["indicators"] = _rename(pipe["indicators"], {"LVDT": data_raw["signals"]["output"], "DMD": command})
    pipe["alarm_rule"] = dict(pipe["alarm_rule"], alpha=nominal_alpha(data_raw))
    return raw


def bundled_alpha_configs(dataset: str) -> dict[str, dict]:
    """The peers on the data set at their bundled alpha (2.8e-5), beside the comparison:
    what a user running them unchanged would see (not the same threshold rule)."""
    from loopwatch.config import load_config

    out = {}
    for peer, raw in list(configs(dataset).items())[1:]:
        rule = dict(load_config(CONFIGS / f"{peer}.toml").raw)["pipeline"]["alarm_rule"]
        raw["pipeline"]["alarm_rule"] = dict(rule)
        out[f"{peer}, alpha {rule['alpha']:g} as bundled"] = raw
    return out


def with_indicators(data_raw: dict, indicators: list[dict]) -> dict:
    raw = copy.deepcopy(data_raw)
    raw["pipeline"]["indicators"] = indicators
    return raw


def configs(dataset: str) -> dict[str, dict]:
    """{label: raw config} of the comparison: the data set's config, then the peers."""
    from loopwatch.config import load_config

    data_raw = copy.deepcopy(dict(load_config(CONFIGS / f"{dataset}.toml").raw))
    out = {dataset: data_raw}
    for peer in PEERS:
        out[peer] = peer_config(peer, data_raw, COMMAND[dataset])
    return out


def indicator_configs(dataset: str) -> dict[str, dict]:
    """The data set's config with one indicator alone (issue 26 item 2): loss ratio,
    output error; everything else as bundled."""
    from loopwatch.config import load_config

    data_raw = copy.deepcopy(dict(load_config(CONFIGS / f"{dataset}.toml").raw))
    bundled = list(data_raw["pipeline"]["indicators"])
    return {f"{dataset} + output-error": with_indicators(data_raw, [*bundled, {"use": "output-error"}]),
            f"{dataset}, loss-ratio alone": with_indicators(data_raw, [{"use": "loss-ratio"}]),
            f"{dataset}, output-error alone": with_indicators(data_raw, [{"use": "output-error"}])}



# --------------------------------------------------------------------------- data


def _stroke_number(path: Path) -> int:
    return int(path.name.split("_")[2])


@dataclass
class Hydraulic:
    calibration: list
    held_out: list
    leak: list


@dataclass
class Emps:
    calibration: list
    monitored: object
    on: np.ndarray = field(default_factory=lambda: np.empty(0))  # pulse fraction per window start


def load_hydraulic(root: Path) -> Hydraulic:
    from loopwatch.config import load_config
    from loopwatch.recording import load_recording

    folder = root / "hydraulic-actuator"
    signals = load_config(CONFIGS / "hydraulic.toml").signals
    paths = lambda sub: sorted((folder / sub).glob("*.txt.gz"), key=_stroke_number)  # noqa: E731
    healthy = [load_recording(p, signals) for p in paths("act1-baseline-butterfly")]
    leak = [load_recording(p, signals) for p in paths("act4-seal-leak-butterfly")]
    if len(healthy) != N_HEALTHY:
        raise ValueError(f"{folder / 'act1-baseline-butterfly'}: {len(healthy)} strokes, expected {N_HEALTHY}")
    half = len(healthy) // 2
    return Hydraulic(healthy[:half], healthy[half:], leak)


def load_emps(root: Path) -> Emps:
    from loopwatch.config import load_config
    from loopwatch.recording import load_recording

    folder = root / "emps"
    signals = load_config(CONFIGS / "emps.toml").signals
    return Emps([load_recording(folder / "DATA_EMPS.mat", signals)],
                load_recording(folder / "DATA_EMPS_PULSES.mat", signals))


def _pulse_fraction(root: Path, monitored, records, window: int) -> np.ndarray:
    import scipy.io as sio

    pulses = sio.loadmat(root / "emps" / "DATA_EMPS_PULSES.mat")["pulses_N"].ravel().astype(float)
    starts = np.searchsorted(monitored.time, [r["t_start"] for r in records])
    return np.array([(pulses[a: a + window] > 0).mean() for a in starts])


# --------------------------------------------------------------------------- runs


@dataclass
class Row:
    """One config's figures on one data set (module doc for the definitions)."""

    config: str
    auc: float
    alpha: float
    windows: int  # held-out healthy scored windows
    exceedances: int
    n_eff: float
    upper95: float
    strokes: int = 0  # hydraulic: held-out healthy strokes
    strokes_alarming: int = 0
    strokes_upper95: float = float("nan")
    stroke_nominal: float = float("nan")
    faulty: int = 0  # leak strokes (hydraulic) or pulse windows (EMPS)
    detected: int = 0
    indicator_auc: dict = field(default_factory=dict)  # {indicator: AUC of its value alone}

    @property
    def observed(self) -> float:
        return self.exceedances / self.windows if self.windows else float("nan")

    @property
    def stroke_observed(self) -> float:
        return self.strokes_alarming / self.strokes if self.strokes else float("nan")

    @property
    def detected_fraction(self) -> float:
        return self.detected / self.faulty if self.faulty else float("nan")


def _calibrate(raw: dict, label: str, recordings):
    from loopwatch.calibration import calibrate
    from loopwatch.config import parse_config
    from loopwatch.registry import get_registry

    config = parse_config(raw, source=f"{label} (specs/examples/realdata_peers.py)")
    return config, calibrate(config, recordings, get_registry(autoload=False))


def calibrated_alpha(cal) -> float:
    """The nominal per-window rate of the calibrated alarm rules (NaN if they differ)."""
    from loopwatch.evaluation_metrics import nominal_window_rate

    return nominal_window_rate([rc.alarm_rule for rc in cal.regimes.values()])


def _monitor(cal, recording):
    from loopwatch.monitor import Monitor

    return Monitor(cal, recording=recording.name).feed_recording(recording)


def _rate(groups: list[np.ndarray], exceed: list[np.ndarray]) -> tuple[int, int, float, float]:
    """(windows, exceedances, n_eff, upper95) over groups of consecutive windows' Z^2."""
    from loopwatch.evaluation_metrics import window_rate_upper_bound
    from loopwatch.statistics import effective_sample_size

    n = int(sum(g.size for g in groups))
    k = int(sum(int(e.sum()) for e in exceed))
    n_eff = float(sum(effective_sample_size(g) for g in groups if g.size))
    return n, k, n_eff, window_rate_upper_bound(k / n * n_eff, n_eff) if n else float("nan")


def _indicator_aucs(names, negatives: list[dict], positives: list[dict]) -> dict[str, float]:
    from loopwatch.evaluation_metrics import mann_whitney_auc

    return {k: mann_whitney_auc(negatives=np.array([r[k] for r in negatives]),
                                positives=np.array([r[k] for r in positives])) for k in names}


def _indicator_names(cal) -> tuple[str, ...]:
    return next(iter(cal.regimes.values())).indicator_names


def run_hydraulic(data: Hydraulic, label: str, raw: dict) -> Row:
    """One config on the hydraulic split; each indicator's value alone (mean over a
    stroke's scored windows) is also ranked, held-out healthy against leak strokes."""
    from loopwatch.evaluation_metrics import mann_whitney_auc
    from loopwatch.evaluation_metrics import window_rate_upper_bound

    _, cal = _calibrate(raw, label, data.calibration)
    scored = lambda recs: [[r for r in _monitor(cal, x) if np.isfinite(r["z2"])] for x in recs]  # noqa: E731
    held, leak = scored(data.held_out), scored(data.leak)
    if any(not s for s in held + leak):
        raise RuntimeError(f"{label}: a stroke has no scored window")
    stroke_mean = lambda S, key: np.array([np.mean([r[key] for r in s]) for s in S])  # noqa: E731
    alpha = calibrated_alpha(cal)
    n, k, n_eff, upper = _rate([np.array([r["z2"] for r in s]) for s in held],
                               [np.array([bool(r["exceedance"]) for r in s]) for s in held])
    alarming = sum(any(r["exceedance"] for r in s) for s in held)
    per_stroke = float(np.mean([len(s) for s in held]))
    ind = {key: mann_whitney_auc(negatives=stroke_mean(held, key), positives=stroke_mean(leak, key))
           for key in _indicator_names(cal)}
    return Row(config=label, auc=mann_whitney_auc(negatives=stroke_mean(held, "z2"), positives=stroke_mean(leak, "z2")),
               alpha=alpha,
               windows=n, exceedances=k, n_eff=n_eff, upper95=upper, strokes=len(held), strokes_alarming=alarming,
               strokes_upper95=window_rate_upper_bound(alarming, len(held)),
               stroke_nominal=1.0 - (1.0 - alpha) ** per_stroke, faulty=len(leak),
               detected=sum(any(r["exceedance"] for r in s) for s in leak), indicator_auc=ind)


def run_emps(data: Emps, label: str, raw: dict, root: Path) -> Row:
    """One config on EMPS: pulse windows against pulse-free ones (module doc)."""
    from loopwatch.evaluation_metrics import mann_whitney_auc

    config, cal = _calibrate(raw, label, data.calibration)
    records = _monitor(cal, data.monitored)
    if any(r["skipped"] for r in records):
        raise RuntimeError(f"{label}: {sum(r['skipped'] for r in records)} EMPS windows skipped")
    on = _pulse_fraction(root, data.monitored, records, config.window)
    z2 = np.array([r["z2"] for r in records])
    exceed = np.array([bool(r["exceedance"]) for r in records])
    free, pulse = on == 0.0, on > 0.5
    # runs of consecutive pulse-free windows (one gap between two pulses each)
    idx = np.flatnonzero(free)
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    n, k, n_eff, upper = _rate([z2[r] for r in runs], [exceed[r] for r in runs])
    rec_free = [records[i] for i in np.flatnonzero(free)]
    rec_pulse = [records[i] for i in np.flatnonzero(pulse)]
    return Row(config=label, auc=mann_whitney_auc(negatives=z2[free], positives=z2[pulse]),
               alpha=calibrated_alpha(cal), windows=n, exceedances=k, n_eff=n_eff, upper95=upper,
               faulty=int(pulse.sum()), detected=int(exceed[pulse].sum()),
               indicator_auc=_indicator_aucs(_indicator_names(cal), rec_free, rec_pulse))


# --------------------------------------------------------------------------- tables


def _pct(x: float) -> str:
    return f"{100 * x:.1f} %" if x == 0 or x >= 1e-3 else f"{x:.1e}"


def peer_table(rows: list[Row], dataset: str) -> str:
    if dataset == "hydraulic":
        head = ("| config | stroke AUC (mean Z^2) | held-out healthy strokes alarming (95 % bound; nominal) "
                "| held-out healthy windows (95 % bound on n_eff; nominal) | leak strokes detected |\n"
                "|---|---|---|---|---|")
        lines = [f"| {r.config} | {r.auc:.3f} | {r.strokes_alarming}/{r.strokes} = {_pct(r.stroke_observed)} "
                 f"(<= {_pct(r.strokes_upper95)}; {_pct(r.stroke_nominal)}) | {r.exceedances}/{r.windows} = "
                 f"{_pct(r.observed)} (<= {_pct(r.upper95)} on {r.n_eff:.0f}; {_pct(r.alpha)}) | "
                 f"{r.detected}/{r.faulty} = {_pct(r.detected_fraction)} |" for r in rows]
    else:
        head = ("| config | window AUC (pulse vs pulse-free) "
                "| pulse-free windows alarming (95 % bound on n_eff; nominal) | pulse windows detected |\n"
                "|---|---|---|---|")
        lines = [f"| {r.config} | {r.auc:.3f} | {r.exceedances}/{r.windows} = {_pct(r.observed)} "
                 f"(<= {_pct(r.upper95)} on {r.n_eff:.0f}; {_pct(r.alpha)}) | "
                 f"{r.detected}/{r.faulty} = {_pct(r.detected_fraction)} |" for r in rows]
    return "\n".join([head, *lines])


def run_config(dataset: str, data, root: Path, label: str, raw: dict) -> Row:
    return run_hydraulic(data, label, raw) if dataset == "hydraulic" else run_emps(data, label, raw, root)


def indicator_lines(rows: list[Row]) -> str:
    """Each indicator's value alone, AUC (below 0.5: the value falls on the faulty side).
    The PyOD peers read the baseline's features: one line for the three."""
    return "\n".join(f"- {r.config}: " + ", ".join(f"{k} {v:.3f}" for k, v in r.indicator_auc.items())
                     for r in rows)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=None,
                        help="the shared data folder (default: $LOOPWATCH_DATA or ../shared/data)")
    parser.add_argument("--only", choices=("hydraulic", "emps"), default=None)
    args = parser.parse_args(argv)
    root = args.data or data_dir()
    if not root.is_dir():
        print(f"realdata_peers: data folder {root} not found (--data or LOOPWATCH_DATA)", file=sys.stderr)
        return 2
    for dataset in ("hydraulic", "emps") if args.only is None else (args.only,):
        data = load_hydraulic(root) if dataset == "hydraulic" else load_emps(root)
        rows = [run_config(dataset, data, root, label, raw) for label, raw in configs(dataset).items()]
        rows += [run_config(dataset, data, root, label, raw) for label, raw in bundled_alpha_configs(dataset).items()]
        print(f"### {dataset}: against the peers\n\n{peer_table(rows, dataset)}\n")
        oe = [run_config(dataset, data, root, label, raw) for label, raw in indicator_configs(dataset).items()]
        print(f"### {dataset}: output error against the loss ratio\n\n{peer_table(oe, dataset)}\n")
        print(f"Each indicator's value alone, AUC:\n{indicator_lines(rows[:2] + oe[:1])}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
