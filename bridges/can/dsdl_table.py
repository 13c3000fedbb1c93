"""Every DSDL type the installed `dronecan` knows by number: its full name and base CRC.

The emulated FC and the reports need only these two facts, and `import dronecan` parses every
DSDL file (about half a second of CPU a process). tests/test_native_dronecan.py checks this table
against dronecan; `python -m bridges.can.dsdl_table` writes it again after a dronecan upgrade.
"""
from __future__ import annotations

from pathlib import Path

# (data type id, service) -> (full name, base CRC: the CRC-16 of the type's signature that seeds
# a multi-frame transfer's CRC)
TYPES: dict[tuple[int, bool], tuple[str, int]] = {
    (1, False): ('uavcan.protocol.dynamic_node_id.Allocation', 0xF258),
    (1, True): ('uavcan.protocol.GetNodeInfo', 0xD9A7),
    (2, True): ('uavcan.protocol.GetDataTypeInfo', 0x17F9),
    (4, False): ('uavcan.protocol.GlobalTimeSync', 0x7908),
    (4, True): ('uavcan.protocol.GetTransportStats', 0x4D73),
    (5, False): ('uavcan.protocol.Panic', 0xFC5E),
    (5, True): ('uavcan.protocol.RestartNode', 0x1F7F),
    (6, True): ('uavcan.protocol.AccessCommandShell', 0x60EB),
    (10, True): ('uavcan.protocol.param.ExecuteOpcode', 0xD7D4),
    (11, True): ('uavcan.protocol.param.GetSet', 0xFB10),
    (15, True): ('uavcan.protocol.enumeration.Begin', 0x2CC0),
    (30, True): ('uavcan.protocol.dynamic_node_id.server.AppendEntries', 0x0211),
    (31, True): ('uavcan.protocol.dynamic_node_id.server.RequestVote', 0x6D1B),
    (40, True): ('uavcan.protocol.file.BeginFirmwareUpdate', 0x729E),
    (45, True): ('uavcan.protocol.file.GetInfo', 0x14B9),
    (46, True): ('uavcan.protocol.file.GetDirectoryEntryInfo', 0xAFB9),
    (47, True): ('uavcan.protocol.file.Delete', 0x018D),
    (48, True): ('uavcan.protocol.file.Read', 0x2F12),
    (49, True): ('uavcan.protocol.file.Write', 0x0D36),
    (63, True): ('uavcan.tunnel.Call', 0xF848),
    (64, True): ('dronecan.remoteid.SecureCommand', 0x741E),
    (210, True): ('com.hobbywing.esc.SetID', 0x8F55),
    (211, True): ('com.hobbywing.esc.SetBaud', 0x34E7),
    (212, True): ('com.hobbywing.esc.SetLED', 0x3B33),
    (213, True): ('com.hobbywing.esc.SetDirection', 0x7B0C),
    (214, True): ('com.hobbywing.esc.SetReportingFrequency', 0xA044),
    (215, True): ('com.hobbywing.esc.SetThrottleSource', 0x10A3),
    (216, True): ('com.hobbywing.esc.SelfTest', 0x471A),
    (217, True): ('com.hobbywing.esc.SetAngle', 0x093A),
    (241, True): ('com.hobbywing.esc.GetMaintenanceInformation', 0x48E9),
    (242, True): ('com.hobbywing.esc.GetMajorConfig', 0x47BA),
    (341, False): ('uavcan.protocol.NodeStatus', 0xBE5F),
    (342, False): ('dronecan.protocol.Stats', 0x5E98),
    (343, False): ('dronecan.protocol.CanStats', 0xE601),
    (344, False): ('dronecan.protocol.GlobalTime', 0x52C6),
    (380, False): ('uavcan.protocol.enumeration.Indication', 0xA996),
    (390, False): ('uavcan.protocol.dynamic_node_id.server.Discovery', 0x9C7B),
    (1000, False): ('uavcan.equipment.ahrs.Solution', 0x2055),
    (1001, False): ('uavcan.equipment.ahrs.MagneticFieldStrength', 0x037C),
    (1002, False): ('uavcan.equipment.ahrs.MagneticFieldStrength2', 0xBA25),
    (1003, False): ('uavcan.equipment.ahrs.RawIMU', 0x4E3E),
    (1010, False): ('uavcan.equipment.actuator.ArrayCommand', 0x5E37),
    (1011, False): ('uavcan.equipment.actuator.Status', 0x9A63),
    (1020, False): ('uavcan.equipment.air_data.TrueAirspeed', 0x472D),
    (1021, False): ('uavcan.equipment.air_data.IndicatedAirspeed', 0x02CF),
    (1025, False): ('uavcan.equipment.air_data.AngleOfAttack', 0x94AD),
    (1026, False): ('uavcan.equipment.air_data.Sideslip', 0xC02B),
    (1027, False): ('uavcan.equipment.air_data.RawAirData', 0x506E),
    (1028, False): ('uavcan.equipment.air_data.StaticPressure', 0xEBF4),
    (1029, False): ('uavcan.equipment.air_data.StaticTemperature', 0x17A4),
    (1030, False): ('uavcan.equipment.esc.RawCommand', 0xE4B8),
    (1031, False): ('uavcan.equipment.esc.RPMCommand', 0xF8B4),
    (1032, False): ('dronecan.sensors.hygrometer.Hygrometer', 0xF020),
    (1033, False): ('com.tmotor.esc.ParamCfg', 0xD7B0),
    (1034, False): ('uavcan.equipment.esc.Status', 0x1591),
    (1035, False): ('com.tmotor.esc.FocCtrl', 0xF27D),
    (1036, False): ('uavcan.equipment.esc.StatusExtended', 0xE786),
    (1038, False): ('com.tmotor.esc.PUSHSCI', 0x8A8E),
    (1039, False): ('com.tmotor.esc.PUSHCAN', 0xCE37),
    (1040, False): ('uavcan.equipment.camera_gimbal.AngularCommand', 0xCD1F),
    (1041, False): ('uavcan.equipment.camera_gimbal.GEOPOICommand', 0x87DB),
    (1043, False): ('dronecan.sensors.magnetometer.MagneticFieldStrengthHiRes', 0x9AF4),
    (1044, False): ('uavcan.equipment.camera_gimbal.Status', 0xEFD0),
    (1045, False): ('dronecan.sensors.rpm.RPM', 0xD480),
    (1050, False): ('uavcan.equipment.range_sensor.Measurement', 0x049C),
    (1060, False): ('uavcan.equipment.gnss.Fix', 0x9510),
    (1061, False): ('uavcan.equipment.gnss.Auxiliary', 0x24AE),
    (1062, False): ('uavcan.equipment.gnss.RTCMStream', 0x897E),
    (1063, False): ('uavcan.equipment.gnss.Fix2', 0xC798),
    (1070, False): ('uavcan.equipment.hardpoint.Command', 0x3004),
    (1071, False): ('uavcan.equipment.hardpoint.Status', 0xAEE4),
    (1080, False): ('uavcan.equipment.indication.BeepCommand', 0xDFBD),
    (1081, False): ('uavcan.equipment.indication.LightsCommand', 0x9E31),
    (1090, False): ('uavcan.equipment.power.PrimaryPowerSupplyStatus', 0x591F),
    (1091, False): ('uavcan.equipment.power.CircuitStatus', 0x2CB7),
    (1092, False): ('uavcan.equipment.power.BatteryInfo', 0xF674),
    (1100, False): ('uavcan.equipment.safety.ArmingStatus', 0x1890),
    (1110, False): ('uavcan.equipment.device.Temperature', 0x5D7E),
    (1120, False): ('uavcan.equipment.ice.reciprocating.Status', 0x41D9),
    (1129, False): ('uavcan.equipment.ice.FuelTankStatus', 0xBF2E),
    (1140, False): ('dronecan.sensors.rc.RCInput', 0x235D),
    (1332, False): ('com.tmotor.esc.ParamGet', 0xC322),
    (2000, False): ('uavcan.navigation.GlobalNavigationSolution', 0x1D70),
    (2010, False): ('uavcan.tunnel.Broadcast', 0x1C82),
    (2011, False): ('uavcan.tunnel.SerialConfig', 0x4990),
    (2018, False): ('com.himark.servo.ServoCmd', 0x7739),
    (2019, False): ('com.himark.servo.ServoInfo', 0xD660),
    (3001, False): ('uavcan.tunnel.Targetted', 0x7CA9),
    (16370, False): ('uavcan.protocol.debug.KeyValue', 0xDD34),
    (16371, False): ('dronecan.protocol.FlexDebug', 0x79CE),
    (16383, False): ('uavcan.protocol.debug.LogMessage', 0x4570),
    (20000, False): ('ardupilot.indication.SafetyState', 0x06A7),
    (20001, False): ('ardupilot.indication.Button', 0xACB5),
    (20002, False): ('ardupilot.gnss.Heading', 0x7A98),
    (20003, False): ('ardupilot.gnss.Status', 0xB9F9),
    (20004, False): ('ardupilot.equipment.power.BatteryInfoAux', 0xB0C5),
    (20005, False): ('ardupilot.gnss.MovingBaselineData', 0x84F9),
    (20006, False): ('ardupilot.gnss.RelPosHeading', 0xF95D),
    (20007, False): ('ardupilot.indication.NotifyState', 0xEEEB),
    (20010, False): ('ardupilot.equipment.power.BatteryContinuous', 0x93C9),
    (20011, False): ('ardupilot.equipment.power.BatteryPeriodic', 0x7DFD),
    (20012, False): ('ardupilot.equipment.power.BatteryCells', 0x2113),
    (20013, False): ('com.hobbywing.esc.GetEscID', 0xF356),
    (20020, False): ('com.volz.servo.ActuatorStatus', 0x2907),
    (20030, False): ('dronecan.remoteid.BasicID', 0xACF2),
    (20031, False): ('dronecan.remoteid.Location', 0x7A61),
    (20032, False): ('dronecan.remoteid.SelfID', 0xF348),
    (20033, False): ('dronecan.remoteid.System', 0xD439),
    (20034, False): ('dronecan.remoteid.OperatorID', 0x40E1),
    (20035, False): ('dronecan.remoteid.ArmStatus', 0xA766),
    (20050, False): ('com.hobbywing.esc.StatusMsg1', 0x09A1),
    (20051, False): ('com.hobbywing.esc.StatusMsg2', 0x5E15),
    (20052, False): ('com.hobbywing.esc.StatusMsg3', 0x308B),
    (20100, False): ('com.hobbywing.esc.RawCommand', 0xA311),
    (20200, False): ('com.hex.equipment.flow.Measurement', 0xBD16),
    (20300, False): ('cuav.equipment.power.CBAT', 0x006F),
    (20305, False): ('com.xacti.GnssStatus', 0x877E),
    (20306, False): ('com.xacti.GnssStatusReq', 0x8BAC),
    (20402, False): ('com.xacti.GimbalAttitudeStatus', 0x7AFD),
    (20407, False): ('com.xacti.CopterAttStatus', 0x5972),
    (20500, False): ('ardupilot.equipment.power.BatteryTag', 0xFA2A),
    (20554, False): ('com.xacti.GimbalControlData', 0xD6AE),
    (20790, False): ('ardupilot.equipment.trafficmonitor.TrafficReport', 0x71FB),
    (21910, False): ('ardupilot.equipment.proximity_sensor.Proximity', 0x96AC),
}


def from_dronecan() -> dict[tuple[int, bool], tuple[str, int]]:
    """The table as the installed dronecan computes it."""
    import dronecan  # heavy optional: only to check or to write the table
    from dronecan.dsdl import CompoundType  # heavy optional: the same package
    return {(dtid, kind == CompoundType.KIND_SERVICE): (t.full_name, t.base_crc)
            for (dtid, kind), t in dronecan.DATATYPES.items() if isinstance(dtid, int)}


def write() -> None:
    """This file again, its table from the installed dronecan."""
    me = Path(__file__)
    text = me.read_text()
    head, _, rest = text.partition("TYPES: dict[tuple[int, bool], tuple[str, int]] = {\n")
    _, _, tail = rest.partition("}\n")  # the rows hold no brace
    rows = "".join(f"    ({k[0]}, {k[1]}): ({v[0]!r}, 0x{v[1]:04X}),\n" for k, v in sorted(from_dronecan().items()))
    me.write_text(f"{head}TYPES: dict[tuple[int, bool], tuple[str, int]] = {{\n{rows}}}\n{tail}")


if __name__ == "__main__":
    write()
