"""``rrma-bench``: benchmarks and studies, one lazily imported module per subcommand.

Each module ``hardware.benchmarks.<name>`` provides ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS = {
    "magnetics": "hardware.benchmarks.magnetics",
    "localization": "hardware.benchmarks.localization",
    "sim": "hardware.benchmarks.sim",
    "propulsion": "hardware.benchmarks.propulsion",
    "sweep": "hardware.benchmarks.sweep",
    "realtime": "hardware.benchmarks.realtime",
    "recording": "hardware.benchmarks.recording",
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="rrma-bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True, metavar="SUBCOMMAND")
    modules = {}
    for name, modname in SUBCOMMANDS.items():
        mod = modules[name] = importlib.import_module(modname)
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
    args = parser.parse_args(argv)
    try:
        return int(modules[args.cmd].run(args) or 0)
    except ValueError as e:
        print(f"rrma-bench {args.cmd}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
