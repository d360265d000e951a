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
