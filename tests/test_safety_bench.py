"""rrma-bench safety: the fault → safe-state times are measured on the live stack."""

from __future__ import annotations

import pytest

from bench import safety


@pytest.mark.slow
@pytest.mark.parametrize("fault, state", [("can_timeout", "fault"),
                                          ("estop_command", "emergency stop"),
                                          ("operator_lost", "paused")])
def test_each_fault_reaches_its_safe_state_and_the_arm_is_stopped_first(fault, state):
    # the simulated motor answers from a thread of this process: on a loaded machine it can
    # miss the bench's 50 ms reply timeout before the fault is even injected (seen: "no
    # reply to read multi-turn angle (0x92) within timeout=0.05 s" while starting)
    r = safety.measure(fault, motor_timeout_s=0.5)
    assert r["state"] == state, r["reason"]
    # both devices were commanded to stop, the arm first (the times themselves are the
    # benchmark's to report, not a test's to assert)
    assert r["arm_stop_ms"] is not None and r["motor_stop_ms"] is not None
    assert r["arm_stop_ms"] <= r["motor_stop_ms"]
    assert r["state_ms"] is not None


def test_unknown_faults_are_named():
    with pytest.raises(ValueError, match="unknown fault.*allowed: arm_protective_stop"):
        safety.parse_faults("arm_estop,meteor")
