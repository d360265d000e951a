"""Plugins reach every path (issue 27, item 4): a stage class that is neither built in nor
installed, handed to ``plugins=``, is used by name through a config in calibration,
monitoring, a saved and loaded calibration, ``lw.evaluate`` and ``lw.fleet``, also on a
process pool, whose workers rebuild the registry the run was validated with from the
classes the jobs carry (``StageRegistry.__reduce__``)."""

from __future__ import annotations

import pickle
from pathlib import Path

import pytest

import loopwatch as lw
from loopwatch.errors import LoopwatchError, PluginError
from loopwatch.registry import StageRegistry, get_registry, registry_from
from shared_paths import REPO
from third_party_stages import ResidualVarianceRatio

TINY_CONFIG = REPO / "tests" / "evaluation" / "tiny-config.toml"
TINY_SCENARIO = REPO / "tests" / "evaluation" / "tiny-scenario.toml"
TINY_FLEET = REPO / "tests" / "fleet" / "tiny-fleet.toml"
INDICATORS = 'indicators = [{ use = "loss-ratio" }, { use = "spectral-energy" }]'
COLUMN = "tp_log_variance_ratio"


@pytest.fixture(scope="module")
def config_file(tmp_path_factory) -> Path:
    """The evaluation tests' tiny pipeline with the third-party indicator added by name."""
    text = TINY_CONFIG.read_text()
    assert INDICATORS in text
    path = tmp_path_factory.mktemp("plugin-config") / "tiny-plugin.toml"
    path.write_text(text.replace(INDICATORS, INDICATORS[:-1] + ', { use = "tp-variance-ratio" }]'))
    return path


@pytest.fixture(scope="module")
def tiny(config_file):
    """(fitted pipeline, the tiny scenario's recordings) calibrated with the plugin."""
    data = lw.simulate(TINY_SCENARIO, seed=0)
    fitted = lw.Pipeline.from_toml(config_file, plugins=[ResidualVarianceRatio]).calibrate({"ground": data["ground"]})
    return fitted, data


def test_a_config_naming_an_unregistered_stage_is_refused_without_plugins_and_built_with_them(config_file):
    with pytest.raises(LoopwatchError, match="unknown indicator 'tp-variance-ratio'"):
        lw.Pipeline.from_toml(config_file)
    pipeline = lw.Pipeline.from_toml(config_file, plugins=[ResidualVarianceRatio])
    assert any(spec.get("use") == "tp-variance-ratio" for spec in pipeline.config.indicators)
    # the bundled name resolves with plugins too (issue 27's acceptance line)
    assert lw.Pipeline.from_toml("paper", plugins=[ResidualVarianceRatio]).config.source.endswith("paper.toml")
    # a registry is accepted as it is; Pipeline(config, plugins=) builds the stages against it
    registry = get_registry().with_stage(ResidualVarianceRatio, "test")
    assert lw.Pipeline.from_dict(pipeline.config.raw, plugins=registry)._registry is registry
    assert lw.Pipeline(pipeline.config, plugins=registry)._registry is registry
    with pytest.raises(LoopwatchError, match="unknown indicator 'tp-variance-ratio'"):
        lw.Pipeline(pipeline.config, plugins=get_registry())


def test_fit_monitor_save_and_load_use_the_plugin(tiny, tmp_path):
    fitted, data = tiny
    records = fitted.monitor({"flight-leak": data["flight-leak"]})
    assert COLUMN in records.columns and records.loc[~records["skipped"], COLUMN].notna().all()
    path = fitted.save(tmp_path / "plugin.lwcal")
    with pytest.raises(LoopwatchError, match="tp-variance-ratio"):
        lw.FittedPipeline.load(path)  # the calibration names a stage the registered plugins lack
    again = lw.FittedPipeline.load(path, plugins=[ResidualVarianceRatio]).monitor({"flight-leak": data["flight-leak"]})
    assert again.equals(records)


def test_evaluate_runs_the_plugin_on_a_process_pool_as_in_process(config_file, tmp_path):
    kw = dict(seeds=1, signatures="none", progress=False, plugins=[ResidualVarianceRatio])
    here = lw.evaluate(config_file, TINY_SCENARIO, out=tmp_path / "one", jobs=1, **kw)
    pool = lw.evaluate(config_file, TINY_SCENARIO, out=tmp_path / "pool", jobs=2, **kw)
    assert not here.failures and not pool.failures, [j["error"] for j in here.failures + pool.failures]
    assert pool.executor.startswith("process pool")
    from loopwatch.evaluation import TIMING_COLUMNS

    assert pool.metrics.drop(columns=list(TIMING_COLUMNS)).equals(here.metrics.drop(columns=list(TIMING_COLUMNS)))
    # without plugins= the jobs cannot build the config's indicator: each job fails, naming it
    bare = lw.evaluate(config_file, TINY_SCENARIO, out=tmp_path / "bare", jobs=1, seeds=1, signatures="none",
                       progress=False)
    assert bare.failures and all("tp-variance-ratio" in j["error"] for j in bare.failures)


def test_evaluate_runs_the_plugin_on_a_dask_local_cluster(config_file, tmp_path):
    pytest.importorskip("distributed", reason="distributed not installed: pip install 'loopwatch[dask]'")
    result = lw.evaluate(config_file, TINY_SCENARIO, 1, tmp_path / "dask", jobs=1, scheduler="local",
                         signatures="none", progress=False, plugins=[ResidualVarianceRatio])
    assert result.executor.startswith("dask LocalCluster")
    assert not result.failures, [j["error"] for j in result.failures]


def test_fleet_workers_load_the_calibration_with_the_runs_registry(config_file, tmp_path):
    from loopwatch.scenario import read_scenario, simulate_scenario, write_recordings

    recs = simulate_scenario(read_scenario(TINY_FLEET), 0, get_registry(autoload=False))
    write_recordings([r for r in recs if r.truth["kind"] == "flight"], tmp_path / "flights", fmt="parquet")
    ground = {r.name: r.data for r in recs if r.truth["kind"] == "ground-test"}
    fitted = lw.Pipeline.from_toml(config_file, plugins=[ResidualVarianceRatio]).calibrate(ground)
    cal = fitted.save(tmp_path / "type1.lwcal")
    with pytest.raises(LoopwatchError, match="tp-variance-ratio"):  # validated with the registered plugins only
        lw.fleet(tmp_path / "flights", tmp_path / "bare", calibration=cal, jobs=1, progress=False, quiet=True)
    # baseline 10: the scorer of 7 indicators needs 9 leave-one-out flights
    result = lw.fleet(tmp_path / "flights", tmp_path / "out", calibration=cal, jobs=2, baseline=10, progress=False,
                      quiet=True, plugins=[ResidualVarianceRatio])
    assert result.executor.startswith("process pool")
    assert not result.failures, result.failures
    assert result.done == result.total == 24
    assert all(s is not None for s in result.scoring.values())  # score_engine ran on the workers too
    import pandas as pd

    records = pd.read_parquet(tmp_path / "out" / "records")
    assert COLUMN in records.columns and records.loc[~records["skipped"], COLUMN].notna().all()


def test_a_class_a_worker_cannot_import_is_refused_naming_it_unless_in_process(tiny, tmp_path):
    class LocalRatio(ResidualVarianceRatio):
        """A class defined in a function: a worker cannot import it by name."""

        stage_name = "tp-local-ratio"

    registry = registry_from([LocalRatio])
    assert [i.cls for i in registry.unshippable()] == [LocalRatio]
    assert registry_from([ResidualVarianceRatio]).unshippable() == []
    with pytest.raises(PluginError, match=r"^plugins: indicator 'tp-local-ratio' \(.*LocalRatio\) is defined "
                                          r"inside a function.*jobs=1"):
        lw.evaluate(TINY_CONFIG, TINY_SCENARIO, 1, tmp_path / "e", jobs=2, signatures="none", progress=False,
                    plugins=[LocalRatio])
    assert not (tmp_path / "e").exists()
    fitted, _ = tiny
    with pytest.raises(PluginError, match=r"^plugins: indicator 'tp-local-ratio'"):
        lw.fleet(tmp_path / "flights", tmp_path / "f", calibration=fitted.save(tmp_path / "c.lwcal"), jobs=2,
                 progress=False, plugins=[LocalRatio])


def test_a_registry_pickles_as_its_stage_classes_and_rebuilds_once_per_process():
    registry = registry_from([ResidualVarianceRatio])
    back = pickle.loads(pickle.dumps(registry))
    assert isinstance(back, StageRegistry) and back.pm is None
    assert back.get("indicator", "tp-variance-ratio").cls is ResidualVarianceRatio
    assert [i.name for i in back.infos()] == [i.name for i in registry.infos()]
    assert pickle.loads(pickle.dumps(registry)) is back  # the same stages: the same rebuilt registry
    assert back.create("indicator", {"use": "tp-variance-ratio", "floor": 1e-9}).floor == 1e-9


@pytest.mark.parametrize("bad, message", [
    ("tp-variance-ratio", r"^plugins: got str; expected a list of stage classes"),
    ([ResidualVarianceRatio()], r"^plugins\[0\]: got ResidualVarianceRatio; expected a stage class \(give the class"),
    ([int], r"^plugins\[0\]: int has stage_kind None"),
])
def test_a_bad_plugins_argument_is_a_plugin_error_naming_it(bad, message):
    with pytest.raises(PluginError, match=message):
        registry_from(bad)
