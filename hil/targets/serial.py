"""Flight controllers the bench reaches over one link it opens and does not start: a real FC on a
serial port (`serial:`), and firmware that connects to the bench over TCP (`tcpin:`)."""
from __future__ import annotations

import time
from pathlib import Path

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
    `serial:/dev/ttyACM0[,BAUD][,firmware=px4]`, or the bare device path.

    Real hardware cannot lockstep, so the bench runs in real time. Ground-station traffic
    shares the port, as on a Cube's USB; CAN is not bridged from here. Its firmware says how it
    answers: the DoubleBee contract replies to each HIL_SENSOR (docs/firmware-contract.md); PX4
    in HITL streams its commands at its own rate (hil/bench/streaming.py)."""

    lockstep = False
    PACING = {"doublebee": "realtime", "px4": "realtime-stream"}  # how each firmware answers
    DEFAULT_BAUD = 921600

    def __init__(self, args: str, workdir: Path, options: TargetOptions = TargetOptions()) -> None:
        device, *items = args.split(",")
        self.baud, self.firmware = self.DEFAULT_BAUD, "doublebee"
        for item in items:
            key, _, value = item.partition("=")
            if item.isdigit():
                self.baud = int(item)
            elif key == "firmware" and value in self.PACING:
                self.firmware = value
            else:
                raise FcTargetError(f"--fc serial:{args}: unknown option {item!r} (serial:DEVICE[,BAUD]"
                                    f"[,firmware={'|'.join(self.PACING)}])")
        self.url = f"{device},{self.baud}"
        self.link: Link | None = None

    @property
    def pacing(self) -> str:
        return self.PACING[self.firmware]

    def open(self) -> FcLinks:
        self.link = open_link(self.url)
        return FcLinks(self.link)

    def describe(self) -> str:
        return f"flight controller on serial {self.url}" + (f" ({self.firmware})" if self.firmware != "doublebee" else "")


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


