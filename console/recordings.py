"""The Recordings panel (issue 26): the session recordings in the console's recording
folder, newest first — file, size, when written, the one being recorded now — and **Open
as replay**, which starts a read-only replay console (``rrma-console --replay FILE``) on a
port of its own and gives its address. The replays it started are stopped with the
console (each by its own PID)."""

from __future__ import annotations

import html
import logging
import socket
import subprocess
import sys
import time
from pathlib import Path

import viser

log = logging.getLogger(__name__)

#: recordings listed (the newest)
LISTED = 20


def list_recordings(directory: str | Path) -> list[Path]:
    """The ``.mcap`` files in ``directory``, newest first (none: an empty list)."""
    d = Path(directory)
    if not d.is_dir():
        return []
    files = [p for p in d.glob("*.mcap") if p.is_file()]
    return sorted(files, key=lambda p: p.stat().st_mtime, reverse=True)


def _free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def recordings_html(files: list[Path], current: str | None) -> str:
    """A table of ``files`` (the one being recorded marked)."""
    if not files:
        return '<div style="font-size:13px;color:#495057;">No recordings yet.</div>'
    cur = None if current is None else Path(current).resolve()
    rows = []
    for p in files[:LISTED]:
        st = p.stat()
        now = cur is not None and p.resolve() == cur
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(st.st_mtime))
        rows.append(f"<tr><td>{html.escape(p.name)}{' <b>(recording now)</b>' if now else ''}"
                    f"</td><td style=\"text-align:right;\">{st.st_size / 1e6:.1f} MB</td>"
                    f"<td>{when}</td></tr>")
    return ('<table id="rrma-recordings" style="font-size:12px;width:100%;">'
            "<tr><th align=left>file</th><th>size</th><th align=left>last written</th></tr>"
            + "".join(rows) + "</table>")


class RecordingsPanel:
    """The Recordings folder on the shared page (module doc). ``current()``: the path
    being recorded now (or None)."""

    def __init__(self, gui: viser.GuiApi, directory: str | Path, current, *,
                 order: float = 46.0, notify=None):
        self.directory = Path(directory)
        self._current = current
        self._notify = notify
        self.replays: list[subprocess.Popen] = []
        self.folder = gui.add_folder("Recordings", order=order, expand_by_default=False)
        with self.folder:
            self.gui_list = gui.add_html("")
            self.gui_pick = gui.add_dropdown("Recording", ("—",), initial_value="—")
            self.gui_open = gui.add_button(
                "Open as replay", icon=viser.Icon.PLAYER_PLAY,
                hint="A read-only replay console of the chosen recording, on a port of its "
                     "own (its address appears here)")
            self.gui_link = gui.add_html("")
        def opened(_e: viser.GuiEvent) -> None:
            self.open(self.gui_pick.value)

        self.gui_open.on_click(opened)
        self.refresh()

    def refresh(self) -> None:
        """Re-list the folder (the display's slow step)."""
        files = list_recordings(self.directory)
        body = recordings_html(files, self._current())
        if body != self.gui_list.content:
            self.gui_list.content = body
        names = tuple(p.name for p in files[:LISTED]) or ("—",)
        if tuple(self.gui_pick.options) != names:
            keep = self.gui_pick.value if self.gui_pick.value in names else names[0]
            self.gui_pick.options = names
            self.gui_pick.value = keep  # type: ignore[misc]

    def open(self, name: str) -> subprocess.Popen | None:
        """Start a replay console for recording ``name`` (in the folder); None when there
        is no such file (told on the page)."""
        path = self.directory / str(name)
        if not name or name == "—" or path.parent != self.directory or not path.is_file():
            self.gui_link.content = (f'<div style="color:#c92a2a;">No recording '
                                     f"{html.escape(str(name))!s} in {self.directory}</div>")
            return None
        port = _free_port()
        proc = subprocess.Popen(
            [sys.executable, "-m", "console.app", "--replay", str(path), "--port", str(port),
             "--host", "127.0.0.1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.replays.append(proc)
        url = f"http://127.0.0.1:{port}"
        log.info("rrma-console: replay of %s at %s (pid %d)", path, url, proc.pid)
        self.gui_link.content = (f'<div style="font-size:13px;">Replay of '
                                 f"<b>{html.escape(path.name)}</b>: open "
                                 f'<a href="{url}" target="_blank">{url}</a> '
                                 f"(starting; read-only)</div>")
        if self._notify is not None:
            self._notify("Replay", f"{path.name}: open {url} (read-only)", "blue", 10.0)
        return proc

    def stop(self) -> None:
        """Stop the replays this panel started, each by its PID."""
        for p in self.replays:
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    p.kill()
        self.replays.clear()
