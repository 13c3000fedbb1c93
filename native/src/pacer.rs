//! Real-time pacing: a native thread owns the link's file descriptor. It writes each period's
//! frames at the period's absolute deadline, reads whatever the peer sends the moment it
//! arrives, and keeps the period statistics.
//!
//! Python prepares a period (sensors, frames) ahead of its deadline and hands the bytes over;
//! this thread waits in ppoll() on the link (and an eventfd that says "new work") until shortly
//! before the deadline, spins to it and writes, without the GIL. So a pause of the Python
//! process shorter than the slack before the deadline leaves no trace on the wire, and the
//! period error measured here is the error of the write itself. What arrives is timestamped
//! here, not when Python gets to it: the thread spots the FC's HIL_ACTUATOR_CONTROLS (frame,
//! id and CRC; signatures are the codec's to check) and notes its time_usec and arrival, so a
//! round trip is the wire's, and Python waits for one event a period (its reply, or the end of
//! the reply window) instead of polling the link.
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use pyo3::exceptions::{PyOSError, PyTimeoutError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use crate::floor::{now_ns, wait_until_ns};
use crate::mavlink::{x25, STX_V1, STX_V2};

const WRITE_TIMEOUT_MS: i32 = 2000; // a peer that stops reading fails, never hangs

struct Item {
    seq: u64,
    deadline_ns: i64, // 0: as soon as possible, not a period
    data: Vec<u8>,
}

const KEEP_RESULTS: usize = 256; // results kept for `wait` of items not waited for at once

#[derive(Default)]
struct Done {
    seq: u64,             // the last item written (or failed)
    results: VecDeque<(u64, i64, i64)>, // (seq, deadline_ns, written_ns) of the latest items
    error: Option<String>, // the first write failure: every later wait reports it
    errors_ns: Vec<i64>,   // written - deadline per period, until taken
    periods: u64,
    late: u64,             // written after the deadline by more than the spin's grain (1 us)
    missed: u64,           // written a whole period or more after the deadline
}

/// What the thread read and has not handed over yet.
#[derive(Default)]
struct Rx {
    buf: Vec<u8>,               // bytes read, not yet taken by Python (its codec parses them)
    scan: Vec<u8>,              // the tail not yet scanned for replies (a frame cut by a read)
    replies: Vec<(u64, i64)>,   // (time_usec, arrival_ns) of each HIL_ACTUATOR_CONTROLS, until taken
    closed: Option<String>,     // the peer's end is closed (EOF, EIO, HUP); cleared when bytes flow again
}

struct Shared {
    queue: Mutex<VecDeque<Item>>,
    done: Mutex<Done>,
    written: Condvar,
    rx: Mutex<Rx>,
    arrived: Condvar,
    wake_fd: i32, // eventfd: a submit the thread would not see in time, or a close, wakes it
    /// when the thread, with nothing queued, looks at the queue again of its own accord: a
    /// submit whose deadline it would reach in time needs no wake-up (which costs the
    /// submitting thread, the bench's period thread, a cross-CPU wake on every period)
    looks_at_ns: AtomicI64,
    stop: AtomicBool,
    link_gone: AtomicBool, // the fd was closed under the thread: its number may be another file's now
    reply_msgid: u32,
    reply_crc_extra: u8,
}

impl Shared {
    fn wake(&self) {
        let one: u64 = 1;
        // SAFETY: an 8-byte write to our own eventfd.
        unsafe { libc::write(self.wake_fd, &one as *const u64 as *const libc::c_void, 8) };
    }
}

impl Drop for Shared {
    fn drop(&mut self) {
        // SAFETY: our own eventfd, closed once when the last reference goes.
        unsafe { libc::close(self.wake_fd) };
    }
}

/// The replies in `scan` (MAVLink 1 or 2 frames of `msgid` with a good CRC): their time_usec.
/// Every other byte is skipped one at a time, so garbage or another message never hides a
/// reply; an incomplete candidate is kept for the next read.
fn scan_replies(scan: &mut Vec<u8>, msgid: u32, crc_extra: u8, found: &mut Vec<u64>) {
    let mut i = 0;
    while i < scan.len() {
        let f = &scan[i..];
        let (header, id, len, extra) = match f[0] {
            STX_V2 if f.len() >= 10 => (10, u32::from_le_bytes([f[7], f[8], f[9], 0]), f[1] as usize,
                                        if f[2] & 0x01 != 0 { 13 } else { 0 }),
            STX_V1 if f.len() >= 6 => (6, f[5] as u32, f[1] as usize, 0),
            STX_V2 | STX_V1 => break, // a header cut by the read: wait for the rest
            _ => {
                i += 1;
                continue;
            }
        };
        if id != msgid {
            i += 1;
            continue;
        }
        let total = header + len + 2 + extra;
        if f.len() < total {
            break;
        }
        let crc = x25(&[crc_extra], x25(&f[1..header + len], 0xFFFF));
        if crc.to_le_bytes() != [f[header + len], f[header + len + 1]] {
            i += 1;
            continue;
        }
        let mut t = [0u8; 8];
        let n = len.min(8);
        t[..n].copy_from_slice(&f[header..header + n]); // MAVLink 2 trims trailing zeros
        found.push(u64::from_le_bytes(t));
        i += total;
    }
    scan.drain(..i);
}

/// Read what the link has now into `rx`; false when the peer's end is closed. Called when
/// poll says the fd is readable: a first read of 0 bytes is the end of file, a later one (a
/// raw tty with VMIN 0 says "nothing more" so) is the end of what was there.
fn read_available(shared: &Shared, fd: i32) -> bool {
    let mut chunk = [0u8; 4096];
    let mut got_any = false;
    loop {
        // SAFETY: a valid buffer of its length; fd is owned by the Python link, open while we run.
        let n = unsafe { libc::read(fd, chunk.as_mut_ptr() as *mut libc::c_void, chunk.len()) };
        let now = now_ns();
        if n > 0 {
            let mut rx = shared.rx.lock().unwrap();
            let data = &chunk[..n as usize];
            rx.buf.extend_from_slice(data);
            rx.scan.extend_from_slice(data);
            rx.closed = None;
            let mut found = Vec::new();
            let Rx { scan, .. } = &mut *rx;
            scan_replies(scan, shared.reply_msgid, shared.reply_crc_extra, &mut found);
            rx.replies.extend(found.into_iter().map(|t| (t, now)));
            drop(rx);
            shared.arrived.notify_all();
            got_any = true;
            continue;
        }
        if n == 0 && got_any {
            return true;
        }
        let err = std::io::Error::last_os_error();
        let why = if n == 0 { "end of file".to_string() } else {
            match err.raw_os_error() {
                Some(libc::EINTR) => continue,
                Some(libc::EAGAIN) => return true,
                Some(libc::EBADF) => {
                    shared.link_gone.store(true, Ordering::Relaxed); // see serve_rx: never read it again
                    "link closed".to_string()
                }
                _ => format!("peer closed ({err})"), // EIO: a pty whose other side closed
            }
        };
        let mut rx = shared.rx.lock().unwrap();
        if rx.closed.is_none() {
            rx.closed = Some(why);
        }
        drop(rx);
        shared.arrived.notify_all();
        return false;
    }
}

/// Serve the link's input until `until_ns`, a wake-up (new work) or the first bytes read,
/// whichever comes first. A closed peer is looked at again every 2 ms (a restarted FC reopens
/// its end of the pty) instead of being polled in a busy loop.
fn serve_rx(shared: &Shared, fd: i32, until_ns: i64, closed_until: &mut i64) {
    if shared.link_gone.load(Ordering::Relaxed) {
        *closed_until = i64::MAX;
    }
    let now = now_ns();
    let left = (until_ns - now).max(0);
    let watch_link = now >= *closed_until;
    let mut fds = [libc::pollfd { fd: shared.wake_fd, events: libc::POLLIN, revents: 0 },
                   libc::pollfd { fd, events: libc::POLLIN, revents: 0 }];
    let wait = if watch_link { left } else { left.min(*closed_until - now) };
    let ts = libc::timespec { tv_sec: (wait / 1_000_000_000) as libc::time_t,
                              tv_nsec: (wait % 1_000_000_000) as libc::c_long };
    let n: libc::nfds_t = if watch_link { 2 } else { 1 };
    // SAFETY: valid pollfds and timespec; no signal mask change.
    let r = unsafe { libc::ppoll(fds.as_mut_ptr(), n, &ts, std::ptr::null()) };
    if r <= 0 {
        if !watch_link && *closed_until != i64::MAX && now_ns() >= *closed_until {
            if !read_available(shared, fd) {
                *closed_until = now_ns() + 2_000_000;
            }
        }
        return;
    }
    if fds[0].revents & libc::POLLIN != 0 {
        let mut v: u64 = 0;
        // SAFETY: an 8-byte read of our own eventfd clears it.
        unsafe { libc::read(shared.wake_fd, &mut v as *mut u64 as *mut libc::c_void, 8) };
    }
    if watch_link && fds[1].revents & libc::POLLNVAL != 0 {
        // the fd was closed under us (the link closed first): never touch that number again,
        // a later open may reuse it for another file
        shared.rx.lock().unwrap().closed.get_or_insert_with(|| "link closed".to_string());
        shared.link_gone.store(true, Ordering::Relaxed);
        shared.arrived.notify_all();
        *closed_until = i64::MAX;
        return;
    }
    if watch_link && fds[1].revents != 0 && !read_available(shared, fd) {
        *closed_until = now_ns() + 2_000_000;
    }
}

/// Write all of `data` to a non-blocking fd, waiting for room with poll().
fn write_all(fd: i32, data: &[u8]) -> Result<(), String> {
    let mut off = 0;
    while off < data.len() {
        // SAFETY: the slice is valid for its length; fd is owned by the Python link, open while we run.
        let n = unsafe { libc::write(fd, data[off..].as_ptr() as *const libc::c_void, data.len() - off) };
        if n >= 0 {
            off += n as usize;
            continue;
        }
        let err = std::io::Error::last_os_error();
        match err.raw_os_error() {
            Some(libc::EINTR) => continue,
            Some(libc::EAGAIN) => {
                let mut p = libc::pollfd { fd, events: libc::POLLOUT, revents: 0 };
                // SAFETY: one valid pollfd.
                let r = unsafe { libc::poll(&mut p, 1, WRITE_TIMEOUT_MS) };
                if r == 0 {
                    return Err(format!("peer stopped reading ({} bytes not written after {} s)", data.len() - off,
                                       WRITE_TIMEOUT_MS / 1000));
                }
            }
            _ => return Err(format!("write failed ({err})")),
        }
    }
    Ok(())
}

fn set_fifo(priority: i32) -> Result<(), String> {
    let param = libc::sched_param { sched_priority: priority };
    // SAFETY: valid param for the calling thread.
    let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
    if rc == 0 { Ok(()) } else { Err(std::io::Error::from_raw_os_error(rc).to_string()) }
}

/// A deadline this much earlier than the one the thread expects still needs no wake-up: its
/// spin starts that much late (deadlines are computed from floats, and may differ by a few ns).
const LOOK_SLACK_NS: i64 = 20_000;

fn run(shared: Arc<Shared>, fd: i32, period_ns: i64, spin_ns: i64) {
    let mut closed_until = 0i64;
    let mut last_deadline_ns = 0i64;
    loop {
        let item = loop {
            if let Some(it) = shared.queue.lock().unwrap().pop_front() {
                // it looks again once this item is written: a later item needs no wake-up
                shared.looks_at_ns.store(if it.deadline_ns > 0 { it.deadline_ns } else { now_ns() }, Ordering::SeqCst);
                break it;
            }
            if shared.stop.load(Ordering::Relaxed) {
                return;
            }
            // the next period's item is due at the next deadline: look for it when its spin
            // starts, with the one timed wake-up a period it had anyway; anything due sooner
            // (or an immediate write) wakes the thread
            let look = if last_deadline_ns > 0 { last_deadline_ns + period_ns - spin_ns } else { 0 };
            let now = now_ns();
            let (until, looks_at) = if look > now { (look, look) } else { (now + 100_000_000, i64::MAX) };
            shared.looks_at_ns.store(looks_at, Ordering::SeqCst);
            if !shared.queue.lock().unwrap().is_empty() {
                continue; // came in before the store: it may not have woken us
            }
            serve_rx(&shared, fd, until, &mut closed_until);
        };
        if item.deadline_ns > 0 {
            last_deadline_ns = item.deadline_ns;
            let wake = item.deadline_ns - spin_ns;
            while now_ns() < wake {
                serve_rx(&shared, fd, wake, &mut closed_until);
            }
        }
        let failed = shared.done.lock().unwrap().error.is_some();
        let written_ns = if item.deadline_ns > 0 { wait_until_ns(item.deadline_ns, spin_ns) } else { now_ns() };
        let result = if failed { Ok(()) } else { write_all(fd, &item.data) };
        let mut d = shared.done.lock().unwrap();
        d.seq = item.seq;
        if d.results.len() == KEEP_RESULTS {
            d.results.pop_front();
        }
        d.results.push_back((item.seq, item.deadline_ns, written_ns));
        if let Err(e) = result {
            d.error.get_or_insert(e);
            shared.arrived.notify_all(); // a reply waiter learns of it at once
        }
        if item.deadline_ns > 0 {
            let err = written_ns - item.deadline_ns;
            d.periods += 1;
            d.errors_ns.push(err);
            if err > 1_000 {
                d.late += 1;
            }
            if err >= period_ns {
                d.missed += 1;
            }
        }
        drop(d);
        shared.written.notify_all();
    }
}

/// Writes frames to one link's fd at absolute CLOCK_MONOTONIC deadlines, and reads it, from a
/// native thread: in real time the link is this thread's alone.
#[pyclass(module = "hil_core")]
pub struct DeadlineWriter {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    next_seq: u64,
    submitted: VecDeque<(u64, i64)>, // (seq, deadline_ns) of the latest submits, for wait_reply
    #[pyo3(get)]
    policy: String,
    #[pyo3(get)]
    name: String,
    spin_ns: i64,
}

#[pymethods]
impl DeadlineWriter {
    /// `fd`: the link's file descriptor (kept open by the link, non-blocking); `period_s`: the
    /// control period, for counting missed deadlines; `reply`: (message id, CRC_EXTRA) of the
    /// FC's answer, whose arrivals are timestamped; `fifo`: ask for SCHED_FIFO (root or
    /// CAP_SYS_NICE).
    #[new]
    #[pyo3(signature = (fd, period_s, reply, name="link", spin_s=0.0002, fifo=true, priority=50))]
    fn new(fd: i32, period_s: f64, reply: (u32, u8), name: &str, spin_s: f64, fifo: bool, priority: i32)
        -> PyResult<Self> {
        if fd < 0 || !(period_s > 0.0) || !(spin_s >= 0.0) {
            return Err(PyValueError::new_err(format!(
                "DeadlineWriter {name}: need fd >= 0, period_s > 0, spin_s >= 0 (got {fd}, {period_s}, {spin_s})")));
        }
        // SAFETY: plain eventfd creation; checked below.
        let wake_fd = unsafe { libc::eventfd(0, libc::EFD_NONBLOCK | libc::EFD_CLOEXEC) };
        if wake_fd < 0 {
            return Err(PyOSError::new_err(format!("DeadlineWriter {name}: eventfd: {}", std::io::Error::last_os_error())));
        }
        let shared = Arc::new(Shared {
            queue: Mutex::new(VecDeque::new()),
            done: Mutex::new(Done::default()),
            written: Condvar::new(),
            rx: Mutex::new(Rx::default()),
            arrived: Condvar::new(),
            wake_fd,
            looks_at_ns: AtomicI64::new(i64::MAX),
            stop: AtomicBool::new(false),
            link_gone: AtomicBool::new(false),
            reply_msgid: reply.0,
            reply_crc_extra: reply.1,
        });
        let (tx, rx) = std::sync::mpsc::channel::<String>();
        let s = shared.clone();
        let (period_ns, spin_ns) = ((period_s * 1e9) as i64, (spin_s * 1e9) as i64);
        let thread = std::thread::Builder::new()
            .name(format!("hil-rt-{name}"))
            .spawn(move || {
                let policy = if !fifo {
                    "SCHED_OTHER".to_string()
                } else {
                    match set_fifo(priority) {
                        Ok(()) => "SCHED_FIFO".to_string(),
                        Err(e) => format!("SCHED_OTHER (SCHED_FIFO refused: {e})"),
                    }
                };
                let _ = tx.send(policy);
                run(s, fd, period_ns, spin_ns)
            })
            .map_err(|e| PyOSError::new_err(format!("DeadlineWriter {name}: cannot start its thread: {e}")))?;
        let policy = rx.recv().unwrap_or_else(|_| "unknown".to_string());
        Ok(DeadlineWriter { shared, thread: Some(thread), next_seq: 0, submitted: VecDeque::new(), policy,
                           name: name.to_string(), spin_ns })
    }

    /// Queue `data` to be written at `deadline_ns` (CLOCK_MONOTONIC, `monotonic_ns()`), or at
    /// once with 0. Returns its sequence number, for `wait`.
    #[pyo3(signature = (data, deadline_ns=0))]
    fn submit(&mut self, data: Vec<u8>, deadline_ns: i64) -> PyResult<u64> {
        if self.thread.is_none() {
            return Err(PyOSError::new_err(format!("DeadlineWriter {}: closed", self.name)));
        }
        self.next_seq += 1;
        self.shared.queue.lock().unwrap().push_back(Item { seq: self.next_seq, deadline_ns, data });
        // wake the thread only if it would not look at the queue before this item's spin
        let looks_at = self.shared.looks_at_ns.load(Ordering::SeqCst);
        if deadline_ns == 0 || deadline_ns - self.spin_ns < looks_at - LOOK_SLACK_NS {
            self.shared.wake();
        }
        if self.submitted.len() == 16 {
            self.submitted.pop_front();
        }
        self.submitted.push_back((self.next_seq, deadline_ns));
        Ok(self.next_seq)
    }

    /// Block (without the GIL) until item `seq` is written, then, given `time_usec`, until the
    /// FC's reply to that period arrives or `window_s` after the write has passed (or the peer
    /// closes). Returns (deadline_ns, written_ns, reply_ns), reply_ns 0 when none came in the
    /// window. One wake-up in the usual case: the reply's arrival, or the window's end reckoned
    /// from the deadline (a late write is waited for in 0.2 ms steps). A failed write raises
    /// OSError naming the link; no write within timeout_s raises TimeoutError.
    #[pyo3(signature = (seq, timeout_s, time_usec=None, window_s=0.0))]
    fn wait_reply(&self, py: Python<'_>, seq: u64, timeout_s: f64, time_usec: Option<u64>, window_s: f64)
        -> PyResult<(i64, i64, i64)> {
        let Some(t) = time_usec else {
            let (deadline, written) = self.wait(py, seq, timeout_s)?;
            return Ok((deadline, written, 0));
        };
        let shared = self.shared.clone();
        let start = now_ns();
        let hard_until = start + (timeout_s.max(0.0) * 1e9) as i64;
        let window_ns = (window_s.max(0.0) * 1e9) as i64;
        let planned = self.submitted.iter().find(|it| it.0 == seq).map(|it| it.1);
        let guess_until = planned.unwrap_or(start).max(start) + window_ns;
        let out = py.detach(move || {
            let mut rx = shared.rx.lock().unwrap();
            loop {
                let (written, error) = {
                    let d = shared.done.lock().unwrap();
                    let w = if d.seq >= seq { Some(d.results.iter().rev().find(|r| r.0 == seq).map(|r| (r.1, r.2))) } else { None };
                    (w, d.error.clone())
                };
                if let Some(e) = error {
                    return Err(e);
                }
                let now = now_ns();
                let until = match written {
                    Some(None) => return Err(format!("item {seq} was written too long ago to report (last {KEEP_RESULTS} kept)")),
                    Some(Some((deadline, w))) => {
                        if let Some(&(_, at)) = rx.replies.iter().rev().find(|r| r.0 == t) {
                            return Ok(Some((deadline, w, at)));
                        }
                        if now >= w + window_ns || rx.closed.is_some() {
                            return Ok(Some((deadline, w, 0)));
                        }
                        w + window_ns
                    }
                    None if now >= hard_until => return Ok(None),
                    None if now >= guess_until => now + 200_000, // a late write: look again soon
                    None => guess_until,
                };
                rx = shared.arrived.wait_timeout(rx, Duration::from_nanos((until - now).max(1) as u64)).unwrap().0;
            }
        });
        match out {
            Ok(Some(v)) => Ok(v),
            Ok(None) => Err(PyTimeoutError::new_err(format!(
                "DeadlineWriter {}: item {seq} not written within {timeout_s} s", self.name))),
            Err(e) => Err(PyOSError::new_err(format!("link {}: {e}", self.name))),
        }
    }

    /// The bytes read from the link since the last call, waiting up to `timeout_s` (without the
    /// GIL) for some; b"" when none came. A closed peer with nothing left raises OSError.
    fn read<'py>(&self, py: Python<'py>, timeout_s: f64) -> PyResult<Bound<'py, PyBytes>> {
        if self.thread.is_none() {
            let rest = std::mem::take(&mut self.shared.rx.lock().unwrap().buf);
            if rest.is_empty() {
                return Err(PyOSError::new_err(format!("link {}: closed", self.name)));
            }
            return Ok(PyBytes::new(py, &rest));
        }
        let shared = self.shared.clone();
        let until = now_ns() + (timeout_s.max(0.0) * 1e9) as i64;
        let got = py.detach(move || {
            let mut rx = shared.rx.lock().unwrap();
            loop {
                if !rx.buf.is_empty() {
                    return Ok(std::mem::take(&mut rx.buf));
                }
                if let Some(why) = &rx.closed {
                    return Err(why.clone());
                }
                let left = until - now_ns();
                if left <= 0 {
                    return Ok(Vec::new());
                }
                rx = shared.arrived.wait_timeout(rx, Duration::from_nanos(left as u64)).unwrap().0;
            }
        });
        match got {
            Ok(data) => Ok(PyBytes::new(py, &data)),
            Err(why) => Err(PyOSError::new_err(format!("link {}: {why}", self.name))),
        }
    }

    /// Every reply seen since the last call: (time_usec, arrival_ns), in arrival order.
    fn take_replies(&self) -> Vec<(u64, i64)> {
        std::mem::take(&mut self.shared.rx.lock().unwrap().replies)
    }



    /// Block (without the GIL) until item `seq` is written; (deadline_ns, written_ns). A failed
    /// write raises OSError naming the link; no write within timeout_s raises TimeoutError.
    fn wait(&self, py: Python<'_>, seq: u64, timeout_s: f64) -> PyResult<(i64, i64)> {
        let shared = self.shared.clone();
        let out = py.detach(move || {
            let until = now_ns() + (timeout_s.max(0.0) * 1e9) as i64;
            let mut d = shared.done.lock().unwrap();
            loop {
                if let Some(e) = &d.error {
                    return Err(e.clone());
                }
                if d.seq >= seq {
                    return match d.results.iter().find(|r| r.0 == seq) {
                        Some(&(_, deadline, written)) => Ok(Some((deadline, written))),
                        None => Err(format!("item {seq} was written too long ago to report (last {KEEP_RESULTS} kept)")),
                    };
                }
                let left = until - now_ns();
                if left <= 0 {
                    return Ok(None);
                }
                d = shared.written.wait_timeout(d, Duration::from_nanos(left as u64)).unwrap().0;
            }
        });
        match out {
            Ok(Some(v)) => Ok(v),
            Ok(None) => Err(PyTimeoutError::new_err(format!(
                "DeadlineWriter {}: item {seq} not written within {timeout_s} s", self.name))),
            Err(e) => Err(PyOSError::new_err(format!("link {}: {e}", self.name))),
        }
    }

    /// Period errors (written - deadline, s) since the last call, in order.
    fn take_errors(&self) -> Vec<f64> {
        let mut d = self.shared.done.lock().unwrap();
        d.errors_ns.drain(..).map(|e| e as f64 * 1e-9).collect()
    }

    /// Periods written, late (after the deadline) and missed (a whole period or more late).
    #[getter]
    fn counts(&self) -> (u64, u64, u64) {
        let d = self.shared.done.lock().unwrap();
        (d.periods, d.late, d.missed)
    }

    /// Stop the thread after what is queued is written; safe to call twice.
    fn close(&mut self, py: Python<'_>) {
        self.shared.stop.store(true, Ordering::Relaxed);
        self.shared.wake();
        if let Some(t) = self.thread.take() {
            py.detach(move || {
                let _ = t.join();
            });
        }
    }
}

impl Drop for DeadlineWriter {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        self.shared.wake();
    }
}

/// CLOCK_MONOTONIC in ns: the clock of the deadlines (Python's time.monotonic_ns on Linux).
#[pyfunction]
fn monotonic_ns() -> i64 {
    now_ns()
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<DeadlineWriter>()?;
    m.add_function(wrap_pyfunction!(monotonic_ns, m)?)?;
    Ok(())
}
