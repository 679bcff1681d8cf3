"""Every config key has a reader: some module of kls_fusion (config.py apart) reads each leaf field.

A read is an attribute access ``<parent>.<leaf>`` whose base is the leaf's parent section: an
expression ending in the parent's name (``cfg.lidar.features.voxel``, ``lcfg.features.voxel``), a
name bound to it (``lidar = cfg.lidar``; ``def f(cfg: LidarConfig)``) or a constructor call.  The
parent is always checked, so a generic leaf name (``radius``, ``weight``) read off another object does
not count.  A key nothing reads is dead configuration: delete it, or add it to NOT_READ with the reason.
"""
from __future__ import annotations

import ast
import dataclasses
import typing
from pathlib import Path

from kls_fusion.config import Config, leaf_fields

PACKAGE = Path(__file__).resolve().parents[2] / "kls_fusion"
# keys without an attribute reader in kls_fusion, with the reason (none at present)
NOT_READ: dict[str, str] = {}


def _section_paths(cls: type = Config, prefix: str = "") -> dict[str, str]:
    """{class name: dotted path} of every (sub)section class."""
    out: dict[str, str] = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        ann = hints[f.name]
        if isinstance(ann, type) and dataclasses.is_dataclass(ann):
            out[ann.__name__] = prefix + f.name
            out.update(_section_paths(ann, prefix + f.name + "."))
    return out


CLASS_PATH = _section_paths()
SECTIONS = {f.name for f in dataclasses.fields(Config)}


def _final_name(e: ast.AST) -> str | None:
    if isinstance(e, ast.Name):
        return e.id
    if isinstance(e, ast.Attribute):
        return e.attr
    if isinstance(e, ast.Call):
        return _final_name(e.func)
    return None


class _Module:
    def __init__(self, tree: ast.Module) -> None:
        self.aliases: dict[str, str] = {}  # name or self.attr -> dotted section path
        for n in ast.walk(tree):
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for a in [*n.args.posonlyargs, *n.args.args, *n.args.kwonlyargs]:
                    path = self._annotated(a.annotation)
                    if path:
                        self.aliases[a.arg] = path
            elif isinstance(n, ast.AnnAssign):
                path = self._annotated(n.annotation)
                if path:
                    self.aliases[ast.unparse(n.target)] = path
        for _ in range(2):  # aliases of aliases
            for n in ast.walk(tree):
                if isinstance(n, ast.Assign) and len(n.targets) == 1:
                    path = self.resolve(n.value)
                    if path and isinstance(n.targets[0], (ast.Name, ast.Attribute)):
                        self.aliases.setdefault(ast.unparse(n.targets[0]), path)

    @staticmethod
    def _annotated(ann: ast.AST | None) -> str | None:
        if ann is None:
            return None
        text = ast.unparse(ann)
        for cls, path in CLASS_PATH.items():
            if cls in text.replace("'", " ").replace('"', " ").replace("|", " ").split():
                return path
        return None

    def resolve(self, e: ast.AST) -> str | None:
        """The dotted config path ``e`` evaluates to, when known."""
        if isinstance(e, ast.Call) and _final_name(e.func) in CLASS_PATH:
            return CLASS_PATH[_final_name(e.func)]  # type: ignore[index]
        if isinstance(e, ast.Call) and _final_name(e.func) == "getattr" and len(e.args) >= 2 \
                and isinstance(e.args[1], ast.Constant) and e.args[1].value in SECTIONS:
            return str(e.args[1].value)  # getattr(cfg, "extrinsics", cfg)
        if isinstance(e, ast.IfExp):  # inputs if inputs is not None else InputsConfig()
            return self.resolve(e.body) or self.resolve(e.orelse)
        key = ast.unparse(e)
        if key in self.aliases:
            return self.aliases[key]
        if isinstance(e, ast.Attribute):
            base = self.resolve(e.value)
            if base is not None:
                path = f"{base}.{e.attr}"
                return path if path in CLASS_PATH.values() else None
            if e.attr in SECTIONS and any(w in ast.unparse(e.value).lower() for w in ("cfg", "config")):
                return e.attr
        return None


def _reads() -> dict[str, set[str]]:
    """{leaf name: {parent path or parent name, ...}} over every attribute access in kls_fusion."""
    out: dict[str, set[str]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.name == "config.py" and path.parent == PACKAGE:
            continue
        tree = ast.parse(path.read_text())
        mod = _Module(tree)
        for n in ast.walk(tree):
            if isinstance(n, ast.Attribute):
                bases = out.setdefault(n.attr, set())
                resolved = mod.resolve(n.value)
                if resolved:
                    bases.add(resolved)
                name = _final_name(n.value)
                if name:
                    bases.add(name)
    return out


def test_every_config_key_has_a_reader() -> None:
    reads = _reads()
    unread = []
    for key, _ in leaf_fields(Config):
        parent, leaf = key.rsplit(".", 1)
        bases = reads.get(leaf, set())
        if parent not in bases and parent.rsplit(".", 1)[-1] not in bases and key not in NOT_READ:
            unread.append(key)
    assert unread == [], f"config keys nothing in kls_fusion reads: {unread}"


def test_the_reader_scan_checks_the_parent() -> None:
    tree = ast.parse("def f(cfg, lc: LidarConfig, spec):\n"
                     "    a = cfg.lidar.features.voxel\n    b = lc.min_range\n    c = spec.weight\n")
    mod = _Module(tree)
    attrs = {n.attr: n for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
    assert mod.resolve(attrs["voxel"].value) == "lidar.features"
    assert mod.resolve(attrs["min_range"].value) == "lidar"
    assert mod.resolve(attrs["weight"].value) is None  # gnss.floating.weight is not read by spec.weight
    assert set(NOT_READ) <= {key for key, _ in leaf_fields(Config)}
