"""MAVLink 2 message signing for a link, with pymavlink's own signing (docs/wire.md, signing).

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

    def apply(self, mav: mavlink.MAVLink) -> None:
        """Turn signing on for one codec object: sign everything, accept only good signatures."""
        s = mav.signing
        s.secret_key = self.key
        s.link_id = self.link_id
        s.sign_outgoing = True
        s.allow_unsigned_callback = _reject_unsigned  # counted in reject_count (None would not count)
        s.timestamp = int((time.time() - _EPOCH_2015_S) * 1e5) if self.wall_clock else 0


# lockstep: timestamp = this + HIL time in 10 us ticks; frames before the clock count from 0,
# far below it, and a 2.5 ms period (250 ticks) has room for far more frames than it carries
SIM_TIMESTAMP_BASE = 1 << 32


def sim_signing_timestamp(time_us: int) -> int:
    return SIM_TIMESTAMP_BASE + time_us // 10


def _reject_unsigned(mav: mavlink.MAVLink, msg_id: int) -> bool:
    return False


def rejected_counts(mav: mavlink.MAVLink) -> tuple[int, int]:
    """(unsigned frames rejected, badly signed frames rejected) so far on this codec."""
    s = mav.signing
    if s.secret_key is None:
        return 0, 0
    return s.reject_count - s.badsig_count, s.badsig_count
