"""Pages rendered by headless Chromium (the reports' browser tests), and the markup a
page holds as html.parser reads it. The browser tests skip where Chromium is absent
(`.ci/run` installs the Debian package `chromium`)."""

from __future__ import annotations

import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest

CHROMIUM = next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="Chromium not found (Debian: apt-get install chromium): "
                                                             "the report is not rendered")


def render(page: Path, profile: Path, query: str = "") -> tuple[str, list[str]]:
    """(the DOM after the page's scripts ran, the console lines Chromium logged)."""
    proc = subprocess.run([CHROMIUM, "--headless", "--disable-gpu", "--no-sandbox", "--no-first-run",
                           f"--user-data-dir={profile}", "--enable-logging=stderr", "--v=0",
                           "--dump-dom", page.resolve().as_uri() + query],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    console = [line for line in proc.stderr.splitlines() if ":CONSOLE" in line or "Uncaught" in line]
    return proc.stdout, console


class ParsedPage(HTMLParser):
    """A page's elements and text as a browser's tokeniser sees them: ``tags`` (name,
    attributes) in document order, ``text`` the text nodes (character references decoded),
    ``scripts`` the raw content of each ``<script>`` element with its attributes."""

    def __init__(self, page: str):
        super().__init__(convert_charrefs=True)
        self.tags: list[tuple[str, dict[str, str | None]]] = []
        self.text: list[str] = []
        self.scripts: list[tuple[dict[str, str | None], str]] = []
        self._script: dict[str, str | None] | None = None
        self.feed(page)
        self.close()

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))
        if tag == "script":
            self._script = dict(attrs)
            self.scripts.append((self._script, ""))

    def handle_endtag(self, tag):
        if tag == "script":
            self._script = None

    def handle_data(self, data):
        if self._script is not None:
            attrs, text = self.scripts[-1]
            self.scripts[-1] = (attrs, text + data)
        else:
            self.text.append(data)

    def handle_comment(self, data):
        self.tags.append(("!--", {"text": data}))

    def attributes(self, tag: str, name: str) -> list[str | None]:
        """The values of attribute ``name`` of every ``tag`` element, in document order."""
        return [a.get(name) for t, a in self.tags if t == tag and name in a]


#: appended to a copy of a page: its document height as laid out, then with every
#: <details> opened (what the folded sections hold), written into the DOM for --dump-dom
_HEIGHT_PROBE = ("<script>(function(){var d=document.documentElement;"
                 "d.setAttribute('data-probe-height',String(d.scrollHeight));"
                 "document.querySelectorAll('details').forEach(function(x){x.open=true;});"
                 "d.setAttribute('data-probe-open-height',String(d.scrollHeight));})();</script>")


def page_height(page: Path, profile: Path, width: int = 1280) -> tuple[int, int, str, list[str]]:
    """(document height in CSS pixels in a ``width``-wide window, the height with every
    ``<details>`` open, the DOM after the probe (every ``<details>`` open), the console
    lines). Measured on a copy of the page with a probe script run after the page's own."""
    import re

    copy = page.with_name(f".height-probe-{page.name}")
    text = page.read_text(encoding="utf-8")
    at = text.rindex("</body>")
    copy.write_text(text[:at] + _HEIGHT_PROBE + text[at:], encoding="utf-8")
    try:
        proc = subprocess.run([CHROMIUM, "--headless", "--disable-gpu", "--no-sandbox", "--no-first-run",
                               f"--user-data-dir={profile}", "--enable-logging=stderr", "--v=0", "--hide-scrollbars",
                               f"--window-size={width},900", "--dump-dom", copy.resolve().as_uri()],
                              capture_output=True, text=True, timeout=120)
    finally:
        copy.unlink()
    assert proc.returncode == 0, proc.stderr[-2000:]
    console = [line for line in proc.stderr.splitlines() if ":CONSOLE" in line or "Uncaught" in line]
    closed = int(re.search(r'data-probe-height="(\d+)"', proc.stdout).group(1))
    opened = int(re.search(r'data-probe-open-height="(\d+)"', proc.stdout).group(1))
    return closed, opened, proc.stdout, console


def screenshot(page: Path, png: Path, profile: Path, width: int = 1280, height: int = 2400) -> Path:
    """A PNG of the top ``height`` pixels of the page in a ``width``-wide window (for a person to look at)."""
    proc = subprocess.run([CHROMIUM, "--headless", "--disable-gpu", "--no-sandbox", "--no-first-run",
                           f"--user-data-dir={profile}", "--hide-scrollbars", f"--window-size={width},{height}",
                           f"--screenshot={png}", page.resolve().as_uri()], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and png.is_file(), proc.stderr[-2000:]
    return png
