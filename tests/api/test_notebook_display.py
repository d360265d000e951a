"""A calibrated pipeline in a notebook (issue 30, item 3; specs/api.md, "In a notebook"):
``FittedPipeline._repr_html_`` is one well-formed HTML fragment holding the calibration's
own numbers, every user-given name in it is text, never markup; ``FittedPipeline.plot``
returns matplotlib figures by kind and writes them only when given a folder."""

from __future__ import annotations

import copy
import dataclasses
from html.parser import HTMLParser

import numpy as np
import pytest

import loopwatch as lw
from headless_browser import ParsedPage, needs_chromium, render
from loopwatch.stages import learned_attributes
from loopwatch.types import Plateau
from shared_paths import CONFIGS

HOSTILE = "<img src=x onerror=alert(1)>"
VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source", "track", "wbr"}


class WellFormed(HTMLParser):
    """Every element of a fragment closed in the order opened (void elements excepted),
    nothing left open at the end; ``tables`` the cells of each table, row by row."""

    def __init__(self, page: str):
        super().__init__(convert_charrefs=True)
        self.open: list[str] = []
        self.errors: list[str] = []
        self.tables: list[list[list[str]]] = []
        self._cell: list[str] | None = None
        self.feed(page)
        self.close()
        self.errors += [f"<{t}> never closed" for t in self.open]

    def handle_starttag(self, tag, attrs):
        if tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = []
        if tag not in VOID:
            self.open.append(tag)

    def handle_startendtag(self, tag, attrs):
        if tag not in VOID:
            self.errors.append(f"<{tag}/> is not a void element")

    def handle_endtag(self, tag):
        if tag in VOID:
            self.errors.append(f"</{tag}> closes a void element")
        elif not self.open or self.open[-1] != tag:
            self.errors.append(f"</{tag}> closes <{self.open[-1] if self.open else 'nothing'}>")
        else:
            self.open.pop()
            if tag in ("td", "th"):
                self.tables[-1][-1].append("".join(self._cell or []).strip())
                self._cell = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)


@pytest.fixture(scope="module")
def fitted(paper_calibration):
    return lw.FittedPipeline.load(paper_calibration)


@pytest.fixture(scope="module")
def hostile():
    """paper.toml with a regime and a context signal named as markup, calibrated on the
    demo ground test's first two plateaus (the second too short for a window: online)."""
    from loopwatch.config import read_toml

    raw = copy.deepcopy(read_toml(CONFIGS / "paper.toml", "config"))
    raw["pipeline"]["regime_detector"]["regimes"] = {HOSTILE: {"level": 62.0, "tolerance": 2.0}}
    raw["signals"]["context"] = ["ALT", HOSTILE]
    ground = lw.simulate("demo", seed=0)["ground-E1"].rename(columns={"T_AMB": HOSTILE}).iloc[:13000]
    return lw.Pipeline.from_dict(raw, source=f"{HOSTILE}.toml").calibrate({"ground": ground})


def test_the_html_display_is_one_well_formed_fragment_with_the_calibrations_numbers(fitted):
    cal = fitted.calibration
    page = fitted._repr_html_()
    checked = WellFormed(page)
    assert checked.errors == []
    assert page.startswith("<div") and page.rstrip().endswith("</div>")
    regimes, domains, transitions, plateaus = checked.tables
    header = regimes[0]
    assert all(len(row) == len(header) for row in regimes)
    column = {name: i for i, name in enumerate(header)}
    rows = {row[0]: row for row in regimes[1:]}
    assert list(rows) == list(cal.regimes)
    for name, rc in cal.regimes.items():
        row = rows[name]
        assert row[column["na"]] == str(rc.orders.r0)
        assert row[header.index(next(h for h in header if h.startswith("nb")))] == ", ".join(map(str, rc.orders.rb))
        assert row[column["nk"]] == ", ".join(map(str, rc.orders.delays))
        rule = learned_attributes(rc.alarm_rule)
        assert float(row[column["threshold"]]) == pytest.approx(rule["threshold_"], rel=5e-4)  # 4 digits shown
        assert row[column["dof"]] == str(rc.scorer.dof_)
        assert row[column["alarm rule"]] == "quality-weighted (method hotelling, alpha 2.8e-05)"
        assert row[column["windows learnt on"]].startswith(f"{len(rc.calibration_z2)} (effectively ")
        assert row[column["score windows from"]] == "cross-fitted ground-test windows"  # paper.toml's law
    # one validity-domain row per regime and exogenous signal, its interval the domain's own
    assert len(domains) - 1 == sum(len(rc.context_domain.signals) for rc in cal.regimes.values())
    cruise = {r[1]: r for r in domains[1:] if r[0] == "cruise"}
    dom = cal.regimes["cruise"].context_domain
    low, high = (float(x) for x in cruise["ALT"][2].split(" .. "))
    i = dom.signals.index("ALT")
    assert low == pytest.approx(dom.lower[i], abs=0.05) and high == pytest.approx(dom.upper[i], abs=0.05)
    refs = cal.transition_test.references_
    assert sorted(r[0] for r in transitions[1:]) == sorted(refs)
    assert len(plateaus) - 1 == len(cal.plateaus)


def _regime_rows(page: str) -> dict[str, dict[str, str]]:
    header, *rows = WellFormed(page).tables[0]
    return {row[0]: dict(zip(header, row)) for row in rows}


def test_the_display_says_which_score_laws_the_healthy_flights_learnt_and_why_the_others_were_kept(fitted):
    from loopwatch.calibration import ScoreLawRefinement

    refinement = [ScoreLawRefinement("cruise", True, 1200, "1200 flight windows, no drift (p = 0.41)"),
                  ScoreLawRefinement("climb", False, 12, "12 flight windows, fewer than the 40 needed")]
    page = lw.FittedPipeline(fitted.calibration, refinement)._repr_html_()
    rows = _regime_rows(page)
    assert rows["cruise"]["score windows from"] == ("healthy flights' windows, with the ground windows: "
                                                   "1200 flight windows, no drift (p = 0.41)")
    assert rows["climb"]["score windows from"] == ("cross-fitted ground-test windows; kept, not learnt on the healthy flights: "
                                                  "12 flight windows, fewer than the 40 needed")
    assert rows["descent"]["score windows from"] == "cross-fitted ground-test windows"
    text = " ".join(ParsedPage(page).text)
    assert "regime cruise: score law learnt again on 1200 healthy-flight window(s)" in text
    assert "regime climb: score law kept from the ground test: 12 flight windows" in text


def test_every_user_given_name_in_the_display_is_text_not_markup(hostile):
    cal = hostile.calibration
    assert HOSTILE in cal.regimes and HOSTILE in cal.config.signals.context  # the config allows such names
    # what calibration leaves out, with reasons as hostile as the names
    dropped = Plateau("ground", 0, 10, 50.0, None, 0.0, reason=f"too short {HOSTILE}")
    cal = dataclasses.replace(cal, skipped_regimes={f"{HOSTILE}2": f"fit failed: {HOSTILE}"},
                              plateaus=cal.plateaus + (dropped,))
    page = lw.FittedPipeline(cal)._repr_html_()
    assert HOSTILE not in page
    assert WellFormed(page).errors == []
    parsed = ParsedPage(page)
    assert {tag for tag, _ in parsed.tags} <= {"div", "style", "p", "strong", "code", "table", "tr", "th", "td",
                                             "details", "summary", "ul", "li"}
    text = "".join(parsed.text)
    for shown in (f"{HOSTILE}.toml", f"regime {HOSTILE}2 not calibrated: fit failed: {HOSTILE}",
                  f"dropped: too short {HOSTILE}", f"{HOSTILE}>regime-1", f"regime {HOSTILE}: "):
        assert shown in text, shown
    assert "scores calibrate online" in text  # the short plateau's regime: its note
    online = _regime_rows(page)["regime-1"]  # too short for one window: its law is learnt while monitoring
    assert (online["scorer"], online["threshold"]) == ("online", "")
    assert online["windows learnt on"] == "the first 100 scored monitoring windows"
    assert _regime_rows(page)[HOSTILE]["scorer"] == "cross-projection"


@needs_chromium
def test_the_display_opened_in_a_browser_creates_no_element_from_a_name(hostile, tmp_path):
    page = tmp_path / "display.html"
    page.write_text(f"<!DOCTYPE html><html><head><meta charset='utf-8'></head><body>{hostile._repr_html_()}"
                    "</body></html>", encoding="utf-8")
    dom, console = render(page, tmp_path / "profile")
    assert console == []
    assert "<img" not in dom and HOSTILE.replace("<", "&lt;").replace(">", "&gt;") in dom


def test_the_text_repr_is_one_short_line_naming_the_regimes(fitted, hostile):
    text = repr(fitted)
    assert "\n" not in text and text.startswith("FittedPipeline('paper.lwcal (stored config)'")
    assert all(name in text for name in fitted.calibration.regimes)
    cal = dataclasses.replace(hostile.calibration, skipped_regimes={"reverse": "no window"})
    assert "not calibrated=['reverse']" in repr(lw.FittedPipeline(cal))


def test_plot_returns_figures_by_kind_and_writes_only_into_a_folder_given(fitted, demo_data, tmp_path,
                                                                          monkeypatch):
    from matplotlib.figure import Figure

    monkeypatch.chdir(tmp_path)
    records = fitted.monitor(demo_data["paths"]["flight-leak"])
    charts = fitted.plot(records)
    assert list(charts) == ["control-chart-flight-leak"] and isinstance(charts["control-chart-flight-leak"], Figure)
    # shown as a PNG by IPython's display() whatever the backend, pyplot never imported
    assert charts["control-chart-flight-leak"]._repr_png_()[:8] == b"\x89PNG\r\n\x1a\n"
    ranks = fitted.plot(kind="ranks")
    assert list(ranks) == [f"rank-selection-{n}" for n in fitted.calibration.regimes]
    plateaus = fitted.plot(kind="plateaus")["plateaus"]
    drawn = [line for ax in plateaus.axes for line in ax.get_lines()]
    assert len(drawn) == len(fitted.calibration.plateaus)  # one level line per plateau found
    assert sorted(float(line.get_ydata()[0]) for line in drawn) == sorted(p.level for p in fitted.calibration.plateaus)
    assert list(tmp_path.iterdir()) == []  # no folder: nothing written
    fitted.plot(kind="ranks", folder=tmp_path / "out")
    written = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert written == sorted(f"{n}.png" for n in ranks)
    assert all((tmp_path / "out" / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in written)


def test_plot_figures_leave_pyplot_and_its_backend_alone(fitted):
    """A notebook's inline backend is not switched to Agg and no figure piles up in pyplot."""
    import matplotlib
    import matplotlib.pyplot as plt

    before, backend = plt.get_fignums(), matplotlib.get_backend()
    fitted.plot(kind="plateaus")
    assert plt.get_fignums() == before and matplotlib.get_backend() == backend


@pytest.mark.parametrize("call, message", [
    (lambda f: f.plot(kind="pie"), r"^kind: got 'pie'; expected one of: 'scores' \(one control chart"),
    (lambda f: f.plot(kind=["ranks"]), r"^kind: got \['ranks'\]"),
    (lambda f: f.plot(), r"^records: kind 'scores' draws the records monitor\(\) returned"),
    (lambda f: f.plot(np.zeros(3), kind="ranks"), r"^records: not used by kind 'ranks'"),
    (lambda f: f.plot(kind="plateaus", transitions=np.zeros(3)), r"^transitions: not used by kind 'plateaus'"),
    (lambda f: f.plot(kind="ranks", folder=5), r"^folder: got an int \(5\); expected a path or None"),
])
def test_plot_refuses_a_bad_argument_naming_it(fitted, call, message):
    with pytest.raises(lw.LoopwatchError, match=message):
        call(fitted)
