"""`pointuv` loads only the command it runs: `pointuv --help` lists every command without
importing any command module (nor torch), and the parser of one command built alone is the one
the full parser holds."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import pytest

from harness.cli.main import COMMANDS, build_parser, help_parser, main
from tests.cli.test_cli_parser import dump
from tests.locations import REPO


def _subparsers(p: argparse.ArgumentParser) -> argparse._SubParsersAction:
    return next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))


def test_help_lists_every_command_of_the_full_parser_with_its_line():
    full = build_parser()
    assert help_parser().format_help() == full.format_help()
    assert list(_subparsers(full).choices) == list(COMMANDS)


@pytest.mark.parametrize("command", list(COMMANDS))
def test_a_command_built_alone_is_the_one_of_the_full_parser(command):
    alone = _subparsers(build_parser([command])).choices[command]
    assert dump(alone) == dump(_subparsers(build_parser()).choices[command])


def test_help_imports_no_command_module():
    code = (
        "import io, sys, contextlib, json\n"
        "from harness.cli.main import main\n"
        "with contextlib.redirect_stdout(io.StringIO()) as out:\n"
        "    rc = main(['--help'])\n"
        "heavy = ('torch', 'harness.cli.', 'eval', 'baselines')\n"
        "loaded = sorted(m for m in sys.modules if m == 'torch' or m.startswith(heavy[1:]))\n"
        "print(json.dumps({'rc': rc, 'loaded': loaded, 'help': out.getvalue()}))\n"
    )
    run = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    got = json.loads(run.stdout)
    assert got["rc"] == 0
    assert got["loaded"] == ["harness.cli.main"]
    assert "regress" in got["help"] and "import-checkpoint" in got["help"]


def test_an_unknown_command_is_refused_with_every_choice(capsys):
    with pytest.raises(SystemExit) as e:
        main(["nosuch"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'nosuch'" in err and "'regress'" in err
