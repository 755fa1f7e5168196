"""Closed loop: the SMAL controller drives the capsule through the simulated phantom tube.

``hardware.system.build_system`` wires what the console runs, on the all-simulated
configuration: the simulated world (capsule, tube, tissue) with its arm and magnetometer
array, the motor spoken to over CAN, the localizer, and the controller. With
``runner="fast"`` the loop runs in *simulated* time, as fast as the CPU allows, with no
browser and no wall clock: 20 simulated seconds take a few seconds.

The controller only sees what the real one would: raw sensor frames, from which it
localizes the capsule and infers its heading, and the arm's and the motor's feedback.
The simulation's ground truth (``system.world.truth()``, a ``core.types.SimTruth``) is read
here only to compare.

Run it:

    .venv/bin/python examples/03_closed_loop_sim.py
    .venv/bin/python examples/03_closed_loop_sim.py --mode crma --seconds 10
    .venv/bin/python examples/03_closed_loop_sim.py --tube colon155   # the tissue world

It prints each state the controller passes through (IDLE → ACQUIRING → PROPELLING …)
with its simulated time, then the final state, the distance travelled by the
controller's own estimate (mm), the true progress along the tube (mm and % of its
length) and the speed. On the phantom (a straight 300 mm tube slightly wider than the
capsule) every mode moves the capsule at tens of mm/s and reaches the end in about
10 s; in ``colon155`` (a collapsed colon the capsule must open) it moves two orders of
magnitude slower.
"""

from __future__ import annotations

from core.control_types import Command, CommandKind
from hardware.config import SimConfig, SystemConfig
from hardware.system import build_system


def main(tube: str = "phantom", mode: str = "RRMA", seconds: float = 20.0, seed: int = 0) -> dict:
    """Run the closed loop for ``seconds`` of simulated time (or to the tube's end).

    Args:
        tube: simulated tube: phantom, straight, colon155 or intestine
        mode: actuation mode: DMA, CRMA or RRMA
        seconds: simulated time limit (s)
        seed: seed of the world (sensor errors and noise, wall friction)
    """
    config = SystemConfig(sim=SimConfig(tube=tube, seed=seed))
    with build_system(config, runner="fast") as system:
        s0 = system.world.truth().s_m  # m along the tube, the capsule's start
        system.controller.submit(Command(CommandKind.SET_PARAMS, {"mode": mode},
                                         client="example"))
        system.controller.submit(Command(CommandKind.START, client="example"))

        states = []  # (t, state) each time the state changes

        def watch(snap) -> bool:
            if not states or states[-1][1] != snap.state:
                states.append((snap.t, snap.state))
            return system.world.finished  # stop at the tube's end

        snap = system.runner.run(duration=seconds, until=watch)
        truth = system.world.truth()
        length_m = system.world.tube.length

    for t, state in states:
        print(f"{t:6.2f} s  {str(state).upper()}")
    progress_mm = 1e3 * (truth.s_m - s0)
    print(f"after {truth.t_s:.1f} s simulated: state {str(snap.state).upper()}"
          + (f" ({snap.reason})" if snap.reason else ""))
    print(f"travelled (controller's estimate): {snap.travelled_m * 1e3:.1f} mm, "
          f"speed {snap.speed_m_s * 1e3:.1f} mm/s")
    print(f"true progress: {progress_mm:.1f} mm of the {length_m * 1e3:.0f} mm tube "
          f"({100 * truth.progress_fraction:.0f} % of the way)"
          + (", reached the end" if truth.finished else ""))
    return {
        "state": str(snap.state),
        "states": [str(s) for _, s in states],
        "travelled_mm": snap.travelled_m * 1e3,
        "speed_mm_s": snap.speed_m_s * 1e3,
        "true_progress_mm": progress_mm,
        "finished": truth.finished,
        "sim_seconds": truth.t_s,
    }


if __name__ == "__main__":
    from _cli import run

    run(main)
