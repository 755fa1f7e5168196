"""``rrma-localize INPUT.npz --json PATH|-``: offline localization of recorded raw frames.

Contract 3 (shared/DESIGN.md). INPUT keys: ``sensor_positions`` (N, 3) m;
``readings`` (T, N, 3) T raw, world axes; ``timestamps`` (T,) s; optional
``background`` (N, 3) T, ``actuator_positions`` (T, 3) m with ``actuator_moments``
(T, 3) A·m², ``capsule_moment`` (A·m²), ``initial_position`` (3,) m; extra optional
key ``valid`` (T, N) bool. Without ``valid``, a sensor is invalid in a frame when a
component reaches the saturation level (``--saturation-uT``) or is not finite.

Output JSON: ``frames`` [{``t``, ``position``, ``moment_dir``, ``axis`` (null until
known), ``residual_rms_T``, ``ok``, ``moment``, ``position_std_m``,
``moment_dir_std_rad``, ``reinit``, ``fit_position``, ``axis_source``, ``axis_sign``,
``calibrated``}] and ``per_frame_ms_median`` (plus ``per_frame_ms_p99``,
``ok_fraction``, ``n_frames``, ``position_source``, ``session_moment_Am2``), and
(contract 19) ``actuator_moment_scale`` (the session's estimate of the actuator's true
moment over the given one; null without actuator poses or before anything was learnt)
with ``actuator_offset_m`` (its centre relative to the given positions, world axes, m) and
their 1-σ ``actuator_moment_scale_std``, ``actuator_offset_std_m``. Non-finite numbers are
written as null.

``position`` (and ``position_std_m``) is the causal tracker's, as the controller uses it;
the frame's own fit is ``fit_position``. The whole pipeline runs on the file's frames:
the gains are self-calibrated from the recorded actuator poses (the session's moment
magnitude fixed once they have converged), the axis's sign comes from real progress.

Bad input is a one-line error naming the file (status 2): a missing, empty, truncated or
damaged ``.npz``, a recording that cannot be read, a missing or mis-shaped key. A
recording (``.mcap``) with damaged parts is localized as far as it can be read, with one
warning line on stderr saying how many frames were unreadable (``--strict``: an error
instead). Every numeric flag has a range (``--help``) checked before any work, and so is
the ``--json`` path (its folder must exist).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from core.cli.args import OneLineParser, bounded, output_file
from core.cli.export import parse_args, report_damage
from core.localization import DEFAULT_NOISE_T, Localizer
from core.magnetics import CAPSULE_N38SH_RING
from core.recording import ReadReport
from core.types import MagFrame

PROG = "rrma-localize"
AK8963_RANGE_UT = 4912.0
#: --noise-uT (µT RMS per axis): MEMS magnetometers lie inside (AK8963 ≈ 0.6 µT, 0.15 µT
#: per LSB); above ≈ 100 µT the capsule's signal is buried and the fit stops converging
NOISE_UT = bounded(0.01, 100, "µT")
#: --saturation-uT (µT): a sensor must at least read the Earth's field (≈ 50 µT); 0.1 T
#: is beyond any magnetometer array (AK8963: 4912 µT)
SATURATION_UT = bounded(100, 1e5, "µT")


class InputError(ValueError):
    """A missing or mis-shaped input key (the message names key, expected and found)."""


def _shape_str(shape) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def _get(data, key: str, expected: tuple, required: bool = True, dims: dict | None = None):
    """Fetch ``key`` and check its shape against ``expected`` (ints or symbolic names)."""
    if key not in data:
        if required:
            raise InputError(f"missing key '{key}': expected shape {_shape_str(expected)}")
        return None
    a = np.asarray(data[key])
    dims = {} if dims is None else dims
    known = dict(dims)  # sizes fixed by earlier keys
    ok = a.ndim == len(expected)
    if ok:
        for want, got in zip(expected, a.shape, strict=True):
            if isinstance(want, int):
                ok &= want == got
            elif want in dims:
                ok &= dims[want] == got
            else:
                dims[want] = got
    if not ok:
        exp = tuple(known.get(w, w) if isinstance(w, str) else w for w in expected)
        names = ", ".join(f"{k} = {v}" for k, v in known.items() if k in expected)
        raise InputError(
            f"key '{key}': expected shape {_shape_str(exp)}"
            + (f" ({names})" if names else "")
            + f", got {_shape_str(a.shape)}"
        )
    if a.dtype.kind not in "fiub":
        raise InputError(f"key '{key}': expected numbers, got dtype {a.dtype}")
    return a


def _load_npz(path: Path) -> tuple[dict, None]:
    # our own file object: np.load leaks the one it opens when the zip is damaged
    with open(path, "rb") as f:
        try:
            z = np.load(f, allow_pickle=False)
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise InputError(f"{path}: one .npy array, not an .npz archive of named arrays")
            with z:
                arrays = {k: z[k] for k in z.files}
            f.seek(0)
            missing = _members_missing_from_directory(f.read(), set(z.files))
            if missing:
                raise InputError(f"{path}: damaged .npz: the archive's directory lists "
                                 f"{len(z.files)} arrays but the file holds "
                                 f"{', '.join(sorted(missing))} too")
            return arrays, None
        except InputError:
            raise
        except Exception as e:  # noqa: BLE001 (BadZipFile, EOFError, zlib.error, a bad header…)
            raise InputError(f"{path}: not a readable .npz file ({_problem(e)})") from None


def _members_missing_from_directory(data: bytes, listed: set[str]) -> set[str]:
    """Array names whose local zip headers are in ``data`` but which the (possibly
    damaged) central directory does not list: a damaged directory that zipfile reads
    without complaint drops them silently."""
    found, sig, p = set(), b"PK\x03\x04", data.find(b"PK\x03\x04")
    while p >= 0 and p + 30 <= len(data):
        n = int.from_bytes(data[p + 26:p + 28], "little")
        name = data[p + 30:p + 30 + n]
        if name.endswith(b".npy"):
            try:
                found.add(name[:-4].decode("ascii"))
            except UnicodeDecodeError:
                pass  # a signature inside compressed data, not a header
        p = data.find(sig, p + 4)
    return found - listed


def _problem(e: BaseException) -> str:
    if isinstance(e, EOFError) and "No data left" in str(e):
        return "empty file"
    kind = type(e).__name__
    if type(e).__module__ not in ("builtins", "numpy"):
        kind = f"{type(e).__module__}.{kind}"  # zlib.error, zipfile.BadZipFile
    return f"{kind}: {e}" if str(e) else kind


def _load_mcap(path: Path) -> tuple[dict, ReadReport]:
    """A session recording (core.recording): its raw frames as contract-3 arrays."""
    from core.recording import read_localization_input

    try:
        return read_localization_input(path)
    except OSError as e:
        raise InputError(f"{path}: cannot read: {e.strerror or e}") from None


#: input loaders by file suffix: path → (raw contract-3 dict, ReadReport or None)
LOADERS = {".npz": _load_npz, ".mcap": _load_mcap}


def load_input(path) -> dict:
    """Read and validate a localization input; returns the contract-3 arrays (float64).

    Dispatches on the file suffix (see ``LOADERS``); raises :class:`InputError` (or,
    for a recording, :class:`~core.recording.RecordingError`) naming the file and, for
    a bad key, the key, the expected shape and the shape found.
    """
    return read_input(path)[0]


def read_input(path) -> tuple[dict, dict, ReadReport | None]:
    """(validated arrays, raw arrays as loaded, what a damaged recording lost)."""
    p = Path(path)
    loader = LOADERS.get(p.suffix.lower())
    if loader is None:
        raise InputError(
            f"{p}: unsupported input: expected one of {', '.join(sorted(LOADERS))}"
        )
    if not p.is_file():
        raise InputError(f"{p}: input file not found" if not p.exists() else
                         f"{p}: not a file")
    raw, report = loader(p)
    try:
        return validate_input(raw), raw, report
    except InputError as e:
        raise InputError(f"{p}: {e}") from None


def validate_input(raw: dict) -> dict:
    """Check keys and shapes of a contract-3 input dict; returns float arrays."""
    dims: dict = {}
    out = {}
    out["sensor_positions"] = _get(raw, "sensor_positions", ("N", 3), dims=dims).astype(float)
    out["readings"] = _get(raw, "readings", ("T", "N", 3), dims=dims).astype(float)
    out["timestamps"] = _get(raw, "timestamps", ("T",), dims=dims).astype(float)
    bg = _get(raw, "background", ("N", 3), required=False, dims=dims)
    out["background"] = None if bg is None else bg.astype(float)
    ap = _get(raw, "actuator_positions", ("T", 3), required=False, dims=dims)
    am = _get(raw, "actuator_moments", ("T", 3), required=False, dims=dims)
    if (ap is None) != (am is None):
        have, miss = ("actuator_positions", "actuator_moments")[:: 1 if am is None else -1]
        raise InputError(f"key '{have}' given without '{miss}': expected both, shape (T, 3)")
    out["actuator_positions"] = None if ap is None else ap.astype(float)
    out["actuator_moments"] = None if am is None else am.astype(float)
    cm = raw.get("capsule_moment")
    if cm is not None and np.asarray(cm).size == 1:
        cm = np.asarray(cm).reshape(())
    cm = _get({"capsule_moment": cm} if cm is not None else {}, "capsule_moment", (),
              required=False)
    if cm is not None and not (np.isfinite(cm) and float(cm) > 0):
        raise InputError(f"key 'capsule_moment': expected a value > 0 A·m², got {float(cm)}")
    out["capsule_moment"] = None if cm is None else float(cm)
    ip = _get(raw, "initial_position", (3,), required=False)
    out["initial_position"] = None if ip is None else ip.astype(float)
    v = _get(raw, "valid", ("T", "N"), required=False, dims=dims)
    out["valid"] = None if v is None else v.astype(bool)
    if len(out["sensor_positions"]) < 4:
        raise InputError(
            f"key 'sensor_positions': expected N >= 4 sensors, got {len(out['sensor_positions'])}"
        )
    if not np.all(np.isfinite(out["timestamps"])):
        raise InputError("key 'timestamps': expected finite values")
    return out


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _vec(v):
    if v is None:
        return None
    return [_num(a) for a in np.asarray(v, dtype=float).reshape(-1)]


def localize(data: dict, noise_T: float = DEFAULT_NOISE_T, estimate_moment: bool = True,
             saturation_T: float = AK8963_RANGE_UT * 1e-6, progress: bool = True) -> dict:
    """Run the localizer over validated input arrays; returns the contract-3 JSON dict."""
    from tqdm import tqdm

    s = data["sensor_positions"]
    R = data["readings"]
    T = len(R)
    loc = Localizer(
        s,
        background=data["background"],
        capsule_moment=data["capsule_moment"] or CAPSULE_N38SH_RING.moment,
        estimate_moment=estimate_moment,
        noise_T=noise_T,
    )
    if data["initial_position"] is not None:
        loc.seed(data["initial_position"])
    valid = data["valid"]
    ap, am = data["actuator_positions"], data["actuator_moments"]
    frames, times = [], []
    for k in tqdm(range(T), desc="rrma-localize", unit="frame", file=sys.stderr,
                  disable=not progress or T < 500):
        r = R[k]
        v = np.all(np.isfinite(r), axis=1) & np.all(np.abs(r) < saturation_T, axis=1)
        if valid is not None:
            v &= valid[k]
        f = MagFrame(seq=k, t=float(data["timestamps"][k]), readings=np.nan_to_num(r),
                     valid=v)
        t0 = time.perf_counter()
        if ap is not None:
            est = loc.update(f, ap[k], am[k])
        else:
            est = loc.update(f)
        times.append(time.perf_counter() - t0)
        frames.append(
            {
                "t": f.t,
                "position": _vec(est.position),
                "moment_dir": _vec(est.moment_dir),
                "axis": _vec(est.axis),
                "residual_rms_T": _num(est.residual_rms_T),
                "ok": bool(est.ok),
                "moment": _num(est.moment),
                "position_std_m": _num(est.position_std_m),
                "moment_dir_std_rad": _num(est.info.get("moment_dir_std_rad", math.inf)),
                "reinit": bool(est.info.get("reinit", False)),
                "fit_position": _vec(est.info.get("fit_position")),
                "axis_source": str(est.info.get("axis_source", "none")),
                "axis_sign": str(est.info.get("axis_sign", "none")),
                "calibrated": bool(est.info.get("calibrated", False)),
            }
        )
    ms = np.asarray(times) * 1e3
    act = loc.actuator_model() if ap is not None else None
    if act is not None and act["settled_frames"] == 0:
        act = None  # nothing learnt: the prior is not an estimate
    return {
        "frames": frames,
        "per_frame_ms_median": _num(np.median(ms)) if T else None,
        "per_frame_ms_p99": _num(np.percentile(ms, 99)) if T else None,
        "n_frames": T,
        "ok_fraction": _num(np.mean([f["ok"] for f in frames])) if T else None,
        # what `position` is: the causal tracker's estimate (the per-frame fit is
        # `fit_position`), as the controller and the console use it
        "position_source": "tracker",
        "session_moment_Am2": _num(loc.session_moment_Am2) if loc.calibrated else None,
        # contract 19: the actuator's true moment over the given one, and its centre
        # relative to the given positions (world axes), as the session estimated them
        "actuator_moment_scale": None if act is None else _num(act["moment_scale"]),
        "actuator_moment_scale_std": None if act is None else _num(act["moment_scale_std"]),
        "actuator_offset_m": None if act is None else _vec(act["offset_m"]),
        "actuator_offset_std_m": None if act is None else _vec(act["offset_std_m"]),
    }


def _parser() -> argparse.ArgumentParser:
    ap = OneLineParser(
        prog=PROG,
        description="Offline 6-D localization of recorded raw magnetometer frames (contract 3).",
    )
    ap.add_argument("input", help="INPUT.npz (contract-3 keys) or a recording .mcap")
    ap.add_argument("--json", default="-", metavar="PATH|-", type=output_file(stdout=True),
                    help="output JSON ('-': stdout; else its directory must exist)")
    ap.add_argument("--noise-uT", type=NOISE_UT, default=DEFAULT_NOISE_T * 1e6,
                    help=f"sensor noise RMS per axis, in {NOISE_UT}; default %(default)s µT")
    ap.add_argument("--saturation-uT", type=SATURATION_UT, default=AK8963_RANGE_UT,
                    help=f"readings at or above this magnitude are invalid, in {SATURATION_UT}; "
                         "default %(default)s µT (AK8963)")
    ap.add_argument("--known-moment", action="store_true",
                    help="fit with the nominal moment magnitude (5-D) instead of estimating it")
    ap.add_argument("--strict", action="store_true",
                    help="a damaged or cut recording is an error (default: localize the "
                         "frames that can be read and say on stderr how many could not)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = parse_args(_parser(), argv)
    if isinstance(a, int):
        return a
    try:
        data, raw, report = read_input(a.input)
        report_damage(PROG, report, a.strict)
        result = localize(data, noise_T=a.noise_uT * 1e-6, estimate_moment=not a.known_moment,
                          saturation_T=a.saturation_uT * 1e-6, progress=not a.no_progress)
    except ValueError as e:  # InputError, RecordingError
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    if report is not None:  # a recording: compare with what the session logged
        from core.recording import compare_with_logged

        cmp = compare_with_logged(raw, result["frames"])
        result["logged_comparison"] = cmp
        print(f"{PROG}: vs. logged localization: {json.dumps(cmp)}", file=sys.stderr)
    text = json.dumps(result, allow_nan=False)
    if a.json == "-":
        sys.stdout.write(text + "\n")
    else:
        try:
            Path(a.json).write_text(text + "\n")
        except OSError as e:
            print(f"{PROG}: error: --json {a.json}: {e.strerror or e}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
