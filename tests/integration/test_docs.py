"""The README and docs/: a README a user can read in one sitting, and every relative link in them resolves."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PAGES = [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md")), REPO / "lerobot_rl2" / "configs" / "README.md"]
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def test_readme_fits_its_budget():
    assert len((REPO / "README.md").read_text().splitlines()) <= 250


def test_every_relative_link_resolves():
    broken = []
    for page in PAGES:
        for target in LINK.findall(page.read_text()):
            if re.match(r"[a-z]+://", target):
                continue
            if not (page.parent / target).exists():
                broken.append(f"{page.relative_to(REPO)} -> {target}")
    assert not broken, broken


def test_docs_name_no_scratch_paths():
    """Published pages point at the repository or at placeholders, never at a machine's scratch folders."""
    hits = [str(p.relative_to(REPO)) for p in PAGES if re.search(r"(?<![\w<])/(tmp|work|home)/", p.read_text())]
    assert not hits, hits
