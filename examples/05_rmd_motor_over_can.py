"""Motor over CAN: the RMD-L-90 driver talking to the simulated motor on a virtual bus.

``hardware.rmd.RmdMotor`` is the real driver: it encodes each command as an 8-byte RMD
frame, sends it on a python-can bus and waits for the matching reply. The simulated
motor ``hardware.sim.SimRmdMotor`` answers the same frames from its own thread, on any
python-can bus, driving a shaft model (speed and acceleration limits) on the wall clock.
Here both ends sit on python-can's ``virtual`` interface: two bus objects on one
channel, as if two devices shared a cable. Swap the driver's bus for
``can.Bus(interface="socketcan", channel="can0", bitrate=1_000_000)`` and the same
code drives the real motor (docs/hardware.md).

Run it:

    .venv/bin/python examples/05_rmd_motor_over_can.py
    .venv/bin/python examples/05_rmd_motor_over_can.py --target-deg 720 --speed-dps 1000

It prints the status before the move (temperature °C, phase current iq, speed °/s,
encoder count), the multi-turn angle while the shaft turns towards the target and once
it has settled (°), and the number of frames the simulated motor answered. Takes about
``target / speed`` seconds plus 0.3 s of settling.
"""

from __future__ import annotations

import time

import can

from hardware.rmd import RmdMotor
from hardware.sim import SimRmdMotor


def main(
    target_deg: float = 180.0, speed_dps: float = 720.0, channel: str = "rrma-example"
) -> dict:
    """Move the simulated shaft to ``target_deg`` through the CAN driver; returns the readings.

    Args:
        target_deg: multi-turn position to go to (°)
        speed_dps: speed limit of the move (°/s), at most 1500
        channel: name of the python-can virtual channel both ends join
    """
    with (
        can.Bus(interface="virtual", channel=channel) as motor_side,
        can.Bus(interface="virtual", channel=channel) as driver_side,
        SimRmdMotor(motor_side, motor_id=1) as sim,
        RmdMotor(driver_side, motor_id=1, timeout=0.2) as motor,
    ):
        status = motor.read_status()
        print(f"status: {status.temperature:.0f} °C, iq {status.iq}, "
              f"{status.speed:.0f} °/s, encoder {status.encoder}, errors {status.errors or 'none'}")
        start = motor.read_multi_turn_angle()
        motor.set_position(target_deg, max_speed_dps=speed_dps)  # 0xA4: go there, this fast
        move_s = abs(target_deg - start) / speed_dps
        time.sleep(move_s / 2)
        midway = motor.read_multi_turn_angle()
        print(f"angle: {start:.2f}° at the start, {midway:.2f}° after {move_s / 2:.2f} s")
        time.sleep(move_s / 2 + 0.3)  # the rest of the move, then settling
        final = motor.read_multi_turn_angle()
        print(f"angle: {final:.2f}° once settled (target {target_deg:g}°)")
        motor.stop()  # 0x81: hold; leaving the `with` stops it again (safe twice)
        answered = sim.requests_answered
    print(f"the simulated motor answered {answered} frames")
    return {"start_deg": start, "midway_deg": midway, "final_deg": final,
            "temperature_c": status.temperature, "frames_answered": answered}


if __name__ == "__main__":
    from _cli import run

    run(main)
