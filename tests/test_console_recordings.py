"""The Recordings panel (console.recordings; issue 26): the folder's sessions newest first,
the one recording now marked, and Open as replay starting a read-only replay console on a
port of its own that serves the page, stopped with the panel by its PID."""

from __future__ import annotations

import os
import time
import urllib.request

import viser
from conftest import wait_for
from helpers_recording import record_session

from console.recordings import RecordingsPanel, list_recordings, recordings_html


def test_the_folder_s_recordings_newest_first_and_the_current_one_marked(tmp_path):
    old, new = tmp_path / "console-a.mcap", tmp_path / "console-a-world2.mcap"
    record_session(old, n=20)
    record_session(new, n=20)
    os.utime(old, (time.time() - 100, time.time() - 100))
    (tmp_path / "notes.txt").write_text("not a recording")
    assert list_recordings(tmp_path) == [new, old]
    assert list_recordings(tmp_path / "absent") == []
    text = recordings_html([new, old], str(new))
    assert text.index("console-a-world2.mcap") < text.index("console-a.mcap")
    assert text.count("(recording now)") == 1 and "MB" in text
    assert "No recordings yet" in recordings_html([], None)


def test_open_as_replay_serves_a_read_only_console_and_stops_with_the_panel(tmp_path):
    rec = tmp_path / "console-b.mcap"
    record_session(rec, n=40)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    told: list[tuple] = []
    try:
        panel = RecordingsPanel(server.gui, tmp_path, lambda: None,
                                notify=lambda *a: told.append(a))
        assert panel.gui_pick.options == ("console-b.mcap",)
        assert panel.open("../etc/passwd") is None and "No recording" in panel.gui_link.content
        proc = panel.open("console-b.mcap")
        assert proc is not None and "read-only" in panel.gui_link.content
        url = panel.gui_link.content.split('href="')[1].split('"')[0]

        def serves() -> bool:
            try:
                with urllib.request.urlopen(url, timeout=2) as r:
                    return r.status == 200
            except OSError:
                return False

        wait_for(serves, 90, "the replay console's page")
        assert told and told[0][0] == "Replay"
        panel.stop()
        assert proc.poll() is not None  # stopped by its PID
    finally:
        server.stop()
