"""``raycal`` entry point: dispatches to one module per command in :mod:`raycal.cli`.

Each command module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args)``
returning a JSON-serialisable dict. With ``--json`` that dict is printed as one object on stdout;
otherwise the command's ``format_text(result)`` (or a key: value listing) is printed. Bad input
(:class:`raycal.errors.InputError`) gives one line on stderr and exit status 2.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys

from ..errors import InputError

COMMANDS = ("detect", "calibrate", "evaluate", "undistort", "simulate", "convert", "compare",
            "demo", "info", "export", "import", "report")
#: command names that are not valid module names (``import`` is a Python keyword)
_MODULES = {"import": "import_"}


def _load_command(name):
    module = f"raycal.cli.{_MODULES.get(name, name)}"
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name == module:
            return None
        raise


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="raycal", description="raycal: camera calibration for any camera "
        "(parametric models, the Plücker B-spline surface model, free-function tables)")
    parser.add_argument("--version", action="version", version=f"raycal {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        mod = _load_command(name)
        helptext = getattr(mod, "HELP", "(not built yet)") if mod else "(not built yet)"
        p = sub.add_parser(name, help=helptext, description=helptext)
        p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
        if mod is not None:
            mod.add_arguments(p)
        else:
            p.add_argument("rest", nargs=argparse.REMAINDER)
    return parser


def _version():
    from .. import __version__
    return __version__






def _print_text(result):
    for k, v in result.items():
        print(f"{k}: {v}")


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 0
    mod = _load_command(args.command)
    if mod is None:
        print(f"raycal {args.command}: this command is not built yet in raycal {_version()}",
              file=sys.stderr)
        return 2
    from .. import progress
    progress.enable(True)
    try:
        result = mod.run(args)
    except InputError as e:
        print(f"raycal {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    if args.json:
        json.dump(result, sys.stdout)
        sys.stdout.write("\n")
    else:
        getattr(mod, "format_text", _print_text)(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
