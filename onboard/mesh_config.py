"""How an agent's mesh joins zenoh: :class:`MeshConfig` and the zenoh Config it gives
(wire.session.session_config)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import zenoh

from formation_core.errors import ConfigError
from formation_core.limits import MAX_UAV_ID
from wire.cells import NO_CELLS, CellGrid
from wire.keys import formation_id_problem
from wire.session import DEFAULT_LEASE_S, LOCKSTEP_LEASE_MS, session_config

__all__ = ["MeshConfig", "zenoh_config"]


@dataclass(frozen=True)
class MeshConfig:
    """How an agent joins the mesh.

    ``mode`` None means "peer", ``lease_s`` None means :data:`DEFAULT_LEASE_S` (2 s, for
    fast leave detection; zenoh's own default is 10 s), or in lockstep
    ``wire.session.LOCKSTEP_LEASE_MS`` (30 s: presence follows the clock there), multicast
    scouting is off unless ``multicast_scouting`` is True. With ``config_file`` (a zenoh
    JSON5 file) the file is the base: the fields given here (not None, not empty) are
    written over it, and so are those defaults where the file leaves zenoh's own (a file of
    `formation-sitl keys` adds TLS only); ``mode`` None then keeps the file's.
    ``connect``/``listen`` are zenoh endpoints (``tcp/10.0.0.1:7447``). In client mode,
    open() waits up to ``connect_timeout_s`` for a router. ``plan_timeout_s`` is
    FsmConfig.plan_timeout_s.
    """

    formation_id: str
    uav_id: int
    mode: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | Path | None = None
    lease_s: float | None = None
    multicast_scouting: bool | None = None
    connect_timeout_s: float = 10.0
    plan_timeout_s: float = 3.0
    count_foreign: bool = True  # hear other formations' plan keys to count them as dropped
    # lockstep: plans go with congestion control Block (none may vanish in a queue: every
    # agent waits for the plans its clock tick names), and presence follows the clock's
    # alive set instead of liveliness samples (which arrive at wall-clock moments)
    lockstep: bool = False
    cells: CellGrid = NO_CELLS  # the key space's cells (default one: hear everyone)

    def __post_init__(self) -> None:
        # lists are accepted for convenience and stored as tuples
        object.__setattr__(self, "connect", tuple(self.connect))
        object.__setattr__(self, "listen", tuple(self.listen))
        problem = formation_id_problem(self.formation_id)
        if problem is not None:
            raise ConfigError(f"mesh: formation_id {problem}")
        if isinstance(self.uav_id, bool) or not isinstance(self.uav_id, int) or not (
            1 <= self.uav_id <= MAX_UAV_ID
        ):
            raise ConfigError(f"mesh: uav_id must be 1..{MAX_UAV_ID} (got {self.uav_id!r})")
        if self.mode not in (None, "peer", "client"):
            raise ConfigError(f"mesh: mode must be 'peer' or 'client' (got {self.mode!r})")
        if self.mode == "client" and not self.connect and self.config_file is None:
            raise ConfigError("mesh: client mode needs at least one connect endpoint")
        for ep in self.connect + self.listen:
            if not isinstance(ep, str) or "/" not in ep:
                raise ConfigError(f"mesh: endpoint must look like tcp/HOST:PORT (got {ep!r})")
        if self.lease_s is not None and not (math.isfinite(self.lease_s) and
                                             0.1 <= self.lease_s <= 3600):
            raise ConfigError(f"mesh: lease_s must be in [0.1, 3600] (got {self.lease_s:g})")
        if not (math.isfinite(self.connect_timeout_s) and self.connect_timeout_s >= 0):
            raise ConfigError(f"mesh: connect_timeout_s must be >= 0 "
                              f"(got {self.connect_timeout_s:g})")
        if not (math.isfinite(self.plan_timeout_s) and self.plan_timeout_s > 0):
            raise ConfigError(f"mesh: plan_timeout_s must be > 0 (got {self.plan_timeout_s:g})")



_LEASE_KEY, _MULTICAST_KEY = "transport/link/tx/lease", "scouting/multicast/enabled"


def _set_by(path: str | Path) -> set[str]:
    """Which of the lease and multicast keys the zenoh config file at `path` gives a value
    other than zenoh's own default (a file of `formation-sitl keys` adds TLS only: neither)."""
    base, default = zenoh.Config.from_file(str(path)), zenoh.Config()
    return {k for k in (_LEASE_KEY, _MULTICAST_KEY) if base.get_json(k) != default.get_json(k)}


def zenoh_config(cfg: MeshConfig) -> zenoh.Config:
    """The zenoh Config of ``cfg`` (see :class:`MeshConfig` for the precedence rules)."""
    lease_s = cfg.lease_s if cfg.lease_s is not None else (
        LOCKSTEP_LEASE_MS / 1000.0 if cfg.lockstep else DEFAULT_LEASE_S)
    multicast: bool | None = bool(cfg.multicast_scouting)
    mode = cfg.mode or "peer"
    if cfg.config_file is not None:  # what the file leaves at zenoh's default gets ours
        mode = cfg.mode  # None: the file's (zenoh's default is peer, as ours)
        in_file = _set_by(cfg.config_file)
        if cfg.lease_s is None and _LEASE_KEY in in_file:
            lease_s = None
        if cfg.multicast_scouting is None and _MULTICAST_KEY in in_file:
            multicast = None
    return session_config(
        mode, config_file=cfg.config_file, connect=cfg.connect, listen=cfg.listen,
        lease_ms=None if lease_s is None else round(lease_s * 1000), multicast=multicast,
        connect_timeout_ms=round(cfg.connect_timeout_s * 1000))
