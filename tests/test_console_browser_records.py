"""The console's record and alarms in a real browser (Debian's chromium, headless,
Playwright), apart from tests/test_console_browser.py (``make test`` runs the browser
modules alone, one after the other): Reset world asks first and every world keeps its
recording; the ``rrma-bench alarms`` measurement with its screenshots at three window
sizes."""

from __future__ import annotations

import pytest
from conftest import wait_for
from helpers_browser import (
    ARTIFACTS,
    BROWSER_TEST_TIMEOUT_S,
    UI_MS,
    UI_S,
    launch_browser,
    open_page,
    require_chromium,
    shot,
    wait_banner,
)

pytestmark = [pytest.mark.browser, pytest.mark.timeout(BROWSER_TEST_TIMEOUT_S)]

browser = pytest.fixture(scope="module", name="browser")(launch_browser)


def test_reset_world_asks_first_and_every_world_keeps_its_recording(browser, tmp_path):
    """Reset world (set apart from Reset, in *Simulated world*) asks for confirmation:
    Cancel changes nothing; confirmed, the world is rebuilt and records to a file of its
    own. After three Reset worlds all four recordings are there, each as long as its world
    ran (issue 26: a reset truncated the session's one file). Screenshot:
    reset_world_confirm.png."""
    require_chromium()
    from pathlib import Path

    from console.access import GuardedServer
    from console.app import build_console
    from core.recording import RecordingReader
    from hardware.loop_process import LoopProcess

    proc = LoopProcess(record=tmp_path / "console-1.mcap",
                       record_metadata={"tool": "test", "session_id": "s-browser"})
    server = GuardedServer("127.0.0.1", 0, verbose=False)
    con = build_console(server, proc, sensor_positions=proc.sensor_positions, tube=proc.tube,
                        arm_base=proc.arm_base)
    con.fold_left_below_px = 0  # see helpers_browser.SMALL
    ran: list[tuple[str, float]] = []  # (file, controller seconds it ran at least)
    try:
        proc.start()
        page = open_page(browser, f"http://127.0.0.1:{server.get_port()}")
        page.get_by_text("You have control.").wait_for(timeout=UI_MS)
        wait_banner(page, "IDLE", 30)
        reset = page.get_by_role("button", name="Reset world")
        for world in range(1, 5):
            path = wait_for(lambda: proc.recording().path, UI_S, "the recording")
            assert Path(path).name == ("console-1.mcap" if world == 1 else
                                       f"console-1-world{world}.mcap")
            wait_for(lambda: proc.snapshot is not None and proc.snapshot.t > 1.0, UI_S,
                     "a second of this world")
            if world == 4:
                ran.append((path, proc.snapshot.t))
                break
            reset.click()
            dialog = page.get_by_text("Reset world?")
            dialog.wait_for(timeout=UI_MS)
            if world == 1:
                shot(page, "reset_world_confirm")
                page.get_by_role("button", name="Cancel").click()
                dialog.wait_for(state="hidden", timeout=UI_MS)
                page.wait_for_timeout(1000)
                assert proc.recording().path == path  # nothing was reset
                reset.click()
                dialog.wait_for(timeout=UI_MS)
            ran.append((path, proc.snapshot.t))
            page.locator(".mantine-Modal-content").get_by_role(
                "button", name="Reset world").click()
            wait_for(lambda path=path: proc.recording().path not in (None, path), 120,
                     "the new world's recording")
    finally:
        con.stop()
        server.stop()
        proc.close()
    assert len({p for p, _ in ran}) == 4
    for p, t in ran:
        with RecordingReader(p) as r:
            t0, t1 = r.time_range
            assert t1 - t0 >= t - 0.5, (p, t0, t1, t)  # none shorter than its world ran
            assert r.metadata["rrma.session"]["session_id"] == "s-browser"


def test_rrma_bench_alarms_measures_every_clinical_alarm_and_its_latching(tmp_path):
    """``rrma-bench alarms`` (one repeat, a 1 s hold): every clinical condition reaches the
    page as its alarm, all are still shown after their conditions ended, and Acknowledge
    clears them; a bad flag is one line naming it (exit 2). Screenshots of each alarm at
    1024×768, 1400×900, 1920×1080: tests/artifacts/alarm_<code>_<width>.png."""
    import json
    import subprocess
    import sys

    require_chromium()
    from bench.cli import main

    out = tmp_path / "alarms.json"
    # (in a process of its own: this module's browser fixture holds Playwright's loop here)
    ARTIFACTS.mkdir(exist_ok=True)
    done = subprocess.run([sys.executable, "-m", "bench", "alarms", "--repeats", "1",
                           "--hold-s", "1", "--json", str(out), "--shots", str(ARTIFACTS)],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    res = json.loads(out.read_text())
    codes = [c["code"] for c in res["conditions"]]
    assert codes == ["backward", "uncommanded", "twist", "force", "lost", "fault"]
    assert all(c["alarm_ms"] > 0 and c["n"] == 1 for c in res["conditions"])
    assert all(res["still_shown"].values()) and res["acknowledged_cleared"]
    for code in codes:  # each alarm at the three window sizes (looked at: docs/console.md)
        for w in (1024, 1400, 1920):
            assert (ARTIFACTS / f"alarm_{code}_{w}.png").stat().st_size > 10_000
    assert main(["alarms", "--repeats", "0"]) == 2
