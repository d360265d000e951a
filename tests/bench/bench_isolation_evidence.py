"""Isolation at the first confirmed alarm: what the brief's ideas give (specs/isolation.md,
"Learning engines, evidence windows, per-type covariance, answer sets"; not part of CI).

    python tests/bench/bench_isolation_evidence.py --plant vsv|vsv-b [--tests 0 1 2]
        [--engines N] [--learn alarms|exceedances] [--cache DIR]

Every faulty flight of each seed is simulated, calibrated as ``evaluate`` calibrates it
(its engine's ground test, and on vsv-b its first healthy flight) and monitored; its
records (time, regime, skipped, exceedance, confirmed alarm, local scores) are cached.
Per test seed an isolator is learnt on other engines: ``--engines 2`` the seeds
``evaluate`` uses (seed + 1000, seed + 2000), N > 2 the same N engines for every test
seed (1000 .. 1005, then 2000 ..: the first N), disjoint from test seeds below 1000; on the
windows after each onset that are confirmed alarms (``--learn alarms``, what
``evaluate`` learns on) or exceedances. At each flight's first confirmed alarm after its
onset it answers on (a) that window; (b) the mean local-score vector of the
*evidence*: the exceeding windows in the confirmation memory there (paper.toml's
``disjoint-windows``: the regime's last 2k scored windows, all ending at or before the
alarm: causal);
(c) the mean of the evidence windows' rankings (``cycles.mean_ranking``). Prints the
balanced accuracy of each.
"""

from __future__ import annotations

import argparse
import pickle
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
PLANTS = {"vsv": ("physical-faults.toml", 0), "vsv-b": ("plant-b-physical-faults.toml", 1)}
ISOLATOR = {"use": "gaussian-discriminant", "features": "direction+log-norm"}


def flights_of(plant: str, seed: int, cache: Path) -> list[dict]:
    """Each faulty flight's compact monitoring records at ``seed`` (cached)."""
    from loopwatch.config import load_config
    from loopwatch.evaluation_jobs import _engine, calibration_flights, engine_calibrations, scenario_recordings
    from loopwatch.monitor import Monitor, _indicator_columns
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario

    scenario_file, n_cal = PLANTS[plant]
    path = cache / f"{Path(scenario_file).stem}-c{n_cal}-s{seed}.pkl"
    if path.exists():
        return [{**f, "local": np.where(np.isfinite(f["local"]), f["local"], 0.0)}
                for f in pickle.loads(path.read_bytes())]
    config = load_config(ROOT / "specs/configs/paper.toml")
    reg = get_registry()
    recs = scenario_recordings(read_scenario(ROOT / "specs/scenarios" / scenario_file), seed, reg, config.signals)
    ground = [(r, t) for r, t in recs if t.get("kind") == "ground-test"]
    flights = [(r, t) for r, t in recs if t.get("kind", "flight") == "flight"]
    extra, flights = calibration_flights(flights, n_cal)
    faulty = [(r, t) for r, t in flights if str(t.get("fault", "none")) != "none" and t.get("onset_time") is not None]
    cals = engine_calibrations(config, ground, extra, faulty, reg)
    out = []
    for rec, truth in faulty:
        cal = cals.get(_engine(truth), next(iter(cals.values())))
        names = tuple(c for c in _indicator_columns(cal) if not c.startswith("local["))
        records = Monitor(cal, recording=rec.name).feed_recording(rec)
        rows = [{k: r.get(k) for k in ("t_end", "regime", "skipped", "exceedance", "alarm")} for r in records]
        local = np.array([[float(r.get(f"local[{n}]", np.nan)) for n in names] for r in records])
        out.append({"fault": str(truth["fault"]), "onset": float(truth["onset_time"]), "names": names,
                    "rows": rows, "local": np.where(np.isfinite(local), local, 0.0)})
    path.write_bytes(pickle.dumps(out))
    return out


def first_alarm(flight: dict) -> int | None:
    return next((i for i, r in enumerate(flight["rows"]) if r["alarm"] and r["t_end"] >= flight["onset"]), None)


def evidence(flight: dict, i: int, memory: int) -> list[int]:
    """Rows of the exceeding windows in the confirmation memory at row i (the regime's
    last ``memory`` scored windows; skipped windows are no decisions; another regime ends it)."""
    rows, regime, out, n, j = flight["rows"], flight["rows"][i]["regime"], [], 0, i
    while j >= 0 and n < memory:
        r = rows[j]
        if not r["skipped"]:
            if r["regime"] != regime:
                break
            n += 1
            if r["exceedance"]:
                out.append(j)
        j -= 1
    return out[::-1]


def learning_set(flights: list[tuple[str, dict]], learn: str):
    x, labels, regimes, groups = [], [], [], []
    for group, f in flights:
        for i, r in enumerate(f["rows"]):
            if r["t_end"] >= f["onset"] and not r["skipped"] and r["alarm" if learn == "alarms" else "exceedance"]:
                x.append(f["local"][i])
                labels.append(f["fault"])
                regimes.append(r["regime"] or "")
                groups.append(group)
    return np.array(x), flights[0][1]["names"], labels, regimes, groups


def balanced(true, pred) -> float:
    true, pred = np.asarray(true), np.asarray(pred)
    return float(np.mean([np.mean(pred[true == t] == t) for t in sorted(set(true.tolist()))]))


def main() -> None:
    from loopwatch.config import load_config
    from loopwatch.isolation import mean_ranking
    from loopwatch.registry import get_registry

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plant", choices=sorted(PLANTS), default="vsv")
    ap.add_argument("--tests", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--engines", type=int, default=2)
    ap.add_argument("--learn", choices=("alarms", "exceedances"), default="alarms")
    ap.add_argument("--cache", default="/tmp/loopwatch-isolation-evidence")
    args = ap.parse_args()
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    memory = load_config(ROOT / "specs/configs/paper.toml").confirm.of  # "disjoint-windows": 2k
    reg = get_registry()
    pool = ([1000 + i for i in range(6)] + [2000 + i for i in range(max(args.engines - 6, 0))])[:args.engines]
    answers = {"alarm window": ([], []), "evidence mean": ([], []), "evidence mean ranking": ([], [])}
    for s in args.tests:
        seeds = [s + 1000, s + 2000] if args.engines == 2 else pool
        learn = [(str(x), f) for x in seeds for f in flights_of(args.plant, x, cache)]
        iso = reg.create("isolator", dict(ISOLATOR), "bench").fit(*learning_set(learn, args.learn))
        for f in flights_of(args.plant, s, cache):
            i = first_alarm(f)
            if i is None:
                continue
            regime = f["rows"][i]["regime"] or None
            z = f["local"][evidence(f, i, memory)]
            for key, ranking in (("alarm window", iso.rank(f["local"][i], regime)),
                                 ("evidence mean", iso.rank(z.mean(axis=0), regime)),
                                 ("evidence mean ranking", mean_ranking([iso.rank(v, regime) for v in z]))):
                answers[key][0].append(f["fault"])
                answers[key][1].append(ranking[0][0])
    print(f"{args.plant}, test seeds {args.tests}, {args.engines} learning engines, learnt on {args.learn}: "
          + ", ".join(f"{k} BA {balanced(*v):.3f}" for k, v in answers.items())
          + f" ({len(answers['alarm window'][0])} flights)")


if __name__ == "__main__":
    main()
