"""specs/ stays true: the generated stage reference matches the registered stages."""

from __future__ import annotations

from loopwatch.cli import plugins_markdown
from shared_paths import SPECS


def test_specs_stage_reference_is_up_to_date_with_the_registered_stages(registry):
    expected = plugins_markdown(registry)
    actual = (SPECS / "stages.md").read_text(encoding="utf-8")
    assert actual == expected, "regenerate with: loopwatch plugins --markdown > specs/stages.md"


def test_every_bundled_spec_document_is_linked_from_the_specs_index():
    index = (SPECS / "README.md").read_text(encoding="utf-8")
    for doc in sorted(SPECS.glob("*.md")):
        if doc.name != "README.md":
            assert f"({doc.name})" in index, f"specs/README.md does not link {doc.name}"
