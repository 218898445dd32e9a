"""Command line: ``torchmorph <command> ...``.

Each command parses its arguments and calls library functions with plain arguments.
"""
from __future__ import annotations

import argparse
import sys
from typing import Callable, Optional, Sequence

from . import __version__
from .errors import TorchmorphError

_COMMANDS: dict = {}


def command(name: str, help: str) -> Callable:
    """Register ``fn(args)`` as a sub-command; ``fn.configure(parser)`` adds its options."""
    def deco(fn):
        _COMMANDS[name] = (help, fn)
        return fn
    return deco


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="torchmorph",
        description="3D dense correspondence and morphable face shape models (Seol, Chung, Cho), in PyTorch.")
    parser.add_argument("--version", action="version", version=f"torchmorph {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    from . import commands  # noqa: F401  (importing it registers the commands)
    for name, (help_, fn) in _COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        fn.configure(p)
        p.set_defaults(_run=fn)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 0
    try:
        return int(args._run(args) or 0)
    except TorchmorphError as e:
        print(f"torchmorph {args.command}: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:                 # the reader (e.g. `| head`) closed the pipe: stop quietly
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())     # no second error at exit
        return 1
    except OSError as e:                    # e.g. an output folder that is a file, no permission, a full disk
        where = f"{e.filename}: " if e.filename else ""
        print(f"torchmorph {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"torchmorph {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
