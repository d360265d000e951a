"""One default isolator for ``evaluate`` and ``loopwatch signatures``, and learning engines
computed once per run and shared by its jobs (issue 29, item 3; specs/isolation.md, "The
default isolator"; specs/evaluation.md, "The learning engines' cache")."""

from __future__ import annotations

import inspect
import json

import pandas as pd
import pytest

from loopwatch import evaluation_jobs
from loopwatch.evaluation import evaluate
from test_evaluation_isolation import CONFIG, SCENARIO

ISOLATION = ["config", "scenario", "seed", "fault", "isolation", "isolation_confidence", "isolation_correct",
             "isolation_majority", "isolation_top", "isolation_expected", "isolation_match"]


def test_evaluate_and_signatures_resolve_the_same_default_isolator():
    """The CLI's --isolator default (None), the API's and plan_jobs' all resolve to
    isolation.DEFAULT_ISOLATOR, and ``loopwatch signatures`` / ``learn_signatures`` build
    that same table (same plugin, same parameters)."""
    import loopwatch.api as api
    import loopwatch.evaluation as ev
    from loopwatch.cli import build_parser
    from loopwatch.isolation import DEFAULT_ISOLATOR, default_isolator_table
    from loopwatch.registry import get_registry
    from loopwatch.stages import get_params

    assert ev.DEFAULT_ISOLATOR == evaluation_jobs.DEFAULT_ISOLATOR == DEFAULT_ISOLATOR
    assert evaluation_jobs.check_isolator_option(None) == DEFAULT_ISOLATOR
    assert evaluation_jobs.EvaluateOptions().isolator == DEFAULT_ISOLATOR
    assert evaluation_jobs.EvaluateOptions().learning_seeds == ev.SIGNATURE_LEARNING_SEEDS
    assert inspect.signature(api.evaluate).parameters["learning_seeds"].default == ev.SIGNATURE_LEARNING_SEEDS
    (spec,) = evaluation_jobs.plan_jobs([CONFIG], [SCENARIO], 1)
    assert spec.isolator == DEFAULT_ISOLATOR and spec.learning_seeds == ev.SIGNATURE_LEARNING_SEEDS
    parser = build_parser()
    for argv in (["evaluate", "--configs", "c", "--scenarios", "s", "--out", "o"],
                 ["signatures", "--calibration", "c", "--scenario", "s", "--out", "o"]):
        args = parser.parse_args(argv)
        assert args.isolator is None and args.learning_seeds is None  # resolved to the module defaults
    reg = get_registry()
    from_evaluate = reg.create("isolator", evaluation_jobs.isolator_table(spec.isolator), "evaluate")
    from_signatures = reg.create("isolator", default_isolator_table(), "signatures")
    assert from_evaluate.stage_name == from_signatures.stage_name == "gaussian-discriminant"
    assert get_params(from_evaluate) == get_params(from_signatures)
    assert (from_evaluate.evidence, from_evaluate.learn_on) == ("indicators", "first-alarm")


def _learning_calls(monkeypatch, jobs):
    """Record what the run's executor is asked to run: (function name, number of items)."""
    import loopwatch.executors as executors

    real = executors.make_executor
    calls = []

    class Recording:
        def __init__(self, inner):
            self.inner = inner

        def __enter__(self):
            self.inner.__enter__()
            self.name = self.inner.name
            return self

        def __exit__(self, *exc):
            return self.inner.__exit__(*exc)

        def run(self, fn, items):
            calls.append((fn.__name__, len(items)))
            return self.inner.run(fn, items)

    monkeypatch.setattr(executors, "make_executor", lambda j, s: Recording(real(jobs, s)))
    return calls


def test_a_run_computes_each_learning_engine_once_for_all_its_jobs(tmp_path, monkeypatch):
    """3 test seeds, 2 learning engines: 2 engines computed (not 3 x 2), one learning task
    per engine on the executor before the jobs, the same isolator for every job, and the
    same isolation as when each job learns by itself (the pre-issue-29 path, kept for a
    job run alone)."""
    from loopwatch import learning_cache

    learning_cache.clear_memory()
    calls = _learning_calls(monkeypatch, 1)
    before = evaluation_jobs.ENGINE_COMPUTATIONS["count"]
    shared = evaluate([CONFIG], [SCENARIO], 3, tmp_path / "shared", jobs=1, progress=False, learning_seeds=2,
                      cache=False)
    assert evaluation_jobs.ENGINE_COMPUTATIONS["count"] - before == 2
    assert calls == [("run_learning_task", 2), ("run_job", 3)]
    notes = {j["isolation"] for j in shared.jobs}
    assert len(notes) == 1 and next(iter(notes)).startswith("auto: gaussian-discriminant learnt on seeds 1000, 2000 (")
    m = shared.metrics
    assert m.loc[m["fault"] != "none", "signatures_cpu_s"].gt(0).all()  # each job's share of the learning
    # each job learning by itself (run_job without JobSpec.learnt): the same answers, bit for bit
    specs = evaluation_jobs.plan_jobs([CONFIG], [SCENARIO], 3, evaluation_jobs.EvaluateOptions(learning_seeds=2))
    alone = [evaluation_jobs.run_job(s) for s in specs]
    assert {j["isolation"] for j in alone} == notes
    from loopwatch.evaluation import metrics_frame

    frame = metrics_frame(r for j in alone for r in j["rows"])
    pd.testing.assert_frame_equal(frame[ISOLATION].reset_index(drop=True), m[ISOLATION].reset_index(drop=True),
                                  check_exact=True)


def test_process_pool_workers_share_the_learning_engines(tmp_path, monkeypatch):
    """On 2 workers: the engines are the executor's tasks (2, computed in the workers, none
    in this process), the jobs get the one fitted isolator, and the metrics are the
    in-process run's."""
    calls = _learning_calls(monkeypatch, 2)
    before = evaluation_jobs.ENGINE_COMPUTATIONS["count"]
    pool = evaluate([CONFIG], [SCENARIO], 3, tmp_path / "pool", jobs=2, progress=False, learning_seeds=2,
                    cache=tmp_path / "cache")
    assert pool.executor.startswith("process pool")
    assert calls == [("run_learning_task", 2), ("run_job", 3)]
    assert evaluation_jobs.ENGINE_COMPUTATIONS["count"] == before  # all of it in the workers
    assert len(list((tmp_path / "cache").rglob("*.npz"))) == 2
    monkeypatch.undo()
    one = evaluate([CONFIG], [SCENARIO], 3, tmp_path / "one", jobs=1, progress=False, learning_seeds=2, cache=False)
    pd.testing.assert_frame_equal(pool.metrics[ISOLATION], one.metrics[ISOLATION], check_exact=True)


def test_shared_isolators_give_each_job_its_share_of_the_learning_and_skip_failed_engines():
    """A failed learning task (missing from the results): its (config, scenario)'s jobs are
    left to learn by themselves (``learnt`` empty), which reports the failure as before."""
    specs = evaluation_jobs.plan_jobs([CONFIG], [SCENARIO], 2, evaluation_jobs.EvaluateOptions(learning_seeds=2))
    tasks = evaluation_jobs.learning_tasks(specs)
    assert [t.seed for t in tasks] == [1000, 2000]
    assert evaluation_jobs.shared_isolators(specs, tasks, {0: ([], 1.0)}) == specs  # task 1 failed
    done = {i: (evaluation_jobs.run_learning_task(t)[0], 3.0) for i, t in enumerate(tasks)}
    out = evaluation_jobs.shared_isolators(specs, tasks, done)
    learnt = [json.loads(s.learnt) for s in out]
    assert learnt[0] == learnt[1] and learnt[0]["signatures"]["isolator"] == "gaussian-discriminant"
    assert learnt[0]["cpu_s"] == pytest.approx(3.0, abs=0.5)  # (3 + 3 + the fit) / 2 jobs
    assert evaluation_jobs.learning_tasks(out) == []  # nothing left to learn


def test_signatures_default_is_evaluate_s_isolator_on_the_same_learning_engines(tmp_path, capsys):
    """``loopwatch signatures`` without --isolator learns evaluate's default isolator on the
    same engines (seeds 1000, 2000, each calibrated on its own ground test): the same
    learnt values as the isolator evaluate hands its jobs."""
    from loopwatch.calibration import calibrate, save_calibration
    from loopwatch.cli import main
    from loopwatch.config import load_config
    from loopwatch.isolation import DEFAULT_ISOLATOR, default_isolator_table
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario
    from loopwatch.evaluation_jobs import scenario_recordings

    cfg, reg = load_config(CONFIG), get_registry()
    ground = [r for r, t in scenario_recordings(read_scenario(SCENARIO), 0, reg, cfg.signals)
              if t["kind"] == "ground-test"]
    cal = tmp_path / "c.lwcal"
    save_calibration(calibrate(cfg, ground, reg), cal)
    out = tmp_path / "sig.json"
    assert main(["signatures", "--calibration", str(cal), "--scenario", str(SCENARIO), "--out", str(out),
                 "--learning-seeds", "2"]) == 0
    printed = capsys.readouterr().out
    assert "gaussian-discriminant; 2 engine(s), seeds 1000 .. 2000" in printed
    doc = json.loads(out.read_text())
    table = default_isolator_table()
    assert doc["isolator"] == table.pop("use") and all(doc["params"][k] == v for k, v in table.items())
    specs = evaluation_jobs.plan_jobs([CONFIG], [SCENARIO], 1, evaluation_jobs.EvaluateOptions(learning_seeds=2))
    tasks = evaluation_jobs.learning_tasks(specs)
    done = {i: evaluation_jobs.run_learning_task(t) for i, t in enumerate(tasks)}
    (spec,) = evaluation_jobs.shared_isolators(specs, tasks, done)
    assert spec.isolator == DEFAULT_ISOLATOR
    assert json.loads(spec.learnt)["signatures"]["learnt"] == doc["learnt"]
    # the options of the other mode are refused, naming both
    assert main(["signatures", "--calibration", str(cal), "--scenario", str(SCENARIO), "--out", str(out),
                 "--span", "30"]) == 2
    assert "--span has no effect without --on-calibration" in capsys.readouterr().err
    assert main(["signatures", "--calibration", str(cal), "--scenario", str(SCENARIO), "--out", str(out),
                 "--on-calibration", "--learning-seeds", "3"]) == 2
    assert "--learning-seeds has no effect with --on-calibration" in capsys.readouterr().err
