"""The console's control loop in a process of its own (hardware.loop_process): the
shared-memory snapshot slot, commands and E-stop over the pipe, world reset, safe close,
and the child closing the system when the console goes away."""

from __future__ import annotations

import math

import pytest
from conftest import wait_for  # (tests/ is on sys.path under pytest)

from core.control_types import Command, CommandKind, ControllerState
from hardware.loop_process import _HEADER, LoopProcess, SnapshotSlot


def test_the_slot_gives_the_latest_complete_payload_and_never_a_torn_one():
    slot = SnapshotSlot(size=4096)
    reader = SnapshotSlot(slot.name)
    try:
        assert reader.read() == (0, None)  # nothing written yet
        assert slot.write(b"first") and slot.write(b"second")
        seq, data = reader.read()
        assert data == b"second" and seq % 2 == 0
        assert not slot.write(b"x" * 5000)  # too large: refused, the last one stays
        assert reader.read()[1] == b"second"
        _HEADER.pack_into(slot.shm.buf, 0, seq + 1, 6)  # a writer caught mid-write
        assert reader.read(tries=3) == (-1, None)
    finally:
        reader.close()
        slot.close()


@pytest.fixture(scope="module")
def proc(tmp_path_factory):
    p = LoopProcess(record=tmp_path_factory.mktemp("rec") / "console-1.mcap",
                    record_metadata={"tool": "test", "session_id": "s1"})
    p.start()
    yield p
    p.close()


def test_commands_reach_the_loop_and_the_snapshots_come_back(proc):
    wait_for(lambda: proc.snapshot is not None, 60, "the first snapshot")
    assert proc.snapshot.state == ControllerState.IDLE
    assert proc.sensor_positions.shape[1] == 3 and proc.tube is not None
    with pytest.raises(ValueError, match="d must be in"):  # checked before it is sent
        proc.submit(Command(CommandKind.SET_PARAMS, {"d": 0.5}))
    proc.submit(Command(CommandKind.SET_PARAMS, {"d": 0.2}, client="test"))
    wait_for(lambda: math.isclose(proc.params.d, 0.2), 10, "d = 200 mm at the loop")
    proc.submit(Command(CommandKind.START, client="test"))
    wait_for(lambda: proc.snapshot.state == ControllerState.PROPELLING, 90, "propelling")
    snap = proc.snapshot
    assert snap.truth is not None and math.isfinite(snap.truth.twist_rad)  # the truth rides
    assert proc.field_magnitudes().shape == (len(proc.sensor_positions),)
    stats = wait_for(proc.loop_stats, 20, "the runner's statistics")
    assert stats["period_s"] == pytest.approx(0.01) and stats["ticks"] > 0
    assert 0.0 < proc.age_s() < 1.0


def test_emergency_stop_latches_queued_or_direct(proc):
    wait_for(lambda: proc.snapshot is not None, 60, "the first snapshot")
    proc.submit(Command(CommandKind.ESTOP, client="test"))
    wait_for(lambda: proc.snapshot.state == ControllerState.ESTOP, 20, "E-stop")
    proc.submit(Command(CommandKind.RESET, client="test"))
    wait_for(lambda: proc.snapshot.state == ControllerState.IDLE, 20, "reset")
    proc.emergency_stop_now("test (direct)")  # from the command thread, not the loop
    wait_for(lambda: proc.snapshot.state == ControllerState.ESTOP, 20, "direct E-stop")
    assert "test (direct)" in proc.snapshot.reason
    proc.submit(Command(CommandKind.RESET, client="test"))
    wait_for(lambda: proc.snapshot.state == ControllerState.IDLE, 20, "reset")


def test_reset_world_builds_a_fresh_system(proc):
    """A new system in the same process, recording to a new file: the first world's
    recording stays whole (issue 26: a reset overwrote it), both carry the session id
    and their world number."""
    from pathlib import Path

    from core.recording import RecordingReader

    wait_for(lambda: proc.snapshot is not None and proc.snapshot.tick > 50, 60, "ticks")
    first = wait_for(lambda: proc.recording().path, 30, "the first world's recording")
    pid, ticks = proc.pid, proc.snapshot.tick
    proc.reset_world()
    assert proc.pid == pid  # the same process, a new system in it
    wait_for(lambda: proc.snapshot is not None and proc.snapshot.tick < ticks, 30,
             "the new loop's first ticks")
    assert proc.snapshot.state == ControllerState.IDLE
    wait_for(lambda: Path(proc.recording().path or "").name == "console-1-world2.mcap", 30,
             "the second world recording to a file of its own")
    assert Path(first).is_file()
    with RecordingReader(first) as r:
        t0, t1 = r.time_range
        assert t1 - t0 >= 0.4  # the first world's ≥ 50 ticks, not truncated
        meta = r.metadata["rrma.session"]
        assert meta["session_id"] == "s1" and meta["world"] == "1"


def test_close_leaves_the_devices_safe_and_reports_the_loop():
    p = LoopProcess()
    p.start()
    wait_for(lambda: p.snapshot is not None and p.snapshot.tick > 20, 60, "ticks")
    last = p.snapshot
    p.close()
    p.close()  # safe twice
    assert not p.alive
    assert p.snapshot is not None and p.snapshot.tick >= last.tick  # a display may ask on
    assert p.describe_close().startswith("devices safe")
    assert p.loop_summary()["ticks"] > 20


def test_the_loop_process_closes_the_system_when_the_console_is_gone():
    p = LoopProcess()
    p.start()
    wait_for(lambda: p.snapshot is not None, 60, "the first snapshot")
    p._conn.close()  # as when the console process dies: its end of the pipe is gone
    p._proc.join(30)
    assert p._proc.exitcode == 0  # it closed the system (devices safe) and ended
    p.slot.close()


def test_the_loop_alone_reports_its_timing(tmp_path, capsys):
    """``rrma-bench loop`` (was ``python -m hardware.loop_process``): the console's loop
    process with no console (the baseline of bench/console_rate.py) propels and reports
    the runner's summary."""
    import json

    from bench.cli import main

    out = tmp_path / "alone.json"
    assert main(["loop", "--seconds", "2", "--tube", "phantom", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["loop"]["ticks"] > 100 and res["final_state"] in ("acquiring", "propelling")
    assert "loop process alone" in capsys.readouterr().out
