"""Flight controllers the bench reaches over one link it opens and does not start: a real FC on a
serial port (`serial:`), and firmware that connects to the bench over TCP (`tcpin:`)."""
from __future__ import annotations

import time
from pathlib import Path

import can

from bridges.can.bus import CanConfigError, open_bus
from bridges.link import Link, TcpInLink, open_link

from hil.targets.base import FcLinks, FcTarget, FcTargetError, TargetOptions


class OneLinkFc(FcTarget):
    """A flight controller the bench reaches over one link it opens, and does not start."""

    link: Link | None = None

    def health(self) -> str | None:
        return None  # the bench cannot see it but through its link

    def close(self) -> dict:
        if self.link is not None:
            self.link.close()
        return {}


class SerialFc(OneLinkFc):
    """A real flight controller on a serial port (a Cube Orange's USB):
    `serial:/dev/ttyACM0[,BAUD][,firmware=px4][,can=INTERFACE:CHANNEL[@BITRATE]][,can_nodes=MAP]`,
    or the bare device path.

    Real hardware cannot lockstep, so the bench runs in real time. Ground-station traffic
    shares the port, as on a Cube's USB. Its firmware says how it answers: the DoubleBee
    contract replies to each HIL_SENSOR (docs/firmware-contract.md); PX4 in HITL streams its
    commands at its own rate (hil/bench/streaming.py). `can=` puts the bench's nodes on the FC's
    CAN port through a python-can adapter (`can=slcan:/dev/ttyACM1@1000000`, `can=socketcan:can0`,
    `can=gs_usb:0`): the vehicle file's servo and wheel nodes, or a firmware's node map
    (`can_nodes=fixtures/ardupilot/dronecan.toml`, devices/node_map.py)."""

    lockstep = False
    PACING = {"doublebee": "realtime", "px4": "realtime-stream"}  # how each firmware answers
    DEFAULT_BAUD = 921600
    can_spec: dict | None = None          # the FC's CAN port (python-can keywords), if the bench serves it
    can_bus: can.BusABC | None = None

    def __init__(self, args: str, workdir: Path, options: TargetOptions = TargetOptions()) -> None:
        device, *items = args.split(",")
        self.baud, self.firmware = self.DEFAULT_BAUD, "doublebee"
        for item in items:
            key, _, value = item.partition("=")
            if item.isdigit():
                self.baud = int(item)
            elif key == "firmware" and value in self.PACING:
                self.firmware = value
            elif key == "can":
                self.can_spec = _can_spec(args, value)
            elif key == "can_nodes" and value:
                self.can_node_map = Path(value)
            else:
                raise FcTargetError(f"--fc serial:{args}: unknown option {item!r} (serial:DEVICE[,BAUD]"
                                    f"[,firmware={'|'.join(self.PACING)}][,can=INTERFACE:CHANNEL[@BITRATE]]"
                                    f"[,can_nodes=MAP])")
        if self.can_node_map is not None and self.can_spec is None:
            raise FcTargetError(f"--fc serial:{args}: can_nodes= needs can=INTERFACE:CHANNEL, the FC's CAN port")
        self.url = f"{device},{self.baud}"
        self.link: Link | None = None

    @property
    def pacing(self) -> str:
        return self.PACING[self.firmware]

    def open(self) -> FcLinks:
        self.link = open_link(self.url)
        if self.can_spec is not None:
            try:
                self.can_bus = open_bus(**self.can_spec)
            except CanConfigError as exc:
                self.link.close()
                raise FcTargetError(f"{self.describe()}: its CAN port: {exc}") from None
        return FcLinks(self.link, can=self.can_bus, can_join=self.can_spec)

    def close(self) -> dict:
        if self.can_bus is not None:
            self.can_bus.shutdown()
            self.can_bus = None
        return super().close()

    def describe(self) -> str:
        can_port = f", CAN {self.can_spec['interface']}:{self.can_spec['channel']}" if self.can_spec else ""
        return (f"flight controller on serial {self.url}" + (f" ({self.firmware})" if self.firmware != "doublebee" else "")
                + can_port)


def _can_spec(args: str, value: str) -> dict:
    """`INTERFACE:CHANNEL[@BITRATE]` -> python-can keywords (bridges/can/bus.py open_bus)."""
    interface, _, rest = value.partition(":")
    channel, _, bitrate = rest.partition("@")
    if not interface or not channel or (bitrate and not bitrate.isdigit()):
        raise FcTargetError(f"--fc serial:{args}: can={value}: expected can=INTERFACE:CHANNEL[@BITRATE] "
                            f"(can=slcan:/dev/ttyACM1@1000000, can=socketcan:can0)")
    return {"interface": interface, "channel": channel, **({"bitrate": int(bitrate)} if bitrate else {})}


class TcpHilFc(OneLinkFc):
    """Firmware that connects to the bench's HIL link as a TCP client: `tcpin:HOST:PORT`, with
    `,realtime` for the wall clock. PX4 SITL's simulator_mavlink does (TCP 4560), as can firmware
    on a companion link. The bench listens before the firmware starts and waits for its first
    HEARTBEAT. In lockstep the sim runs free until the firmware's first HIL_ACTUATOR_CONTROLS,
    then each period waits for its reply (hil/bench/pacing.py FreeRunLockstepPacing). Ground-station
    traffic shares the link unless a subclass gives the firmware a GCS link of its own."""

    def __init__(self, args: str, workdir: Path, options: TargetOptions = TargetOptions()) -> None:
        items = [a for a in args.split(",") if a]
        if not items or ":" not in items[0]:
            raise FcTargetError(f"--fc tcpin:{args}: expected tcpin:HOST:PORT[,realtime]")
        self.address = items[0]
        unknown = [a for a in items[1:] if a != "realtime"]
        if unknown:
            raise FcTargetError(f"--fc tcpin:{args}: unknown option {unknown[0]!r} (known: realtime)")
        self.lockstep = "realtime" not in items and not options.realtime
        self.link: Link | None = None

    @property
    def pacing(self) -> str:
        return "lockstep-free-start" if self.lockstep else "realtime-free-start"

    ACCEPT_TIMEOUT_S = 30.0  # wall time for the firmware to connect

    def open(self) -> FcLinks:
        self.listen()
        self.await_client()
        assert self.link is not None
        return FcLinks(self.link)

    def listen(self) -> None:
        try:
            self.link = open_link(f"tcpin:{self.address}")
        except OSError as exc:
            raise FcTargetError(f"--fc tcpin:{self.address}: {exc}") from exc

    def await_client(self) -> None:
        """The firmware's connection, before the clock starts: a real-time pacing's native thread
        takes the connected socket, not the listener."""
        link = self.link
        assert isinstance(link, TcpInLink)
        deadline = time.monotonic() + self.ACCEPT_TIMEOUT_S
        while not link.accept(0.1):
            why = self.health()
            if why or time.monotonic() > deadline:
                raise FcTargetError(f"{self.describe()}: no firmware connected within "
                                    f"{self.ACCEPT_TIMEOUT_S:g} s" + (f": {why}" if why else ""))

    def describe(self) -> str:
        return f"firmware connecting to tcp {self.address}"


