"""The FC's CAN side: servo and wheel commands as DroneCAN, and watching the actuator nodes.

As ArduPilot does with CAN_D1_UC_SRV_BM / CAN_D1_UC_ESC_BM: the tilt servos get
uavcan.equipment.actuator.ArrayCommand (actuator ids 0 left, 1 right, unitless -1..1 of the
servo range) at CAN_SRV_RT, and the wheel drivers get uavcan.equipment.esc.RawCommand
(indices 0 left, 1 right, int14 -8191..8191 of full duty, signed: the drivers are
reversible) at CAN_ESC_RT. NodeStatus once a second. A node fails when its NodeStatus stops
for CAN_NODE_TIMEOUT (lost), when it reports health ERROR or worse, or when its esc.Status
error_count rises; error frames on the bus are counted and reported (docs/can.md).
"""
from __future__ import annotations

from typing import Any

from bridges import mavlink_hil as hil
from bridges.can import dronecan_codec as dc

from .params import ParamStore


class CanActuatorOutput:
    def __init__(self, params: ParamStore) -> None:
        self.p = params
        self._next_srv_us = 0
        self._next_esc_us = 0
        self._next_status_us = 0
        self.last_seen_us: dict[int, int] = {}
        self.uptime: dict[int, int] = {}          # NodeStatus.uptime_sec last heard: a drop is a reboot
        self.lost: set[int] = set()               # silent for CAN_NODE_TIMEOUT; taken back when heard again
        self.faulty: set[int] = set()             # reported its own fault; taken back when it reboots
        self.kind: dict[int, str] = {}            # "esc" or "servo", from the status it publishes
        self._error_counts: dict[int, int] = {}
        self._new_failures: list[tuple[int, str]] = []
        self._error_frames_reported = 0
        self._next_error_report_us = 0
        # servo monitor: where each servo should be (its command through its slew rate), and
        # since when its actuator.Status has disagreed
        self._srv_model_rad = [0.0, 0.0]
        self._srv_model_us: int | None = None
        self._srv_bad_since_us: list[int | None] = [None, None]
        self.stuck: set[int] = set()              # actuator ids found stuck; taken back when the servo reboots
        self._servo_node: dict[int, int] = {}     # actuator id -> the node that reports it
        self._new_stuck: list[tuple[int, int, float, float]] = []  # node, actuator id, model, reported (rad)
        self.names: dict[int, str] = {}           # from GetNodeInfo
        self._info_requests: list[int] = []       # nodes to ask, as ArduPilot asks new nodes

    def outputs(self, t_us: int, controls: list[float]) -> list[Any]:
        """This cycle's DroneCAN payloads, servos before wheels (the bench relies on the order)."""
        out: list[Any] = []
        if self._srv_model_us is not None:
            step = self.p.SRV_RATE_MAX * (t_us - self._srv_model_us) * 1e-6
            for i in (0, 1):
                cmd = controls[hil.CH_TILT[i]] * self.p.SERVO_RANGE
                m = self._srv_model_rad[i]
                self._srv_model_rad[i] = m + max(-step, min(step, cmd - m))
        self._srv_model_us = t_us
        if t_us >= self._next_status_us:
            self._next_status_us = t_us + 1_000_000
            out.append(dc.node_status(t_us // 1_000_000))
        if t_us >= self._next_srv_us:
            self._next_srv_us = t_us + round(1e6 / self.p.CAN_SRV_RT)
            out.append(dc.array_command({i: controls[hil.CH_TILT[i]] for i in (0, 1)}))
        if t_us >= self._next_esc_us:
            self._next_esc_us = t_us + round(1e6 / self.p.CAN_ESC_RT)
            out.append(dc.raw_command([controls[ch] for ch in hil.CH_WHEEL]))
        return out

    def on_transfer(self, r: dc.Received, t_us: int) -> str | None:
        """Track nodes; returns a line to report when a node has told its name."""
        if r.service:
            if not r.request and r.data_type_id == dc.DTID_GET_NODE_INFO and r.dest_node_id == int(self.p.CAN_NODE):
                try:
                    name = dc.node_info_name(r.payload)
                except ValueError as exc:
                    return f"CAN node {r.source_node_id}: {exc}"
                self.names[r.source_node_id] = name
                return f"CAN node {r.source_node_id}: {name}"
            return None
        node = r.source_node_id
        if r.data_type_id == dc.DTID_ESC_STATUS:
            self.kind[node] = "esc"
            count, before = int(r.payload.error_count), self._error_counts.get(node)
            self._error_counts[node] = count
            if before is not None and count > before:  # the first count heard is the baseline
                self._fail(node, f"reports errors ({min(count, 9999)})")
        elif r.data_type_id == dc.DTID_ACTUATOR_STATUS:
            self.kind[node] = "servo"
            self._monitor_servo(node, int(r.payload.actuator_id), float(r.payload.position), t_us)
        if r.data_type_id == dc.DTID_NODE_STATUS:
            uptime, line = int(r.payload.uptime_sec), None
            if node not in self.last_seen_us:
                self._info_requests.append(node)
            self.last_seen_us[node] = t_us
            self.lost.discard(node)  # heard again
            before = self.uptime.get(node)
            self.uptime[node] = uptime
            if before is not None and uptime < before:  # it rebooted: ask again who it is
                self._info_requests.append(node)
                self._error_counts.pop(node, None)
                self.faulty.discard(node)  # a reboot clears a node's own fault report, and a stuck servo
                self.stuck -= {aid for aid, n in self._servo_node.items() if n == node}
                line = f"CAN node {node} restarted (uptime {before} s -> {uptime} s)"
            if r.payload.health >= r.payload.HEALTH_ERROR:  # after the above: a fault that outlives them
                self._fail(node, "health " + ("CRITICAL" if r.payload.health >= r.payload.HEALTH_CRITICAL else "ERROR"))
            return line
        return None

    def _monitor_servo(self, node: int, aid: int, position_rad: float, t_us: int) -> None:
        """A servo that stays away from where its command should have taken it is stuck."""
        if aid not in (0, 1) or self.p.SRV_MON_TIME <= 0 or aid in self.stuck:
            return
        self._servo_node[aid] = node
        model = self._srv_model_rad[aid]
        if abs(position_rad - model) <= self.p.SRV_MON_ERR:
            self._srv_bad_since_us[aid] = None
            return
        since = self._srv_bad_since_us[aid]
        if since is None:
            self._srv_bad_since_us[aid] = t_us
        elif t_us - since >= self.p.SRV_MON_TIME * 1e6:
            self.stuck.add(aid)
            self._new_stuck.append((node, aid, model, position_rad))

    def newly_stuck(self) -> list[tuple[int, int, float, float]]:
        """(node, actuator id, modelled rad, reported rad) of servos found stuck since the last call."""
        out, self._new_stuck = self._new_stuck, []
        return out

    @property
    def failed(self) -> set[int]:
        """Nodes whose outputs cannot be trusted: lost or faulty."""
        return self.lost | self.faulty

    def _fail(self, node: int, why: str) -> None:
        if node not in self.faulty:
            self.faulty.add(node)
            self._new_failures.append((node, why))

    def error_frame_report(self, total: int, t_us: int) -> str | None:
        """A line for error frames seen since the last report, at most once a second."""
        new = total - self._error_frames_reported
        if new <= 0 or t_us < self._next_error_report_us:
            return None
        self._error_frames_reported = total
        self._next_error_report_us = t_us + 1_000_000
        return f"CAN1: {new} error frames (total {total})"

    def take_info_requests(self) -> list[int]:
        out, self._info_requests = self._info_requests, []
        return out

    def newly_failed(self, t_us: int) -> list[tuple[int, str]]:
        """Nodes that failed since the last call, and why: lost (no NodeStatus for
        CAN_NODE_TIMEOUT) or their own report."""
        timeout_us = round(self.p.CAN_NODE_TIMEOUT * 1e6)
        for n, seen in self.last_seen_us.items():
            if n not in self.lost and t_us - seen > timeout_us:
                self.lost.add(n)
                self._new_failures.append((n, "lost"))
        out, self._new_failures = self._new_failures, []
        return out
