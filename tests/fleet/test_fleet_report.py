"""The fleet report renders offline in headless Chromium: its script builds a row per
engine, the trend charts are there, and the page logs nothing on the console (the
script never logs, so any console line is an error). Skipped where Chromium is absent
(`.ci/run` installs the Debian package `chromium`)."""

from __future__ import annotations

import re

from headless_browser import needs_chromium, render


@needs_chromium
def test_the_console_check_sees_a_script_error(tmp_path):
    page = tmp_path / "broken.html"
    page.write_text("<!DOCTYPE html><html><body><p id='p'>static</p>"
                    "<script>document.getElementById('p').textContent = 'ran'; notAFunction();</script></body></html>")
    dom, console = render(page, tmp_path / "profile")
    assert ">ran<" in dom
    assert any("Uncaught ReferenceError: notAFunction is not defined" in line for line in console), console


@needs_chromium
def test_the_report_renders_a_row_per_engine_and_its_charts_without_console_error(reference_run, tmp_path):
    result, out = reference_run
    page = out / "report.html"
    text = page.read_text()
    assert 'class="engine-row' not in text  # the rows are built by the script, not written in the file
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", text)  # nothing to fetch: it opens offline
    dom, console = render(page, tmp_path / "profile")
    assert console == []
    rows = re.findall(r'<tr class="engine-row[^"]*" data-engine="([^"]+)">', dom)
    assert rows == ["E1", "E2"]
    e2 = dom[dom.index('data-engine="E2"', dom.index('id="engine-rows"')):]  # its table row
    e2 = e2[:e2.index("</tr>")]
    assert "trend alarm" in e2 and "state-alarm" in e2  # E2 leaks: its last flight is in trend alarm
    charts = re.findall(r'<svg[^>]*class="chart"', dom)
    assert len(charts) >= 2 * 2 + 1  # two per engine (score, trend), one per alarm
    for engine in ("E1", "E2"):
        assert f'id="engine-{engine}"' in dom
    alarm = re.findall(r'<section id="(alarm-E2-[^"]+)" class="alarm-section">', dom)
    assert alarm and f'href="#{alarm[0]}"' in dom  # the engine row links its first alarm
    assert "<polyline" in dom and "<circle" in dom


@needs_chromium
def test_the_report_opened_with_sort_orders_the_engine_rows_by_that_column(reference_run, tmp_path):
    result, out = reference_run
    last = {e: s.table["score"].iloc[-1] for e, s in result.scoring.items()}
    dom, console = render(out / "report.html", tmp_path / "profile", "?sort=-score")
    assert console == []
    rows = re.findall(r'<tr class="engine-row[^"]*" data-engine="([^"]+)">', dom)
    assert rows == sorted(last, key=lambda e: -last[e]) == ["E2", "E1"]  # not the default order
