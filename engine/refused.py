"""What a run's processes refused as bad or unauthorised input, summed for report.json's
"refused" (the summary line's note: wire.rundir.summary_line): forged, malformed or foreign
zenoh payloads (each agent's mesh counters and its process hub's) and MAVLink frames the
vehicles dropped (CRC, payload, unknown message, signing). A clean run refuses nothing;
`sim` has no such input."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["MAVLINK_REFUSED", "MESH_REFUSED", "refused_input"]

# an agent's mesh counters that count a payload dropped as bad, forged or foreign
MESH_REFUSED = ("dropped_malformed", "dropped_version", "dropped_oversize",
                "dropped_formation", "dropped_key_mismatch", "traffic_dropped_malformed",
                "callback_errors")
# a vehicle's counters (report.json "vehicle_counters") of frames dropped before use
MAVLINK_REFUSED = ("bad_crc", "bad_payload", "unknown_msg", "bad_signature", "unsigned",
                   "replay")


def _sum(rows: list[Mapping[str, Any]], keys: tuple[str, ...]) -> dict[str, int]:
    totals = {k: sum(int(r.get(k) or 0) for r in rows) for k in keys}
    return {k: n for k, n in totals.items() if n}


def refused_input(agents: Mapping[str, Mapping[str, Any]],
                  vehicle_counters: Mapping[str, Mapping[str, Any]],
                  groups: Sequence[Sequence[int]] = ()) -> dict[str, Any]:
    """{"total": N, "mesh": {counter: n}, "mavlink": {counter: n}} (zero counters left out).
    `groups`: the agents that share a process (engine.up_plan.agent_process_groups): their
    summaries carry the same hub's counters, counted once (the latest snapshot: the most)."""
    mesh = _sum([a.get("mesh") or {} for a in agents.values()], MESH_REFUSED)
    hub_errors = 0
    for group in groups or [[int(k)] for k in agents]:
        hubs = [agents[str(i)].get("mesh_hub") or {} for i in group if str(i) in agents]
        hub_errors += max((int(h.get("callback_errors") or 0) for h in hubs), default=0)
    if hub_errors:
        mesh["hub_callback_errors"] = hub_errors
    mavlink = _sum(list(vehicle_counters.values()), MAVLINK_REFUSED)
    return {"total": sum(mesh.values()) + sum(mavlink.values()), "mesh": mesh,
            "mavlink": mavlink}
