"""Entry point of the `bivo` command: dispatches subcommands, turns `BivoError` into one line."""

from __future__ import annotations

import argparse
import sys

from bivo import __version__
from bivo.errors import BivoError

from . import cache as cache_cmd
from . import demo as demo_cmd
from . import evaluate as evaluate_cmd
from . import export as export_cmd
from . import fuse as fuse_cmd
from . import preprocess as preprocess_cmd
from . import render as render_cmd
from . import synth as synth_cmd
from . import train as train_cmd

# Each subcommand module exposes `add_parser(subparsers)` and `run(args) -> int`.
_COMMANDS = [synth_cmd, preprocess_cmd, cache_cmd, fuse_cmd, export_cmd, evaluate_cmd, render_cmd, demo_cmd]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bivo",
        description="Occlusion-aware planning on nuScenes: synthesize, preprocess, train, plan.",
    )
    parser.add_argument("--version", action="version", version=f"bivo {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in _COMMANDS:
        module.add_parser(sub)
    for name in train_cmd.SUBCOMMANDS:  # listed for --help; dispatched to LightningCLI in main()
        sub.add_parser(name, help=f"Lightning {name} (bivo {name} --help for its options)", add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in train_cmd.SUBCOMMANDS:
        return train_cmd.main(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except BivoError as err:
        print(f"bivo {args.command}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a file system refusal the checks did not foresee: still one line
        where = f": {err.filename}" if err.filename else ""
        print(f"bivo {args.command}: error: {err.strerror or err}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"bivo {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
