"""The one MAVLink 2 codec every process uses: frames in, decoded messages out; plain message
objects in, bytes out. No sockets, no clocks.

pymavlink's generated `common` dialect is used only for its message classes, its packer and
its decoder:

- :class:`Encoder` packs message objects into frames for one (sysid, compid, link): its own
  sequence number and, when a key is set, MAVLink 2 signing (timestamps come from the caller).
- :func:`scan_datagram` cuts one UDP datagram into CRC-checked frames and classifies the rest
  (bad prefix, truncated, bad CRC, ...); :func:`decode_frame` decodes one
  (:func:`split_datagram` does both). Each datagram is parsed on its own, so a truncated frame
  never swallows the next datagram, and frames rejected early (CRC, signature) are never
  decoded.
- :class:`Decoder` is the receiving side of a link: datagram in, messages out, every frame it
  drops counted by reason.

The numbers the processes share on MAVLink (modes, the setpoint mask, the formation command)
live here too; docs/WIRE.md is their reference.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, replace

from pymavlink.dialects.v20 import common as mavlink

__all__ = [
    "AUTO",
    "CUSTOM_MODE_NAMES",
    "FAILSAFE",
    "GUIDED",
    "HOLD",
    "MASK_VELOCITY_YAW",
    "MAV_CMD_FORMATION",
    "MAV_CMD_FORMATION_MISSION",
    "Decoder",
    "Encoder",
    "Frame",
    "decode_frame",
    "mavlink",
    "scan_datagram",
    "split_datagram",
]

# Vehicle modes: HEARTBEAT custom_mode (docs/WIRE.md)
# The numbers mean the same in ArduPlane's numbering, which MAVProxy and pymavlink's
# mode_string_v10 apply to every fixed-wing: 7 CRUISE (hold heading and speed), 15 GUIDED;
# 9 is unassigned there, so no tool shows a wrong name for the failsafe.
HOLD, GUIDED, FAILSAFE = 7, 15, 9
AUTO = 10  # ArduPlane's AUTO: GUIDED while the formation flies an uploaded mission
CUSTOM_MODE_NAMES = {HOLD: "HOLD", GUIDED: "GUIDED", FAILSAFE: "FAILSAFE", AUTO: "AUTO"}
# agent -> its vehicle: the formation's mission progress (docs/VEHICLE.md, "Missions")
MAV_CMD_FORMATION_MISSION = mavlink.MAV_CMD_USER_3  # 31012
# SET_POSITION_TARGET_LOCAL_NED type_mask of a velocity + yaw setpoint (docs/WIRE.md)
MASK_VELOCITY_YAW = 2503
MAV_CMD_FORMATION = mavlink.MAV_CMD_USER_1  # 31010: formation commands (docs/WIRE.md)

MAGIC_V1, MAGIC_V2 = 0xFE, 0xFD
HEADER_V1, HEADER_V2 = 6, 10
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01


# --------------------------------------------------------------------------- encoding


class Encoder:
    """Packs messages as one (sysid, compid) on one link: own sequence, optional signing.

    Signing uses pymavlink's packer (`MAVLink_message.sign_packet`); the caller passes the
    current signing timestamp (10 µs units since 2015-01-01, see :mod:`wire.signing`)
    and the encoder keeps its outgoing timestamps strictly increasing.
    """

    def __init__(
        self, sysid: int, compid: int, link_id: int = 0, key: bytes | None = None,
    ) -> None:
        self._mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if key is not None:
            self._mav.signing.secret_key = key
            self._mav.signing.sign_outgoing = True
            self._mav.signing.link_id = link_id & 0xFF

    @property
    def signing(self) -> bool:
        return bool(self._mav.signing.sign_outgoing)

    def encode(self, msg: mavlink.MAVLink_message, signing_ts: int = 0) -> bytes:
        mav = self._mav
        if mav.signing.sign_outgoing:
            mav.signing.timestamp = max(mav.signing.timestamp, signing_ts)
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        return buf


def param_name(raw: str | bytes) -> str:
    """A PARAM_* message's param_id as text: pymavlink gives str or bytes, NUL-padded to 16."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.rstrip("\x00")


# --------------------------------------------------------------------------- decoding


@dataclass(frozen=True)
class Frame:
    """One frame cut from a datagram: `msg` when it decoded, else `error` names the reason.

    `raw` is the frame's exact bytes (forwarded unchanged by the router). `error` is one of
    ``bad_prefix`` (bytes before a start marker), ``truncated``, ``bad_incompat`` (unknown
    incompat flags), ``bad_crc``, ``bad_payload``, ``unknown_msg`` (msgid not in `common`).
    """

    raw: bytes
    msg: mavlink.MAVLink_message | None = None
    error: str | None = None
    msgid: int = -1
    sysid: int = 0
    compid: int = 0
    signed: bool = False

    @property
    def version(self) -> int:
        return 2 if self.raw[:1] == bytes([MAGIC_V2]) else 1


def scan_datagram(data: bytes) -> Iterator[Frame]:
    """Cut `data` (one UDP datagram) into frames and check their CRC; never raises.

    Frames that pass have `error` None and `msg` None (decode them with :func:`decode_frame`
    once they are wanted, e.g. after the signature check). A frame whose CRC fails is consumed
    whole, as the reference C parser does; garbage between frames is one ``bad_prefix`` per
    run; a header that does not fit, or a frame longer than the datagram, is ``truncated``
    and the scan resumes on the next start marker.
    """
    n = len(data)
    i = 0
    while i < n:
        magic = data[i]
        if magic != MAGIC_V2 and magic != MAGIC_V1:
            j2, j1 = data.find(b"\xfd", i + 1), data.find(b"\xfe", i + 1)
            j = min((x for x in (j2, j1) if x >= 0), default=n)
            yield Frame(raw=bytes(data[i:j]), error="bad_prefix")
            i = j
            continue
        header = HEADER_V2 if magic == MAGIC_V2 else HEADER_V1
        if n - i < header + 2:
            yield Frame(raw=bytes(data[i:]), error="truncated")
            return
        plen = data[i + 1]
        incompat = data[i + 2] if magic == MAGIC_V2 else 0
        if incompat & ~IFLAG_SIGNED:
            yield Frame(raw=bytes(data[i:i + 1]), error="bad_incompat")
            i += 1  # resynchronise on the next start marker
            continue
        signed = bool(incompat & IFLAG_SIGNED)
        flen = header + plen + 2 + (SIGNATURE_LEN if signed else 0)
        if n - i < flen:
            yield Frame(raw=bytes(data[i:i + 1]), error="truncated")
            i += 1  # a later frame may still start inside this datagram
            continue
        raw = bytes(data[i:i + flen])
        i += flen
        if magic == MAGIC_V2:
            sysid, compid = raw[5], raw[6]
            msgid = raw[7] | (raw[8] << 8) | (raw[9] << 16)
        else:
            sysid, compid, msgid = raw[3], raw[4], raw[5]
        cls = mavlink.mavlink_map.get(msgid)
        if cls is None:
            yield Frame(raw=raw, error="unknown_msg", msgid=msgid, sysid=sysid, compid=compid,
                        signed=signed)
            continue
        end = header + plen
        crc = mavlink.x25crc(raw[1:end])
        crc.accumulate(bytes((cls.crc_extra,)))
        if crc.crc != raw[end] | (raw[end + 1] << 8):
            yield Frame(raw=raw, error="bad_crc", msgid=msgid, sysid=sysid, compid=compid,
                        signed=signed)
            continue
        yield Frame(raw=raw, msgid=msgid, sysid=sysid, compid=compid, signed=signed)


def decode_frame(fr: Frame, decoder: mavlink.MAVLink) -> Frame:
    """The frame with its decoded `msg`, or with error ``bad_payload``; never raises.

    `decoder` is a `mavlink.MAVLink` without a signing key (signatures are checked by
    :mod:`wire.signing`, which, unlike pymavlink's parser, never lets a badly signed
    frame advance a stream's timestamp).
    """
    try:
        msg = decoder.decode(bytearray(fr.raw))
    except Exception:  # any decoder surprise (bad strings, ...) is bad input, not a crash
        return replace(fr, error="bad_payload")
    if isinstance(msg, mavlink.MAVLink_unknown):
        return replace(fr, error="unknown_msg")
    # built directly: dataclasses.replace re-inspects the fields on every frame
    return Frame(fr.raw, msg, None, fr.msgid, fr.sysid, fr.compid, fr.signed)


def split_datagram(data: bytes, decoder: mavlink.MAVLink) -> Iterator[Frame]:
    """:func:`scan_datagram` then :func:`decode_frame`: every frame, decoded or classified."""
    for fr in scan_datagram(data):
        yield fr if fr.error is not None else decode_frame(fr, decoder)


class Decoder:
    """The receiving side of one link: one datagram in, its decoded messages out.

    Every frame that does not decode is dropped and counted in `dropped` by its reason
    (`Frame.error`); `packets` counts the frames that decoded. Never raises.
    """

    def __init__(self) -> None:
        self._mav = mavlink.MAVLink(None)
        self.packets = 0
        self.dropped: Counter[str] = Counter()

    def frames(self, data: bytes) -> list[Frame]:
        """Every frame of `data`, decoded or classified, counted."""
        out = list(split_datagram(data, self._mav))
        for fr in out:
            if fr.error is None:
                self.packets += 1
            else:
                self.dropped[fr.error] += 1
        return out

    def decode(self, data: bytes) -> list[mavlink.MAVLink_message]:
        """The decoded messages of `data`; the rest dropped and counted."""
        return [fr.msg for fr in self.frames(data) if fr.msg is not None]
