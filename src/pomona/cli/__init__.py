"""`pomona <verb>`: a thin face over the library.

Each verb lives in a module ``pomona/cli/cmd_<verb>.py`` that defines ``register(subparsers)``
(adding its parser and ``set_defaults(func=...)``) and an integer ``ORDER`` for ``--help``.
Verbs are discovered, so adding one touches no other file.

Errors of the :class:`~pomona.errors.PomonaError` family are printed as one line and exit 2;
``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from typing import List, Optional

from pomona import __version__
from pomona.errors import PomonaError

__all__ = ["main", "build_parser", "parse_args"]


def _verb_modules():
    import pomona.cli as pkg

    mods = []
    for info in pkgutil.iter_modules(pkg.__path__):
        if info.name.startswith("cmd_"):
            mods.append(importlib.import_module(f"pomona.cli.{info.name}"))
    return sorted(mods, key=lambda m: (getattr(m, "ORDER", 100), m.__name__))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pomona",
        description="RGB-D apple segmentation and picking-point localization for harvesting robots.",
    )
    parser.add_argument("--version", action="version", version=f"pomona {__version__}")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for mod in _verb_modules():
        mod.register(sub)
    return parser


def parse_args(argv: Optional[List[str]] = None, parser: Optional[argparse.ArgumentParser] = None):
    """The command line as a namespace; ``key=value`` overrides may stand before, between or after a
    verb's options (:func:`pomona.cli._common.gather_overrides`)."""
    from pomona.cli._common import gather_overrides

    parser = parser or build_parser()
    args, extra = parser.parse_known_args(argv)
    gather_overrides(parser, args, extra)
    return args


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parse_args(argv, parser)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        result = args.func(args)
    except PomonaError as exc:
        if args.debug:
            raise
        message = " ".join(line.strip() for line in str(exc).splitlines() if line.strip())  # always one line
        print(f"pomona {args.verb}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"pomona {args.verb}: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
