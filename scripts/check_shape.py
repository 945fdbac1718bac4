"""Layout budget of the package: modules over ~400 lines and functions over ~60 (docstrings included), listed
largest first. Exits 1 when any is over: ``python scripts/check_shape.py [--modules 400] [--functions 60]``."""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "lerobot_rl2"


def over_budget(module_lines: int, function_lines: int) -> list[str]:
    """One line per module or function of the package over its budget."""
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        text = path.read_text()
        rel = path.relative_to(PACKAGE.parent)
        n = len(text.splitlines())
        if n > module_lines:
            out.append(f"{rel}: {n} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                size = node.end_lineno - node.lineno + 1
                if size > function_lines:
                    out.append(f"{rel}:{node.lineno} {node.name}: {size} lines")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--modules", type=int, default=400)
    parser.add_argument("--functions", type=int, default=60)
    args = parser.parse_args()
    over = over_budget(args.modules, args.functions)
    print("\n".join(over) if over else "every module and function is within budget")
    sys.exit(1 if over else 0)


if __name__ == "__main__":
    main()
