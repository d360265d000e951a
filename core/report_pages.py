"""The HTML report pages (the fleet's and the evaluation's ``report.html``): one Jinja2
environment that renders the templates in ``core/templates/`` (package data).

A report is opened by engineers from files anyone in a fleet can name: engine folders,
recording files, signal columns, config and scenario names, fault names, error messages.
So no page is assembled with string formatting:

- the templates are rendered with ``autoescape=True``: every value is HTML-escaped in
  text and in (quoted) attributes, ``'`` and ``"`` included; only ``Markup`` made by
  a template (a chart) is inserted as is;
- a name in a URL (a fragment link to an engine's section) is percent-quoted first
  (the ``url_quote`` filter), then escaped;
- data for a page's script travel in one ``<script type="application/json">`` block made
  by ``json_script``: ``<``, ``>``, ``&``, U+2028 and U+2029 written as ``\\uXXXX``
  (what Django's ``json_script`` does), so no ``</script>`` or ``<!--`` in a name can
  end or hide the block; the script reads it with ``JSON.parse`` and inserts names with
  ``textContent`` / ``setAttribute`` only, never as markup.
"""

from __future__ import annotations

import functools
import json
from typing import Any
from urllib.parse import quote

from markupsafe import Markup

# the characters that could end or comment out a <script> block, or end a JavaScript
# string in older engines (U+2028, U+2029), as JSON \u escapes (Django's json_script)
_JSON_SCRIPT_ESCAPES = {ord("<"): "\\u003C", ord(">"): "\\u003E", ord("&"): "\\u0026",
                        0x2028: "\\u2028", 0x2029: "\\u2029"}


def json_for_script(value: Any) -> str:
    """``value`` as JSON that is inert inside an HTML ``<script>`` element (module docstring);
    ``JSON.parse`` of it gives ``value`` back. NaN and infinities are refused (not JSON)."""
    return json.dumps(value, allow_nan=False).translate(_JSON_SCRIPT_ESCAPES)


def json_script(value: Any, element_id: str) -> Markup:
    """A ``<script type="application/json" id="element_id">`` block holding ``value``."""
    return Markup('<script type="application/json" id="{}">{}</script>').format(
        element_id, Markup(json_for_script(value)))


def url_quote(value: Any) -> str:
    """A name as one URL component (every reserved character percent-quoted: ``/``, ``#``,
    ``?``, ``:`` too), for a link's fragment or a file name in ``href`` / ``src``."""
    return quote(str(value), safe="")


@functools.cache
def environment() -> Any:
    """The one Jinja2 environment of the report pages (autoescaping, undefined names refused)."""
    import jinja2

    env = jinja2.Environment(loader=jinja2.PackageLoader("loopwatch", "templates"), autoescape=True,
                             undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)
    env.filters["url_quote"] = url_quote
    env.filters["json_script"] = json_script
    return env


def render(template: str, **context: Any) -> Markup:
    """``core/templates/<template>`` rendered with ``context`` (every value escaped)."""
    return Markup(environment().get_template(template).render(**context))
