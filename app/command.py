"""The ``herd`` console script: the core's headless subcommands plus the explorer's.

It lives in the app because the core never imports the app; ``python -m herd_core.cli``
alone offers the headless commands (transfer, eval, export).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from herd_core import cli as core_cli


def _passthrough(entry: str) -> tuple[Callable[[argparse.ArgumentParser], None],
                                      Callable[[argparse.Namespace], int]]:
    """A subcommand whose options are parsed by an ``app.cli`` entry point."""

    def add_arguments(p: argparse.ArgumentParser) -> None:
        p.add_argument("args", nargs=argparse.REMAINDER, help="see `herd <command> -- --help`")

    def run(args: argparse.Namespace) -> int:
        from app import cli  # imports viser only when the explorer is asked for

        rest = [a for a in args.args if a != "--"] if args.args[:1] == ["--"] else args.args
        return int(getattr(cli, entry)(rest) or 0)

    return add_arguments, run


COMMANDS: dict[str, core_cli.Command] = {
    **core_cli.COMMANDS,
    "view": ("start the evolution explorer in the browser", *_passthrough("view_main")),
    "record": ("record offline teaching scenes (.viser + standalone HTML)",
               *_passthrough("record_main")),
}


def main(argv: Sequence[str] | None = None) -> int:
    return core_cli.main(argv, COMMANDS)


if __name__ == "__main__":
    sys.exit(main())
