"""The device contract, re-exported: it lives in :mod:`core.devices` (the controller
catches faults by type, so the tree belongs to the layer below ``hardware/``)."""

from core.devices import (  # noqa: F401
    Arm,
    ArmLimits,
    ArmState,
    ArmStatus,
    ConfigError,
    Device,
    DeviceClosed,
    DeviceFault,
    DeviceTimeout,
    DeviceUnavailable,
    EmergencyStop,
    HardwareError,
    LimitViolation,
    MagnetometerArray,
    Motor,
    MotorReply,
    MotorStatus,
    ProtectiveStop,
    StaleFrame,
    UnsupportedCommand,
    WorkspaceError,
)
