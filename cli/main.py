"""Entry point of the `bivo` command: dispatches subcommands; the one top-level error handler.

`report_error` turns what a user can act on into one line on stderr and exit status 2: a
`BivoError`, a file-system refusal (`OSError`), a cache chunk that fails its checksum (the
array and chunk named), a file that is no checkpoint. Anything else is a bug: its traceback is
printed, with a line asking to report it, and the exit status is 1.
"""

from __future__ import annotations

import argparse
import sys
import traceback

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


def explain(err: BaseException) -> str | None:
    """The one line for an error a user can act on; None for anything else (a bug)."""
    if isinstance(err, BivoError):
        return str(err)
    if isinstance(err, OSError):  # a file system refusal the checks did not foresee
        where = f": {err.filename}" if err.filename else ""
        return f"{err.strerror or err}{where}"
    from bivo.data.cache.integrity import describe_read_error

    line = describe_read_error(err)
    if line is not None:
        return line
    if "torch" in sys.modules:  # only torch code raises these
        from bivo.models.checkpoints import describe_load_error

        why = describe_load_error(err)
        if why is not None:
            return f"a file read as a checkpoint {why}"
    return None


def report_error(command: str, err: BaseException) -> int:
    """Prints `err` for `bivo COMMAND` (module docstring); returns the exit status."""
    if isinstance(err, KeyboardInterrupt):
        print(f"{command}: interrupted", file=sys.stderr)
        return 130
    line = explain(err) if isinstance(err, Exception) else None
    if line is not None:
        print(f"{command}: error: {' '.join(line.split())}", file=sys.stderr)
        return 2
    traceback.print_exception(err)
    print(f"{command}: internal error ({type(err).__name__}): this is a bug in bivo; please report it with the "
          "command line and the traceback above", file=sys.stderr)
    return 1


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in (*train_cmd.SUBCOMMANDS, *train_cmd.REFUSED):
        return train_cmd.main(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except (Exception, KeyboardInterrupt) as err:
        return report_error(f"bivo {args.command}", err)


if __name__ == "__main__":
    sys.exit(main())
