"""The ``rimeo`` command line: ``rimeo demo``, ``rimeo experiment NAME ...``, ``rimeo sweep
NAME --grid KEY=V1,V2 ...``, ``rimeo plot RESULTS_DIR``, ``rimeo report``."""

from __future__ import annotations

import argparse
import sys

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .experiments import cli

    parser = argparse.ArgumentParser(prog="rimeo", description=__doc__)
    parser.add_argument("--version", action="version", version=f"rimeo_ppl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (cli.add_demo_parser, cli.add_experiment_parser, cli.add_sweep_parser,
                cli.add_plot_parser, cli.add_report_parser):
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
