"""The evaluation overview (issue 30, item 1): one matrix per scenario, fault types x configs,
first in report.html and summary.md and in the notebook display of the result; every figure
in it is metrics.csv's (specs/evaluation.md, "Outputs")."""

from __future__ import annotations

import math
import re
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from headless_browser import CHROMIUM, ParsedPage, needs_chromium, render
from loopwatch.evaluation_report import PooledUpperBound
from loopwatch.evaluation_metrics import poisson_upper_bound
from loopwatch.evaluation_overview import AUC_STEPS, auc_colour, overview_matrices
from loopwatch.evaluation_report import _fmt

VOID = {"br", "img", "meta", "hr", "input", "col", "wbr", "link"}


# ---------------------------------------------------------------- the rules, on a hand-built frame


def _frame(rows):
    cols = ["config", "scenario", "seed", "fault", "severity", "signal", "detection_rate", "delay_s", "auc",
            "false_alarms", "exposure_h", "error"]
    return pd.DataFrame(rows, columns=cols)


NAN = math.nan
HAND = _frame([
    # "lw": seed 0 and 1; leakage at two severities (averaged per seed first)
    ("lw", "s", 0, "none", 0.0, "", NAN, NAN, NAN, 1, 2.0, ""),
    ("lw", "s", 0, "leak", 0.2, "leakage", 0.5, 30.0, 0.8, 0, NAN, ""),
    ("lw", "s", 0, "leak", 0.8, "leakage", 1.0, 10.0, 1.0, 0, NAN, ""),    # seed 0: det 0.75, auc 0.9, delay 20
    ("lw", "s", 1, "none", 0.0, "", NAN, NAN, NAN, 2, 3.0, ""),
    ("lw", "s", 1, "leak", 0.2, "leakage", 0.0, NAN, 0.6, 0, NAN, ""),
    ("lw", "s", 1, "leak", 0.8, "leakage", 1.0, 40.0, 0.8, 0, NAN, ""),    # seed 1: det 0.5, auc 0.7, delay 40
    ("lw", "s", 2, "none", 0.0, "", NAN, NAN, NAN, NAN, NAN, "calibration: failed"),
    # a peer, one seed: same mean AUC as lw to 3 decimals (a tie), another fault lw lacks
    ("base", "s", 0, "none", 0.0, "", NAN, NAN, NAN, 0, 2.5, ""),
    ("base", "s", 0, "leak", 0.5, "leakage", 1.0, 5.0, 0.80004, 0, NAN, ""),
    ("base", "s", 0, "bias", 0.1, "lvdt", 1.0, 1.0, 0.55, 0, NAN, ""),
    # every seed of "gone" failed
    ("gone", "s", 0, "none", 0.0, "", NAN, NAN, NAN, NAN, NAN, "simulate: failed"),
])


def test_a_cell_averages_the_severities_per_seed_then_the_seeds_with_the_min_max():
    (m,) = overview_matrices(HAND, ["lw", "base", "gone"], peers=["base"])
    assert [c["config"] for c in m["columns"]] == ["lw", "gone", "base"]  # the peer on the right
    assert [c["first_peer"] for c in m["columns"]] == [False, False, True] and m["has_peers"]
    assert [(c["seeds"], c["failed"]) for c in m["columns"]] == [(2, 1), (0, 1), (1, 0)]
    assert [r["fault"] for r in m["rows"]] == ["bias", "leak"]
    leak = m["rows"][1]
    assert leak["severities"] == [0.2, 0.5, 0.8]
    lw, gone, base = leak["cells"]
    assert lw["auc"] == pytest.approx(0.8) and (lw["auc_min"], lw["auc_max"]) == pytest.approx((0.7, 0.9))
    assert lw["detection_rate"] == pytest.approx(0.625)
    assert (lw["detection_min"], lw["detection_max"]) == pytest.approx((0.5, 0.75))
    assert lw["delay_s"] == pytest.approx(30.0) and (lw["delay_min"], lw["delay_max"]) == (20.0, 40.0)
    assert lw["lines"] == ["AUC 0.800 (0.700\u20130.900)", "detected 62 % (50\u201375)",
                           "delay 30.0 s (20.0\u201340.0)"]
    assert gone["state"] == "failed" and gone["lines"] == ["failed"]
    assert lw["best"] and base["best"] and not gone["best"]  # 0.800 and 0.800 at 3 decimals: both marked
    assert base["lines"] == ["AUC 0.800", "detected 100 %", "delay 5.0 s"]  # one seed: no spread
    bias = m["rows"][0]["cells"]
    # one AUC in the row: nothing to compare, no best marked
    assert [x["state"] for x in bias] == ["absent", "failed", "ok"] and not any(x["best"] for x in bias)


def test_the_false_alarm_row_pools_the_seeds_as_the_summary_does():
    (m,) = overview_matrices(HAND, ["lw", "base", "gone"], peers=["base"])
    lw, gone, base = m["healthy"]
    assert (lw["events"], lw["exposure_h"]) == (3, 5.0)
    assert lw["rate"] == 3 / 5.0 and lw["upper95"] == poisson_upper_bound(3, 5.0)
    healthy = HAND[(HAND["config"] == "lw") & (HAND["fault"] == "none") & (HAND["error"] == "")]
    assert PooledUpperBound("false_alarms")(healthy) == (f"{_fmt(lw['rate'])}, <= {_fmt(lw['upper95'])} "
                                                        f"({lw['events']} in {_fmt(lw['exposure_h'])} h)")
    assert lw["lines"] == [f"{_fmt(0.6)} / h, <= {_fmt(poisson_upper_bound(3, 5.0))}", "3 in 5.000 h"]
    assert gone["lines"] == ["failed"] and base["events"] == 0 and base["upper95"] == poisson_upper_bound(0, 2.5)


def test_the_colour_steps_follow_the_auc_and_keep_the_text_legible():
    assert auc_colour(0.3)[0] == auc_colour(0.59)[0] != auc_colour(0.6)[0]
    assert auc_colour(0.999) == auc_colour(0.95) == (AUC_STEPS[-1][1], AUC_STEPS[-1][2])
    assert auc_colour(NAN)[0] not in {s[1] for s in AUC_STEPS}

    def luminance(colour):
        rgb = [int(colour[i:i + 2], 16) / 255 for i in (1, 3, 5)]
        lin = [c / 12.92 if c <= 0.03928 else ((c + 0.055) / 1.055) ** 2.4 for c in rgb]
        return 0.2126 * lin[0] + 0.7152 * lin[1] + 0.0722 * lin[2]

    for _, background, text in AUC_STEPS:  # WCAG 2 contrast ratio, >= 4.5 for small text
        hi, lo = sorted((luminance(background), luminance(text)), reverse=True)
        assert (hi + 0.05) / (lo + 0.05) >= 4.5, background
    # darker = lower AUC, monotone (the order survives greyscale printing)
    assert [luminance(b) for _, b, _ in AUC_STEPS] == sorted(luminance(b) for _, b, _ in AUC_STEPS)


# ---------------------------------------------------------------- a 2-config x 2-scenario evaluation


@pytest.fixture
def two_by_two(two_configs_two_scenarios):
    """2 configs (``confirmed``; ``baseline``, a reference column by its file stem) x 2
    scenarios (``tiny``, ``tiny-mild``) x 1 seed: tests/evaluation/conftest.py."""
    return two_configs_two_scenarios


class Cells(HTMLParser):
    """The overview's cells as html.parser reads them: per table (``tables``), its
    fault cells and false-alarm cells, each (attributes, text lines)."""

    def __init__(self, page: str):
        super().__init__(convert_charrefs=True)
        self.tables: list[dict[str, list]] = []
        self._cell: tuple[dict, list[str]] | None = None
        self.feed(page)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table" and "overview" in (a.get("class") or "").split():
            self.tables.append({"cells": [], "healthy": []})
        elif tag == "td" and a.get("class", "").split()[:1] in (["cell"], ["healthy"]):
            self._cell = (a, [""])
            self.tables[-1]["cells" if a["class"].startswith("cell") else "healthy"].append(self._cell)
        elif tag == "br" and self._cell is not None:
            self._cell[1].append("")

    def handle_endtag(self, tag):
        if tag == "td":
            self._cell = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell[1][-1] += data.strip()


def _csv(out: Path) -> pd.DataFrame:
    return pd.read_csv(out / "metrics.csv", keep_default_na=False, na_values=[""])


def _check_cells(tables, csv: pd.DataFrame) -> None:
    """Every fault cell and false-alarm cell equals its metrics.csv row (one seed: the
    row's own figures), as data attributes (exact) and as the text shown."""
    scenarios = list(dict.fromkeys(csv["scenario"]))
    assert len(tables) == len(scenarios) == 2
    for sc, table in zip(scenarios, tables):
        rows = csv[csv["scenario"] == sc]
        faults = sorted(set(rows["fault"]) - {"none"})
        assert len(table["cells"]) == len(faults) * 2  # one cell per (fault, config)
        assert [(a["data-fault"], a["data-config"]) for a, _ in table["cells"]] == [
            (f, c) for f in faults for c in ("confirmed", "baseline")]
        for attrs, lines in table["cells"]:
            mine = (rows["config"] == attrs["data-config"]) & (rows["fault"] == attrs["data-fault"])
            (row,) = rows[mine].itertuples()
            assert float(attrs["data-auc"]) == row.auc
            assert float(attrs["data-detection-rate"]) == row.detection_rate
            assert float(attrs["data-delay-s"]) == row.delay_s or (math.isnan(row.delay_s)
                                                                    and attrs["data-delay-s"] == "nan")
            assert lines[0] == f"AUC {_fmt(row.auc)}"
            assert lines[1] == f"detected {100 * row.detection_rate:.0f} %"
            assert lines[2] == (f"delay {row.delay_s:.1f} s" if np.isfinite(row.delay_s)
                                else "delay n/a (not detected)")
        best = {}
        for attrs, lines in table["cells"]:
            marked = ("best" in attrs["class"].split(), lines[-1] == "\u2605 best")
            best.setdefault(attrs["data-fault"], []).append((round(float(attrs["data-auc"]), 3), *marked))
        for fault, marks in best.items():
            top = max(a for a, _, _ in marks)
            assert [(b, s) for _, b, s in marks] == [(a == top, a == top) for a, _, _ in marks], fault
        assert [a["data-config"] for a, _ in table["healthy"]] == ["confirmed", "baseline"]
        for attrs, lines in table["healthy"]:
            (row,) = rows[(rows["config"] == attrs["data-config"]) & (rows["fault"] == "none")].itertuples()
            assert int(attrs["data-false-alarms"]) == row.false_alarms
            assert float(attrs["data-exposure-h"]) == row.exposure_h
            assert float(attrs["data-far-per-h"]) == pytest.approx(row.far_per_h, rel=1e-12)
            assert float(attrs["data-far-per-h-upper95"]) == pytest.approx(row.far_per_h_upper95, rel=1e-12)
            assert lines == [f"{_fmt(row.far_per_h)} / h, <= {_fmt(row.far_per_h_upper95)}",
                             f"{int(row.false_alarms)} in {_fmt(row.exposure_h)} h"]


def test_the_report_matrix_holds_the_metrics_csv_figures(two_by_two):
    _, out = two_by_two
    page = (out / "report.html").read_text()
    _check_cells(Cells(page).tables, _csv(out))
    # the baseline is a column of its own, set apart
    assert re.search(r"<th class=\"config peer\" style=\"[^\"]*border-left:4px double", page)
    # the per-fault tables are still there, folded; the overview figures under each matrix
    assert page.count("<details class=\"per-fault\">") == 2
    for name in ("overview-roc-tiny.png", "overview-delay-tiny.png", "overview-roc-tiny-mild.png",
                 "overview-delay-tiny-mild.png"):
        assert (out / "plots" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f'alt="{name}"' in page
    assert page.index('alt="overview-roc-tiny.png"') < page.index("<table class=\"overview\"", page.index(
        "overview-scenario\">tiny-mild"))


def test_the_summary_matrix_holds_the_metrics_csv_figures(two_by_two):
    _, out = two_by_two
    csv = _csv(out)
    summary = (out / "summary.md").read_text()
    assert summary.index("## Overview") < summary.index("## Run") < summary.index("\n## tiny\n")
    overview = summary.split("## Overview", 1)[1].split("\n## Run", 1)[0]
    for sc in ("tiny", "tiny-mild"):
        block = overview.split(f"\n### {sc}\n", 1)[1].split("\n### ", 1)[0]
        table = [line for line in block.splitlines() if line.startswith("| ")]
        assert table[0] == "| fault type | confirmed, 1 seed(s) | baseline, 1 seed(s) |"
        rows = csv[csv["scenario"] == sc]
        faults = sorted(set(rows["fault"]) - {"none"})
        assert len(table) == 1 + len(faults) + 1
        for line, fault in zip(table[1:], faults):
            cells = [c.strip() for c in line.strip("|").split(" | ")]
            severity = rows.loc[rows["fault"] == fault, "severity"].iloc[0]
            assert cells[0] == f"{fault} (severity {severity:g})"
            for text, config in zip(cells[1:], ("confirmed", "baseline")):
                (row,) = rows[(rows["config"] == config) & (rows["fault"] == fault)].itertuples()
                parts = text.split("; ")
                assert parts[0] == f"AUC {_fmt(row.auc)}"
                assert parts[1] == f"detected {100 * row.detection_rate:.0f} %"
        cells = [c.strip() for c in table[-1].strip("|").split(" | ")]
        assert cells[0] == ("healthy stretches: confirmed false alarms / flight h, <= its 95 % upper bound; "
                            "events in exposure (scored healthy h)")
        for text, config in zip(cells[1:], ("confirmed", "baseline")):
            (row,) = rows[(rows["config"] == config) & (rows["fault"] == "none")].itertuples()
            assert text == (f"{_fmt(row.far_per_h)} / h, <= {_fmt(row.far_per_h_upper95)}; "
                            f"{int(row.false_alarms)} in {_fmt(row.exposure_h)} h")


class Balanced(HTMLParser):
    """Fails on markup a browser would have to repair: an end tag that closes nothing
    open, elements left open, a table cell outside a row or a row outside a table."""

    def __init__(self, page: str):
        super().__init__(convert_charrefs=True)
        self.open: list[str] = []
        self.problems: list[str] = []
        self.feed(page)
        self.close()
        self.problems += [f"never closed: {t}" for t in self.open]

    def handle_starttag(self, tag, attrs):
        parent = self.open[-1] if self.open else None
        if tag in ("td", "th") and parent != "tr" or tag == "tr" and parent not in ("table", "tbody", "thead"):
            self.problems.append(f"{tag} inside {parent}")
        if tag not in VOID:
            self.open.append(tag)

    def handle_startendtag(self, tag, attrs):
        if tag not in VOID:
            self.problems.append(f"self-closed {tag}")

    def handle_endtag(self, tag):
        if not self.open or self.open[-1] != tag:
            self.problems.append(f"end tag {tag} with {self.open[-1:] or 'nothing'} open")
        else:
            self.open.pop()


def test_the_notebook_display_is_the_same_matrix_as_valid_html(two_by_two):
    result, out = two_by_two
    shown = result._repr_html_()
    assert Balanced(shown).problems == []
    assert shown.lstrip().startswith('<div class="lw-overview"') and shown.rstrip().endswith("</div>")
    m = ParsedPage(shown)
    assert m.scripts == [] and not {t for t, _ in m.tags} & {"style", "script", "link", "html", "body"}
    assert "<img" not in shown  # the matrices only
    _check_cells(Cells(shown).tables, _csv(out))
    assert str(out / "report.html") in "".join(m.text)


def test_the_report_is_valid_html_around_the_overview(two_by_two):
    _, out = two_by_two
    page = (out / "report.html").read_text()
    assert Balanced(page.replace("<!DOCTYPE html>", "")).problems == []


@needs_chromium
def test_in_chromium_the_matrix_is_the_first_thing_with_a_cell_per_fault_and_config(two_by_two, tmp_path):
    """Rendered as a user opens it: the first table, right under the title, is the first
    scenario's matrix, its top in the first screen; one cell per (fault, config) per
    scenario; a screenshot for a person to look at (not compared by pixels)."""
    _, out = two_by_two
    csv = _csv(out)
    # a copy with a probe script (the report itself has none) that writes where the
    # first matrix and the first other table are laid out
    probe = tmp_path / "probe.html"
    probe.write_text((out / "report.html").read_text().replace("</body>", (
        "<script>const t = document.querySelectorAll('table'); const o = document.querySelector('table.overview');"
        "document.body.dataset.first = t[0] === o ? 'overview' : t[0].className;"
        "document.body.dataset.top = String(o.getBoundingClientRect().top);"
        "document.body.dataset.other = String([...t].find(x => !x.classList.contains('overview'))"
        ".getBoundingClientRect().top);</script></body>")))
    dom, console = render(probe, tmp_path / "profile")
    assert console == []
    body = re.search(r"<body([^>]*)>", dom).group(1)
    attrs = dict(re.findall(r'data-(\w+)="([^"]*)"', body))
    assert attrs["first"] == "overview"
    assert float(attrs["top"]) < 300 < float(attrs["other"])  # the matrix opens the page, the rest is below
    before = dom.split("<table class=\"overview\"", 1)[0].split("<body", 1)[1]
    assert re.findall(r"<(\w+)[\s>]", before) == ["h1", "h2", "div", "h3"]  # title, "Overview", its scenario
    tables = Cells(dom).tables
    assert [len(t["cells"]) for t in tables] == [
        2 * len(set(csv.loc[csv["scenario"] == sc, "fault"]) - {"none"}) for sc in dict.fromkeys(csv["scenario"])]
    _check_cells(tables, csv)
    shot = tmp_path / "evaluation-report.png"
    proc = subprocess.run([CHROMIUM, "--headless", "--disable-gpu", "--no-sandbox", "--no-first-run",
                           f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1280,1600", "--hide-scrollbars",
                           f"--screenshot={shot}", (out / "report.html").resolve().as_uri()],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    print(f"screenshot of the evaluation report: {shot}")


def test_names_in_the_overview_fragment_are_text_never_markup():
    hostile = "\"'><img src=x onerror=alert(1)>|"
    frame = HAND.replace({"config": {"lw": hostile}, "scenario": {"s": "</table><script>x</script>"},
                          "fault": {"leak": "<b>leak</b>"}})
    from loopwatch.evaluation_overview import overview_html, overview_markdown

    matrices = overview_matrices(frame, [hostile, "base", "gone"], peers=["base"])
    page = str(overview_html(matrices))
    m = ParsedPage(page)
    assert m.scripts == [] and "img" not in {t for t, _ in m.tags} and Balanced(page).problems == []
    text = "".join(m.text)
    assert hostile in text and "</table><script>x</script>" in text and "<b>leak</b>" in text
    assert m.attributes("td", "data-config")[0] == hostile  # an attribute value, quoted and escaped
    md = "\n".join(overview_markdown(matrices))
    assert "\"'><img src=x onerror=alert(1)>\\|, 2 seed(s)" in md  # a "|" cannot split a Markdown cell


@needs_chromium
def test_printed_the_folded_sections_are_open(two_by_two, tmp_path):
    """Chromium's print of the report against the same page without the print rule that
    opens ``<details>``: the folded tables and plots add pages (a PDF page is one
    ``/Type /Page`` object)."""
    _, out = two_by_two
    page = (out / "report.html").read_text()
    rule = "details::details-content{content-visibility:visible;display:contents}"
    assert rule in page
    folded = tmp_path / "folded.html"
    folded.write_text(page.replace(rule, ""))

    def pages(html: Path) -> int:
        pdf = tmp_path / f"{html.stem}.pdf"
        proc = subprocess.run([CHROMIUM, "--headless", "--disable-gpu", "--no-sandbox", "--no-first-run",
                               f"--user-data-dir={tmp_path / 'profile'}", "--no-pdf-header-footer",
                               f"--print-to-pdf={pdf}", html.resolve().as_uri()],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr[-2000:]
        return len(re.findall(rb"/Type\s*/Page\b(?!s)", pdf.read_bytes()))

    opened, closed = pages(out / "report.html"), pages(folded)
    assert closed >= 1 and opened > closed, (opened, closed)
