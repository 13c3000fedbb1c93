//! MAVLink on the HIL link, natively: framing both ways, signing, and the two hot payloads.
//!
//! A frame is a header (MAVLink 2: magic 0xFD, length, incompat and compat flags, sequence,
//! system and component ids, a 24-bit message id; MAVLink 1: 0xFE, length, sequence, ids,
//! an 8-bit id), the payload, and an X.25 CRC (CRC-16/MCRF4XX) over all of it but the magic
//! byte, with the message's CRC_EXTRA added last. A MAVLink 2 payload is sent without its
//! trailing zero bytes (at least one byte is kept) and zero-filled again on receipt. A signed
//! MAVLink 2 frame (incompat flag 0x01) ends with a link id, a 48-bit timestamp in 10 us ticks
//! and the first 6 bytes of SHA-256(key + the frame up to and including the timestamp).
//!
//! The dialect's CRC_EXTRA table and payload lengths come from Python (pymavlink's generated
//! dialect) when a codec is made, so there is no second table here to drift. HIL_SENSOR and
//! HIL_ACTUATOR_CONTROLS are packed and decoded here; every other message's payload is packed
//! by pymavlink and framed here, and on receipt decoded by pymavlink once this codec has
//! checked its CRC and signature. tests/test_native_mavlink.py checks it against pymavlink.
//!
//! Receive rules, as pymavlink's `MAVLink.decode` and `check_signature` apply them with the
//! bench's `allow_unsigned_callback` (which rejects): with a key, an unsigned frame (MAVLink 1
//! included) is rejected and counted; a signed one is rejected if its stream (link id, system,
//! component) has seen this timestamp or a later one, or if the stream is new and its timestamp
//! is more than a minute behind ours, or if the signature is wrong. Like pymavlink, the stream's
//! timestamp is updated before the signature is compared, and a good frame moves our own
//! timestamp up to its. Without a key, signatures are not checked.
use std::collections::HashMap;

use pyo3::exceptions::{PyException, PyOverflowError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyBytes, PyDict, PyList, PyTuple};
use sha2::{Digest, Sha256};

pub const STX_V1: u8 = 0xFE;
pub const STX_V2: u8 = 0xFD;
const IFLAG_SIGNED: u8 = 0x01;
const SIGNATURE_LEN: usize = 13;
const HEADER_V1: usize = 6;
const HEADER_V2: usize = 10;
/// A new stream's first timestamp may be this far behind ours: a minute in 10 us ticks.
const NEW_STREAM_WINDOW: u64 = 6_000_000;
/// A start byte whose frame never completes holds at most this much; then one byte is given up.
const MAX_BUFFERED: usize = 4096;

pub const MSG_ID_HIL_ACTUATOR_CONTROLS: u32 = 93;
pub const MSG_ID_HIL_SENSOR: u32 = 107;
const HIL_SENSOR_LEN: usize = 65;
const HIL_ACTUATOR_CONTROLS_LEN: usize = 81;

/// X.25 CRC (CRC-16/MCRF4XX) of `data`, continuing from `crc` (0xFFFF to start).
pub fn x25(data: &[u8], crc: u16) -> u16 {
    let mut acc = crc;
    for &b in data {
        let mut t = b ^ (acc as u8);
        t ^= t << 4;
        let t = t as u16;
        acc = (acc >> 8) ^ (t << 8) ^ (t << 3) ^ (t >> 4);
    }
    acc
}

#[pyfunction]
#[pyo3(name = "mavlink_x25", signature = (data, crc=0xFFFF))]
fn py_x25(data: &[u8], crc: u16) -> u16 {
    x25(data, crc)
}

// --- signing -----------------------------------------------------------------------------
struct Signing {
    key: Vec<u8>,
    link_id: u8,
    /// the next timestamp we sign with, 10 us ticks
    timestamp: u64,
    /// the last timestamp accepted per (link id, system id, component id)
    streams: HashMap<(u8, u8, u8), u64>,
    goodsig: u64,
    badsig: u64,
    unsigned_rejected: u64,
}

impl Signing {
    fn new(key: Vec<u8>, link_id: u8, timestamp: u64) -> Self {
        Signing { key, link_id, timestamp, streams: HashMap::new(), goodsig: 0, badsig: 0, unsigned_rejected: 0 }
    }

    /// Append the signature block to the frame that starts at `start`, and move the clock on.
    fn sign(&mut self, out: &mut Vec<u8>, start: usize) {
        out.push(self.link_id);
        out.extend_from_slice(&self.timestamp.to_le_bytes()[..6]);
        let mut h = Sha256::new();
        h.update(&self.key);
        h.update(&out[start..]);
        out.extend_from_slice(&h.finalize()[..6]);
        self.timestamp += 1;
    }

    /// pymavlink's check_signature, rule for rule (see the module comment).
    fn check(&mut self, frame: &[u8], system: u8, component: u8) -> bool {
        let n = frame.len();
        let link_id = frame[n - 13];
        let mut ts = [0u8; 8];
        ts[..6].copy_from_slice(&frame[n - 12..n - 6]);
        let timestamp = u64::from_le_bytes(ts);
        let stream = (link_id, system, component);
        match self.streams.get(&stream) {
            Some(&last) if timestamp <= last => return false, // a replay, or old
            None if timestamp + NEW_STREAM_WINDOW < self.timestamp => return false,
            _ => {}
        }
        self.streams.insert(stream, timestamp);
        let mut h = Sha256::new();
        h.update(&self.key);
        h.update(&frame[..n - 6]);
        if h.finalize()[..6] != frame[n - 6..] {
            return false;
        }
        self.timestamp = self.timestamp.max(timestamp);
        true
    }
}

// --- frames out --------------------------------------------------------------------------
/// Where a frame goes on the wire: the header fields a sender chooses.
struct Route<'a> {
    seq: u8,
    system: u8,
    component: u8,
    msgid: u32,
    crc_extra: u8,
    signing: Option<&'a mut Signing>,
}

/// Append one MAVLink 2 frame of `payload` (full length; trailing zeros are cut here).
fn put_v2(out: &mut Vec<u8>, r: Route<'_>, payload: &[u8]) -> Result<(), String> {
    let mut n = payload.len();
    while n > 1 && payload[n - 1] == 0 {
        n -= 1;
    }
    if n > 255 {
        return Err(format!("message id {}: payload of {n} bytes, at most 255 fit a frame", r.msgid));
    }
    if r.msgid > 0xFF_FFFF {
        return Err(format!("message id {} does not fit 24 bits", r.msgid));
    }
    let start = out.len();
    let flags = if r.signing.is_some() { IFLAG_SIGNED } else { 0 };
    let id = r.msgid.to_le_bytes();
    out.extend_from_slice(&[STX_V2, n as u8, flags, 0, r.seq, r.system, r.component, id[0], id[1], id[2]]);
    out.extend_from_slice(&payload[..n]);
    let crc = x25(&[r.crc_extra], x25(&out[start + 1..], 0xFFFF));
    out.extend_from_slice(&crc.to_le_bytes());
    if let Some(s) = r.signing {
        s.sign(out, start);
    }
    Ok(())
}

/// Append one MAVLink 1 frame (no truncation, no signature), as pymavlink's force_mavlink1.
fn put_v1(out: &mut Vec<u8>, r: Route<'_>, payload: &[u8]) -> Result<(), String> {
    if payload.len() > 255 || r.msgid > 0xFF {
        return Err(format!("message id {}: does not fit a MAVLink 1 frame", r.msgid));
    }
    let start = out.len();
    out.extend_from_slice(&[STX_V1, payload.len() as u8, r.seq, r.system, r.component, r.msgid as u8]);
    out.extend_from_slice(payload);
    let crc = x25(&[r.crc_extra], x25(&out[start + 1..], 0xFFFF));
    out.extend_from_slice(&crc.to_le_bytes());
    Ok(())
}

// --- the hot payloads --------------------------------------------------------------------
/// The wire facts of a message as pymavlink keeps them (its header, buffer, CRC, signature).
#[derive(Clone, Debug, Default)]
pub struct Wire {
    seq: u8,
    system: u8,
    component: u8,
    incompat_flags: u8,
    compat_flags: u8,
    mlen: u8,
    crc: Option<u16>,
    signed: bool,
    link_id: Option<u8>,
    msgbuf: Vec<u8>,
}

impl Wire {
    /// The facts of one whole frame; `link_id` is Some for a frame whose signature was accepted.
    fn of(f: &[u8], link_id: Option<u8>) -> Wire {
        let (flags, compat, seq, system, component) =
            if f[0] == STX_V2 { (f[2], f[3], f[4], f[5], f[6]) } else { (0, 0, f[2], f[3], f[4]) };
        let end = f.len() - if flags & IFLAG_SIGNED != 0 { SIGNATURE_LEN } else { 0 };
        Wire { seq, system, component, incompat_flags: flags, compat_flags: compat, mlen: f[1],
               crc: Some(u16::from_le_bytes([f[end - 2], f[end - 1]])), signed: link_id.is_some(), link_id,
               msgbuf: f.to_vec() }
    }
}

/// A float32 field: rounded to nearest; None for a finite value beyond float32, which Python's
/// struct.pack('f') refuses (so pymavlink does).
fn f32_of(v: f64) -> Option<f32> {
    let y = v as f32;
    if y.is_infinite() && v.is_finite() { None } else { Some(y) }
}

fn too_large(field: &str, v: f64) -> PyErr {
    PyOverflowError::new_err(format!("{field}: {v:e} is too large for a float32 field"))
}

/// The payload zero-filled (or cut) to the message's full length, as pymavlink reads it.
fn padded<const N: usize>(payload: &[u8]) -> [u8; N] {
    let mut p = [0u8; N];
    let n = payload.len().min(N);
    p[..n].copy_from_slice(&payload[..n]);
    p
}

fn f32_at(p: &[u8], at: usize) -> f64 {
    f32::from_le_bytes([p[at], p[at + 1], p[at + 2], p[at + 3]]) as f64
}

fn u64_at(p: &[u8], at: usize) -> u64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&p[at..at + 8]);
    u64::from_le_bytes(b)
}

/// What both hot messages offer the codec.
trait Hot {
    const ID: u32;
    const NAME: &'static str;
    const LEN: usize;
    fn payload(&self) -> PyResult<Vec<u8>>;
    fn wire_mut(&mut self) -> &mut Wire;
}

/// The pymavlink message methods that code and tests use, for one native message class.
macro_rules! message_methods {
    ($ty:ident, $fields:expr, { $($extra:tt)* }) => {
        #[pymethods]
        impl $ty {
            $($extra)*

            #[classattr]
            fn msgname() -> &'static str {
                <$ty as Hot>::NAME
            }
            #[classattr]
            fn fieldnames() -> Vec<&'static str> {
                $fields.to_vec()
            }

            fn get_type(&self) -> &'static str {
                <$ty as Hot>::NAME
            }
            #[allow(non_snake_case)]
            fn get_msgId(&self) -> u32 {
                <$ty as Hot>::ID
            }
            #[allow(non_snake_case)]
            fn get_srcSystem(&self) -> u8 {
                self.wire.system
            }
            #[allow(non_snake_case)]
            fn get_srcComponent(&self) -> u8 {
                self.wire.component
            }
            fn get_seq(&self) -> u8 {
                self.wire.seq
            }
            fn get_signed(&self) -> bool {
                self.wire.signed
            }
            fn get_link_id(&self) -> Option<u8> {
                self.wire.link_id
            }
            fn get_crc(&self) -> Option<u16> {
                self.wire.crc
            }
            fn get_fieldnames(&self) -> Vec<&'static str> {
                $fields.to_vec()
            }
            /// The frame this message was decoded from or last packed into (empty before).
            fn get_msgbuf<'py>(&self, py: Python<'py>) -> Bound<'py, PyByteArray> {
                PyByteArray::new(py, &self.wire.msgbuf)
            }
            /// The payload as on the wire (MAVLink 2: without trailing zeros), None before packing.
            fn get_payload<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyBytes>> {
                let f = &self.wire.msgbuf;
                if f.is_empty() {
                    return None;
                }
                let h = if f[0] == STX_V2 { HEADER_V2 } else { HEADER_V1 };
                Some(PyBytes::new(py, &f[h..h + self.wire.mlen as usize]))
            }
            /// (incompat_flags, compat_flags, mlen, seq, srcSystem, srcComponent), pymavlink's header fields.
            fn get_header_fields(&self) -> (u8, u8, u8, u8, u8, u8) {
                let w = &self.wire;
                (w.incompat_flags, w.compat_flags, w.mlen, w.seq, w.system, w.component)
            }
            fn to_dict<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyDict>> {
                let py = slf.py();
                let d = PyDict::new(py);
                d.set_item("mavpackettype", <$ty as Hot>::NAME)?;
                for name in $fields {
                    d.set_item(name, slf.getattr(name)?)?;
                }
                Ok(d)
            }
            fn __str__(slf: &Bound<'_, Self>) -> PyResult<String> {
                let parts: PyResult<Vec<String>> =
                    $fields.iter().map(|n| Ok(format!("{n} : {}", slf.getattr(*n)?.str()?))).collect();
                Ok(format!("{} {{{}}}", <$ty as Hot>::NAME, parts?.join(", ")))
            }
            fn __repr__(slf: &Bound<'_, Self>) -> PyResult<String> {
                Self::__str__(slf)
            }
            /// Pack with a pymavlink `MAVLink` object's sequence number, ids and signing, as
            /// pymavlink's `msg.pack(mav)` does (it does not advance mav.seq; `send` would).
            #[pyo3(signature = (mav, force_mavlink1=false))]
            fn pack<'py>(&mut self, mav: &Bound<'py, PyAny>, force_mavlink1: bool) -> PyResult<Bound<'py, PyBytes>> {
                pack_with_pymavlink(self, mav, force_mavlink1)
            }
        }
    };
}

/// HIL_SENSOR (107): the bench's sensors, every period.
#[pyclass(module = "hil_core", from_py_object)]
#[derive(Clone, Debug, Default)]
pub struct HilSensor {
    #[pyo3(get, set)]
    pub time_usec: u64,
    #[pyo3(get, set)]
    pub xacc: f64,
    #[pyo3(get, set)]
    pub yacc: f64,
    #[pyo3(get, set)]
    pub zacc: f64,
    #[pyo3(get, set)]
    pub xgyro: f64,
    #[pyo3(get, set)]
    pub ygyro: f64,
    #[pyo3(get, set)]
    pub zgyro: f64,
    #[pyo3(get, set)]
    pub xmag: f64,
    #[pyo3(get, set)]
    pub ymag: f64,
    #[pyo3(get, set)]
    pub zmag: f64,
    #[pyo3(get, set)]
    pub abs_pressure: f64,
    #[pyo3(get, set)]
    pub diff_pressure: f64,
    #[pyo3(get, set)]
    pub pressure_alt: f64,
    #[pyo3(get, set)]
    pub temperature: f64,
    #[pyo3(get, set)]
    pub fields_updated: u32,
    #[pyo3(get, set)]
    pub id: u8,
    wire: Wire,
}

const HIL_SENSOR_FIELDS: [&str; 16] = ["time_usec", "xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro", "xmag", "ymag",
                                        "zmag", "abs_pressure", "diff_pressure", "pressure_alt", "temperature",
                                        "fields_updated", "id"];

impl HilSensor {
    fn floats(&self) -> [(&'static str, f64); 13] {
        [("xacc", self.xacc), ("yacc", self.yacc), ("zacc", self.zacc), ("xgyro", self.xgyro),
         ("ygyro", self.ygyro), ("zgyro", self.zgyro), ("xmag", self.xmag), ("ymag", self.ymag),
         ("zmag", self.zmag), ("abs_pressure", self.abs_pressure), ("diff_pressure", self.diff_pressure),
         ("pressure_alt", self.pressure_alt), ("temperature", self.temperature)]
    }

    fn decode(payload: &[u8], wire: Wire) -> Self {
        let p: [u8; HIL_SENSOR_LEN] = padded(payload);
        let f = |i: usize| f32_at(&p, 8 + 4 * i);
        HilSensor {
            time_usec: u64_at(&p, 0),
            xacc: f(0), yacc: f(1), zacc: f(2), xgyro: f(3), ygyro: f(4), zgyro: f(5), xmag: f(6), ymag: f(7),
            zmag: f(8), abs_pressure: f(9), diff_pressure: f(10), pressure_alt: f(11), temperature: f(12),
            fields_updated: u32::from_le_bytes([p[60], p[61], p[62], p[63]]),
            id: p[64],
            wire,
        }
    }
}

impl Hot for HilSensor {
    const ID: u32 = MSG_ID_HIL_SENSOR;
    const NAME: &'static str = "HIL_SENSOR";
    const LEN: usize = HIL_SENSOR_LEN;

    // wire order: time_usec u64, 13 float32 (xacc .. temperature), fields_updated u32, id u8
    fn payload(&self) -> PyResult<Vec<u8>> {
        let mut p = Vec::with_capacity(HIL_SENSOR_LEN);
        p.extend_from_slice(&self.time_usec.to_le_bytes());
        for (name, v) in self.floats() {
            let y = f32_of(v).ok_or_else(|| too_large(&format!("{}.{name}", Self::NAME), v))?;
            p.extend_from_slice(&y.to_le_bytes());
        }
        p.extend_from_slice(&self.fields_updated.to_le_bytes());
        p.push(self.id);
        Ok(p)
    }

    fn wire_mut(&mut self) -> &mut Wire {
        &mut self.wire
    }
}

message_methods!(HilSensor, HIL_SENSOR_FIELDS, {
    /// The same arguments, in the same order, as pymavlink's MAVLink_hil_sensor_message.
    #[new]
    #[pyo3(signature = (time_usec, xacc, yacc, zacc, xgyro, ygyro, zgyro, xmag, ymag, zmag, abs_pressure,
                        diff_pressure, pressure_alt, temperature, fields_updated, id=0))]
    #[allow(clippy::too_many_arguments)]
    fn new(time_usec: u64, xacc: f64, yacc: f64, zacc: f64, xgyro: f64, ygyro: f64, zgyro: f64, xmag: f64, ymag: f64,
           zmag: f64, abs_pressure: f64, diff_pressure: f64, pressure_alt: f64, temperature: f64,
           fields_updated: u32, id: u8) -> Self {
        HilSensor { time_usec, xacc, yacc, zacc, xgyro, ygyro, zgyro, xmag, ymag, zmag, abs_pressure, diff_pressure,
                    pressure_alt, temperature, fields_updated, id, wire: Wire::default() }
    }
});

/// HIL_ACTUATOR_CONTROLS (93): the FC's outputs, one per HIL_SENSOR.
#[pyclass(module = "hil_core", from_py_object)]
#[derive(Clone, Debug, Default)]
pub struct HilActuatorControls {
    #[pyo3(get, set)]
    pub time_usec: u64,
    pub controls: [f64; 16],
    #[pyo3(get, set)]
    pub mode: u8,
    #[pyo3(get, set)]
    pub flags: u64,
    wire: Wire,
}

const HIL_ACTUATOR_CONTROLS_FIELDS: [&str; 4] = ["time_usec", "controls", "mode", "flags"];

fn sixteen(controls: Vec<f64>) -> PyResult<[f64; 16]> {
    let n = controls.len();
    controls.try_into().map_err(|_| {
        PyValueError::new_err(format!("HIL_ACTUATOR_CONTROLS.controls: {n} values, the message has 16"))
    })
}

impl HilActuatorControls {
    fn decode(payload: &[u8], wire: Wire) -> Self {
        let p: [u8; HIL_ACTUATOR_CONTROLS_LEN] = padded(payload);
        let mut controls = [0.0; 16];
        for (i, c) in controls.iter_mut().enumerate() {
            *c = f32_at(&p, 16 + 4 * i);
        }
        HilActuatorControls { time_usec: u64_at(&p, 0), flags: u64_at(&p, 8), controls, mode: p[80], wire }
    }
}

impl Hot for HilActuatorControls {
    const ID: u32 = MSG_ID_HIL_ACTUATOR_CONTROLS;
    const NAME: &'static str = "HIL_ACTUATOR_CONTROLS";
    const LEN: usize = HIL_ACTUATOR_CONTROLS_LEN;

    // wire order: time_usec u64, flags u64, controls 16 x float32, mode u8
    fn payload(&self) -> PyResult<Vec<u8>> {
        let mut p = Vec::with_capacity(HIL_ACTUATOR_CONTROLS_LEN);
        p.extend_from_slice(&self.time_usec.to_le_bytes());
        p.extend_from_slice(&self.flags.to_le_bytes());
        for (i, &v) in self.controls.iter().enumerate() {
            let y = f32_of(v).ok_or_else(|| too_large(&format!("{}.controls[{i}]", Self::NAME), v))?;
            p.extend_from_slice(&y.to_le_bytes());
        }
        p.push(self.mode);
        Ok(p)
    }

    fn wire_mut(&mut self) -> &mut Wire {
        &mut self.wire
    }
}

message_methods!(HilActuatorControls, HIL_ACTUATOR_CONTROLS_FIELDS, {
    /// The same arguments, in the same order, as pymavlink's MAVLink_hil_actuator_controls_message.
    #[new]
    fn new(time_usec: u64, controls: Vec<f64>, mode: u8, flags: u64) -> PyResult<Self> {
        Ok(HilActuatorControls { time_usec, controls: sixteen(controls)?, mode, flags, wire: Wire::default() })
    }

    /// The 16 channels, a new list each time (as pymavlink's decoded list).
    #[getter]
    fn controls(&self) -> Vec<f64> {
        self.controls.to_vec()
    }

    #[setter]
    fn set_controls(&mut self, controls: Vec<f64>) -> PyResult<()> {
        self.controls = sixteen(controls)?;
        Ok(())
    }
});

/// `msg.pack(mav)` for a pymavlink codec object: its seq, ids, and signing (whose timestamp
/// it advances, as pymavlink's sign_packet); CRC_EXTRA from the dialect module of `mav`.
fn pack_with_pymavlink<'py, T: Hot>(msg: &mut T, mav: &Bound<'py, PyAny>, force_mavlink1: bool)
                                    -> PyResult<Bound<'py, PyBytes>> {
    let py = mav.py();
    let seq: u8 = mav.getattr("seq")?.extract()?;
    let system: u8 = mav.getattr("srcSystem")?.extract()?;
    let component: u8 = mav.getattr("srcComponent")?.extract()?;
    let module = mav.get_type().getattr("__module__")?;
    let dialect = py.import("sys")?.getattr("modules")?.get_item(module)?;
    let crc_extra: u8 = dialect.getattr("mavlink_map")?.get_item(T::ID)?.getattr("crc_extra")?.extract()?;
    let payload = msg.payload()?;
    let ps = mav.getattr("signing")?;
    let mut signing = if !force_mavlink1 && ps.getattr("sign_outgoing")?.extract::<bool>()? {
        let key: Vec<u8> = ps.getattr("secret_key")?.extract()?;
        Some(Signing::new(key, ps.getattr("link_id")?.extract()?, ps.getattr("timestamp")?.extract()?))
    } else {
        None
    };
    let mut out = Vec::with_capacity(T::LEN + 25);
    let r = Route { seq, system, component, msgid: T::ID, crc_extra, signing: signing.as_mut() };
    if force_mavlink1 { put_v1(&mut out, r, &payload) } else { put_v2(&mut out, r, &payload) }
        .map_err(|e| PyValueError::new_err(format!("{}: {e}", T::NAME)))?;
    if let Some(s) = signing {
        ps.setattr("timestamp", s.timestamp)?;
    }
    *msg.wire_mut() = Wire::of(&out, None);
    Ok(PyBytes::new(py, &out))
}

// --- the codec ---------------------------------------------------------------------------
/// One link's MAVLink: sequence numbers, signing state, and the receive framer.
///
/// `dialect` maps every known message id to (CRC_EXTRA, full payload length); `decode` is a
/// pymavlink `MAVLink.decode` (signing off) for the payloads of messages other than the two
/// hot ones, called with a frame whose CRC and signature this codec has accepted.
#[pyclass(module = "hil_core")]
pub struct MavlinkCodec {
    #[pyo3(get)]
    system_id: u8,
    #[pyo3(get)]
    component_id: u8,
    /// the sequence number of the next frame sent
    #[pyo3(get, set)]
    seq: u8,
    /// where, for error messages (the link's url)
    #[pyo3(get, set)]
    name: String,
    crc_extra: HashMap<u32, u8>,
    decode: Py<PyAny>,
    signing: Option<Signing>,
    buf: Vec<u8>,
    /// bytes taken off the front of the receive buffer so far: the stream offset of buf[0]
    consumed: u64,
    /// signed frames seen, whether or not a key is set (pymavlink's sig_count)
    #[pyo3(get)]
    signed_frames: u64,
}

/// One item of what `feed` found: a good frame's bytes and message, or a bad piece (msg None).
type Found = (Vec<u8>, Option<Py<PyAny>>);

impl MavlinkCodec {
    fn route(&mut self, msgid: u32) -> PyResult<Route<'_>> {
        let Some(&crc_extra) = self.crc_extra.get(&msgid) else {
            return Err(self.error(format!("message id {msgid} is not in the dialect")));
        };
        let seq = self.seq;
        self.seq = seq.wrapping_add(1);
        Ok(Route { seq, system: self.system_id, component: self.component_id, msgid, crc_extra,
                   signing: self.signing.as_mut() })
    }

    fn put_hot<T: Hot>(&mut self, py: Python<'_>, out: &mut Vec<u8>, msg: &mut T) -> PyResult<()> {
        let payload = msg.payload().map_err(|e| self.located(py, e))?;
        let start = out.len();
        let r = self.route(T::ID)?;
        put_v2(out, r, &payload).map_err(|e| self.error(e))?;
        *msg.wire_mut() = Wire::of(&out[start..], None);
        Ok(())
    }

    fn error(&self, what: String) -> PyErr {
        PyValueError::new_err(format!("link {}: {what}", self.name))
    }

    /// The same error, its message prefixed with the link.
    fn located(&self, py: Python<'_>, e: PyErr) -> PyErr {
        PyErr::from_type(e.get_type(py), format!("link {}: {}", self.name, e.value(py)))
    }

    /// Check one candidate frame (complete by its header's length): known id, CRC, signature;
    /// then its message, or None for a frame to resynchronise past.
    fn accept(&mut self, py: Python<'_>, f: &[u8]) -> PyResult<Option<Py<PyAny>>> {
        let v2 = f[0] == STX_V2;
        let (hlen, system, component, msgid, iflags) = if v2 {
            (HEADER_V2, f[5], f[6], u32::from_le_bytes([f[7], f[8], f[9], 0]), f[2])
        } else {
            (HEADER_V1, f[3], f[4], f[5] as u32, 0)
        };
        let siglen = if v2 && iflags & IFLAG_SIGNED != 0 { SIGNATURE_LEN } else { 0 };
        // an unknown id has no CRC_EXTRA to check: on these links it is a corrupted id far
        // more often than a real message, so it is bad data
        let Some(&crc_extra) = self.crc_extra.get(&msgid) else { return Ok(None) };
        let end = f.len() - 2 - siglen;
        if x25(&[crc_extra], x25(&f[1..end], 0xFFFF)) != u16::from_le_bytes([f[end], f[end + 1]]) {
            return Ok(None);
        }
        if siglen > 0 {
            self.signed_frames += 1;
        }
        let mut sig_ok = false;
        if let Some(s) = self.signing.as_mut() {
            if siglen == 0 {
                s.unsigned_rejected += 1;
                return Ok(None);
            }
            sig_ok = s.check(f, system, component);
            if !sig_ok {
                s.badsig += 1;
                return Ok(None);
            }
            s.goodsig += 1;
        }
        let link_id = if sig_ok { Some(f[f.len() - SIGNATURE_LEN]) } else { None };
        let payload = &f[hlen..end];
        let wire = || Wire::of(f, link_id);
        Ok(Some(match msgid {
            MSG_ID_HIL_SENSOR => Py::new(py, HilSensor::decode(payload, wire()))?.into_any(),
            MSG_ID_HIL_ACTUATOR_CONTROLS => Py::new(py, HilActuatorControls::decode(payload, wire()))?.into_any(),
            _ => {
                let msg = match self.decode.bind(py).call1((PyByteArray::new(py, f),)) {
                    Ok(m) if !m.is_none() => m,
                    Ok(_) => return Ok(None),
                    Err(e) if e.is_instance_of::<PyException>(py) => return Ok(None), // pymavlink: not a message
                    Err(e) => return Err(e), // KeyboardInterrupt and the like
                };
                if let Some(id) = link_id {
                    msg.setattr("_signed", true)?;
                    msg.setattr("_link_id", id)?;
                }
                msg.unbind()
            }
        }))
    }

    /// The stream framer: resynchronise byte by byte past anything that is not a good frame.
    fn frames(&mut self, py: Python<'_>, data: &[u8]) -> PyResult<Vec<Found>> {
        let mut buf = std::mem::take(&mut self.buf);
        buf.extend_from_slice(data);
        let n = buf.len();
        let mut out: Vec<Found> = Vec::new();
        let (mut i, mut bad_from) = (0usize, None::<usize>);
        let result = (|| -> PyResult<()> {
            while i < n {
                let size = match buf[i] {
                    STX_V2 if n - i < HEADER_V2 => break,
                    STX_V2 => HEADER_V2 + 2 + buf[i + 1] as usize
                        + if buf[i + 2] & IFLAG_SIGNED != 0 { SIGNATURE_LEN } else { 0 },
                    STX_V1 if n - i < HEADER_V1 => break,
                    STX_V1 => HEADER_V1 + 2 + buf[i + 1] as usize,
                    _ => {
                        bad_from.get_or_insert(i);
                        i += 1;
                        continue;
                    }
                };
                if n - i < size {
                    break; // the rest of this frame has not come yet
                }
                match self.accept(py, &buf[i..i + size])? {
                    None => {
                        bad_from.get_or_insert(i); // a start byte inside data, or a damaged frame: one byte on
                        i += 1;
                    }
                    Some(msg) => {
                        if let Some(b) = bad_from.take() {
                            out.push((buf[b..i].to_vec(), None));
                        }
                        out.push((buf[i..i + size].to_vec(), Some(msg)));
                        i += size;
                    }
                }
            }
            Ok(())
        })();
        if let Some(b) = bad_from {
            out.push((buf[b..i].to_vec(), None));
        }
        buf.drain(..i);
        self.consumed += i as u64;
        if buf.len() > MAX_BUFFERED {
            out.push((buf[..1].to_vec(), None));
            buf.drain(..1);
            self.consumed += 1;
        }
        self.buf = buf;
        result.map(|_| out)
    }
}

#[pymethods]
impl MavlinkCodec {
    #[new]
    #[pyo3(signature = (system_id, component_id, dialect, decode, name=String::from("<link>")))]
    fn new(system_id: u8, component_id: u8, dialect: HashMap<u32, (u8, usize)>, decode: Py<PyAny>, name: String)
           -> PyResult<Self> {
        // the native layouts must be the dialect's: a pymavlink with another HIL_SENSOR fails here
        for (id, name_, len) in [(MSG_ID_HIL_SENSOR, HilSensor::NAME, HIL_SENSOR_LEN),
                                 (MSG_ID_HIL_ACTUATOR_CONTROLS, HilActuatorControls::NAME, HIL_ACTUATOR_CONTROLS_LEN)] {
            match dialect.get(&id) {
                Some(&(_, l)) if l == len => {}
                Some(&(_, l)) => {
                    return Err(PyValueError::new_err(format!(
                        "link {name}: {name_} ({id}): the dialect's payload is {l} bytes, the native layout {len}")))
                }
                None => return Err(PyValueError::new_err(format!("link {name}: the dialect has no {name_} ({id})"))),
            }
        }
        Ok(MavlinkCodec { system_id, component_id, seq: 0, name, decode, signing: None, buf: Vec::new(), consumed: 0,
                          crc_extra: dialect.into_iter().map(|(id, (crc, _))| (id, crc)).collect(), signed_frames: 0 })
    }

    /// Sign every frame from now on with this key, link id and first timestamp (10 us ticks),
    /// and accept only well-signed frames.
    fn set_signing(&mut self, key: Vec<u8>, link_id: u8, timestamp: u64) -> PyResult<()> {
        if key.len() != 32 {
            return Err(self.error(format!("signing key of {} bytes, MAVLink 2 signing wants 32", key.len())));
        }
        self.signing = Some(Signing::new(key, link_id, timestamp));
        Ok(())
    }

    #[getter]
    fn signing(&self) -> bool {
        self.signing.is_some()
    }

    /// The next signing timestamp (None without signing).
    #[getter]
    fn get_signing_timestamp(&self) -> Option<u64> {
        self.signing.as_ref().map(|s| s.timestamp)
    }

    #[setter]
    fn set_signing_timestamp(&mut self, timestamp: u64) -> PyResult<()> {
        match self.signing.as_mut() {
            Some(s) => {
                s.timestamp = timestamp;
                Ok(())
            }
            None => Err(self.error("no signing to set the timestamp of".into())),
        }
    }

    /// Move the signing clock up to `timestamp`, never back.
    fn advance_signing_clock(&mut self, timestamp: u64) {
        if let Some(s) = self.signing.as_mut() {
            s.timestamp = s.timestamp.max(timestamp);
        }
    }

    /// {(link id, system id, component id): last accepted timestamp}
    #[getter]
    fn stream_timestamps(&self) -> HashMap<(u8, u8, u8), u64> {
        self.signing.as_ref().map(|s| s.streams.clone()).unwrap_or_default()
    }

    /// With signing on: unsigned frames rejected (pymavlink's reject_count - badsig_count).
    #[getter]
    fn unsigned_rejected(&self) -> u64 {
        self.signing.as_ref().map_or(0, |s| s.unsigned_rejected)
    }

    /// With signing on: frames rejected for their signature or timestamp (pymavlink's badsig_count).
    #[getter]
    fn badsig_rejected(&self) -> u64 {
        self.signing.as_ref().map_or(0, |s| s.badsig)
    }

    #[getter]
    fn goodsig(&self) -> u64 {
        self.signing.as_ref().map_or(0, |s| s.goodsig)
    }

    /// Bytes held for a frame not complete yet.
    #[getter]
    fn buffered(&self) -> usize {
        self.buf.len()
    }

    /// Stream offset of the first byte held (bytes taken off the front so far).
    #[getter]
    fn offset(&self) -> u64 {
        self.consumed
    }

    /// Frame messages in this order, one after the other, as one buffer. Each item is a
    /// HilSensor or HilActuatorControls, or (message id, payload bytes) packed elsewhere
    /// (pymavlink); each takes the next sequence number and, with signing, a timestamp.
    fn encode<'py>(&mut self, py: Python<'py>, items: &Bound<'py, PyList>) -> PyResult<Bound<'py, PyBytes>> {
        let mut out = Vec::with_capacity(items.len() * 96);
        for item in items.iter() {
            if let Ok(m) = item.cast::<HilSensor>() {
                self.put_hot(py, &mut out, &mut *m.borrow_mut())?;
            } else if let Ok(m) = item.cast::<HilActuatorControls>() {
                self.put_hot(py, &mut out, &mut *m.borrow_mut())?;
            } else if let Ok(t) = item.cast::<PyTuple>() {
                let (msgid, payload): (u32, Bound<'py, PyAny>) = t.extract()?;
                let payload = match payload.cast::<PyBytes>() {
                    Ok(b) => b.as_bytes().to_vec(),
                    Err(_) => payload.extract::<Vec<u8>>()
                        .map_err(|_| self.error(format!("message id {msgid}: payload is not bytes")))?,
                };
                let r = self.route(msgid)?;
                put_v2(&mut out, r, &payload).map_err(|e| self.error(e))?;
            } else {
                return Err(PyTypeError::new_err(format!(
                    "link {}: cannot frame a {}; want HilSensor, HilActuatorControls or (message id, payload)",
                    self.name, item.get_type().name()?)));
            }
        }
        Ok(PyBytes::new(py, &out))
    }

    /// Add received bytes; return [(frame bytes, message)] in stream order, where a message of
    /// None is a piece of bad data: bytes no good frame took (resynchronised past one byte at a
    /// time), a frame with a bad CRC, an unknown id, or a rejected signature.
    fn feed<'py>(&mut self, py: Python<'py>, data: &[u8]) -> PyResult<Bound<'py, PyList>> {
        let found = self.frames(py, data)?;
        let list = PyList::empty(py);
        for (raw, msg) in found {
            let raw = PyBytes::new(py, &raw);
            let item = match msg {
                Some(m) => PyTuple::new(py, [raw.into_any(), m.into_bound(py)])?,
                None => PyTuple::new(py, [raw.into_any(), py.None().into_bound(py)])?,
            };
            list.append(item)?;
        }
        Ok(list)
    }

    fn __repr__(&self) -> String {
        format!("MavlinkCodec(link {}, system {}, component {}, seq {}, signing {})", self.name, self.system_id,
                self.component_id, self.seq, if self.signing.is_some() { "on" } else { "off" })
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<MavlinkCodec>()?;
    m.add_class::<HilSensor>()?;
    m.add_class::<HilActuatorControls>()?;
    m.add_function(wrap_pyfunction!(py_x25, m)?)?;
    m.add("MAVLINK_MSG_ID_HIL_SENSOR", MSG_ID_HIL_SENSOR)?;
    m.add("MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS", MSG_ID_HIL_ACTUATOR_CONTROLS)?;
    Ok(())
}
