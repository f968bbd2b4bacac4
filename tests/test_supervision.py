"""`up`'s children (engine/children.py): readiness read from the output as it comes, the log
a byte-for-byte copy of that output, stop with SIGTERM then SIGKILL; and what the plan
starts (engine/up_plan.py). Small Python children, no SITL run."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from engine.children import Child, ready_line
from engine.up_plan import UpConfig, plan
from formation_core.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"


def _child(tmp_path: Path, code: str, role: str = "agent", count: int = 1) -> Child:
    return Child("c", role, [sys.executable, "-c", code], tmp_path / "logs" / "c.log",
                 ready_count=count)


def test_a_readiness_line_is_a_json_object_naming_the_role() -> None:
    assert ready_line('{"ready": "agent", "id": 2}', "agent") == {"ready": "agent", "id": 2}
    assert ready_line('{"ready": "agent", "id": 2}', "clock") is None
    assert ready_line('{"ready": "agent", ', "agent") is None
    assert ready_line('x {"ready": "agent"}', "agent") is None


def test_ready_as_soon_as_the_line_comes_while_the_child_runs(tmp_path: Path) -> None:
    code = ("import sys, time\nsys.stdout.write('starting\\n'); sys.stdout.flush()\n"
            "sys.stderr.write('{\"ready\": \"agent\", \"id\": 1}\\n'); sys.stderr.flush()\n"
            "sys.stdout.write('{\"ready\": \"agent\", \"id\": 2}\\n'); sys.stdout.flush()\n"
            "time.sleep(30)\n")
    ch = _child(tmp_path, code, count=2)
    ch.start({})
    t0 = time.monotonic()
    try:
        assert ch.wait_ready(t0 + 30.0)
        assert time.monotonic() - t0 < 10.0 and ch.returncode is None
        assert [r["id"] for r in ch.ready] == [1, 2]
    finally:
        assert ch.stop(grace_s=5.0) == -15
    assert ch.log_path.read_text() == ('starting\n{"ready": "agent", "id": 1}\n'
                                       '{"ready": "agent", "id": 2}\n')


def test_a_readiness_line_after_a_carriage_return_counts(tmp_path: Path) -> None:
    # a progress line rewritten in place ends in \r, not \n: the line after it still counts
    code = ("import sys\nsys.stdout.write('compiling 50%\\r{\"ready\": \"warmup\"}\\n')\n")
    ch = _child(tmp_path, code, role="warmup")
    ch.start({})
    assert ch.wait_ready(time.monotonic() + 30.0, exits=True)
    ch.stop()


def test_a_child_that_exits_first_is_not_ready(tmp_path: Path) -> None:
    ch = _child(tmp_path, "print('no luck')")
    ch.start({})
    assert not ch.wait_ready(time.monotonic() + 30.0)
    ch.stop()
    assert ch.log_path.read_text() == "no luck\n"


def test_an_exiting_child_is_ready_with_status_0_after_its_line(tmp_path: Path) -> None:
    ok = _child(tmp_path, "import sys; sys.stdout.write('{\"ready\": \"warmup\"}')",
                role="warmup")  # no newline: its last bytes count too
    ok.start({})
    assert ok.wait_ready(time.monotonic() + 30.0, exits=True)
    assert ok.log_path.read_bytes() == b'{"ready": "warmup"}'
    bad = _child(tmp_path / "b", "print('{\"ready\": \"warmup\"}'); raise SystemExit(3)",
                 role="warmup")
    bad.start({})
    assert not bad.wait_ready(time.monotonic() + 30.0, exits=True)
    assert bad.stop() == 3


def test_silence_is_not_ready_at_the_deadline_and_sigterm_ignored_is_killed(
        tmp_path: Path) -> None:
    code = "import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\ntime.sleep(60)"
    ch = _child(tmp_path, code)
    ch.start({})
    t0 = time.monotonic()
    assert not ch.wait_ready(t0 + 0.5)
    assert 0.5 <= time.monotonic() - t0 < 5.0
    assert ch.stop(grace_s=0.5) == -9


def test_the_plan_names_each_child_with_its_role_and_uavs(tmp_path: Path) -> None:
    sc = load_scenario(PAPER)
    cfg = UpConfig(scenario_path=PAPER, scenario=sc, out=tmp_path, agents_per_process=2)
    run = plan(cfg, tmp_path / "logs")
    assert [(a.name, a.uav_ids, a.ready_count) for a in run.agents] == [
        ("agents1-2", (1, 2), 2), ("agents3-4", (3, 4), 2), ("agent5", (5,), 1)]
    assert [(v.name, v.role, v.uav_ids) for v in run.vehicles] == [
        (f"vehicle{i}", "vehicle", (i,)) for i in sc.ids]
    assert run.clock is not None and run.gcs is not None and run.router is not None
    assert run.gcs.background and run.warmup.role == "warmup"
    rt = plan(UpConfig(scenario_path=PAPER, scenario=sc, out=tmp_path, realtime=True,
                       gcs=False, zenoh_connect=["tcp/10.0.0.1:7447"]), tmp_path / "logs")
    assert rt.clock is None and rt.gcs is None and rt.router is None
    assert "{epoch}" in rt.vehicles[0].argv


class _NoTicks:
    latest = None

    def refresh(self) -> None: ...

    def linked(self) -> bool:
        return True

    def close(self) -> None: ...


def _waits_for(paths: list[Path], then: str) -> str:
    """Code of a child that waits (at most 30 s) for `paths` to exist, then runs `then`."""
    names = [str(p) for p in paths]
    return ("import os, sys, time\nend = time.monotonic() + 30\n"
            f"while not all(os.path.exists(p) for p in {names!r}) and time.monotonic() < end:\n"
            "    time.sleep(0.02)\n" + then)


def test_start_up_waits_only_for_what_each_stage_needs(tmp_path: Path, monkeypatch) -> None:
    """The router and the ground station start with the warm-up; the clock and the agents on
    the warm-up's readiness line (not its exit); the vehicles once it exited 0. Each child
    marks when it started; the warm-up exits only once it saw the clock's and the ground
    station's marks, so a supervisor that waited for its exit first would never see them."""
    import engine.supervision as supervision
    from engine.up_plan import UpPlan

    marks = tmp_path / "marks"
    marks.mkdir()
    logs = tmp_path / "logs"

    def child(name: str, role: str, code: str) -> Child:
        mark = f"open({str(marks / name)!r}, 'w').close()\n"
        return Child(name, role, [sys.executable, "-c", mark + code], logs / f"{name}.log")

    def ready(role: str) -> str:
        return f"print('{{\"ready\": \"{role}\"}}', flush=True)\n"

    warm = child("warmup", "warmup", ready("warmup") + _waits_for(
        [marks / "clock", marks / "gcs"],
        f"open({str(marks / 'warm_saw')!r}, 'w').write("
        f"str(os.path.exists({str(marks / 'clock')!r})))\n"))
    vehicle = child("vehicle1", "vehicle",
                    "import os\n" + f"open({str(marks / 'vehicle_saw')!r}, 'w').write("
                    f"str(os.path.exists({str(marks / 'warm_saw')!r})))\n" + ready("vehicle"))
    run = UpPlan(warmup=warm,
                 router=child("router", "router", ready("router") + "import time\ntime.sleep(60)"),
                 gcs=child("gcs", "gcs", ready("gcs") + "import time\ntime.sleep(60)"),
                 clock=child("clock", "clock", ready("clock") + _waits_for(
                     [marks / "vehicle_saw"], "")),
                 agents=[child("agent1", "agent", ready("agent") + _waits_for(
                     [marks / "vehicle_saw"], ""))],
                 vehicles=[vehicle])
    monkeypatch.setattr(supervision, "plan", lambda c, logs_dir: run)
    cfg = UpConfig(scenario_path=PAPER, scenario=load_scenario(PAPER), out=tmp_path / "out",
                   startup_timeout_s=60.0)
    sup = supervision.Supervisor(cfg, _NoTicks)
    sup.supervise()
    assert sup.start_error is None and sup.deaths == [], (sup.start_error, sup.deaths)
    assert (marks / "warm_saw").read_text() == "True"  # the clock started before it exited
    assert (marks / "vehicle_saw").read_text() == "True"  # the vehicle after it exited
    assert warm.returncode == 0
    assert all(ch.returncode is not None for ch in sup.children)  # all stopped


def test_terminate_signals_once_and_stop_does_not_repeat_it(tmp_path: Path) -> None:
    # a stage is told at once (terminate) and waited for later (stop): a child that takes
    # its time to stop cleanly must get one SIGTERM, not a second that could cut it short
    seen = tmp_path / "sigterms"
    code = ("import signal, sys, time\n"
            "got = []\n"
            f"def on(s, f): got.append(s); open({str(seen)!r}, 'a').write('x')\n"
            "signal.signal(signal.SIGTERM, on)\n"
            "print('{\"ready\": \"agent\"}', flush=True)\n"
            "end = time.monotonic() + 30\n"
            "while not got and time.monotonic() < end:\n"
            "    time.sleep(0.05)\n"
            "time.sleep(0.3)  # a clean stop that takes its time\n")
    ch = _child(tmp_path, code)
    ch.start({})
    assert ch.wait_ready(time.monotonic() + 30.0)
    ch.terminate()
    ch.terminate()
    assert ch.stop(grace_s=10.0) == 0
    assert seen.read_text() == "x"
