"""Corrupt inputs (hardening issue "Bad input"): a damaged file gives one clean error line or
a correct partial read, never a traceback and never a silent loss.

A real short session (``build_system(..., record=PATH)``) and a contract-3 ``.npz`` are
damaged by hypothesis — bytes flipped, the file cut at a random offset, or emptied — and
every reader and CLI is run on the result:

* ``RecordingReader``: either :class:`RecordingError` naming the file, or every frame it
  returns equals the original frame with that seq and the frames read plus the reported
  unreadable count account for every original frame (a cut file, or damage of unknown
  size, must say so);
* ``rrma-export``, ``rrma-localize``, ``rrma-bench recording --replay-file`` and
  ``ReplayFeed`` (``rrma-console --replay``): exit 0 with a warning line when something
  was lost, or non-zero with exactly one ``PROG: error: FILE: …`` line;
* the ``.npz`` loader of ``rrma-localize``: a one-line error naming the file, or the very
  arrays that were written.
"""

from __future__ import annotations

import contextlib
import functools
import io
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import core.recording
from console.replay import ReplayFeed
from core.cli import export, localize
from core.recording import RecordingError, RecordingReader

#: ≈ 0.2 s an example (every reader and CLI); the whole file stays under ≈ 20 s
SETTINGS = settings(max_examples=30, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])
NPZ_SETTINGS = settings(SETTINGS, max_examples=60)  # ≈ 30 ms an example

#: how a file is damaged: ("flip", [(where 0…1, bit)…]), ("cut", where 0…1) or ("empty", 0)
DAMAGE = st.one_of(
    st.tuples(st.just("flip"),
              st.lists(st.tuples(st.floats(0, 1), st.integers(0, 7)), min_size=1, max_size=3)),
    st.tuples(st.just("cut"), st.floats(0, 1)),
    st.tuples(st.just("empty"), st.just(0)),
)


class Original:
    """An undamaged file and what it holds (a short repr: hypothesis prints its arguments)."""

    def __init__(self, data: bytes, content: dict) -> None:
        self.data, self.content = data, content

    def __repr__(self) -> str:
        return f"<original: {len(self.data)} bytes>"


def damaged(data: bytes, damage) -> bytes:
    kind, how = damage
    if kind == "empty":
        return b""
    if kind == "cut":
        return data[: int(how * (len(data) - 1))]
    out = bytearray(data)
    for where, bit in how:
        out[min(int(where * len(out)), len(out) - 1)] ^= 1 << bit
    return bytes(out)


def run_cli(main, argv) -> tuple[int, str]:
    """(exit status, stderr) of an in-process CLI ``main(argv)``; it must not raise."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(argv)
    return rc, err.getvalue()


def assert_clean(prog: str, rc: int, err: str, path: Path, lossy: bool | None,
                 own_lines: bool = True) -> None:
    """Non-zero: one ``PROG: error: …FILE…`` line. Zero: a warning when the read was lossy,
    and (``own_lines``) nothing but ``PROG: …`` lines. Never a traceback."""
    assert "Traceback" not in err
    lines = err.splitlines()
    if rc != 0:
        assert len(lines) == 1, err
        assert lines[0].startswith(f"{prog}: error: ") and str(path) in lines[0], err
        return
    assert not own_lines or all(ln.startswith(f"{prog}: ") for ln in lines), err
    if lossy:
        assert any(ln.startswith(f"{prog}: warning: {path}: ") for ln in lines), err


# ---------------------------------------------------------------- the recording


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A real simulated session (200 ticks), several chunks, and its frames by seq."""
    import hardware.system
    from core.control_types import Command, CommandKind
    from hardware.config import SimConfig, SystemConfig
    from hardware.system import build_system

    path = tmp_path_factory.mktemp("corrupt") / "session.mcap"
    with pytest.MonkeyPatch.context() as mp:  # a chunk every 20 ms: damage hits one of many
        mp.setattr(hardware.system, "Recorder",  # (attach_recorder's)
                   functools.partial(core.recording.Recorder, flush_interval_s=0.02))
        config = SystemConfig(sim=SimConfig(tube="phantom", motor_link="inline"))
        with build_system(config, runner="fast", record=path) as system:
            system.controller.submit(Command(CommandKind.START, client="test"))
            system.runner.run(max_ticks=200)
    with RecordingReader(path) as rd:
        frames = {f.seq: f for f in rd.frames()}
        assert rd.indexed and not rd.problems and rd.check()
        assert len(rd.time_range) == 2 and len(rd._chunks) >= 3, "too few chunks to damage"
    assert len(frames) >= 150
    return Original(path.read_bytes(), frames)


def check_reader(path: Path, frames: dict, cut: bool) -> tuple[bool, bool] | None:
    """The reader on a damaged copy; (lossy, any frame read), or None: a clean error."""
    try:
        rd = RecordingReader(path)
    except RecordingError as e:
        assert str(path) in str(e) and e.problem
        return None
    with rd:
        got = list(rd.frames())
        report = rd.report(len(got))
    seqs = [f.seq for f in got]
    assert len(set(seqs)) == len(seqs), "a frame read twice"
    for f in got:
        want = frames[f.seq]
        assert f.t == want.t and np.array_equal(f.valid, want.valid)
        assert np.array_equal(f.readings, want.readings, equal_nan=True), f"frame {f.seq} wrong"
    if report.unknown or report.truncated_at is not None:  # a loss of unknown size: said so
        assert report.lossy and report.text()
        assert len(got) + report.unreadable <= len(frames)
    else:  # every original frame accounted for
        assert len(got) + report.unreadable == len(frames), report.text()
    if len(got) < len(frames):
        assert report.lossy and str(path) in (report.text() or ""), "frames lost in silence"
    if cut and not report.unreadable:
        assert seqs == sorted(frames)[: len(seqs)], "a cut file reads up to the cut"
    return report.lossy, bool(got)


def check_clis(path: Path, tmp: Path, lossy: bool | None) -> None:
    from bench.cli import main as bench

    rc, err = run_cli(export.main, [str(path), "--npz", str(tmp / "x.npz"), "--quiet"])
    assert_clean("rrma-export", rc, err, path, lossy)
    rc, err = run_cli(localize.main, [str(path), "--json", str(tmp / "x.json"), "--no-progress"])
    assert_clean("rrma-localize", rc, err, path, lossy)
    if lossy:  # --strict: any loss is an error
        rc, err = run_cli(localize.main, [str(path), "--json", str(tmp / "x.json"), "--strict"])
        assert rc != 0
        assert_clean("rrma-localize", rc, err, path, lossy)
    rc, err = run_cli(bench, ["recording", "--minutes", "0", "--paced-seconds", "0",
                              "--replay-file", str(path)])
    assert_clean("rrma-bench recording", rc, err, path, None, own_lines=False)  # + results


def check_replay(path: Path) -> None:
    try:
        feed = ReplayFeed(path, autoplay=False, clock=lambda: 0.0)
    except (RecordingError, OSError) as e:  # what rrma-console prints as one line
        assert str(path) in str(e)
        return
    try:
        src = feed.source
        for t in np.linspace(src.t_start, src.t_end, 5):
            feed.seek(float(t))
            feed.step()
        assert feed.snapshot is not None
    finally:
        feed.close()


@SETTINGS
@given(damage=DAMAGE)
def test_a_damaged_recording_is_an_error_or_a_correct_partial_read(session, tmp_path, damage):
    data, frames = session.data, session.content
    path = tmp_path / "damaged.mcap"
    path.write_bytes(damaged(data, damage))
    outcome = check_reader(path, frames, cut=damage[0] == "cut")
    check_clis(path, tmp_path, None if outcome is None else outcome[0])
    check_replay(path)


def test_the_console_refuses_an_unreadable_recording_in_one_line(tmp_path):
    from console.app import main as console

    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    rc, err = run_cli(console, ["--replay", str(empty)])
    assert rc == 2 and len(err.splitlines()) == 1 and "empty file" in err, err


def test_one_damaged_chunk_is_counted_and_named(session, tmp_path):
    """The issue's case: the chunks around a damaged one are read, the loss is one line."""
    data, frames = session.data, session.content
    with RecordingReader(_write(tmp_path / "ok.mcap", data)) as rd:
        ref = sorted(rd._chunks, key=lambda c: c.offset)[2]
    mid = ref.offset + ref.length // 2
    path = _write(tmp_path / "x.mcap", data[:mid] + bytes([data[mid] ^ 0x10]) + data[mid + 1:])
    with RecordingReader(path) as rd:
        got = list(rd.frames())
        report = rd.report(len(got))
    assert 0 < report.unreadable < len(frames) and not report.unknown
    assert len(got) + report.unreadable == len(frames)
    text = report.text()
    assert text is not None and text.startswith(f"{path}: {report.unreadable} of {len(frames)} "
                                                "frames unreadable (chunk 3/")
    rc, err = run_cli(export.main, [str(path), "--npz", str(tmp_path / "o.npz"), "--quiet"])
    assert rc == 0 and err == f"rrma-export: warning: {text}\n"
    assert len(np.load(tmp_path / "o.npz")["seq"]) == len(got)
    rc, err = run_cli(export.main, [str(path), "--npz", str(tmp_path / "s.npz"), "--strict"])
    assert rc == 2 and err.startswith("rrma-export: error: ") and "(--strict)" in err
    assert not (tmp_path / "s.npz").exists()  # strict fails before writing


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


# ---------------------------------------------------------------- contract-3 npz


@pytest.fixture(scope="module")
def npz_input(tmp_path_factory):
    """A contract-3 input as rrma-localize's tests build it (np.savez), and compressed."""
    from hardware.sim.recording_npz import RunSpec, simulate_run, write_npz

    run = simulate_run(RunSpec(mode="RRMA", duration_s=0.2, seed=5))
    base = tmp_path_factory.mktemp("npz")
    plain, packed = base / "plain.npz", base / "packed.npz"
    write_npz(plain, run)
    with np.load(plain) as z:
        np.savez_compressed(packed, **{k: z[k] for k in z.files})
    return Original(plain.read_bytes() + b"", {"raw": {False: plain.read_bytes(),
                                                      True: packed.read_bytes()},
                                               "arrays": localize.load_input(plain)})


@NPZ_SETTINGS
@given(damage=DAMAGE, compressed=st.booleans())
def test_a_damaged_npz_is_an_error_naming_it_or_the_same_arrays(npz_input, tmp_path, damage,
                                                                compressed):
    raw, original = npz_input.content["raw"], npz_input.content["arrays"]
    path = tmp_path / "damaged.npz"
    path.write_bytes(damaged(raw[compressed], damage))
    try:
        got = localize.load_input(path)
    except ValueError as e:  # InputError
        assert str(e).startswith(f"{path}: "), e
        got = None
    if got is not None:
        for k, v in original.items():
            assert (v is None and got[k] is None) or np.array_equal(v, got[k]), k
    rc, err = run_cli(localize.main, [str(path), "--json", str(tmp_path / "o.json"),
                                      "--no-progress"])
    assert (rc == 0) == (got is not None)
    assert_clean("rrma-localize", rc, err, path, False)
    if damage[0] == "empty":
        assert "empty file" in err
