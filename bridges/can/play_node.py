"""`python -m bridges.can.play_node`: a process that plays a real DroneCAN tilt servo.

For testing the bench's real-actuator mode without hardware: it joins a bus, follows its
ArrayCommand entry with a first-order lag plus a fixed offset (so a test can tell its
measurement from the sim's model), and publishes NodeStatus and actuator.Status.
"""
from __future__ import annotations

import argparse
import sys
import time

from . import dronecan_codec as dc
from .bus import open_bus, parse_bus_spec


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bridges.can.play_node")
    ap.add_argument("--bus", required=True, help="python-can keywords, e.g. interface=socketcand,channel=can0,host=…,port=…")
    ap.add_argument("--node-id", type=int, default=11)
    ap.add_argument("--actuator-id", type=int, default=0)
    ap.add_argument("--range-rad", type=float, default=1.92)
    ap.add_argument("--offset-rad", type=float, default=0.0, help="added to the position it reports")
    ap.add_argument("--seconds", type=float, default=30.0)
    args = ap.parse_args(argv)
    bus = open_bus(**parse_bus_spec(args.bus))
    codec, rx = dc.DroneCanCodec(args.node_id), dc.DroneCanCodec(0)
    target = position = 0.0
    t0 = last = time.monotonic()
    next_node = t0
    try:
        for f in codec.encode(dc.ActuatorStatus(args.actuator_id, position + args.offset_rad)):
            bus.send(f)
        print("on the bus", flush=True)  # for a caller that waits for it (its clock is not ours)
        next_status = time.monotonic() + 0.01
        while time.monotonic() - t0 < args.seconds:
            msg = bus.recv(0.005)
            if msg is not None and (r := rx.feed(msg)) is not None and r.data_type_id == dc.DTID_ARRAY_COMMAND:
                for c in r.payload.commands:
                    if c.actuator_id == args.actuator_id:
                        target = c.command_value * args.range_rad
            now = time.monotonic()
            position += (target - position) * min(1.0, (now - last) / 0.05)
            last = now
            if now >= next_status:
                next_status = now + 0.01
                for f in codec.encode(dc.ActuatorStatus(args.actuator_id, position + args.offset_rad)):
                    bus.send(f)
            if now >= next_node:
                next_node = now + 1.0
                for f in codec.encode(dc.node_status(int(now - t0))):
                    bus.send(f)
    finally:
        bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
