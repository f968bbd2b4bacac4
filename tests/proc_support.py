"""Processes as /proc sees them, for the tests that check nothing is left behind (not a
test module)."""

from __future__ import annotations

import os
from pathlib import Path


def proc_cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(
            errors="replace")
    except OSError:
        return ""


def proc_ppid_state(pid: int) -> tuple[int, str] | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    rest = stat[stat.rindex(")") + 2:].split()
    return int(rest[1]), rest[0]


def all_pids() -> list[int]:
    return [int(p) for p in os.listdir("/proc") if p.isdigit()]


def children_of(pid: int) -> set[int]:
    out = set()
    for p in all_pids():
        st = proc_ppid_state(p)
        if st is not None and st[0] == pid:
            out.add(p)
    return out


def alive(pid: int) -> bool:
    st = proc_ppid_state(pid)
    return st is not None and st[1] != "Z"
