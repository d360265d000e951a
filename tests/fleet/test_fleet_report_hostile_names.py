"""Names anyone in a fleet can choose reach the fleet report as text, never as markup
(issue 28, classes 1-2): engine and flight names, file names, signal names (an input
column shown in the "largest local score" cell), failure messages.

The engine and flight names are put in a history store directly (the reference run's
rows under hostile names), not through the fleet's input folders: the report must be
safe whatever name a present or future input rule lets through. The signal name goes
the whole way (a column of the recordings, an input of the config, an
``operating-level`` indicator of it, a fleet run). html.parser checks the page's markup;
headless Chromium checks that no injected script runs and that every engine row is drawn.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from urllib.parse import unquote

import pandas as pd
import pytest

from fleet_helpers import CONFIG, fleet_run
from headless_browser import ParsedPage, needs_chromium, render

IMG = "<img src=x onerror=document.title='XSS2'>"
COMMENT = "<!--<script>"
QUOTES = "\"'><svg onload=document.title='XSS3'>"
SCRIPT = "</script><script>document.title='XSS4'</script>"
ESCAPED = "&lt;b&gt; &amp; \u2028 javascript:document.title='XSS5'"  # shown as typed, not decoded
ENGINES = (COMMENT, QUOTES, SCRIPT, IMG)  # the reference run's E1, E2, E1, E2 under these names
SIGNALS = (SCRIPT, IMG, COMMENT, QUOTES)  # appended to each engine's local-score and flight names
PAGE_TAGS = {"html", "head", "meta", "title", "style", "body", "h1", "h2", "h3", "p", "code", "table", "thead",
             "tbody", "tr", "th", "td", "script", "section", "a", "small", "br", "svg", "text", "rect", "polyline",
             "circle", "details", "summary", "div", "g", "ul", "li"}


def hostile_report(reference_run, folder: Path, max_sections: int | None = None, monkeypatch=None) -> Path:
    """The report of the reference run's history with every engine, flight, file and
    local-score name hostile (module docstring), and one failure naming them."""
    from loopwatch import fleet_report
    from loopwatch.history import HistoryStore

    result, out = reference_run
    folder.mkdir(parents=True, exist_ok=True)
    scoring = {}
    with HistoryStore(out / "history.sqlite") as ref, HistoryStore(folder / "history.sqlite") as store:
        for i, (engine, source) in enumerate(zip(ENGINES, ("E1", "E2", "E1", "E2"))):
            scoring[engine] = result.scoring[source]
            rows = []
            for j, r in enumerate(ref.flights(source)):
                extra = dict(r.extra, source=f"/fleet/{QUOTES}/{ESCAPED}.parquet")
                if r.extra.get("records"):
                    frame = pd.read_parquet(out / r.extra["records"])
                    frame = frame.rename(columns={c: f"{c[:-1]} {SIGNALS[i]}]" for c in frame.columns
                                                  if c.startswith("local[")})
                    frame["regime"] = frame["regime"].astype(str) + ESCAPED
                    extra["records"] = f"records/{i}/{j}.parquet"
                    (folder / "records" / str(i)).mkdir(parents=True, exist_ok=True)
                    frame.to_parquet(folder / extra["records"])
                rows.append(dataclasses.replace(r, engine=engine, flight=f"{r.flight} {SIGNALS[i]}", extra=extra))
            store.put_many(rows)
        failures = [{"engine": SCRIPT, "flight": IMG, "file": f"/fleet/{COMMENT}/{QUOTES}.csv", "stage": "reading",
                     "error": f"DataError: column {ESCAPED} {SCRIPT}"}]
        if max_sections is not None:
            monkeypatch.setattr(fleet_report, "MAX_ALARM_SECTIONS", max_sections)
        page = fleet_report.fleet_report_html(folder, store, list(ENGINES), scoring, failures, baseline=9,
                                              trend_chart="ewma", executor=f"in-process {ESCAPED}",
                                              history=folder / f"{COMMENT}.sqlite")
    path = folder / "report.html"
    path.write_text(page, encoding="utf-8")
    return path


def check_names_are_text(page: str, *, drawn: bool, in_order: bool = True) -> ParsedPage:
    """Only the report's own elements and attributes; every hostile name in a text node
    as typed; every link to an anchor of the page. ``drawn``: the page is the DOM after
    its script ran (a row per engine, ``in_order``: in the history's order)."""
    m = ParsedPage(page)
    tags = {t for t, _ in m.tags}
    assert tags <= PAGE_TAGS, tags - PAGE_TAGS  # no <img>, no comment, no second document
    assert not [(t, k) for t, a in m.tags for k in a if k.startswith("on")]
    assert [a.get("class") for t, a in m.tags if t == "svg"][0] == "chart heatmap"
    assert all(a.get("class") in ("chart", "chart heatmap") for t, a in m.tags if t == "svg")
    assert [a for a, _ in m.scripts] == [{"type": "application/json", "id": "fleet-data"}, {}]
    blob = m.scripts[0][1]
    assert not set("<>&\u2028\u2029") & set(blob)
    assert [r["engine"] for r in json.loads(blob)["rows"]] == list(ENGINES)
    text = "".join(m.text)
    for name in (*ENGINES, *SIGNALS, ESCAPED):
        assert name in text, name
    ids = {a["id"] for _, a in m.tags if "id" in a}
    for href in m.attributes("a", "href"):
        assert href.startswith("#") and unquote(href[1:]) in ids, href
    for engine in ENGINES:
        assert f"engine {engine}" in m.text  # its section's heading, one text node
    if drawn:
        rows = m.attributes("tr", "data-engine")
        assert rows == list(ENGINES) if in_order else sorted(rows) == sorted(ENGINES)
        assert all(engine in m.text for engine in ENGINES)  # its row's first cell
    else:
        assert m.attributes("tr", "data-engine") == []  # the rows are the script's
    return m


def test_hostile_names_in_the_fleet_report_are_text_never_markup(reference_run, tmp_path, monkeypatch):
    page = hostile_report(reference_run, tmp_path / "report").read_text()
    m = check_names_are_text(page, drawn=False)
    sections = m.attributes("section", "id")
    alarms = [s for s in sections if s.startswith("alarm-")]
    assert len(alarms) >= 2 and len(sections) == len(alarms) + len(ENGINES)
    assert f"largest local score" in m.text
    for signal in (IMG, QUOTES):  # the "largest local score" cells of the alarmed (E2's) flights
        assert [d for d in m.text if d.endswith(f" {signal}")], signal
    assert [d for d in m.text if d == f"/fleet/{COMMENT}/{QUOTES}.csv"]  # the failure's file, one text node
    cut = check_names_are_text(hostile_report(reference_run, tmp_path / "cut", 1, monkeypatch).read_text(),
                               drawn=False)
    more = [d for d in cut.text if "more alarmed flight(s) not shown" in d]
    assert len(more) == 1 and IMG in more[0]  # the flights beyond the sections, listed as text


@needs_chromium
def test_hostile_names_in_the_fleet_report_run_no_script_in_chromium(reference_run, tmp_path):
    page = hostile_report(reference_run, tmp_path / "report")
    for query in ("", "?sort=-engine"):
        dom, console = render(page, tmp_path / "profile", query)
        assert console == []
        assert "<title>loopwatch fleet report</title>" in dom and "XSS" not in dom.split("</title>", 1)[0]
        m = check_names_are_text(dom, drawn=True, in_order=not query)
        assert len([a for t, a in m.tags if t == "tr" and a.get("class") == "failure"]) == 1


# ------------------------------------------------------ a hostile signal the whole way


@pytest.fixture(scope="module")
def hostile_signal_run(tiny_fleet, tmp_path_factory):
    """The tiny fleet with its DMD column named IMG, calibrated with one indicator, an
    ``operating-level`` of that column (its local score is then the largest), run."""
    from loopwatch.calibration import calibrate, save_calibration
    from loopwatch.config import load_config
    from loopwatch.recording import load_recording
    from loopwatch.registry import get_registry

    base = tmp_path_factory.mktemp("fleet-hostile-signal")
    (base / "flights").mkdir()
    for p in sorted(tiny_fleet["flights"].glob("*.parquet")):
        pd.read_parquet(p).rename(columns={"DMD": IMG}).to_parquet(base / "flights" / p.name)
    ground = base / tiny_fleet["ground"].name
    pd.read_parquet(tiny_fleet["ground"]).rename(columns={"DMD": IMG}).to_parquet(ground)
    text = CONFIG.read_text()
    indicators = 'indicators = [{ use = "loss-ratio" }, { use = "spectral-energy" }]'
    assert '"DMD"' in text and indicators in text
    text = text.replace('"DMD"', f'"{IMG}"').replace(
        indicators, f'indicators = [{{ use = "operating-level", signals = ["{IMG}"], on = ["y", "PS3"] }}]')
    (base / "hostile.toml").write_text(text)
    cfg = load_config(base / "hostile.toml")
    reg = get_registry(autoload=False)
    save_calibration(calibrate(cfg, [load_recording(ground, cfg.signals)], reg), base / "hostile.lwcal")
    out = base / "out"
    result = fleet_run({"flights": base / "flights", "calibration": base / "hostile.lwcal"}, out, jobs=1,
                       progress=False)
    assert result.failures == [] and result.done == 24
    return out / "report.html"


@needs_chromium
def test_a_hostile_signal_name_is_text_in_the_largest_local_score_cell_in_chromium(hostile_signal_run, tmp_path):
    dom, console = render(hostile_signal_run, tmp_path / "profile")
    assert console == []
    assert "<title>loopwatch fleet report</title>" in dom and "XSS" not in dom.split("</title>", 1)[0]
    m = ParsedPage(dom)
    assert "img" not in {t for t, _ in m.tags}
    assert not [(t, k) for t, a in m.tags for k in a if k.startswith("on")]
    assert m.attributes("tr", "data-engine") == ["E1", "E2"]
    assert m.attributes("section", "class").count("alarm-section") >= 1
    assert f"level[{IMG}]" in m.text  # the cell, as one text node
