"""docker/: the compose file is the generator's output and every service is runnable.

No docker engine: the YAML is parsed (PyYAML), its services, images, commands, ports and
networks are checked, and each project service's command line goes through this project's
own argument parsing in a check-only way (nothing is started, no packet is sent).
"""

from __future__ import annotations

import importlib
import importlib.util
import ipaddress
import re
from pathlib import Path
from typing import Any

import pytest
import yaml

from formation_core.scenario import load_scenario
from formation_sitl_cli import SUBCOMMANDS
from gcs import cli as gcs_cli
from launcher import keys as keys_cli

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
COMPOSE = DOCKER / "docker-compose.yml"
PAPER = ROOT / "scenarios" / "paper.toml"
ZENOH_IMAGE = re.compile(r"^eclipse/zenoh:\d+\.\d+\.\d+$")
ZENOHD_FLAGS = {"--listen", "-l", "--connect", "-e", "--no-multicast-scouting",
                "--rest-http-port", "--config", "-c", "--cfg", "--id", "-i",
                "--adminspace-permissions", "--no-timestamp"}


def _generator() -> Any:
    path = DOCKER / "generate_compose.py"
    spec = importlib.util.spec_from_file_location("generate_compose", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))


def test_committed_file_is_the_generator_output() -> None:
    gen = _generator()
    assert COMPOSE.read_text(encoding="utf-8") == gen.generate(PAPER), (
        "docker/docker-compose.yml is stale: run python docker/generate_compose.py")
    assert gen.main(["--check", "--out", str(COMPOSE)]) == 0


def test_generator_scales_with_the_scenario(tmp_path) -> None:
    gen = _generator()
    scenario = load_scenario(PAPER)
    data = yaml.safe_load(gen.render(gen.build_compose(scenario, "scenarios/paper.toml",
                                                       speedup=4.0), "x"))
    assert data == gen.build_compose(scenario, "scenarios/paper.toml", speedup=4.0)
    # lockstep: the clock service paces the run, the vehicles follow its ticks over zenoh
    cmd = data["services"]["clock"]["command"]
    assert cmd[cmd.index("--speedup") + 1] == "4"
    assert cmd[cmd.index("--zenoh-connect") + 1] == "tls/zenoh:7447"
    vehicle = data["services"]["vehicle3"]["command"]
    assert "--lockstep" in vehicle and "--speedup" not in vehicle
    assert "--lockstep" in data["services"]["agent3"]["command"]
    # --realtime: no clock; separately started containers share time through an epoch
    free = gen.build_compose(scenario, "scenarios/paper.toml", speedup=4.0, realtime=True)
    assert "clock" not in free["services"]
    cmd = free["services"]["vehicle3"]["command"]
    assert cmd[cmd.index("--speedup") + 1] == "4"
    assert cmd[cmd.index("--epoch") + 1].startswith("next:")
    with pytest.raises(ValueError, match="subnet"):
        gen.addresses("10.1.2.0/24", (1, 2))


def test_services_images_ports_networks(compose) -> None:
    ids = load_scenario(PAPER).ids
    services = compose["services"]
    want = {"keys", "zenoh", "gcs", "clock"} | {f"vehicle{i}" for i in ids} \
        | {f"agent{i}" for i in ids}
    assert set(services) == want
    # the network: one user-defined bridge with a subnet every fixed address lies in
    (net_name,) = compose["networks"]
    net = compose["networks"][net_name]
    assert net["driver"] == "bridge"
    subnet = ipaddress.ip_network(net["ipam"]["config"][0]["subnet"])
    addrs = []
    for name, svc in services.items():
        assert list(svc["networks"]) == [net_name], name
        addr = ipaddress.ip_address(svc["networks"][net_name]["ipv4_address"])
        assert addr in subnet, name
        addrs.append(addr)
    assert len(set(addrs)) == len(addrs)
    # images: the official zenoh router by name and tag, or built from this repository
    assert ZENOH_IMAGE.match(services["zenoh"]["image"])
    assert "build" not in services["zenoh"]
    dockerfile = DOCKER / "Dockerfile"
    for name, svc in services.items():
        if name == "zenoh":
            continue
        assert svc["pull_policy"] == "build", name
        ctx = (DOCKER / svc["build"]["context"]).resolve()
        assert ctx == ROOT, name
        assert (ctx / svc["build"]["dockerfile"]).resolve() == dockerfile
        assert svc["image"] == services["gcs"]["image"]
    # ports: only the ground station publishes, its relay on UDP 14551 and its browser map
    # on the host's loopback; it forwards to a host ground station through
    # host.docker.internal
    for name, svc in services.items():
        assert ("ports" in svc) == (name == "gcs"), name
    assert services["gcs"]["ports"] == ["14551:14551/udp", "127.0.0.1:8765:8765/tcp"]
    assert "host.docker.internal:host-gateway" in services["gcs"]["extra_hosts"]
    gcs_cmd = services["gcs"]["command"]
    assert gcs_cmd[gcs_cmd.index("--forward") + 1] == "udpout:host.docker.internal:14550"
    assert gcs_cmd[gcs_cmd.index("--relay") + 1] == "udpin:0.0.0.0:14551"
    assert gcs_cmd[gcs_cmd.index("--http") + 1] == "0.0.0.0:8765"


def test_links_meet(compose) -> None:
    """Every vehicle sends to the gcs's and its agent's address and port; agents reach zenoh."""
    services = compose["services"]

    def flag(cmd: list[str], name: str) -> str:
        return cmd[cmd.index(name) + 1]

    def ip(name: str) -> str:
        return next(iter(services[name]["networks"].values()))["ipv4_address"]

    gcs_port = flag(services["gcs"]["command"], "--listen").rsplit(":", 1)[1]
    zenoh_listen = flag(services["zenoh"]["command"], "--listen")
    for svc in services.values():
        cmd = svc["command"]
        if cmd[0] == "vehicle":
            i = flag(cmd, "--id")
            assert flag(cmd, "--gcs-url") == f"udpout:{ip('gcs')}:{gcs_port}"
            agent = services[f"agent{i}"]["command"]
            agent_port = flag(agent, "--mavlink-url").rsplit(":", 1)[1]
            assert agent_port == str(14540 + int(i) - 1)  # PX4's API port convention
            assert flag(cmd, "--api-url") == f"udpout:{ip(f'agent{i}')}:{agent_port}"
            assert set(svc["depends_on"]) == {"gcs", f"agent{i}"}
        if cmd[0] in ("vehicle", "agent", "clock"):  # the lockstep participants
            assert flag(cmd, "--zenoh-connect") == "tls/zenoh:" + zenoh_listen.rsplit(":", 1)[1]
            name = "clock" if cmd[0] == "clock" else f"{cmd[0]}{flag(cmd, '--id')}"
            assert flag(cmd, "--zenoh-config") == f"/keys/{name}.json5"  # its own certificate
            assert "keys:/keys:ro" in svc["volumes"]
        if cmd[0] in ("agent", "clock"):
            assert svc["depends_on"] == ["zenoh"]
    zcmd = services["zenoh"]["command"]
    assert {a for a in zcmd if a.startswith("-")} <= ZENOHD_FLAGS
    assert re.match(r"^tls/0\.0\.0\.0:7447$", zenoh_listen)
    assert flag(zcmd, "--config") == "/keys/router.json5"
    assert services["zenoh"]["depends_on"] == {
        "keys": {"condition": "service_completed_successfully"}}


def _local_args(args: list[str], tmp_path: Path) -> list[str]:
    """Container paths -> this checkout (/app) and a temporary directory (/data)."""
    out = []
    for a in args:
        if a.startswith("/app/"):
            a = str(ROOT / a[len("/app/"):])
            assert Path(a).exists(), a
        elif a.startswith("/data/"):
            a = str(tmp_path / a[len("/data/"):])
        elif a == "/keys" or a.startswith("/keys/"):
            a = str(tmp_path / "keys") + a[len("/keys"):]
        out.append(a)
    return out


@pytest.mark.parametrize("role", ["gcs", "vehicle", "agent", "clock", "keys"])
def test_each_service_command_is_a_valid_command_of_this_project(compose, role, tmp_path
                                                                 ) -> None:
    cmds = [svc["command"] for svc in compose["services"].values()
            if svc.get("build") and svc["command"][0] == role]
    assert cmds, role
    for cmd in cmds:
        assert cmd[0] in SUBCOMMANDS
    # the keys service's volume first: the mesh services' --zenoh-config files
    assert keys_cli.main(_local_args(compose["services"]["keys"]["command"][1:], tmp_path)) == 0
    if role == "gcs":
        for cmd in cmds:
            assert gcs_cli.main([*_local_args(cmd[1:], tmp_path), "--check"]) == 0, cmd
        return
    module_name = SUBCOMMANDS[role][0]
    try:
        mod = importlib.import_module(module_name)
    except ModuleNotFoundError:
        pytest.xfail(f"awaiting {role} CLI ({module_name} does not exist yet)")
    build = getattr(mod, "build_parser", None) or getattr(mod, "_parser", None)
    if build is None:
        pytest.xfail(f"awaiting {role} CLI: {module_name} has no build_parser()")
    parser = build()
    if "--check" in parser._option_string_actions:  # the CLI validates without running
        for cmd in cmds:
            assert mod.main([*_local_args(cmd[1:], tmp_path), "--check"]) == 0, cmd
        return
    for cmd in cmds:
        args = _local_args(cmd[1:], tmp_path)
        try:
            ns = parser.parse_args(args)
        except SystemExit as exc:  # argparse's own error path
            pytest.fail(f"{role} rejects {cmd}: exit {exc.code}")
        except Exception as exc:  # parsers that raise their own usage error
            pytest.fail(f"{role} rejects {cmd}: {exc}")
        assert Path(ns.scenario).exists()
        zconf = getattr(ns, "zenoh_config", None)
        if zconf is not None:  # a path in the keys volume
            assert Path(zconf).parent == tmp_path / "keys", cmd
        if role == "vehicle":
            link = importlib.import_module("wire.link")
            for url in (*ns.gcs_url, ns.api_url):  # parsed only: nothing is opened
                link.parse_url(url)


def test_dockerfile() -> None:
    text = (DOCKER / "Dockerfile").read_text(encoding="utf-8")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    assert lines[0] == "FROM python:3.11-slim"
    assert any(ln.startswith("RUN pip install .") for ln in lines)
    assert 'ENTRYPOINT ["formation-sitl"]' in lines
    for ln in lines:
        if ln.startswith("COPY "):
            for src in ln.split()[1:-1]:
                assert (ROOT / src).exists(), f"Dockerfile copies a missing {src}"
    copied = {p for ln in lines if ln.startswith("COPY ") for p in ln.split()[1:-1]}
    for pkg in ("formation_core", "wire", "clock", "vehicle_sim", "onboard", "gcs", "launcher",
                "scenarios",
                "pyproject.toml", "formation_sitl_cli.py"):
        assert pkg in copied, pkg


def test_the_keys_service_issues_every_certificate_the_mesh_services_use(compose, tmp_path
                                                                           ) -> None:
    """The keys service's command, run here (its volume a temporary directory), writes a
    config for every --zenoh-config of the compose file, and those configs work: a router on
    router.json5 (the zenoh service's) takes each mesh service's certificate over TLS, and
    its certificate names the host the services connect to."""
    import zenoh
    from cryptography import x509

    from vehicle_sim.testing import free_tcp_port
    from wire.session import session_config

    services = compose["services"]
    assert keys_cli.main(_local_args(services["keys"]["command"][1:], tmp_path)) == 0
    keys = tmp_path / "keys"
    used = [Path(_local_args([c[c.index("--zenoh-config") + 1]], tmp_path)[0])
            for c in (s["command"] for s in services.values()) if "--zenoh-config" in c]
    assert len(used) == 1 + 2 * len(load_scenario(PAPER).ids)  # the clock, agents, vehicles
    router_conf = Path(_local_args([services["zenoh"]["command"][1]], tmp_path)[0])
    cert = x509.load_pem_x509_certificate((keys / "router.pem").read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "zenoh" in san.get_values_for_type(x509.DNSName)
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    with zenoh.open(session_config("router", config_file=router_conf, listen=[ep])):
        for conf in used:
            zenoh.open(session_config("client", config_file=conf, connect=[ep],
                                      connect_timeout_ms=5000)).close()
