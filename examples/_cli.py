"""Command-line flags from a ``main()``'s keyword arguments (what viser's examples get from tyro).

Every keyword argument ``name: type = default`` of ``main`` becomes a flag
``--name`` (underscores as dashes) of that type; a ``bool`` becomes ``--name`` /
``--no-name``; ``X | None`` takes an X. The flag's help is the line ``name: text``
of the ``Args:`` section of ``main``'s docstring, followed by the default. The first
paragraph of the module's docstring is the description.

    if __name__ == "__main__":
        run(main)
"""

from __future__ import annotations

import argparse
import inspect
import re
import sys
import types
import typing
from pathlib import Path


def _scalar_type(hint):
    """The type a flag's text is converted to: ``float``, ``int``, ``str``, ``Path``, ``bool``."""
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) != 1:
            raise TypeError(f"flag type {hint} must be X or X | None")
        return _scalar_type(args[0])
    if hint in (float, int, str, Path, bool):
        return hint
    raise TypeError(f"unsupported flag type {hint!r}")


def _arg_help(main) -> dict[str, str]:
    """``name: text`` lines of the ``Args:`` section of ``main``'s docstring."""
    doc = inspect.getdoc(main) or ""
    _, _, args = doc.partition("Args:")
    return dict(re.findall(r"^\s+(\w+): (.+)$", args, flags=re.MULTILINE))


def parser_for(main) -> argparse.ArgumentParser:
    """An argparse parser whose flags are ``main``'s keyword arguments."""
    module = sys.modules.get(main.__module__)
    doc = inspect.getdoc(module) or ""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    hints = typing.get_type_hints(main)
    helps = _arg_help(main)
    for name, par in inspect.signature(main).parameters.items():
        if par.default is inspect.Parameter.empty:
            raise TypeError(f"main() argument {name!r} needs a default to be a flag")
        flag = "--" + name.replace("_", "-")
        typ = _scalar_type(hints.get(name, type(par.default)))
        text = f"{helps.get(name, '')} (default: %(default)s)".strip()
        if typ is bool:
            ap.add_argument(flag, action=argparse.BooleanOptionalAction, default=par.default,
                            help=text)
        else:
            ap.add_argument(flag, type=typ, default=par.default, metavar=typ.__name__.upper(),
                            help=text)
    return ap


def run(main, argv: list[str] | None = None):
    """Parse ``argv`` (default: the command line) into ``main``'s keyword arguments; call it."""
    args = parser_for(main).parse_args(argv)
    return main(**vars(args))
