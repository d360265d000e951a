"""Names anyone can choose (a config's file name, a scenario's name, a simulator named in
a scenario, echoed by the error of its failed jobs) are shown by
the evaluation report as text: html.parser finds no markup of theirs in the page, and
headless Chromium runs none of their script (issue 28, classes 1-2)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from headless_browser import ParsedPage, needs_chromium, render

HERE = Path(__file__).parent
# a file stem (no '/'); its "$...$" would be mathtext in a matplotlib title, and raise
CONFIG_NAME = "\"'><svg onload=document.title='XSS3'> $\\frac$"
SCENARIO_NAME = "</script><script>document.title='XSS4'</script>"
BROKEN_NAME = "<!--<script>"
SIMULATOR = "<img src=x onerror=document.title='XSS2'>"
PAGE_TAGS = {"html", "head", "meta", "title", "style", "body", "h1", "h2", "h3", "p", "code", "table", "tbody",
             "tr", "th", "td", "ul", "li", "img",
             # the overview (issue 30) and the folded sections
             "div", "span", "b", "br", "caption", "details", "summary"}  # tbody: the browser's, in the DOM


@pytest.fixture(scope="module")
def hostile_evaluation(tmp_path_factory):
    """One seed of the tiny config under a hostile file name, on the tiny scenario under
    a hostile name and on a broken scenario whose simulator name is
    hostile (its job fails and the error names it): the output folder."""
    from loopwatch.evaluation import evaluate

    folder = tmp_path_factory.mktemp("eval-hostile")
    config = folder / f"{CONFIG_NAME}.toml"
    shutil.copy(HERE / "tiny-config.toml", config)
    tiny = (HERE / "tiny-scenario.toml").read_text()
    assert 'name = "tiny"' in tiny
    scenario = folder / "hostile.toml"
    scenario.write_text(tiny.replace('name = "tiny"', f'name = "{SCENARIO_NAME}"'))
    broken = (HERE / "broken-scenario.toml").read_text()
    (folder / "broken.toml").write_text(broken.replace('name = "broken"', f'name = "{BROKEN_NAME}"')
                                        .replace('"no-such-simulator"', f'"{SIMULATOR}"'))
    out = folder / "out"
    result = evaluate([config], [scenario, folder / "broken.toml"], 1, out, jobs=1, progress=False, learning_seeds=2)
    assert len(result.failures) == 1 and SIMULATOR in str(result.failures[0]["error"])
    return out


def _check_names_are_text(page: str) -> ParsedPage:
    m = ParsedPage(page)
    assert {t for t, _ in m.tags} <= PAGE_TAGS, {t for t, _ in m.tags} - PAGE_TAGS
    assert not [(t, k) for t, a in m.tags for k in a if k.startswith("on")]
    assert m.scripts == []
    assert all(src.startswith("data:image/png;base64,") for src in m.attributes("img", "src"))
    text = "".join(m.text)
    for name in (CONFIG_NAME, SCENARIO_NAME, BROKEN_NAME, SIMULATOR):
        assert name in text, name
    assert f"<h2>{SCENARIO_NAME}</h2>" not in page
    return m


def test_hostile_names_in_the_evaluation_report_are_text_never_markup(hostile_evaluation):
    page = (hostile_evaluation / "report.html").read_text()
    m = _check_names_are_text(page)
    assert m.attributes("title", "id") == []
    assert f"{CONFIG_NAME} (1 seed(s))" in m.text  # a summary table's column head, as one text node
    assert SCENARIO_NAME in m.text and BROKEN_NAME in m.text  # the scenarios' headings and failed-job cells


@needs_chromium
def test_hostile_names_in_the_evaluation_report_run_no_script_in_chromium(hostile_evaluation, tmp_path):
    dom, console = render(hostile_evaluation / "report.html", tmp_path / "profile")
    assert console == []
    m = _check_names_are_text(dom)
    titles = [i for i, (t, _) in enumerate(m.tags) if t == "title"]
    assert len(titles) == 1 and "XSS" not in dom.split("</title>", 1)[0]
    assert "<title>loopwatch evaluation</title>" in dom
    assert len(m.attributes("img", "src")) == len(list((hostile_evaluation / "plots").glob("*.png")))
