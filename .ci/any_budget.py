"""No new ``Any`` in the annotations of kls_fusion/: a per-module budget.

    python .ci/any_budget.py            # check against .ci/any_budget.json (exit 1 when a module exceeds it)
    python .ci/any_budget.py --update   # write the current counts as the budget

Counts, per module (dotted name), the ``Any`` in annotations found by the AST: argument and return
annotations, annotated assignments (dataclass fields included) and string annotations inside them;
``Any`` and ``typing.Any`` / ``t.Any`` both count.  A module missing from the budget has a budget of 0.
A module below its budget passes (run ``--update`` to lower the budget and keep the gain).
"""
from __future__ import annotations

import argparse
import ast
import json
import sys
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "kls_fusion"
BUDGET = Path(__file__).resolve().with_name("any_budget.json")


def _annotations(tree: ast.AST) -> Iterator[ast.expr]:
    """Every annotation expression of a module."""
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            args = node.args
            for a in [*args.posonlyargs, *args.args, *args.kwonlyargs, args.vararg, args.kwarg]:
                if a is not None and a.annotation is not None:
                    yield a.annotation
            if node.returns is not None:
                yield node.returns
        elif isinstance(node, ast.AnnAssign):
            yield node.annotation


def _any_lines(annotation: ast.expr) -> Iterator[int]:
    """The line of every ``Any`` in one annotation (string annotations parsed)."""
    for node in ast.walk(annotation):
        if isinstance(node, ast.Name) and node.id == "Any":
            yield node.lineno
        elif isinstance(node, ast.Attribute) and node.attr == "Any":
            yield node.lineno
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            try:
                inner = ast.parse(node.value, mode="eval").body
            except SyntaxError:
                continue
            yield from (node.lineno for _ in _any_lines(inner))


def any_lines(path: Path) -> list[int]:
    """Lines of the ``Any`` in the annotations of one source file (one entry per occurrence)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    return sorted(line for ann in _annotations(tree) for line in _any_lines(ann))


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def count(root: Path = ROOT, package: str = PACKAGE) -> dict[str, list[int]]:
    """Module name -> lines of its ``Any`` annotations (modules with none left out)."""
    out: dict[str, list[int]] = {}
    for path in sorted((root / package).rglob("*.py")):
        lines = any_lines(path)
        if lines:
            out[module_name(path, root)] = lines
    return out


def check(counts: dict[str, list[int]], budget: dict[str, int]) -> list[str]:
    """One message per module whose count exceeds its budget."""
    return [f"{mod}: {len(lines)} Any in annotations, budget {budget.get(mod, 0)} (lines {', '.join(map(str, lines))})"
            for mod, lines in sorted(counts.items()) if len(lines) > budget.get(mod, 0)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--update", action="store_true", help="write the current counts as the budget")
    ap.add_argument("--root", type=Path, default=ROOT, help="the repository root")
    ap.add_argument("--budget", type=Path, default=BUDGET, help="the budget file")
    args = ap.parse_args(argv)
    counts = count(args.root)
    if args.update:
        args.budget.write_text(json.dumps({m: len(v) for m, v in sorted(counts.items())}, indent=1) + "\n")
        print(f"any_budget: {sum(map(len, counts.values()))} Any in {len(counts)} modules written to {args.budget}")
        return 0
    if not args.budget.exists():
        print(f"any_budget: no budget file {args.budget} (create it with --update)", file=sys.stderr)
        return 1
    budget = json.loads(args.budget.read_text())
    over = check(counts, budget)
    for msg in over:
        print(f"any_budget: {msg}", file=sys.stderr)
    if over:
        print("any_budget: annotate with real types (np.ndarray, dataclasses, Protocols) instead of Any",
              file=sys.stderr)
        return 1
    below = [m for m, b in budget.items() if len(counts.get(m, [])) < b]
    total = sum(map(len, counts.values()))
    note = f"; {len(below)} modules below their budget (--update lowers it)" if below else ""
    print(f"any_budget: {total} Any in annotations of {len(counts)} modules, none above its budget{note}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
