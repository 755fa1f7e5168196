"""``rrma-hw``: check table, motor and array bring-up commands, error messages."""

from __future__ import annotations

import argparse
import re

import numpy as np
import pytest

from hardware.cli import build_parser, main


def run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def rows(out: str) -> dict[str, list[str]]:
    table = {}
    for line in out.splitlines():
        parts = line.split()
        if parts and parts[0] in ("arm", "motor", "array"):
            table[parts[0]] = parts
    return table


def test_check_all_sim(capsys):
    rc, out, err = run(capsys, "check")
    assert rc == 0, out + err
    t = rows(out)
    assert set(t) == {"arm", "motor", "array"}
    for dev in t.values():
        assert dev[1] == "sim" and dev[2:5] == ["ok", "ok", "ok"]
    assert "angle=180.00 deg" in out  # the world's motor, read over the CAN protocol
    assert "protocol=v1 CAN bus state=ACTIVE bitrate not readable: simulated" in out
    assert "80 sensors, 80 valid" in out


def test_check_reports_failures_per_device(capsys, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[array]\nbackend = "serial"\nport = "/dev/nonexistent-rrma"\n')
    rc, out, err = run(capsys, "check", "--config", str(cfg))
    assert rc == 1
    t = rows(out)
    assert t["array"][1:3] == ["serial", "FAIL"] and t["motor"][2:5] == ["ok", "ok", "ok"]
    assert "array.port='/dev/nonexistent-rrma'" in out


def test_bad_config_is_one_line_naming_the_key(capsys, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[motor]\nbackend = "can"\n')
    rc, out, err = run(capsys, "check", "--config", str(cfg))
    assert rc != 0
    assert len(err.strip().splitlines()) == 1
    assert "motor.backend" in err and "sim, rmd" in err


@pytest.mark.parametrize(
    "argv",
    [
        ["--help"],
        ["check", "--help"],
        ["motor", "--help"],
        ["motor", "speed", "--help"],
        ["motor", "position", "--help"],
        ["array", "--help"],
        ["array", "background", "--help"],
        ["array", "calibrate", "--help"],
    ],
)
def test_help(capsys, argv):
    with pytest.raises(SystemExit) as ei:
        main(argv)
    assert ei.value.code == 0
    assert "usage: rrma-hw" in capsys.readouterr().out


def test_motor_angle_and_status(capsys):
    rc, out, _ = run(capsys, "motor", "angle")
    assert rc == 0 and out.strip() == "angle=180.00 deg"
    rc, out, _ = run(capsys, "motor", "status")
    assert rc == 0 and "voltage=24.0 V" in out and "errors=none" in out


def test_motor_speed_for_a_duration(capsys):
    rc, out, _ = run(capsys, "motor", "speed", "90", "--duration", "0.5")
    assert rc == 0
    angles = [float(a) for a in re.findall(r"angle=([-\d.]+) deg", out)]
    assert len(angles) == 5 and angles == sorted(angles)
    assert angles[-1] - 180.0 == pytest.approx(90 * 0.5, abs=3.0)  # simulated time
    assert out.strip().endswith("stopped")


def test_motor_position(capsys):
    rc, out, _ = run(capsys, "motor", "position", "200", "--max-speed", "100",
                     "--duration", "0.5")
    assert rc == 0
    assert float(re.findall(r"angle=([-\d.]+)", out)[-1]) == pytest.approx(200.0, abs=0.1)


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["motor", "speed", "5000"], "DPS: 5000 is outside the allowed range [-1500, 1500] dps"),
        # within the flag's range, outside the configuration's limits.motor_max_speed_dps
        (["motor", "speed", "800"], "DPS: 800.0 is outside the allowed range [-720, 720] dps "
                                    "(limits.motor_max_speed_dps"),
        (["motor", "position", "10", "--max-speed", "0"],
         "--max-speed: 0 is outside the allowed range (0, 1500] dps"),
        (["motor", "position", "10", "--max-speed", "1000"],
         "--max-speed: 1000.0 is outside the allowed range (0, 720] dps"),
        (["motor", "position", "1e9"], "DEG: 1e9 is outside the allowed range [-36000, 36000] °"),
        (["motor", "speed", "10", "--duration", "-1"], "--duration: -1 is outside"),
        (["motor", "speed", "10", "--duration", "1e9"], "[0, 3600] s"),
        (["array", "stream", "--frames", "0"], "--frames: 0 is outside the allowed range"),
        (["array", "stream", "--frames", "1000000000"], "[1, 60000] frames"),
        (["array", "background", "--out", "b.npz", "--frames", "1e9"], "--frames: '1e9' is not"),
        (["array", "calibrate", "--out", "x.npz", "--heights-m", "a"], "--heights-m"),
        (["array", "calibrate", "--out", "x.npz", "--heights-m", "0.01"], "[0.1, 0.4] m"),
        (["array", "calibrate", "--out", "x.npz", "--spacing-m", "1e-9"],
         "--spacing-m: 1e-9 is outside the allowed range [0.05, 0.3] m"),
        (["array", "calibrate", "--out", "x.npz", "--frames-per-pose", "0"], "[1, 100] frames"),
        (["array", "calibrate", "--out", "x.npz", "--max-poses", "-1"], "[0, 100000] poses"),
        # output paths, checked before any device is opened
        (["array", "background", "--out", "/nonexistent-rrma/b.npz"], "--out: cannot write"),
        (["array", "calibrate", "--out", "/nonexistent-rrma/c.npz"], "does not exist"),
        (["array", "calibrate", "--out", "."], "--out: '.' is a directory"),
    ],
)
def test_bad_flags_exit_2_with_one_line(capsys, monkeypatch, argv, flag):
    import hardware.opening

    def refuse(*_a, **_k):
        raise AssertionError("a device was opened before the flags were checked")

    monkeypatch.setattr(hardware.opening, "open_devices", refuse)  # every command's way in
    rc, out, err = run(capsys, *argv)  # refused before any device is opened
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and flag in err, err
    assert "Traceback" not in err and out == ""


def test_bad_backend_less_config_is_one_line_naming_the_key(capsys, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[arm]\nhost = "10.1.2.3"\n')
    rc, out, err = run(capsys, "check", "--config", str(cfg))
    assert rc != 0 and len(err.strip().splitlines()) == 1
    assert 'arm.host is set but arm.backend is "sim" (default): set arm.backend = "ur5"' in err


def test_array_stream(capsys):
    rc, out, _ = run(capsys, "array", "stream", "--frames", "3")
    assert rc == 0
    assert [int(s) for s in re.findall(r"seq=(\d+)", out)] == [1, 2, 3]
    assert out.count("valid=80/80") == 3


def test_array_background(capsys, tmp_path):
    path = tmp_path / "bg.npz"
    rc, out, _ = run(capsys, "array", "background", "--out", str(path), "--frames", "20",
                     "--quiet")
    assert rc == 0 and path.exists()
    with np.load(path) as z:
        assert z["background"].shape == (80, 3) and np.all(np.isfinite(z["background"]))
        assert np.all(z["count"] == 20) and z["sensor_positions"].shape == (80, 3)


def test_array_calibrate_recovers_the_simulated_gains(capsys, tmp_path):
    """The sweep's moments come from arm pose + roll + motor angle (θ_ax = φ + roll): if that
    chain were wrong, the fitted gains would not match the simulator's hidden ones."""
    from hardware.sim.world import SimWorld

    path = tmp_path / "cal.npz"
    rc, out, err = run(capsys, "array", "calibrate", "--out", str(path), "--max-poses", "36",
                       "--frames-per-pose", "2", "--quiet")
    assert rc == 0, err
    truth = SimWorld(tube="straight", seed=0).array._truth.gain  # same seed as the default
    with np.load(path) as z:
        gain = z["gain"]
    err_per_sensor = np.abs(gain - truth).reshape(80, -1).max(axis=1)
    assert np.median(err_per_sensor) < 0.02  # the gain errors themselves are ~1 % (1 σ)
    # and the identity would be clearly worse: the fit saw the hidden errors
    ident = np.abs(np.eye(3) - truth).reshape(80, -1).max(axis=1)
    assert np.median(err_per_sensor) < 0.7 * np.median(ident)


def test_bench_left_rrma_hw_for_rrma_bench_drivers(capsys):
    """rrma-hw keeps the device commands: ``rrma-hw bench`` names the new command."""
    for argv in (["bench"], ["bench", "--n", "20", "--json", "-"]):
        rc, out, err = run(capsys, *argv)
        assert rc == 2 and out == ""
        assert len(err.strip().splitlines()) == 1 and "`rrma-bench drivers`" in err, err
    subs = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert "bench" not in subs.choices and {"check", "arm", "motor", "array"} <= set(subs.choices)


def test_check_reports_a_simulated_v3_drive(capsys, tmp_path):
    cfg = tmp_path / "v3.toml"
    cfg.write_text('[sim]\nmotor_protocol = "v3"\n')
    rc, out, err = run(capsys, "check", "--config", str(cfg))
    assert rc == 0, out + err
    assert rows(out)["motor"][2:5] == ["ok", "ok", "ok"]
    assert "protocol=v3 CAN bus state=ACTIVE" in out
