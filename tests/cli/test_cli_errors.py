"""Errors by type: the command line prints a `PointUVError` (bad input, bad config, bad file) as one
line with its exit code, and lets anything else, a plain `ValueError` included, through as a
traceback, wherever it was raised; the checks users can trip raise the project's error types."""

from __future__ import annotations

import pytest

from harness.cli import methods
from harness.cli.main import expected_failure, main
from pointuv.diffusion.schedule import linear_betas
from pointuv.errors import InputDataError, MissingInputError, PointUVError, SettingError
from pointuv.precision import check_precision


def _failing(monkeypatch, error: BaseException) -> None:
    """`pointuv methods` raising `error` (its parser picks up the module's `run` when built)."""

    def run(args):
        raise error

    monkeypatch.setattr(methods, "run", run)


def test_a_project_error_is_one_line_with_its_exit_code(monkeypatch, capsys):
    _failing(monkeypatch, SettingError("eval.views=0: must be >= 1"))
    assert main(["methods"]) == 2
    assert capsys.readouterr().err == "pointuv methods: error: eval.views=0: must be >= 1\n"

    class Refused(PointUVError):
        exit_code = 3

    _failing(monkeypatch, Refused("x.json: refused"))
    assert main(["methods"]) == 3
    assert capsys.readouterr().err == "pointuv methods: error: x.json: refused\n"


def test_a_plain_value_error_is_a_bug_even_from_our_own_code(monkeypatch):
    """No traceback inspection: where the ValueError was raised does not matter, its type does."""
    _failing(monkeypatch, ValueError("a check only a caller's mistake can trip"))
    with pytest.raises(ValueError, match="only a caller's mistake"):
        main(["methods"])
    assert expected_failure(ValueError("x")) is None
    assert expected_failure(FileNotFoundError("x: not found")) is None  # no errno: not the environment's
    assert expected_failure(MissingInputError("x: not found")) == "x: not found"


def test_user_facing_checks_raise_the_project_types():
    with pytest.raises(SettingError, match="bench.precision='fp8'"):
        check_precision("fp8", False)
    with pytest.raises(SettingError, match="linear_betas: T=0"):
        linear_betas(0)
    # still the builtin a caller may catch
    assert issubclass(SettingError, ValueError) and issubclass(InputDataError, ValueError)
    assert issubclass(MissingInputError, FileNotFoundError)


def test_a_missing_input_is_one_line(tmp_path, capsys):
    assert main(["cache", str(tmp_path / "nowhere")]) == 2
    assert capsys.readouterr().err == f"pointuv cache: error: {tmp_path / 'nowhere'}: cache folder not found\n"
