"""The learning engines' cache of ``--signatures auto`` (loopwatch.learning_cache;
specs/evaluation.md, "The learning engines' cache"): the same metrics with and without
it, a rerun into the same folder reading every engine from it, any change of what an
engine depends on a new key, an unreadable entry recomputed."""

from __future__ import annotations

import shutil

import numpy as np
import pandas as pd
import pytest

from loopwatch import learning_cache
from loopwatch.errors import LoopwatchError
from loopwatch.evaluation import evaluate
from test_evaluation_isolation import CONFIG, SCENARIO


def _metrics(out):
    """metrics.csv without its cost columns (CPU seconds: a measurement, never equal twice)."""
    frame = pd.read_csv(out / "metrics.csv")
    return frame[[c for c in frame.columns if "cpu_s" not in c]]


def _delta(before):
    now = learning_cache.stats()
    return {k: now[k] - before[k] for k in now}


def test_a_rerun_reads_every_learning_engine_from_the_cache_and_gives_the_same_metrics(tmp_path):
    learning_cache.clear_memory()
    out = tmp_path / "run"
    before = learning_cache.stats()
    first = evaluate([CONFIG], [SCENARIO], 1, out, jobs=1, progress=False, learning_seeds=2)  # out/learning-cache
    d1 = _delta(before)
    cold = _metrics(out)
    assert d1["misses"] == 2 and d1["written"] == 2 and d1["disk_hits"] == 0  # seeds 1000, 2000
    assert len(list((out / learning_cache.DEFAULT_FOLDER).rglob("*.npz"))) == 2
    learning_cache.clear_memory()  # as another process would: only the folder is shared
    before = learning_cache.stats()
    second = evaluate([CONFIG], [SCENARIO], 1, out, jobs=1, progress=False, learning_seeds=2)
    d2 = _delta(before)
    assert d2["disk_hits"] == 2 and d2["misses"] == 0 and d2["written"] == 0
    assert second.jobs[0]["isolation"] == first.jobs[0]["isolation"]
    pd.testing.assert_frame_equal(_metrics(out), cold, check_exact=True)
    bare = tmp_path / "bare"
    before = learning_cache.stats()
    evaluate([CONFIG], [SCENARIO], 1, bare, jobs=1, progress=False, cache=False, learning_seeds=2)
    d3 = _delta(before)
    assert d3 == {k: 0 for k in d3}  # no lookup at all
    assert not (bare / learning_cache.DEFAULT_FOLDER).exists()
    pd.testing.assert_frame_equal(_metrics(out), _metrics(bare), check_exact=True)
    assert _metrics(out)["isolation_top"].notna().any()  # isolation was learnt, not n/a


def test_a_changed_scenario_is_a_miss_and_an_unchanged_one_a_hit(tmp_path):
    from loopwatch.config import load_config
    from loopwatch.evaluation_jobs import learning_windows
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario

    learning_cache.clear_memory()
    reg, cfg, folder = get_registry(), load_config(CONFIG), tmp_path / "cache"
    scenario = tmp_path / "sc.toml"
    shutil.copy(SCENARIO, scenario)
    learning_windows(cfg, read_scenario(scenario), [1000], reg, config_path=CONFIG, cache=folder)
    learning_cache.clear_memory()
    before = learning_cache.stats()
    learning_windows(cfg, read_scenario(scenario), [1000], reg, config_path=CONFIG, cache=folder)
    assert _delta(before)["disk_hits"] == 1
    text = scenario.read_text()
    assert "[scenario]" in text
    scenario.write_text(text.replace("[scenario]", "[scenario]\ndescription = \"changed\"", 1))
    before = learning_cache.stats()
    learning_windows(cfg, read_scenario(scenario), [1000], reg, config_path=CONFIG, cache=folder)
    assert _delta(before)["misses"] == 1 and _delta(before)["written"] == 1


def test_the_key_changes_with_each_thing_an_engine_depends_on(tmp_path):
    from loopwatch.scenario import read_scenario

    sc = read_scenario(SCENARIO)
    base = learning_cache.engine_key(CONFIG, sc, 1000, 1.0, 0)
    assert learning_cache.engine_key(CONFIG, read_scenario(SCENARIO), 1000, 1.0, 0) == base  # deterministic
    other_config = tmp_path / "c.toml"
    other_config.write_text(CONFIG.read_text() + "\n# a comment is another file\n")
    changed = {
        "config": learning_cache.engine_key(other_config, sc, 1000, 1.0, 0),
        "seed": learning_cache.engine_key(CONFIG, sc, 2000, 1.0, 0),
        "severity": learning_cache.engine_key(CONFIG, sc, 1000, 0.5, 0),
        "calibration_flights": learning_cache.engine_key(CONFIG, sc, 1000, 1.0, 1),
        "scenario": learning_cache.engine_key(CONFIG, {**sc, "extra": 1}, 1000, 1.0, 0),
    }
    assert all(k != base for k in changed.values()), changed
    assert len(set(changed.values())) == len(changed)


def test_an_unreadable_entry_is_ignored_recomputed_and_rewritten(tmp_path):
    from loopwatch.config import load_config
    from loopwatch.evaluation_jobs import learning_windows
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario

    learning_cache.clear_memory()
    reg, cfg, sc, folder = get_registry(), load_config(CONFIG), read_scenario(SCENARIO), tmp_path / "cache"
    fresh = learning_windows(cfg, sc, [1000], reg)  # no cache
    key = learning_cache.engine_key(CONFIG, sc, 1000, 1.0, 0)
    entry = folder / key[:2] / f"{key}.npz"
    entry.parent.mkdir(parents=True)
    entry.write_bytes(b"PK\x03\x04 truncated")
    before = learning_cache.stats()
    again = learning_windows(cfg, sc, [1000], reg, config_path=CONFIG, cache=folder)
    d = _delta(before)
    assert d["corrupt"] == 1 and d["misses"] == 1 and d["written"] == 1
    learning_cache.clear_memory()
    read = learning_windows(cfg, sc, [1000], reg, config_path=CONFIG, cache=folder)
    for w in (again, read):  # bit for bit: the arrays and every label list
        assert w.names == fresh.names and w.labels == fresh.labels and w.flights == fresh.flights
        assert w.regimes == fresh.regimes and w.groups == fresh.groups
        np.testing.assert_array_equal(w.local, fresh.local)
        np.testing.assert_array_equal(w.indicators, fresh.indicators)
    assert not list(folder.rglob("*.tmp"))  # written through a temporary, renamed in


def test_an_entry_under_another_key_is_not_read(tmp_path):
    from loopwatch.isolation import AlarmWindows

    w = AlarmWindows(np.ones((1, 2)), ("a", "b"), ["f"], ["x"], [""], ["1"], np.zeros((1, 2)))
    learning_cache.store(tmp_path, "a" * 64, [w])
    (tmp_path / "bb").mkdir()
    shutil.copy(tmp_path / "aa" / f"{'a' * 64}.npz", tmp_path / "bb" / f"{'b' * 64}.npz")
    learning_cache.clear_memory()
    before = learning_cache.stats()
    assert learning_cache.lookup(tmp_path, "b" * 64) is None
    assert _delta(before)["corrupt"] == 1
    got = learning_cache.lookup(tmp_path, "a" * 64)
    assert got is not None and got[0].labels == ["f"] and got[0].indicators.shape == (1, 2)


def test_cache_with_signatures_none_or_a_file_is_refused_naming_it(tmp_path):
    with pytest.raises(LoopwatchError, match=r"^cache has no effect with signatures none"):
        evaluate([CONFIG], [SCENARIO], 1, tmp_path / "o", signatures="none", cache=tmp_path / "c", progress=False)
    a_file = tmp_path / "f"
    a_file.write_text("x")
    with pytest.raises(LoopwatchError, match=r"^cache .*f: is a file"):
        evaluate([CONFIG], [SCENARIO], 1, tmp_path / "o", cache=a_file, progress=False)


def test_cli_cache_option_none_and_its_refusal(tmp_path, capsys):
    from loopwatch.cli import main

    argv = ["evaluate", "--configs", str(CONFIG), "--scenarios", str(SCENARIO), "--seeds", "1"]
    assert main(argv + ["--out", str(tmp_path / "o"), "--signatures", "none", "--cache", str(tmp_path)]) == 2
    assert "--cache has no effect with --signatures none" in capsys.readouterr().err
    a_file = tmp_path / "f"
    a_file.write_text("x")
    assert main(argv + ["--out", str(tmp_path / "o"), "--cache", str(a_file)]) == 2
    assert "--cache" in capsys.readouterr().err


def test_memory_keeps_at_most_its_byte_budget_oldest_dropped_first(monkeypatch):
    from loopwatch.isolation import AlarmWindows

    learning_cache.clear_memory()
    monkeypatch.setattr(learning_cache, "MEMORY_BYTES", 3 * 8 * 10 * 2)  # three entries of 2 x (10,) float64
    w = AlarmWindows(np.ones((10, 1)), ("a",), ["f"] * 10, ["x"] * 10, [""] * 10, ["1"] * 10, np.ones((10, 1)))
    for k in "abcd":
        learning_cache.store(None, k * 64, [w])
    assert learning_cache.lookup(None, "a" * 64) is None  # the oldest, dropped
    assert all(learning_cache.lookup(None, k * 64) is not None for k in "bcd")
    learning_cache.clear_memory()


def test_cli_cache_folder_holds_the_engines_and_the_api_echoes_it(tmp_path, capsys):
    from loopwatch.cli import main

    folder = tmp_path / "shared"
    argv = ["evaluate", "--configs", str(CONFIG), "--scenarios", str(SCENARIO), "--seeds", "1", "--jobs", "1",
            "--out", str(tmp_path / "o"), "--cache", str(folder), "--learning-seeds", "2"]
    assert main(argv) == 0
    assert len(list(folder.rglob("*.npz"))) == 2
    assert not (tmp_path / "o" / learning_cache.DEFAULT_FOLDER).exists()
    capsys.readouterr()
    evaluate([CONFIG], [SCENARIO], 1, tmp_path / "p", jobs=1, progress=False, cache=False, learning_seeds=1)
    assert "--cache none" in (tmp_path / "p" / "summary.md").read_text()


def test_a_third_party_stage_is_in_the_key_by_its_source_and_loopwatch_s_own_are_not(tmp_path):
    """An engine learnt with one version of a plugin is not read back for another:
    the key holds the registry's stages from outside loopwatch by their source bytes."""
    import importlib.util
    import sys

    from loopwatch import learning_cache
    from loopwatch.registry import get_registry

    reg = get_registry(autoload=False)
    assert learning_cache.plugins_fingerprint(reg) == ""  # built-ins only: the keys of earlier caches hold

    def plugin(version: int):
        path = tmp_path / f"lw_cache_plugin_v{version}.py"
        path.write_text(
            "from loopwatch.stages import StageBase\n"
            "class Flat(StageBase):\n"
            "    stage_kind = 'indicator'\n"
            f"    stage_name = 'flat-cache-probe'\n"
            "    def __init__(self):\n"
            f"        self.version = {version}\n", encoding="utf-8")
        spec = importlib.util.spec_from_file_location(path.stem, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[path.stem] = module
        spec.loader.exec_module(module)
        return module.Flat

    one = learning_cache.plugins_fingerprint(reg.with_stages([plugin(1)], "test"))
    two = learning_cache.plugins_fingerprint(reg.with_stages([plugin(2)], "test"))
    assert one and two and one != two
    config = tmp_path / "c.toml"
    config.write_text("x = 1\n", encoding="utf-8")
    keys = {learning_cache.engine_key(config, {"a": 1}, 1000, 1.0, 0, r)
            for r in (None, reg, reg.with_stages([plugin(1)], "test"), reg.with_stages([plugin(2)], "test"))}
    assert len(keys) == 3  # None and the built-ins alone give the same key
