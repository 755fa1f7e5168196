"""Custom world: your own tube and tissue, run open loop, compared with the nominal one.

A ``hardware.sim.tubes.Tube`` is built from centreline points (here an S-bend in a
horizontal plane 8 cm above the sensors) and a lumen radius; the cubic spline through
the points gives the arc length, tangent and transported frame the capsule moves in.
The world's physics lives in one frozen dataclass, ``hardware.sim.params.WorldParams``
(every field with its unit and source); ``dataclasses.replace`` makes a changed copy.

Both worlds run the same open loop (``hardware.sim.world.OpenLoop``): the magnet is held
at the operating point over the *true* capsule and the motor follows the mode's
schedule. No localization and no controller, so this is the physics alone, and fast
(hundreds of times real time without the sensor frames).

Run it:

    .venv/bin/python examples/04_custom_world.py
    .venv/bin/python examples/04_custom_world.py --d-m 0.13 --mu 0.01 --seconds 10
    .venv/bin/python examples/04_custom_world.py --radius-mm 7 --mode dma  # a stricture

It prints the tube, the fields changed, and for each world the wall's normal load on the
capsule at rest without the magnet (a loose lumen: the draped wall on top, its weight at
the bottom; plus the hoop load where the natural radius is below the capsule's 8 mm) and
its Coulomb friction μ·N (N), then the distance travelled (mm), the mean speed (mm/s)
and the peak twist of the tissue (°). With the defaults (a loose lumen of natural Ø 32 mm,
like a pig colon, RRMA) bringing the magnet from 15 to 11 cm multiplies the drive by 3.5
and the distance travelled about tenfold.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from core.schedules import Mode, ScheduleParams
from hardware.sim.params import WorldParams
from hardware.sim.tubes import Tube
from hardware.sim.world import OpenLoop, SimWorld


def s_bend(length_m: float, bend_m: float, height_m: float, n: int = 9) -> np.ndarray:
    """Centreline points (n, 3) m: along +x, one sine period of amplitude ``bend_m`` in y."""
    x = np.linspace(-length_m / 2, length_m / 2, n)
    y = bend_m * np.sin(2 * np.pi * x / length_m)
    return np.column_stack([x, y, np.full(n, height_m)])


def rest_load_N(params: WorldParams, radius_m: float) -> float:
    """Normal load (N) of the wall on the capsule at rest, no magnet, in a loose lumen of
    natural radius ``radius_m`` (m): drape on top plus drape and weight at the bottom,
    plus the hoop load of a stricture (zero unless the radius is below the capsule's)."""
    weight = params.capsule_mass_kg * params.gravity_m_s2
    bottom, top = params.loose_lumen_loads_N(-weight, radius_m)
    return bottom + top + params.distension_load_N(radius_m)


def run_open_loop(world: SimWorld, mode: str, seconds: float) -> dict:
    """Open loop for ``seconds`` (or to the tube's end); what the run did, in SI."""
    loop = OpenLoop(world, ScheduleParams(mode=Mode.parse(mode)), dt=0.01)
    s0 = world.s
    for _ in range(int(round(seconds / loop.dt))):
        loop.tick()
        if world.finished:
            break
    truth = world.truth()
    return {"travelled_m": world.s - s0, "time_s": world.t,
            "mean_speed_m_s": (world.s - s0) / world.t,
            "peak_twist_rad": truth.peak_twist_rad, "finished": truth.finished}


def main(
    mode: str = "RRMA",
    seconds: float = 5.0,
    d_m: float = 0.11,
    mu: float = 0.03,
    radius_mm: float = 16.05,
    bend_mm: float = 20.0,
) -> dict:
    """Run the nominal and the changed world on the same tube; returns both runs (SI).

    Args:
        mode: actuation mode: DMA, CRMA or RRMA
        seconds: simulated time per world (s)
        d_m: capsule–actuator distance of the changed world (m); nominal 0.15
        mu: wall friction coefficient of the changed world; nominal 0.03
        radius_mm: natural inner radius of the lumen (mm), a loose (flattened) tube;
            the capsule's is 8 mm: below it the wall is a stricture the capsule distends
        bend_mm: amplitude of the S-bend (mm)
    """
    nominal = WorldParams()
    custom = dataclasses.replace(nominal, distance_m=d_m, mu=mu)
    changed = {f.name: (getattr(nominal, f.name), getattr(custom, f.name))
               for f in dataclasses.fields(WorldParams)
               if getattr(nominal, f.name) != getattr(custom, f.name)}

    points = s_bend(0.20, bend_mm * 1e-3, nominal.tube_height_m)
    tube = Tube(points, radius_mm * 1e-3, name="s-bend")
    print(f"tube {tube.name!r}: {len(points)} points, {tube.length * 1e3:.0f} mm long, "
          f"lumen Ø {2 * radius_mm:g} mm, tightest bend radius "
          f"{tube.min_curvature_radius * 1e3:.0f} mm")
    print("changed: " + (", ".join(f"{k} {a:g} → {b:g}" for k, (a, b) in changed.items())
                         or "nothing"))

    results = {}
    print(f"{'world':<8} {'load N':>7} {'friction N':>10} {'travelled mm':>12} "
          f"{'speed mm/s':>10} {'peak twist °':>12}  ({mode.upper()}, {seconds:g} s)")
    for name, params in (("nominal", nominal), ("custom", custom)):
        load = rest_load_N(params, radius_mm * 1e-3)
        with SimWorld(tube, params=params, seed=0, sensors=False) as world:
            r = run_open_loop(world, mode, seconds)
        results[name] = {**r, "rest_load_N": load, "friction_N": params.mu * load}
        print(f"{name:<8} {load:>7.2f} {params.mu * load:>10.4f} "
              f"{r['travelled_m'] * 1e3:>12.1f} {r['mean_speed_m_s'] * 1e3:>10.2f} "
              f"{math.degrees(r['peak_twist_rad']):>12.1f}"
              + ("  reached the end" if r["finished"] else ""))
    results["changed"] = changed
    return results


if __name__ == "__main__":
    from _cli import run

    run(main)
