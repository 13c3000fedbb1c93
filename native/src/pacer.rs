//! Real-time pacing: a native thread writes each period's frames to the link at the period's
//! absolute deadline, and keeps the period statistics.
//!
//! Python prepares a period (sensors, frames) ahead of its deadline and hands the bytes over;
//! this thread sleeps on `clock_nanosleep(TIMER_ABSTIME)` until shortly before the deadline,
//! spins to it and writes, without the GIL. So a pause of the Python process shorter than
//! the slack before the deadline leaves no trace on the wire, and the period error measured
//! here is the error of the write itself.
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use pyo3::exceptions::{PyOSError, PyTimeoutError, PyValueError};
use pyo3::prelude::*;

use crate::floor::{now_ns, wait_until_ns};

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

struct Shared {
    queue: Mutex<VecDeque<Item>>,
    queued: Condvar,
    done: Mutex<Done>,
    written: Condvar,
    stop: AtomicBool,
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

fn run(shared: Arc<Shared>, fd: i32, period_ns: i64, spin_ns: i64) {
    loop {
        let item = {
            let mut q = shared.queue.lock().unwrap();
            loop {
                if let Some(it) = q.pop_front() {
                    break it;
                }
                if shared.stop.load(Ordering::Relaxed) {
                    return;
                }
                q = shared.queued.wait_timeout(q, Duration::from_millis(100)).unwrap().0;
            }
        };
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

/// Writes frames to one link's fd at absolute CLOCK_MONOTONIC deadlines, from a native thread.
#[pyclass(module = "hil_core")]
pub struct DeadlineWriter {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    next_seq: u64,
    #[pyo3(get)]
    policy: String,
    #[pyo3(get)]
    name: String,
}

#[pymethods]
impl DeadlineWriter {
    /// `fd`: the link's file descriptor (kept open by the link); `period_s`: the control period,
    /// for counting missed deadlines; `fifo`: ask for SCHED_FIFO (root or CAP_SYS_NICE).
    #[new]
    #[pyo3(signature = (fd, period_s, name="link", spin_s=0.0002, fifo=true, priority=50))]
    fn new(fd: i32, period_s: f64, name: &str, spin_s: f64, fifo: bool, priority: i32) -> PyResult<Self> {
        if fd < 0 || !(period_s > 0.0) || !(spin_s >= 0.0) {
            return Err(PyValueError::new_err(format!(
                "DeadlineWriter {name}: need fd >= 0, period_s > 0, spin_s >= 0 (got {fd}, {period_s}, {spin_s})")));
        }
        let shared = Arc::new(Shared {
            queue: Mutex::new(VecDeque::new()),
            queued: Condvar::new(),
            done: Mutex::new(Done::default()),
            written: Condvar::new(),
            stop: AtomicBool::new(false),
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
        Ok(DeadlineWriter { shared, thread: Some(thread), next_seq: 0, policy, name: name.to_string() })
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
        self.shared.queued.notify_one();
        Ok(self.next_seq)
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
        self.shared.queued.notify_all();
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
        self.shared.queued.notify_all();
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
