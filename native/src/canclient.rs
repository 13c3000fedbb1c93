//! A socketcand raw-mode client, framed natively: the emulated FC's CAN link to the loopback
//! hub (bridges/can/hub_client.py wraps it as the python-can interface `hil_hub`).
//!
//! python-can's own `socketcand` client parses each frame in Python and builds a `can.Message`
//! for it; at three frames each way a control cycle that cost the FC ~60-80 µs. Here a cycle's
//! CAN is two calls: `send_payloads` encodes the cycle's transfers with a `Codec` and writes
//! them in one write, and `drain` reads what is waiting in one read, parses it and feeds it to
//! a `Codec`, returning the completed transfers. `send` and `recv` are the plain python-can
//! frame API on the same connection.
//!
//! The handshake (`< hi >`, `< open CH >` -> `< ok >`, `< rawmode >` -> `< ok >`) keeps whatever
//! followed the last `< ok >` in the same read: on a busy bus the first frames come with it.
use std::collections::VecDeque;
use std::io::{ErrorKind, Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::os::fd::AsRawFd;
use std::time::{Duration, Instant};

use pyo3::exceptions::{PyConnectionError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyList;

use crate::dronecan::{Codec, Received};
use crate::hub::{is_space, parse_hex, HEX};

const READ_CHUNK: usize = 65536;

/// One element the hub sent after the handshake.
enum Rx {
    Frame { can_id: u32, data: Vec<u8>, extended: bool },
    Error { class: u32 },
}


/// `frame ID SECS.USECS DATA` or `error CLASS SECS.USECS`, the words inside `< >`.
fn parse(words: &[&[u8]]) -> Option<Rx> {
    match *words.first()? {
        b"frame" => {
            let id = words.get(1)?;
            let data = words.get(3).copied().unwrap_or(b"");
            if data.len() % 2 != 0 || data.len() > 16 {
                return None;
            }
            let data = data.chunks(2).map(|p| parse_hex(p).map(|v| v as u8)).collect::<Option<Vec<u8>>>()?;
            Some(Rx::Frame { can_id: parse_hex(id)?, data, extended: id.len() > 3 })
        }
        b"error" => Some(Rx::Error { class: parse_hex(words.get(1)?)? }),
        _ => None,
    }
}

/// `< send ID LEN B0 B1 .. >`, as python-can writes it (extended ids as 8 hex digits).
fn put_send(out: &mut Vec<u8>, can_id: u32, data: &[u8], extended: bool) {
    if extended {
        let _ = write!(out, "< send {:08X} {:X}", can_id & 0x1FFF_FFFF, data.len());
    } else {
        let _ = write!(out, "< send {:03X} {:X}", can_id & 0x7FF, data.len());
    }
    for &b in data {
        out.push(b' ');
        if b >= 16 {
            out.push(HEX[(b >> 4) as usize]);
        }
        out.push(HEX[(b & 0xF) as usize]);
    }
    out.extend_from_slice(b" >");
}

#[pyclass(module = "hil_core")]
pub struct CanClient {
    sock: Option<TcpStream>,
    /// read, not yet a whole element
    buf: Vec<u8>,
    /// parsed, not yet taken by recv
    inbox: VecDeque<Rx>,
    chunk: Vec<u8>,
    #[pyo3(get)]
    name: String,
    /// elements that were neither a frame nor an error frame
    #[pyo3(get)]
    malformed: u64,
}

impl CanClient {
    fn sock(&self) -> PyResult<&TcpStream> {
        self.sock.as_ref().ok_or_else(|| PyConnectionError::new_err(format!("{}: closed", self.name)))
    }

    fn lost(&self, why: impl std::fmt::Display) -> PyErr {
        PyConnectionError::new_err(format!("{}: {why}", self.name))
    }

    /// Read what is there (waiting up to `wait` for the first byte); false when nothing came.
    fn fill(&mut self, wait: Option<Duration>) -> PyResult<bool> {
        let fd = self.sock()?.as_raw_fd();
        if wait != Some(Duration::ZERO) {
            let ms = wait.map_or(-1, |w| w.as_micros().div_ceil(1000).min(i32::MAX as u128) as i32);
            let mut p = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
            // SAFETY: p is one valid pollfd
            let r = unsafe { libc::poll(&mut p, 1, ms) };
            if r == 0 {
                return Ok(false);
            }
        }
        // SAFETY: chunk holds READ_CHUNK bytes; fd is this client's open socket
        let n = unsafe { libc::recv(fd, self.chunk.as_mut_ptr().cast(), READ_CHUNK, libc::MSG_DONTWAIT) };
        if n == 0 {
            return Err(self.lost("the hub closed the connection"));
        }
        if n < 0 {
            let e = std::io::Error::last_os_error();
            return match e.kind() {
                ErrorKind::WouldBlock | ErrorKind::Interrupted => Ok(false),
                _ => Err(self.lost(e)),
            };
        }
        self.buf.extend_from_slice(&self.chunk[..n as usize]);
        self.split();
        Ok(true)
    }

    /// Whole `< .. >` elements of buf into the inbox.
    fn split(&mut self) {
        let mut pos = 0;
        while let Some(s) = self.buf[pos..].iter().position(|&b| b == b'<').map(|s| pos + s) {
            let Some(e) = self.buf[s + 1..].iter().position(|&b| b == b'>').map(|e| s + 1 + e) else {
                pos = s;
                break;
            };
            let words: Vec<&[u8]> = self.buf[s + 1..e].split(|&b| is_space(b)).filter(|w| !w.is_empty()).collect();
            match parse(&words) {
                Some(rx) => self.inbox.push_back(rx),
                None => self.malformed += 1,
            }
            pos = e + 1;
        }
        if !self.buf[pos..].contains(&b'<') {
            pos = self.buf.len(); // nothing starts an element: noise
        }
        self.buf.drain(..pos);
    }

    fn write_all(&mut self, out: &[u8]) -> PyResult<()> {
        let mut sock = self.sock()?;
        sock.write_all(out).map_err(|e| self.lost(format!("write failed ({e})")))
    }

    fn connect(host: &str, port: u16, channel: &str, timeout_s: f64) -> PyResult<Self> {
        let name = format!("socketcand {host}:{port} channel {channel}");
        let timeout = Duration::from_secs_f64(timeout_s);
        let addr = (host, port).to_socket_addrs().ok().and_then(|mut a| a.next())
            .ok_or_else(|| PyConnectionError::new_err(format!("{name}: cannot resolve {host}")))?;
        let mut stream = TcpStream::connect_timeout(&addr, timeout)
            .map_err(|e| PyConnectionError::new_err(format!("{name}: cannot connect: {e}")))?;
        stream.set_nodelay(true).ok(); // without it a round trip takes ~44 ms
        let deadline = Instant::now() + timeout;
        let mut buf = Vec::new();
        Self::expect(&mut stream, &mut buf, b"hi", &name, deadline)?;
        stream.write_all(format!("< open {channel} >").as_bytes())
            .map_err(|e| PyConnectionError::new_err(format!("{name}: {e}")))?;
        Self::expect(&mut stream, &mut buf, b"ok", &name, deadline)?;
        stream.write_all(b"< rawmode >").map_err(|e| PyConnectionError::new_err(format!("{name}: {e}")))?;
        Self::expect(&mut stream, &mut buf, b"ok", &name, deadline)?;
        stream.set_read_timeout(None).ok();
        stream.set_write_timeout(Some(timeout)).ok(); // a hub that stops reading fails the write, never hangs it
        let mut c = CanClient { sock: Some(stream), buf, inbox: VecDeque::new(), chunk: vec![0; READ_CHUNK], name,
                                malformed: 0 };
        c.split(); // frames that came with the last `< ok >`
        Ok(c)
    }

    /// The handshake: the next element must be `want`; what follows it stays in buf.
    fn expect(stream: &mut TcpStream, buf: &mut Vec<u8>, want: &[u8], name: &str, deadline: Instant) -> PyResult<()> {
        loop {
            if let Some(e) = buf.iter().position(|&b| b == b'>') {
                let got: Vec<u8> = buf.drain(..=e).collect();
                let words: Vec<&[u8]> = got.split(|&b| is_space(b) || b == b'<' || b == b'>')
                    .filter(|w| !w.is_empty()).collect();
                if words != want.split(|&b| b == b' ').collect::<Vec<_>>() {
                    return Err(PyConnectionError::new_err(format!(
                        "{name}: handshake: expected '< {} >', got {:?}", String::from_utf8_lossy(want),
                        String::from_utf8_lossy(&got))));
                }
                return Ok(());
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(PyConnectionError::new_err(format!(
                    "{name}: handshake: no '< {} >' from the server", String::from_utf8_lossy(want))));
            }
            stream.set_read_timeout(Some(left)).ok();
            let mut chunk = [0u8; 512];
            match stream.read(&mut chunk) {
                Ok(0) => return Err(PyConnectionError::new_err(format!("{name}: handshake: the server closed"))),
                Ok(n) => buf.extend_from_slice(&chunk[..n]),
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted) => {}
                Err(e) => return Err(PyConnectionError::new_err(format!("{name}: handshake: {e}"))),
            }
        }
    }
}

#[pymethods]
impl CanClient {
    /// Connect to a socketcand server and open `channel` in raw mode.
    #[new]
    #[pyo3(signature = (host, port, channel="can0", timeout_s=5.0))]
    fn new(py: Python<'_>, host: &str, port: u16, channel: &str, timeout_s: f64) -> PyResult<Self> {
        if !(timeout_s > 0.0) {
            return Err(PyValueError::new_err(format!("CAN client timeout_s must be > 0, got {timeout_s}")));
        }
        py.detach(|| Self::connect(host, port, channel, timeout_s)) // the server may be a Python thread
    }

    fn fileno(&self) -> PyResult<i32> {
        Ok(self.sock()?.as_raw_fd())
    }

    /// Frames (id, data, extended) onto the bus, in order, in one write.
    fn send(&mut self, frames: Vec<(u32, Vec<u8>, bool)>) -> PyResult<()> {
        let mut out = Vec::with_capacity(48 * frames.len());
        for (id, data, ext) in &frames {
            if data.len() > 8 {
                return Err(PyValueError::new_err(format!("{}: frame {id:X}: {} data bytes, at most 8", self.name,
                                                         data.len())));
            }
            put_send(&mut out, *id, data, *ext);
        }
        self.write_all(&out)
    }

    /// The next frame, waiting up to timeout_s (None: forever): (id, data, extended, error frame).
    #[pyo3(signature = (timeout_s=None))]
    fn recv(&mut self, py: Python<'_>, timeout_s: Option<f64>) -> PyResult<Option<(u32, Vec<u8>, bool, bool)>> {
        let deadline = timeout_s.map(|t| Instant::now() + Duration::from_secs_f64(t.max(0.0)));
        loop {
            if let Some(rx) = self.inbox.pop_front() {
                return Ok(Some(match rx {
                    Rx::Frame { can_id, data, extended } => (can_id, data, extended, false),
                    Rx::Error { class } => (class, vec![0], true, true),
                }));
            }
            let wait = deadline.map(|d| d.saturating_duration_since(Instant::now()));
            let got = py.detach(|| self.fill(wait))?;
            if !got {
                if wait.is_some_and(|w| w.is_zero()) || deadline.is_some_and(|d| Instant::now() >= d) {
                    return Ok(None);
                }
                py.check_signals()?; // a signal ended the poll early: Ctrl-C stops a wait for ever
            }
        }
    }

    /// Every frame readable now, without waiting, into `codec`: the transfers they complete.
    /// Error frames are counted in the codec's stats, as its `feed` counts them.
    fn drain(&mut self, py: Python<'_>, codec: &Bound<'_, Codec>) -> PyResult<Vec<Received>> {
        self.fill(Some(Duration::ZERO))?;
        let mut codec = codec.borrow_mut();
        let mut out = Vec::new();
        while let Some(rx) = self.inbox.pop_front() {
            let done = match rx {
                Rx::Frame { can_id, data, extended } => codec.feed(py, can_id, &data, extended, false)?,
                Rx::Error { class } => codec.feed(py, class, &[0], true, true)?,
            };
            out.extend(done);
        }
        Ok(out)
    }

    /// Encode each native payload as one broadcast from `codec`'s node (its transfer ids
    /// advance) and write them all in one write; returns the number of frames.
    fn send_payloads(&mut self, codec: &Bound<'_, Codec>, payloads: &Bound<'_, PyList>) -> PyResult<usize> {
        let mut codec = codec.borrow_mut();
        let mut out = Vec::with_capacity(160);
        let mut n = 0;
        for p in payloads.iter() {
            for (id, data) in codec.encode_frames(&p)? {
                put_send(&mut out, id, &data, true);
                n += 1;
            }
        }
        if n > 0 {
            self.write_all(&out)?;
        }
        Ok(n)
    }

    fn close(&mut self) {
        self.sock = None;
    }

    fn __repr__(&self) -> String {
        format!("CanClient({})", self.name)
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<CanClient>()
}
