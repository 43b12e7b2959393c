"""`pointuv --help` keeps its subcommands and flags: the parser (every subcommand, every option
string, its default, choices, nargs, metavar, type, whether it is required, and its help) against
tests/fixtures/cli_parser.json, a dump of the parser as it was before the command line moved
into `harness/cli/`. The differences the move made on purpose are listed in `EXPECTED`, nowhere
else; anything else that differs fails."""

from __future__ import annotations

import argparse
import json

from harness.cli.main import build_parser
from harness.cli.options import SET_HELP, SET_METAVAR
from harness.regress import DEFAULT_METRICS
from tests.locations import FIXTURES, REPO

GOLDEN = FIXTURES / "cli_parser.json"


def _value(v):
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    if isinstance(v, (list, tuple)):
        return [_value(x) for x in v]
    # a default inside the checkout (configs/...) is compared relative to it, wherever it lies
    return repr(v).replace(str(REPO), "<repo>")


def dump(p: argparse.ArgumentParser) -> dict:
    """The parser as JSON: its options in declaration order, and each subcommand's parser."""
    out: dict = {"prog": p.prog, "actions": []}
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            out["subcommands_order"] = list(a.choices)
            out["subcommand_help"] = {c.dest: c.help for c in a._choices_actions}
            out["subcommands"] = {name: dump(sp) for name, sp in a.choices.items()}
            continue
        out["actions"].append(
            {
                "dest": a.dest,
                "option_strings": a.option_strings,
                "default": _value(a.default),
                "choices": _value(list(a.choices) if a.choices is not None else None),
                "nargs": _value(a.nargs),
                "required": a.required,
                "metavar": _value(a.metavar),
                "type": getattr(a.type, "__name__", repr(a.type)) if a.type else None,
                "action": type(a).__name__,
                "help": a.help,
            }
        )
    return out


def expected_changes(golden: dict) -> dict:
    """The golden parser with the intended differences applied:

    - `--set` is declared once (`harness.cli.options.add_config_options`), so every command
      shows the same metavar and help (before: 2 metavars, 5 help texts over 11 parsers);
    - `bench --config` is required like the other required options, so its default is
      argparse.SUPPRESS, as theirs is (before: None, never used since the option is required);
    - numeric options are parsed in their interval (`NUMERIC_TYPES`: `--sigma nan`, `--bootstrap -5`
      are refused), and the commands that write one output file take `--overwrite` (`OVERWRITE`);
    - `regress --metrics` lists the diagnostics against the GT too (`harness.regress.DEFAULT_METRICS`);
    - `compare` also shows the diagnostics and its `--bootstrap` defaults to the gate's resamples;
    - the gate's settings are the `gate:` section: `regress --sigma` and `compare --bootstrap` name
      `gate.sigma` and `gate.resamples` (before: `bench.tolerance_sigma`, `bench.gate_bootstrap`).

    Option order within a subcommand is not compared (`--set` now sits beside `--config`)."""
    golden = json.loads(json.dumps(golden))
    for name, sub in golden["subcommands"].items():
        for a in sub["actions"]:
            if a["option_strings"] == ["--set"]:
                a["metavar"], a["help"] = SET_METAVAR, SET_HELP
            if name == "bench" and a["option_strings"] == ["--config"]:
                a["default"] = argparse.SUPPRESS
            for opt in a["option_strings"]:
                a["type"] = NUMERIC_TYPES.get((name, opt), a["type"])
            if name == "compare" and a["option_strings"] == ["--bootstrap"]:
                a["help"] = COMPARE_BOOTSTRAP_HELP
            if name == "regress" and a["option_strings"] == ["--metrics"]:
                a["default"] = DEFAULT_METRICS
            if name == "regress" and a["option_strings"] == ["--sigma"]:
                a["help"] = REGRESS_SIGMA_HELP
        if name in OVERWRITE:
            sub["actions"].append(
                {
                    "dest": "overwrite",
                    "option_strings": ["--overwrite"],
                    "default": False,
                    "choices": None,
                    "nargs": 0,
                    "required": False,
                    "metavar": None,
                    "type": None,
                    "action": "_StoreTrueAction",
                    "help": OVERWRITE[name],
                }
            )
    golden["subcommand_help"]["compare"] = COMPARE_HELP
    return golden


NUMERIC_TYPES = {
    ("compare", "--bootstrap"): "count",
    ("compare", "--seed"): "count",
    ("evaluate", "--tolerance"): "non_negative_float",
    ("evaluate", "--bootstrap"): "count",
    ("metrics", "--bootstrap"): "count",
    ("prepare", "--workers"): "positive_int",
    ("regress", "--sigma"): "non_negative_float",
    ("render", "--sample"): "count",
    ("sample", "--samples"): "positive_int",
    ("sample", "--seed"): "count",
    ("sample", "--t-c"): "fraction",
    ("sample", "--sample-steps"): "positive_int",
    ("sample", "--style"): "count",
    ("sample", "--batch-size"): "positive_int",
    ("toyset", "--workers"): "positive_int",
    ("train", "--steps"): "positive_int",
}
OVERWRITE = {
    "evaluate": "replace an existing --json file that is not an evaluation file pointuv wrote",
    "regress": "replace an existing --junit / --out file that the gate did not write",
    "info": "replace an existing --json file pointuv did not write",
    "metrics": "replace an existing --json file pointuv did not write",
}


# `compare` shows the diagnostics and draws the gate's resamples (docs/regression-gate.md)
COMPARE_HELP = "paired A - B of FID / KID / LPIPS and the diagnostics between two runs on the same protocol and meshes"
COMPARE_BOOTSTRAP_HELP = "paired resamples; None = run A's gate.resamples (the regression gate's: the same interval)"
REGRESS_SIGMA_HELP = "override gate.sigma (unpaired rows only)"


def _by_option(sub: dict) -> dict:
    return {tuple(a["option_strings"]) or (a["dest"],): a for a in sub["actions"]}


def test_the_parser_is_the_golden_one_but_for_the_listed_changes():
    golden, now = expected_changes(json.loads(GOLDEN.read_text())), dump(build_parser())
    assert now["subcommands_order"] == golden["subcommands_order"]
    assert len(now["subcommands_order"]) == 16
    assert now["subcommand_help"] == golden["subcommand_help"]
    assert _by_option(now) == _by_option(golden)
    for name in golden["subcommands_order"]:
        assert _by_option(now["subcommands"][name]) == _by_option(golden["subcommands"][name]), name


def test_the_golden_file_is_the_parser_before_the_move():
    """The changes listed are real (so the list is not stale): the golden file has the old `--set`
    help texts and metavars, and the new parser has one of each."""
    golden = json.loads(GOLDEN.read_text())
    sets = [a for s in golden["subcommands"].values() for a in s["actions"] if a["option_strings"] == ["--set"]]
    assert len(sets) == 11 and len({a["help"] for a in sets}) == 5 and len({a["metavar"] for a in sets}) == 2
    now = dump(build_parser())
    sets = [a for s in now["subcommands"].values() for a in s["actions"] if a["option_strings"] == ["--set"]]
    assert len(sets) == 11 and {(a["metavar"], a["help"]) for a in sets} == {(SET_METAVAR, SET_HELP)}
