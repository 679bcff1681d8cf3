"""The package's layers (docs: README "Layout"): no module imports a layer above its own, and the ROS
adapters depend on the data contract alone."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# top to bottom; the entry points (cli, commands) may import everything; the simulator and the synthetic
# runs with exact truth (sim) build test data from any layer and only the commands import them
ORDER = ["cli", "commands", "sim", "nodes", "transport", "campaign", "pipeline", "live", "estimation", "lidar", "evaluation",
         "io", "msg_adapters", "geometry", "types", "errors", "version"]
SAME_LAYER = {"config": "io"}  # loading and checking the config file (CRS, ...) is I/O


def _layer(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] == "msg_adapters":
        return "msg_adapters"
    if parts[0] != "kls_fusion" or len(parts) < 2:
        return None
    return SAME_LAYER.get(parts[1], parts[1])


def _imports(path: Path) -> list[str]:
    out: list[str] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append(node.module)
        elif isinstance(node, ast.Import):
            out.extend(a.name for a in node.names)
    return out


def _modules() -> list[Path]:
    return sorted(p for d in ("kls_fusion", "msg_adapters") for p in (ROOT / d).rglob("*.py"))


@pytest.mark.parametrize("path", _modules(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_import_from_a_layer_above(path: Path) -> None:
    rel = path.relative_to(ROOT).with_suffix("")
    own = _layer(".".join(rel.parts))
    if own not in ORDER:
        return  # __init__ / __main__ of the package
    above = [m for m in _imports(path) if (lay := _layer(m)) in ORDER and ORDER.index(lay) < ORDER.index(own)]
    assert not above, f"{rel}: layer {own} imports {above} from above it"


def test_msg_adapters_depend_on_the_data_contract_only() -> None:
    for path in sorted((ROOT / "msg_adapters").rglob("*.py")):
        core = [m for m in _imports(path) if m.startswith("kls_fusion")]
        assert set(core) <= {"kls_fusion.types"}, f"{path.name} imports {core}"


def test_an_upward_import_is_found(tmp_path: Path) -> None:
    bad = tmp_path / "m.py"
    bad.write_text("from kls_fusion.pipeline.process import process\nimport numpy\n")
    assert "kls_fusion.pipeline.process" in _imports(bad)
    assert ORDER.index("pipeline") < ORDER.index("io")
