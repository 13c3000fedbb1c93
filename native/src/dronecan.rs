//! DroneCAN (UAVCAN v0): the hot transfers of the period, encoded and reassembled natively.
//!
//! Frames carry a 29-bit id (priority, data type, service flag, node ids) and a tail byte
//! (start, end, toggle, transfer id). A transfer longer than 7 bytes is split into frames and
//! led by a CRC-16-CCITT seeded with the data type's signature CRC. Payloads are DSDL bit
//! streams: each field's little-endian bytes written most significant bit first, the last
//! byte holding the field's high bits; a last dynamic array of 8-bit-or-wider items has no
//! length prefix (tail array optimisation).
//!
//! The `dronecan` package is the reference: tests/test_native_dronecan.py checks this codec
//! against it frame for frame. Types other than the five hot ones are framed here and their
//! payload bytes handed to Python, which decodes them with `dronecan` (GetNodeInfo).
use std::collections::HashMap;

use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList};

pub const DTID_NODE_STATUS: u16 = 341;
pub const DTID_ARRAY_COMMAND: u16 = 1010;
pub const DTID_ACTUATOR_STATUS: u16 = 1011;
pub const DTID_RAW_COMMAND: u16 = 1030;
pub const DTID_ESC_STATUS: u16 = 1034;

/// The data type signature CRCs (dronecan's `base_crc`), checked against dronecan in tests.
const BASE_CRC_NODE_STATUS: u16 = 0xbe5f;
const BASE_CRC_ARRAY_COMMAND: u16 = 0x5e37;
const BASE_CRC_ACTUATOR_STATUS: u16 = 0x9a63;
const BASE_CRC_RAW_COMMAND: u16 = 0xe4b8;
const BASE_CRC_ESC_STATUS: u16 = 0x1591;

const MAX_FRAMES: usize = 64; // a transfer longer than this is a runaway: dropped

/// CRC-16-CCITT (poly 0x1021, no reflection, no final xor), as DroneCAN's transfer CRC.
pub fn crc16(data: &[u8], initial: u16) -> u16 {
    let mut crc = initial;
    for &b in data {
        crc ^= (b as u16) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 { (crc << 1) ^ 0x1021 } else { crc << 1 };
        }
    }
    crc
}

// --- float16, as libuavcan converts (round half up on the magnitude, saturating) -----------
pub fn f16_from_f32(x: f32) -> u16 {
    const F32_INF: u32 = 255 << 23;
    const F16_INF: u32 = 31 << 23;
    const ROUND_MASK: u32 = !0xFFF;
    let magic = f32::from_bits(15 << 23);
    let mut u = x.to_bits();
    let sign = u & 0x8000_0000;
    u ^= sign;
    let out = if u >= F32_INF {
        if u > F32_INF { 0x7FFF } else { 0x7C00 }
    } else {
        u &= ROUND_MASK;
        u = (f32::from_bits(u) * magic).to_bits();
        u = u.wrapping_sub(ROUND_MASK);
        if u > F16_INF {
            u = F16_INF;
        }
        (u >> 13) & 0xFFFF
    };
    (out | (sign >> 16)) as u16
}

pub fn f32_from_f16(h: u16) -> f32 {
    let magic = f32::from_bits((254 - 15) << 23);
    let was_inf_nan = f32::from_bits((127 + 16) << 23);
    let mut o = f32::from_bits(((h & 0x7FFF) as u32) << 13) * magic;
    if o >= was_inf_nan {
        o = f32::from_bits(o.to_bits() | (255 << 23));
    }
    f32::from_bits(o.to_bits() | (((h & 0x8000) as u32) << 16))
}

/// A float16 field: saturated to the float16 range first (DSDL's default cast), NaN kept.
fn f16_saturated(v: f64) -> u16 {
    let v = if v > 65504.0 { 65504.0 } else if v < -65504.0 { -65504.0 } else { v };
    f16_from_f32(v as f32)
}

fn sat_unsigned(v: i64, bits: u32) -> u64 {
    v.clamp(0, ((1u64 << bits) - 1) as i64) as u64
}

fn sat_signed(v: i64, bits: u32) -> u64 {
    let lo = -(1i64 << (bits - 1));
    let hi = (1i64 << (bits - 1)) - 1;
    (v.clamp(lo, hi) as u64) & ((1u64 << bits) - 1)
}

// --- DSDL bit streams -----------------------------------------------------------------------
#[derive(Default)]
pub struct BitWriter {
    buf: Vec<u8>,
    bits: usize,
}

impl BitWriter {
    pub fn put(&mut self, value: u64, bits: u32) {
        let mut left = bits;
        let mut v = value;
        while left > 0 {
            let n = left.min(8);
            let chunk = (v & ((1u64 << n) - 1)) as u8;
            for i in (0..n).rev() {
                if self.bits % 8 == 0 {
                    self.buf.push(0);
                }
                if (chunk >> i) & 1 != 0 {
                    let last = self.buf.len() - 1;
                    self.buf[last] |= 0x80 >> (self.bits % 8);
                }
                self.bits += 1;
            }
            v >>= 8;
            left -= n;
        }
    }

    pub fn into_bytes(self) -> Vec<u8> {
        self.buf
    }
}

pub struct BitReader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> BitReader<'a> {
    pub fn new(data: &'a [u8]) -> Self {
        BitReader { data, pos: 0 }
    }

    pub fn left(&self) -> usize {
        self.data.len() * 8 - self.pos
    }

    pub fn get(&mut self, bits: u32) -> Result<u64, String> {
        if self.left() < bits as usize {
            return Err(format!("not enough bits: need {} but got {}", bits, self.left()));
        }
        let mut value = 0u64;
        let mut shift = 0;
        let mut left = bits;
        while left > 0 {
            let n = left.min(8);
            let mut chunk = 0u64;
            for _ in 0..n {
                let bit = (self.data[self.pos / 8] >> (7 - self.pos % 8)) & 1;
                chunk = (chunk << 1) | bit as u64;
                self.pos += 1;
            }
            value |= chunk << shift;
            shift += 8;
            left -= n;
        }
        Ok(value)
    }

    pub fn get_signed(&mut self, bits: u32) -> Result<i64, String> {
        let v = self.get(bits)?;
        Ok(if v >= 1u64 << (bits - 1) { v as i64 - (1i64 << bits) } else { v as i64 })
    }

    pub fn get_f16(&mut self) -> Result<f64, String> {
        Ok(f32_from_f16(self.get(16)? as u16) as f64)
    }
}

// --- the hot payloads, as Python sees them ---------------------------------------------------
/// uavcan.protocol.NodeStatus (341).
#[pyclass(module = "hil_core", get_all, set_all, from_py_object)]
#[derive(Clone, Debug, Default)]
pub struct NodeStatus {
    pub uptime_sec: u32,
    pub health: u8,
    pub mode: u8,
    pub sub_mode: u8,
    pub vendor_specific_status_code: u16,
}

#[pymethods]
impl NodeStatus {
    #[classattr]
    const HEALTH_OK: u8 = 0;
    #[classattr]
    const HEALTH_WARNING: u8 = 1;
    #[classattr]
    const HEALTH_ERROR: u8 = 2;
    #[classattr]
    const HEALTH_CRITICAL: u8 = 3;

    #[new]
    #[pyo3(signature = (uptime_sec=0, health=0, mode=0, sub_mode=0, vendor_specific_status_code=0))]
    fn new(uptime_sec: u32, health: u8, mode: u8, sub_mode: u8, vendor_specific_status_code: u16) -> Self {
        NodeStatus { uptime_sec, health, mode, sub_mode, vendor_specific_status_code }
    }

    fn __repr__(&self) -> String {
        format!("{:?}", self)
    }
}

/// uavcan.equipment.actuator.Command, one item of ArrayCommand.
#[pyclass(module = "hil_core", get_all, set_all, from_py_object)]
#[derive(Clone, Debug, Default)]
pub struct ActuatorCommand {
    pub actuator_id: u8,
    pub command_type: u8,
    pub command_value: f64,
}

#[pymethods]
impl ActuatorCommand {
    #[classattr]
    const COMMAND_TYPE_UNITLESS: u8 = 0;
    #[classattr]
    const COMMAND_TYPE_POSITION: u8 = 1;

    #[new]
    #[pyo3(signature = (actuator_id=0, command_type=0, command_value=0.0))]
    fn new(actuator_id: u8, command_type: u8, command_value: f64) -> Self {
        ActuatorCommand { actuator_id, command_type, command_value }
    }

    fn __repr__(&self) -> String {
        format!("{:?}", self)
    }
}

/// uavcan.equipment.actuator.ArrayCommand (1010): up to 15 commands.
#[pyclass(module = "hil_core", get_all, set_all, from_py_object)]
#[derive(Clone, Debug, Default)]
pub struct ArrayCommand {
    pub commands: Vec<ActuatorCommand>,
}

#[pymethods]
impl ArrayCommand {
    #[new]
    #[pyo3(signature = (commands=Vec::new()))]
    fn new(commands: Vec<ActuatorCommand>) -> Self {
        ArrayCommand { commands }
    }

    fn __repr__(&self) -> String {
        format!("{:?}", self)
    }
}

/// uavcan.equipment.esc.RawCommand (1030): int14 per ESC, -8192..8191.
#[pyclass(module = "hil_core", get_all, set_all, from_py_object)]
#[derive(Clone, Debug, Default)]
pub struct RawCommand {
    pub cmd: Vec<i64>,
}

#[pymethods]
impl RawCommand {
    #[new]
    #[pyo3(signature = (cmd=Vec::new()))]
    fn new(cmd: Vec<i64>) -> Self {
        RawCommand { cmd }
    }

    fn __repr__(&self) -> String {
        format!("{:?}", self)
    }
}

/// uavcan.equipment.actuator.Status (1011).
#[pyclass(module = "hil_core", get_all, set_all, from_py_object)]
#[derive(Clone, Debug, Default)]
pub struct ActuatorStatus {
    pub actuator_id: u8,
    pub position: f64,
    pub force: f64,
    pub speed: f64,
    pub power_rating_pct: i64,
}

#[pymethods]
impl ActuatorStatus {
    #[new]
    #[pyo3(signature = (actuator_id=0, position=0.0, force=0.0, speed=0.0, power_rating_pct=0))]
    fn new(actuator_id: u8, position: f64, force: f64, speed: f64, power_rating_pct: i64) -> Self {
        ActuatorStatus { actuator_id, position, force, speed, power_rating_pct }
    }

    fn __repr__(&self) -> String {
        format!("{:?}", self)
    }
}

/// uavcan.equipment.esc.Status (1034).
#[pyclass(module = "hil_core", get_all, set_all, from_py_object)]
#[derive(Clone, Debug, Default)]
pub struct EscStatus {
    pub error_count: i64,
    pub voltage: f64,
    pub current: f64,
    pub temperature: f64,
    pub rpm: i64,
    pub power_rating_pct: i64,
    pub esc_index: i64,
}

#[pymethods]
impl EscStatus {
    #[new]
    #[pyo3(signature = (error_count=0, voltage=0.0, current=0.0, temperature=0.0, rpm=0, power_rating_pct=0, esc_index=0))]
    fn new(error_count: i64, voltage: f64, current: f64, temperature: f64, rpm: i64, power_rating_pct: i64,
           esc_index: i64) -> Self {
        EscStatus { error_count, voltage, current, temperature, rpm, power_rating_pct, esc_index }
    }

    fn __repr__(&self) -> String {
        format!("{:?}", self)
    }
}

/// A payload as a data type id and its DSDL bytes.
pub enum Hot {
    NodeStatus(NodeStatus),
    ArrayCommand(ArrayCommand),
    RawCommand(RawCommand),
    ActuatorStatus(ActuatorStatus),
    EscStatus(EscStatus),
}

impl Hot {
    pub fn dtid(&self) -> u16 {
        match self {
            Hot::NodeStatus(_) => DTID_NODE_STATUS,
            Hot::ArrayCommand(_) => DTID_ARRAY_COMMAND,
            Hot::RawCommand(_) => DTID_RAW_COMMAND,
            Hot::ActuatorStatus(_) => DTID_ACTUATOR_STATUS,
            Hot::EscStatus(_) => DTID_ESC_STATUS,
        }
    }

    pub fn pack(&self) -> Vec<u8> {
        let mut w = BitWriter::default();
        match self {
            Hot::NodeStatus(s) => {
                w.put(s.uptime_sec as u64, 32);
                w.put(sat_unsigned(s.health as i64, 2), 2);
                w.put(sat_unsigned(s.mode as i64, 3), 3);
                w.put(sat_unsigned(s.sub_mode as i64, 3), 3);
                w.put(s.vendor_specific_status_code as u64, 16);
            }
            Hot::ArrayCommand(a) => {
                for c in a.commands.iter().take(15) {
                    w.put(c.actuator_id as u64, 8);
                    w.put(c.command_type as u64, 8);
                    w.put(f16_saturated(c.command_value) as u64, 16);
                }
            }
            Hot::RawCommand(r) => {
                for &v in r.cmd.iter().take(20) {
                    w.put(sat_signed(v, 14), 14);
                }
            }
            Hot::ActuatorStatus(s) => {
                w.put(s.actuator_id as u64, 8);
                w.put(f16_saturated(s.position) as u64, 16);
                w.put(f16_saturated(s.force) as u64, 16);
                w.put(f16_saturated(s.speed) as u64, 16);
                w.put(0, 1);
                w.put(sat_unsigned(s.power_rating_pct, 7), 7);
            }
            Hot::EscStatus(s) => {
                w.put(sat_unsigned(s.error_count, 32), 32);
                w.put(f16_saturated(s.voltage) as u64, 16);
                w.put(f16_saturated(s.current) as u64, 16);
                w.put(f16_saturated(s.temperature) as u64, 16);
                w.put(sat_signed(s.rpm, 18), 18);
                w.put(sat_unsigned(s.power_rating_pct, 7), 7);
                w.put(sat_unsigned(s.esc_index, 5), 5);
            }
        }
        w.into_bytes()
    }

    pub fn unpack(dtid: u16, data: &[u8]) -> Option<Result<Hot, String>> {
        let mut r = BitReader::new(data);
        let out = match dtid {
            DTID_NODE_STATUS => (|| {
                Ok(Hot::NodeStatus(NodeStatus {
                    uptime_sec: r.get(32)? as u32,
                    health: r.get(2)? as u8,
                    mode: r.get(3)? as u8,
                    sub_mode: r.get(3)? as u8,
                    vendor_specific_status_code: r.get(16)? as u16,
                }))
            })(),
            DTID_ARRAY_COMMAND => (|| {
                let mut commands = Vec::new();
                while r.left() >= 8 {
                    commands.push(ActuatorCommand {
                        actuator_id: r.get(8)? as u8,
                        command_type: r.get(8)? as u8,
                        command_value: r.get_f16()?,
                    });
                }
                Ok(Hot::ArrayCommand(ArrayCommand { commands }))
            })(),
            DTID_RAW_COMMAND => (|| {
                let mut cmd = Vec::new();
                while r.left() >= 8 {
                    cmd.push(r.get_signed(14)?);
                }
                Ok(Hot::RawCommand(RawCommand { cmd }))
            })(),
            DTID_ACTUATOR_STATUS => (|| {
                let actuator_id = r.get(8)? as u8;
                let position = r.get_f16()?;
                let force = r.get_f16()?;
                let speed = r.get_f16()?;
                r.get(1)?;
                Ok(Hot::ActuatorStatus(ActuatorStatus { actuator_id, position, force, speed,
                                                        power_rating_pct: r.get(7)? as i64 }))
            })(),
            DTID_ESC_STATUS => (|| {
                Ok(Hot::EscStatus(EscStatus {
                    error_count: r.get(32)? as i64,
                    voltage: r.get_f16()?,
                    current: r.get_f16()?,
                    temperature: r.get_f16()?,
                    rpm: r.get_signed(18)?,
                    power_rating_pct: r.get(7)? as i64,
                    esc_index: r.get(5)? as i64,
                }))
            })(),
            _ => return None,
        };
        Some(out)
    }

    fn from_py(obj: &Bound<'_, PyAny>) -> PyResult<Hot> {
        if let Ok(v) = obj.extract::<NodeStatus>() {
            return Ok(Hot::NodeStatus(v));
        }
        if let Ok(v) = obj.extract::<ArrayCommand>() {
            return Ok(Hot::ArrayCommand(v));
        }
        if let Ok(v) = obj.extract::<RawCommand>() {
            return Ok(Hot::RawCommand(v));
        }
        if let Ok(v) = obj.extract::<ActuatorStatus>() {
            return Ok(Hot::ActuatorStatus(v));
        }
        if let Ok(v) = obj.extract::<EscStatus>() {
            return Ok(Hot::EscStatus(v));
        }
        Err(PyValueError::new_err(format!(
            "DroneCAN: cannot encode {}; native types are NodeStatus, ArrayCommand, RawCommand, ActuatorStatus, \
             EscStatus (others: encode_raw with dronecan's DSDL bytes)",
            obj.get_type().name()?
        )))
    }

    fn into_py(self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        Ok(match self {
            Hot::NodeStatus(v) => Py::new(py, v)?.into_any(),
            Hot::ArrayCommand(v) => Py::new(py, v)?.into_any(),
            Hot::RawCommand(v) => Py::new(py, v)?.into_any(),
            Hot::ActuatorStatus(v) => Py::new(py, v)?.into_any(),
            Hot::EscStatus(v) => Py::new(py, v)?.into_any(),
        })
    }
}

pub(crate) fn hot_base_crc(dtid: u16) -> Option<u16> {
    Some(match dtid {
        DTID_NODE_STATUS => BASE_CRC_NODE_STATUS,
        DTID_ARRAY_COMMAND => BASE_CRC_ARRAY_COMMAND,
        DTID_ACTUATOR_STATUS => BASE_CRC_ACTUATOR_STATUS,
        DTID_RAW_COMMAND => BASE_CRC_RAW_COMMAND,
        DTID_ESC_STATUS => BASE_CRC_ESC_STATUS,
        _ => return None,
    })
}

// --- transfers <-> frames --------------------------------------------------------------------
/// The 29-bit id and frames of one transfer (classic CAN: 7 data bytes and a tail byte a frame).
pub fn transfer_frames(can_id: u32, transfer_id: u8, base_crc: u16, payload: &[u8]) -> Vec<(u32, Vec<u8>)> {
    let mut rest: Vec<u8> = Vec::with_capacity(payload.len() + 2);
    if payload.len() > 7 {
        let crc = crc16(payload, base_crc);
        rest.push((crc & 0xFF) as u8);
        rest.push((crc >> 8) as u8);
    }
    rest.extend_from_slice(payload);
    let mut out = Vec::with_capacity(rest.len() / 7 + 1);
    let mut toggle = 0u8;
    let mut i = 0;
    loop {
        let end = (i + 7).min(rest.len());
        let mut data = rest[i..end].to_vec();
        let tail = (if i == 0 { 0x80 } else { 0 }) | (if end == rest.len() { 0x40 } else { 0 }) | toggle
            | (transfer_id & 0x1F);
        data.push(tail);
        out.push((can_id, data));
        toggle ^= 0x20;
        i = end;
        if i >= rest.len() {
            break;
        }
    }
    out
}

pub fn message_can_id(priority: u8, dtid: u16, source: u8) -> u32 {
    ((priority as u32 & 0x1F) << 24) | ((dtid as u32) << 8) | (source as u32 & 0x7F)
}

pub fn service_can_id(priority: u8, dtid: u16, request: bool, dest: u8, source: u8) -> u32 {
    ((priority as u32 & 0x1F) << 24) | ((dtid as u32 & 0xFF) << 16) | ((request as u32) << 15)
        | ((dest as u32 & 0x7F) << 8) | 0x80 | (source as u32 & 0x7F)
}

/// One transfer complete: who sent it, what it is, and its payload bytes (CRC removed).
pub struct Transfer {
    pub can_id: u32,
    pub transfer_id: u8,
    pub frames: usize,
    pub payload: Vec<u8>,
}

impl Transfer {
    pub fn service(&self) -> bool {
        self.can_id & 0x80 != 0
    }
    pub fn source(&self) -> u8 {
        (self.can_id & 0x7F) as u8
    }
    pub fn dtid(&self) -> u16 {
        if self.service() { ((self.can_id >> 16) & 0xFF) as u16 } else { ((self.can_id >> 8) & 0xFFFF) as u16 }
    }
}

/// Reassembly of transfers from any number of senders, with dronecan's checks.
#[derive(Default)]
pub struct Reassembler {
    partial: HashMap<(u32, u8), Vec<Vec<u8>>>,
}

impl Reassembler {
    /// Add one frame's data. Ok(Some) completes a transfer; Err names what was wrong.
    /// `base_crc(dtid, service)` gives the signature CRC of a known type, None for unknown.
    pub fn feed(&mut self, can_id: u32, data: &[u8], base_crc: impl Fn(u16, bool) -> Option<u16>)
                -> Result<Option<Transfer>, String> {
        let tail = *data.last().ok_or_else(|| format!("frame {can_id:x}: not a DroneCAN frame"))?;
        let key = (can_id, tail & 0x1F);
        if tail & 0x80 != 0 {
            self.partial.insert(key, vec![data.to_vec()]);
        } else if let Some(frames) = self.partial.get_mut(&key) {
            frames.push(data.to_vec());
        } else {
            return Err(format!("frame {can_id:x}: continuation without a start"));
        }
        if tail & 0x40 == 0 {
            if self.partial[&key].len() > MAX_FRAMES {
                self.partial.remove(&key);
                return Err(format!("frame {can_id:x}: transfer too long"));
            }
            return Ok(None);
        }
        let frames = self.partial.remove(&key).unwrap_or_default();
        let n = frames.len();
        let mut toggle = 0u8;
        let tid = frames[0][frames[0].len() - 1] & 0x1F;
        let mut payload = Vec::with_capacity(n * 7);
        for (i, f) in frames.iter().enumerate() {
            let t = f[f.len() - 1];
            let why = if t & 0x1F != tid {
                Some(format!("Transfer ID {} incorrect, expected {}", t & 0x1F, tid))
            } else if i == 0 && t & 0x80 == 0 {
                Some("Start of transmission not set on frame 0".to_string())
            } else if i > 0 && t & 0x80 != 0 {
                Some(format!("Start of transmission set unexpectedly on frame {i}"))
            } else if i == n - 1 && t & 0x40 == 0 {
                Some("End of transmission not set on last frame".to_string())
            } else if i < n - 1 && t & 0x40 != 0 {
                Some(format!("End of transmission set unexpectedly on frame {i}"))
            } else if t & 0x20 != toggle {
                Some(format!("Toggle bit value {} incorrect on frame {i}", t & 0x20))
            } else {
                None
            };
            if let Some(why) = why {
                return Err(format!("transfer {can_id:x}: {why}"));
            }
            toggle ^= 0x20;
            payload.extend_from_slice(&f[..f.len() - 1]);
        }
        let t = Transfer { can_id, transfer_id: tid, frames: n, payload: Vec::new() };
        let service = t.service();
        let dtid = t.dtid();
        let crc0 = base_crc(dtid, service).ok_or_else(|| {
            format!("transfer {can_id:x}: Unrecognised {} type ID {dtid}", if service { "service" } else { "message" })
        })?;
        if n > 1 {
            if payload.len() < 2 {
                return Err(format!("transfer {can_id:x}: no room for its CRC"));
            }
            let sent = payload[0] as u16 | (payload[1] as u16) << 8;
            payload.drain(..2);
            let crc = crc16(&payload, crc0);
            if crc != sent {
                return Err(format!("transfer {can_id:x}: CRC mismatch: expected {crc:x}, got {sent:x} (DTID {dtid})"));
            }
        }
        Ok(Some(Transfer { payload, ..t }))
    }
}

/// Approximate bits of a classic CAN frame on the wire (no stuffing): for bus load %.
#[pyfunction]
#[pyo3(signature = (dlc, extended=true))]
pub fn frame_bits(dlc: usize, extended: bool) -> u64 {
    (if extended { 67 } else { 47 }) + 8 * dlc as u64
}

// --- the Python codec ------------------------------------------------------------------------
#[pyclass(module = "hil_core", get_all)]
#[derive(Clone, Debug, Default)]
pub struct CanStats {
    pub frames_rx: u64,
    pub frames_tx: u64,
    pub transfers_rx: u64,
    pub transfers_tx: u64,
    /// CRC, toggle, tail or payload errors: skipped
    pub bad_transfers: u64,
    /// gaps in transfer ids, per (source, type)
    pub lost_transfers: u64,
    pub error_frames: u64,
    /// approximate frame bits received, for bus load
    pub bits_rx: u64,
    pub last_errors: Vec<String>,
}

#[pymethods]
impl CanStats {
    fn as_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        d.set_item("frames_rx", self.frames_rx)?;
        d.set_item("frames_tx", self.frames_tx)?;
        d.set_item("transfers_rx", self.transfers_rx)?;
        d.set_item("transfers_tx", self.transfers_tx)?;
        d.set_item("bad_transfers", self.bad_transfers)?;
        d.set_item("lost_transfers", self.lost_transfers)?;
        d.set_item("error_frames", self.error_frames)?;
        d.set_item("bits_rx", self.bits_rx)?;
        d.set_item("last_errors", self.last_errors.clone())?;
        Ok(d)
    }

    fn __repr__(&self) -> String {
        format!("{:?}", self)
    }
}

/// A received transfer; `payload` is a native payload object for the hot types, the DSDL
/// bytes for the others.
#[pyclass(module = "hil_core", get_all, set_all)]
pub struct Received {
    pub source_node_id: u8,
    pub data_type_id: u16,
    pub transfer_id: u8,
    pub payload: Py<PyAny>,
    pub frames: usize,
    pub service: bool,
    pub request: bool,
    pub dest_node_id: Option<u8>,
    pub priority: u8,
}

#[pymethods]
impl Received {
    #[new]
    #[pyo3(signature = (source_node_id, data_type_id, transfer_id, payload, frames=1, service=false, request=false,
                        dest_node_id=None, priority=16))]
    #[allow(clippy::too_many_arguments)]
    fn new(source_node_id: u8, data_type_id: u16, transfer_id: u8, payload: Py<PyAny>, frames: usize, service: bool,
           request: bool, dest_node_id: Option<u8>, priority: u8) -> Self {
        Received { source_node_id, data_type_id, transfer_id, payload, frames, service, request, dest_node_id,
                   priority }
    }

    fn __repr__(&self) -> String {
        format!("Received(source={}, type={}, transfer={}, frames={}, service={})", self.source_node_id,
                self.data_type_id, self.transfer_id, self.frames, self.service)
    }
}

/// Frames as Python sees them: [(29-bit id, data bytes)].
fn py_frames(py: Python<'_>, frames: Vec<(u32, Vec<u8>)>) -> PyResult<Bound<'_, PyList>> {
    PyList::new(py, frames.into_iter().map(|(id, d)| (id, PyBytes::new(py, &d))))
}

/// Encode broadcasts and services from one node, and reassemble transfers from any node.
#[pyclass(module = "hil_core")]
pub struct Codec {
    #[pyo3(get)]
    node_id: u8,
    #[pyo3(get, set)]
    priority: u8,
    stats: CanStats,
    tx_tid: HashMap<i64, u8>,
    rx_tid: HashMap<(u8, u16), u8>,
    rx: Reassembler,
    /// (data type id, service) -> signature CRC of the types framed here but decoded in Python
    extra: HashMap<(u16, bool), u16>,
}

impl Codec {
    fn next_tid(&mut self, key: i64) -> u8 {
        let tid = *self.tx_tid.get(&key).unwrap_or(&0);
        self.tx_tid.insert(key, (tid + 1) & 0x1F);
        tid
    }

    /// One broadcast of a native payload: its frames, the transfer id advanced and counted.
    pub(crate) fn encode_frames(&mut self, payload: &Bound<'_, PyAny>) -> PyResult<Vec<(u32, Vec<u8>)>> {
        let hot = Hot::from_py(payload)?;
        let dtid = hot.dtid();
        let tid = self.next_tid(dtid as i64);
        Ok(self.counted(transfer_frames(message_can_id(self.priority, dtid, self.node_id), tid,
                                        hot_base_crc(dtid).unwrap_or(0), &hot.pack())))
    }

    /// One transfer's frames, counted as sent.
    fn counted(&mut self, frames: Vec<(u32, Vec<u8>)>) -> Vec<(u32, Vec<u8>)> {
        self.stats.frames_tx += frames.len() as u64;
        self.stats.transfers_tx += 1;
        frames
    }

    fn frames_out<'py>(&mut self, py: Python<'py>, frames: Vec<(u32, Vec<u8>)>) -> PyResult<Bound<'py, PyList>> {
        let frames = self.counted(frames);
        py_frames(py, frames)
    }

    fn error(&mut self, text: String) {
        self.stats.bad_transfers += 1;
        if self.stats.last_errors.len() < 20 {
            self.stats.last_errors.push(text);
        }
    }
}

#[pymethods]
impl Codec {
    #[new]
    #[pyo3(signature = (node_id, priority=16, extra_types=None))]
    fn new(node_id: u8, priority: u8, extra_types: Option<HashMap<(u16, bool), u16>>) -> PyResult<Self> {
        if node_id > 127 {
            return Err(PyValueError::new_err(format!("DroneCAN node id {node_id} out of range 0..127")));
        }
        Ok(Codec { node_id, priority, stats: CanStats::default(), tx_tid: HashMap::new(), rx_tid: HashMap::new(),
                   rx: Reassembler::default(), extra: extra_types.unwrap_or_default() })
    }

    #[getter]
    fn stats(&self) -> CanStats {
        self.stats.clone()
    }

    /// One broadcast of a native payload: [(29-bit id, data)], its transfer id advanced.
    fn encode<'py>(&mut self, py: Python<'py>, payload: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyList>> {
        let frames = self.encode_frames(payload)?;
        py_frames(py, frames)
    }

    /// One broadcast of a payload packed elsewhere (dronecan's DSDL), with its signature CRC.
    fn encode_raw<'py>(&mut self, py: Python<'py>, data_type_id: u16, base_crc: u16, payload: &[u8])
                       -> PyResult<Bound<'py, PyList>> {
        let tid = self.next_tid(data_type_id as i64);
        let frames = transfer_frames(message_can_id(self.priority, data_type_id, self.node_id), tid, base_crc, payload);
        self.frames_out(py, frames)
    }

    /// A service request (its transfer id advanced) or response (echoing the request's id).
    #[pyo3(signature = (data_type_id, base_crc, payload, dest_node_id, request, transfer_id=None))]
    fn encode_service<'py>(&mut self, py: Python<'py>, data_type_id: u16, base_crc: u16, payload: &[u8],
                           dest_node_id: u8, request: bool, transfer_id: Option<u8>) -> PyResult<Bound<'py, PyList>> {
        if data_type_id > 0xFF || !(1..=127).contains(&dest_node_id) {
            return Err(PyValueError::new_err(format!(
                "DroneCAN service {data_type_id} to node {dest_node_id}: type id must be < 256, node 1..127")));
        }
        let tid = match transfer_id {
            Some(t) => t,
            None => self.next_tid(-1 - data_type_id as i64), // counters apart from the messages'
        };
        let can_id = service_can_id(self.priority, data_type_id, request, dest_node_id, self.node_id);
        let frames = transfer_frames(can_id, tid, base_crc, payload);
        self.frames_out(py, frames)
    }

    /// A transfer found bad after this codec's reassembly (a service payload Python decodes).
    fn count_bad_transfer(&mut self, text: String) {
        self.error(text);
    }

    /// Add one received frame; return the transfer it completes, if any. Bad frames and
    /// transfers are counted in stats and skipped.
    #[pyo3(signature = (arbitration_id, data, extended=true, error_frame=false))]
    pub(crate) fn feed(&mut self, py: Python<'_>, arbitration_id: u32, data: &[u8], extended: bool, error_frame: bool)
            -> PyResult<Option<Received>> {
        if error_frame {
            self.stats.error_frames += 1;
            return Ok(None);
        }
        self.stats.frames_rx += 1;
        self.stats.bits_rx += frame_bits(data.len(), extended);
        if !extended || data.is_empty() {
            self.error(format!("frame {arbitration_id:x}: not a DroneCAN frame"));
            return Ok(None);
        }
        let extra = &self.extra;
        let done = self.rx.feed(arbitration_id, data, |dtid, service| {
            if service { extra.get(&(dtid, true)).copied() } else { hot_base_crc(dtid).or(extra.get(&(dtid, false)).copied()) }
        });
        let t = match done {
            Ok(Some(t)) => t,
            Ok(None) => return Ok(None),
            Err(e) => {
                self.error(e);
                return Ok(None);
            }
        };
        let (service, dtid, src) = (t.service(), t.dtid(), t.source());
        let payload = if service { None } else { Hot::unpack(dtid, &t.payload) };
        let payload = match payload {
            Some(Ok(hot)) => hot.into_py(py)?,
            Some(Err(e)) => {
                self.error(format!("transfer {arbitration_id:x}: {e}"));
                return Ok(None);
            }
            None => PyBytes::new(py, &t.payload).into_any().unbind(),
        };
        self.stats.transfers_rx += 1;
        if !service {
            if let Some(prev) = self.rx_tid.insert((src, dtid), t.transfer_id) {
                self.stats.lost_transfers += (t.transfer_id.wrapping_sub(prev).wrapping_sub(1) & 0x1F) as u64;
            }
        }
        Ok(Some(Received {
            source_node_id: src,
            data_type_id: dtid,
            transfer_id: t.transfer_id,
            payload,
            frames: t.frames,
            service,
            request: service && arbitration_id & 0x8000 != 0,
            dest_node_id: if service { Some(((arbitration_id >> 8) & 0x7F) as u8) } else { None },
            priority: ((arbitration_id >> 24) & 0x1F) as u8,
        }))
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Codec>()?;
    m.add_function(wrap_pyfunction!(frame_bits, m)?)?;
    m.add_class::<CanStats>()?;
    m.add_class::<Received>()?;
    m.add_class::<NodeStatus>()?;
    m.add_class::<ActuatorCommand>()?;
    m.add_class::<ArrayCommand>()?;
    m.add_class::<RawCommand>()?;
    m.add_class::<ActuatorStatus>()?;
    m.add_class::<EscStatus>()?;
    m.add("DTID_NODE_STATUS", DTID_NODE_STATUS)?;
    m.add("DTID_ARRAY_COMMAND", DTID_ARRAY_COMMAND)?;
    m.add("DTID_ACTUATOR_STATUS", DTID_ACTUATOR_STATUS)?;
    m.add("DTID_RAW_COMMAND", DTID_RAW_COMMAND)?;
    m.add("DTID_ESC_STATUS", DTID_ESC_STATUS)?;
    Ok(())
}
