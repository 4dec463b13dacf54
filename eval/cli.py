"""The ``trajmoe`` command line: a thin layer over importable functions.

Each command module in ``eval`` exposes ``register(subparsers)``, which adds its subcommands and
sets ``func`` (taking the parsed args, returning an exit code). User errors (TrajmoeError, bad
flags, files that cannot be written) print one line and exit 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from optimal_control.errors import TrajmoeError

COMMAND_MODULES = (
    "eval.cmd_systems", "eval.cmd_data", "eval.cmd_train", "eval.cmd_plan", "eval.cmd_experiments",
    "eval.cmd_rl",
)


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (usage is one `--help` away)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="trajmoe",
        description="Learn discontinuous optimal trajectories with a mixture of experts and "
        "validate them by tracking in MuJoCo.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True,
                                parser_class=Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except TrajmoeError as exc:
        print(f"trajmoe {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        if isinstance(exc, BrokenPipeError):  # `trajmoe systems | head`
            sys.stderr.close()
            return 0
        where = f" {exc.filename}" if exc.filename else ""
        print(f"trajmoe {args.command}: error: cannot use{where}: {exc.strerror or exc}",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"trajmoe {args.command}: interrupted; rerun the same command to resume",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
