//! Waiting for a link to become readable, the lockstep way: spin first, then sleep, while
//! spinning pays.
//!
//! In lockstep the bench and the FC take turns: each waits for the other's frame, which comes
//! within a few hundred µs. Sleeping in `poll` for it costs a wake-up, and on this VM a vCPU that
//! went idle comes back slowly, with cold caches: a lockstep period took 350-500 µs sleeping and
//! 270-360 µs spinning (docs/benchmark.md). So a `Waiter` polls without blocking for up to
//! `spin_s`, yielding the CPU on each turn, and only then blocks.
//!
//! On a loaded machine spinning is the wrong thing: the spinner takes CPU time its peer needs
//! (with two busy loops on two cores a period took 3.9 ms spinning and 0.33 ms sleeping). The
//! thread's own run-queue delay says which case this is: the waiter reads it
//! (/proc/thread-self/schedstat) every WINDOW_SPINNING waits while it spins, and a window with
//! more than LOADED_NS of delay a wait stops the spinning for a number of WINDOW_SLEEPING
//! windows that doubles with each failed try (up to MAX_BACKOFF), after which it tries again.
//! Without that file it never spins. Real time never spins here: its waits are the deadline
//! writer's (native/src/pacer.rs).
use std::time::{Duration, Instant};

use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

/// waits between reads of the run-queue delay: short while spinning, so that a spin that hurts
/// stops within a few periods
const WINDOW_SPINNING: u32 = 8;
const WINDOW_SLEEPING: u32 = 64;
/// mean run-queue delay a wait, over a window, above which spinning is taking a peer's CPU
/// (idle: ~5-20 µs; two busy loops and a spinner on two cores: ~3.4 ms)
const LOADED_NS: u64 = 200_000;
const MAX_BACKOFF: u32 = 256;

fn poll_in(fd: i32, timeout_ms: i32) -> bool {
    let mut p = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
    // SAFETY: p is one valid pollfd
    let n = unsafe { libc::poll(&mut p, 1, timeout_ms) };
    n > 0 && p.revents != 0 // readable, or an error or hang-up that the read will report
}

/// Readable within `limit` (None: no limit), polling without blocking for up to `spin` of it.
fn spin_then_poll(fd: i32, limit: Option<Duration>, spin: Duration) -> bool {
    let start = Instant::now();
    let spin = spin.min(limit.unwrap_or(Duration::MAX));
    loop {
        if poll_in(fd, 0) {
            return true;
        }
        if start.elapsed() >= spin {
            break;
        }
        // SAFETY: sched_yield has no preconditions
        unsafe { libc::sched_yield() };
    }
    let ms = match limit {
        None => -1,
        Some(l) => l.saturating_sub(start.elapsed()).as_micros().div_ceil(1000).min(i32::MAX as u128) as i32,
    };
    ms != 0 && poll_in(fd, ms)
}

fn check(fd: i32, timeout_s: Option<f64>) -> PyResult<()> {
    if fd < 0 || timeout_s.is_some_and(|t| !(t >= 0.0)) {
        return Err(PyValueError::new_err(format!(
            "wait: fd {fd}, timeout_s {timeout_s:?}: need an open fd and a timeout >= 0")));
    }
    Ok(())
}

/// True when `fd` is readable (or has failed: the read says how) within `timeout_s` (None: no
/// limit), sleeping in poll; the GIL released. An interrupted wait returns False.
#[pyfunction]
#[pyo3(signature = (fd, timeout_s))]
fn wait_readable(py: Python<'_>, fd: i32, timeout_s: Option<f64>) -> PyResult<bool> {
    check(fd, timeout_s)?;
    Ok(py.detach(|| spin_then_poll(fd, timeout_s.map(Duration::from_secs_f64), Duration::ZERO)))
}

/// ns this thread has waited on a run queue (the second field of its schedstat).
fn run_delay_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().nth(1)?.parse().ok()
}

/// Waits on file descriptors for one thread; spins up to `spin_s` first while that pays.
#[pyclass(module = "hil_core")]
pub struct Waiter {
    spin: Duration,
    spinning: bool,
    waits: u32,
    window_start_ns: Option<u64>,
    backoff: u32,
    /// windows left before spinning is tried again
    idle_windows: u32,
    /// waits that spun first, and waits that went straight to sleep
    #[pyo3(get)]
    waits_spun: u64,
    #[pyo3(get)]
    waits_slept: u64,
}

impl Waiter {
    /// Waits in the current window.
    fn window(&self) -> u32 {
        if self.spinning { WINDOW_SPINNING } else { WINDOW_SLEEPING }
    }

    fn end_of_window(&mut self) {
        let now = run_delay_ns();
        let delay = match (self.window_start_ns, now) {
            (Some(a), Some(b)) => Some(b.saturating_sub(a) / self.window() as u64),
            _ => None,
        };
        self.window_start_ns = now;
        if self.spinning {
            if delay.is_none_or(|d| d > LOADED_NS) {
                self.spinning = false;
                self.idle_windows = self.backoff;
                self.backoff = (self.backoff * 2).min(MAX_BACKOFF);
            } else {
                self.backoff = 1;
            }
        } else if now.is_some() {
            self.idle_windows = self.idle_windows.saturating_sub(1);
            self.spinning = self.idle_windows == 0;
        }
    }
}

#[pymethods]
impl Waiter {
    #[new]
    #[pyo3(signature = (spin_s=0.0))]
    fn new(spin_s: f64) -> PyResult<Self> {
        if !(0.0..=0.1).contains(&spin_s) {
            return Err(PyValueError::new_err(format!("Waiter: spin_s {spin_s} must be in 0..0.1 s")));
        }
        let spin = Duration::from_secs_f64(spin_s);
        let start = run_delay_ns();
        Ok(Waiter { spin, spinning: !spin.is_zero() && start.is_some(), waits: 0, window_start_ns: start, backoff: 1,
                    idle_windows: 0, waits_spun: 0, waits_slept: 0 })
    }

    /// As `wait_readable`, spinning first while that pays. One thread's: `&mut` for the wait.
    #[pyo3(signature = (fd, timeout_s))]
    fn wait(&mut self, py: Python<'_>, fd: i32, timeout_s: Option<f64>) -> PyResult<bool> {
        check(fd, timeout_s)?;
        let spin = if self.spinning { self.spin } else { Duration::ZERO };
        if self.spinning {
            self.waits_spun += 1;
        } else {
            self.waits_slept += 1;
        }
        let ready = py.detach(|| spin_then_poll(fd, timeout_s.map(Duration::from_secs_f64), spin));
        if !self.spin.is_zero() {
            self.waits += 1;
            if self.waits == self.window() {
                self.waits = 0;
                self.end_of_window();
            }
        }
        Ok(ready)
    }

    /// Whether the next waits spin.
    #[getter]
    fn spinning(&self) -> bool {
        self.spinning
    }

    /// The share of its waits, %, that spun before sleeping (NaN before the first).
    #[getter]
    fn spun_pct(&self) -> f64 {
        let n = self.waits_spun + self.waits_slept;
        if n == 0 { f64::NAN } else { 100.0 * self.waits_spun as f64 / n as f64 }
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(wait_readable, m)?)?;
    m.add_class::<Waiter>()
}
