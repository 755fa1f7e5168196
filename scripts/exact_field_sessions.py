"""RRMA sessions whose field comes from magpylib (an exact field library: the ring as a
CylinderSegment, the actuator as a Sphere), sensors with the simulated array's uncalibrated
errors, the actuator's moment and centre off what the localizer is told (issue 24).
Run from the repository root: .venv/bin/python scripts/exact_field_sessions.py [SECONDS] [HEIGHTS m,...]
A measurement script for now, not yet an rrma-bench subcommand."""
import sys, math
sys.path.insert(0, '.')
import numpy as np
import magpylib as magpy
from scipy.spatial.transform import Rotation as R
from bench.localization import _localizer, _run_localizer, NOISE_T
from hardware.sim.array import ArrayErrors, RingGeometry
from hardware.sim.recording_npz import RunSpec, simulate_run
from core.magnetics import MU0
secs = float(sys.argv[1]) if len(sys.argv) > 1 else 15.0
HEIGHTS = [float(x) for x in sys.argv[2].split(",")] if len(sys.argv) > 2 else [0.08, 0.11, 0.14]
geo = RingGeometry()
def rot_from(z, x):
    z = z / np.linalg.norm(z); x = x - (x @ z) * z; x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])
for h in HEIGHTS:
    for me, off in ((0.0, (0.0, 0.0, 0.0)), (0.015, (0.0015, 0.0, 0.0)), (-0.02, (0.0, 0.002, -0.002))):
        res = []
        for sd in (0, 1):
            spec = RunSpec(mode="rrma", duration_s=secs, seed=sd, start=(-0.04, -0.02, h),
                           errors=ArrayErrors(noise_T=NOISE_T), capsule_moment_error=0.0,
                           moment_lag_s=0.02)
            r = simulate_run(spec)
            s = r["sensor_positions"]; T = len(r["timestamps"])
            mc = float(r["capsule_moment"])
            V = math.pi * ((geo.od / 2) ** 2 - (geo.id / 2) ** 2) * geo.length
            Jc = mc * MU0 / V
            rots = R.from_matrix(np.stack([rot_from(r["true_axes"][k], r["true_moment_dirs"][k]) for k in range(T)]))
            ring = magpy.magnet.CylinderSegment(dimension=(geo.id / 2, geo.od / 2, geo.length, 0, 360),
                                                polarization=(Jc, 0, 0), position=r["true_positions"], orientation=rots)
            ma = r["actuator_moments"]; nm = np.linalg.norm(ma, axis=1)
            Ja = nm[0] * (1 + me) * MU0 / (math.pi / 6 * 0.05 ** 3)
            arots = R.from_matrix(np.stack([rot_from(ma[k] / nm[k], np.array([1.0, 0.3, 0.1])) for k in range(T)]))
            sph = magpy.magnet.Sphere(diameter=0.05, polarization=(0, 0, Ja),
                                      position=r["actuator_positions"] + np.asarray(off), orientation=arots)
            B = magpy.getB([ring, sph], s, sumup=True)  # (T, n, 3)
            arr = r["array"]
            for k in range(T):
                raw, valid = arr.sense(B[k] + arr.earth_field_T)
                r["readings"][k], r["valid"][k] = raw, valid
            loc = _localizer(r, "new")
            out = _run_localizer(r, loc, "x", 5.0)
            am = loc.actuator_model()
            act = None if am is None else (round((am["moment_scale"] - 1) * 100, 2),
                                           tuple(round(x * 1e3, 2) for x in am["offset_m"]))
            res.append((round(out["position_error_median_mm"], 2), round(out["moment_dir_error_median_deg"], 2),
                        None if out["axis_error_median_deg"] is None else round(out["axis_error_median_deg"], 2),
                        act))
        print(f"h={h*100:.0f} cm actuator moment {me*100:+.1f}% centre off {tuple(round(x*1e3,1) for x in off)} mm: "
              f"(position mm, moment °, axis °, actuator estimate (scale − 1 %, offset mm)) seeds 0,1: {res}", flush=True)
