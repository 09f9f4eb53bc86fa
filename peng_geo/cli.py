"""The ``peng-geo`` command line. Each sub-command lives in ``peng_geo/commands/<name>.py`` and exposes
``register(subparsers)``; this module only wires them together and turns library errors into clear exits."""
from __future__ import annotations

import argparse
import importlib
import sys

from peng_geo import __version__
from peng_geo.errors import MatcherError, MatcherUnavailable, PengGeoError, SolverInputError

# Sub-command modules, in the order ``peng-geo --help`` lists them.
COMMANDS = ("graph", "synth")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="peng-geo", description="Pose-Enhanced Geo-Localisation: city graphs, "
                                     "synthetic cities, matching and pose estimation.")
    parser.add_argument("--version", action="version", version=f"peng-geo {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"peng_geo.commands.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (PengGeoError, SolverInputError, MatcherError, MatcherUnavailable) as exc:
        print(f"peng-geo: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
