"""``pgo-chordal`` command line: one sub-command a module.

Each command module exposes ``add_arguments(parser)`` and ``run(args) -> int`` and is
imported only when its command runs, so ``pgo-chordal optimize`` never imports ROS.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from pgo_chordal.core.errors import PgoError

# command name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "optimize": ("pgo_chordal.cli.optimize", "optimise a .g2o pose graph"),
    "make-bag": ("pgo_chordal.cli.make_bag", "regenerate the sample bags in bags/ with the simulator"),
    "g2o-to-bag": ("pgo_chordal.cli.g2o_to_bag", "turn a .g2o graph into a rosbag2 MCAP bag"),
    "replay": ("pgo_chordal.cli.replay", "replay a bag through pgo_node and print a summary"),
    "bench": ("pgo_chordal.bench.benchmark", "time our solvers next to g2o and GTSAM"),
    "experiment": ("pgo_chordal.cli.experiment", "reproduce the paper's experiments (Table II, Figs. 2-4)"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pgo-chordal", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_module, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] not in COMMANDS:
        build_parser().parse_args(argv)  # prints usage / error and exits
        return 2
    name = argv[0]
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"pgo-chordal {name}", description=COMMANDS[name][1])
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except (PgoError, OSError) as exc:
        print(f"pgo-chordal {name}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
