"""Figures of the intestinal wall that more than one part of the project uses (SI units).

The one home of each figure, with its unit, the range it was chosen from and its source
(rows of ``shared/PHYSICS.md``); *estimate* marks a value chosen inside a measured range
for a contact nobody measured as such. ``core`` tools (:mod:`core.analysis`) read these
directly; the simulated world's :class:`hardware.sim.params.WorldParams` takes them as
its field defaults (``hardware`` may import ``core``, never the reverse).
"""

from __future__ import annotations

#: Coulomb friction coefficient (1) of the capsule's shell sliding on the intestinal wall
#: (lumen side, mucus present): the μ of ``rrma-analyze volvulus`` and ``WorldParams.mu``.
#: *Estimate*: the middle of 0.01–0.05, the range ``shared/PHYSICS.md``'s (revised) slip law
#: states for the shell on a mucus-covered lumen (:data:`WALL_FRICTION_MU_RANGE`). Measured
#: on porcine small-intestine lumen: 0.0004–0.018 against polycarbonate, steel and PDMS
#: (PDMS highest; Lyle, Luftig, Rentschler 2013, Tribology International 62:171–176) and
#: 0.007–0.054 for a steel sled, rising with sliding speed (Lyle, Terry, Schoen, Rentschler
#: 2013, Tribology Letters 51:377–383); the shell is FDM-printed PLA, a hard polymer.
WALL_FRICTION_MU = 0.03
#: The range (1) ``WALL_FRICTION_MU`` is the middle of (PHYSICS.md's slip law, μ 0.01–0.05);
#: the prior-predictive study draws μ from it.
WALL_FRICTION_MU_RANGE = (0.01, 0.05)
#: The measured span (1) of both studies together, for the record.
WALL_FRICTION_MU_MEASURED = (0.0004, 0.054)
#: The normal load (N) under which those coefficients were measured: a ≈ 1.5–2 N sled
#: (PHYSICS.md "Calibrate per unit load"). A film's drag does not scale with load, so a
#: world's effective coefficient F/N is compared with the measured band at this load,
#: not at a capsule's ≈ 0.1–0.16 N.
SLED_LOAD_N = (1.5, 2.0)
#: The sliding speeds (m/s) over which the effective coefficient is compared: 1–5 mm/s.
SLED_SPEEDS_M_S = (0.001, 0.002, 0.003, 0.004, 0.005)
