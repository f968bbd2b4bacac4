"""The plan payload: :class:`formation_core.plan.Plan` <-> bytes (docs/WIRE.md, versions 1-3).

Compact, little-endian, versioned. The encoding is canonical: every byte string that decodes
re-encodes to the same bytes, and for version 1 ``decode_plan(encode_plan(p))`` equals ``p``
field by field (float64 states bit for bit; version 2 rounds the relayed states to
float32). Anything that is not a valid payload raises :class:`PlanPayloadError` (a
:class:`formation_core.errors.PayloadError`) whose ``reason`` names the check that failed,
so the mesh can count drops by cause; nothing else escapes.

Version 2 differs only in the gossip table: each UAV's known state as float32 (25 bytes a
UAV instead of 41), its time still float64. A plan is sent as version 2 only when version 1
would not fit in MAX_PAYLOAD_BYTES (from 84 UAVs at N = 8; up to 129), so every formation that
fits version 1 sends exactly what it sent before; a version-2 payload that would have fitted
version 1 is not canonical and is refused.

Version 3 (from 130 UAVs at N = 8; up to 250 and more) is sent only when version 2 would not
fit either: id sets as 254-bit bitmaps, the predicted states as float32, and each known state
in 13 bytes (its time as a whole step index, its position relative to the sender's, speed and
heading as scaled integers; resolutions in docs/WIRE.md). A version-3 payload that would
have fitted version 2 is refused.
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Iterable

import numpy as np

from formation_core.errors import PayloadError
from formation_core.limits import (
    MAX_UAV_ID,
    PLAN_DETOUR_BYTES,
    PLAN_MAX_BYTES,
    PLAN_RADAR_BYTES,
    PLAN_V3_FIXED_BYTES,
    PLAN_V3_STEP_BYTES,
    PLAN_V3_UAV_BYTES,
)
from formation_core.mission import Fence, Route
from formation_core.plan import S1, S5, FormationView, Plan
from wire.orders_codec import OrdersError, decode_orders, encode_orders

__all__ = [
    "HEADER_SIZE",
    "MAGIC",
    "MAX_HORIZON",
    "MAX_PAYLOAD_BYTES",
    "REASONS",
    "VERSION",
    "VERSION_COMPACT",
    "VERSION_GOSSIP",
    "PlanPayloadError",
    "decode_plan",
    "encode_plan",
]

MAGIC = b"FP"
VERSION = 1
VERSION_COMPACT = 2  # the gossip table's states as float32, when version 1 would not fit
# a relayed state must be relayable in either version: a receiver passes it on, and its own
# plan may need version 2 (a value it could not send would stop its publishing)
KNOWN_STATE_LIMIT = 3.0e38
MAX_PAYLOAD_BYTES = PLAN_MAX_BYTES
MAX_HORIZON = 60
MAX_SEQ = 2**32 - 1

# magic, version, sender, seq, t0_s, dt_s, fsm state, N, view length L
_HEADER = struct.Struct("<2sBBIddBBH")
HEADER_SIZE = _HEADER.size  # 28
_STATE = 4 * 8  # north_m, east_m, speed_mps, heading_rad as float64
_MIN_VIEW = 4 + 1 + 7  # epoch, author, seven empty counts
_MIN_SIZE = HEADER_SIZE + _STATE + _MIN_VIEW

_THREAT_KINDS = ("ewr", "adr")  # kind byte 0, 1
_THREAT_KEY = re.compile(r"(ewr|adr)(0|[1-9][0-9]{0,2})")

_U8 = struct.Struct("<B")
_U32 = struct.Struct("<I")
_EPOCH_AUTHOR = struct.Struct("<IB")
_PAIR = struct.Struct("<BB")
_JAMMER = struct.Struct("<BBB")
_DETOUR = struct.Struct("<dB")
_KNOWN = struct.Struct("<Bddddd")  # id, t_s, north_m, east_m, speed_mps, heading_rad
_KNOWN_COMPACT = struct.Struct("<Bdffff")  # the same, the state as float32 (version 2)
_KNOWN_SAVING = _KNOWN.size - _KNOWN_COMPACT.size  # 16 bytes a UAV

# Version 3: the gossip table of 250 UAVs, when version 2 would not fit (docs/WIRE.md)
VERSION_GOSSIP = 3
_BITMAP = 32  # ids 1..254 as bits 0..253; bits 254, 255 are 0
_STEP_V3 = 4 * 4  # a predicted state as float32
_KNOWN_V3 = 13  # step u24, north and east int24, speed u16, heading int16
MAX_STEP_INDEX = 2**24 - 1  # a known time is K dt_s, K in 0..MAX_STEP_INDEX (saturating)
POSITION_QUANTUM_M = 1.0 / 32  # north/east relative to the sender's, int24: +-262 km
SPEED_QUANTUM_MPS = 1.0 / 128  # u16: 0..512 m/s
HEADING_QUANTUM_RAD = math.tau / 65536  # int16 over [-pi, pi)
_INT24 = 2**23
MAX_REFERENCE_M = 2.0**32  # the sender's own north/east, so that positions re-encode exactly
_V3_VIEW_FIXED = 5 + 4 * _BITMAP + 3  # epoch/author, four bitmaps, three counts
assert HEADER_SIZE + _STATE + _V3_VIEW_FIXED == PLAN_V3_FIXED_BYTES
assert _STEP_V3 == PLAN_V3_STEP_BYTES and 1 + _KNOWN_V3 == PLAN_V3_UAV_BYTES
assert _PAIR.size + _JAMMER.size == PLAN_RADAR_BYTES and _DETOUR.size == PLAN_DETOUR_BYTES

# Reasons carried by PlanPayloadError.reason
REASONS = (
    "type",  # not bytes-like
    "short",  # shorter than the fixed part or than its own counts say
    "oversize",  # more than MAX_PAYLOAD_BYTES
    "magic",
    "version",
    "length",  # total length disagrees with N and L
    "sender",  # sender id outside 1..MAX_UAV_ID (254)
    "state",  # FSM state outside 1..5
    "horizon",  # N > 60
    "nonfinite",  # NaN or infinity in a float field
    "dt",  # dt_s <= 0
    "seq",  # seq outside uint32 (encode only)
    "shape",  # state arrays of the wrong shape (encode only)
    "view",  # a view field out of range, duplicated, not canonical or inconsistent with L
)


class PlanPayloadError(PayloadError):
    """A plan payload failed one check; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"plan payload: {reason}: {message}")
        self.reason = reason


def _fail(reason: str, message: str) -> PlanPayloadError:
    return PlanPayloadError(reason, message)


# --------------------------------------------------------------------------- encode


def _threat_code(key: str) -> tuple[int, int]:
    m = _THREAT_KEY.fullmatch(key) if isinstance(key, str) else None
    if m is None or int(m.group(2)) > 255:
        raise _fail("view", f"threat key must be 'ewr<k>' or 'adr<k>' with k in 0..255 "
                            f"(got {key!r})")
    return _THREAT_KINDS.index(m.group(1)), int(m.group(2))


def _int_in(value: object, lo: int, hi: int) -> int | None:
    """``int(value)`` if it is an integer (not a bool) in lo..hi, else None."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        return None
    return int(value) if lo <= int(value) <= hi else None


def _check_id(value: object, what: str, *, allow_zero: bool = False) -> int:
    lo = 0 if allow_zero else 1
    out = _int_in(value, lo, MAX_UAV_ID)
    if out is None:
        raise _fail("view", f"{what} must be an id {lo}..{MAX_UAV_ID} (got {value!r})")
    return out


def _check_u8(value: object, what: str) -> int:
    out = _int_in(value, 0, 255)
    if out is None:
        raise _fail("view", f"{what} must be 0..255 (got {value!r})")
    return out


def _count(n: int, what: str) -> bytes:
    if n > 255:
        raise _fail("view", f"too many {what} ({n} > 255)")
    return _U8.pack(n)


def _sensed_and_jammers(view: FormationView) -> bytes:
    """The sensed and jammers fields (every version)."""
    sensed = sorted(_threat_code(k) for k in view.sensed)
    out = [_count(len(sensed), "sensed threats")]
    out.extend(_PAIR.pack(kind, index) for kind, index in sensed)

    out.append(_count(len(view.jammers), "jammers"))
    seen_keys: set[str] = set()
    for key, jammer in view.jammers:
        kind, index = _threat_code(key)
        if key in seen_keys:
            raise _fail("view", f"radar {key!r} has two jammers")
        seen_keys.add(key)
        out.append(_JAMMER.pack(kind, index, _check_id(jammer, f"jammer of {key}")))
    return b"".join(out)


def _detours(view: FormationView) -> bytes:
    """The detours field (every version)."""
    out = [_count(len(view.detours), "detours")]
    for t_entry_s, zone in view.detours:
        t = _float(t_entry_s, "detour t_entry_s")
        out.append(_DETOUR.pack(t, _check_u8(zone, "detour zone index")))
    return b"".join(out)


def _encode_view(view: FormationView, compact: bool = False) -> bytes:
    epoch = _int_in(view.epoch, 0, MAX_SEQ)
    if epoch is None:
        raise _fail("view", f"epoch must be a uint32 (got {view.epoch!r})")
    out = [_EPOCH_AUTHOR.pack(epoch, _check_id(view.author, "author", allow_zero=True))]

    members = sorted(_check_id(m, "member") for m in view.members)
    out.append(_count(len(members), "members"))
    out.extend(_U8.pack(m) for m in members)

    out.append(_sensed_and_jammers(view))

    out.append(_count(len(view.slots), "slots"))
    seen_ids: set[int] = set()
    for vid, slot in view.slots:
        vid = _check_id(vid, "slot owner")
        if vid in seen_ids:
            raise _fail("view", f"uav {vid} has two slots")
        seen_ids.add(vid)
        out.append(_PAIR.pack(vid, _check_u8(slot, f"slot of uav {vid}")))

    out.append(_detours(view))

    ready = sorted(_check_id(m, "ready member") for m in view.ready)
    out.append(_count(len(ready), "ready members"))
    out.extend(_U8.pack(m) for m in ready)

    known = sorted(view.known)
    out.append(_count(len(known), "known states"))
    last_id = 0
    entry = _KNOWN_COMPACT if compact else _KNOWN
    for uid, *values in known:
        uid = _check_id(uid, "known uav")
        if uid == last_id:
            raise _fail("view", f"uav {uid} has two known states")
        last_id = uid
        floats = [_float(v, f"known state of uav {uid}") for v in values]
        if not all(abs(v) < KNOWN_STATE_LIMIT for v in floats[1:]):
            raise _fail("nonfinite", f"known state of uav {uid} is beyond float32")
        out.append(entry.pack(uid, *floats))
    out.append(_orders(view))
    return b"".join(out)


def _orders(view: FormationView) -> bytes:
    try:
        return encode_orders(view.route, view.fence)
    except OrdersError as exc:
        raise _fail("view", str(exc)) from None


def _bitmap(ids: Iterable[int]) -> bytes:
    """Ids 1..254 as bits 0..253 of a little-endian 256-bit field."""
    bits = 0
    for i in ids:
        bits |= 1 << (int(i) - 1)
    return bits.to_bytes(_BITMAP, "little")


def _encode_view_v3(view: FormationView, ref_ne: tuple[float, float], dt_s: float) -> bytes:
    """The version-3 view. Its ids, counts and numbers were checked by the view's version-1
    encoding, made first (`encode_plan`)."""
    out = [_EPOCH_AUTHOR.pack(view.epoch, view.author), _bitmap(view.members),
           _sensed_and_jammers(view)]
    slots = sorted((int(v), int(s)) for v, s in view.slots)  # the order the core makes them
    out += [_bitmap(v for v, _ in slots), bytes(s for _, s in slots), _detours(view),
            _bitmap(view.ready)]
    known = sorted(view.known)
    out += [_bitmap(int(k[0]) for k in known), _known_v3(known, ref_ne, dt_s),
            _orders(view)]
    return b"".join(out)


def _known_v3(known: list, ref_ne: tuple[float, float], dt_s: float) -> bytes:
    """The version-3 known entries (docs/WIRE.md): every finite state is carried, saturating
    at the ends of each range."""
    vals = np.array([k[1:] for k in known], dtype=np.float64).reshape(-1, 5)
    rows = np.empty((len(known), _KNOWN_V3), dtype=np.uint8)
    with np.errstate(over="ignore", invalid="ignore"):
        step = np.clip(np.rint(vals[:, 0] / dt_s), 0, MAX_STEP_INDEX)
        if not np.isfinite(step * dt_s).all():
            raise _fail("nonfinite", f"a known time of K dt_s = {dt_s} overflows")
        north = np.clip(np.rint((vals[:, 1] - ref_ne[0]) / POSITION_QUANTUM_M),
                        -_INT24, _INT24 - 1)
        east = np.clip(np.rint((vals[:, 2] - ref_ne[1]) / POSITION_QUANTUM_M),
                       -_INT24, _INT24 - 1)
        speed = np.clip(np.rint(vals[:, 3] / SPEED_QUANTUM_MPS), 0, 65535)
        heading = np.mod(np.rint(vals[:, 4] / HEADING_QUANTUM_RAD) + 32768, 65536) - 32768
    for col, value in ((0, step), (3, north), (6, east)):
        rows[:, col:col + 3] = _bytes_of(value.astype(np.int64) & 0xFFFFFF, "<u4")[:, :3]
    rows[:, 9:11] = _bytes_of(speed, "<u2")
    rows[:, 11:13] = _bytes_of(heading, "<i2")
    return rows.tobytes()


def _bytes_of(values: np.ndarray, dtype: str) -> np.ndarray:
    """(n, size) little-endian bytes of `values` as `dtype`."""
    return values.astype(dtype).view(np.uint8).reshape(len(values), np.dtype(dtype).itemsize)


def _float(value: object, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise _fail("nonfinite", f"{what} must be a number (got {value!r})")
    out = float(value)
    if not math.isfinite(out):
        raise _fail("nonfinite", f"{what} is {out}")
    return out


def _as_states(value: object, what: str, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype="<f8")
    except (TypeError, ValueError):
        raise _fail("shape", f"{what} must be a numeric array") from None
    if arr.shape != shape:
        raise _fail("shape", f"{what} must have shape {shape} (got {arr.shape})")
    if not np.isfinite(arr).all():
        raise _fail("nonfinite", f"{what} has NaN or infinite values")
    return arr


def _states_v3(states: np.ndarray, state0: np.ndarray) -> bytes:
    """Version 3's predicted states as float32; its own north/east bounded (the reference
    of the known positions, which must re-encode exactly)."""
    if not (np.abs(state0[:2]) < MAX_REFERENCE_M).all():
        raise _fail("nonfinite", "state0 north/east beyond +-2^32 m in version 3")
    with np.errstate(over="ignore"):
        out = states.astype("<f4")
    if not np.isfinite(out).all():
        raise _fail("nonfinite", "a predicted state is beyond float32 in version 3")
    return out.tobytes()


def encode_plan(plan: Plan) -> bytes:
    """The payload of ``plan``: version 1, or version 2 when version 1 would exceed 4096
    bytes, or version 3 when version 2 would too; raises PlanPayloadError if it cannot be
    encoded.

    Encodable means: sender 1..254, seq uint32, finite t0_s, finite dt_s > 0, view.state
    1..5, state0 of shape (4,), states of shape (N, 4) with N <= 60, all finite, a view that
    fits (docs/WIRE.md) and a total of at most 4096 bytes.
    """
    sender = _int_in(plan.sender, 1, MAX_UAV_ID)
    if sender is None:
        raise _fail("sender", f"sender must be 1..{MAX_UAV_ID} (got {plan.sender!r})")
    seq = _int_in(plan.seq, 0, MAX_SEQ)
    if seq is None:
        raise _fail("seq", f"seq must be a uint32 (got {plan.seq!r})")
    t0_s, dt_s = _float(plan.t0_s, "t0_s"), _float(plan.dt_s, "dt_s")
    if dt_s <= 0:
        raise _fail("dt", f"dt_s must be > 0 (got {dt_s})")
    state = _int_in(plan.view.state, S1, S5)
    if state is None:
        raise _fail("state", f"fsm state must be {S1}..{S5} (got {plan.view.state!r})")
    state0 = _as_states(plan.state0, "state0", (4,))
    try:
        raw = np.asarray(plan.states, dtype="<f8")
    except (TypeError, ValueError):
        raise _fail("shape", "states must be a numeric (N, 4) array") from None
    n = raw.shape[0] if raw.ndim == 2 else 0
    if n > MAX_HORIZON:
        raise _fail("horizon", f"N must be <= {MAX_HORIZON} (got {n})")
    states = _as_states(raw, "states", (n, 4))
    version = VERSION
    view = _encode_view(plan.view)
    body = states.tobytes()
    size = HEADER_SIZE + _STATE * (n + 1) + len(view)
    if size - _KNOWN_SAVING * len(plan.view.known) > MAX_PAYLOAD_BYTES:  # not even version 2
        version, body, view = VERSION_GOSSIP, _states_v3(states, state0), _encode_view_v3(
            plan.view, (float(state0[0]), float(state0[1])), dt_s)
    elif size > MAX_PAYLOAD_BYTES:
        version, view = VERSION_COMPACT, _encode_view(plan.view, compact=True)
    if len(view) > 0xFFFF:
        raise _fail("oversize", f"view of {len(view)} bytes")
    data = b"".join((
        _HEADER.pack(MAGIC, version, sender, seq, t0_s, dt_s, state, n, len(view)),
        state0.tobytes(),
        body,
        view,
    ))
    if len(data) > MAX_PAYLOAD_BYTES:
        raise _fail("oversize", f"{len(data)} bytes > {MAX_PAYLOAD_BYTES}")
    return data


# --------------------------------------------------------------------------- decode


class _Cursor:
    """Reads the view section; every overrun is a PlanPayloadError("view")."""

    def __init__(self, buf: memoryview) -> None:
        self.buf = buf
        self.pos = 0

    def take(self, fmt: struct.Struct, what: str) -> tuple:
        if self.pos + fmt.size > len(self.buf):
            raise _fail("view", f"view ends inside {what} (L={len(self.buf)})")
        out = fmt.unpack_from(self.buf, self.pos)
        self.pos += fmt.size
        return out

    def count(self, what: str) -> int:
        return self.take(_U8, f"the {what} count")[0]


def _decode_id(value: int, what: str, *, allow_zero: bool = False) -> int:
    lo = 0 if allow_zero else 1
    if not lo <= value <= MAX_UAV_ID:
        raise _fail("view", f"{what} {value} is not an id {lo}..{MAX_UAV_ID}")
    return value


def _decode_threat(kind: int, index: int) -> str:
    if kind >= len(_THREAT_KINDS):
        raise _fail("view", f"threat kind {kind} (0 = ewr, 1 = adr)")
    return f"{_THREAT_KINDS[kind]}{index}"


def _decode_id_set(cur: _Cursor, field: str, what: str) -> list[int]:
    """A count, then that many ids strictly increasing (members, ready)."""
    ids: list[int] = []
    for _ in range(cur.count(field)):
        (m,) = cur.take(_U8, field)
        _decode_id(m, what)
        if ids and m <= ids[-1]:
            raise _fail("view", f"{what}s not strictly increasing")
        ids.append(m)
    return ids


def _decode_sensed_and_jammers(cur: _Cursor) -> tuple[frozenset[str], tuple[tuple[str, int], ...]]:
    """The sensed and jammers fields (every version)."""
    sensed: list[tuple[int, int]] = []
    for _ in range(cur.count("sensed")):
        code = cur.take(_PAIR, "sensed")
        _decode_threat(*code)
        if sensed and code <= sensed[-1]:
            raise _fail("view", "sensed threats not strictly increasing")
        sensed.append(code)

    jammers: list[tuple[str, int]] = []
    for _ in range(cur.count("jammers")):
        kind, index, jammer = cur.take(_JAMMER, "jammers")
        key = _decode_threat(kind, index)
        if any(k == key for k, _ in jammers):
            raise _fail("view", f"radar {key} has two jammers")
        jammers.append((key, _decode_id(jammer, f"jammer of {key}")))
    return frozenset(_decode_threat(*c) for c in sensed), tuple(jammers)


def _decode_detours(cur: _Cursor) -> tuple[tuple[float, int], ...]:
    """The detours field (every version)."""
    detours: list[tuple[float, int]] = []
    for _ in range(cur.count("detours")):
        t_entry_s, zone = cur.take(_DETOUR, "detours")
        if not math.isfinite(t_entry_s):
            raise _fail("nonfinite", f"detour t_entry_s is {t_entry_s}")
        detours.append((t_entry_s, zone))
    return tuple(detours)


def _decode_view(buf: memoryview, state: int, compact: bool = False) -> FormationView:
    cur = _Cursor(buf)
    epoch, author = cur.take(_EPOCH_AUTHOR, "epoch/author")
    _decode_id(author, "author", allow_zero=True)

    members = _decode_id_set(cur, "members", "member")
    sensed, jammers = _decode_sensed_and_jammers(cur)

    slots: list[tuple[int, int]] = []
    for _ in range(cur.count("slots")):
        vid, slot = cur.take(_PAIR, "slots")
        _decode_id(vid, "slot owner")
        if any(v == vid for v, _ in slots):
            raise _fail("view", f"uav {vid} has two slots")
        slots.append((vid, slot))

    detours = _decode_detours(cur)
    ready = _decode_id_set(cur, "ready", "ready member")

    known: list[tuple[int, float, float, float, float, float]] = []
    entry = _KNOWN_COMPACT if compact else _KNOWN
    for _ in range(cur.count("known")):
        uid, *values = cur.take(entry, "known")
        _decode_id(uid, "known uav")
        if known and uid <= known[-1][0]:
            raise _fail("view", "known states not strictly increasing by id")
        if not all(math.isfinite(v) for v in values) or not all(
                abs(v) < KNOWN_STATE_LIMIT for v in values[1:]):
            raise _fail("nonfinite", f"known state of uav {uid} is not finite (or beyond "
                                     "float32)")
        known.append((uid, *values))

    route, fence = _decode_orders(buf[cur.pos:])
    return FormationView(
        state=state, epoch=epoch, author=author, members=frozenset(members), sensed=sensed,
        jammers=jammers, slots=tuple(slots), detours=detours, ready=frozenset(ready),
        known=tuple(known), route=route, fence=fence,
    )


def _decode_orders(rest: memoryview) -> tuple[Route | None, Fence | None]:
    """The orders block after the view's last field (wire/orders_codec.py), if any."""
    if not len(rest):
        return None, None
    try:
        return decode_orders(rest)
    except OrdersError as exc:
        raise _fail("view", f"after the last view field: {exc}") from None


_BITMAP_FMT = struct.Struct(f"<{_BITMAP}s")


def _decode_bitmap(cur: _Cursor, what: str) -> list[int]:
    """A version-3 id bitmap: the ids, increasing."""
    (raw,) = cur.take(_BITMAP_FMT, f"the {what} bitmap")
    bits = np.unpackbits(np.frombuffer(raw, dtype=np.uint8), bitorder="little")
    if bits[MAX_UAV_ID:].any():
        raise _fail("view", f"{what} bitmap names an id above {MAX_UAV_ID}")
    return (np.flatnonzero(bits) + 1).tolist()


def _decode_view_v3(buf: memoryview, state: int, dt_s: float,
                    ref_ne: tuple[float, float]) -> FormationView:
    cur = _Cursor(buf)
    epoch, author = cur.take(_EPOCH_AUTHOR, "epoch/author")
    _decode_id(author, "author", allow_zero=True)
    members = _decode_bitmap(cur, "members")
    sensed, jammers = _decode_sensed_and_jammers(cur)
    owners = _decode_bitmap(cur, "slots")
    slot_of = cur.take(struct.Struct(f"<{len(owners)}B"), "slots")
    detours = _decode_detours(cur)
    ready = _decode_bitmap(cur, "ready")
    ids = _decode_bitmap(cur, "known")
    if len(buf) - cur.pos < _KNOWN_V3 * len(ids):
        raise _fail("view", f"{len(buf) - cur.pos} bytes for {len(ids)} known states of "
                            f"{_KNOWN_V3} bytes")
    end = cur.pos + _KNOWN_V3 * len(ids)
    route, fence = _decode_orders(buf[end:])
    rows = np.frombuffer(buf[:end], dtype=np.uint8, offset=cur.pos).reshape(-1, _KNOWN_V3)
    wide = rows.astype(np.int64)
    step, north, east = (wide[:, c] | wide[:, c + 1] << 8 | wide[:, c + 2] << 16
                         for c in (0, 3, 6))
    north, east = ((v ^ _INT24) - _INT24 for v in (north, east))  # int24's sign
    speed = wide[:, 9] | wide[:, 10] << 8
    heading = ((wide[:, 11] | wide[:, 12] << 8) ^ 32768) - 32768
    with np.errstate(over="ignore"):
        t_s = step * dt_s
    if not np.isfinite(t_s).all():
        raise _fail("nonfinite", f"a known time of K dt_s = {dt_s} overflows")
    table = np.column_stack((t_s, ref_ne[0] + north * POSITION_QUANTUM_M,
                             ref_ne[1] + east * POSITION_QUANTUM_M, speed * SPEED_QUANTUM_MPS,
                             heading * HEADING_QUANTUM_RAD)).tolist()
    return FormationView(
        state=state, epoch=epoch, author=author, members=frozenset(members), sensed=sensed,
        jammers=jammers, slots=tuple(zip(owners, slot_of, strict=True)), detours=detours,
        ready=frozenset(ready), known=tuple((i, *r) for i, r in zip(ids, table, strict=True)),
        route=route, fence=fence,
    )


def _v2_size(n: int, view: FormationView) -> int:
    """The size of the version-2 payload of a plan of `n` steps and this view."""
    return (HEADER_SIZE + _STATE * (n + 1) + _MIN_VIEW + len(view.members)
            + _PAIR.size * (len(view.sensed) + len(view.slots)) + _JAMMER.size * len(view.jammers)
            + _DETOUR.size * len(view.detours) + len(view.ready)
            + _KNOWN_COMPACT.size * len(view.known) + len(_orders(view)))


def decode_plan(data: bytes | bytearray | memoryview) -> Plan:
    """Parse a version-1, -2 or -3 payload; raises PlanPayloadError (and nothing else) if
    invalid. A relayed (known) state beyond float32's range is refused (`nonfinite`)."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise _fail("type", f"expected bytes (got {type(data).__name__})")
    buf = memoryview(data).cast("B")
    size = len(buf)
    if size > MAX_PAYLOAD_BYTES:
        raise _fail("oversize", f"{size} bytes > {MAX_PAYLOAD_BYTES}")
    if size < 3:
        raise _fail("short", f"{size} bytes")
    if bytes(buf[:2]) != MAGIC:
        raise _fail("magic", f"{bytes(buf[:2])!r} is not {MAGIC!r}")
    if buf[2] not in (VERSION, VERSION_COMPACT, VERSION_GOSSIP):
        raise _fail("version", f"version {buf[2]} (this build reads {VERSION}, "
                               f"{VERSION_COMPACT} and {VERSION_GOSSIP})")
    if size < _MIN_SIZE:
        raise _fail("short", f"{size} bytes < {_MIN_SIZE}")
    _, version, sender, seq, t0_s, dt_s, state, n, view_len = _HEADER.unpack_from(buf, 0)
    if not 1 <= sender <= MAX_UAV_ID:
        raise _fail("sender", f"sender {sender} is not an id 1..{MAX_UAV_ID}")
    if not S1 <= state <= S5:
        raise _fail("state", f"fsm state {state} (must be {S1}..{S5})")
    if n > MAX_HORIZON:
        raise _fail("horizon", f"N = {n} > {MAX_HORIZON}")
    step = _STEP_V3 if version == VERSION_GOSSIP else _STATE
    expected = HEADER_SIZE + _STATE + step * n + view_len
    if size != expected:
        raise _fail("length", f"{size} bytes, but N = {n} and L = {view_len} need {expected}")
    if not (math.isfinite(t0_s) and math.isfinite(dt_s)):
        raise _fail("nonfinite", f"t0_s = {t0_s}, dt_s = {dt_s}")
    if dt_s <= 0:
        raise _fail("dt", f"dt_s = {dt_s} (must be > 0)")
    state0 = np.frombuffer(buf, dtype="<f8", count=4, offset=HEADER_SIZE)
    states = np.frombuffer(buf, dtype="<f8" if step == _STATE else "<f4", count=4 * n,
                           offset=HEADER_SIZE + _STATE)
    if not (np.isfinite(state0).all() and np.isfinite(states).all()):
        raise _fail("nonfinite", "NaN or infinite state value")
    state0 = state0.astype(np.float64)  # writable native copies
    states = states.astype(np.float64).reshape(n, 4)
    at = HEADER_SIZE + _STATE + step * n
    if version == VERSION_GOSSIP:
        if not (np.abs(state0[:2]) < MAX_REFERENCE_M).all():
            raise _fail("nonfinite", "state0 north/east beyond +-2^32 m in version 3")
        view = _decode_view_v3(buf[at:], state, dt_s, (float(state0[0]), float(state0[1])))
        if _v2_size(n, view) <= MAX_PAYLOAD_BYTES:
            raise _fail("view", "version 3, but the plan fits version 2 (not canonical)")
    else:
        view = _decode_view(buf[at:], state, version == VERSION_COMPACT)
        if version == VERSION_COMPACT and (
                size + _KNOWN_SAVING * len(view.known) <= MAX_PAYLOAD_BYTES):
            raise _fail("view", "version 2, but the plan fits version 1 (not canonical)")
    return Plan(sender=sender, seq=seq, t0_s=t0_s, dt_s=dt_s, state0=state0, states=states,
                view=view)
