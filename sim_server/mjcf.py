"""Generate the DoubleBee MJCF from vehicle parameters.

The actuator models are native MuJoCo actuators, so the hot loop stays in C:
- wheels: a DC motor + gearbox as an affine `general` actuator. Its control is the motor
  voltage; force = kt/R * V - kt*ke/R * w_motor (back-EMF), clamped at kt * I_max, and the
  joint gear is the gearbox ratio.
- tilt servos: `position` actuators with kp/kd and a torque limit; the rate limit is a slew
  on the set-point applied by sim_server.physics at control rate.
- propellers: site actuators on the servo bodies with gear (0 0 1 0 0 -spin*k): thrust along
  the tilted site z-axis plus the yaw reaction torque, with a first-order `filter` lag.
"""
from __future__ import annotations

from .vehicle import VehicleParams

# Names shared with sim_server.physics; one place so that they cannot drift.
CHASSIS = "chassis"
HAND = "hand"
WHEELS = ("wheel_left", "wheel_right")
TILTS = ("tilt_left", "tilt_right")
THRUSTS = ("thrust_left", "thrust_right")


def _v(values) -> str:
    return " ".join(f"{float(x):.9g}" for x in values)


def build_mjcf(p: VehicleParams) -> str:
    """Return the MJCF XML text of the vehicle on a flat floor."""
    ch, wh, wm, sv, pr, se = p.chassis, p.wheels, p.wheel_motor, p.servo, p.propeller, p.sensors
    motor_gain = wm.kt_nm_per_a / wm.resistance_ohm
    motor_bias = -wm.kt_nm_per_a * wm.ke_v_s_per_rad / wm.resistance_ohm
    motor_force_max = wm.kt_nm_per_a * wm.current_max_a
    wheel_half_width = wh.width_m / 2
    pod_motor_radius = 0.018
    wheels_xml = []
    for side, name in zip((1, -1), WHEELS):
        wheels_xml.append(f"""
      <body name="{name}" pos="0 {side * wh.axle_y_m:.9g} {wh.axle_z_m:.9g}">
        <joint name="{name}" type="hinge" axis="0 1 0" damping="0.0005"/>
        <geom name="{name}" type="cylinder" size="{wh.radius_m:.9g} {wheel_half_width:.9g}"
              zaxis="0 1 0" mass="{wh.mass_kg:.9g}" friction="{wh.friction:.9g} 0.005 0.0001"
              rgba="0.1 0.1 0.1 1"/>
      </body>""")
    pods_xml = []
    for side, name, thrust in zip((1, -1), TILTS, THRUSTS):
        pods_xml.append(f"""
      <body name="{name}" pos="0 {side * pr.pod_y_m:.9g} {pr.pod_z_m:.9g}">
        <joint name="{name}" type="hinge" axis="0 1 0" range="{-sv.range_rad:.9g} {sv.range_rad:.9g}"
               limited="true" damping="0.002" armature="0.0005"/>
        <geom type="cylinder" size="{pod_motor_radius} 0.02" pos="0 0 {pr.thrust_site_z_m / 2:.9g}"
              mass="{pr.pod_mass_kg:.9g}" contype="0" conaffinity="0" rgba="0.8 0.3 0.1 1"/>
        <geom type="cylinder" size="{pr.diameter_m / 2:.9g} 0.002" pos="0 0 {pr.thrust_site_z_m:.9g}"
              mass="0" contype="0" conaffinity="0" group="1" rgba="0.6 0.6 0.6 0.3"/>
        <site name="{thrust}" pos="0 0 {pr.thrust_site_z_m:.9g}"/>
      </body>""")
    actuators = []
    for name, spin in zip(THRUSTS, pr.spin):
        actuators.append(
            f'<general name="{name}" site="{name}" gear="0 0 1 0 0 {-spin * pr.yaw_torque_per_thrust_m:.9g}" '
            f'dyntype="filter" dynprm="{pr.motor_time_constant_s:.9g}" gainprm="1" '
            f'ctrllimited="true" ctrlrange="0 {pr.thrust_max_n:.9g}"/>')
    for name in TILTS:
        actuators.append(
            f'<position name="{name}" joint="{name}" kp="{sv.kp_nm_per_rad:.9g}" kv="{sv.kd_nm_s_per_rad:.9g}" '
            f'forcelimited="true" forcerange="{-sv.torque_max_nm:.9g} {sv.torque_max_nm:.9g}" '
            f'ctrllimited="true" ctrlrange="{-sv.range_rad:.9g} {sv.range_rad:.9g}"/>')
    for name in WHEELS:
        actuators.append(
            f'<general name="{name}" joint="{name}" gear="{wm.gear_ratio:.9g}" gaintype="fixed" '
            f'gainprm="{motor_gain:.9g}" biastype="affine" biasprm="0 0 {motor_bias:.9g}" '
            f'ctrllimited="true" ctrlrange="{-wm.voltage_max_v:.9g} {wm.voltage_max_v:.9g}" '
            f'forcelimited="true" forcerange="{-motor_force_max:.9g} {motor_force_max:.9g}"/>')
    nl = "\n    "
    return f"""<mujoco model="{p.vehicle.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{p.physics.timestep_s!r}" integrator="implicitfast" gravity="0 0 -9.80665"/>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="20 20 0.1" friction="{p.physics.ground_friction:.9g} 0.005 0.0001"
          rgba="0.5 0.55 0.5 1"/>
    <body name="{HAND}" mocap="true" pos="0 0 1"/>
    <body name="{CHASSIS}" pos="0 0 {-wh.axle_z_m + wh.radius_m:.9g}">
      <freejoint name="{CHASSIS}"/>
      <geom name="{CHASSIS}" type="box" size="{_v(ch.half_extent_m)}" pos="0 0 {-ch.cg_offset_z_m:.9g}"
            mass="{p.chassis_mass_kg:.9g}" rgba="0.9 0.8 0.1 1"/>
      <site name="imu" pos="{_v(se.imu.site_m)}"/>
      <site name="rangefinder" pos="{_v(se.rangefinder.site_m)}" zaxis="0 0 -1"/>
      {"".join(wheels_xml)}
      {"".join(pods_xml)}
    </body>
  </worldbody>
  <equality>
    <weld name="{HAND}" body1="{CHASSIS}" body2="{HAND}" relpose="0 0 0 1 0 0 0" active="false"
          solref="0.005 1"/>
  </equality>
  <actuator>
    {nl.join(actuators)}
  </actuator>
  <sensor>
    <accelerometer name="accel" site="imu"/>
    <gyro name="gyro" site="imu"/>
    <rangefinder name="range" site="rangefinder"/>
    <jointpos name="{WHEELS[0]}" joint="{WHEELS[0]}"/>
    <jointpos name="{WHEELS[1]}" joint="{WHEELS[1]}"/>
  </sensor>
</mujoco>
"""
