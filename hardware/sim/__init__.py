"""Simulated peers of the hardware (imported lazily: ``hardware.sim.SimRmdMotor``)."""

from __future__ import annotations

import importlib

_LAZY = {
    "SimRmdMotor": ("hardware.sim.rmd", "SimRmdMotor"),
    "MotorModel": ("hardware.sim.motor_model", "MotorModel"),
    "SimWorld": ("hardware.sim.world", "SimWorld"),
    "OpenLoop": ("hardware.sim.world", "OpenLoop"),
    "RealtimePacer": ("hardware.sim.world", "RealtimePacer"),
    "SimArm": ("hardware.sim.arm", "SimArm"),
    "WorkspaceError": ("hardware.sim.arm", "WorkspaceError"),
    "WorldParams": ("hardware.sim.params", "WorldParams"),
    "Tube": ("hardware.sim.tubes", "Tube"),
    "make_tube": ("hardware.sim.tubes", "make_tube"),
    "load_tube": ("hardware.sim.tubes", "load_tube"),
    "TUBE_NAMES": ("hardware.sim.tubes", "TUBE_NAMES"),
    "SimMagnetometerArray": ("hardware.sim.array", "SimMagnetometerArray"),
    # the acquisition board's peer lives with the link codec it speaks
    "SimulatedBoard": ("hardware.array_link", "SimulatedBoard"),
    # the same board behind a pty: the real serial driver reads it by name
    "PtyBoard": ("hardware.sim.board", "PtyBoard"),
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    try:
        modname, attr = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'hardware.sim' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(modname), attr)
    globals()[name] = value
    return value
