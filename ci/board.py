"""The board: the emulated FC's process loop and its I/O (`python -m ci`).

`run` opens the links (HIL, GCS, the CAN bus), waits on them with select, feeds what arrives
to the FlightController (ci/fc.py, which does no I/O), and writes what it returns, in the order
lockstep needs (docs/wire.md): the cycle's GCS output and CAN frames before its HIL reply
(in real time the HIL reply first). It keeps the timing statistics and writes them on exit.
`main` is the command line.
"""
from __future__ import annotations

import argparse
import json
import logging
import select
import sys
import time
from pathlib import Path

import can
import hil_core
from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from bridges import sched
from bridges.can import dronecan_codec as dc
from bridges.can.bus import CanConfigError, open_bus, parse_bus_spec, send_frames
from bridges.link import LOCKSTEP_SPIN_S, LinkClosedError, LinkError, PeerUnreachable, open_link
from bridges.signing import SigningConfig, SigningError

from .fc import FlightController
from .params import ParamStore


FC_LOOP_PRIORITY = 45


def _seen_readable(fd: int, timeout_s: float | None) -> bool:
    """A link's wait when the loop's own wait (the waiter, select) has just seen it readable."""
    return True


def _gcs_send(g: hil.MavlinkEndpoint, msgs: list, lockstep: bool) -> None:
    """In real time a ground station may not be listening yet (hil serve); in lockstep the bench
    is the listener, and its going away ends the run."""
    try:
        g.send(msgs)
    except PeerUnreachable:
        if lockstep:
            raise


def _gcs_drain(g: hil.MavlinkEndpoint, lockstep: bool) -> list:
    try:
        return g.drain()
    except PeerUnreachable:
        if lockstep:
            raise
        return []


def run(link_url: str, gcs_urls: list[str], params: ParamStore, stats_path: Path | None, lockstep: bool,
        can_spec: str | None = None, signing: SigningConfig | None = None, clock_us: int = 0) -> int:
    """Serve the FC on its links until the bench goes away.

    Every GCS link (a ground station, an API link such as MAVSDK's) gets the broadcast and the
    telemetry; a reply goes back on the link its request came in on."""
    try:
        link = open_link(link_url)
        gcs_links = [open_link(u) for u in gcs_urls]
        can_bus = open_bus(**parse_bus_spec(can_spec)) if can_spec else None
    except (LinkError, CanConfigError) as exc:
        print(f"emulated FC: {exc}", file=sys.stderr)
        return 2
    can_codec = dc.DroneCanCodec(int(params.CAN_NODE))
    ep = hil.MavlinkEndpoint(link, hil.FC_SYSTEM_ID, hil.FC_COMPONENT_ID, signing=signing)
    gcss = [hil.MavlinkEndpoint(g, hil.FC_SYSTEM_ID, hil.FC_COMPONENT_ID, signing=signing) for g in gcs_links]
    by_fd = {g.link.fileno(): g for g in gcss}
    fc = FlightController(params, lockstep=lockstep)
    busy_s, reply_s, can_s, cycles = 0.0, 0.0, 0.0, 0
    last_sensor_wall = 0.0
    announced = time.monotonic()  # the hello below
    fds = [link.fileno()] + list(by_fd)
    waiter = hil_core.Waiter(LOCKSTEP_SPIN_S)  # lockstep: spins for the next HIL_SENSOR while that pays
    if clock_us:  # a reboot within a run: lockstep signing timestamps go on from the clock at
        for e in (ep, *gcss):  # boot (MAVLink spec: a rebooted node's timestamps must not go back)
            e.sync_signing_clock(clock_us)
    hello = [fc.heartbeat()]
    ep.send(hello)
    for g in gcss:
        _gcs_send(g, hello, lockstep)
    try:
        while True:
            # lockstep, once the clock runs: GCS input is taken only with a HIL_SENSOR (below), so
            # how datagrams and sensor frames happen to group into wake-ups leaves no trace
            clocked = lockstep and fc.last_time_us is not None
            if clocked:  # only the HIL link: spin, then sleep, as the bench waits for the reply
                ready = fds[:1] if waiter.wait(fds[0], 1.0) else []
            else:
                ready, _, _ = select.select(fds, (), (), 0.05 if not lockstep else 1.0)
            if not lockstep and fc.armed and last_sensor_wall and \
                    time.monotonic() - last_sensor_wall > params.FS_HIL_TIMEOUT:
                fc.hil_lost()  # real hardware would see its sensor feed stop: it disarms
                out = fc.take_broadcast()
                for g in gcss:
                    _gcs_send(g, out, lockstep)
                ep.send(out)

            if not ready:
                now = time.monotonic()
                # real time: announce once a second until the bench is heard. Not in lockstep: the
                # bench listens before it starts the FC, and a wall-timed repeat would land in its
                # recording only when start-up is slow (a run would then not replay)
                if not lockstep and fc.last_time_us is None and not ep.stats.frames_rx and now - announced >= 1.0:
                    announced = now
                    ep.send([fc.heartbeat()])
                    for g in gcss:
                        _gcs_send(g, [fc.heartbeat()], lockstep)
                continue
            t0 = time.perf_counter()
            hil_out: list = []
            gcs_out: dict[int, list] = {fd: [] for fd in by_fd}
            for fd, g in by_fd.items():
                if fd in ready:
                    for f in _gcs_drain(g, lockstep):
                        gcs_out[fd].extend(fc.handle(f.msg))
            can_out: list = []
            if link.fileno() in ready:
                for f in ep.receive(0.0, _seen_readable):
                    is_sensor = f.msg.get_msgId() == mavlink.MAVLINK_MSG_ID_HIL_SENSOR
                    if is_sensor:
                        last_sensor_wall = time.monotonic()
                        if lockstep and signing is not None:
                            for e in (ep, *gcss):  # signing timestamps from HIL time (bridges/signing.py)
                                e.sync_signing_clock(f.msg.time_usec)
                        # lockstep: GCS input sent before this HIL_SENSOR belongs to this cycle
                        for fd, g in by_fd.items():
                            for m in _gcs_drain(g, lockstep):
                                gcs_out[fd].extend(fc.handle(m.msg))
                    hil_out.extend(fc.handle(f.msg))
                    if is_sensor and can_bus is not None:
                        tc = time.perf_counter()
                        can_out.extend(fc.can_cycle(can_codec.drain(can_bus), f.msg.time_usec,
                                                    can_codec.stats.error_frames))
                        can_s += time.perf_counter() - tc
            common = fc.take_broadcast()
            telemetry = fc.take_telemetry()
            sent_early = False
            if not lockstep and hil_out:
                # real time: the actuator reply first, as a fast loop writes its outputs first;
                # the order below (GCS and CAN before the reply) is what lockstep needs
                t1 = time.perf_counter()
                ep.send(common + hil_out)
                reply_s += time.perf_counter() - t1
                sent_early = True
            for fd, g in by_fd.items():
                out = gcs_out[fd] + common + telemetry
                if out:
                    _gcs_send(g, out, lockstep)  # before the HIL reply: the bench reads it after that reply
            tc = time.perf_counter()
            if can_bus is not None:
                send_frames(can_bus, [f for node in fc.can.take_info_requests()  # GetNodeInfo (empty) to each new node
                                      for f in can_codec.encode_service_bytes(dc.DTID_GET_NODE_INFO, b"", node,
                                                                              request=True)])
                can_codec.send(can_bus, can_out)  # before the HIL reply: the bench reads CAN after that reply
            can_s += time.perf_counter() - tc
            t1 = time.perf_counter()
            if (hil_out or common) and not sent_early:
                ep.send(common + hil_out)
            t2 = time.perf_counter()
            busy_s += t2 - t0
            reply_s += t2 - t1
            cycles = fc.cycles
    except LinkClosedError:
        code = 0  # the bench closed a link: a normal end
    except KeyboardInterrupt:
        code = 0
    except can.CanError as exc:
        print(f"emulated FC: CAN bus {can_spec}: {exc}", file=sys.stderr)
        code = 3
    finally:
        link.close()
        for g in gcs_links:
            g.close()
        if can_bus is not None:
            can_bus.shutdown()
        if stats_path is not None:
            first = gcss[0].stats if gcss else None
            stats_path.write_text(json.dumps({
                "cycles": cycles, "busy_s": busy_s, "hil_reply_s": reply_s, "can_s": can_s,
                "hil_parse_s": ep.stats.parse_s, "hil_pack_s": ep.stats.pack_s, "hil_write_s": ep.stats.write_s,
                "gcs_parse_s": first.parse_s if first else 0.0, "gcs_read_s": first.read_s if first else 0.0,
                "gcs_pack_s": first.pack_s if first else 0.0, "gcs_write_s": first.write_s if first else 0.0,
                "bad_frames": ep.stats.bad_frames, "can": can_codec.stats.as_dict(),
                "waits_spun_pct": waiter.spun_pct,
                "frames_rx": ep.stats.frames_rx, "frames_tx": ep.stats.frames_tx,
                # MAVLink signing: frames rejected, all links, and [unsigned, badly signed] per GCS link
                "unsigned_rejected": ep.stats.unsigned_rejected + sum(g.stats.unsigned_rejected for g in gcss),
                "badsig_rejected": ep.stats.badsig_rejected + sum(g.stats.badsig_rejected for g in gcss),
                "gcs_rejected": [[g.stats.unsigned_rejected, g.stats.badsig_rejected] for g in gcss]}))
    return code


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ci", description="Emulated DoubleBee flight controller")
    ap.add_argument("--link", required=True, help="HIL link, e.g. /dev/pts/3,921600 or udpout:127.0.0.1:14560")
    ap.add_argument("--gcs", action="append", default=None,
                    help="GCS link, repeatable (default udpout:127.0.0.1:14550, where ground stations listen; "
                         "add udpout:127.0.0.1:14540 for MAVSDK); 'none' for none")
    ap.add_argument("--can", help="CAN bus for the servos and wheel drivers, python-can keywords: "
                                  "interface=hil_hub,channel=can0,host=127.0.0.1,port=N for the bench's hub (default: none)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="override a parameter")
    ap.add_argument("--stats", type=Path, help="write timing statistics as JSON here on exit")
    ap.add_argument("--realtime", action="store_true", help="no lockstep flag in HIL_ACTUATOR_CONTROLS")
    ap.add_argument("--signing-key", type=Path, help="MAVLink 2 signing on every link, with this key file "
                                                       "(docs/wire.md, signing); unsigned frames are rejected")
    ap.add_argument("--clock-us", type=int, default=0, metavar="T",
                    help="lockstep: HIL time at boot (a restart within a run); signing timestamps start from it")
    args = ap.parse_args(argv)
    # python-can's socketcand backend logs a warning for every TCP read that ends mid-frame; it
    # then waits for the rest, which is normal on a stream. Keep real errors only.
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
    params = ParamStore.defaults()
    try:
        params.apply_overrides(args.param)
    except (KeyError, ValueError) as exc:
        print(f"emulated FC: {exc}", file=sys.stderr)
        return 2
    gcs_urls = [u for u in (args.gcs or ["udpout:127.0.0.1:14550"]) if u != "none"]
    try:
        signing = (SigningConfig.from_key_file(args.signing_key, wall_clock=args.realtime)
                   if args.signing_key else None)
    except SigningError as exc:
        print(f"emulated FC: {exc}", file=sys.stderr)
        return 2
    if args.realtime:
        # a flight controller's main loop is a real-time task: it answers each HIL_SENSOR ahead of
        # whatever else the machine runs (below the bench's deadline writer, above its period thread)
        print(f"emulated FC: real time, {sched.raise_to_fifo(FC_LOOP_PRIORITY).note}", file=sys.stderr)
    return run(args.link, gcs_urls, params, args.stats, lockstep=not args.realtime, can_spec=args.can,
               signing=signing, clock_us=args.clock_us)
