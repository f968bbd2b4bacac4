"""The mesh's credentials: who takes part in a run, what each may put, and the files that say
so (docs/WIRE.md, "Mesh security").

Every process of a run is an :class:`Identity`, named as `up` names the process (``router``,
``clock``, ``observer``, ``agent3`` or ``agents1-5``, ``vehicle3`` or ``vehicles1-25``):
the name is its certificate's common name, the stem of its files and the subject of the
router's access-control rules. :func:`access_control` is the router's zenoh
``access_control`` block: default deny; everyone authenticated may subscribe to and hear
the formation's keys; a process may put (and declare liveliness tokens on) only the keys of
the UAVs it hosts, the clock only its ticks; routers may do anything (they relay).

A key directory (``up``'s OUT/keys/, or `formation-sitl keys`'s) holds::

    ca.pem                 the run's certificate authority (its private key is never kept)
    NAME.pem, NAME.key     each identity's certificate and private key (0600)
    NAME.json5             its zenoh config: mutual TLS with that certificate (the router's
                           also: the access-control rules, TLS links only)
    keys.json              the manifest: formation id, hosts, each identity's role and UAVs
"""

from __future__ import annotations

import datetime
import json
import shutil
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cryptography import x509

from formation_core.errors import ConfigError
from wire.keys import (
    ANY,
    agent_step_key,
    alive_key,
    clock_alive_key,
    plan_key,
    tick_key,
    vehicle_alive_key,
    vehicle_step_key,
)
from wire.pki import DEFAULT_HOSTS, CertificateAuthority

__all__ = ["MANIFEST", "ROLES", "Identity", "KeySet", "access_control", "identities",
           "issue_keys", "process_name", "read_keys", "tls_config"]

MANIFEST = "keys.json"
CA_FILE = "ca.pem"
ROLES = ("router", "clock", "observer", "agent", "vehicle")
# zenoh 1.x's ACL message kinds (zenoh-config's AclMessage)
_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                 "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
_HEAR_MESSAGES = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_EVERY_FORMATION = "formation/**"


def process_name(role: str, uav_ids: Sequence[int] = ()) -> str:
    """`up`'s name of a process: ``agent3`` alone, ``agents1-5`` for a run of UAVs."""
    if not uav_ids:
        return role
    return f"{role}{uav_ids[0]}" if len(uav_ids) == 1 else f"{role}s{uav_ids[0]}-{uav_ids[-1]}"


@dataclass(frozen=True)
class Identity:
    """One process of a run: its name (certificate common name), role and hosted UAVs."""

    name: str
    role: str
    uav_ids: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"identity role must be one of {ROLES} (got {self.role!r})")

    def puts(self, fid: str) -> tuple[list[str], list[str]]:
        """(keys it may put, keys it may hold liveliness tokens on) in formation `fid`."""
        if self.role == "agent":
            return ([k for i in self.uav_ids for k in (plan_key(fid, i, ANY),
                                                        agent_step_key(fid, i))],
                    [alive_key(fid, i) for i in self.uav_ids])
        if self.role == "vehicle":
            return ([vehicle_step_key(fid, i, ANY) for i in self.uav_ids],
                    [vehicle_alive_key(fid, i) for i in self.uav_ids])
        if self.role == "clock":
            return [tick_key(fid)], [clock_alive_key(fid)]
        return [], []


def identities(agent_groups: Iterable[Sequence[int]], vehicle_groups: Iterable[Sequence[int]]
               ) -> list[Identity]:
    """The identities of a run whose agent and vehicle processes host these UAVs."""
    out = [Identity("router", "router"), Identity("clock", "clock"),
           Identity("observer", "observer")]
    for role, groups in (("agent", agent_groups), ("vehicle", vehicle_groups)):
        out += [Identity(process_name(role, g), role, tuple(g)) for g in groups]
    return out


def access_control(fid: str, who: Sequence[Identity]) -> dict[str, Any]:
    """The router's zenoh ``access_control`` block for formation `fid` (docs/WIRE.md has the
    table): default deny, so a subject the rules do not name can do nothing."""
    rules: list[dict[str, Any]] = [
        {"id": "hear", "messages": _HEAR_MESSAGES, "flows": ["ingress"],
         "permission": "allow", "key_exprs": [_EVERY_FORMATION]},
        {"id": "deliver", "messages": _ALL_MESSAGES, "flows": ["egress"],
         "permission": "allow", "key_exprs": [_EVERY_FORMATION]},
        {"id": "relay", "messages": _ALL_MESSAGES, "flows": ["ingress", "egress"],
         "permission": "allow", "key_exprs": ["**"]},
    ]
    subjects, policies = [], []
    for ident in who:
        subjects.append({"id": ident.name, "cert_common_names": [ident.name]})
        mine = ["relay"] if ident.role == "router" else ["hear", "deliver"]
        puts, tokens = ident.puts(fid)
        if puts:
            rules.append({"id": f"put {ident.name}", "messages": ["put", "delete"],
                          "flows": ["ingress"], "permission": "allow", "key_exprs": puts})
            rules.append({"id": f"token {ident.name}", "messages": ["liveliness_token"],
                          "flows": ["ingress"], "permission": "allow", "key_exprs": tokens})
            mine += [f"put {ident.name}", f"token {ident.name}"]
        policies.append({"id": ident.name, "rules": mine, "subjects": [ident.name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def tls_config(mount: Path, name: str, *, listen: bool = False) -> dict[str, Any]:
    """The ``transport.link.tls`` block of identity `name` whose files are seen at `mount`:
    mutual TLS, the run's CA the only root."""
    tls: dict[str, Any] = {
        "root_ca_certificate": str(mount / CA_FILE), "enable_mtls": True,
        "connect_private_key": str(mount / f"{name}.key"),
        "connect_certificate": str(mount / f"{name}.pem"),
    }
    if listen:
        tls |= {"listen_private_key": str(mount / f"{name}.key"),
                "listen_certificate": str(mount / f"{name}.pem")}
    return tls


@dataclass(frozen=True)
class KeySet:
    """A key directory read back (:func:`read_keys`) or just written (:func:`issue_keys`)."""

    directory: Path
    formation_id: str
    identities: tuple[Identity, ...]
    hosts: tuple[str, ...] = DEFAULT_HOSTS
    mount: Path | None = None  # where its configs say the files are (None: `directory`)
    issued_by: str = "keys"  # "up" (a run's throw-away set) or "keys" (the command)
    layout: dict[str, int] = field(default_factory=dict)  # agents/vehicles_per_process
    not_after: datetime.datetime | None = None  # the CA's end of validity

    @property
    def by_name(self) -> dict[str, Identity]:
        return {i.name: i for i in self.identities}

    def config(self, name: str) -> Path:
        """The zenoh config file of identity `name`."""
        if name not in self.by_name:
            raise ConfigError(f"{self.directory}: no certificate for {name}")
        return self.directory / f"{name}.json5"

    def missing(self, wanted: Sequence[Identity]) -> list[str]:
        """The names of `wanted` this set has not issued as they are (role and UAVs), or
        whose files are not here (a host needs only its own processes' files)."""
        issued = self.by_name
        return [w.name for w in wanted if issued.get(w.name) != w or not all(
            (self.directory / f"{w.name}{ext}").is_file() for ext in (".pem", ".key", ".json5"))]


def issue_keys(directory: Path, fid: str, who: Sequence[Identity],
               hosts: Sequence[str] = DEFAULT_HOSTS, mount: Path | None = None,
               days: float = 30.0, issued_by: str = "keys",
               layout: dict[str, int] | None = None) -> KeySet:
    """A new CA and one certificate, key and zenoh config per identity in `directory`, in
    place of whatever it held (written beside it, then moved in: a process never reads half
    a set); `mount`: where the processes see the directory (compose: a volume), default
    `directory` itself."""
    final = directory.resolve()
    seen = mount or final
    fresh = final.with_name(f".{final.name}.new")
    shutil.rmtree(fresh, ignore_errors=True)
    fresh.mkdir(parents=True)
    ca = CertificateAuthority(f"formation-sitl {fid} mesh CA", days)
    (fresh / CA_FILE).write_bytes(ca.cert_pem)
    for ident in who:
        ca.issue(ident.name, hosts).write(fresh / f"{ident.name}.pem",
                                          fresh / f"{ident.name}.key")
        conf: dict[str, Any] = {"transport": {"link": {
            "tls": tls_config(seen, ident.name, listen=ident.role == "router")}}}
        if ident.role == "router":
            conf["transport"]["link"]["protocols"] = ["tls"]
            conf["access_control"] = access_control(fid, who)
        (fresh / f"{ident.name}.json5").write_text(json.dumps(conf, indent=2) + "\n")
    manifest = {"formation_id": fid, "issued_by": issued_by, "hosts": list(hosts),
                "mount": str(seen), "layout": layout or {},
                "identities": [{"name": i.name, "role": i.role, "uav_ids": list(i.uav_ids)}
                               for i in who]}
    (fresh / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    if final.exists():
        shutil.rmtree(final)
    fresh.rename(final)
    return read_keys(final)


def read_keys(directory: Path) -> KeySet:
    """The key set in `directory` (a ConfigError naming what is wrong); each identity's
    files are checked where they are needed (:meth:`KeySet.missing`)."""
    path = directory / MANIFEST
    try:
        obj = json.loads(path.read_text())
        who = tuple(Identity(str(i["name"]), str(i["role"]), tuple(int(u) for u in i["uav_ids"]))
                    for i in obj["identities"])
        ca = x509.load_pem_x509_certificate((directory / CA_FILE).read_bytes())
        keys = KeySet(directory, str(obj["formation_id"]), who,
                      tuple(str(h) for h in obj.get("hosts", DEFAULT_HOSTS)),
                      Path(obj["mount"]) if obj.get("mount") else None,
                      str(obj.get("issued_by", "keys")),
                      {str(k): int(v) for k, v in (obj.get("layout") or {}).items()},
                      ca.not_valid_after_utc)
    except OSError as exc:
        raise ConfigError(f"{exc.filename or path}: {exc.strerror} (make the set with "
                          "`formation-sitl keys`)") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"{path}: not a key manifest ({exc})") from None
    return keys
