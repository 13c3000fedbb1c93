"""The HIL link's schedule: which frames the bench sends the FC in a period, and the simulator
streams the FC may ask for (PX4's SET_MESSAGE_INTERVAL for HIL_STATE_QUATERNION)."""
from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from bridges import mavlink_hil as hil
from sim_server.faults import SensorFaults
from sim_server.gps import GpsModel
from sim_server.plant import Plant
from sim_server.sensors import Row
from sim_server.vehicle import VehicleParams

BATTERY_STATUS_HZ = 10.0   # the power module's report to the FC, as a battery monitor samples
HIL_STATE_QUATERNION = mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
SIM_STREAMS = {HIL_STATE_QUATERNION: "HIL_STATE_QUATERNION"}  # what the FC may ask the simulator for


class HilSchedule:
    """HEARTBEAT at 1 Hz, the rangefinder, the wheel encoders, the GPS and the power module at
    their rates, HIL_STATE_QUATERNION when asked for, and HIL_SENSOR every period, last."""

    def __init__(self, params: VehicleParams, plant: Plant, gps: GpsModel, sensor_faults: SensorFaults,
                 period_us: int) -> None:
        self.params, self.plant, self.gps, self.sensor_faults = params, plant, gps, sensor_faults
        self.period_us = period_us
        c = params.physics.control_rate_hz
        self._range_div = round(c / params.sensors.rangefinder.rate_hz)
        self._enc_div = round(c / params.sensors.wheel_encoders.rate_hz)
        self._gps_div = round(c / params.sensors.gps.rate_hz)
        self._batt_div = max(1, round(c / BATTERY_STATUS_HZ))
        self._next_heartbeat_us = 0
        # streams the FC asked of the simulator: id -> (interval, next) us
        self.streams: dict[int, tuple[int, int]] = {}

    def messages(self, t_us: int, cycle: int, s: list[float], fresh: frozenset[str], send_range: bool) -> list:
        """This period's frames; `s` is the plant's sensor row (sim_server/plant.py SENSOR_LAYOUT)
        as faults left it. Called every period, sent or not, so the models' draws stay in step."""
        msgs: list = []
        if t_us >= self._next_heartbeat_us:
            self._next_heartbeat_us = t_us + 1_000_000
            msgs.append(hil.heartbeat(mavlink.MAV_TYPE_GENERIC, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                      mavlink.MAV_STATE_ACTIVE))
        if cycle % self._range_div == 0 and send_range:
            rp = self.params.sensors.rangefinder
            rng = s[Row.RANGE]
            msgs.append(hil.distance_sensor(t_us, None if math.isnan(rng) else rng, rp.min_m, rp.max_m))
        if cycle % self._enc_div == 0:
            msgs.append(hil.wheel_distance(t_us, s[Row.WHEELS]))
        if cycle % self._gps_div == 0:  # PX4's position, home and declination; the emulated FC ignores it
            g = self.sensor_faults.apply_gps(self.gps.fix(self.plant.ground_truth()))
            if g is not None:
                msgs.append(hil.hil_gps(t_us, g.lat_deg, g.lon_deg, g.alt_m, g.vel_ned_m_s, g.eph_m, g.epv_m,
                                        g.satellites, g.fix_type))
        hsq = self.streams.get(HIL_STATE_QUATERNION)
        if hsq is not None and t_us >= hsq[1]:  # asked for by the FC: PX4 logs it as ground truth
            self.streams[HIL_STATE_QUATERNION] = (hsq[0], t_us + hsq[0])
            msgs.append(self._hil_state(t_us, s))
        if cycle % self._batt_div == 0:  # the power module: what the FC's battery monitor reads
            ps, cells = self.plant.power, self.params.battery.cells
            msgs.append(hil.battery_status(cells, ps.voltage_v, ps.current_a, ps.consumed_mah, ps.energy_wh, ps.soc))
        msgs.append(hil.hil_sensor(t_us, s[Row.ACCEL], s[Row.GYRO], s[Row.MAG], s[Row.PRESSURE],
                                   s[Row.PRESSURE_ALT], s[Row.TEMPERATURE], hil.fields_updated(fresh)))
        return msgs

    @staticmethod
    def is_stream_request(msg: mavlink.MAVLink_message) -> bool:
        """SET_MESSAGE_INTERVAL for a simulator stream, to the simulator or to all."""
        return (msg.get_msgId() == mavlink.MAVLINK_MSG_ID_COMMAND_LONG
                and msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
                and msg.target_component in (0, hil.SIM_COMPONENT_ID) and msg.param1 in SIM_STREAMS)

    def set_stream(self, cmd: mavlink.MAVLink_command_long_message, now_us: int) -> tuple[mavlink.MAVLink_message, dict]:
        """SET_MESSAGE_INTERVAL: interval in us, rounded to whole periods (at least one); 0 is the
        bench's default (every period), -1 stops it. Its ack, and the event's fields."""
        msg_id, interval = int(cmd.param1), cmd.param2
        if interval < 0:
            self.streams.pop(msg_id, None)
            every = 0
        else:
            every = max(1, round(interval / self.period_us)) * self.period_us
            self.streams[msg_id] = (every, now_us)
        ack = mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_RESULT_ACCEPTED,
                                                 0, 0, cmd.get_srcSystem(), cmd.get_srcComponent())
        return ack, {"message": SIM_STREAMS[msg_id], "asked_interval_us": interval, "interval_us": every}

    def _hil_state(self, t_us: int, s: list[float]) -> mavlink.MAVLink_hil_state_quaternion_message:
        """HIL_STATE_QUATERNION from the truth, turned from FLU/NWU into FRD/NED (docs/frames.md: a
        half turn about x each), with the accelerometer's specific force as sent."""
        gt = self.plant.ground_truth()
        w, x, y, z = gt.quat_wxyz
        p, q, r = gt.rates_rad_s
        vn, vw, vu = gt.velocity_m_s
        lat, lon, alt = self.gps.true_position(gt)
        return hil.hil_state_quaternion(t_us, (w, x, -y, -z), (p, -q, -r), lat, lon, alt, (vn, -vw, -vu),
                                        tuple(s[Row.ACCEL]), math.hypot(vn, vw, vu))
