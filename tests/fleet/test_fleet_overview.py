"""The fleet at a glance (issue 30, item 2): the engine x cycle heatmap, the alarms grouped
per engine, the reason in words for every stretch of windows that exceeded without a
window alarm, and the notebook display of a fleet run (``FleetResult._repr_html_``).

The Chromium tests render the tiny fleet's report (the reference run every report test
shares); the bundled fleet (specs/scenarios/fleet.toml, ~2-3 minutes to simulate and run)
runs only with ``LOOPWATCH_SLOW_TESTS=1`` (the ``bundled_fleet_run`` fixture)."""

from __future__ import annotations

import functools
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from headless_browser import needs_chromium, page_height, render, screenshot
from loopwatch.confirmation import AlarmConfirmation, ConfirmationCounter, disjoint_windows
from loopwatch.fleet_report import WindowConfirmation, unconfirmed_stretches

#: document height of the bundled fleet's report.html on main before issue 30 (a13b83d),
#: Chromium, 1280-px window (tests/headless_browser.page_height; specs/fleet.md, "Report")
MAIN_HEIGHT_1280 = 36_518


def records(decisions, window_s=30.0, hop_s=1.0, rule=None):
    """A records frame of windows every ``hop_s``: ``decisions`` are (regime or None for a
    skipped window, exceedance); the alarms are those of the confirmation counter."""
    counter = ConfirmationCounter(rule)
    rows = []
    for i, (regime, exceed) in enumerate(decisions):
        skipped = regime is None
        alarm = False if skipped else counter.decide(exceed, regime)
        rows.append({"t_start": i * hop_s, "t_end": i * hop_s + window_s - 0.05, "regime": regime or "",
                     "skipped": skipped, "score": np.nan if skipped else (200.0 if exceed else 1.0),
                     "threshold": np.nan if skipped else 10.0, "exceedance": bool(exceed) and not skipped,
                     "alarm": alarm})
    return pd.DataFrame(rows, columns=["t_start", "t_end", "regime", "skipped", "score", "threshold", "exceedance",
                                       "alarm"])


def confirmation(rule, window_s=30.0, hop_s=1.0, disjoint=False, evidence="none", settle=0.0):
    return WindowConfirmation(rule, window_s, hop_s, disjoint, evidence, settle)


# ------------------------------------------------------------------ the reasons, computed


def test_the_58_s_cruise_stretch_is_explained_by_the_disjoint_windows_it_holds():
    """The bundled fleet's case: 30 s windows every 1 s at 20 Hz, settle 30 s, 29 scored
    windows (58 s) all exceeding; disjoint-windows (31 of 60) needs two disjoint windows."""
    rule = disjoint_windows(600, 20)
    assert (rule.windows, rule.of) == (31, 60)
    frame = records([(None, False)] * 107 + [("cruise", True)] * 29 + [(None, False)] * 10, rule=rule)
    assert not frame["alarm"].any()
    [s] = unconfirmed_stretches(frame, confirmation(rule, disjoint=True, settle=30.0))
    assert (s["regime"], s["t0"], s["scored"], s["exceeding"], s["most"], s["disjoint"]) == ("cruise", 107.0, 29,
                                                                                            29, 29, 1)
    assert s["ratio"] == pytest.approx(20.0)
    text = s["text"]
    assert "cruise, t = 107-165 s: 29 of 29 scored window(s) exceeded the threshold (up to 20x)" in text
    assert "the 58 s of scored cruise windows (scoring starts 30 s into a plateau, monitor.settle) hold 1 " \
           "disjoint 30 s window;" in text
    assert "disjoint-windows: 31 exceeding among the last 60 scored windows of one regime" in text
    assert text.endswith("needs 2.")


def test_an_interrupted_stretch_names_the_count_s_of_n_compares():
    rule = AlarmConfirmation(3, 5)
    pattern = [True, False, False, True, False, False, True, False, False, True]  # at most 2 in any 5
    frame = records([("climb", e) for e in pattern], window_s=10.0, rule=rule)
    [s] = unconfirmed_stretches(frame, confirmation(rule, window_s=10.0, evidence="fisher"))
    assert (s["most"], s["exceeding"], s["scored"]) == (2, 4, 10)
    assert "confirmation (3 of 5 scored windows of one regime) needs 3 exceedances among 5 consecutive scored " \
           "windows; this 19 s stretch had at most 2 among any 5 consecutive." in s["text"]
    assert "monitor.evidence = \"fisher\"" in s["text"]


def test_without_a_calibration_the_stretch_is_described_and_the_rule_said_unknown():
    frame = records([("cruise", True)] * 3, rule=AlarmConfirmation(5, 5))
    [s] = unconfirmed_stretches(frame, None)
    assert "3 of 3 scored window(s) exceeded" in s["text"] and "not known here" in s["text"]


decision = st.one_of(st.none(), st.sampled_from(["cruise", "climb"])).flatmap(
    lambda r: st.tuples(st.just(r), st.booleans()))


@settings(max_examples=200, deadline=None)
@given(st.lists(decision, max_size=60), st.integers(1, 6).flatmap(lambda n: st.tuples(st.integers(1, n),
                                                                                      st.just(n))))
def test_the_unconfirmed_stretches_are_exactly_those_the_confirmation_counter_left_without_alarm(decisions, sn):
    """Against ``ConfirmationCounter`` (the monitor's own rule): a stretch (consecutive scored
    windows of one regime, skipped windows ignored) is reported iff it holds an exceedance
    and no alarm, and its ``most`` (brute force here) is below s."""
    rule = AlarmConfirmation(*sn)
    frame = records(decisions, rule=rule)
    scored = frame[~frame["skipped"]]
    expected = []
    i = 0
    rows = list(scored.itertuples())
    while i < len(rows):
        j = i
        while j + 1 < len(rows) and rows[j + 1].regime == rows[i].regime:
            j += 1
        flags = [r.exceedance for r in rows[i:j + 1]]
        if any(flags) and not any(r.alarm for r in rows[i:j + 1]):
            most = max(sum(flags[max(0, k - rule.of + 1):k + 1]) for k in range(len(flags)))
            expected.append((rows[i].t_start, j - i + 1, sum(flags), most))
        i = j + 1
    got = unconfirmed_stretches(frame, confirmation(rule))
    assert [(s["t0"], s["scored"], s["exceeding"], s["most"]) for s in got] == expected
    assert all(s["most"] < rule.windows for s in got)


# ------------------------------------------------------------------ the heatmap and the notebook display


def alarm_cells(markup: str) -> set[tuple[str, int]]:
    return {(e, int(c)) for e, c in re.findall(r'<rect class="cell alarm" data-engine="([^"]+)" data-cycle="(\d+)"',
                                               markup)}


def report_alarms(history: Path) -> dict[str, list[tuple[str, int]]]:
    """Every alarm the report must hold: engine -> (flight, cycle), from the history."""
    from loopwatch.fleet_overview import is_alarm
    from loopwatch.history import HistoryStore

    with HistoryStore(history) as store:
        return {e: [(r.flight, r.cycle) for r in store.flights(e) if is_alarm(r)] for e in store.engines()}


def test_the_heatmap_marks_the_alarms_of_the_history_and_sorts_engines_by_first_alarm(reference_run):
    result, out = reference_run
    view = result.overview
    alarms = report_alarms(out / "history.sqlite")
    assert alarms["E1"] == [] and len(alarms["E2"]) >= 1
    assert [r["engine"] for r in view.heatmap["rows"]] == ["E2", "E1"]  # E2 alarms, so first
    assert view.alarming == ["E2"]
    marked = {(r["engine"], c["cycle"]) for r in view.heatmap["rows"] for c in r["cells"] if c["alarm"]}
    assert marked == {("E2", c) for _, c in alarms["E2"]}
    cells = [c for r in view.heatmap["rows"] for c in r["cells"]]
    assert len(cells) == 24 and all(re.fullmatch(r"#[0-9a-f]{6}", c["fill"]) for c in cells)


def test_the_fleet_result_displays_in_a_notebook_as_valid_html(reference_run):
    import html5lib

    result, out = reference_run
    fragment = result._repr_html_()
    parser = html5lib.HTMLParser(strict=True)
    parser.parseFragment(fragment)  # strict: any parse error raises
    assert parser.errors == []
    assert "<script" not in fragment  # a notebook may not run it: the table is markup
    assert re.findall(r'<tr class="engine-row[^"]*" data-engine="([^"]+)">', fragment) == ["E1", "E2"]
    assert alarm_cells(fragment) == {("E2", c) for _, c in report_alarms(out / "history.sqlite")["E2"]}
    assert "24 of 24 flight(s) run" in fragment and "trend alarm" in fragment


def test_a_fleet_result_without_an_overview_still_displays_as_valid_html():
    import html5lib

    from loopwatch.fleet_run import FleetResult

    result = FleetResult(total=0, skipped=0, done=0, failures=[{"engine": "E<1>", "flight": "f", "file": "x",
                                                                "stage": "inputs", "error": "bad & <b>"}],
                         scoring={}, files={}, executor="in-process", elapsed_s=0.0)
    fragment = result._repr_html_()
    html5lib.HTMLParser(strict=True).parseFragment(fragment)
    assert "E&lt;1&gt;" in fragment and "bad &amp; &lt;b&gt;" in fragment


# ------------------------------------------------------------------ in the browser


def check_report_in_chromium(page: Path, history: Path, tmp_path: Path, name: str) -> tuple[int, int]:
    """The report's heatmap marks exactly the history's alarms, every alarm is in the DOM
    (the first of each engine as a section, the later ones as rows of its folded table),
    no console line; a screenshot for a person; returns (height, height with all open)."""
    alarms = report_alarms(history)
    dom, console = render(page, tmp_path / "profile")
    assert console == []
    assert alarm_cells(dom) == {(e, c) for e, flights in alarms.items() for _, c in flights}
    assert dom.index('class="chart heatmap"') < dom.index('id="engines"')  # the picture first
    from loopwatch.fleet_overview import alarm_id

    for engine, flights in alarms.items():
        if not flights:
            continue
        first, *later = flights
        assert f'<section id="{alarm_id(engine, first[0])}" class="alarm-section">' in dom
        for flight, _ in later:
            assert f'<tr id="{alarm_id(engine, flight)}" class="later-alarm">' in dom
        if later:
            group = dom[dom.index(f'id="{alarm_id(engine, first[0])}"'):]
            assert re.search(r'<details class="later-alarms"><summary>', group[:group.find("</section>")])
    closed, opened, _, console = page_height(page, tmp_path / "profile")
    assert console == [] and opened >= closed
    png = screenshot(page, tmp_path / f"{name}.png", tmp_path / "profile", height=min(closed, 6000))
    print(f"{name}: document height {closed} px (all folded sections open: {opened} px); screenshot {png}")
    return closed, opened


@needs_chromium
def test_the_tiny_fleet_report_shows_the_heatmap_first_and_folds_the_later_alarms(reference_run, tmp_path):
    result, out = reference_run
    closed, opened = check_report_in_chromium(out / "report.html", out / "history.sqlite", tmp_path, "tiny-fleet")
    assert closed < opened  # the later alarms and the in-control engine's charts are folded


@pytest.mark.slow
@needs_chromium
def test_the_bundled_fleet_report_marks_the_four_degrading_engines_and_is_half_as_long(bundled_fleet_run, tmp_path):
    result, out = bundled_fleet_run
    alarms = report_alarms(out / "history.sqlite")
    alarmed = {e for e, flights in alarms.items() if flights}
    assert alarmed == {"E17", "E18", "E19", "E20"}  # the degrading engines, and no other alarm cell
    assert result.overview.alarming == ["E17", "E18", "E19", "E20"]
    closed, opened = check_report_in_chromium(out / "report.html", out / "history.sqlite", tmp_path, "bundled-fleet")
    assert closed <= MAIN_HEIGHT_1280 / 2, (closed, MAIN_HEIGHT_1280)
    page = (out / "report.html").read_text()
    assert "hold 1 disjoint 30 s window; confirmation (disjoint-windows: 31 exceeding among the last 60" in page


def test_later_alarms_are_one_folded_row_each_and_the_heatmap_marks_them_all(reference_run, tmp_path):
    """The reference run's history with E2's last three flights in per-flight alarm: its
    first alarm is the section, the two others rows of its folded table, three alarm cells."""
    import dataclasses

    from headless_browser import ParsedPage
    from loopwatch.fleet_overview import alarm_id
    from loopwatch.fleet_report import fleet_report_html
    from loopwatch.history import HistoryStore

    result, out = reference_run
    with HistoryStore(out / "history.sqlite") as ref, HistoryStore(tmp_path / "history.sqlite") as store:
        for engine in ("E1", "E2"):
            rows = ref.flights(engine)
            if engine == "E2":
                rows = [dataclasses.replace(r, alarm=True) if r.cycle >= 10 else r for r in rows]
            store.put_many(rows)
        later = [r.flight for r in store.flights("E2") if r.cycle >= 10]
        page = fleet_report_html(out, store, ["E1", "E2"], result.scoring, [], baseline=9, trend_chart="ewma",
                                 executor="in-process", history=tmp_path / "history.sqlite")
    assert alarm_cells(page) == {("E2", 10), ("E2", 11), ("E2", 12)}
    m = ParsedPage(page)
    assert m.attributes("section", "id").count(alarm_id("E2", later[0])) == 1
    rows = [a["id"] for t, a in m.tags if t == "tr" and a.get("class") == "later-alarm"]
    assert rows == [alarm_id("E2", f) for f in later[1:]]
    folded = page[page.index('<details class="later-alarms">'):]
    folded = folded[:folded.index("</details>")]
    assert all(f'id="{alarm_id("E2", f)}"' in folded for f in later[1:])
    assert "2 later alarm(s) of engine E2" in m.text


def test_the_heatmap_of_a_large_fleet_keeps_the_latest_cycles_and_says_what_it_left_out(monkeypatch):
    from types import SimpleNamespace

    from loopwatch import fleet_overview as fo

    monkeypatch.setattr(fo, "MAX_HEATMAP_CELLS", 100)
    monkeypatch.setattr(fo, "MAX_HEATMAP_ENGINES", 3)

    def flight(c, alarm=False):
        return SimpleNamespace(cycle=c, flight=f"c{c}", alarm=alarm, score=1.0,
                               extra={"baseline": c <= 5, "ewma": 2.0 * c, "ewma_limit": 10.0, "trend_alarm": alarm})

    flights = {f"E{i}": [flight(c, alarm=(i == 2 and c >= 70)) for c in range(1, 81)] for i in range(1, 6)}
    layout = fo.heatmap_layout(["E2", "E1", "E3", "E4", "E5"], flights, {e: True for e in flights}, "ewma")
    assert [r["engine"] for r in layout["rows"]] == ["E2", "E1", "E3"] and layout["engines_left_out"] == 2
    assert (layout["first_cycle"], layout["last_cycle"], layout["cycles_left_out"]) == (48, 80, 47)  # 100 // 3 = 33
    assert {c["cycle"] for r in layout["rows"] for c in r["cells"] if c["alarm"]} == set(range(70, 81))
    # the colour is the statistic over its limit on viridis: 0.1x and below its first colour, 100x and above its last
    assert fo.ratio_colour(-5.0) == fo.VIRIDIS[0] and fo.ratio_colour(9.0) == fo.VIRIDIS[-1]


def test_the_engine_table_shows_each_engines_limit_model_check_and_the_run_names_doubtful_ones(
        reference_run, tiny_fleet, tmp_path, monkeypatch, capsys):
    # Each scored engine's row holds its baseline's model-check p-value (specs/cycles.md),
    # the value stored with its scores; the run's summary names the engines below the level
    # (here the level raised to 1.01, so every scored engine is named).
    result, out = reference_run
    for row in result.overview.rows:
        stored = result.scoring[row["engine"]].correction.model_p
        assert row["model_check"] == pytest.approx(stored) and 0 < stored <= 1
    import loopwatch.estimation_error as ee
    from loopwatch.fleet_run import run_fleet
    from loopwatch.registry import get_registry

    monkeypatch.setattr(ee, "MODEL_ALPHA", 1.01)
    monkeypatch.setattr(ee, "SUGGEST_MIN_ENGINES", 2)  # the pooled test of the baselines, on this fleet's two
    monkeypatch.setattr(ee, "tail_nulls", functools.partial(ee.tail_nulls, pseudo_baselines=50))  # a test's cost
    run_fleet(tiny_fleet["flights"], tmp_path / "out", calibration=tiny_fleet["calibration"], baseline=9,
              progress=False, registry=get_registry(autoload=False), report=False)
    said = capsys.readouterr().out
    assert "limits' model check: the baseline flights of E1 (p " in said and "E2 (p " in said
    assert "limits' in-control law: the 2 engines' baselines against Gaussian ones" in said
