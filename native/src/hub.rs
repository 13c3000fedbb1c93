//! The loopback CAN hub: a socketcand-compatible TCP server, so several processes share one
//! virtual bus (bridges/can/hub.py documents the protocol; docs/can.md how the bench uses it).
//!
//! It relays every frame of every control period, so it is native: one thread, one `poll`
//! over the listener and every client, never the GIL. Clients are served one read at a time,
//! in the order they were accepted, which keeps the Python hub's ordering guarantees:
//! - each read's commands are handled in order, and what they produce goes out as one write
//!   per receiver, after the read (replies to `open`, `rawmode`, `control` and unknown
//!   commands are written at once, as before);
//! - a frame goes to every other raw client, then (channel `<name>+echo`) back to its sender:
//!   the echo proves it is in every other socket;
//! - `< errors N CLASS >` from a control client: N `< error CLASS SECS.USECS >` lines to every
//!   raw client (echo clients last), then `< ok >` to the controller.
//!
//! Two ways to serve it: a thread of its own (`start`, `serve_forever`: the hub process), or
//! in its owner's thread (`pump`, `local_recv`: the bench, whose nodes are the hub's local
//! end). Served by its owner, nobody sleeps in a poll on the hub's sockets, so a client's
//! frame costs it a plain write, no wake-up of another process; the owner relays it when it
//! next reads the bus.
//!
//! Reads never block (MSG_DONTWAIT after poll); writes block, with a timeout: a client that
//! stops reading for WRITE_TIMEOUT is dropped, as is one that disconnects, and the others go on.
//!
//! `scale` is the fault injection "corrupt the command on the bus": every actuator.ArrayCommand
//! command_value or esc.RawCommand cmd of one type is scaled in flight. A transfer's frames are
//! collected per (client, can id), reassembled with crate::dronecan's checks, scaled, and
//! re-framed with the same transfer id and a new CRC; a transfer that does not reassemble goes
//! on untouched, as do all other frames.
use std::collections::{HashMap, VecDeque};
use std::io::{ErrorKind, Read, Write};
use std::net::{TcpListener, TcpStream, ToSocketAddrs};
use std::os::fd::AsRawFd;
use std::os::unix::net::UnixStream;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use pyo3::exceptions::{PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use crate::dronecan::{self, Hot, Reassembler, DTID_ARRAY_COMMAND, DTID_RAW_COMMAND};

/// serve_forever wakes this often to check Python signals (and the parent process)
const SLICE: Duration = Duration::from_millis(100);
/// a client whose socket takes no data for this long is dropped
const WRITE_TIMEOUT: Duration = Duration::from_secs(10);
const READ_CHUNK: usize = 65536;
/// a scaled type's transfer longer than this (no end frame) is passed on as it came
const MAX_PENDING_FRAMES: usize = 64;

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum State {
    Hi,
    Open,
    Raw,
    Control,
}

struct Client {
    sock: TcpStream,
    buf: Vec<u8>,
    state: State,
    /// opened as `<channel>+echo`: gets its own frames back, after everyone else
    echo: bool,
    /// scale: the frames of a transfer being collected, per can id
    pending: HashMap<u32, Vec<Vec<u8>>>,
    /// its socket failed or closed: skipped, and dropped after the current pass
    dead: bool,
}

impl Client {
    fn new(sock: TcpStream) -> Self {
        Client { sock, buf: Vec::new(), state: State::Hi, echo: false, pending: HashMap::new(), dead: false }
    }

    /// A reply written at once (the handshake, unknown commands).
    fn reply(&mut self, line: &[u8]) {
        if !self.dead && self.sock.write_all(line).is_err() {
            self.dead = true;
        }
    }
}

struct Shared {
    stop: AtomicBool,
    frames: AtomicU64,
    error_frames: AtomicU64,
    malformed: AtomicU64,
}

impl Shared {
    fn malformed(&self) {
        self.malformed.fetch_add(1, Ordering::Relaxed);
    }
}

struct Scale {
    dtid: u16,
    factor: f64,
    base_crc: u16,
}

enum Exit {
    Stopped,
    ParentGone,
    Slice,
}

struct Server {
    listener: TcpListener,
    /// read end of the wake-up pair: stop() writes a byte to end a poll at once
    wake: UnixStream,
    /// in the order they were accepted
    clients: Vec<Client>,
    scale: Option<Scale>,
    shared: Arc<Shared>,
    /// what one read produced, per receiver (index into clients), in the order first queued
    out: Vec<(usize, Vec<u8>)>,
    fds: Vec<libc::pollfd>,
    chunk: Vec<u8>,
    /// the bench's own place on the bus, in the hub's process (`local=True`): what the others
    /// put on the bus waits here for `local_recv`; `local_send` writes to every client at once
    local: Option<Local>,
}

#[derive(Default)]
struct Local {
    inbox: VecDeque<LocalRx>,
    /// scale: the local end's transfers being collected, per can id
    pending: HashMap<u32, Vec<Vec<u8>>>,
}

enum LocalRx {
    Frame { can_id: u32, data: Vec<u8>, extended: bool },
    Error { class: u32 },
}

/// Who put a frame on the bus.
#[derive(Clone, Copy, PartialEq, Eq)]
enum From {
    Client(usize),
    Local,
}

/// Python's str.split() whitespace, as far as ASCII goes.
pub(crate) fn is_space(b: u8) -> bool {
    matches!(b, b' ' | b'\t'..=b'\r' | 0x1c..=0x1f)
}

pub(crate) fn parse_hex(word: &[u8]) -> Option<u32> {
    let w = word.strip_prefix(b"0x").or_else(|| word.strip_prefix(b"0X")).unwrap_or(word);
    u32::from_str_radix(std::str::from_utf8(w).ok()?, 16).ok()
}

fn parse_dec(word: &[u8]) -> Option<i64> {
    std::str::from_utf8(word).ok()?.parse().ok()
}

/// SECS.USECS of the wall clock, as socketcand stamps its frames.
fn timestamp() -> String {
    let t = SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or_default();
    format!("{}.{:06}", t.as_secs(), t.subsec_micros())
}

pub(crate) const HEX: &[u8; 16] = b"0123456789ABCDEF";

fn frame_line(can_id: u32, data: &[u8], extended: bool) -> Vec<u8> {
    let mut line = Vec::with_capacity(48);
    if extended {
        let _ = write!(line, "< frame {can_id:08X} {} ", timestamp());
    } else {
        let _ = write!(line, "< frame {can_id:03X} {} ", timestamp());
    }
    for &b in data {
        line.push(HEX[(b >> 4) as usize]);
        line.push(HEX[(b & 0xF) as usize]);
    }
    line.extend_from_slice(b" >");
    line
}

fn queue(out: &mut Vec<(usize, Vec<u8>)>, to: usize, line: &[u8]) {
    match out.iter_mut().find(|(i, _)| *i == to) {
        Some((_, buf)) => buf.extend_from_slice(line),
        None => out.push((to, line.to_vec())),
    }
}

impl Scale {
    /// The frames to forward for one frame a client sent.
    fn frame(&self, pending: &mut HashMap<u32, Vec<Vec<u8>>>, can_id: u32, data: Vec<u8>) -> Vec<(u32, Vec<u8>)> {
        if ((can_id >> 8) & 0xFFFF) as u16 != self.dtid || can_id & 0x80 != 0 || data.is_empty() {
            return vec![(can_id, data)];
        }
        let tail = data[data.len() - 1];
        if tail & 0x80 != 0 {
            pending.insert(can_id, Vec::new()); // a start of transfer begins anew
        }
        let frames = pending.entry(can_id).or_default();
        frames.push(data);
        if tail & 0x40 == 0 {
            if frames.len() <= MAX_PENDING_FRAMES {
                return Vec::new();
            }
            return pending.remove(&can_id).unwrap_or_default().into_iter().map(|d| (can_id, d)).collect();
        }
        let frames = pending.remove(&can_id).unwrap_or_default();
        match self.rescale(can_id, &frames) {
            Some(out) => out,
            None => frames.into_iter().map(|d| (can_id, d)).collect(),
        }
    }

    /// One complete transfer, scaled and re-framed; None if it does not reassemble or decode.
    fn rescale(&self, can_id: u32, frames: &[Vec<u8>]) -> Option<Vec<(u32, Vec<u8>)>> {
        let mut r = Reassembler::default();
        let mut done = None;
        for f in frames {
            let base_crc = |dtid: u16, service: bool| (!service && dtid == self.dtid).then_some(self.base_crc);
            done = r.feed(can_id, f, base_crc).ok()?;
        }
        let t = done?;
        let hot = match Hot::unpack(self.dtid, &t.payload)?.ok()? {
            Hot::ArrayCommand(mut a) => {
                for c in a.commands.iter_mut() {
                    c.command_value *= self.factor;
                }
                Hot::ArrayCommand(a)
            }
            Hot::RawCommand(mut r) => {
                for v in r.cmd.iter_mut() {
                    // Python's round(): half to even
                    *v = ((*v as f64) * self.factor).round_ties_even().clamp(-8191.0, 8191.0) as i64;
                }
                Hot::RawCommand(r)
            }
            _ => return None,
        };
        Some(dronecan::transfer_frames(can_id, t.transfer_id, self.base_crc, &hot.pack()))
    }
}

impl Server {
    /// Serve until stop(), the parent process is gone, or (with `slice`) that much time passed.
    fn run(&mut self, slice: Option<Duration>, parent_pid: Option<i32>) -> Exit {
        let start = Instant::now();
        loop {
            if self.shared.stop.load(Ordering::Acquire) {
                return Exit::Stopped;
            }
            // SAFETY: getppid has no preconditions
            if parent_pid.is_some_and(|p| unsafe { libc::getppid() } != p) {
                return Exit::ParentGone;
            }
            let wait = match slice {
                Some(s) => match s.checked_sub(start.elapsed()) {
                    Some(left) if !left.is_zero() => left,
                    _ => return Exit::Slice,
                },
                None => SLICE,
            };
            if !self.serve_once(wait) && slice.is_some() {
                return Exit::Slice; // a signal, for the caller to check
            }
        }
    }

    /// One pass: wait up to `wait` for anything to read, then serve what came (reads, relays,
    /// new clients). False when a signal interrupted the wait.
    fn serve_once(&mut self, wait: Duration) -> bool {
        self.fds.clear();
        for fd in [self.listener.as_raw_fd(), self.wake.as_raw_fd()]
            .into_iter()
            .chain(self.clients.iter().map(|c| c.sock.as_raw_fd()))
        {
            self.fds.push(libc::pollfd { fd, events: libc::POLLIN, revents: 0 });
        }
        let ms = wait.as_micros().div_ceil(1000).min(i32::MAX as u128) as libc::c_int;
        // SAFETY: fds is a valid array of fds.len() pollfd structs
        let n = unsafe { libc::poll(self.fds.as_mut_ptr(), self.fds.len() as libc::nfds_t, ms) };
        if n < 0 {
            if std::io::Error::last_os_error().kind() != ErrorKind::Interrupted {
                std::thread::sleep(Duration::from_millis(1)); // not expected: no busy loop on it
                return true;
            }
            return false;
        }
        if n == 0 {
            return true;
        }
        if self.fds[1].revents != 0 {
            let mut sink = [0u8; 64];
            while matches!((&self.wake).read(&mut sink), Ok(k) if k > 0) {}
        }
        for i in 0..self.clients.len() {
            if self.fds[2 + i].revents != 0 && !self.clients[i].dead {
                self.read(i);
            }
        }
        if self.clients.iter().any(|c| c.dead) {
            self.clients.retain(|c| !c.dead); // dropping a client closes its socket
        }
        if self.fds[0].revents != 0 {
            self.accept();
        }
        true
    }

    /// Write what was queued, one write per receiver.
    fn flush(&mut self) {
        let out = std::mem::take(&mut self.out);
        for (to, bytes) in &out {
            let c = &mut self.clients[*to];
            if !c.dead && c.sock.write_all(bytes).is_err() {
                c.dead = true;
            }
        }
        self.out = out;
        self.out.clear();
    }

    fn accept(&mut self) {
        loop {
            match self.listener.accept() {
                Ok((sock, _)) => {
                    let ok = sock.set_nonblocking(false).is_ok()
                        && sock.set_nodelay(true).is_ok()
                        && sock.set_write_timeout(Some(WRITE_TIMEOUT)).is_ok();
                    let mut c = Client::new(sock);
                    c.reply(b"< hi >");
                    if ok && !c.dead {
                        self.clients.push(c);
                    }
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(_) => return, // WouldBlock: none left (or a transient error: poll says again)
            }
        }
    }

    fn read(&mut self, ci: usize) {
        let fd = self.clients[ci].sock.as_raw_fd();
        // SAFETY: chunk is a valid buffer of READ_CHUNK bytes; fd is an open socket
        let n = unsafe { libc::recv(fd, self.chunk.as_mut_ptr().cast(), READ_CHUNK, libc::MSG_DONTWAIT) };
        if n == 0 {
            self.clients[ci].dead = true;
            return;
        }
        if n < 0 {
            let e = std::io::Error::last_os_error().kind();
            if !matches!(e, ErrorKind::WouldBlock | ErrorKind::Interrupted) {
                self.clients[ci].dead = true;
            }
            return;
        }
        let mut buf = std::mem::take(&mut self.clients[ci].buf);
        buf.extend_from_slice(&self.chunk[..n as usize]);
        self.out.clear();
        let mut pos = 0;
        loop {
            let Some(s) = buf[pos..].iter().position(|&b| b == b'<').map(|s| pos + s) else {
                pos = buf.len(); // no command starts: what came is noise
                break;
            };
            let Some(e) = buf[s + 1..].iter().position(|&b| b == b'>').map(|e| s + 1 + e) else {
                pos = s; // a command not complete yet
                break;
            };
            let words: Vec<&[u8]> = buf[s + 1..e].split(|&b| is_space(b)).filter(|w| !w.is_empty()).collect();
            self.command(ci, &words);
            pos = e + 1;
        }
        buf.drain(..pos);
        self.clients[ci].buf = buf;
        self.flush(); // one write per receiver for everything this read carried: fewer syscalls and wake-ups
    }

    fn command(&mut self, ci: usize, words: &[&[u8]]) {
        let Some(&verb) = words.first() else { return };
        let c = &mut self.clients[ci];
        match (verb, c.state) {
            (b"open", State::Hi) => {
                c.state = State::Open;
                c.echo = words.get(1).is_some_and(|ch| ch.ends_with(b"+echo"));
                c.reply(b"< ok >");
            }
            (b"rawmode", State::Open) => {
                c.state = State::Raw;
                c.reply(b"< ok >");
            }
            (b"send", State::Raw) => self.send(ci, &words[1..]),
            (b"control", State::Hi) => {
                c.state = State::Control;
                c.reply(b"< ok >");
            }
            (b"errors", State::Control) => self.error_frames(ci, &words[1..]),
            _ => {
                self.shared.malformed();
                c.reply(b"< error unknown command >");
            }
        }
    }

    /// `< send ID LEN B.. >`: to every other raw client, then the echo.
    fn send(&mut self, ci: usize, args: &[&[u8]]) {
        let parsed = (|| {
            let can_id = parse_hex(args.first()?)?;
            let length = parse_hex(args.get(1)?)? as usize;
            let data = args.iter().skip(2).take(length).map(|b| parse_hex(b).filter(|&v| v <= 0xFF).map(|v| v as u8))
                .collect::<Option<Vec<u8>>>()?;
            (data.len() == length && length <= 8).then_some((can_id, data))
        })();
        let Some((can_id, data)) = parsed else {
            self.shared.malformed();
            return;
        };
        self.broadcast(From::Client(ci), can_id, data, args[0].len() > 3);
    }

    /// One frame onto the bus (scaled, if it is the scaled type): queued to every raw client
    /// but its sender, into the local end's inbox, and (echo) back to its sender last.
    fn broadcast(&mut self, from: From, can_id: u32, data: Vec<u8>, extended: bool) {
        let frames = match &self.scale {
            None => vec![(can_id, data)],
            Some(s) => {
                let pending = match from {
                    From::Client(ci) => &mut self.clients[ci].pending,
                    From::Local => &mut self.local.as_mut().expect("a local sender").pending,
                };
                s.frame(pending, can_id, data)
            }
        };
        let echo = matches!(from, From::Client(ci) if self.clients[ci].echo);
        let heard = |i: usize, c: &Client| From::Client(i) != from && c.state == State::Raw;
        // the line is formatted only for a client that reads it: the FC's frames, heard by the bench alone, need none
        let wanted = echo || self.clients.iter().enumerate().any(|(i, c)| heard(i, c));
        let mut last = None;
        for (fid, fdata) in frames {
            self.shared.frames.fetch_add(1, Ordering::Relaxed);
            if wanted {
                let line = frame_line(fid, &fdata, extended);
                for (i, other) in self.clients.iter().enumerate() {
                    if heard(i, other) {
                        queue(&mut self.out, i, &line);
                    }
                }
                last = Some(line);
            }
            if let (Some(local), true) = (self.local.as_mut(), from != From::Local) {
                local.inbox.push_back(LocalRx::Frame { can_id: fid, data: fdata, extended });
            }
        }
        if let (From::Client(ci), Some(line), true) = (from, last, echo) {
            queue(&mut self.out, ci, &line); // after every other client: the echo proves the frames are there
        }
    }

    /// `count` error frames of `class` to every raw client (echo clients last) and the local end.
    fn put_error_frames(&mut self, count: usize, class: u32) {
        self.shared.error_frames.fetch_add(count as u64, Ordering::Relaxed);
        let line = format!("< error {class:08X} {} >", timestamp()).into_bytes().repeat(count);
        for echo in [false, true] {
            for (i, other) in self.clients.iter().enumerate() {
                if other.state == State::Raw && other.echo == echo {
                    queue(&mut self.out, i, &line);
                }
            }
        }
        if let Some(local) = self.local.as_mut() {
            local.inbox.extend((0..count).map(|_| LocalRx::Error { class }));
        }
    }

    /// `< errors N CLASS >` from a control client.
    fn error_frames(&mut self, ci: usize, args: &[&[u8]]) {
        let parsed = (|| {
            let count = parse_dec(args.first()?)?;
            let class = parse_hex(args.get(1)?)?;
            ((1..=1000).contains(&count) && class <= 0x1FFF_FFFF).then_some((count as usize, class))
        })();
        let Some((count, class)) = parsed else {
            self.shared.malformed();
            queue(&mut self.out, ci, b"< error bad errors command >");
            return;
        };
        self.put_error_frames(count, class);
        queue(&mut self.out, ci, b"< ok >"); // after every client's lines: they are written
    }
}

/// A socketcand-compatible CAN hub on a TCP port (bridges/can/hub.py).
#[pyclass(module = "hil_core", frozen)]
pub struct CanHub {
    /// the address it listens on
    #[pyo3(get)]
    host: String,
    /// the port it is bound to (a free one for port=0)
    #[pyo3(get)]
    port: u16,
    shared: Arc<Shared>,
    /// the serving state while nobody serves; taken by start() or serve_forever()
    server: Mutex<Option<Server>>,
    thread: Mutex<Option<JoinHandle<()>>>,
    wake: UnixStream,
}

impl CanHub {
    fn where_(&self) -> String {
        format!("CAN hub {}:{}", self.host, self.port)
    }

    fn take_server(&self) -> PyResult<Server> {
        if self.shared.stop.load(Ordering::Acquire) {
            return Err(PyRuntimeError::new_err(format!("{}: stopped", self.where_())));
        }
        self.server.lock().unwrap_or_else(|e| e.into_inner()).take()
            .ok_or_else(|| PyRuntimeError::new_err(format!("{}: already serving", self.where_())))
    }

    /// Back after serve_forever, unless stop() came meanwhile: then closed here.
    fn put_back(&self, server: Server) {
        let mut slot = self.server.lock().unwrap_or_else(|e| e.into_inner());
        if !self.shared.stop.load(Ordering::Acquire) {
            *slot = Some(server);
        }
    }

    /// Work on the server in the calling thread, the GIL released; an error while a thread
    /// serves it (`start()`) or after `stop()`.
    fn with_server<T: Send>(&self, py: Python<'_>, f: impl FnOnce(&mut Server) -> T + Send) -> PyResult<T> {
        let r = py.detach(|| {
            let mut slot = self.server.lock().unwrap_or_else(|e| e.into_inner());
            slot.as_mut().map(f)
        });
        r.ok_or_else(|| PyRuntimeError::new_err(format!("{}: served by its own thread, or stopped", self.where_())))
    }

    fn with_local<T: Send>(&self, py: Python<'_>, f: impl FnOnce(&mut Server) -> T + Send) -> PyResult<T> {
        let r = self.with_server(py, |srv| srv.local.is_some().then(|| f(srv)))?;
        r.ok_or_else(|| PyRuntimeError::new_err(format!("{}: has no local end (CanHub(local=True))", self.where_())))
    }

    fn signal_stop(&self) {
        self.shared.stop.store(true, Ordering::Release);
        let _ = (&self.wake).write(b"x");
    }
}

#[pymethods]
impl CanHub {
    #[new]
    #[pyo3(signature = (host="127.0.0.1", port=0, scale=None, local=false))]
    fn new(host: &str, port: u16, scale: Option<(u16, f64)>, local: bool) -> PyResult<Self> {
        let scale = match scale {
            None => None,
            Some((dtid, factor)) => {
                if dtid != DTID_ARRAY_COMMAND && dtid != DTID_RAW_COMMAND {
                    return Err(PyValueError::new_err(format!(
                        "scale: DroneCAN type {dtid} cannot be scaled; {DTID_ARRAY_COMMAND} \
                         (actuator.ArrayCommand) or {DTID_RAW_COMMAND} (esc.RawCommand)")));
                }
                if !factor.is_finite() {
                    return Err(PyValueError::new_err(format!("scale: factor {factor} is not a finite number")));
                }
                let base_crc = dronecan::hot_base_crc(dtid).expect("a hot type");
                Some(Scale { dtid, factor, base_crc })
            }
        };
        let os_err = |e: std::io::Error, what: &str| {
            PyOSError::new_err((e.raw_os_error().unwrap_or(0), format!("CAN hub {host}:{port}: {what}: {e}")))
        };
        let addr = (host, port).to_socket_addrs().map_err(|e| os_err(e, "cannot resolve"))?
            .next().ok_or_else(|| PyOSError::new_err(format!("CAN hub {host}:{port}: no address")))?;
        let listener = TcpListener::bind(addr).map_err(|e| os_err(e, "cannot listen"))?;
        listener.set_nonblocking(true).map_err(|e| os_err(e, "cannot listen"))?;
        let bound = listener.local_addr().map_err(|e| os_err(e, "cannot listen"))?;
        let (wake_tx, wake_rx) = UnixStream::pair().map_err(|e| os_err(e, "no wake-up pair"))?;
        wake_tx.set_nonblocking(true).map_err(|e| os_err(e, "no wake-up pair"))?;
        wake_rx.set_nonblocking(true).map_err(|e| os_err(e, "no wake-up pair"))?;
        let shared = Arc::new(Shared {
            stop: AtomicBool::new(false),
            frames: AtomicU64::new(0),
            error_frames: AtomicU64::new(0),
            malformed: AtomicU64::new(0),
        });
        let server = Server {
            listener,
            wake: wake_rx,
            clients: Vec::new(),
            scale,
            shared: shared.clone(),
            out: Vec::new(),
            fds: Vec::new(),
            chunk: vec![0; READ_CHUNK],
            local: local.then(Local::default),
        };
        Ok(CanHub {
            host: bound.ip().to_string(),
            port: bound.port(),
            shared,
            server: Mutex::new(Some(server)),
            thread: Mutex::new(None),
            wake: wake_tx,
        })
    }

    /// frames put on the bus (after scaling: what went out)
    #[getter]
    fn frames(&self) -> u64 {
        self.shared.frames.load(Ordering::Relaxed)
    }

    /// error frames put on the bus by control clients
    #[getter]
    fn error_frames(&self) -> u64 {
        self.shared.error_frames.load(Ordering::Relaxed)
    }

    /// malformed commands received (bad `send`, bad `errors`, unknown)
    #[getter]
    fn malformed(&self) -> u64 {
        self.shared.malformed.load(Ordering::Relaxed)
    }

    /// Serve in a native background thread (tests, or a bench that hosts the hub); returns self.
    fn start(slf: Bound<'_, Self>) -> PyResult<Bound<'_, Self>> {
        let hub = slf.get();
        if hub.server.lock().unwrap_or_else(|e| e.into_inner()).as_ref().is_some_and(|s| s.local.is_some()) {
            return Err(PyRuntimeError::new_err(format!(
                "{}: a hub with a local end is served by its owner (pump, local_recv), not a thread", hub.where_())));
        }
        let mut server = hub.take_server()?;
        let handle = std::thread::Builder::new()
            .name("can-hub".into())
            .spawn(move || while !matches!(server.run(None, None), Exit::Stopped) {})
            .map_err(|e| PyRuntimeError::new_err(format!("{}: cannot start its thread: {e}", hub.where_())))?;
        *hub.thread.lock().unwrap_or_else(|e| e.into_inner()) = Some(handle);
        Ok(slf)
    }

    /// Stop serving: joins the thread, closes the listener and every client's socket.
    fn stop(&self, py: Python<'_>) {
        self.signal_stop();
        let handle = self.thread.lock().unwrap_or_else(|e| e.into_inner()).take();
        if let Some(h) = handle {
            py.detach(move || {
                let _ = h.join();
            });
        }
        let server = self.server.lock().unwrap_or_else(|e| e.into_inner()).take();
        drop(server);
    }

    /// Serve in the calling thread, the GIL released, until stop() or until the process
    /// `parent_pid` is no longer our parent (no orphan hubs). Python signals are checked every
    /// 100 ms: Ctrl-C raises KeyboardInterrupt here, or whatever a signal handler raises.
    #[pyo3(signature = (parent_pid=None))]
    fn serve_forever(&self, py: Python<'_>, parent_pid: Option<i32>) -> PyResult<()> {
        let mut server = self.take_server()?;
        // until Stopped or ParentGone; a slice's end (or EINTR) is the time to look at signals
        while let Exit::Slice = py.detach(|| server.run(Some(SLICE), parent_pid)) {
            if let Err(e) = py.check_signals() {
                self.put_back(server);
                return Err(e);
            }
        }
        self.put_back(server);
        Ok(())
    }

    /// Serve once, in the calling thread: wait up to `timeout_s` for a client to send, then
    /// relay what came and take new clients. The hub served this way (not by `start()`) does
    /// its work only when called, so a frame written to it wakes nobody.
    #[pyo3(signature = (timeout_s=0.0))]
    fn pump(&self, py: Python<'_>, timeout_s: f64) -> PyResult<()> {
        let wait = duration(timeout_s)?;
        self.with_server(py, |srv| {
            srv.serve_once(wait);
        })
    }

    /// The local end puts frames on the bus, `[(can_id, data, extended)]`, in order: when this
    /// returns they are in every client's socket.
    fn local_send(&self, py: Python<'_>, frames: Vec<(u32, Vec<u8>, bool)>) -> PyResult<()> {
        self.with_local(py, |srv| {
            for (can_id, data, extended) in frames {
                srv.broadcast(From::Local, can_id, data, extended);
            }
            srv.flush();
        })
    }

    /// The next thing on the bus for the local end, `(can_id, data, extended, is_error_frame)`
    /// (an error frame's can_id is its SocketCAN error class), serving the hub meanwhile; None
    /// after `timeout_s` (None: wait for ever) with nothing.
    #[pyo3(signature = (timeout_s=None))]
    fn local_recv(&self, py: Python<'_>, timeout_s: Option<f64>) -> PyResult<Option<(u32, Vec<u8>, bool, bool)>> {
        let deadline = timeout_s.map(duration).transpose()?.map(|d| Instant::now() + d);
        loop {
            let got = self.with_local(py, |srv| {
                let local = srv.local.as_mut().expect("checked by with_local");
                if let Some(rx) = local.inbox.pop_front() {
                    return Some(rx);
                }
                let left = deadline.map_or(SLICE, |d| d.saturating_duration_since(Instant::now()).min(SLICE));
                srv.serve_once(left);
                srv.local.as_mut().expect("checked by with_local").inbox.pop_front()
            })?;
            match got {
                Some(LocalRx::Frame { can_id, data, extended }) => return Ok(Some((can_id, data, extended, false))),
                Some(LocalRx::Error { class }) => return Ok(Some((class, Vec::new(), true, true))),
                None if deadline.is_some_and(|d| Instant::now() >= d) => return Ok(None),
                None => py.check_signals()?,
            }
        }
    }

    /// The local end's read of a control period, in one call: frames from the bus into `codec`,
    /// serving the hub meanwhile, up to and including the first broadcast of data type
    /// `until.1` from node `until.0` (waiting up to `timeout_s`), or, with `until` None, every
    /// frame there now. Frames after it stay for the next read. Returns the transfers
    /// completed, every frame read as recorded (u32 little-endian id, bit 31 = extended, then
    /// the data; error frames are counted by the codec, not recorded), and whether `until` came.
    #[pyo3(signature = (codec, until, timeout_s))]
    fn local_take<'py>(&self, py: Python<'py>, codec: &Bound<'py, dronecan::Codec>, until: Option<(u8, u16)>,
                       timeout_s: f64) -> PyResult<(Vec<dronecan::Received>, Vec<Bound<'py, PyBytes>>, bool)> {
        let deadline = Instant::now() + duration(timeout_s)?;
        let (mut transfers, mut frames) = (Vec::new(), Vec::new());
        loop {
            // everything there now, in one pass without the GIL (serving the hub if nothing is)
            let mut batch: VecDeque<LocalRx> = self.with_local(py, |srv| {
                let local = srv.local.as_mut().expect("checked by with_local");
                if local.inbox.is_empty() {
                    srv.serve_once(deadline.saturating_duration_since(Instant::now()).min(SLICE));
                }
                std::mem::take(&mut srv.local.as_mut().expect("checked by with_local").inbox)
            })?;
            if batch.is_empty() {
                if Instant::now() >= deadline {
                    return Ok((transfers, frames, false));
                }
                py.check_signals()?;
                continue;
            }
            let mut codec = codec.borrow_mut();
            while let Some(rx) = batch.pop_front() {
                let done = match rx {
                    LocalRx::Frame { can_id, data, extended } => {
                        let mut rec = Vec::with_capacity(4 + data.len());
                        rec.extend_from_slice(&(can_id | if extended { 0x8000_0000 } else { 0 }).to_le_bytes());
                        rec.extend_from_slice(&data);
                        frames.push(PyBytes::new(py, &rec));
                        codec.feed(py, can_id, &data, extended, false)?
                    }
                    LocalRx::Error { class } => codec.feed(py, class, &[], true, true)?,
                };
                let Some(r) = done else { continue };
                let hit = until.is_some_and(|(node, dtid)| !r.service && r.source_node_id == node && r.data_type_id == dtid);
                transfers.push(r);
                if hit {
                    drop(codec);
                    if !batch.is_empty() {
                        // what came after it is the next read's: back to the front of the inbox
                        self.with_local(py, |srv| {
                            let inbox = &mut srv.local.as_mut().expect("checked by with_local").inbox;
                            while let Some(rx) = batch.pop_back() {
                                inbox.push_front(rx);
                            }
                        })?;
                    }
                    return Ok((transfers, frames, true));
                }
            }
        }
    }

    /// Bus fault: `count` error frames of SocketCAN error `class` on the bus, read by every
    /// client as socketcand's `< error CLASS SECS.USECS >` and by the local end; in every
    /// client's socket when this returns.
    fn inject_error_frames(&self, py: Python<'_>, count: usize, class: u32) -> PyResult<()> {
        if !(1..=1000).contains(&count) || class > 0x1FFF_FFFF {
            return Err(PyValueError::new_err(format!(
                "{}: error frames: count {count} not in 1..1000 or class {class:#x} not a 29-bit id", self.where_())));
        }
        self.with_server(py, |srv| {
            srv.put_error_frames(count, class);
            srv.flush();
        })
    }

    fn __repr__(&self) -> String {
        format!("CanHub({}:{})", self.host, self.port)
    }
}

fn duration(seconds: f64) -> PyResult<Duration> {
    Duration::try_from_secs_f64(seconds.max(0.0))
        .map_err(|_| PyValueError::new_err(format!("timeout {seconds} s is not a duration")))
}

impl Drop for CanHub {
    fn drop(&mut self) {
        self.signal_stop();
        if let Some(h) = self.thread.get_mut().unwrap_or_else(|e| e.into_inner()).take() {
            let _ = h.join();
        }
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<CanHub>()?;
    Ok(())
}
