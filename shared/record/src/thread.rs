//! The recorder thread: the only writer of a node's MCAP file. Loops hand it records over a
//! channel, so neither disk I/O nor JSON encoding runs in a control or send loop, and a
//! record the thread can no longer take is counted, never silently lost.
//!
//! A payload is anything that becomes JSON in the recorder thread ([`RecordPayload`]): a
//! `serde_json::Value`, or a node's own typed record that is cheap to move.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use crate::{RecordError, Recorder};

/// What a loop hands the recorder thread; turned into JSON there.
pub trait RecordPayload: Send + 'static {
    fn into_json(self) -> serde_json::Value;
}

impl RecordPayload for serde_json::Value {
    fn into_json(self) -> serde_json::Value {
        self
    }
}

struct Item<P> {
    topic: &'static str,
    time_ns: u64,
    payload: P,
}

/// The sending side, cloned into every loop and callback that records.
pub struct RecordSender<P> {
    tx: Option<mpsc::Sender<Item<P>>>,
    dropped: Arc<AtomicU64>,
}

impl<P> Clone for RecordSender<P> {
    fn clone(&self) -> Self {
        Self { tx: self.tx.clone(), dropped: self.dropped.clone() }
    }
}

impl<P: RecordPayload> RecordSender<P> {
    /// A sender that records nothing (no `--record`).
    pub fn disabled() -> Self {
        Self { tx: None, dropped: Arc::new(AtomicU64::new(0)) }
    }

    /// Whether anything is being recorded.
    pub fn on(&self) -> bool {
        self.tx.is_some()
    }

    pub fn send(&self, topic: &'static str, time_ns: u64, payload: P) {
        if let Some(tx) = &self.tx {
            if tx.send(Item { topic, time_ns, payload }).is_err() {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Records the recorder thread could not take (it had ended).
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

/// The running recorder thread.
pub struct RecorderThread {
    handle: JoinHandle<Result<u64, RecordError>>,
}

impl RecorderThread {
    /// Starts the thread that owns `rec`; it writes until every sender is dropped.
    pub fn spawn<P: RecordPayload>(rec: Recorder) -> std::io::Result<(RecordSender<P>, RecorderThread)> {
        let (tx, rx) = mpsc::channel::<Item<P>>();
        let handle = std::thread::Builder::new().name("recorder".into()).spawn(move || run(rec, rx))?;
        Ok((RecordSender { tx: Some(tx), dropped: Arc::new(AtomicU64::new(0)) }, RecorderThread { handle }))
    }

    /// Waits for the thread to drain its channel and finish the file (drop every sender
    /// first); returns the number of records written, or the first error.
    pub fn finish(self) -> Result<u64, RecordError> {
        self.handle.join().map_err(|_| RecordError::Thread("the recorder thread panicked".into()))?
    }
}

fn run<P: RecordPayload>(mut rec: Recorder, rx: Receiver<Item<P>>) -> Result<u64, RecordError> {
    let mut written = 0u64;
    let mut first_error: Option<RecordError> = None;
    loop {
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(item) => match rec.write(item.topic, item.time_ns, &item.payload.into_json()) {
                Ok(()) => written += 1,
                Err(e) => {
                    first_error.get_or_insert(e);
                }
            },
            Err(RecvTimeoutError::Timeout) => {
                if let Err(e) = rec.maybe_flush() {
                    first_error.get_or_insert(e);
                }
            }
            Err(RecvTimeoutError::Disconnected) => break,
        }
    }
    rec.finish()?;
    match first_error {
        Some(e) => Err(e),
        None => Ok(written),
    }
}
