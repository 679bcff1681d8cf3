"""The command line's own behaviour: --version, exit codes of the error classes."""
from __future__ import annotations

import re

import pytest

from kls_fusion import __version__, errors
from kls_fusion.cli import main


def test_version_names_the_package_version_and_the_commit(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith(f"kls-fusion {__version__}")
    assert re.fullmatch(rf"kls-fusion {re.escape(__version__)}( \(commit [0-9a-f]{{12}}(\+dirty)?\))?", out)


@pytest.mark.parametrize(("cls", "code"), [(errors.ConfigError, 1), (errors.DataError, 1), (errors.QualityError, 3),
                                           (errors.EstimationError, 3), (errors.OutputError, 4)])
def test_each_error_class_ends_the_command_with_its_exit_code(monkeypatch: pytest.MonkeyPatch,
                                                              capsys: pytest.CaptureFixture[str],
                                                              cls: type[errors.KlsError], code: int) -> None:
    import kls_fusion.commands.info as info

    def fail(args: object) -> int:
        raise cls("what went wrong, naming the key")

    monkeypatch.setattr(info, "run", fail)
    assert main(["info", "some.bag"]) == code
    err = capsys.readouterr().err
    assert "kls-fusion info: error: what went wrong, naming the key" in err
    assert "Traceback" not in err
