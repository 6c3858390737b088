"""The docs stay true to the code: the README is one page that links every page of docs/, and
every configuration key is in the reference and every key there exists.  That every repository
path the pages (and docstrings) name exists: tests/test_doc_paths.py."""
from __future__ import annotations

import dataclasses
import re
from pathlib import Path

from rpf.common.config import RunConfig

REPO = Path(__file__).resolve().parents[1]


def _keys(obj, prefix: str = "") -> set[str]:
    out = set()
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        out |= _keys(value, f"{prefix}{f.name}.") if dataclasses.is_dataclass(value) else {prefix + f.name}
    return out


def test_the_readme_is_one_page_that_links_every_docs_page():
    readme = (REPO / "README.md").read_text()
    assert len(readme.splitlines()) <= 150
    for page in (REPO / "docs").glob("*.md"):
        assert f"docs/{page.name}" in readme, f"README does not point at docs/{page.name}"
    assert "../shared" not in readme


def test_the_configuration_reference_lists_every_key_and_only_keys_that_exist():
    text = (REPO / "docs" / "configuration.md").read_text()
    keys = _keys(RunConfig())
    listed = set(re.findall(r"^\| `([a-z_.]+)` \|", text, re.M))
    assert keys - listed == set(), f"docs/configuration.md lacks {sorted(keys - listed)}"
    assert listed - keys == set(), f"docs/configuration.md lists keys that do not exist: {sorted(listed - keys)}"

