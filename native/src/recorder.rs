//! The run's MCAP writer on a thread of its own (the `mcap` crate, LZ4 chunks: zstd's C library added ~25 s to a fresh build).
//!
//! The period hands each record over with one call that copies its bytes into a queue and
//! returns: chunking, compression and the file writes happen on the writer thread, without
//! the GIL. Records keep the order they were handed over in, so the same inputs give the same
//! file. A write that fails (ENOSPC, EFBIG, EIO) stops the writer; the next call raises
//! OSError with its errno, and every chunk flushed before is complete in the file.
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{channel, Sender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use mcap::records::{MessageHeader, Metadata};
use mcap::{Attachment, Compression, McapError, WriteOptions, Writer};
use pyo3::exceptions::{PyOSError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyBytes;

enum Cmd {
    Schema { id: u16, name: String, encoding: String, data: Vec<u8> },
    Channel { id: u16, schema_id: u16, topic: String, encoding: String },
    Metadata { name: String, map: BTreeMap<String, String> },
    Attachment { name: String, media_type: String, data: Vec<u8> },
    Message { channel_id: u16, sequence: u32, time_ns: u64, data: Vec<u8> },
    Flush { time_ns: u64 },
    Finish,
}

// Records go to the thread in batches: waking a thread costs a futex call (~5-20 us on this
// VM), more than queuing a record, so the period wakes the writer once per BATCH records.
const BATCH: usize = 128;

#[derive(Default)]
struct Shared {
    failed: AtomicBool,
    error: Mutex<Option<(i32, String)>>,
    flushed_ns: AtomicU64,    // sim time of the last chunk known to be in the file
    messages: AtomicU64,      // written by the thread
}

fn errno_of(e: &McapError) -> (i32, String) {
    match e {
        McapError::Io(io) => match io.raw_os_error() {
            Some(n) => (n, strerror(n)),
            None => (libc::EIO, io.to_string()),
        },
        other => (libc::EIO, other.to_string()),
    }
}

/// The C library's text for an errno, as Python's OSError gives it ("No space left on device").
fn strerror(n: i32) -> String {
    // SAFETY: strerror returns a pointer to a NUL-terminated string owned by the C library
    unsafe { std::ffi::CStr::from_ptr(libc::strerror(n)) }.to_string_lossy().into_owned()
}

type FileWriter = Writer<BufWriter<File>>;

fn apply(w: &mut FileWriter, cmd: Cmd, shared: &Shared) -> Result<(), McapError> {
    match cmd {
        Cmd::Schema { id, name, encoding, data } => {
            w.add_schema_with_id(id, &name, &encoding, &data)?;
        }
        Cmd::Channel { id, schema_id, topic, encoding } => {
            w.add_channel_with_id(id, schema_id, &topic, &encoding, &BTreeMap::new())?;
        }
        Cmd::Metadata { name, map } => w.write_metadata(&Metadata { name, metadata: map })?,
        Cmd::Attachment { name, media_type, data } => {
            w.attach(&Attachment { log_time: 0, create_time: 0, name, media_type, data: data.into() })?
        }
        Cmd::Message { channel_id, sequence, time_ns, data } => {
            let header = MessageHeader { channel_id, sequence, log_time: time_ns, publish_time: time_ns };
            w.write_to_known_channel(&header, &data)?;
            shared.messages.fetch_add(1, Ordering::Relaxed);
        }
        Cmd::Flush { time_ns } => {
            w.flush()?;
            shared.flushed_ns.store(time_ns, Ordering::Release);
        }
        Cmd::Finish => {
            w.finish()?;
        }
    }
    Ok(())
}

/// MCAP writer fed without blocking; close() finishes the summary and joins the thread.
#[pyclass(module = "hil_core")]
pub struct McapWriter {
    tx: Option<Sender<Vec<Cmd>>>,
    batch: Vec<Cmd>,
    thread: Option<JoinHandle<()>>,
    shared: Arc<Shared>,
    sequence: Vec<u32>,
    path: String,
}

impl McapWriter {
    /// Queue a record; hand the batch to the thread when it is full or when `now`.
    fn send(&mut self, cmd: Cmd, now: bool) -> PyResult<()> {
        self.check()?;
        let Some(tx) = &self.tx else {
            return Err(PyValueError::new_err(format!("{}: the recording is closed", self.path)));
        };
        self.batch.push(cmd);
        if now || self.batch.len() >= BATCH {
            let batch = std::mem::replace(&mut self.batch, Vec::with_capacity(BATCH));
            tx.send(batch).map_err(|_| PyOSError::new_err((libc::EIO, format!("{}: writer thread gone", self.path))))?;
        }
        Ok(())
    }

    fn finish(&mut self) {
        if let Some(tx) = self.tx.take() {
            let mut batch = std::mem::take(&mut self.batch);
            batch.push(Cmd::Finish);
            let _ = tx.send(batch);
        }
    }

    fn check(&self) -> PyResult<()> {
        if self.shared.failed.load(Ordering::Acquire) {
            let (errno, text) = self.shared.error.lock().unwrap().clone().unwrap_or((libc::EIO, "failed".into()));
            return Err(PyOSError::new_err((errno, text)));
        }
        Ok(())
    }
}

#[pymethods]
impl McapWriter {
    /// Open `path` (truncating it), write the MCAP header, start the writer thread.
    #[new]
    #[pyo3(signature = (path, chunk_size, library, profile = String::new()))]
    fn new(path: String, chunk_size: u64, library: String, profile: String) -> PyResult<Self> {
        let file = File::create(&path).map_err(|e| {
            let (errno, text) = errno_of(&McapError::Io(e));
            PyOSError::new_err((errno, text))
        })?;
        let opts = WriteOptions::new()
            .compression(Some(Compression::Lz4))
            .chunk_size(Some(chunk_size))
            .library(library)
            .profile(profile);
        let mut writer = opts.create(BufWriter::with_capacity(1 << 20, file)).map_err(|e| {
            let (errno, text) = errno_of(&e);
            PyOSError::new_err((errno, text))
        })?;
        let (tx, rx) = channel::<Vec<Cmd>>();
        let shared = Arc::new(Shared::default());
        let sh = shared.clone();
        let thread = std::thread::Builder::new()
            .name("hil-mcap".into())
            .spawn(move || {
                'run: while let Ok(batch) = rx.recv() {
                    for cmd in batch {
                        let finish = matches!(cmd, Cmd::Finish);
                        if !sh.failed.load(Ordering::Relaxed) {
                            if let Err(e) = apply(&mut writer, cmd, &sh) {
                                *sh.error.lock().unwrap() = Some(errno_of(&e));
                                sh.failed.store(true, Ordering::Release);
                            }
                        }
                        if finish {
                            break 'run;
                        }
                    }
                }
                // every way out of the object (close, drop) queues a Finish last; dropping the
                // Writer then only closes the file
            })
            .map_err(|e| PyOSError::new_err((libc::EAGAIN, format!("{path}: cannot start the writer thread: {e}"))))?;
        Ok(Self { tx: Some(tx), batch: Vec::with_capacity(BATCH), thread: Some(thread), shared, sequence: Vec::new(), path })
    }

    /// Register a schema under a caller-chosen id (>= 1).
    fn add_schema(&mut self, id: u16, name: String, encoding: String, data: Vec<u8>) -> PyResult<()> {
        if id == 0 {
            return Err(PyValueError::new_err("MCAP schema id 0 means 'no schema'"));
        }
        self.send(Cmd::Schema { id, name, encoding, data }, false)
    }

    /// Register a channel under a caller-chosen id; schema_id 0 for none.
    fn add_channel(&mut self, id: u16, schema_id: u16, topic: String, encoding: String) -> PyResult<()> {
        if self.sequence.len() <= id as usize {
            self.sequence.resize(id as usize + 1, 0);
        }
        self.send(Cmd::Channel { id, schema_id, topic, encoding }, false)
    }

    fn add_metadata(&mut self, name: String, map: BTreeMap<String, String>) -> PyResult<()> {
        self.send(Cmd::Metadata { name, map }, false)
    }

    fn add_attachment(&mut self, name: String, media_type: String, data: Vec<u8>) -> PyResult<()> {
        self.send(Cmd::Attachment { name, media_type, data }, false)
    }

    /// Queue one message (its sequence number counts per channel); returns at once.
    fn write(&mut self, channel_id: u16, time_ns: u64, data: &[u8]) -> PyResult<()> {
        let Some(seq) = self.sequence.get_mut(channel_id as usize) else {
            return Err(PyValueError::new_err(format!("{}: MCAP channel {channel_id} was never added", self.path)));
        };
        let sequence = *seq;
        *seq = sequence.wrapping_add(1);
        self.send(Cmd::Message { channel_id, sequence, time_ns, data: data.to_vec() }, false)
    }

    /// A message of flat doubles, packed here by `layout` (no Python bytes in between).
    fn write_doubles(&mut self, channel_id: u16, time_ns: u64, layout: PyRef<'_, DoublesLayout>, values: Vec<f64>)
        -> PyResult<()> {
        let mut data = Vec::new();
        layout.pack_into(&values, &mut data)
            .map_err(|e| PyValueError::new_err(format!("{}: MCAP channel {channel_id}: {e}", self.path)))?;
        let Some(seq) = self.sequence.get_mut(channel_id as usize) else {
            return Err(PyValueError::new_err(format!("{}: MCAP channel {channel_id} was never added", self.path)));
        };
        let sequence = *seq;
        *seq = sequence.wrapping_add(1);
        self.send(Cmd::Message { channel_id, sequence, time_ns, data }, false)
    }

    /// Close the open chunk (queued like a message): at most what follows it can be lost.
    fn flush(&mut self, time_ns: u64) -> PyResult<()> {
        self.send(Cmd::Flush { time_ns }, true)
    }

    /// Sim time (ns) of the last chunk the thread has put in the file.
    #[getter]
    fn flushed_ns(&self) -> u64 {
        self.shared.flushed_ns.load(Ordering::Acquire)
    }

    #[getter]
    fn messages_written(&self) -> u64 {
        self.shared.messages.load(Ordering::Relaxed)
    }

    /// (errno, text) of the write that failed, or None.
    #[getter]
    fn error(&self) -> Option<(i32, String)> {
        self.shared.error.lock().unwrap().clone()
    }

    /// Finish the summary, wait for the thread, raise OSError if any write failed.
    fn close(&mut self, py: Python<'_>) -> PyResult<()> {
        self.finish();
        if let Some(t) = self.thread.take() {
            py.detach(move || {
                let _ = t.join();
            });
        }
        self.check()
    }
}

impl Drop for McapWriter {
    fn drop(&mut self) {
        self.finish();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The protobuf wire encoding of one of the recording's all-double messages, every field
/// present (hil/recorder.py PROTO_MESSAGES): field k (from 1) of width 1 is tag (k<<3)|1 and a
/// little-endian double; wider fields are packed, as proto3 writes repeated doubles: tag
/// (k<<3)|2, the length in bytes, the doubles. Any protobuf decoder reads it
/// (tests/test_recorder_codec.py checks against protobuf's own).
#[pyclass(module = "hil_core", frozen)]
pub struct DoublesLayout {
    widths: Vec<usize>,
    #[pyo3(get)]
    width: usize,
}

impl DoublesLayout {
    fn pack_into(&self, values: &[f64], out: &mut Vec<u8>) -> Result<(), String> {
        if values.len() != self.width {
            return Err(format!("{} values for a layout of {}", values.len(), self.width));
        }
        out.reserve(self.width * 8 + 2 * self.widths.len());
        let mut i = 0;
        for (k, &n) in self.widths.iter().enumerate() {
            let number = (k + 1) as u8;
            if n == 1 {
                out.push((number << 3) | 1);
            } else {
                out.extend_from_slice(&[(number << 3) | 2, (8 * n) as u8]);
            }
            for v in &values[i..i + n] {
                out.extend_from_slice(&v.to_le_bytes());
            }
            i += n;
        }
        Ok(())
    }
}

#[pymethods]
impl DoublesLayout {
    /// `widths`: the number of doubles of each field, in field-number order.
    #[new]
    fn new(widths: Vec<usize>) -> PyResult<Self> {
        // one-byte tags and lengths: field numbers below 16, fields below 16 doubles
        if widths.is_empty() || widths.len() >= 16 || widths.iter().any(|&n| n == 0 || 8 * n >= 128) {
            return Err(PyValueError::new_err(format!(
                "DoublesLayout: need 1-15 fields of 1-15 doubles each, got {widths:?}")));
        }
        let width = widths.iter().sum();
        Ok(DoublesLayout { widths, width })
    }

    /// The message's bytes from its flat doubles, in field order.
    fn pack<'py>(&self, py: Python<'py>, values: Vec<f64>) -> PyResult<Bound<'py, PyBytes>> {
        let mut out = Vec::new();
        self.pack_into(&values, &mut out).map_err(|e| PyValueError::new_err(format!("DoublesLayout: {e}")))?;
        Ok(PyBytes::new(py, &out))
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<McapWriter>()?;
    m.add_class::<DoublesLayout>()?;
    Ok(())
}
