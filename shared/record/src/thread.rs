//! The recorder thread: the only writer of a node's MCAP file. Loops hand it records over a
//! channel, so neither disk I/O nor JSON encoding runs in a control or send loop, and a
//! record the thread can no longer take is counted, never silently lost.
//!
//! What a loop hands over is a typed record for its [`Topic`] ([`crate::records`]); it
//! becomes JSON in the recorder thread.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use serde::Serialize;

use crate::{RecordError, Recorder, Topic};

/// A record on its way to the recorder thread, where it becomes JSON.
trait Pending: Send {
    fn to_json(&self) -> Result<serde_json::Value, serde_json::Error>;
}

impl<R: Serialize + Send> Pending for R {
    fn to_json(&self) -> Result<serde_json::Value, serde_json::Error> {
        serde_json::to_value(self)
    }
}

struct Item {
    topic: &'static str,
    time_ns: u64,
    record: Box<dyn Pending>,
}

/// The sending side, cloned into every loop and callback that records.
#[derive(Clone)]
pub struct RecordSender {
    tx: Option<mpsc::Sender<Item>>,
    dropped: Arc<AtomicU64>,
}

impl RecordSender {
    /// A sender that records nothing (no `--record`).
    pub fn disabled() -> Self {
        Self { tx: None, dropped: Arc::new(AtomicU64::new(0)) }
    }

    /// Whether anything is being recorded.
    pub fn on(&self) -> bool {
        self.tx.is_some()
    }

    /// Hands `record` to the recorder thread for its typed topic. A record the thread can no
    /// longer take (it ended) is counted in [`Self::dropped`].
    pub fn send<R: Serialize + Send + 'static>(&self, topic: &Topic<R>, time_ns: u64, record: R) {
        if let Some(tx) = &self.tx {
            if tx.send(Item { topic: topic.name, time_ns, record: Box::new(record) }).is_err() {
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
    pub fn spawn(rec: Recorder) -> std::io::Result<(RecordSender, RecorderThread)> {
        let (tx, rx) = mpsc::channel::<Item>();
        let handle = std::thread::Builder::new().name("recorder".into()).spawn(move || run(rec, rx))?;
        Ok((RecordSender { tx: Some(tx), dropped: Arc::new(AtomicU64::new(0)) }, RecorderThread { handle }))
    }

    /// Waits for the thread to drain its channel and finish the file (drop every sender
    /// first); returns the number of records written, or the first error.
    pub fn finish(self) -> Result<u64, RecordError> {
        self.handle.join().map_err(|_| RecordError::Thread("the recorder thread panicked".into()))?
    }
}

fn run(mut rec: Recorder, rx: Receiver<Item>) -> Result<u64, RecordError> {
    let mut written = 0u64;
    let mut first_error: Option<RecordError> = None;
    loop {
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(item) => match item
                .record
                .to_json()
                .map_err(RecordError::from)
                .and_then(|v| rec.write(item.topic, item.time_ns, &v))
            {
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
