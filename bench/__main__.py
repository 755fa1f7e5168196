"""``python -m bench SUBCOMMAND …``: as ``rrma-bench SUBCOMMAND …``."""

from bench.cli import main

raise SystemExit(main())
