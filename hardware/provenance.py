"""Where the running software came from, for the ``rrma.session`` record of a recording.

Core runs no subprocess, so the tools that record (the console, ``rrma-bench``) look
the source up here and hand it over::

    Recorder(path, provenance=source_provenance())
"""

from __future__ import annotations

import functools
import subprocess
import time
from pathlib import Path

from core.recording import software_version

#: the whole look-up (both git calls) gives up after this long (s)
GIT_TIMEOUT_S = 2.0


def source_provenance() -> dict[str, str]:
    """``git_commit`` (the source tree's commit, with ``-dirty`` when tracked files are
    modified; "" when not in a git checkout or git is missing) and ``software_version``
    (the installed package version, or "unknown"). Never raises."""
    return {"git_commit": _git_commit(), "software_version": software_version()}


@functools.cache
def _git_commit() -> str:
    here = Path(__file__).resolve().parent
    deadline = time.monotonic() + GIT_TIMEOUT_S
    try:
        rev = _git(here, deadline, "rev-parse", "HEAD")
        if rev.returncode != 0:
            return ""
        dirty = _git(here, deadline, "status", "--porcelain", "--untracked-files=no")
        return rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, ValueError, subprocess.SubprocessError):
        return ""


def _git(cwd: Path, deadline: float, *args: str) -> subprocess.CompletedProcess[str]:
    timeout = max(0.01, deadline - time.monotonic())
    return subprocess.run(
        ["git", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, check=False
    )
