"""What `up` starts: its configuration and the command line of each child process.

Every child is the `formation-sitl ...` command a user would type (docs/SITL.md, "What
runs"): the solver warm-up, the zenoh router, the recording ground station, the lockstep
clock, one agent process and one vehicle process per UAV in small formations, runs of
consecutive UAVs per process in large ones (:func:`default_layout`).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from engine.children import Child
from engine.faults import Fault
from formation_core.scenario import Scenario
from wire.mesh_keys import Identity, identities, process_name
from wire.ports import api_port
from wire.session import LOCKSTEP_LEASE_MS


@dataclass(frozen=True)
class UpConfig:
    scenario_path: Path
    scenario: Scenario
    out: Path
    speedup: float | None = None  # lockstep: a cap (None: as fast as the CPU allows)
    realtime: bool = False  # wall-clock paced at `speedup` (default 1), the old free run
    allow_late: bool = False
    loss: float | None = None
    latency_ms: float | None = None
    blackouts: list[str] = field(default_factory=list)
    gcs: bool = True
    gcs_port: int = 14550
    relay_port: int = 14551  # the recording GCS's MAVLink relay: `gcs send` goes through it
    api_base_port: int | None = None  # None: wire.ports' layout (PX4's for UAVs 1-10)
    zenoh_port: int = 7447
    zenoh_connect: list[str] = field(default_factory=list)
    kill_agent: list[tuple[int, float]] = field(default_factory=list)
    faults: list[Fault] = field(default_factory=list)  # engine/faults.py: at simulated times
    figures: bool = True
    startup_timeout_s: float = 120.0
    extra_gcs_url: list[str] = field(default_factory=list)
    hang_grace_s: float = 60.0
    live: bool = False  # a live view in the terminal
    http: tuple[str, int] | None = None  # the ground station's browser map
    foxglove: tuple[str, int] | None = None  # the ground station's Foxglove server
    agents_per_process: int = 1  # `agent --count K`: K agents share one process (lockstep)
    vehicles_per_process: int = 1  # `vehicle --count K`: K vehicles share one process
    layout_rule: str = "flags"  # how the two were chosen: "flags" or default_layout's rule
    signing_key: Path | None = None  # MAVLink 2 signing: vehicles, agents and the GCS share it
    insecure_mesh: bool = False  # plain TCP, no certificates, no access control
    keys_dir: Path | None = None  # `formation-sitl keys`'s directory (None: up issues OUT/keys)
    argv: list[str] = field(default_factory=list)  # the command line, for provenance.json

    @property
    def pace(self) -> float:
        """Simulated s per wall s the run is paced at (lockstep: at most)."""
        if self.speedup is not None:
            return self.speedup
        return 1.0 if self.realtime else math.inf

    @property
    def zenoh_endpoints(self) -> list[str]:
        """The routers every child connects to: the embedded one unless --zenoh-connect."""
        proto = "tcp" if self.insecure_mesh else "tls"
        return self.zenoh_connect or [f"{proto}/127.0.0.1:{self.zenoh_port}"]

    @property
    def keys(self) -> Path | None:
        """The run's key directory (wire/mesh_keys.py), None with --insecure-mesh."""
        if self.insecure_mesh:
            return None
        return self.keys_dir or self.out / "keys"

    def zenoh_config_file(self, name: str) -> Path | None:
        """Process `name`'s zenoh config (its certificate), None with --insecure-mesh."""
        return None if self.keys is None else self.keys / f"{name}.json5"

    def zenoh_config(self, name: str) -> list[str]:
        """The --zenoh-config flag of process `name`, if any."""
        path = self.zenoh_config_file(name)
        return [] if path is None else ["--zenoh-config", str(path)]


@dataclass(frozen=True)
class UpPlan:
    """The children of one run, not yet started (router None: an external one is used;
    gcs None: --no-gcs; clock None: --realtime)."""

    warmup: Child
    router: Child | None
    gcs: Child | None
    clock: Child | None
    agents: list[Child]
    vehicles: list[Child]


def cli_argv(*args: str) -> list[str]:
    """The command a user would type (`formation-sitl ...`), run with this interpreter."""
    return [sys.executable, "-m", "formation_sitl_cli", *args]


# the default process layout (docs/SITL.md "Process layout", measured there): small
# formations one process per agent and per vehicle, as the paper's scenario always ran
SMALL_FLEET_UAVS = 10
# above SMALL_FLEET_UAVS, one agent process a core: with one zenoh session a process and the
# cells, fewer processes cost less start-up and memory (2 processes of 25 ran a 50-UAV grid in
# 14.8-16.6 s and 512 MB, 7 of 8 in 18.2-19.8 s and 1,020 MB)
AGENT_PROCESSES_PER_CORE = 1
MAX_AGENTS_PER_PROCESS = 64  # ... and no more agents a process than measured (63 at 250 UAVs)
VEHICLES_PER_PROCESS = 25  # above SMALL_FLEET_UAVS


@dataclass(frozen=True)
class Layout:
    """How many agents and vehicles share a process, and the rule that chose it."""

    agents_per_process: int
    vehicles_per_process: int
    rule: str  # "one per process", "grouped" or "flags"


def default_layout(n_uavs: int, cores: int, realtime: bool) -> Layout:
    """The layout `up` uses without --agents-per-process/--vehicles-per-process: one process
    each up to SMALL_FLEET_UAVS UAVs and in real time (agents sharing an interpreter take
    turns on it and would be late); above, the agents in about AGENT_PROCESSES_PER_CORE
    processes per core, at most MAX_AGENTS_PER_PROCESS a process, and VEHICLES_PER_PROCESS
    vehicles a process."""
    if realtime or n_uavs <= SMALL_FLEET_UAVS:
        return Layout(1, 1, "one per process")
    agent_processes = AGENT_PROCESSES_PER_CORE * max(1, cores)
    return Layout(min(math.ceil(n_uavs / agent_processes), MAX_AGENTS_PER_PROCESS),
                  VEHICLES_PER_PROCESS, "grouped")


def process_groups(ids: Sequence[int], per_process: int,
                   alone: Sequence[int] = ()) -> list[list[int]]:
    """The UAVs of each agent (or vehicle) process: runs of consecutive ids (`--id I --count
    K` hosts I..I+K-1), at most `per_process` each; an id in `alone` (an agent --kill-agent
    kills) gets a process of its own, the runs split around it."""
    groups: list[list[int]] = []
    single = set(alone)
    for vid in sorted(ids):
        if (groups and vid == groups[-1][-1] + 1 and len(groups[-1]) < per_process
                and vid not in single and groups[-1][-1] not in single):
            groups[-1].append(vid)
        else:
            groups.append([vid])
    return groups


def agent_process_groups(c: UpConfig) -> list[list[int]]:
    """The agents of each agent process of run `c` (each agent --kill-agent kills alone)."""
    alone = [vid for vid, _ in c.kill_agent] + [f.uav for f in c.faults if f.uav is not None]
    return process_groups(c.scenario.ids, c.agents_per_process, alone)


def vehicle_process_groups(c: UpConfig) -> list[list[int]]:
    return process_groups(c.scenario.ids, c.vehicles_per_process)


def run_identities(c: UpConfig) -> list[Identity]:
    """Every process of run `c` that joins the mesh, by the name up gives it."""
    return identities(agent_process_groups(c), vehicle_process_groups(c))


def mesh_security_facts(c: UpConfig) -> dict[str, Any]:
    """report.json's "mesh_security": how the mesh's processes were authenticated."""
    if c.keys is None:
        return {"mode": "insecure", "tls": False, "access_control": False}
    # an external router runs the access control its own config gives (keys' router.json5)
    return {"mode": "mtls", "tls": True, "keys": str(c.keys),
            "access_control": "embedded router" if not c.zenoh_connect else "external router"}


def layout_facts(c: UpConfig) -> dict[str, int | str]:
    """The process layout of run `c`, for report.json's "layout"."""
    return {"rule": c.layout_rule, "agents_per_process": c.agents_per_process,
            "agent_processes": len(agent_process_groups(c)),
            "vehicles_per_process": c.vehicles_per_process,
            "vehicle_processes": len(vehicle_process_groups(c))}


def plan(c: UpConfig, logs: Path) -> UpPlan:
    """Every child of the run `c`, each logging to `logs`/NAME.log."""
    # compile the solver once (numba caches it on disk), so the agents load it instead of
    # compiling it N times at once
    warmup = Child("warmup", "warmup", cli_argv("agent", "--warmup", "--scenario",
                                                str(c.scenario_path)), logs / "warmup.log")
    router = None
    if not c.zenoh_connect:
        rargv = ["router", "--listen", c.zenoh_endpoints[0], *c.zenoh_config("router")]
        if not c.realtime:  # a starved router must not take everyone's tokens
            rargv += ["--lease-ms", str(LOCKSTEP_LEASE_MS)]
        router = Child("router", "router", cli_argv(*rargv), logs / "router.log")
    return UpPlan(warmup=warmup, router=router, gcs=_gcs(c, logs), clock=_clock(c, logs),
                  agents=_agents(c, logs), vehicles=_vehicles(c, logs))


def _agents(c: UpConfig, logs: Path) -> list[Child]:
    scen = str(c.scenario_path)
    duration = f"{c.scenario.duration_s:g}"
    agents = []
    for group in agent_process_groups(c):
        vid = group[0]
        api = api_port(vid, c.api_base_port)
        argv = ["agent", "--id", str(vid), "--scenario", scen, "--duration", duration]
        if len(group) == 1:
            argv += ["--mavlink-url", f"udpin:127.0.0.1:{api}",
                     "--log-jsonl", str(logs / f"agent{vid}.jsonl")]
        else:  # each agent's port as its own process would have it
            argv += ["--count", str(len(group)),
                     "--log-jsonl", str(logs / "agent{id}.jsonl")]
            if c.api_base_port is not None:
                argv += ["--mavlink-url", f"udpin:127.0.0.1:{api}"]
        for ep in c.zenoh_endpoints:
            argv += ["--zenoh-connect", ep]
        name = process_name("agent", group)
        argv += ["--zenoh-mode", "client", *c.zenoh_config(name), *_signing(c)]
        if not c.realtime:
            argv += ["--lockstep"]
        if c.loss is not None:
            argv += ["--loss", f"{c.loss:g}"]
        if c.latency_ms is not None:
            argv += ["--latency-ms", f"{c.latency_ms:g}"]
        for b in c.blackouts:
            argv += ["--blackout", b]
        agents.append(Child(name, "agent", cli_argv(*argv), logs / f"{name}.log",
                            uav_ids=tuple(group), ready_count=len(group)))
    return agents


def _vehicles(c: UpConfig, logs: Path) -> list[Child]:
    vehicles = []
    for group in vehicle_process_groups(c):
        vid = group[0]
        vargv = ["vehicle", "--id", str(vid), "--scenario", str(c.scenario_path),
                 "--gcs-url", f"udpout:127.0.0.1:{c.gcs_port}"]
        # each vehicle its own API port, as alone: with --count the vehicle's default
        # (wire.ports, not contiguous at UAV 11) or the first's +1 per vehicle (a base)
        if len(group) == 1 or c.api_base_port is not None:
            vargv += ["--api-url", f"udpout:127.0.0.1:{api_port(vid, c.api_base_port)}"]
        if len(group) > 1:
            vargv += ["--count", str(len(group))]
        vargv += ["--duration", f"{c.scenario.duration_s:g}"]
        if c.realtime:  # {epoch}: filled in when the vehicles start (one for all)
            vargv += ["--speedup", f"{c.pace:g}", "--epoch", "{epoch}"]
        else:
            vargv += ["--lockstep"]
            for ep in c.zenoh_endpoints:
                vargv += ["--zenoh-connect", ep]
            vargv += c.zenoh_config(process_name("vehicle", group))
        for url in c.extra_gcs_url:
            vargv += ["--gcs-url", url]
        vargv += _signing(c)
        name = process_name("vehicle", group)
        vehicles.append(Child(name, "vehicle", cli_argv(*vargv), logs / f"{name}.log",
                              uav_ids=tuple(group)))
    return vehicles


def _gcs(c: UpConfig, logs: Path) -> Child | None:
    if not c.gcs:
        return None
    return Child("gcs", "gcs", cli_argv(
        "gcs", "--listen", f"udpin:127.0.0.1:{c.gcs_port}", "--tlog",
        str(c.out / "run.tlog"), "--scenario", str(c.scenario_path), "--no-view",
        "--relay", f"udpin:127.0.0.1:{c.relay_port}",
        "--snapshot", str(c.out / "gcs_snapshot.json"),
        *(["--http", f"{c.http[0]}:{c.http[1]}"] if c.http else []),
        *(["--foxglove", f"{c.foxglove[0]}:{c.foxglove[1]}"] if c.foxglove else []),
        *_signing(c)),
        logs / "gcs.log", background=True)


def _signing(c: UpConfig) -> list[str]:
    return [] if c.signing_key is None else ["--signing-key", str(c.signing_key)]


def _clock(c: UpConfig, logs: Path) -> Child | None:
    if c.realtime:
        return None
    cargv = ["clock", "--scenario", str(c.scenario_path), "--out", str(c.out),
             "--hang-grace-s", f"{c.hang_grace_s:g}"]
    if math.isfinite(c.pace):
        cargv += ["--speedup", f"{c.pace:g}"]
    for ep in c.zenoh_endpoints:
        cargv += ["--zenoh-connect", ep]
    cargv += c.zenoh_config("clock")
    return Child("clock", "clock", cli_argv(*cargv), logs / "clock.log")
