"""The recording's impact on the real-time loop (``rrma-bench realtime --compare-recording N``
and ``--alternate-recording``).

The question (issue 16): does recording — the project's channels and the Foxglove views,
encoded by the recorder's writer thread — and serving it live to a Foxglove client change
the control loop's tick p99 (target: within 0.2 ms)? The loop is
``bench.realtime_loop``'s: the console's stack, real-time runner, RRMA on the
simulated intestine. Two designs, because this machine is shared and its load drifts by
tens of ms of p99 within minutes:

* ``--compare-recording N``: N rounds of three whole runs of ``--duration`` s —
  "off", "record" (MCAP with the Foxglove views) and "record+live" (also the Foxglove
  WebSocket server with a subscriber of every channel in a process of its own) — in a
  rotated order; per condition the tick and loop p99 of every run, medians, paired
  differences against "off". Also: frames recorded of ticks run, MB per minute,
  messages the live client received.
* ``--alternate-recording``: one run of ``--duration`` s in which the recorder (and so
  the live view, which it feeds) gets the loop's frames and snapshots only in alternate
  blocks of :data:`BLOCK_S` s; the ticks of "on" and "off" blocks are compared (the first
  :data:`SETTLE_S` s of each block dropped, as the writer thread drains what it was
  given), per segment of :data:`SEGMENT_BLOCKS` blocks. Load drift is common to both
  halves, so the difference resolves far smaller effects. (The truth capture for the
  recording, ≈ 10 µs, runs in both halves: it is outside ``tick_ms``.)
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from bench.realtime_loop import client_result, live_client, nan_none, one_run, run_for
from bench.realtime_loop import realtime_system as build
from core.cli.args import emit_report

#: the conditions of --compare-recording, each run once per round (rotated order)
CONDITIONS = ("off", "record", "record+live")
#: --alternate-recording: block length, settling time dropped at each block's start, and
#: blocks per segment (half of them on)
BLOCK_S = 2.0
SETTLE_S = 0.2
SEGMENT_BLOCKS = 10


def run(args, mode: str) -> int:
    res = alternate(args, mode) if args.alternate_recording else compare(args, mode)
    res.update(tube=args.tube, mode=mode.upper(), seed=args.seed, duration_s=args.duration,
               load_average=list(os.getloadavg()), cpu_count=os.cpu_count())
    text = (_alternate_text(res) if args.alternate_recording else _compare_text(res, args))
    emit_report(text, res, args.json, default=nan_none)
    return 0


# --------------------------------------------------------------------------
# --compare-recording N: whole runs, interleaved
# --------------------------------------------------------------------------


def compare(args, mode: str) -> dict:
    rounds = int(args.compare_recording)
    runs: dict[str, list[dict]] = {c: [] for c in CONDITIONS}
    tmp = tempfile.mkdtemp(prefix="rrma-bench-rt-")
    try:
        for k in range(rounds):
            for c in CONDITIONS[k % 3:] + CONDITIONS[:k % 3]:
                out = one_run(args, mode, tmp if c != "off" else None,
                              0 if c == "record+live" else None)
                runs[c].append(out)
                print(f"round {k + 1}/{rounds} {c}: tick p99 {out['tick_ms_p99']:.2f} ms, "
                      f"loop p99 {out['loop_ms_p99']:.2f} ms", file=sys.stderr)
                for f in Path(tmp).glob("*.mcap"):
                    f.unlink()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    res = compare_summary(runs)
    res.update(tool="rrma-bench realtime --compare-recording", rounds=rounds)
    return res


def compare_summary(runs: dict[str, list[dict]]) -> dict:
    """Medians per condition and paired differences against "off" (ms)."""
    out: dict = {"conditions": {}, "paired_diff_vs_off_ms": {}}
    for c, rs in runs.items():
        row: dict[str, Any] = {k: [r[k] for r in rs] for k in (
            "tick_ms_p50", "tick_ms_p99", "loop_ms_p99", "missed_ticks")}
        row.update({f"{k}_median": float(np.median(row[k])) for k in list(row)})
        row["frames_fraction"] = [r["recording"]["frames_fraction"] for r in rs
                                  if "recording" in r]
        row["mb_per_minute"] = [r["recording"]["mb_per_minute"] for r in rs
                                if "recording" in r]
        row["live_messages"] = [r["foxglove_live"].get("messages") for r in rs
                                if "foxglove_live" in r]
        out["conditions"][c] = row
    base = runs.get("off", [])
    for c, rs in runs.items():
        if c == "off" or not base:
            continue
        for k in ("tick_ms_p99", "loop_ms_p99"):
            d = [r[k] - b[k] for r, b in zip(rs, base, strict=False)]
            out["paired_diff_vs_off_ms"].setdefault(c, {})[k] = {
                "median": float(np.median(d)), "min": float(min(d)), "max": float(max(d))}
    return out


def _compare_text(res: dict, args) -> str:
    lines = [f"rrma-bench realtime --compare-recording {res['rounds']} × {args.duration:g} s "
             f"({res['mode']}, tube {res['tube']}; load {res['load_average'][0]:.1f})"]
    for c, row in res["conditions"].items():
        extra = ""
        if row["frames_fraction"]:
            extra += (f"; frames recorded {100 * min(row['frames_fraction']):.1f}–"
                      f"{100 * max(row['frames_fraction']):.1f} %, "
                      f"{np.median(row['mb_per_minute']):.1f} MB/min")
        if row["live_messages"]:
            extra += f"; live messages received {row['live_messages']}"
        lines.append(f"  {c:12s} tick p50 {row['tick_ms_p50_median']:.2f} ms, p99 median "
                     f"{row['tick_ms_p99_median']:.2f} ms {_ms(row['tick_ms_p99'])}; loop p99 "
                     f"median {row['loop_ms_p99_median']:.2f} ms{extra}")
    for c, d in res["paired_diff_vs_off_ms"].items():
        t, lp = d["tick_ms_p99"], d["loop_ms_p99"]
        lines.append(f"  {c:12s} − off: tick p99 {t['median']:+.2f} ms ({t['min']:+.2f} … "
                     f"{t['max']:+.2f}), loop p99 {lp['median']:+.2f} ms")
    return "\n".join(lines)


def _ms(values: list[float]) -> str:
    return "[" + ", ".join(f"{v:.2f}" for v in values) + "]"


# --------------------------------------------------------------------------
# --alternate-recording: one run, the recorder fed in alternate blocks
# --------------------------------------------------------------------------


class Gate:
    """A recorder that takes the loop's frames and snapshots only while ``on()``: in the
    even blocks of ``block`` ticks (``stats.ticks`` is the index of the tick running);
    everything else is the recorder's."""

    def __init__(self, rec, stats, block: int) -> None:
        self._rec, self._stats, self._block = rec, stats, block

    def on(self) -> bool:
        return (self._stats.ticks // self._block) % 2 == 0

    def write_frame(self, *args, **kw) -> bool:
        return self.on() and self._rec.write_frame(*args, **kw)

    def write_snapshot(self, snapshot) -> bool:
        return self.on() and self._rec.write_snapshot(snapshot)

    def __getattr__(self, name: str):
        return getattr(self._rec, name)


def alternate(args, mode: str) -> dict:
    from core.control_types import Command, CommandKind
    from core.recording import Recorder
    from hardware.provenance import source_provenance
    from hardware.system import attach_recorder

    tmp = tempfile.mkdtemp(prefix="rrma-bench-rt-")
    try:
        with build(args, mode) as system:
            runner = system.runner
            block = int(round(BLOCK_S / runner.period))
            rec = Recorder(Path(tmp) / "alternate.mcap", provenance=source_provenance(),
                           metadata={"tool": "rrma-bench realtime --alternate-recording"})
            system.recorder = attach_recorder(system, Gate(rec, runner.stats, block))
            client = live_client(system, 0)
            system.controller.submit(Command(CommandKind.START, client="rrma-bench"))
            wall = run_for(runner, args.duration, not args.no_progress)
            tick, loop = np.array(runner.stats.tick_ms), np.array(runner.stats.loop_ms)
            live = client_result(client)
        rec_stats = rec.stats()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    res = alternate_summary(tick, loop, block, int(round(SETTLE_S / runner.period)))
    res.update(tool="rrma-bench realtime --alternate-recording", wall_seconds=wall,
               block_s=BLOCK_S, settle_s=SETTLE_S, foxglove_live=live,
               recorder={k: rec_stats[k] for k in ("frames", "snapshots", "messages",
                                                   "foxglove_messages", "dropped")})
    return res


def alternate_summary(tick: np.ndarray, loop: np.ndarray, block: int, settle: int) -> dict:
    """On/off percentiles of ``tick`` and ``loop`` (ms per tick, in order) with the
    recorder fed in the even blocks of ``block`` ticks; the first two blocks (start-up)
    and the first ``settle`` ticks of each block dropped; and the on − off p99 difference
    per segment of :data:`SEGMENT_BLOCKS` blocks."""
    n = min(len(tick), len(loop))
    idx = np.arange(n)
    blk = idx // block
    keep = (blk >= 2) & (idx % block >= settle)
    on = blk % 2 == 0
    out: dict = {"ticks": int(n), "ticks_compared": int(keep.sum())}
    for name, v in (("tick_ms", tick[:n]), ("loop_ms", loop[:n])):
        for side, sel in (("on", keep & on), ("off", keep & ~on)):
            if sel.any():
                for q in (50, 99):
                    out[f"{name}_p{q}_{side}"] = float(np.percentile(v[sel], q))
        seg = blk // SEGMENT_BLOCKS
        diffs = []
        for s in np.unique(seg[keep]):
            a, b = v[keep & on & (seg == s)], v[keep & ~on & (seg == s)]
            if len(a) > 50 and len(b) > 50:
                diffs.append(float(np.percentile(a, 99) - np.percentile(b, 99)))
        out[f"{name}_p99_diff_segments"] = diffs
        if diffs:
            out[f"{name}_p99_diff_median"] = float(np.median(diffs))
    return out


def _alternate_text(res: dict) -> str:
    lines = [f"rrma-bench realtime --alternate-recording, {res['duration_s']:g} s "
             f"({res['mode']}, tube {res['tube']}; load {res['load_average'][0]:.1f}); "
             f"recorder + live view fed in alternate {res['block_s']:g}-s blocks, "
             f"{res['ticks_compared']} of {res['ticks']} ticks compared"]
    for name in ("tick_ms", "loop_ms"):
        if f"{name}_p99_on" not in res:
            continue
        segs = res[f"{name}_p99_diff_segments"]
        lines.append(
            f"  {name[:-3]:4s} p50 on {res[f'{name}_p50_on']:.2f} / off "
            f"{res[f'{name}_p50_off']:.2f} ms; p99 on {res[f'{name}_p99_on']:.2f} / off "
            f"{res[f'{name}_p99_off']:.2f} ms; p99 on − off per segment: median "
            f"{res.get(f'{name}_p99_diff_median', float('nan')):+.2f} ms {_ms(segs)}")
    live = res["foxglove_live"]
    lines.append(f"  recorder: {res['recorder']['frames']} frames, "
                 f"{res['recorder']['messages']} messages, dropped "
                 f"{res['recorder']['dropped']}; live client received "
                 f"{live.get('messages')} messages")
    return "\n".join(lines)
