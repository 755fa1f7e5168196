"""hardware.provenance: the source commit and version a recording names (core runs no git)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from core.recording import software_version
from hardware import provenance
from hardware.provenance import source_provenance

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _fresh_cache():
    provenance._git_commit.cache_clear()
    yield
    provenance._git_commit.cache_clear()


def test_commit_and_version_in_this_checkout():
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    prov = source_provenance()
    assert re.fullmatch(r"[0-9a-f]{40}(-dirty)?", prov["git_commit"]), prov
    assert prov["software_version"] == software_version() != "unknown"


def test_outside_a_checkout_the_commit_is_empty(tmp_path, monkeypatch):
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path))
    monkeypatch.setattr(provenance, "__file__", str(tmp_path / "here" / "provenance.py"))
    (tmp_path / "here").mkdir()
    assert source_provenance()["git_commit"] == ""


def test_no_git_program_never_raises(monkeypatch):
    monkeypatch.setenv("PATH", "/nonexistent")
    assert source_provenance()["git_commit"] == ""


def test_a_hung_git_gives_up_within_two_seconds(monkeypatch):
    timeouts: list[float] = []

    def hung(cmd, **kw):
        timeouts.append(kw["timeout"])
        raise subprocess.TimeoutExpired(cmd, kw["timeout"])

    monkeypatch.setattr(provenance.subprocess, "run", hung)
    assert source_provenance() == {"git_commit": "", "software_version": software_version()}
    assert timeouts and all(0 < t <= 2.0 for t in timeouts)
