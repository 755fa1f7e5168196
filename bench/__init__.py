"""The benchmarks and studies (``rrma-bench``), the top layer of the project.

Layers, lowest first: ``core`` < ``hardware`` < ``console`` < ``bench``; a module imports
only its own layer and those below (``tests/test_layers.py`` checks it, and that no
import cycle exists). The library code the benchmarks run — the system builder, the
simulated world and one closed-loop trial on it (``hardware.sim.trial``) — lives below;
the modules here parse flags, run it and report (``core.cli.args.emit_report``).
"""
