"""``rrma-bench``: benchmarks and studies, one lazily imported module per subcommand.

Each module ``bench.<name>`` provides ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``. Every numeric flag has a stated range
and every output path is checked while parsing (``core.cli.args``), before any work
starts: a bad value is one line naming the flag, the value and the range, exit status 2.
"""

from __future__ import annotations

import importlib
import sys

from core.cli.args import BadArguments, OneLineParser

SUBCOMMANDS = {
    "magnetics": "bench.magnetics",
    "localization": "bench.localization",
    "exact-field": "bench.exact_field",
    "sim": "bench.sim",
    "tissue": "bench.tissue",
    "propulsion": "bench.propulsion",
    "autopilot": "bench.autopilot",
    "sweep": "bench.sweep",
    "study": "bench.study",
    "realtime": "bench.realtime",
    "recording": "bench.recording",
    "safety": "bench.safety",
    "emulated": "bench.emulated",
    "drivers": "bench.drivers",
    "loop": "bench.loop_alone",
    "console-rate": "bench.console_rate",
    "alarms": "bench.alarms",
    "observations": "bench.observations",
}


def build_parser() -> tuple[OneLineParser, dict]:
    """The parser of every subcommand, and subcommand → its module."""
    parser = OneLineParser(prog="rrma-bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True, metavar="SUBCOMMAND",
                                parser_class=OneLineParser)
    modules = {}
    for name, modname in SUBCOMMANDS.items():
        mod = modules[name] = importlib.import_module(modname)
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
    return parser, modules


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser, modules = build_parser()
    try:
        args = parser.parse_args(argv)
    except BadArguments as e:  # already printed on one line
        return int(e.code or 2)
    try:
        return int(modules[args.cmd].run(args) or 0)
    except ValueError as e:
        print(f"rrma-bench {args.cmd}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
