"""A peer that only echoes, for `hil bench --realtime --no-fc`: the bench measured alone, as
against real hardware that answers at once. It answers each HIL_SENSOR with a zero
HIL_ACTUATOR_CONTROLS of the same time_usec and says HEARTBEAT once a wall second; it has no
estimator, no controller, no CAN. A benchmark double beside the real targets, never a target
a plan can fly.

    python -m hil.cli.echo_peer --fd N    # N: an inherited pty master, raw
"""
from __future__ import annotations

import argparse
import os
import select
import sys
import time

from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil


def serve(fd: int) -> int:
    """Until the bench closes its end (EIO/EOF on the pty); the number of replies."""
    mav = mavlink.MAVLink(None, srcSystem=hil.FC_SYSTEM_ID, srcComponent=hil.FC_COMPONENT_ID)
    mav.robust_parsing = True
    zeros = [0.0] * 16
    replies, next_hb = 0, 0.0
    while True:
        now = time.monotonic()
        if now >= next_hb:
            next_hb = now + 1.0
            os.write(fd, mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GENERIC, mavlink.MAV_AUTOPILOT_GENERIC,
                                                           mavlink.MAV_MODE_FLAG_HIL_ENABLED, 0,
                                                           mavlink.MAV_STATE_STANDBY, 3).pack(mav))
        if not select.select([fd], [], [], 0.1)[0]:
            continue
        try:
            data = os.read(fd, 65536)
        except OSError:
            return replies
        if not data:
            return replies
        out = [mavlink.MAVLink_hil_actuator_controls_message(m.time_usec, zeros, 0, 0).pack(mav)
               for m in (mav.parse_buffer(data) or []) if m.get_msgId() == mavlink.MAVLINK_MSG_ID_HIL_SENSOR]
        if out:
            os.write(fd, b"".join(out))
            replies += len(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.cli.echo_peer", description=__doc__.splitlines()[0])
    ap.add_argument("--fd", type=int, required=True, help="the pty master to serve (inherited)")
    args = ap.parse_args(argv)
    serve(args.fd)
    return 0


if __name__ == "__main__":
    sys.exit(main())
