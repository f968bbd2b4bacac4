"""The mesh's credentials (wire/pki.py, wire/mesh_keys.py, `formation-sitl keys`) and what a
router configured with them lets through, on loopback without `up` (tests/test_sitl_e2e.py
has the whole run with intruders)."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.exceptions import InvalidSignature

from formation_core.errors import ConfigError
from vehicle_sim.testing import free_tcp_port
from wire import keys as wk
from wire.mesh_keys import access_control, identities, issue_keys, read_keys
from wire.pki import CertificateAuthority, verify_issued
from wire.session import session_config

ROOT = Path(__file__).resolve().parents[1]
FID = "paper"
PAPER_IDS = [[i] for i in range(1, 6)]


def test_a_certificate_verifies_against_its_ca_only() -> None:
    ca, other = CertificateAuthority(), CertificateAuthority()
    leaf = ca.issue("agent2", ["localhost", "127.0.0.1", "router.lan"])
    assert verify_issued(ca.cert_pem, leaf.cert_pem) == "agent2"
    with pytest.raises(InvalidSignature):
        verify_issued(other.cert_pem, leaf.cert_pem)
    cert = x509.load_pem_x509_certificate(leaf.cert_pem)
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["localhost", "router.lan"]
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    with pytest.raises(ValueError):
        ca.issue("a,b")


def test_a_key_set_holds_every_identity_and_reads_back(tmp_path: Path) -> None:
    who = identities(PAPER_IDS, [[1, 2, 3, 4, 5]])
    assert [i.name for i in who] == ["router", "clock", "observer", "agent1", "agent2",
                                     "agent3", "agent4", "agent5", "vehicles1-5"]
    keys = issue_keys(tmp_path / "k", FID, who)
    back = read_keys(tmp_path / "k")
    assert back.formation_id == FID and back.identities == keys.identities
    assert back.missing(identities(PAPER_IDS, PAPER_IDS)) == [f"vehicle{i}" for i in range(1, 6)]
    for ident in who:
        key = tmp_path / "k" / f"{ident.name}.key"
        assert stat.S_IMODE(key.stat().st_mode) == 0o600
        assert verify_issued((tmp_path / "k" / "ca.pem").read_bytes(),
                             (tmp_path / "k" / f"{ident.name}.pem").read_bytes()) == ident.name
        zenoh.Config.from_file(str(back.config(ident.name)))  # zenoh takes each config
    assert not list((tmp_path / "k").glob("ca.key"))  # the CA's key is never kept
    (tmp_path / "k" / "agent3.key").unlink()  # a host holds its own processes' keys only
    assert read_keys(tmp_path / "k").missing(who) == ["agent3"]
    (tmp_path / "k" / "ca.pem").unlink()
    with pytest.raises(ConfigError, match=r"ca\.pem: No such file"):
        read_keys(tmp_path / "k")


def test_the_rules_let_each_process_put_only_its_own_uavs_keys() -> None:
    acl = access_control(FID, identities([[1], [2, 3]], [[1, 2, 3]]))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["put agents2-3"]["key_exprs"] == [
        wk.plan_key(FID, 2, wk.ANY), wk.agent_step_key(FID, 2),
        wk.plan_key(FID, 3, wk.ANY), wk.agent_step_key(FID, 3)]
    assert rules["token agents2-3"]["key_exprs"] == [wk.alive_key(FID, 2), wk.alive_key(FID, 3)]
    assert rules["put clock"]["key_exprs"] == [wk.tick_key(FID)]
    assert rules["put vehicles1-3"]["key_exprs"] == [wk.vehicle_step_key(FID, i, wk.ANY)
                                                     for i in (1, 2, 3)]
    policies = {p["id"]: p["rules"] for p in acl["policies"]}
    assert policies["observer"] == ["hear", "deliver"]  # hears, puts nothing
    assert policies["router"] == ["relay"]
    assert all(r["flows"] == ["ingress"] for r in acl["rules"] if r["id"].startswith("put"))


class _Net:
    """A router on loopback configured by a key set, and its clients."""

    def __init__(self, directory: Path) -> None:
        self.keys = issue_keys(directory, FID, identities(PAPER_IDS, PAPER_IDS))
        self.endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
        self.router = zenoh.open(session_config(
            "router", config_file=self.keys.config("router"), listen=[self.endpoint]))
        self.sessions = [self.router]

    def client(self, name: str | None, **extra: str) -> zenoh.Session:
        conf = session_config("client", config_file=None if name is None
                              else self.keys.config(name), connect=[self.endpoint],
                              connect_timeout_ms=3000)
        for key, value in extra.items():
            conf.insert_json5(key, json.dumps(value))
        session = zenoh.open(conf)
        self.sessions.append(session)
        return session

    def close(self) -> None:
        for s in reversed(self.sessions):
            s.close()


@pytest.fixture
def net(tmp_path: Path):
    n = _Net(tmp_path / "keys")
    try:
        yield n
    finally:
        n.close()


def test_no_certificate_or_another_cas_certificate_does_not_connect(net: _Net, tmp_path: Path
                                                                    ) -> None:
    ca = str(net.keys.directory / "ca.pem")
    with pytest.raises(zenoh.ZError):  # the run's CA trusted, but no certificate to show
        net.client(None, **{"transport/link/tls/root_ca_certificate": ca})
    stranger = issue_keys(tmp_path / "other", FID, identities(PAPER_IDS, PAPER_IDS))
    with pytest.raises(zenoh.ZError):  # a certificate of the same name from another CA
        zenoh.open(session_config("client", config_file=stranger.config("agent2"),
                                  connect=[net.endpoint], connect_timeout_ms=3000))
    host_port = net.endpoint.split("/", 1)[1]
    with pytest.raises(zenoh.ZError):  # plain TCP: the router has TLS links only
        zenoh.open(session_config("client", connect=[f"tcp/{host_port}"],
                                  connect_timeout_ms=3000))


def _heard(listener: zenoh.Session, put: zenoh.Session, keys: list[str]) -> list[str]:
    got: list[str] = []
    lock = threading.Lock()

    def on(sample: zenoh.Sample) -> None:
        with lock:
            got.append(str(sample.key_expr))

    sub = listener.declare_subscriber("formation/**", on)
    time.sleep(0.5)  # the subscription reaches the router
    for key in keys:
        put.put(key, b"x")
    put.put("formation/paper/end-marker-not-a-key", b"")  # denied too: nobody may put it
    time.sleep(1.0)
    sub.undeclare()
    with lock:
        return sorted(got)


def test_the_router_denies_what_a_process_may_not_put(net: _Net) -> None:
    clock, agent2, vehicle3, observer = (net.client(n) for n in
                                         ("clock", "agent2", "vehicle3", "observer"))
    cell = (1, -2)
    mine = [wk.plan_key(FID, 2, cell), wk.agent_step_key(FID, 2)]
    theirs = [wk.plan_key(FID, 3, cell), wk.agent_step_key(FID, 3), wk.tick_key(FID),
              wk.vehicle_step_key(FID, 2, cell)]
    assert _heard(clock, agent2, mine + theirs) == sorted(mine)
    assert _heard(clock, vehicle3, [wk.vehicle_step_key(FID, 3, cell),
                                    wk.plan_key(FID, 3, cell)]) == [
        wk.vehicle_step_key(FID, 3, cell)]
    assert _heard(clock, observer, mine) == []
    assert _heard(agent2, clock, [wk.tick_key(FID)]) == [wk.tick_key(FID)]
    # liveliness tokens: its own UAV's only
    alive: list[str] = []
    sub = clock.liveliness().declare_subscriber(wk.uav_liveliness_key(FID),
                                                lambda s: alive.append(str(s.key_expr)))
    time.sleep(0.5)
    tokens = [agent2.liveliness().declare_token(wk.alive_key(FID, i)) for i in (2, 3)]
    time.sleep(1.0)
    assert alive == [wk.alive_key(FID, 2)]
    for t in [*tokens, sub]:
        t.undeclare()


def test_keys_command_and_ups_checks_of_it(tmp_path: Path) -> None:
    cli = [sys.executable, "-m", "formation_sitl_cli"]
    done = subprocess.run([*cli, "keys", "paper", "--out", str(tmp_path / "k"), "--host",
                           "10.0.0.7"], capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0 and "13 certificates" in done.stdout, done.stderr
    assert read_keys(tmp_path / "k").hosts == ("localhost", "127.0.0.1", "10.0.0.7")

    def up(*flags: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([*cli, "up", "paper", "--out", str(tmp_path / "up"), *flags],
                              capture_output=True, text=True, cwd=ROOT, timeout=60)

    moved = tmp_path / "moved"
    (tmp_path / "k").rename(moved)  # a copy elsewhere: its configs name the old place
    subprocess.run([*cli, "keys", "paper", "--out", str(tmp_path / "k"), "--host", "10.0.0.7"],
                   capture_output=True, check=True, cwd=ROOT)
    subprocess.run([*cli, "keys", "paper", "--out", str(tmp_path / "up" / "keys")],
                   capture_output=True, check=True, cwd=ROOT)
    for flags, want in [
        (("--zenoh-connect", "tls/10.0.0.7:7447"), "--zenoh-connect: the routers need"),
        ((), "holds a set of `formation-sitl keys`, which up would replace"),
        (("--keys", str(moved)), "its configs name the files at"),
        (("--keys", str(tmp_path / "k"), "--zenoh-connect", "tls/10.0.0.8:7447"),
         "names localhost, 127.0.0.1, 10.0.0.7, not 10.0.0.8"),
        (("--keys", str(tmp_path / "k"), "--insecure-mesh"), "--keys: not with"),
        (("--keys", str(tmp_path / "k"), "--zenoh-connect", "tcp/10.0.0.7:7447"),
         "the mesh is TLS"),
        (("--keys", str(tmp_path / "nowhere")), "--keys: " + str(tmp_path / "nowhere")),
        (("--keys", str(tmp_path / "k"), "--vehicles-per-process", "5"),
         "no certificate for vehicles1-5"),
    ]:
        res = up(*flags)
        assert res.returncode == 2 and want in res.stderr, (flags, res.stderr)
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    bad = subprocess.run([*cli, "keys", "paper", "--out", str(tmp_path / "k2"), "--mount",
                          "rel/path"], capture_output=True, text=True, cwd=ROOT)
    assert bad.returncode == 2 and "--mount" in bad.stderr


def test_an_agents_key_config_adds_tls_and_keeps_the_agents_lease_and_scouting(
        tmp_path: Path) -> None:
    """A keys config sets TLS only: the agent keeps its lease (30 s in lockstep, 2 s free
    running) and multicast scouting off; a file that sets them keeps its own."""
    from onboard.mesh_config import MeshConfig, zenoh_config

    keys = issue_keys(tmp_path / "k", FID, identities(PAPER_IDS, PAPER_IDS))
    ep = ("tls/127.0.0.1:7447",)

    def got(conf: zenoh.Config, key: str) -> object:
        return json.loads(conf.get_json(key))

    for lockstep, lease_ms in ((True, 30000), (False, 2000)):
        conf = zenoh_config(MeshConfig(FID, 2, mode="client", connect=ep, lockstep=lockstep,
                                       config_file=keys.config("agent2")))
        assert got(conf, "transport/link/tx/lease") == lease_ms
        assert got(conf, "scouting/multicast/enabled") is False
        assert got(conf, "transport/link/tls/connect_certificate").endswith("agent2.pem")
    own = tmp_path / "own.json5"
    own.write_text('{transport: {link: {tx: {lease: 5000}}}, scouting: {multicast: '
                   '{enabled: true}}}')
    conf = zenoh_config(MeshConfig(FID, 2, mode="client", connect=ep, config_file=own))
    assert got(conf, "transport/link/tx/lease") == 5000
    assert got(conf, "scouting/multicast/enabled") is True
