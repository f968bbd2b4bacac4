"""MAVLink 2 message signing (mavlink.io "Message Signing"; REFERENCES.md).

A signed frame carries a 13-byte trailer: link id (u8), timestamp (u48, 10 µs units since
2015-01-01 00:00 UTC) and the first 6 bytes of SHA-256(key ‖ frame up to and including the
timestamp). Outgoing frames are signed by pymavlink's packer (:class:`wire.mavlink.Encoder`).
Incoming frames are checked here, not by pymavlink's parser, because that parser records a
stream's timestamp *before* it compares the signature, so one forged frame with a huge
timestamp would lock the real sender out; here a timestamp is only recorded after the
signature matched.

Rules (per stream = (sysid, compid, link id)):
- the signature must match, else ``bad_signature``;
- a timestamp not newer than the stream's last one is a ``replay``;
- a new stream is accepted only if its timestamp is at most one minute behind local time
  (the larger of the wall clock and the newest timestamp accepted so far), else ``replay``.
"""

from __future__ import annotations

import hashlib
import hmac
from pathlib import Path

from formation_core.errors import ConfigError

__all__ = [
    "EPOCH_2015_UNIX_S",
    "SigningVerifier",
    "load_key",
    "signing_timestamp",
]

EPOCH_2015_UNIX_S = 1420070400.0
NEW_STREAM_WINDOW = 60 * 100_000  # one minute in 10 µs units
SIGNATURE_LEN = 13
MAX_STREAMS = 1024


def signing_timestamp(unix_s: float) -> int:
    """Signing timestamp (10 µs units since 2015-01-01) of a wall-clock time."""
    return max(0, int((unix_s - EPOCH_2015_UNIX_S) * 100_000))


def load_key(path: str | Path) -> bytes:
    """A 32-byte secret key from a file.

    The file holds either the 32 raw bytes, or 64 hex digits, or a passphrase whose SHA-256 is
    the key (the convention of MAVProxy's ``signing setup`` and QGroundControl).
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read signing key: {exc.strerror or exc}") from None
    if len(data) == 32:
        return data
    text = data.decode("utf-8", "replace").strip()
    if not text:
        raise ConfigError(f"{p}: signing key file is empty")
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    return hashlib.sha256(text.encode("utf-8")).digest()


class SigningVerifier:
    """Checks incoming signed frames against one key and remembers each stream's timestamp."""

    def __init__(self, key: bytes) -> None:
        if len(key) != 32:
            raise ConfigError(f"signing key must be 32 bytes (got {len(key)})")
        self._key = key
        self._streams: dict[tuple[int, int, int], int] = {}
        self._local_ts = 0

    def verify(self, raw: bytes, sysid: int, compid: int, now_ts: int) -> str | None:
        """None when `raw` (one whole frame) is correctly signed and fresh, else the reason.

        Reasons: ``unsigned``, ``bad_signature``, ``replay``. `now_ts` is the local signing
        timestamp (wall clock) used for the one-minute window of new streams.
        """
        if len(raw) < 10 + SIGNATURE_LEN + 2 or raw[0] != 0xFD or not raw[2] & 0x01:
            return "unsigned"
        expected = hashlib.sha256(self._key + raw[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, raw[-6:]):
            return "bad_signature"
        link_id = raw[-13]
        ts = int.from_bytes(raw[-12:-6], "little")
        stream = (sysid, compid, link_id)
        last = self._streams.get(stream)
        local = max(self._local_ts, now_ts)
        if last is not None:
            if ts <= last:
                return "replay"
        elif ts + NEW_STREAM_WINDOW < local:
            return "replay"
        if last is None and len(self._streams) >= MAX_STREAMS:
            self._streams.pop(next(iter(self._streams)))
        self._streams[stream] = ts
        self._local_ts = max(self._local_ts, ts)
        return None
