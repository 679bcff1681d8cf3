"""The ``Any`` budget checker (.ci/any_budget.py) on a small package with known counts."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _checker() -> ModuleType:
    spec = importlib.util.spec_from_file_location("any_budget", ROOT / ".ci" / "any_budget.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


SOURCE = '''
from __future__ import annotations
import typing
from typing import Any

def f(x: Any, *args: Any, y: dict[str, Any] | None = None, **kw: "list[Any]") -> typing.Any:
    z: Any = x            # annotated assignment: counts
    w = typing.cast(Any, z)  # not an annotation: does not count
    return w

class C:
    field: tuple[Any, Any]
    def m(self) -> int:
        return 1
'''


@pytest.fixture()
def package(tmp_path: Path) -> Path:
    pkg = tmp_path / "kls_fusion"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from typing import Any\nX: Any = 1\n")
    (pkg / "sub" / "mod.py").write_text(SOURCE)
    return tmp_path


def test_counts_every_any_in_annotations(package: Path) -> None:
    counts = _checker().count(package)
    # x, *args, y, **kw (string), return, z, field twice
    assert {m: len(v) for m, v in counts.items()} == {"kls_fusion.sub.mod": 8, "kls_fusion.sub": 1}
    assert counts["kls_fusion.sub.mod"][0] == 6  # line of f's signature


def test_fails_above_the_budget_and_passes_at_or_below(package: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ab = _checker()
    budget = package / "budget.json"
    assert ab.main(["--root", str(package), "--budget", str(budget)]) == 1  # no budget file
    assert ab.main(["--root", str(package), "--budget", str(budget), "--update"]) == 0
    assert json.loads(budget.read_text()) == {"kls_fusion.sub": 1, "kls_fusion.sub.mod": 8}
    assert ab.main(["--root", str(package), "--budget", str(budget)]) == 0
    # one more Any in one module, one module new: both reported
    mod = package / "kls_fusion" / "sub" / "mod.py"
    mod.write_text(SOURCE + "\ndef g(a: Any) -> None: ...\n")
    (package / "kls_fusion" / "new.py").write_text("from typing import Any\ndef h() -> Any: ...\n")
    capsys.readouterr()
    assert ab.main(["--root", str(package), "--budget", str(budget)]) == 1
    err = capsys.readouterr().err
    assert "kls_fusion.sub.mod: 9 Any in annotations, budget 8" in err
    assert "kls_fusion.new: 1 Any in annotations, budget 0 (lines 2)" in err
    # fewer than the budget passes
    mod.write_text("def g(a: int) -> None: ...\n")
    (package / "kls_fusion" / "new.py").unlink()
    assert ab.main(["--root", str(package), "--budget", str(budget)]) == 0


def test_the_committed_budget_holds() -> None:
    ab = _checker()
    assert ab.main([]) == 0
