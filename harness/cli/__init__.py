"""The `pointuv` command line: one module per subcommand, each a thin layer over a library call.

`harness.cli.main` builds the parser from the command modules (plain imports, `--help` order)
and is the console script's entry point (`pointuv`, `python -m harness.cli`). A command module
declares its parser in `add_command(subparsers)` and runs in `run(args) -> int`; it turns the
parsed flags into typed arguments of a function of `pointuv`, `eval` or `harness`, which know
nothing of argparse. The flags every config-reading command shares come from
`harness.cli.options`.

Command modules import what they run at the top, like every other module: the parser's choices,
defaults and descriptions come from the library that owns them, so building the parser loads
the library. That is why `main` imports only the module of the command it runs, and
`pointuv --help` none (`harness.cli.main.COMMANDS` names each command's module and help line).
"""
