"""The ``edgeroute`` command line. Each command group lives in ``service/commands/<group>.py``
and exposes ``register(subparsers)``; handlers return an exit code.

User errors (``EdgerouteError``) print as one line on stderr and exit 2, with no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from models.errors import EdgerouteError

COMMAND_MODULES = (
    "service.commands.scenario",
    "service.commands.bridge",
    "service.commands.train",
    "service.commands.evaluate",
    "service.commands.fleet",
    "service.commands.drivers",
    "service.commands.serve",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="edgeroute", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except EdgerouteError as exc:
        print(f"edgeroute: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
