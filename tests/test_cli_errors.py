"""Usage errors of `formation-sitl sim|bench|up|demo|gcs`: exit 2 and one line naming the flag;
accurate help texts; `up`'s report when the tlog has no vehicle position; the per-vehicle
summary in report.json. All in-process: no SITL run, nothing is started."""

from __future__ import annotations

import dataclasses
import json
import re
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

import formation_sitl_cli
import gcs.cli as gcs_cli
from engine import outcome
from engine.up_plan import UpConfig
from formation_core.errors import ConfigError, ScenarioError
from formation_core.scenario import load_scenario
from launcher import up
from vehicle_sim.testing import free_udp_port

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "scenarios" / "paper.toml"


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """Run `formation-sitl ARGV` in-process: (exit status, stdout, stderr)."""
    try:
        rc = formation_sitl_cli.main(argv)
    except SystemExit as exc:
        rc = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return rc, out, err


def _lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def _flat(text: str) -> str:
    return " ".join(text.split())


def _flag_help(help_text: str, flag: str) -> str:
    """The help of FLAG in an argparse --help output ("" if it has none)."""
    options = _flat(help_text.split("\noptions:", 1)[1])
    m = re.search(rf"(?:^| ){flag}(?: [A-Z_:\[\]@]+)? (.*?)(?= --[a-z]|$)", options)
    return m.group(1) if m else ""


# ------------------------------------------------------------------ 1: sim and bench


@pytest.mark.parametrize(("argv", "key"), [
    (["sim", str(PAPER), "--seed", "abc"], "--seed"),
    (["sim"], "scenario"),
    (["sim", str(PAPER), "--optimizer", "nope"], "--optimizer"),
    (["bench", str(PAPER), "--seeds", "x"], "--seeds"),
    (["bench"], "scenario"),
])
def test_sim_and_bench_usage_errors_are_one_line(
        argv: list[str], key: str, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = _cli(argv, capsys)
    lines = _lines(err)
    assert rc == 2
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"formation-sitl {argv[0]}: ") and key in lines[0], lines
    assert out == ""


def test_bench_help_gives_the_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = _cli(["bench", "--help"], capsys)
    assert rc == 0
    for flag, default in (("--instances", "40"), ("--seeds", "5"),
                          ("--baseline-instances", "10")):
        assert f"(default {default})" in _flag_help(out, flag), (flag, out)


# ------------------------------------------------------------------ 2, 3: help texts


def test_demo_help_is_its_own(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = _cli(["demo", "--help"], capsys)
    assert rc == 0
    usage = _flat(out.split("\n\n")[0])
    assert usage.startswith("usage: formation-sitl demo ")
    assert "scenario" not in usage and "positional arguments" not in out
    text = _flat(out)
    assert "scenarios/paper.toml" in text and "--speedup 10" in text and "out/demo" in text
    assert "(default out/demo)" in text and "(default 10)" in text


def test_demo_takes_no_scenario(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = _cli(["demo", str(PAPER)], capsys)
    lines = _lines(err)
    assert rc == 2
    assert len(lines) == 1 and lines[0].startswith("formation-sitl demo: "), lines
    assert "unrecognized arguments" in lines[0]
    assert out == ""


def test_up_help_qgc_recipe_and_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = _cli(["up", "--help"], capsys)
    text = _flat(out)
    assert rc == 0
    assert "14551 for QGC" not in text
    assert "--gcs-port 14560 --gcs-url udpout:127.0.0.1:14550" in text
    for flag, default in (("--out", "out/up"), ("--speedup", ": as fast as the CPU allows"),
                          ("--gcs-port", "14550"), ("--relay-port", "14551"),
                          ("--zenoh-port", "7447"), ("--hang-grace-s", "60")):
        assert f"(default{default if default.startswith(':') else ' ' + default})" in \
            _flag_help(out, flag), (flag, out)
    assert "with --realtime: the pace, in (0, 100] (default 1)" in text
    assert "14540+I-1 for UAVs 1-10, 14600+I-11 from 11 on" in _flag_help(out, "--api-base-port")
    assert "START <= t < END" in _flag_help(out, "--blackout"), out


# ------------------------------------------------------------------ 4, 5, 6a: up's config


def _config(*flags: str) -> UpConfig:
    return up.config_from_args(up.build_parser().parse_args([str(PAPER), *flags]))


@pytest.mark.parametrize(("flags", "key"), [
    (("--gcs-port", "70000"), "--gcs-port"),
    (("--gcs-port", "0"), "--gcs-port"),
    (("--relay-port", "-1"), "--relay-port"),
    (("--api-base-port", "0"), "--api-base-port"),
    (("--api-base-port", "65533"), "--api-base-port"),  # 5 UAVs: up to 65537
    (("--zenoh-port", "65536"), "--zenoh-port"),
    (("--kill-agent", "7@10"), "--kill-agent"),
    (("--blackout", "9:1:2"), "--blackout"),
    (("--blackout", "1:1:2:9"), "PEER"),
    (("--gcs-url", "bogus"), "--gcs-url"),
    (("--gcs-url", "udpout:127.0.0.1:99999"), "--gcs-url"),
    (("--gcs-port", "14542"), "--gcs-port"),  # UAV 3's API port
    (("--relay-port", "14550"), "--relay-port"),  # the GCS port
    (("--zenoh-connect", "garbage"), "--zenoh-connect"),
    (("--out", "/proc/nope"), "--out"),
    (("--out", str(PAPER)), "--out"),  # a file
])
def test_up_refuses_bad_values_at_config_time(flags: tuple[str, ...], key: str) -> None:
    with pytest.raises(ConfigError) as err:
        _config(*flags)
    msg = str(err.value)
    assert key in msg and "\n" not in msg, msg


def test_up_refuses_a_scenario_name_that_is_no_zenoh_key_chunk(tmp_path: Path) -> None:
    # the name is the agents' formation id: sim runs it, up must refuse it before starting
    bad = tmp_path / "named.toml"
    bad.write_text(PAPER.read_text(encoding="utf-8").replace('name = "paper"', 'name = "a b"'),
                   encoding="utf-8")
    assert load_scenario(bad).name == "a b"
    with pytest.raises(ScenarioError) as err:
        up.config_from_args(up.build_parser().parse_args([str(bad)]))
    assert "scenario.name" in str(err.value) and str(bad) in str(err.value)


def test_up_resolves_a_relative_out_and_creates_nothing_at_config_time(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # the children run in the repository: a relative --out must not be theirs to resolve
    monkeypatch.chdir(tmp_path)
    try:
        cfg = _config("--out", "rel/run")
    except ConfigError as exc:  # whatever the ports on this machine
        assert str(exc).startswith("ports in use"), exc
    else:
        assert cfg.out == tmp_path / "rel" / "run"
    assert not (tmp_path / "rel").exists()


@pytest.mark.parametrize("blackout", ["*:1:2", "5:1:2:1"])
def test_up_accepts_blackouts_of_its_vehicles(blackout: str) -> None:
    # whatever the ports on this machine: an id error would come before the port check
    try:
        cfg = _config("--blackout", blackout)
    except ConfigError as exc:
        assert str(exc).startswith("ports in use"), exc
    else:
        assert cfg.blackouts == [blackout]


@pytest.mark.parametrize(("flags", "key"), [
    (("--gcs-port", "70000"), "--gcs-port"),
    (("--kill-agent", "7@10"), "--kill-agent"),
    (("--gcs-url", "bogus"), "--gcs-url"),
])
def test_up_bad_value_exits_2_with_one_line(
        flags: tuple[str, ...], key: str, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    out_dir = tmp_path / "out"
    try:  # a bad check would start a run: make sure it fails early instead
        _config(*flags)
    except ConfigError:
        pass
    else:
        pytest.fail(f"up accepted {flags}")
    rc, out, err = _cli(["up", str(PAPER), "--out", str(out_dir), *flags], capsys)
    lines = _lines(err)
    assert rc == 2
    assert len(lines) == 1, lines
    assert lines[0].startswith("formation-sitl up: ") and key in lines[0], lines
    assert out == ""
    assert not out_dir.exists()


# ------------------------------------------------------------------ 6b, 8: up's report


def _vehicle_exit_line(vid: int, **counters: int) -> str:
    base = {"rx_frames": 10, "bad_crc": 0, "unknown_msg": 0, "wrong_target": 0,
            "sp_accepted": 0, "sp_clamped": 0, "failsafe": 0, "tx_packets": 5}
    base.update(counters)
    return json.dumps({"event": "vehicle_exit", "t_s": 60.0, "wall_s": 12.0, "vehicles": {
        str(vid): {"mode": "GUIDED", "north_m": 1.0, "east_m": 2.0, "speed_mps": 20.0,
                   "heading_deg": 90.0, "counters": base}}}, separators=(",", ":"))


def test_vehicle_summaries_from_exit_lines(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "vehicle1.log").write_text(
        "INFO starting\n" + _vehicle_exit_line(1, failsafe=2, sp_clamped=7, sp_accepted=300,
                                               bad_crc=3, unknown_msg=4, wrong_target=5)
        + "\nINFO vehicle 1: 60.0 s simulated\n", encoding="utf-8")
    (logs / "vehicle2.log").write_text('{"event":"vehicle_exit","vehicles":{"2":\n',
                                       encoding="utf-8")  # cut short
    (logs / "vehicle3.log").write_text("Traceback (most recent call last):\n", encoding="utf-8")
    (logs / "vehicle4.log").write_text(_vehicle_exit_line(5), encoding="utf-8")  # not its id
    # vehicle5.log: missing
    got = outcome.vehicle_summaries(logs, [1, 2, 3, 4, 5])
    assert set(got) == {"1"}
    v1 = got["1"]
    assert v1["failsafe"] == 2 and v1["sp_clamped"] == 7 and v1["sp_accepted"] == 300
    assert v1["bad_crc"] == 3 and v1["unknown_msg"] == 4 and v1["wrong_target"] == 5
    assert "tx_packets" not in v1
    assert outcome.vehicle_summaries(tmp_path / "nowhere", [1]) == {}


@pytest.fixture
def launcher_without_positions(tmp_path: Path) -> Iterator[up.Launcher]:
    """A Launcher whose run produced a tlog without any vehicle position."""
    cfg = UpConfig(scenario_path=PAPER, scenario=load_scenario(PAPER),
                   out=tmp_path / "out", figures=False, realtime=True)
    launcher = up.Launcher(cfg)
    launcher.logs.mkdir(parents=True)
    (cfg.out / "run.tlog").write_bytes(b"")
    (launcher.logs / "vehicle1.log").write_text(_vehicle_exit_line(1, failsafe=1) + "\n",
                                                encoding="utf-8")
    launcher.deaths.append({"process": "vehicle2", "returncode": 2, "at_wall_s": 0.1})
    yield launcher


def test_up_report_without_positions_is_written_with_an_error(
        launcher_without_positions: up.Launcher, capsys: pytest.CaptureFixture[str]) -> None:
    launcher = launcher_without_positions
    rc = launcher._finish(1.5)
    _, err = capsys.readouterr()
    assert rc == 1
    lines = _lines(err)
    assert len(lines) == 1 and lines[0].startswith("formation-sitl up: "), lines
    assert "no vehicle position" in lines[0]
    report = json.loads((launcher.cfg.out / "report.json").read_text(encoding="utf-8"))
    assert "no vehicle position" in report["error"]
    assert report["deaths"] == launcher.deaths
    assert "processes" in report and "agents" in report
    assert report["vehicle_counters"]["1"]["failsafe"] == 1
    assert "min_separation_m" not in report


# ------------------------------------------------------------------ 7: gcs port in use


def _holding_udp(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    return s


def test_gcs_listen_in_use_names_the_port_not_the_relay(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    listen, relay = free_udp_port(), free_udp_port()
    monkeypatch.setattr(gcs_cli, "DEFAULT_RELAY", f"udpin:127.0.0.1:{relay}")
    with _holding_udp(listen):
        rc = gcs_cli.main(["--no-view", "--duration", "0.3",
                           "--listen", f"udpin:127.0.0.1:{listen}"])
    _, err = capsys.readouterr()
    lines = _lines(err)
    assert rc == 1
    assert len(lines) == 1, lines
    assert "relay" not in lines[0] and str(listen) in lines[0] and "--listen" in lines[0]


def test_gcs_default_relay_in_use_still_runs_without_it(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    listen, relay = free_udp_port(), free_udp_port()
    monkeypatch.setattr(gcs_cli, "DEFAULT_RELAY", f"udpin:127.0.0.1:{relay}")
    with _holding_udp(relay):
        rc = gcs_cli.main(["--no-view", "--duration", "0.3",
                           "--listen", f"udpin:127.0.0.1:{listen}"])
    _, err = capsys.readouterr()
    assert rc == 0
    assert f"relay udpin:127.0.0.1:{relay} in use; running without a relay" in err


def test_gcs_explicit_relay_in_use_names_its_port(
        capsys: pytest.CaptureFixture[str]) -> None:
    listen, relay = free_udp_port(), free_udp_port()
    with _holding_udp(relay):
        rc = gcs_cli.main(["--no-view", "--duration", "0.3",
                           "--listen", f"udpin:127.0.0.1:{listen}",
                           "--relay", f"udpin:127.0.0.1:{relay}"])
    _, err = capsys.readouterr()
    lines = _lines(err)
    assert rc == 1
    assert len(lines) == 1 and "--relay" in lines[0] and str(relay) in lines[0], lines


def _bare_launcher(tmp_path: Path, gcs: bool, realtime: bool = True,
                   agents: tuple[int, ...] = ()) -> up.Launcher:
    cfg = UpConfig(scenario_path=PAPER, scenario=load_scenario(PAPER),
                   out=tmp_path / "out", figures=False, gcs=gcs, realtime=realtime)
    launcher = up.Launcher(cfg)
    launcher.logs.mkdir(parents=True)
    for vid in agents:  # the exit summaries of agents that ran to the end in real time
        (launcher.logs / f"agent{vid}.log").write_text(json.dumps(
            {"agent": vid, "steps": 60, "deadline_misses": 0, "late_s_max": 0.2}) + "\n")
    return launcher


def test_up_with_a_crashed_child_exits_1_naming_it(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    launcher = _bare_launcher(tmp_path, gcs=False)
    launcher.deaths.append({"process": "agent2", "returncode": 1, "at_wall_s": 3.0})
    launcher.deaths.append({"process": "agent4", "at_sim_s": 50.0, "returncode": -9,
                            "killed_by": "--kill-agent"})
    assert launcher._finish(1.0) == 1
    err = _lines(capsys.readouterr().err)
    assert err[-1].startswith("formation-sitl up: 1 process death(s): agent2"), err
    report = json.loads((launcher.cfg.out / "report.json").read_text(encoding="utf-8"))
    assert "agent2" in report["error"] and "agent4" not in report["error"]


def test_up_with_only_the_requested_kill_exits_0(tmp_path: Path) -> None:
    launcher = _bare_launcher(tmp_path, gcs=False, agents=(1, 2, 3, 5))
    launcher.deaths.append({"process": "agent4", "uav": 4, "at_sim_s": 50.0, "returncode": -9,
                            "killed_by": "--kill-agent"})
    assert launcher._finish(1.0) == 0
    report = json.loads((launcher.cfg.out / "report.json").read_text(encoding="utf-8"))
    assert "error" not in report


def test_realtime_up_whose_agents_were_late_exits_3_unless_allowed(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    launcher = _bare_launcher(tmp_path, gcs=False, agents=(1, 2, 3, 4, 5))
    (launcher.logs / "agent3.log").write_text(json.dumps(
        {"agent": 3, "steps": 60, "deadline_misses": 4, "late_s_max": 2.5}) + "\n")
    assert launcher._finish(1.0) == 3
    err = capsys.readouterr().err
    assert "REAL-TIME RUN INVALID: 4 missed deadline(s)" in err and "2.50" in err, err
    report = json.loads((launcher.cfg.out / "report.json").read_text(encoding="utf-8"))
    assert report["realtime_valid"] is False and report["realtime_late"]["deadline_misses"] == 4
    launcher.cfg = dataclasses.replace(launcher.cfg, allow_late=True)
    assert launcher._finish(1.0) == 0
    ok = _bare_launcher(tmp_path / "ok", gcs=False, agents=(1, 2, 3, 4, 5))
    assert ok._finish(1.0) == 0
    assert json.loads((ok.cfg.out / "report.json").read_text())["realtime_valid"] is True


def test_lockstep_up_without_the_clocks_record_names_its_log(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    launcher = _bare_launcher(tmp_path, gcs=True, realtime=False)
    assert launcher._finish(1.0) == 1
    err = _lines(capsys.readouterr().err)
    assert "the clock recorded no run (it never started)" in err[-1], err
    (launcher.logs / "clock.log").write_text("formation-sitl clock: zenoh: refused\n")
    assert launcher._finish(1.0) == 1
    err = _lines(capsys.readouterr().err)
    assert "the clock recorded no run" in err[-1] and "clock.log" in err[-1], err


def test_up_without_a_tlog_reports_the_missing_numbers(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    launcher = _bare_launcher(tmp_path, gcs=True)
    assert launcher._finish(1.0) == 1
    err = _lines(capsys.readouterr().err)
    assert "no safety numbers" in err[-1] and "run.tlog" in err[-1], err
    report = json.loads((launcher.cfg.out / "report.json").read_text(encoding="utf-8"))
    assert "no safety numbers" in report["error"]


# ------------------------------------------------------------------ review: files and values


@pytest.mark.parametrize(("flags", "key"), [
    (["--log-level", "LOUD"], "--log-level"),
    (["--zenoh-config", "/nonexistent/z.json5"], "--zenoh-config"),
    (["--log-jsonl", "/proc/nope/x.jsonl"], "--log-jsonl"),
    (["--seed", "-1"], "--seed"),
    (["--mavlink-url", "bogus"], "--mavlink-url"),
    (["--duration", "-5"], "--duration"),
    (["--duration", "nan"], "--duration"),
    (["--setpoint-hz", "inf"], "--setpoint-hz"),
    (["--blackout", "9:1:2"], "--blackout"),
])
def test_agent_check_refuses_what_the_run_would_trip_on(
        flags: list[str], key: str, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = _cli(["agent", "--id", "1", "--scenario", str(PAPER), *flags, "--check"],
                        capsys)
    lines = _lines(err)
    assert rc == 2 and len(lines) == 1, lines
    assert lines[0].startswith("formation-sitl agent: ") and key in lines[0], lines


def test_agent_zenoh_config_syntax_error_is_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "z.json5"
    bad.write_text('{mode: "peer", bogus', encoding="utf-8")
    rc, _, err = _cli(["agent", "--id", "1", "--scenario", str(PAPER), "--zenoh-config",
                       str(bad), "--check"], capsys)
    lines = _lines(err)
    assert rc == 2 and len(lines) == 1 and "line:col 1:" in lines[0], lines
    assert ".rs:" not in lines[0], lines  # no Rust source path
    good = tmp_path / "ok.json5"
    good.write_text('{mode: "peer"}', encoding="utf-8")
    rc, _, err = _cli(["agent", "--id", "1", "--scenario", str(PAPER), "--zenoh-config",
                       str(good), "--log-level", "debug", "--check"], capsys)
    assert rc == 0, err


@pytest.mark.parametrize("flag", ["--tlog", "--snapshot"])
def test_gcs_output_files_are_checked_before_anything_opens(
        flag: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for path, what in ((tmp_path / "no" / "f", "no directory"), (tmp_path, "is a directory")):
        rc, _, err = _cli(["gcs", flag, str(path), "--check"], capsys)
        lines = _lines(err)
        assert rc == 2 and len(lines) == 1 and flag in lines[0] and what in lines[0], lines


@pytest.mark.parametrize("command", ["sim", "bench"])
def test_an_unusable_out_is_refused_before_the_run(
        command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    afile = tmp_path / "afile"
    afile.write_text("x")
    for out_dir in (afile, afile / "sub"):
        rc, out, err = _cli([command, str(PAPER), "--out", str(out_dir)], capsys)
        lines = _lines(err)
        assert rc == 2 and len(lines) == 1 and "--out" in lines[0], lines
        assert out == ""  # refused at once: no run, no progress


def test_bench_refuses_a_negative_seed(capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = _cli(["bench", str(PAPER), "--seed", "-1"], capsys)
    assert rc == 2 and _lines(err) == ["formation-sitl bench: --seed: must be >= 0"]


def test_plot_unusable_out_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    short = tmp_path / "short.toml"  # a run directory is all it needs: 5 s of the paper
    short.write_text(re.sub(r"(?m)^duration_s = .*$", "duration_s = 5.0", PAPER.read_text()))
    assert _cli(["sim", str(short), "--out", str(run), "--no-figures"], capsys)[0] == 0
    afile = tmp_path / "afile"
    afile.write_text("x")
    rc, _, err = _cli(["plot", str(run), "--out", str(afile)], capsys)
    lines = _lines(err)
    assert rc == 2 and len(lines) == 1 and "--out" in lines[0], lines


@pytest.mark.parametrize("argv", [[], ["frob"]])
def test_top_level_usage_errors_are_one_line(
        argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = _cli(argv, capsys)
    lines = _lines(err)
    assert rc == 2 and out == "" and len(lines) == 1, (out, lines)
    assert lines[0].startswith("formation-sitl: ") and "sim" in lines[0], lines
