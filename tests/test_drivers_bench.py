"""``rrma-bench drivers`` (was ``rrma-hw bench``): driver-side costs against the simulated
peers, no hardware; its report through ``emit_report`` (JSON to PATH or stdout)."""

from __future__ import annotations

import json
import math

from bench import cli as bench

MEASUREMENTS = {"rmd_round_trip", "rmd_control_tick_0xA4_plus_0x92", "frame_decode",
                "link_pipeline", "ur5_servo_call"}


def _timings_are_sound(res: dict, n: int) -> None:
    for key in ("rmd_round_trip", "rmd_control_tick_0xA4_plus_0x92", "ur5_servo_call"):
        s = res[key]
        assert s["n"] == n
        assert 0 < s["median_us"] <= s["p99_us"] < 1e6, (key, s)
    assert res["frame_decode"]["frames"] == n and res["frame_decode"]["frame_bytes"] == 581
    assert 0 < res["frame_decode"]["us_per_frame"] < 1e5
    link = res["link_pipeline"]
    assert link["frames_per_s"] > 0 and math.isclose(
        link["encode_send_decode_scale_us_per_frame"], 1e6 / link["frames_per_s"])


def test_drivers_reports_every_measurement_as_json_on_stdout(capsys):
    assert bench.main(["drivers", "--n", "20", "--json", "-"]) == 0
    out, err = capsys.readouterr()
    res = json.loads(out)  # stdout is the JSON alone
    assert set(res) == MEASUREMENTS
    _timings_are_sound(res, 20)
    # the text report goes to stderr, one line per measurement
    assert [ln.split(":")[0] for ln in err.strip().splitlines()] == list(res)


def test_drivers_writes_the_json_file_and_prints_the_text(capsys, tmp_path):
    path = tmp_path / "drivers.json"
    assert bench.main(["drivers", "--n", "5", "--json", str(path)]) == 0
    out, err = capsys.readouterr()
    res = json.loads(path.read_text())
    assert set(res) == MEASUREMENTS
    _timings_are_sound(res, 5)
    assert "frame_decode: us_per_frame=" in out and "frames=5" in out and err == ""
