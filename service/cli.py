"""The ``edgeroute`` command line. Each command group lives in ``service/commands/<group>.py``
and exposes ``register(subparsers)``; handlers return an exit code.

User errors (``EdgerouteError``) print as one line on stderr and exit 2, with no traceback.

Each group is named after its module. When the first argument names a group, only that
module is imported, so e.g. ``edgeroute drivers profile`` starts without torch (which
``train`` and ``evaluate`` import for their defaults); anything else (``--help``, a typo)
builds the full parser.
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


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command group, or of group ``only`` alone."""
    parser = argparse.ArgumentParser(prog="edgeroute", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        if only is None or name.rsplit(".", 1)[1] == only:
            importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    groups = {name.rsplit(".", 1)[1] for name in COMMAND_MODULES}
    args = build_parser(argv[0] if argv and argv[0] in groups else None).parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except EdgerouteError as exc:
        print(f"edgeroute: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
