"""Every numeric flag of rrma-analyze, rrma-bench and rrma-hw has a stated range (in its
--help, with the unit) and every output path is checked, before any work starts: a bad
value is one line naming the flag, the value and the range, exit status 2, no traceback,
and no subcommand's run begun (core.cli.args)."""

from __future__ import annotations

import argparse
import importlib

import pytest

from bench import cli as bench
from core.cli import analyze
from core.cli.args import Bounded, BoundedList, bounded, output_dir, output_file
from hardware import cli as hw

NOWHERE = "/nonexistent-rrma-dir"


def _parsers():
    """(name, parser) of every (sub)command of the three CLIs."""
    roots = [("rrma-analyze", analyze.build_parser()), ("rrma-bench", bench.build_parser()[0]),
             ("rrma-hw", hw.build_parser())]
    out = []
    while roots:
        name, p = roots.pop()
        out.append((name, p))
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                roots += [(f"{name} {k}", sp) for k, sp in a.choices.items()]
    return out


def _actions():
    return [pytest.param(p, a, id=f"{name} {'/'.join(a.option_strings) or a.dest}")
            for name, p in _parsers() for a in p._actions
            if not isinstance(a, argparse._SubParsersAction | argparse._HelpAction)]


#: the one numeric flag checked in run() instead (tests/test_localization.py builds the
#: parser itself and expects run() to reject --seconds); its help still states the range
#: flags a subcommand's run() checks itself (a ValueError naming the flag, before its
#: work), not the parser → the function that does that run's work (module, name)
CHECKED_IN_RUN = {("rrma-bench localization", "--seconds"):
                  ("hardware.sim.recording_npz", "simulate_run")}


@pytest.mark.parametrize("parser, action", _actions())
def test_every_numeric_flag_states_its_range(parser, action):
    name = parser.prog.replace("usage: ", "")
    if isinstance(action.type, Bounded | BoundedList):
        assert str(action.type) in action.help % {"default": action.default}
        if action.default is not None and not isinstance(action.default, str):
            values = action.default if isinstance(action.type, BoundedList) else [action.default]
            item = action.type.item if isinstance(action.type, BoundedList) else action.type
            assert all(item.contains(v) for v in values), (action.default, str(item))
    else:  # no bare int/float flag is left
        flag = action.option_strings[0] if action.option_strings else action.dest
        assert action.type not in (int, float) or (name, flag) in CHECKED_IN_RUN, flag


def _refuse_work(*_a, **_k):
    raise AssertionError("the work started before the flags were checked")


def _bench(argv, capsys, monkeypatch):
    """rrma-bench on ``argv``, every subcommand's run() watched and the work of the runs
    that check flags themselves refused: (exit status, stdout, stderr, the subcommands
    whose run() was entered)."""
    _parser, modules = bench.build_parser()
    entered: list[str] = []

    def watched(name, run):
        def run_watched(args):
            entered.append(name)
            return run(args)
        return run_watched

    for name, mod in modules.items():
        monkeypatch.setattr(mod, "run", watched(name, mod.run))
    for module, work in CHECKED_IN_RUN.values():
        monkeypatch.setattr(importlib.import_module(module), work, _refuse_work)
    rc = bench.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err, entered


def _nothing_ran(argv, entered) -> bool:
    """No run() began, or only the one that checks this flag itself (its work refused)."""
    if (f"rrma-bench {argv[0]}", argv[1]) in CHECKED_IN_RUN:
        return entered == [argv[0]]
    return entered == []


@pytest.mark.parametrize(
    "argv, expect",
    [
        # the hardening issue's cases
        (["magnetics", "--poses", "1000000000"], "--poses: 1000000000 is outside the allowed "
                                                 "range [1, 100000] poses"),
        (["magnetics", "--repeats", "2"], "--repeats: 2 is outside"),
        (["magnetics", "--repeats", "1e9"], "--repeats: '1e9' is not an integer"),
        (["localization", "--seconds", "1e9"], "--seconds: 1000000000.0 is outside the allowed "
                                               "range [1.5, 60] s"),
        (["localization", "--seconds", "nan"], "--seconds: nan is outside"),
        (["localization", "--realistic-seeds", "1000"], "[1, 20] seeds"),
        (["localization", "--seed", "-1"], "--seed: -1 is outside the allowed range "
                                           "[0, 4294967295]"),
        (["sim", "--duration", "1e9"], "--duration: 1e9 is outside the allowed range "
                                       "[0.01, 3600] s"),
        (["sim", "--theta-ar-deg", "0.001"], "--theta-ar-deg: 0.001 is outside the allowed range "
                                             "[10, 180] °"),
        (["sim", "--speed-dps", "5000"], "[30, 720] °/s"),
        (["sim", "--seed", "2e9"], "--seed: '2e9' is not an integer"),
        (["propulsion", "--trials", "1000000"], "--trials: 1000000 is outside the allowed range "
                                                "[1, 50] runs"),
        (["propulsion", "--jobs", "100000"], "--jobs: 100000 is outside"),
        (["propulsion", "--time-limit", "1e9"], "--time-limit: 1e9 is outside the allowed range "
                                                "[0.01, 3600] s"),
        (["propulsion", "--stuck-time-s", "0"], "--stuck-time-s: 0 is outside the allowed range "
                                                "[1, 1000000] s"),
        (["propulsion", "--d-mm", "1e308"], "--d-mm: 1e308 is outside the allowed range "
                                            "[100, 250] mm"),
        (["propulsion", "--alpha-deg", "nan"], "--alpha-deg: nan is outside"),
        (["propulsion", "--seed", "-3"], "--seed: -3 is outside"),
        (["sweep", "--trials", "100"], "--trials: 100 is outside the allowed range [1, 10] runs"),
        (["sweep", "--alpha-list", "0,80"], "--alpha-list: in '0,80': 80 is outside the allowed "
                                            "range [-30, 30] °"),
        (["sweep", "--d-list", "60"], "[100, 250] mm"),
        (["sweep", "--mu-list", ",".join(["0.01"] * 21)], "--mu-list: 21 values"),
        (["sweep", "--stiffness-list", "0"], "(0, 100] × nominal"),
        (["sweep", "--time-limit", "0"], "--time-limit: 0 is outside"),
        (["realtime", "--duration", "86400"], "--duration: 86400 is outside the allowed range "
                                              "[0.1, 3600] s"),
        (["realtime", "--rt-priority", "100"], "--rt-priority: 100 is outside the allowed range "
                                               "[1, 99]"),
        (["recording", "--minutes", "1e6"], "--minutes: 1e6 is outside the allowed range "
                                            "[0, 120] min"),
        (["recording", "--paced-seconds", "-1"], "--paced-seconds: -1 is outside"),
        (["recording", "--replay-minutes", "inf"], "--replay-minutes: inf is outside"),
        (["drivers", "--n", "1000000000"], "--n: 1000000000 is outside the allowed range "
                                           "[1, 100000] repetitions"),
        (["loop", "--seconds", "0.5"], "--seconds: 0.5 is outside the allowed range [1, 3600] s"),
        (["loop", "--rt-priority", "100"], "--rt-priority: 100 is outside the allowed range "
                                           "[0, 99]"),
        (["console-rate", "--seconds", "1e9"], "--seconds: 1e9 is outside the allowed range "
                                               "[1, 3600] s"),
    ],
)
def test_bench_numbers_out_of_range(argv, expect, capsys, monkeypatch):
    rc, out, err, entered = _bench(argv + (["--no-progress"] if argv[0] in (
        "sim", "propulsion", "sweep", "realtime") else []), capsys, monkeypatch)
    assert rc == 2 and out == ""
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"rrma-bench {argv[0]}: error: argument ") and expect in err, err
    assert _nothing_ran(argv, entered), entered


@pytest.fixture
def a_file(tmp_path):
    f = tmp_path / "a-file"
    f.write_text("keep me\n")
    return f


@pytest.mark.parametrize(
    "argv, expect",
    [
        (["propulsion", "--json", f"{NOWHERE}/x.json"],
         f"--json: cannot write '{NOWHERE}/x.json': directory '{NOWHERE}' does not exist"),
        (["propulsion", "--record", "{file}"], "--record: '{file}' exists and is not a directory"),
        (["propulsion", "--record", "{file}/sub"], "--record: cannot create '{file}/sub': "
                                                   "'{file}' is not a directory"),
        (["propulsion", "--json", "{dir}"], "--json: '{dir}' is a directory"),
        (["sweep", "--out", "{file}"], "--out: '{file}' exists and is not a directory"),
        (["recording", "--dir", "{file}"], "--dir: '{file}' exists and is not a directory"),
        (["recording", "--json", f"{NOWHERE}/r.json"], "--json: cannot write"),
        (["recording", "--replay-file", f"{NOWHERE}/r.mcap"], "--replay-file: "
                                                             f"'{NOWHERE}/r.mcap' does not exist"),
        (["magnetics", "--json", f"{NOWHERE}/m.json"], "--json: cannot write"),
        (["localization", "--json", "{dir}"], "--json: '{dir}' is a directory"),
        (["sim", "--json", f"{NOWHERE}/s.json"], "--json: cannot write"),
        (["realtime", "--json", f"{NOWHERE}/r.json"], "--json: cannot write"),
        (["drivers", "--json", f"{NOWHERE}/b.json"], "--json: cannot write"),
        (["loop", "--json", "{dir}"], "--json: '{dir}' is a directory"),
        (["console-rate", "--json", f"{NOWHERE}/c.json"], "--json: cannot write"),
    ],
)
def test_bench_paths_checked_before_the_run(argv, expect, capsys, monkeypatch, a_file,
                                            tmp_path):
    fill = {"file": str(a_file), "dir": str(tmp_path)}
    argv = [a.format(**fill) for a in argv]
    rc, out, err, entered = _bench(argv, capsys, monkeypatch)
    assert rc == 2 and out == "" and "Traceback" not in err
    assert err.count("\n") == 1 and expect.format(**fill) in err, err
    assert _nothing_ran(argv, entered), entered
    assert a_file.read_text() == "keep me\n"


def test_stdout_stays_allowed_where_it_was(capsys):
    p = argparse.ArgumentParser()
    p.add_argument("--json", type=output_file(stdout=True))
    p.add_argument("--csv", type=output_file())
    assert p.parse_args(["--json", "-"]).json == "-"
    with pytest.raises(SystemExit):
        p.parse_args(["--csv", "-"])
    assert "'-' (stdout) is not allowed here" in capsys.readouterr().err


def test_an_output_dir_may_be_created_below_missing_parents(tmp_path):
    t = output_dir()
    assert t(str(tmp_path / "a" / "b")) == str(tmp_path / "a" / "b")  # created by the run
    assert not (tmp_path / "a").exists()  # parsing has no side effect


def test_recording_keeps_the_other_files_of_an_existing_dir(tmp_path, capsys):
    """--dir naming an existing folder: the benchmark removes its own files only (it used
    to delete the whole folder without --keep)."""
    (tmp_path / "mine.txt").write_text("data")
    assert bench.main(["recording", "--minutes", "0", "--paced-seconds", "0",
                       "--replay-minutes", "0", "--dir", str(tmp_path)]) == 0
    assert (tmp_path / "mine.txt").read_text() == "data"
    new = tmp_path / "new"
    assert bench.main(["recording", "--minutes", "0", "--paced-seconds", "0",
                       "--replay-minutes", "0", "--dir", str(new)]) == 0
    assert not new.exists()  # made by the run, removed by it


def test_bounded_messages_and_checks():
    r = bounded(0.04, 0.5, "m")
    assert str(r) == "[0.04, 0.5] m" and r("0.15") == 0.15
    with pytest.raises(argparse.ArgumentTypeError, match=r"^1e308 is outside the allowed "
                                                         r"range \[0.04, 0.5\] m$"):
        r("1e308")
    with pytest.raises(ValueError, match=r"argument --d: 0.6 is outside .* \(why\)$"):
        r.check("--d", 0.6, "why")
    assert str(bounded(0, 180, "°", lo_open=True)) == "(0, 180] °"
    n = bounded(1, 10, integer=True)
    assert n("3") == 3 and not n.contains(2.5) and not n.contains(True)
    lst = BoundedList(r, 2)
    assert lst("0.1, 0.2") == [0.1, 0.2]
    with pytest.raises(argparse.ArgumentTypeError, match="3 values"):
        lst("0.1,0.2,0.3")
