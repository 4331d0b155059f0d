"""Every file the README and docs/*.md point at exists in the repository.

Two kinds of reference are checked: markdown links ``[text](target)`` (relative to the document,
as a renderer resolves them; web addresses and in-page anchors are left alone) and code spans
that name a repository path (```docs/x.md```, ```tools/sim```, ```hal/links.py```: relative to
the repository root, the documents' convention). A code span is taken for a path only when it
starts with one of the repository's top-level folders and has no spaces, globs or placeholders,
so a command line or an example such as ``hal/<x>/`` is not mistaken for one.
"""

from __future__ import annotations

import re

import pytest

from tests.conftest import REPO_ROOT

DOCUMENTS = sorted([REPO_ROOT / "README.md", *(REPO_ROOT / "docs").glob("*.md")])
TOP_LEVEL = ("stewartd/", "hal/", "tools/", "tests/", "config/", "docs/", "systemd/")
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
CODE = re.compile(r"`([^`\s]+)`")


def _references(text: str) -> tuple[list[str], list[str]]:
    links = [t for t in LINK.findall(text) if not re.match(r"[a-z]+:|#", t)]
    spans = [
        t.split("#")[0].split(":")[0].rstrip(".,;")
        for t in CODE.findall(text)
        if t.startswith(TOP_LEVEL) and not re.search(r"[<>*{}\[\]|$]|\.\.\.", t)
    ]
    return links, spans


@pytest.mark.parametrize("doc", DOCUMENTS, ids=lambda p: p.name)
def test_every_path_a_document_names_exists(doc):
    links, spans = _references(doc.read_text())
    missing = [t for t in links if not (doc.parent / t.split("#")[0]).exists()]
    missing += [t for t in spans if not (REPO_ROOT / t).exists()]
    assert not missing, f"{doc.relative_to(REPO_ROOT)} names files that do not exist: {missing}"


def test_the_checker_sees_references():
    """The patterns find what they should (so that an empty result means no broken paths)."""
    links, spans = _references(
        "see [a](docs/a.md), [web](https://x.org), [here](#top), `tools/sim`, "
        "`hal/<x>/`, `stewartd --config config/x.toml`, `tests/a.py::test_b`"
    )
    assert links == ["docs/a.md"]
    assert spans == ["tools/sim", "tests/a.py"]
