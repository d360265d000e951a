"""Behaviour pinned by golden files (tests/golden/README.md): the demo's records, coverage
and transition tests through ``loopwatch monitor``, the calibration's summary, a tiny
``cycles`` history and a tiny evaluation's metrics, compared with the files in data/
(same text, or floats within runs.RTOL / runs.ATOL). ``--update-golden`` rewrites them
and prints what changed."""

from __future__ import annotations

import pytest

import golden_runs as runs


@pytest.fixture(scope="module")
def produced(request, demo_data, paper_calibration, tmp_path_factory):
    """name -> a callable giving {golden file: text}, each run once per module."""
    cache: dict[str, dict[str, str]] = {}
    flights = [demo_data["paths"]["flight-healthy"], demo_data["paths"]["flight-leak"]]
    makers = {
        "monitor": lambda: runs.monitor_run(paper_calibration, flights, tmp_path_factory.mktemp("golden-monitor")),
        "calibration": lambda: runs.calibration_summary(paper_calibration),
        "cycles": lambda: runs.cycles_run(tmp_path_factory.mktemp("golden-cycles")),
        "evaluation": lambda: runs.evaluation_run(tmp_path_factory.mktemp("golden-evaluation")),
    }

    def get(name: str) -> dict[str, str]:
        if name not in cache:
            cache[name] = makers[name]()
        return cache[name]

    return get


@pytest.mark.parametrize("run", sorted(runs.RUNS))
def test_the_run_gives_the_golden_outputs(run, produced, request):
    update = request.config.getoption("--update-golden")
    failures = []
    for name, text in produced(run).items():
        actual = runs.read_text_table(text)
        path = runs.golden_path(name)
        diff = runs.compare(runs.read_golden(name), actual) if path.exists() else ["new golden file"]
        if update:
            runs.write_golden(name, text)
            request.config.stash.setdefault(runs.SUMMARY_KEY, []).append(
                (name, diff or ["identical"]))
        elif diff and not diff[0].startswith("(within tolerance"):
            failures.append(f"{name}: " + "; ".join(diff))
    assert not failures, ("outputs differ from tests/golden/data (if the change is intended, rerun with "
                          "--update-golden and commit the files):\n" + "\n".join(failures))


def test_compare_accepts_last_bit_noise_and_names_the_first_changed_cell():
    base = runs.read_text_table("name,value,alarm\na,0.1,False\nb,2.5,True\n")
    noisy = runs.read_text_table("name,value,alarm\na,0.10000000000000002,False\nb,2.5,True\n")
    changed = runs.read_text_table("name,value,alarm\na,0.1,False\nb,2.5000001,False\n")
    assert runs.compare(base, base) == []
    assert runs.compare(base, noisy)[0].startswith("(within tolerance: 1 cell(s)")
    assert runs.compare(base, changed) == ["column 'value': 1 cell(s) differ, first at row 1: '2.5' -> '2.5000001'",
                                           "column 'alarm': 1 cell(s) differ, first at row 1: 'True' -> 'False'"]
    assert runs.compare(base, base.drop(columns=["alarm"])) == ["columns differ: removed ['alarm'], added []"]
    assert runs.compare(base, base.iloc[:1]) == ["rows: 2 expected, 1 now"]


def test_compare_takes_a_cell_of_spaced_floats_number_by_number():
    """The cycles history's ``local`` cell (one chart's scores, spaced): last-bit noise in
    any of its numbers is within the tolerance, a changed number or count is not."""
    base = runs.read_text_table("engine,local\ne1,125.780635789401 0.0 33.71257637896094\n")
    noisy = runs.read_text_table("engine,local\ne1,125.78063578940102 0.0 33.71257637896091\n")
    moved = runs.read_text_table("engine,local\ne1,125.79 0.0 33.71257637896094\n")
    shorter = runs.read_text_table("engine,local\ne1,125.780635789401 0.0\n")
    words = runs.read_text_table("engine,local\ne1,a b c\n")
    assert runs.compare(base, noisy)[0].startswith("(within tolerance: 1 cell(s)")
    assert runs.compare(base, moved) == ["column 'local': 1 cell(s) differ, first at row 0: "
                                         "'125.780635789401 0.0 33.71257637896094' -> '125.79 0.0 33.71257637896094'"]
    assert runs.compare(base, shorter)[0].startswith("column 'local': 1 cell(s) differ")
    assert runs.compare(words, runs.read_text_table("engine,local\ne1,a b d\n"))[0].startswith("column 'local'")


def test_compare_looks_inside_json_cells_with_the_same_tolerance():
    """A history row's ``extra`` is a JSON object: its numbers get the plain cells'
    tolerance (BLAS threads move a CUSUM limit's last bits), its keys and flags none."""
    import pandas as pd

    def table(extra: str) -> pd.DataFrame:
        return pd.DataFrame({"extra": [extra]}, dtype=object)

    base = table('{"cusum_limit": 4.6194643741014705, "alarm": false}')
    assert runs.compare(base, table('{"cusum_limit": 4.619464374101458, "alarm": false}'))[0].startswith(
        "(within tolerance: 1 cell(s)")
    assert runs.compare(base, table('{"cusum_limit": 4.62, "alarm": false}'))[0].startswith("column 'extra'")
    assert runs.compare(base, table('{"cusum_limit": 4.6194643741014705, "alarm": true}'))[0].startswith(
        "column 'extra'")
    assert runs.compare(base, table('{"cusum": 4.6194643741014705, "alarm": false}'))[0].startswith("column 'extra'")
