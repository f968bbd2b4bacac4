"""The router as its own process (what `formation-sitl up` starts and stops)."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest
from mesh_support import (
    LineReader,
    free_tcp_endpoint,
    make_plan,
    stop_process,
    unique_formation,
    wait_for,
)

from formation_core.errors import ConfigError
from onboard.mesh import Mesh, MeshConfig
from onboard.router import EmbeddedRouter, main, router_config


def start_router(*args: str) -> tuple[subprocess.Popen[str], LineReader]:
    proc = subprocess.Popen([sys.executable, "-m", "onboard.router", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, LineReader(proc)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_router_process_carries_plans_and_exits_0_on_signal(sig: signal.Signals) -> None:
    endpoint = free_tcp_endpoint()
    proc, out = start_router("--listen", endpoint)
    try:
        out.wait(lambda o: o.get("ready") == "router" and o.get("listen") == [endpoint], 15.0,
                 "ready")
        fid = unique_formation()
        with Mesh(MeshConfig(fid, 1, mode="client", connect=(endpoint,))) as a, \
                Mesh(MeshConfig(fid, 2, mode="client", connect=(endpoint,))) as b:
            wait_for(lambda: a.poll(0.0, (0, 0)).members == {2}, 5.0, "2 seen by 1")
            b.publish(make_plan(2, 1, 0.0))
            wait_for(lambda: 2 in a.poll(0.0, (0, 0)).plans, 5.0, "plan of 2 at 1")
            proc.send_signal(sig)
            assert proc.wait(timeout=10) == 0
    finally:
        stop_process(proc)


def test_router_process_exit_codes() -> None:
    endpoint = free_tcp_endpoint()
    with EmbeddedRouter([endpoint]):
        busy = subprocess.run([sys.executable, "-m", "onboard.router", "--listen", endpoint],
                              capture_output=True, text=True, timeout=30)
    assert busy.returncode == 1 and "cannot start" in busy.stderr
    assert main(["--listen", endpoint, "--lease-ms", "0"]) == 2


def test_router_config_and_lifetime() -> None:
    conf = router_config(["tcp/127.0.0.1:1"], lease_s=1.5)
    assert conf.get_json("mode") == '"router"'
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("transport/link/tx/lease") == "1500"
    with pytest.raises(ConfigError):
        router_config([])
    router = EmbeddedRouter([free_tcp_endpoint()])
    with router:
        assert router.is_open
        with pytest.raises(RuntimeError):
            router.open()
    assert not router.is_open
    router.close()  # idempotent
