//! This machine's own timing floors, measured natively beside the bench's benchmark:
//! - the lockstep floor: mj_step on the real model plus a 74/53-byte frame round trip over a
//!   pty to a separate echo process, i.e. a period with no Python in it;
//! - the real-time floor: an empty 400 Hz loop on absolute deadlines.
//!
//! `Deadlines` and `PeriodStats` are meant for reuse by a native real-time bench loop.
use std::ffi::CStr;
use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::os::fd::AsRawFd;
use std::os::raw::{c_int, c_void};
use std::os::unix::fs::OpenOptionsExt;
use std::process::{Child, Command, Stdio};

use pyo3::exceptions::{PyOSError, PyRuntimeError, PyTimeoutError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::mj::Mujoco;

// ---------------------------------------------------------------- clock, deadlines, stats

/// CLOCK_MONOTONIC in nanoseconds.
#[allow(clippy::unnecessary_cast)] // time_t and c_long are 32-bit on some targets
pub(crate) fn now_ns() -> i64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: ts is a valid out-pointer; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as i64 * 1_000_000_000 + ts.tv_nsec as i64
}

/// This thread's CPU time in nanoseconds.
#[allow(clippy::unnecessary_cast)]
fn thread_cpu_ns() -> i64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: ts is a valid out-pointer; CLOCK_THREAD_CPUTIME_ID always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as i64 * 1_000_000_000 + ts.tv_nsec as i64
}

/// Sleep until `t_ns` on CLOCK_MONOTONIC (absolute, so a wake-up never drifts the schedule).
pub(crate) fn sleep_until_ns(t_ns: i64) {
    let ts = libc::timespec {
        tv_sec: (t_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (t_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: ts is valid; remain is unused with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, std::ptr::null_mut())
        };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// Sleep until `spin_ns` before `deadline_ns`, then spin to it (the sleep alone overshoots by
/// tens of µs here). The spin is bounded by the deadline. Returns the wake time.
pub(crate) fn wait_until_ns(deadline_ns: i64, spin_ns: i64) -> i64 {
    if deadline_ns - spin_ns > now_ns() {
        sleep_until_ns(deadline_ns - spin_ns);
    }
    loop {
        let t = now_ns();
        if t >= deadline_ns {
            return t;
        }
        std::hint::spin_loop();
    }
}

/// One wake-up of `Deadlines::wait`.
#[derive(Clone, Copy, Debug)]
#[allow(dead_code)] // the floor reads only error_ns; the native bench loop will want the rest
pub(crate) struct Wake {
    pub(crate) deadline_ns: i64,
    pub(crate) woke_ns: i64,
    /// woke - deadline (>= 0).
    pub(crate) error_ns: i64,
    /// Deadlines skipped after this wake-up because it was more than a period late.
    pub(crate) skipped: u64,
}

/// Absolute deadlines every `period_ns` from `start_ns` on CLOCK_MONOTONIC.
///
/// What is counted: a wake-up more than one period after its own deadline is *missed* (it
/// still ran, and its error is a sample like any other). The schedule is then re-anchored to
/// the first deadline of the original grid after the wake-up (the phase is kept); the grid
/// deadlines skipped that way (at or before the late wake-up) had no period of their own and
/// each counts as missed too. So `missed = late_periods + skipped`, and
/// `periods + skipped` = deadlines consumed. A stall of s periods (s > 1) thus counts
/// 1 + floor(s) missed. Periods late by at most one period are only late.
pub(crate) struct Deadlines {
    start_ns: i64,
    period_ns: i64,
    index: i64,
    pub(crate) late_periods: u64,
    pub(crate) skipped: u64,
}

impl Deadlines {
    pub(crate) fn new(start_ns: i64, period_ns: i64) -> Self {
        assert!(period_ns > 0);
        Deadlines { start_ns, period_ns, index: 0, late_periods: 0, skipped: 0 }
    }

    pub(crate) fn period_ns(&self) -> i64 {
        self.period_ns
    }

    /// Deadlines consumed so far (woken or skipped).
    pub(crate) fn consumed(&self) -> i64 {
        self.index
    }

    pub(crate) fn next_deadline_ns(&self) -> i64 {
        self.start_ns + self.index * self.period_ns
    }

    pub(crate) fn missed(&self) -> u64 {
        self.late_periods + self.skipped
    }

    /// Wait for the next deadline (sleep, then spin for the last `spin_ns`) and advance.
    pub(crate) fn wait(&mut self, spin_ns: i64) -> Wake {
        let deadline_ns = self.next_deadline_ns();
        let woke_ns = wait_until_ns(deadline_ns, spin_ns);
        let error_ns = woke_ns - deadline_ns;
        let mut skipped = 0;
        if error_ns > self.period_ns {
            self.late_periods += 1;
            // first grid deadline strictly after the wake-up
            let next = (woke_ns - self.start_ns) / self.period_ns + 1;
            skipped = (next - self.index - 1) as u64;
            self.skipped += skipped;
            self.index = next;
        } else {
            self.index += 1;
        }
        Wake { deadline_ns, woke_ns, error_ns, skipped }
    }
}

/// Samples in nanoseconds, summarised once at the end (preallocate: no allocation in a loop).
pub(crate) struct PeriodStats {
    samples_ns: Vec<i64>,
}

/// Summary of `PeriodStats`. Quantiles are the bench's own rule (hil/benchmark.py):
/// sorted[min(n - 1, floor(q * n))].
#[derive(Clone, Copy, Debug)]
pub(crate) struct Summary {
    pub(crate) n: usize,
    pub(crate) mean_ns: f64,
    pub(crate) min_ns: i64,
    pub(crate) p50_ns: i64,
    pub(crate) p99_ns: i64,
    pub(crate) max_ns: i64,
}

impl PeriodStats {
    pub(crate) fn with_capacity(n: usize) -> Self {
        PeriodStats { samples_ns: Vec::with_capacity(n) }
    }

    pub(crate) fn push(&mut self, ns: i64) {
        self.samples_ns.push(ns);
    }

    pub(crate) fn len(&self) -> usize {
        self.samples_ns.len()
    }

    pub(crate) fn count_over(&self, ns: i64) -> usize {
        self.samples_ns.iter().filter(|&&x| x > ns).count()
    }

    pub(crate) fn quantile(sorted: &[i64], q: f64) -> i64 {
        if sorted.is_empty() {
            return 0;
        }
        sorted[((q * sorted.len() as f64) as usize).min(sorted.len() - 1)]
    }

    /// None when there are no samples.
    pub(crate) fn summary(&self) -> Option<Summary> {
        if self.samples_ns.is_empty() {
            return None;
        }
        let mut s = self.samples_ns.clone();
        s.sort_unstable();
        let n = s.len();
        Some(Summary {
            n,
            mean_ns: s.iter().map(|&x| x as f64).sum::<f64>() / n as f64,
            min_ns: s[0],
            p50_ns: Self::quantile(&s, 0.5),
            p99_ns: Self::quantile(&s, 0.99),
            max_ns: s[n - 1],
        })
    }
}

// ---------------------------------------------------------------- errors

enum FloorError {
    Os(String),
    Timeout(String),
    Runtime(String),
}

impl From<FloorError> for PyErr {
    fn from(e: FloorError) -> PyErr {
        match e {
            FloorError::Os(m) => PyOSError::new_err(m),
            FloorError::Timeout(m) => PyTimeoutError::new_err(m),
            FloorError::Runtime(m) => PyRuntimeError::new_err(m),
        }
    }
}

type FResult<T> = Result<T, FloorError>;

// ---------------------------------------------------------------- frames

const STX: u8 = 0xFD;
const HDR: usize = 10; // STX, len, incompat, compat, seq, sysid, compid, msgid (3)
const REQ_LEN: usize = 74; // HIL_SENSOR-sized
const REQ_MSGID: u32 = 107;
const REQ_CRC_EXTRA: u8 = 108;
const REP_LEN: usize = 53; // reply-sized
const REP_MSGID: u32 = 93;
const REP_CRC_EXTRA: u8 = 47;
const HELLO_INDEX: u32 = u32::MAX; // the peer's "ready" reply

/// X.25 / CRC-16/MCRF4XX step, as MAVLink's crc_accumulate.
fn crc_accumulate(b: u8, crc: u16) -> u16 {
    let mut tmp = b ^ (crc & 0xFF) as u8;
    tmp ^= tmp << 4;
    (crc >> 8) ^ ((tmp as u16) << 8) ^ ((tmp as u16) << 3) ^ ((tmp as u16) >> 4)
}

fn x25(data: &[u8]) -> u16 {
    data.iter().fold(0xFFFF, |c, &b| crc_accumulate(b, c))
}

/// A MAVLink-2-like frame filling `buf`: header, payload (index u32 LE, then a pattern), and
/// the CRC over everything after STX plus a CRC-extra byte, as MAVLink does.
fn build_frame(buf: &mut [u8], msgid: u32, crc_extra: u8, index: u32) {
    let n = buf.len();
    buf[0] = STX;
    buf[1] = (n - HDR - 2) as u8;
    buf[2] = 0;
    buf[3] = 0;
    buf[4] = index as u8;
    buf[5] = 1;
    buf[6] = 1;
    buf[7..10].copy_from_slice(&msgid.to_le_bytes()[..3]);
    buf[HDR..HDR + 4].copy_from_slice(&index.to_le_bytes());
    for (i, b) in buf[HDR + 4..n - 2].iter_mut().enumerate() {
        *b = (index as usize).wrapping_add(i) as u8;
    }
    let crc = crc_accumulate(crc_extra, x25(&buf[1..n - 2]));
    buf[n - 2..].copy_from_slice(&crc.to_le_bytes());
}

/// Checks start byte, length, message id and CRC; returns the frame's index.
fn check_frame(buf: &[u8], msgid: u32, crc_extra: u8) -> Result<u32, String> {
    let n = buf.len();
    if buf[0] != STX {
        return Err(format!("start byte 0x{:02X}, expected 0xFD", buf[0]));
    }
    if buf[1] as usize != n - HDR - 2 {
        return Err(format!("payload length {}, expected {}", buf[1], n - HDR - 2));
    }
    let id = u32::from_le_bytes([buf[7], buf[8], buf[9], 0]);
    if id != msgid {
        return Err(format!("message id {id}, expected {msgid}"));
    }
    let want = crc_accumulate(crc_extra, x25(&buf[1..n - 2]));
    let got = u16::from_le_bytes([buf[n - 2], buf[n - 1]]);
    if got != want {
        return Err(format!("CRC 0x{got:04X}, expected 0x{want:04X}"));
    }
    Ok(u32::from_le_bytes([buf[HDR], buf[HDR + 1], buf[HDR + 2], buf[HDR + 3]]))
}

// ---------------------------------------------------------------- pty I/O

enum ReadErr {
    Timeout,
    Closed,
    Io(std::io::Error),
    Idle(FloorError), // the idle callback's own error (e.g. the peer exited)
}

/// Fill `buf` from `f` by `deadline_ns`. `idle` runs every `IDLE_SLICE_MS` with nothing to read.
const IDLE_SLICE_MS: i64 = 100;

/// With `spin_ns` > 0 it first polls without blocking (yielding the CPU between polls) for up
/// to that long, as the bench's and the FC's lockstep waits do (native/src/wait.rs).
fn read_exact_by(
    f: &mut File,
    buf: &mut [u8],
    deadline_ns: i64,
    idle: &mut dyn FnMut() -> FResult<()>,
    spin_ns: i64,
) -> Result<(), ReadErr> {
    let mut got = 0;
    let spin_until_ns = now_ns() + spin_ns;
    while got < buf.len() {
        let now = now_ns();
        let left_ns = deadline_ns - now;
        if left_ns <= 0 {
            return Err(ReadErr::Timeout);
        }
        let spinning = now < spin_until_ns;
        let slice_ms = if spinning { 0 } else { ((left_ns + 999_999) / 1_000_000).min(IDLE_SLICE_MS) };
        let mut pfd = libc::pollfd { fd: f.as_raw_fd(), events: libc::POLLIN, revents: 0 };
        // SAFETY: one valid pollfd.
        let rc = unsafe { libc::poll(&mut pfd, 1, slice_ms as c_int) };
        if rc == 0 && spinning {
            // SAFETY: sched_yield has no preconditions
            unsafe { libc::sched_yield() };
            continue;
        }
        if rc < 0 {
            let e = std::io::Error::last_os_error();
            if e.kind() == std::io::ErrorKind::Interrupted {
                continue;
            }
            return Err(ReadErr::Io(e));
        }
        if rc == 0 {
            idle().map_err(ReadErr::Idle)?;
            continue;
        }
        if pfd.revents & libc::POLLIN == 0 {
            return Err(ReadErr::Closed); // POLLHUP/POLLERR: the other side closed the pty
        }
        match f.read(&mut buf[got..]) {
            Ok(0) => return Err(ReadErr::Closed),
            Ok(k) => got += k,
            Err(e) if e.raw_os_error() == Some(libc::EIO) => return Err(ReadErr::Closed),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(ReadErr::Io(e)),
        }
    }
    Ok(())
}

/// Open a pty slave in raw mode (cfmakeraw: no echo, no line editing, no CR/LF mapping).
fn open_raw(path: &str) -> FResult<File> {
    let f = OpenOptions::new()
        .read(true)
        .write(true)
        .custom_flags(libc::O_NOCTTY)
        .open(path)
        .map_err(|e| FloorError::Os(format!("{path}: {e}")))?;
    // SAFETY: termios is plain data, filled by tcgetattr before use.
    unsafe {
        let mut t: libc::termios = std::mem::zeroed();
        if libc::tcgetattr(f.as_raw_fd(), &mut t) != 0 {
            return Err(FloorError::Os(format!("{path}: tcgetattr: {}", std::io::Error::last_os_error())));
        }
        libc::cfmakeraw(&mut t);
        if libc::tcsetattr(f.as_raw_fd(), libc::TCSANOW, &t) != 0 {
            return Err(FloorError::Os(format!("{path}: tcsetattr: {}", std::io::Error::last_os_error())));
        }
    }
    Ok(f)
}

/// A new pty: (master, slave path). The master is close-on-exec so the peer never holds it:
/// the peer must see EIO when the caller closes it.
fn open_pty() -> FResult<(File, String)> {
    use std::os::fd::FromRawFd;
    // SAFETY: plain libc calls on an fd we own; ptsname_r writes at most buf.len() bytes.
    unsafe {
        let fd = libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY | libc::O_CLOEXEC);
        if fd < 0 {
            return Err(FloorError::Os(format!("/dev/ptmx: posix_openpt: {}", std::io::Error::last_os_error())));
        }
        let master = File::from_raw_fd(fd);
        if libc::grantpt(fd) != 0 || libc::unlockpt(fd) != 0 {
            return Err(FloorError::Os(format!("/dev/ptmx: grantpt/unlockpt: {}", std::io::Error::last_os_error())));
        }
        let mut buf = [0 as libc::c_char; 128];
        let rc = libc::ptsname_r(fd, buf.as_mut_ptr(), buf.len());
        if rc != 0 {
            return Err(FloorError::Os(format!("/dev/ptmx: ptsname_r: {}", std::io::Error::from_raw_os_error(rc))));
        }
        let path = CStr::from_ptr(buf.as_ptr()).to_string_lossy().into_owned();
        Ok((master, path))
    }
}

// ---------------------------------------------------------------- the echo peer process

/// The echo process, killed and reaped on drop whatever happened.
struct Peer {
    child: Child,
    exe: String,
    pty: String,
}

impl Peer {
    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn who(&self) -> String {
        format!("echo peer (pid {}, {}) on {}", self.pid(), self.exe, self.pty)
    }

    /// Kill (if still running), reap, and return "exit status; stderr tail".
    fn end(&mut self) -> String {
        let _ = self.child.kill();
        let status = self.child.wait().map(|s| s.to_string()).unwrap_or_else(|e| format!("wait failed: {e}"));
        format!("{status}{}", self.stderr_tail())
    }

    fn stderr_tail(&mut self) -> String {
        let Some(mut e) = self.child.stderr.take() else { return String::new() };
        // non-blocking: a child of the peer may still hold the pipe open; what the dead
        // peer wrote is already in the pipe
        // SAFETY: fcntl on a pipe fd we own.
        unsafe {
            let fd = e.as_raw_fd();
            libc::fcntl(fd, libc::F_SETFL, libc::fcntl(fd, libc::F_GETFL) | libc::O_NONBLOCK);
        }
        let mut buf = Vec::new();
        let _ = e.read_to_end(&mut buf); // stops at EOF or EAGAIN, keeping what it read
        let s = String::from_utf8_lossy(&buf);
        let s = s.trim();
        if s.is_empty() {
            return String::new();
        }
        let tail: String = s.chars().rev().take(1500).collect::<Vec<_>>().into_iter().rev().collect();
        format!("; its stderr: {tail}")
    }

    /// An error if the peer has exited (checked while waiting for its reply).
    fn check_alive(&mut self) -> FResult<()> {
        match self.child.try_wait() {
            Ok(None) => Ok(()),
            Ok(Some(status)) => {
                let who = self.who();
                let tail = self.stderr_tail();
                Err(FloorError::Runtime(format!("{who} exited ({status}){tail}")))
            }
            Err(e) => Err(FloorError::Os(format!("{}: waitpid: {e}", self.who()))),
        }
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn spawn_peer(python_exe: &str, pty: &str, spin_ns: i64) -> FResult<Peer> {
    // argv, not string interpolation, for the path; no fork of this (Python) process:
    // std's Command uses posix_spawn here.
    let child = Command::new(python_exe)
        .arg("-c")
        .arg("import sys, hil_core; hil_core.floor_echo_peer(sys.argv[1], spin_s=float(sys.argv[2]))")
        .arg(pty)
        .arg(format!("{}", spin_ns as f64 * 1e-9))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| FloorError::Os(format!("{python_exe}: cannot start the echo peer: {e}")))?;
    Ok(Peer { child, exe: python_exe.to_string(), pty: pty.to_string() })
}

/// The peer's loop: read each request frame from the pty slave, check it, write a reply.
/// Returns the frames answered when the caller closes the pty.
fn echo_loop(path: &str, idle_timeout_ns: i64, max_replies: Option<u64>, spin_ns: i64) -> FResult<u64> {
    let mut f = open_raw(path)?;
    let mut rep = [0u8; REP_LEN];
    build_frame(&mut rep, REP_MSGID, REP_CRC_EXTRA, HELLO_INDEX);
    f.write_all(&rep).map_err(|e| FloorError::Os(format!("{path}: write: {e}")))?;
    let mut req = [0u8; REQ_LEN];
    let mut answered = 0u64;
    loop {
        match read_exact_by(&mut f, &mut req, now_ns() + idle_timeout_ns, &mut || Ok(()), spin_ns) {
            Ok(()) => {}
            Err(ReadErr::Closed) => return Ok(answered),
            Err(ReadErr::Timeout) => {
                return Err(FloorError::Timeout(format!(
                    "{path}: no frame from the caller for {:.1} s",
                    idle_timeout_ns as f64 * 1e-9
                )))
            }
            Err(ReadErr::Io(e)) => return Err(FloorError::Os(format!("{path}: read: {e}"))),
            Err(ReadErr::Idle(e)) => return Err(e),
        }
        let index = check_frame(&req, REQ_MSGID, REQ_CRC_EXTRA)
            .map_err(|m| FloorError::Runtime(format!("{path}: request frame after {answered} answered: {m}")))?;
        if max_replies.is_some_and(|m| answered >= m) {
            continue; // test hook: a peer that falls silent
        }
        build_frame(&mut rep, REP_MSGID, REP_CRC_EXTRA, index);
        match f.write_all(&rep) {
            Ok(()) => answered += 1,
            Err(e) if e.raw_os_error() == Some(libc::EIO) => return Ok(answered),
            Err(e) => return Err(FloorError::Os(format!("{path}: write: {e}"))),
        }
    }
}

/// The echo peer's entry point, run in the separate process `lockstep_floor` starts.
#[pyfunction]
#[pyo3(signature = (pty_path, idle_timeout_s = 5.0, max_replies = None, spin_s = 0.0))]
fn floor_echo_peer(py: Python<'_>, pty_path: &str, idle_timeout_s: f64, max_replies: Option<u64>, spin_s: f64)
                   -> PyResult<u64> {
    if !(idle_timeout_s > 0.0 && idle_timeout_s.is_finite()) {
        return Err(PyValueError::new_err(format!("idle_timeout_s must be > 0, got {idle_timeout_s}")));
    }
    if !(0.0..=0.1).contains(&spin_s) {
        return Err(PyValueError::new_err(format!("spin_s must be in 0..0.1 s, got {spin_s}")));
    }
    let idle_ns = (idle_timeout_s * 1e9) as i64;
    let path = pty_path.to_string();
    Ok(py.detach(move || echo_loop(&path, idle_ns, max_replies, (spin_s * 1e9) as i64))?)
}

// ---------------------------------------------------------------- the lockstep floor

struct LockstepResult {
    period: Summary,
    physics: Summary,
    wall_ns: i64,
    peer_pid: u32,
    pty: String,
    mujoco_version: c_int,
}

#[allow(clippy::too_many_arguments)]
fn lockstep_run(
    lib_path: &str,
    model: usize,
    data: usize,
    substeps: u32,
    periods: u32,
    python_exe: &str,
    reply_timeout_ns: i64,
    startup_timeout_ns: i64,
    spin_ns: i64,
) -> FResult<LockstepResult> {
    let lib = Mujoco::open(lib_path).map_err(FloorError::Os)?;
    let (mj_step, mujoco_version) = (lib.mj_step, lib.version);
    let (mut master, pty) = open_pty()?;
    // raw before the peer exists, so nothing is ever echoed or mapped; held open until the
    // peer has opened its end (a pty with no slave open reads EIO on the master)
    let slave = open_raw(&pty)?;
    let mut peer = spawn_peer(python_exe, &pty, spin_ns)?;
    let mut rep = [0u8; REP_LEN];
    let res = read_exact_by(&mut master, &mut rep, now_ns() + startup_timeout_ns, &mut || peer.check_alive(), 0);
    let who = peer.who();
    match res {
        Ok(()) => {}
        Err(ReadErr::Timeout) => {
            let why = peer.end();
            return Err(FloorError::Timeout(format!(
                "{who}: not ready within {:.1} s ({why})",
                startup_timeout_ns as f64 * 1e-9
            )));
        }
        Err(ReadErr::Idle(e)) => return Err(e),
        Err(ReadErr::Closed) => return Err(FloorError::Runtime(format!("{who}: closed the pty ({})", peer.end()))),
        Err(ReadErr::Io(e)) => return Err(FloorError::Os(format!("{pty} (master): read: {e}"))),
    }
    match check_frame(&rep, REP_MSGID, REP_CRC_EXTRA) {
        Ok(HELLO_INDEX) => {}
        Ok(i) => return Err(FloorError::Runtime(format!("{who}: first frame has index {i}, expected the ready frame"))),
        Err(m) => return Err(FloorError::Runtime(format!("{who}: ready frame: {m}"))),
    }
    drop(slave); // from now on the peer's death shows as HUP/EIO on the master

    let (m, d) = (model as *const c_void, data as *mut c_void);
    let mut period = PeriodStats::with_capacity(periods as usize);
    let mut physics = PeriodStats::with_capacity(periods as usize);
    let mut req = [0u8; REQ_LEN];
    let t_start = now_ns();
    for i in 0..periods {
        let t0 = now_ns();
        for _ in 0..substeps {
            // SAFETY: the caller passes a live mjModel/mjData pair of this library's version.
            unsafe { mj_step(m, d) };
        }
        let t1 = now_ns();
        build_frame(&mut req, REQ_MSGID, REQ_CRC_EXTRA, i);
        // 74 bytes into an idle pty buffer: this write does not block
        if let Err(e) = master.write_all(&req) {
            return Err(FloorError::Os(format!("{pty} (master): write of frame {i}: {e} ({who}: {})", peer.end())));
        }
        match read_exact_by(&mut master, &mut rep, now_ns() + reply_timeout_ns, &mut || peer.check_alive(), spin_ns) {
            Ok(()) => {}
            Err(ReadErr::Timeout) => {
                let why = peer.end();
                return Err(FloorError::Timeout(format!(
                    "{who}: no reply to frame {i} within {:.1} s ({why})",
                    reply_timeout_ns as f64 * 1e-9
                )));
            }
            Err(ReadErr::Idle(e)) => return Err(e),
            Err(ReadErr::Closed) => {
                return Err(FloorError::Runtime(format!("{who}: closed the pty at frame {i} ({})", peer.end())))
            }
            Err(ReadErr::Io(e)) => return Err(FloorError::Os(format!("{pty} (master): read: {e}"))),
        }
        match check_frame(&rep, REP_MSGID, REP_CRC_EXTRA) {
            Ok(j) if j == i => {}
            Ok(j) => return Err(FloorError::Runtime(format!("{who}: reply for frame {j} to frame {i}"))),
            Err(msg) => return Err(FloorError::Runtime(format!("{who}: reply to frame {i}: {msg}"))),
        }
        let t2 = now_ns();
        period.push(t2 - t0);
        physics.push(t1 - t0);
    }
    let wall_ns = now_ns() - t_start;

    // a clean end: closing the master makes the peer read EIO and exit 0
    drop(master);
    let end_by = now_ns() + 2_000_000_000;
    loop {
        match peer.child.try_wait() {
            Ok(Some(s)) if s.success() => break,
            Ok(Some(s)) => {
                let tail = peer.stderr_tail();
                return Err(FloorError::Runtime(format!("{who}: exited ({s}) at the end of the run{tail}")));
            }
            Ok(None) if now_ns() < end_by => std::thread::sleep(std::time::Duration::from_millis(2)),
            Ok(None) => {
                return Err(FloorError::Timeout(format!(
                    "{who}: still running 2 s after the pty closed ({})",
                    peer.end()
                )))
            }
            Err(e) => return Err(FloorError::Os(format!("{who}: waitpid: {e}"))),
        }
    }
    let peer_pid = peer.pid();
    drop(peer);
    Ok(LockstepResult {
        period: period.summary().expect("periods >= 1"),
        physics: physics.summary().expect("periods >= 1"),
        wall_ns,
        peer_pid,
        pty,
        mujoco_version,
    })
}

/// The lockstep floor: `periods` periods of `substeps` mj_step calls on (model, data) plus a
/// 74-byte frame to an echo process over a pty and its 53-byte reply. One period is
/// `control_period_s` of sim time, for the real-time factor. `data` is stepped: pass a copy.
#[pyfunction]
#[pyo3(signature = (libmujoco_path, model_addr, data_addr, substeps, periods, python_exe, control_period_s,
                    reply_timeout_s = 2.0, startup_timeout_s = 10.0, spin_s = 0.0))]
#[allow(clippy::too_many_arguments)]
fn lockstep_floor<'py>(
    py: Python<'py>,
    libmujoco_path: &str,
    model_addr: usize,
    data_addr: usize,
    substeps: u32,
    periods: u32,
    python_exe: &str,
    control_period_s: f64,
    reply_timeout_s: f64,
    startup_timeout_s: f64,
    spin_s: f64,
) -> PyResult<Bound<'py, PyDict>> {
    if !(0.0..=0.1).contains(&spin_s) {
        return Err(PyValueError::new_err(format!("spin_s must be in 0..0.1 s, got {spin_s}")));
    }
    if model_addr == 0 || data_addr == 0 {
        return Err(PyValueError::new_err("model_addr and data_addr must be live mjModel/mjData addresses, got 0"));
    }
    if substeps == 0 || periods == 0 {
        return Err(PyValueError::new_err(format!("substeps and periods must be >= 1, got {substeps}, {periods}")));
    }
    for (name, v) in [("control_period_s", control_period_s), ("reply_timeout_s", reply_timeout_s),
                      ("startup_timeout_s", startup_timeout_s)] {
        if !(v > 0.0 && v.is_finite()) {
            return Err(PyValueError::new_err(format!("{name} must be > 0, got {v}")));
        }
    }
    let (lib, exe) = (libmujoco_path.to_string(), python_exe.to_string());
    let r = py.detach(move || {
        lockstep_run(&lib, model_addr, data_addr, substeps, periods, &exe,
                     (reply_timeout_s * 1e9) as i64, (startup_timeout_s * 1e9) as i64, (spin_s * 1e9) as i64)
    })?;
    let us = |ns: f64| ns * 1e-3;
    let d = PyDict::new(py);
    d.set_item("periods", r.period.n)?;
    d.set_item("substeps", substeps)?;
    d.set_item("control_period_s", control_period_s)?;
    d.set_item("period_us_p50", us(r.period.p50_ns as f64))?;
    d.set_item("period_us_p99", us(r.period.p99_ns as f64))?;
    d.set_item("period_us_max", us(r.period.max_ns as f64))?;
    d.set_item("period_us_min", us(r.period.min_ns as f64))?;
    d.set_item("period_us_mean", us(r.period.mean_ns))?;
    d.set_item("physics_us_mean", us(r.physics.mean_ns))?;
    d.set_item("physics_us_p50", us(r.physics.p50_ns as f64))?;
    d.set_item("link_us_mean", us(r.period.mean_ns - r.physics.mean_ns))?;
    d.set_item("wall_s", r.wall_ns as f64 * 1e-9)?;
    // sim seconds per wall second: each period is control_period_s of sim
    d.set_item("rtf", r.period.n as f64 * control_period_s / (r.wall_ns as f64 * 1e-9))?;
    d.set_item("rtf_physics", control_period_s / (r.physics.mean_ns * 1e-9))?;
    d.set_item("peer_pid", r.peer_pid)?;
    d.set_item("pty", r.pty)?;
    d.set_item("mujoco_version", r.mujoco_version)?;
    d.set_item("spin_s", spin_s)?;
    Ok(d)
}

// ---------------------------------------------------------------- the real-time floor

/// Ask for SCHED_FIFO for the calling thread; returns (policy in effect, why not FIFO).
fn set_fifo(priority: c_int) -> (String, Option<String>) {
    // SAFETY: pthread_self is always valid; sched_param is plain data.
    unsafe {
        let p = libc::sched_param { sched_priority: priority };
        let rc = libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &p);
        let note = (rc != 0).then(|| format!("SCHED_FIFO refused: {}", std::io::Error::from_raw_os_error(rc)));
        (current_policy(), note)
    }
}

fn current_policy() -> String {
    // SAFETY: out-pointers to plain data.
    unsafe {
        let mut pol: c_int = 0;
        let mut p: libc::sched_param = std::mem::zeroed();
        libc::pthread_getschedparam(libc::pthread_self(), &mut pol, &mut p);
        match pol {
            libc::SCHED_FIFO => "SCHED_FIFO".into(),
            libc::SCHED_RR => "SCHED_RR".into(),
            libc::SCHED_OTHER => "SCHED_OTHER".into(),
            other => format!("policy {other}"),
        }
    }
}

struct RealtimeResult {
    errors: PeriodStats,
    deadlines: Deadlines,
    policy: String,
    note: Option<String>,
    wall_ns: i64,
    cpu_ns: i64,
}

fn realtime_run(period_ns: i64, n_deadlines: i64, spin_ns: i64, fifo: bool, priority: c_int) -> RealtimeResult {
    let (policy, note) = if fifo { set_fifo(priority) } else { (current_policy(), None) };
    let mut errors = PeriodStats::with_capacity(n_deadlines as usize);
    let start = now_ns();
    let cpu0 = thread_cpu_ns();
    let mut deadlines = Deadlines::new(start + period_ns, period_ns);
    while deadlines.consumed() < n_deadlines {
        let w = deadlines.wait(spin_ns);
        errors.push(w.error_ns);
    }
    RealtimeResult { errors, deadlines, policy, note, wall_ns: now_ns() - start, cpu_ns: thread_cpu_ns() - cpu0 }
}

/// The real-time floor: an empty loop at `rate_hz` on absolute CLOCK_MONOTONIC deadlines for
/// `duration_s`, sleeping until `spin_s` before each deadline and spinning to it, in its own
/// native thread (SCHED_FIFO at `priority` if `fifo` and allowed). Error = wake - deadline;
/// missed deadlines as counted by `Deadlines` (late by more than a period, plus the skipped).
#[pyfunction]
#[pyo3(signature = (rate_hz, duration_s, spin_s = 0.0002, fifo = true, priority = 50))]
fn realtime_floor<'py>(
    py: Python<'py>,
    rate_hz: f64,
    duration_s: f64,
    spin_s: f64,
    fifo: bool,
    priority: i32,
) -> PyResult<Bound<'py, PyDict>> {
    if !(rate_hz > 0.0 && rate_hz.is_finite()) {
        return Err(PyValueError::new_err(format!("rate_hz must be > 0, got {rate_hz}")));
    }
    if !(duration_s > 0.0 && duration_s <= 3600.0) {
        return Err(PyValueError::new_err(format!("duration_s must be in (0, 3600], got {duration_s}")));
    }
    if !(spin_s >= 0.0 && spin_s < 1.0 / rate_hz) {
        return Err(PyValueError::new_err(format!("spin_s must be in [0, 1/rate_hz), got {spin_s}")));
    }
    if !(1..=99).contains(&priority) {
        return Err(PyValueError::new_err(format!("priority must be in 1..=99, got {priority}")));
    }
    let period_ns = (1e9 / rate_hz).round() as i64;
    let n = ((duration_s * rate_hz).round() as i64).max(1);
    let spin_ns = (spin_s * 1e9) as i64;
    let r = py.detach(move || {
        std::thread::Builder::new()
            .name("hil-rt-floor".into())
            .spawn(move || realtime_run(period_ns, n, spin_ns, fifo, priority))
            .map_err(|e| FloorError::Os(format!("cannot start the real-time floor thread: {e}")))?
            .join()
            .map_err(|_| FloorError::Runtime("the real-time floor thread panicked".into()))
    })?;
    let s = r.errors.summary().expect("n >= 1");
    let ms = |ns: i64| ns as f64 * 1e-6;
    let d = PyDict::new(py);
    d.set_item("periods", r.errors.len())?;
    d.set_item("deadlines", r.deadlines.consumed())?;
    d.set_item("rate_hz", 1e9 / r.deadlines.period_ns() as f64)?;
    d.set_item("spin_s", spin_s)?;
    d.set_item("wall_s", r.wall_ns as f64 * 1e-9)?;
    d.set_item("err_p50_ms", ms(s.p50_ns))?;
    d.set_item("err_p99_ms", ms(s.p99_ns))?;
    d.set_item("err_max_ms", ms(s.max_ns))?;
    d.set_item("err_mean_ms", s.mean_ns * 1e-6)?;
    d.set_item("missed", r.deadlines.missed())?;
    d.set_item("late_periods", r.deadlines.late_periods)?;
    d.set_item("skipped", r.deadlines.skipped)?;
    d.set_item("late_1ms", r.errors.count_over(1_000_000))?;
    d.set_item("policy", r.policy)?;
    d.set_item("policy_note", r.note)?;
    // the loop's own CPU a period: its wake-ups (and its spin, if any), nothing else
    d.set_item("cpu_us_per_period", r.cpu_ns as f64 * 1e-3 / r.errors.len().max(1) as f64)?;
    Ok(d)
}

/// CRC-16/MCRF4XX (MAVLink's X.25) of `data`, without a CRC-extra byte: for tests.
#[pyfunction]
fn floor_x25_crc(data: &[u8]) -> u16 {
    x25(data)
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(lockstep_floor, m)?)?;
    m.add_function(wrap_pyfunction!(realtime_floor, m)?)?;
    m.add_function(wrap_pyfunction!(floor_echo_peer, m)?)?;
    m.add_function(wrap_pyfunction!(floor_x25_crc, m)?)?;
    Ok(())
}
