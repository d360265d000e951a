"""The report pages' templating (loopwatch.report_pages): the JSON block a page's script
reads is inert HTML whatever the names in it, every template autoescapes, and no module
writes HTML but through the templates (issue 28, classes 1-2); names with "$" are plain
text in the charts' PNGs."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from headless_browser import ParsedPage
from loopwatch.report_pages import environment, json_for_script, json_script, render, url_quote

ROOT = Path(__file__).resolve().parents[2]
NAMES = st.text(alphabet=st.sampled_from("<>&/!-'\"= \u2028\u2029scriptSCRIPTa\\"), max_size=40) | st.text(max_size=20)


@settings(max_examples=300, deadline=None)
@given(st.lists(NAMES, max_size=5))
def test_the_json_block_is_one_script_element_that_parses_back_to_its_value(names):
    value = {"rows": [{"engine": n, "i": i} for i, n in enumerate(names)]}
    page = f"<body>{json_script(value, 'data')}<p>after</p></body>"
    m = ParsedPage(page)
    assert [a for a, _ in m.scripts] == [{"type": "application/json", "id": "data"}]
    assert json.loads(m.scripts[0][1]) == value  # nothing of the names ended or hid the block
    assert m.text == ["after"]
    assert not set("<>&\u2028\u2029") & set(json_for_script(value))


def test_the_json_block_escapes_as_djangos_json_script():
    assert json_for_script("<!--<script></script>&\u2028\u2029") == \
        '"\\u003C!--\\u003Cscript\\u003E\\u003C/script\\u003E\\u0026\\u2028\\u2029"'


def test_a_name_in_a_link_is_one_url_component():
    assert url_quote("a/b#c?d:e f<\"'") == "a%2Fb%23c%3Fd%3Ae%20f%3C%22%27"


def test_every_report_template_escapes_what_it_is_given():
    env = environment()
    assert env.autoescape is True
    hostile = "\"'><img src=x onerror=alert(1)>"
    chart = render("chart.svg.j2", title=hostile, xlabel=hostile, ylabel=hostile, width=100, height=50, left=10,
                   top=5, plot=None)
    assert hostile not in chart and "&#34;&#39;&gt;&lt;img" in chart
    templates = sorted(p.name for p in (ROOT / "core" / "templates").iterdir())
    assert templates == ["chart.svg.j2", "evaluation_overview.html.j2", "evaluation_report.html.j2",
                         "fitted_pipeline.html.j2", "fleet_overview.html.j2", "fleet_report.html.j2"]
    assert sorted(env.list_templates()) == templates  # what the package loader ships


def test_no_module_writes_html_but_through_the_templates():
    tag = re.compile(r"<(html|table|tr|td|th|section|svg|script|img|a|p|h[1-6])[\s>]")
    found = [f"{p.relative_to(ROOT)}:{i}" for p in sorted((ROOT / "core").rglob("*.py")) + sorted(
        (ROOT / "plugins").rglob("*.py")) if p.name != "report_pages.py"
        for i, line in enumerate(p.read_text().splitlines(), 1) if tag.search(line)]
    assert found == []


def test_a_name_with_dollar_signs_is_plain_text_in_a_control_chart(tmp_path):
    """matplotlib parses "$...$" as mathtext: a recording named so is drawn as typed, not refused."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    from loopwatch.plots import plot_control_chart

    name = "E1 $\\frac$ c001"
    with pytest.raises(ValueError):  # what a raw title does
        fig, ax = plt.subplots()
        try:
            ax.set_title(name)
            fig.canvas.draw()
        finally:
            plt.close(fig)
    frame = pd.DataFrame({"recording": [name] * 3, "regime": ["cruise"] * 3, "t_end": [1.0, 2.0, 3.0],
                          "skipped": [False] * 3, "score": [1.0, 2.0, 3.0], "threshold": [2.5] * 3,
                          "alarm": [False, False, True]})
    path = plot_control_chart(frame, name, tmp_path / "chart.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
