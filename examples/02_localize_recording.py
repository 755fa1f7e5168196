"""Localization: record raw frames of a simulated capsule, then localize them offline.

A capsule moves at 2.5 mm/s about 5 cm above the 8 × 10 magnetometer array while the
actuator turns over it by the chosen mode (``hardware.sim.recording_npz``). The sensors
have the errors of the real array (gain, misalignment, offset, noise, 0.15 µT steps), and
each frame holds *raw* readings: the Earth field, the sensor offsets, the actuator's field
and the capsule's. The frames are saved as a contract-3 ``.npz`` (what ``rrma-localize``
reads), loaded back, and fed one by one to ``core.localization.Localizer`` with the
no-magnet background and the actuator's pose, as the controller does every 10 ms.

Run it:

    .venv/bin/python examples/02_localize_recording.py
    .venv/bin/python examples/02_localize_recording.py --mode crma --seconds 3 --out run.npz
    .venv/bin/rrma-localize run.npz --json -       # the same file, through the CLI

It prints the number of frames, the fraction the localizer trusts (``ok``), the median
and 95th-percentile position error against the simulation's truth (mm; about 0.5 and
1 mm with these sensor errors), the median error of the capsule's axis ω̂_c once it is known (°;
it comes from the moment's rotation, so it needs CRMA or RRMA and about a second of
history) and the median time per frame (ms).
"""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import numpy as np

from core.localization import Localizer
from core.types import MagFrame
from hardware.sim.recording_npz import RunSpec, simulate_run, write_npz

SATURATION_T = 4912e-6  # AK8963 range: a reading at or beyond it is invalid


def main(mode: str = "RRMA", seconds: float = 1.5, seed: int = 0, out: Path | None = None) -> dict:
    """Simulate, save, reload and localize; returns the numbers it prints (SI).

    Args:
        mode: actuator schedule while recording: DMA, CRMA or RRMA
        seconds: length of the recording (s), at 100 frames/s
        seed: seed of the sensor errors and noise
        out: where to write the contract-3 .npz (default: a temporary file)
    """
    # 1. record: raw frames plus what rrma-localize needs (layout, background, actuator)
    run = simulate_run(RunSpec(mode=mode, duration_s=seconds, seed=seed))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(out) if out is not None else Path(tmp) / "recording.npz"
        write_npz(path, run)  # also keeps the true_* arrays, for this comparison
        with np.load(path) as z:
            rec = {k: z[k] for k in z.files}
    print(f"recorded {len(rec['timestamps'])} frames of {rec['readings'].shape[1]} sensors "
          f"({mode.upper()}, {seconds:g} s)" + (f" to {out}" if out is not None else ""))

    # 2. localize frame by frame, the actuator's field removed with its recorded pose
    loc = Localizer(rec["sensor_positions"], background=rec["background"],
                    capsule_moment=float(rec["capsule_moment"]))
    pos_err, axis_err, ok, ms = [], [], [], []
    for k, t in enumerate(rec["timestamps"]):
        raw = rec["readings"][k]  # (N, 3) T
        frame = MagFrame(seq=k, t=float(t), readings=raw,
                         valid=np.all(np.abs(raw) < SATURATION_T, axis=1))
        t0 = time.perf_counter()
        est = loc.update(frame, actuator_position=rec["actuator_positions"][k],
                         actuator_moment=rec["actuator_moments"][k])
        ms.append(1e3 * (time.perf_counter() - t0))
        ok.append(est.ok)
        pos_err.append(float(np.linalg.norm(est.position - rec["true_positions"][k])))
        if est.axis is not None:  # ω̂_c is a direction of travel: compare signs too
            c = float(np.clip(est.axis @ rec["true_axes"][k], -1.0, 1.0))
            axis_err.append(math.degrees(math.acos(c)))

    pos_mm = 1e3 * np.asarray(pos_err)
    result = {
        "frames": len(pos_err),
        "ok_fraction": float(np.mean(ok)),
        "median_error_mm": float(np.median(pos_mm)),
        "p95_error_mm": float(np.percentile(pos_mm, 95)),
        "median_axis_error_deg": float(np.median(axis_err)) if axis_err else None,
        "axis_known_frames": len(axis_err),
        "median_ms_per_frame": float(np.median(ms)),
    }
    print(f"ok: {result['ok_fraction'] * 100:.0f} % of frames")
    print(f"position error: median {result['median_error_mm']:.2f} mm, "
          f"95th percentile {result['p95_error_mm']:.2f} mm")
    if axis_err:
        print(f"axis error: median {result['median_axis_error_deg']:.1f}° "
              f"(known in {len(axis_err)} of {len(pos_err)} frames)")
    else:
        print("axis: not known (the moment did not rotate, or too little history)")
    print(f"time per frame: median {result['median_ms_per_frame']:.2f} ms")
    return result


if __name__ == "__main__":
    from _cli import run

    run(main)
