//! The plant's part of a control period, natively: the actuator drivers, MuJoCo's substeps,
//! the power model and the sensor models of one DoubleBee.
//!
//! It works on the mjModel/mjData that `sim_server` builds in Python (their C addresses and
//! those of the arrays it reads), so placement, holding and the named getters stay Python's.
//! Python also keeps the random stream: numpy draws the sensors' noise in blocks and the
//! biases once, so a seed gives the same noise as it always did. Everything a period computes
//! is here, in plant terms (N, rad, V, W, SI sensor units): the wire knows none of it.
//! sim_server/plant.py is the Python face; docs/architecture.md says why this part is native.
use std::collections::HashMap;
use std::os::raw::c_void;

use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use crate::mj::{Mujoco, MJ_STATE_TIME};

const NOISE_COLS: usize = 11; // accel 3, gyro 3, mag 3, baro, range (sim_server/plant.py draws them)

// ---------------------------------------------------------------- battery and power

/// np.interp for one x (numpy's own rules: clamped at the ends, an exact knot gives its value).
fn interp(x: f64, xp: &[f64], fp: &[f64]) -> f64 {
    let n = xp.len();
    if x.is_nan() {
        return f64::NAN;
    }
    if x < xp[0] {
        return fp[0];
    }
    if x > xp[n - 1] || n == 1 {
        return fp[n - 1];
    }
    // the last knot with xp[j] <= x
    let mut j = match xp.binary_search_by(|v| v.partial_cmp(&x).unwrap_or(std::cmp::Ordering::Less)) {
        Ok(i) => i,
        Err(i) => i - 1,
    };
    while j + 1 < n && xp[j + 1] <= x {
        j += 1;
    }
    if j == n - 1 || xp[j] == x {
        return fp[j];
    }
    let slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j]);
    let r = slope * (x - xp[j]) + fp[j];
    if r.is_nan() {
        let r2 = slope * (x - xp[j + 1]) + fp[j + 1];
        if r2.is_nan() && fp[j] == fp[j + 1] {
            return fp[j];
        }
        return r2;
    }
    r
}

/// A LiPo pack: open-circuit voltage over SOC, internal resistance, coulomb counting.
#[pyclass(module = "hil_core", from_py_object)]
#[derive(Clone)]
pub struct Battery {
    #[pyo3(get)]
    cells: u32,
    #[pyo3(get)]
    capacity_ah: f64,
    #[pyo3(get)]
    resistance_ohm: f64,
    ocv_soc: Vec<f64>,
    ocv_cell_v: Vec<f64>,
    #[pyo3(get)]
    soc: f64,
    #[pyo3(get)]
    consumed_ah: f64,
    #[pyo3(get)]
    energy_wh: f64,
    #[pyo3(get)]
    current_a: f64,
    #[pyo3(get)]
    voltage_v: f64,
}

impl Battery {
    fn ocv(&self) -> f64 {
        self.cells as f64 * interp(self.soc, &self.ocv_soc, &self.ocv_cell_v)
    }

    /// Deliver power_w for dt_s: the current, the sagged voltage, the charge used.
    fn draw_w(&mut self, power_w: f64, dt_s: f64) {
        let (ocv, r) = (self.ocv(), self.resistance_ohm);
        let mut disc = ocv * ocv - 4.0 * r * power_w;
        if disc < 0.0 {
            disc = 0.0; // more than the pack can give (P > OCV^2 / 4R): it delivers its maximum
        }
        let i = (ocv - disc.sqrt()) / (2.0 * r);
        self.current_a = i;
        self.voltage_v = ocv - i * r;
        self.consumed_ah += i * dt_s / 3600.0;
        self.energy_wh += self.voltage_v * i * dt_s / 3600.0;
        self.soc = (self.soc - i * dt_s / 3600.0 / self.capacity_ah).max(0.0).min(1.0);
    }

    fn restart(&mut self, soc: f64) {
        self.soc = soc;
        self.consumed_ah = 0.0;
        self.energy_wh = 0.0;
        self.current_a = 0.0;
        self.voltage_v = self.ocv();
    }
}

#[pymethods]
impl Battery {
    #[new]
    #[pyo3(signature = (cells, capacity_ah, resistance_ohm, ocv_soc, ocv_cell_v, soc=1.0))]
    fn new(cells: u32, capacity_ah: f64, resistance_ohm: f64, ocv_soc: Vec<f64>, ocv_cell_v: Vec<f64>, soc: f64)
        -> PyResult<Self> {
        if cells == 0 || !(capacity_ah > 0.0) || !(resistance_ohm > 0.0) {
            return Err(PyValueError::new_err(format!(
                "battery: need cells > 0, capacity_ah > 0, resistance_ohm > 0 (got {cells}, {capacity_ah}, {resistance_ohm})")));
        }
        if ocv_soc.is_empty() || ocv_soc.len() != ocv_cell_v.len() || ocv_soc.windows(2).any(|w| !(w[0] < w[1])) {
            return Err(PyValueError::new_err(format!(
                "battery: the OCV table needs as many voltages as SOC points ({} and {}), SOC rising", ocv_soc.len(), ocv_cell_v.len())));
        }
        let mut b = Battery { cells, capacity_ah, resistance_ohm, ocv_soc, ocv_cell_v, soc, consumed_ah: 0.0,
                              energy_wh: 0.0, current_a: 0.0, voltage_v: 0.0 };
        b.restart(soc);
        Ok(b)
    }

    /// The pack's open-circuit voltage at its SOC, V.
    fn ocv_v(&self) -> f64 {
        self.ocv()
    }

    /// Deliver power_w (W) for dt_s (s).
    fn draw(&mut self, power_w: f64, dt_s: f64) {
        self.draw_w(power_w, dt_s)
    }

    /// A fresh pack at this SOC.
    fn reset(&mut self, soc: f64) {
        self.restart(soc)
    }
}

/// The branches' electrical power (docs/power.md has the derivations).
#[pyclass(module = "hil_core", from_py_object)]
#[derive(Clone)]
pub struct PowerModel {
    k_prop: f64,
    eta_prop: f64,
    gear: f64,
    kt: f64,
    ke: f64,
    r: f64,
    eta_gear: f64,
    no_load_a: f64,
    driver_idle_w: f64,
    servo_idle_w: f64,
    servo_eff: f64,
    #[pyo3(get)]
    avionics_w: f64,
}

fn field<T: Copy>(map: &HashMap<String, T>, what: &str, key: &str) -> PyResult<T> {
    map.get(key).copied().ok_or_else(|| PyValueError::new_err(format!("{what}: missing {key:?}")))
}

fn vector(map: &HashMap<String, Vec<f64>>, what: &str, key: &str, n: usize) -> PyResult<Vec<f64>> {
    match map.get(key) {
        Some(v) if v.len() == n => Ok(v.clone()),
        Some(v) => Err(PyValueError::new_err(format!("{what}: {key:?} needs {n} values, got {}", v.len()))),
        None => Err(PyValueError::new_err(format!("{what}: missing {key:?}"))),
    }
}

#[pymethods]
impl PowerModel {
    /// From named constants (sim_server/plant.py derives them from the vehicle file).
    #[new]
    fn new(constants: HashMap<String, f64>) -> PyResult<Self> {
        let f = |k: &str| field(&constants, "power model", k);
        Ok(PowerModel {
            k_prop: f("k_prop")?, eta_prop: f("eta_prop")?, gear: f("gear_ratio")?, kt: f("kt_nm_per_a")?,
            ke: f("ke_v_s_per_rad")?, r: f("resistance_ohm")?, eta_gear: f("gearbox_efficiency")?,
            no_load_a: f("no_load_current_a")?, driver_idle_w: f("driver_idle_w")?, servo_idle_w: f("servo_idle_w")?,
            servo_eff: f("servo_efficiency")?, avionics_w: f("avionics_w")?,
        })
    }

    /// Electrical power of one propeller branch at this static thrust (N), W.
    fn propeller_w(&self, thrust_n: f64) -> f64 {
        self.k_prop * thrust_n.max(0.0).powf(1.5) / self.eta_prop
    }

    /// Electrical power of one wheel motor at this joint torque (N m) and speed (rad/s), W;
    /// negative when braking returns power to the pack.
    fn wheel_w(&self, joint_torque_nm: f64, joint_speed_rad_s: f64) -> f64 {
        let w_motor = joint_speed_rad_s * self.gear;
        let driving = joint_torque_nm * joint_speed_rad_s >= 0.0;
        let tau_motor = joint_torque_nm / self.gear / (if driving { self.eta_gear } else { 1.0 / self.eta_gear });
        let i = tau_motor / self.kt;
        // the no-load current is friction the motor always overcomes, plus the driver's own draw
        i * i * self.r + self.ke * w_motor * i + self.ke * w_motor.abs() * self.no_load_a + self.driver_idle_w
    }

    /// Electrical power of one tilt servo at this torque (N m) and speed (rad/s), W.
    fn servo_w(&self, torque_nm: f64, speed_rad_s: f64) -> f64 {
        self.servo_idle_w + (torque_nm * speed_rad_s).abs() / self.servo_eff
    }
}

// ---------------------------------------------------------------- sensors

struct Sensors {
    acc_bias: [f64; 3],
    gyr_bias: [f64; 3],
    mag_bias: [f64; 3],
    baro_bias: f64,
    rng_bias: f64,
    enc_scale: [f64; 2],
    mag_world_nwu: [f64; 3],
    sea_level_hpa: f64,
    ground_alt_m: f64, // the world origin's altitude above sea level (the GPS's home)
    temperature_c: f64,
    range_min_m: f64,
    range_max_m: f64,
    counts_per_rad: f64,
    metres_per_count: f64,
    noise: Vec<f64>, // rows of NOISE_COLS, already scaled by each column's standard deviation
    row: usize,
}

fn arr<const N: usize>(v: Vec<f64>) -> [f64; N] {
    let mut a = [0.0; N];
    a.copy_from_slice(&v);
    a
}

// ---------------------------------------------------------------- the plant

/// Where the plant reads and writes in mjData (element indices into each array).
struct Index {
    ctrl_thrust: [usize; 2],
    ctrl_tilt: [usize; 2],
    ctrl_wheel: [usize; 2],
    act_thrust: [usize; 2],   // d->act: the lagged thrust
    force_wheel: [usize; 2],  // d->actuator_force of the wheel motors
    force_tilt: [usize; 2],
    qpos_wheel: [usize; 2],
    qvel_wheel: [usize; 2],
    qpos_tilt: [usize; 2],
    qvel_tilt: [usize; 2],
    xmat_chassis: usize,      // first of 9
    sensor_accel: usize,
    sensor_gyro: usize,
    sensor_range: usize,
}

/// Raw views of mjData's arrays; valid while Python holds the MjData (sim_server/plant.py does).
struct Arrays {
    qpos: *mut f64,
    qvel: *mut f64,
    act: *mut f64,
    ctrl: *mut f64,
    sensordata: *mut f64,
    xmat: *mut f64,
    actuator_force: *mut f64,
}

impl Arrays {
    #[inline]
    fn get(&self, p: *mut f64, i: usize) -> f64 {
        // SAFETY: indices are checked against each array's length at construction.
        unsafe { *p.add(i) }
    }
}

/// One DoubleBee's plant: actuate, step, sense, each one call a period.
#[pyclass(module = "hil_core")]
pub struct Plant {
    lib: Mujoco,
    model: *const c_void,
    data: *mut c_void,
    a: Arrays,
    ix: Index,
    substeps: u32,
    dt_s: f64,           // one control period, s
    gear: f64,           // wheel gearbox: joint torque = motor-side actuator force x gear
    thrust_max_n: f64,
    tilt_range_rad: f64,
    volt_max_v: f64,
    v_ref_v: f64,
    tilt_slew_rad: f64,  // the servo's rate limit over one control period
    tilt_rate_rad_s: f64,
    h_s: f64,            // one physics step, s: a SITL frame's substeps slew over n x h
    tilt_setpoint: [f64; 2],
    tilt_target: [f64; 2],  // what the servos are asked for, after faults: slewed to as physics steps
    thrust_scale: [f64; 2],
    servo_stuck: [bool; 2],
    held_tilt: [Option<f64>; 2],
    power: PowerModel,
    battery: Battery,
    soc_initial: f64,
    sensors: Sensors,
    refill: Py<PyAny>,
    last_power: Vec<f64>,
}

// SAFETY: the raw pointers are into one mjData that Python keeps alive beside the plant;
// PyO3's borrow flag gives each call exclusive use of the plant, and mjData is shared with
// Python exactly as the mujoco module shares it (its own mj_step also runs without the GIL).
unsafe impl Send for Plant {}
unsafe impl Sync for Plant {}

#[pymethods]
impl Plant {
    /// `arrays`: the C addresses of mjData's qpos, qvel, act, ctrl, sensordata, xmat and
    /// actuator_force, and `lengths` their element counts; `index`: where in them each quantity
    /// sits; `constants`: the actuator drivers' and sensors' numbers; `refill()`: the next
    /// block of sensor noise as bytes of float64 rows (accel 3, gyro 3, mag 3, baro, range).
    #[new]
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (lib_path, model_addr, data_addr, arrays, lengths, index, substeps, constants, vectors, power,
                        battery, refill))]
    fn new(lib_path: &str, model_addr: usize, data_addr: usize, arrays: HashMap<String, usize>,
           lengths: HashMap<String, usize>, index: HashMap<String, Vec<usize>>, substeps: u32,
           constants: HashMap<String, f64>, vectors: HashMap<String, Vec<f64>>, power: PowerModel, battery: Battery,
           refill: Py<PyAny>) -> PyResult<Self> {
        if model_addr == 0 || data_addr == 0 || substeps == 0 {
            return Err(PyValueError::new_err("plant: need live mjModel/mjData addresses and substeps > 0"));
        }
        let lib = Mujoco::open(lib_path).map_err(PyValueError::new_err)?;
        let addr = |k: &str| -> PyResult<*mut f64> {
            match arrays.get(k) {
                Some(&p) if p != 0 => Ok(p as *mut f64),
                _ => Err(PyValueError::new_err(format!("plant: no address for mjData.{k}"))),
            }
        };
        let a = Arrays { qpos: addr("qpos")?, qvel: addr("qvel")?, act: addr("act")?, ctrl: addr("ctrl")?,
                         sensordata: addr("sensordata")?, xmat: addr("xmat")?, actuator_force: addr("actuator_force")? };
        // every index checked against its array once, so the period reads without checks
        let pair = |k: &str, array: &str| -> PyResult<[usize; 2]> {
            let v = index.get(k).ok_or_else(|| PyValueError::new_err(format!("plant: missing index {k:?}")))?;
            let n = *lengths.get(array).ok_or_else(|| PyValueError::new_err(format!("plant: no length for mjData.{array}")))?;
            if v.len() != 2 || v.iter().any(|&i| i >= n) {
                return Err(PyValueError::new_err(format!("plant: index {k:?} = {v:?} is not two places in mjData.{array} (length {n})")));
            }
            Ok([v[0], v[1]])
        };
        let one = |k: &str, array: &str, width: usize| -> PyResult<usize> {
            let v = index.get(k).ok_or_else(|| PyValueError::new_err(format!("plant: missing index {k:?}")))?;
            let n = *lengths.get(array).ok_or_else(|| PyValueError::new_err(format!("plant: no length for mjData.{array}")))?;
            if v.len() != 1 || v[0] + width > n {
                return Err(PyValueError::new_err(format!("plant: index {k:?} = {v:?} does not fit mjData.{array} (length {n})")));
            }
            Ok(v[0])
        };
        let ix = Index {
            ctrl_thrust: pair("ctrl_thrust", "ctrl")?, ctrl_tilt: pair("ctrl_tilt", "ctrl")?,
            ctrl_wheel: pair("ctrl_wheel", "ctrl")?, act_thrust: pair("act_thrust", "act")?,
            force_wheel: pair("force_wheel", "actuator_force")?, force_tilt: pair("force_tilt", "actuator_force")?,
            qpos_wheel: pair("qpos_wheel", "qpos")?, qvel_wheel: pair("qvel_wheel", "qvel")?,
            qpos_tilt: pair("qpos_tilt", "qpos")?, qvel_tilt: pair("qvel_tilt", "qvel")?,
            xmat_chassis: one("xmat_chassis", "xmat", 9)?, sensor_accel: one("sensor_accel", "sensordata", 3)?,
            sensor_gyro: one("sensor_gyro", "sensordata", 3)?, sensor_range: one("sensor_range", "sensordata", 1)?,
        };
        if *lengths.get("qpos").unwrap_or(&0) < 7 || *lengths.get("qvel").unwrap_or(&0) < 6 {
            return Err(PyValueError::new_err("plant: the chassis needs a free joint first (qpos 7, qvel 6)"));
        }
        let c = |k: &str| field(&constants, "plant", k);
        let v = |k: &str, n: usize| vector(&vectors, "plant", k, n);
        let sensors = Sensors {
            acc_bias: arr(v("accel_bias", 3)?), gyr_bias: arr(v("gyro_bias", 3)?), mag_bias: arr(v("mag_bias", 3)?),
            baro_bias: c("baro_bias_hpa")?, rng_bias: c("range_bias_m")?, enc_scale: arr(v("encoder_scale", 2)?),
            mag_world_nwu: arr(v("mag_world_nwu_gauss", 3)?), sea_level_hpa: c("sea_level_hpa")?,
            ground_alt_m: c("ground_alt_m")?, temperature_c: c("temperature_c")?, range_min_m: c("range_min_m")?, range_max_m: c("range_max_m")?,
            counts_per_rad: c("encoder_counts_per_rad")?, metres_per_count: c("metres_per_count")?,
            noise: Vec::new(), row: 0,
        };
        let dt_s = c("control_period_s")?;
        let soc_initial = battery.soc;
        let mut p = Plant {
            lib, model: model_addr as *const c_void, data: data_addr as *mut c_void, a, ix, substeps, dt_s,
            gear: c("gear_ratio")?, thrust_max_n: c("thrust_max_n")?, tilt_range_rad: c("tilt_range_rad")?,
            volt_max_v: c("wheel_voltage_max_v")?, v_ref_v: c("thrust_reference_voltage_v")?,
            tilt_slew_rad: c("tilt_rate_max_rad_s")? * dt_s, tilt_rate_rad_s: c("tilt_rate_max_rad_s")?,
            h_s: dt_s / substeps as f64, tilt_setpoint: [0.0; 2], tilt_target: [0.0; 2], thrust_scale: [1.0; 2],
            servo_stuck: [false; 2], held_tilt: [None; 2], power, battery, soc_initial, sensors, refill,
            last_power: Vec::new(),
        };
        p.reset_power();
        Ok(p)
    }

    /// The libmujoco version this plant steps with (mj_version()).
    #[getter]
    fn mujoco_version(&self) -> i32 {
        self.lib.version
    }

    /// Sim time, s (d->time).
    #[getter]
    fn time_s(&self) -> f64 {
        let mut t = 0.0f64;
        // SAFETY: live model/data; mjSTATE_TIME writes one mjtNum.
        unsafe { (self.lib.mj_get_state)(self.model, self.data, &mut t, MJ_STATE_TIME) };
        t
    }

    /// Controls -> actuator set-points for the next control period, as the drivers do it:
    /// throttle 0..1 gives thrust T_max (u V / V_ref)^2 at the pack's voltage V; tilt -1..1 of
    /// the servo's range; wheel duty -1..1 of the driver's voltage (the pack, clamped to the
    /// motor's rating). Then the actuator faults. The servos slew to their angle as physics
    /// time passes (`step`), whatever the rate of these calls. Returns the command after the faults: thrust N x2, tilt rad x2, wheel V x2.
    fn actuate(&mut self, throttle: (f64, f64), tilt_units: (f64, f64), wheel_duty: (f64, f64)) -> [f64; 6] {
        let clamp = |v: f64, lo: f64, hi: f64| if v < lo { lo } else if v > hi { hi } else { v };
        let t = [clamp(throttle.0, 0.0, 1.0), clamp(throttle.1, 0.0, 1.0)];
        let s = [clamp(tilt_units.0, -1.0, 1.0), clamp(tilt_units.1, -1.0, 1.0)];
        let w = [clamp(wheel_duty.0, -1.0, 1.0), clamp(wheel_duty.1, -1.0, 1.0)];
        let battery_v = self.battery.voltage_v;
        let scale = (battery_v / self.v_ref_v).powi(2);
        let volt = self.volt_max_v.min(battery_v);
        let mut thrust = [self.thrust_max_n * scale * t[0] * t[0], self.thrust_max_n * scale * t[1] * t[1]];
        let mut tilt = [s[0] * self.tilt_range_rad, s[1] * self.tilt_range_rad];
        let wheel = [w[0] * volt, w[1] * volt];
        if !self.servo_stuck[0] && !self.servo_stuck[1] && self.thrust_scale == [1.0, 1.0] {
            self.held_tilt = [None, None];
        } else {
            for i in 0..2 {
                if self.servo_stuck[i] {
                    // stuck where its set-point was when the fault began
                    tilt[i] = *self.held_tilt[i].get_or_insert(self.tilt_setpoint[i]);
                } else {
                    self.held_tilt[i] = None;
                }
                thrust[i] *= self.thrust_scale[i];
            }
        }
        self.tilt_target = tilt;
        for i in 0..2 {
            // SAFETY: checked indices into live arrays
            unsafe {
                *self.a.ctrl.add(self.ix.ctrl_thrust[i]) = thrust[i];
                *self.a.ctrl.add(self.ix.ctrl_wheel[i]) = wheel[i];
            }
        }
        [thrust[0], thrust[1], tilt[0], tilt[1], wheel[0], wheel[1]]
    }

    /// One control period (or, given, `substeps` physics steps over `dt_s`, as a SITL frame
    /// asks): MuJoCo's substeps in one call, then the power model over it. Returns the power
    /// row (sim_server/power.py POWER_LAYOUT) stamped `time_s`.
    #[pyo3(signature = (time_s, substeps=None, dt_s=None))]
    fn step(&mut self, py: Python<'_>, time_s: f64, substeps: Option<u32>, dt_s: Option<f64>) -> Vec<f64> {
        let (m, d, step) = (self.model as usize, self.data as usize, self.lib.mj_step);
        let n = substeps.unwrap_or(self.substeps);
        // the servos' rate limit over the physics time this call steps, not per call: SITL
        // sends a frame per physics step, the bench one per control period
        let slew = if substeps.is_none() { self.tilt_slew_rad } else { self.tilt_rate_rad_s * n as f64 * self.h_s };
        for i in 0..2 {
            let sp = self.tilt_setpoint[i] + (self.tilt_target[i] - self.tilt_setpoint[i]).min(slew).max(-slew);
            self.tilt_setpoint[i] = sp;
            // SAFETY: a checked index into a live array
            unsafe { *self.a.ctrl.add(self.ix.ctrl_tilt[i]) = sp };
        }
        py.detach(move || {
            for _ in 0..n {
                // SAFETY: a live mjModel/mjData pair of this library's version (Python holds them).
                unsafe { step(m as *const c_void, d as *mut c_void) };
            }
        });
        self.power_over(time_s, dt_s.unwrap_or(self.dt_s))
    }

    /// The sensors now, with their biases and noise, in the wire's frames (body FRD, hPa,
    /// gauss): time_s, accel x3, gyro x3, mag x3, abs pressure, pressure altitude, temperature,
    /// range (NaN: no ground within range), wheel distance x2 (hil/recorder.py's Sensors).
    fn sense(&mut self, py: Python<'_>, time_us: i64) -> PyResult<[f64; 16]> {
        if (self.sensors.row + 1) * NOISE_COLS > self.sensors.noise.len() {
            let block = self.refill.bind(py).call0()?;
            let block = block.cast::<PyBytes>()
                .map_err(|_| PyTypeError::new_err("plant: refill() must return bytes of float64 noise rows"))?;
            let bytes = block.as_bytes();
            if bytes.is_empty() || bytes.len() % (8 * NOISE_COLS) != 0 {
                return Err(PyValueError::new_err(format!(
                    "plant: refill() gave {} bytes, not whole rows of {NOISE_COLS} float64", bytes.len())));
            }
            self.sensors.noise = bytes.chunks_exact(8).map(|b| f64::from_ne_bytes(b.try_into().unwrap())).collect();
            self.sensors.row = 0;
        }
        let (a, ix, s) = (&self.a, &self.ix, &self.sensors);
        let nz = &s.noise[s.row * NOISE_COLS..(s.row + 1) * NOISE_COLS];
        let sd = |i: usize| a.get(a.sensordata, i);
        let (ac, gy) = (ix.sensor_accel, ix.sensor_gyro);
        let (ab, gb, mb) = (&s.acc_bias, &s.gyr_bias, &s.mag_bias);
        // FLU -> FRD: (x, -y, -z)
        let accel = [sd(ac) + ab[0] + nz[0], -sd(ac + 1) + ab[1] + nz[1], -sd(ac + 2) + ab[2] + nz[2]];
        let gyro = [sd(gy) + gb[0] + nz[3], -sd(gy + 1) + gb[1] + nz[4], -sd(gy + 2) + gb[2] + nz[5]];
        let r = |k: usize| a.get(a.xmat, ix.xmat_chassis + k); // body FLU -> world NWU, row major
        let [fx, fy, fz] = s.mag_world_nwu;
        let mag_flu = [r(0) * fx + r(3) * fy + r(6) * fz, r(1) * fx + r(4) * fy + r(7) * fz,
                       r(2) * fx + r(5) * fy + r(8) * fz];
        let mag = [mag_flu[0] + mb[0] + nz[6], -mag_flu[1] + mb[1] + nz[7], -mag_flu[2] + mb[2] + nz[8]];
        let alt_m = s.ground_alt_m + a.get(a.qpos, 2); // above sea level, as the GPS has it
        let pressure = s.sea_level_hpa * (1.0 - 2.25577e-5 * alt_m).powf(5.25588) + s.baro_bias + nz[9];
        let pressure_alt = 44330.77 * (1.0 - (pressure / s.sea_level_hpa).powf(0.190263));
        let raw = sd(ix.sensor_range);
        let mut range_m = f64::NAN;
        if raw >= 0.0 {
            let reading = raw + s.rng_bias + nz[10];
            if s.range_min_m <= reading && reading <= s.range_max_m {
                range_m = reading;
            }
        }
        let (wl, wr) = (a.get(a.qpos, ix.qpos_wheel[0]), a.get(a.qpos, ix.qpos_wheel[1]));
        let (cpr, mpc) = (s.counts_per_rad, s.metres_per_count);
        let wheel = [(wl * s.enc_scale[0] * cpr).floor() * mpc, (wr * s.enc_scale[1] * cpr).floor() * mpc];
        let out = [time_us as f64 * 1e-6, accel[0], accel[1], accel[2], gyro[0], gyro[1], gyro[2], mag[0], mag[1],
                   mag[2], pressure, pressure_alt, s.temperature_c, range_m, wheel[0], wheel[1]];
        self.sensors.row += 1;
        Ok(out)
    }

    /// The true state as flat floats (sim_server/physics.py GROUND_TRUTH_LAYOUT).
    fn ground_truth(&self) -> Vec<f64> {
        let (a, ix) = (&self.a, &self.ix);
        let q = |i: usize| a.get(a.qpos, i);
        let v = |i: usize| a.get(a.qvel, i);
        let r = |k: usize| a.get(a.xmat, ix.xmat_chassis + k);
        let mut out = Vec::with_capacity(28);
        out.push(self.time_s());
        out.extend((0..7).map(q));
        out.extend((0..6).map(v));
        out.push((-r(6)).atan2(r(8))); // pitch, the paper's sign (docs/frames.md)
        out.extend([q(ix.qpos_wheel[0]), q(ix.qpos_wheel[1]), v(ix.qvel_wheel[0]), v(ix.qvel_wheel[1]),
                    q(ix.qpos_tilt[0]), q(ix.qpos_tilt[1]), a.get(a.act, ix.act_thrust[0]),
                    a.get(a.act, ix.act_thrust[1]), a.get(a.actuator_force, ix.force_wheel[0]) * self.gear,
                    a.get(a.actuator_force, ix.force_wheel[1]) * self.gear]);
        out
    }

    /// The servos' rate-limited set-points as the last `step` applied them, rad.
    #[getter]
    fn tilt_setpoint_rad(&self) -> (f64, f64) {
        (self.tilt_setpoint[0], self.tilt_setpoint[1])
    }

    /// Actuator faults: each propeller's thrust times a factor; a tilt servo stuck at its
    /// set-point from the next period on.
    fn set_actuator_faults(&mut self, thrust_scale: (f64, f64), servo_stuck: (bool, bool)) {
        self.thrust_scale = [thrust_scale.0, thrust_scale.1];
        self.servo_stuck = [servo_stuck.0, servo_stuck.1];
    }

    #[getter]
    fn actuator_faults(&self) -> ((f64, f64), (bool, bool)) {
        ((self.thrust_scale[0], self.thrust_scale[1]), (self.servo_stuck[0], self.servo_stuck[1]))
    }

    /// After mj_resetData: the servos' set-points back to zero.
    fn reset_actuators(&mut self) {
        self.tilt_setpoint = [0.0; 2];
        self.tilt_target = [0.0; 2];
        self.held_tilt = [None; 2];
    }

    /// A fresh pack at the vehicle file's initial SOC.
    fn reset_power(&mut self) {
        self.battery.restart(self.soc_initial);
        let b = &self.battery;
        self.last_power = vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, b.voltage_v, 0.0, b.soc, 0.0, 0.0];
    }

    /// The last power row (POWER_LAYOUT), or the fresh pack's before the first step.
    #[getter]
    fn power_row(&self) -> Vec<f64> {
        self.last_power.clone()
    }

    /// The pack as it is now (a copy).
    #[getter]
    fn battery(&self) -> Battery {
        self.battery.clone()
    }

    /// The pack's voltage now, V.
    #[getter]
    fn voltage_v(&self) -> f64 {
        self.battery.voltage_v
    }
}

impl Plant {
    fn power_over(&mut self, time_s: f64, dt_s: f64) -> Vec<f64> {
        let (a, ix, pm) = (&self.a, &self.ix, &self.power);
        let act = |i: usize| a.get(a.act, i);
        let force = |i: usize| a.get(a.actuator_force, i);
        let v = |i: usize| a.get(a.qvel, i);
        let prop = [pm.propeller_w(act(ix.act_thrust[0])), pm.propeller_w(act(ix.act_thrust[1]))];
        let wheel = [pm.wheel_w(force(ix.force_wheel[0]) * self.gear, v(ix.qvel_wheel[0])),
                     pm.wheel_w(force(ix.force_wheel[1]) * self.gear, v(ix.qvel_wheel[1]))];
        let servo = [pm.servo_w(force(ix.force_tilt[0]), v(ix.qvel_tilt[0])),
                     pm.servo_w(force(ix.force_tilt[1]), v(ix.qvel_tilt[1]))];
        let avionics = pm.avionics_w;
        let total = (prop[0] + prop[1]) + (wheel[0] + wheel[1]) + (servo[0] + servo[1]) + avionics;
        let b = &mut self.battery;
        b.draw_w(total, dt_s);
        self.last_power = vec![time_s, prop[0], prop[1], wheel[0], wheel[1], servo[0], servo[1], avionics, total,
                               b.voltage_v, b.current_a, b.soc, b.consumed_ah * 1000.0, b.energy_wh];
        self.last_power.clone()
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Battery>()?;
    m.add_class::<PowerModel>()?;
    m.add_class::<Plant>()?;
    Ok(())
}
