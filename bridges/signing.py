"""MAVLink 2 message signing for a link (docs/wire.md, signing): the configuration and the bench's
rules; the signing itself is native (hil_core.MavlinkCodec, native/src/mavlink.rs).

The key comes from a key file, as ground stations keep it: either 64 hex digits (the 32-byte
secret key itself) or a passphrase, whose SHA-256 is the key (what MAVProxy's
`signing setup PASSPHRASE` does). With signing on, every frame sent is signed, and every
received frame that is unsigned or badly signed is rejected and counted.
"""
from __future__ import annotations

import dataclasses
import hashlib
import time
from dataclasses import dataclass
from pathlib import Path

import hil_core
from pymavlink.dialects.v20 import common as mavlink

# MAVLink signing timestamps count 10 us ticks from 2015-01-01T00:00:00Z
_EPOCH_2015_S = 1420070400


class SigningError(ValueError):
    """A key file that cannot be used; the message names the file and the reason."""


@dataclass(frozen=True)
class SigningConfig:
    key: bytes
    link_id: int = 0
    source: str = "<key>"
    # False: lockstep; timestamps follow HIL time (MavlinkEndpoint.sync_signing_clock each
    # period), so a run replays byte for byte (a fresh peer accepts any first timestamp of a
    # new stream). True: the wall clock, as the
    # MAVLink spec asks of links to real hardware, whose last timestamp survives a reboot.
    wall_clock: bool = True

    @classmethod
    def from_key_file(cls, path: Path | str, link_id: int = 0, wall_clock: bool = True) -> "SigningConfig":
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise SigningError(f"{p}: cannot read the signing key file ({exc})") from None
        if not text:
            raise SigningError(f"{p}: the signing key file is empty (want 64 hex digits or a passphrase)")
        try:
            key = bytes.fromhex(text) if len(text) == 64 else b""
        except ValueError:
            key = b""
        if len(key) != 32:
            key = hashlib.sha256(text.encode()).digest()
        return cls(key, link_id, str(p), wall_clock)

    def with_clock(self, wall_clock: bool) -> "SigningConfig":
        return dataclasses.replace(self, wall_clock=wall_clock)

    def first_timestamp(self) -> int:
        """Where a link's signing clock starts: now on the wall clock (10 us since 2015), or 0
        in lockstep (HIL time moves it on, MavlinkEndpoint.sync_signing_clock)."""
        return int((time.time() - _EPOCH_2015_S) * 1e5) if self.wall_clock else 0

    def apply(self, codec: hil_core.MavlinkCodec | mavlink.MAVLink) -> None:
        """Turn signing on for one link: sign everything, accept only good signatures, reject and
        count unsigned frames. A pymavlink `MAVLink` object is configured the same way, for a
        peer that is not one of the bench's endpoints (a tool, or a test's intruder)."""
        if isinstance(codec, hil_core.MavlinkCodec):
            codec.set_signing(self.key, self.link_id, self.first_timestamp())
            return
        s = codec.signing
        s.secret_key = self.key
        s.link_id = self.link_id
        s.sign_outgoing = True
        s.allow_unsigned_callback = _reject_unsigned  # counted in reject_count (None would not count)
        s.timestamp = self.first_timestamp()


# lockstep: timestamp = this + HIL time in 10 us ticks; frames before the clock count from 0,
# far below it, and a 2.5 ms period (250 ticks) has room for far more frames than it carries
SIM_TIMESTAMP_BASE = 1 << 32


def sim_signing_timestamp(time_us: int) -> int:
    return SIM_TIMESTAMP_BASE + time_us // 10


def _reject_unsigned(mav: mavlink.MAVLink, msg_id: int) -> bool:
    return False
