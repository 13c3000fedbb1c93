//! ArduPilot SITL's JSON backend reply, natively: SITL asks for one after every physics step
//! (1200 a second), and building it in Python (a dict, json.dumps) cost more than the step.
//!
//! The reply is the state after the step in ArduPilot's frames (body FRD, world NED), framed by
//! "\n" before and after as libraries/SITL/examples/JSON/readme.md asks. hil/sitl_json.py is the
//! Python face and says which fields mean what; tests/test_sitl_json.py reads every reply back
//! with Python's json module.
use std::collections::HashMap;
use std::fmt::Write;

use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyBytes;

/// Where each quantity sits in the plant's sensor row and ground-truth vector.
#[pyclass(module = "hil_core")]
pub struct SitlReply {
    accel: usize,
    gyro: usize,
    range: usize,
    position: usize,
    quat: usize,
    velocity: usize,
    time: usize,
    range_none_m: f64,
}

#[pymethods]
impl SitlReply {
    /// `sensor_index`: accel, gyro, range in the sensor row; `truth_index`: time_s,
    /// position_m, quat_wxyz, velocity_m_s in the ground-truth vector; `range_none_m`: what
    /// rng_1 says when the laser sees no floor (out of its range).
    #[new]
    fn new(sensor_index: HashMap<String, usize>, truth_index: HashMap<String, usize>, range_none_m: f64) -> PyResult<Self> {
        let get = |m: &HashMap<String, usize>, k: &str| {
            m.get(k).copied().ok_or_else(|| PyValueError::new_err(format!("sitl reply: no index for {k:?}")))
        };
        Ok(SitlReply {
            accel: get(&sensor_index, "accel_frd_m_s2")?, gyro: get(&sensor_index, "gyro_frd_rad_s")?,
            range: get(&sensor_index, "range_m")?, position: get(&truth_index, "position_m")?,
            quat: get(&truth_index, "quat_wxyz")?, velocity: get(&truth_index, "velocity_m_s")?,
            time: get(&truth_index, "time_s")?, range_none_m,
        })
    }

    /// The JSON reply for the sensor row `s` (body FRD already) and the truth `gt` (world NWU,
    /// body FLU: y and z flip to NED and FRD), with the pack's voltage and current.
    fn encode<'py>(&self, py: Python<'py>, s: Vec<f64>, gt: Vec<f64>, voltage_v: f64,
                   current_a: f64) -> PyResult<Bound<'py, PyBytes>> {
        let need_s = self.accel.max(self.gyro + 2).max(self.range).max(self.accel + 2);
        let need_gt = (self.position + 2).max(self.quat + 3).max(self.velocity + 2).max(self.time);
        if s.len() <= need_s || gt.len() <= need_gt {
            return Err(PyValueError::new_err(format!(
                "sitl reply: sensor row of {} and truth of {} values are too short", s.len(), gt.len())));
        }
        let (p, q, v) = (self.position, self.quat, self.velocity);
        let rng = if s[self.range].is_nan() { self.range_none_m } else { s[self.range] };
        let mut out = String::with_capacity(400);
        // f64's Display is the shortest text that reads back to the same double, as Python's repr
        let _ = write!(
            out,
            "\n{{\"timestamp\":{},\"imu\":{{\"gyro\":[{},{},{}],\"accel_body\":[{},{},{}]}},\
             \"position\":[{},{},{}],\"velocity\":[{},{},{}],\"quaternion\":[{},{},{},{}],\"rng_1\":{},\
             \"battery\":{{\"voltage\":{},\"current\":{}}}}}\n",
            gt[self.time], s[self.gyro], s[self.gyro + 1], s[self.gyro + 2], s[self.accel], s[self.accel + 1],
            s[self.accel + 2], gt[p], -gt[p + 1], -gt[p + 2], gt[v], -gt[v + 1], -gt[v + 2], gt[q], gt[q + 1],
            -gt[q + 2], -gt[q + 3], rng, voltage_v, current_a);
        Ok(PyBytes::new(py, out.as_bytes()))
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<SitlReply>()
}
