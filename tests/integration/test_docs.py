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


CODE_REF = re.compile(r"(lerobot_rl2/[\w/]+\.py)(?::(\w+)(?:\.(\w+))?)?")


def _defined(tree, name: str):
    """The top-level class / function / assignment ``name`` of a module's AST, or None."""
    import ast

    for node in tree.body:
        if isinstance(node, (ast.ClassDef, ast.FunctionDef)) and node.name == name:
            return node
        targets = (
            node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) else []
        )
        if any(isinstance(t, ast.Name) and t.id == name for t in targets):
            return node
    return None


def test_every_test_file_the_docs_name_exists():
    named = {m for page in PAGES for m in re.findall(r"tests/[\w/]+\.py", page.read_text())}
    assert named and not [m for m in named if not (REPO / m).is_file()], sorted(named)


def test_every_code_reference_in_the_docs_exists():
    """``lerobot_rl2/<path>.py:Name[.member]`` in the README and docs/ names a file, a top-level name in it and a
    member of that class: the architecture map stays true when code moves."""
    import ast

    missing = []
    for page in PAGES:
        for path, name, member in CODE_REF.findall(page.read_text()):
            file = REPO / path
            if not file.is_file():
                missing.append(f"{page.name}: {path}")
                continue
            if not name:
                continue
            node = _defined(ast.parse(file.read_text()), name)
            if node is None:
                missing.append(f"{page.name}: {path}:{name}")
            elif member and not any(getattr(n, "name", None) == member for n in getattr(node, "body", [])):
                missing.append(f"{page.name}: {path}:{name}.{member}")
    assert not missing, missing
