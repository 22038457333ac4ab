"""`modquad-gcs`: the ground-station command line. Each subcommand lives in gcs/commands/."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import Any

from planner.errors import InputError

# Subcommand modules; each defines `register(subparsers)` which adds its parser and sets
# `func` (taking the parsed args, returning an exit code).
COMMAND_MODULES = (
    "gcs.commands.plan",
    "gcs.commands.validate",
    "gcs.commands.fleet",
    "gcs.commands.reconfigure_plan",
    "gcs.commands.assemble",
    "gcs.commands.reconfigure",
    "gcs.commands.abort",
    "gcs.commands.demo",
    "gcs.commands.keys",
    "gcs.commands.resume",
    "gcs.commands.view",
    "gcs.commands.replay",
)

EXIT_BAD_INPUT = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit code 2, like every bad input here
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")

    def _get_values(self, action: argparse.Action, arg_strings: list[str]) -> Any:
        # `--opt=--`: argparse drops the "--" and hands the option an empty list instead
        if action.nargs is None and action.option_strings and arg_strings == ["--"]:
            self.error(f"argument {'/'.join(action.option_strings)}: expected one argument")
        return super()._get_values(action, arg_strings)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="modquad-gcs",
        description="ModQuad-Vi ground station: plan, validate and run modular-multirotor assembly.",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"modquad-gcs: error: {' '.join(str(exc).split())}", file=sys.stderr)  # one line
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("modquad-gcs: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
