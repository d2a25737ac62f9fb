//! The live relay: the thin shell that feeds Zenoh samples through a [`Pipeline`].
//!
//! Packet path (the Zenoh subscriber callback): validate the bytes as a surgeon command
//! (malformed → counted drop), take the pipeline's verdict, and either publish at once or
//! hand the payload to the [`ReleaseScheduler`] thread. Payloads are copied out of the
//! sample (at most 104 bytes; a `ZBytes` clone would pin the whole receive batch it points
//! into for as long as the packet waits), and longer ones are refused; the release queue is bounded
//! (`queue_capacity`), and a full queue is a counted `queue_full` drop, never a silent one.
//! Trace records go to a writer thread, so file I/O stays off the packet path. The output
//! publisher blocks under congestion instead of dropping, so every loss has a counted cause.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;
use teleop_record::records;

use serde::Serialize;
use teleop_node::clock::{Clock, MonotonicClock};
use teleop_node::ingress::Ingress;
use teleop_protocol::wire::MessageKind;
use thiserror::Error;
use zenoh::bytes::ZBytes;
use zenoh::Wait;

use crate::scheduler::{ReleaseScheduler, ReleaseThreadOptions};
use netem::pipeline::{Pipeline, Verdict};
use netem::stats::StatsReport;
use netem::trace::{TraceRecord, TraceWriter};
use teleop_stats::histogram::{LatencyHistogram, Percentiles};

#[derive(Debug, Error)]
pub enum RelayError {
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("trace {path}: {message}")]
    Trace { path: String, message: String },
    #[error("starting a relay thread: {0}")]
    Thread(#[from] std::io::Error),
}

/// Where the relay reads and writes.
#[derive(Clone, Debug)]
pub struct RelayConfig {
    pub input_key: String,
    pub output_key: String,
    /// Publish the report as JSON here once a second.
    pub stats_key: Option<String>,
    /// Most packets waiting for release at once.
    pub queue_capacity: usize,
    /// Write every verdict to this CSV file.
    pub trace_out: Option<PathBuf>,
    /// Send each output packet at once (Zenoh `express`, lowest latency) instead of letting
    /// Zenoh batch (highest throughput).
    pub express: bool,
    /// Run the release thread under `SCHED_FIFO` at this priority, if the OS allows.
    pub realtime_priority: Option<i32>,
    /// Pin the release thread to this CPU (the caller reserves it beforehand with
    /// [`crate::scheduler::reserve_cpu_for_release`]).
    pub release_cpu: Option<usize>,
    /// Record verdicts and once-a-second statistics to this MCAP file, with this metadata.
    pub record_mcap: Option<(PathBuf, std::collections::BTreeMap<String, String>)>,
}

/// What the writer thread receives.
enum Record {
    Verdict(TraceRecord),
    Stats(u64, serde_json::Value),
    End,
}

/// A release this late (µs) is a deadline miss: one period of the patient's 1 kHz loop.
pub const LATE_RELEASE_US: u64 = 1000;

/// What the relay measured.
#[derive(Clone, Debug, Default, Serialize)]
pub struct RelayReport {
    #[serde(flatten)]
    pub stats: StatsReport,
    /// Actual minus intended release time of delayed packets, µs.
    pub release_error_us: Percentiles,
    /// Delayed packets released [`LATE_RELEASE_US`] or more after their intended time: they
    /// reach a later 1 kHz control tick than the profile meant (the relay's deadline misses).
    pub released_late: u64,
    pub published: u64,
    pub publish_errors: u64,
    /// Packets published while nobody subscribed to the output key (the patient gone):
    /// Zenoh accepts such a put, and the packet is lost.
    pub published_without_subscriber: u64,
    pub max_queue_len: u64,
    /// Verdicts and statistics the trace/recording thread could no longer take.
    pub records_dropped: u64,
    /// Statistics messages that could not be published.
    pub stats_publish_errors: u64,
}

struct Shared {
    pipeline: Mutex<Pipeline>,
    release_error: Mutex<LatencyHistogram>,
    published: AtomicU64,
    publish_errors: AtomicU64,
    published_without_subscriber: AtomicU64,
    /// A subscriber matches the output key (kept by `Relay::presence`).
    output_present: AtomicBool,
    queue_len: AtomicUsize,
    max_queue_len: AtomicUsize,
    records_dropped: AtomicU64,
    stats_publish_errors: AtomicU64,
}

impl Shared {
    fn report(&self) -> RelayReport {
        RelayReport {
            stats: self.pipeline.lock().map(|p| p.report()).unwrap_or_default(),
            release_error_us: self.release_error.lock().map(|h| h.percentiles_us()).unwrap_or_default(),
            released_late: self.release_error.lock().map(|h| h.count_at_least_us(LATE_RELEASE_US)).unwrap_or_default(),
            published: self.published.load(Ordering::Relaxed),
            publish_errors: self.publish_errors.load(Ordering::Relaxed),
            published_without_subscriber: self.published_without_subscriber.load(Ordering::Relaxed),
            max_queue_len: self.max_queue_len.load(Ordering::Relaxed) as u64,
            records_dropped: self.records_dropped.load(Ordering::Relaxed),
            stats_publish_errors: self.stats_publish_errors.load(Ordering::Relaxed),
        }
    }
}

type Scheduler = Arc<Mutex<Option<ReleaseScheduler<(ZBytes, u8)>>>>;
type TraceChannel = (mpsc::Sender<Record>, JoinHandle<Result<(), RelayError>>);

/// A running relay.
pub struct Relay {
    shared: Arc<Shared>,
    /// Watches the output key's subscribers: a dead patient is noticed, said and counted.
    _presence: teleop_node::net::SubscriberPresence,
    subscriber: Option<zenoh::pubsub::Subscriber<()>>,
    scheduler: Scheduler,
    trace: Option<TraceChannel>,
    stats_thread: Option<(Arc<AtomicBool>, JoinHandle<()>)>,
}

fn put_copies(publisher: &zenoh::pubsub::Publisher<'static>, payload: ZBytes, copies: u8, shared: &Shared) {
    if !shared.output_present.load(Ordering::Relaxed) {
        shared.published_without_subscriber.fetch_add(u64::from(copies.max(1)), Ordering::Relaxed);
    }
    for _ in 0..copies.max(1) {
        match publisher.put(payload.clone()).wait() {
            Ok(()) => shared.published.fetch_add(1, Ordering::Relaxed),
            Err(_) => shared.publish_errors.fetch_add(1, Ordering::Relaxed),
        };
    }
}

impl Relay {
    /// Starts relaying on `session`.
    pub fn start(
        session: &zenoh::Session,
        cfg: RelayConfig,
        pipeline: Pipeline,
        clock: MonotonicClock,
    ) -> Result<Relay, RelayError> {
        let publisher = Arc::new(
            session
                .declare_publisher(cfg.output_key.clone())
                .express(cfg.express)
                // Back-pressure rather than Zenoh's default drop: the relay applies only the
                // losses its models decide, never silent ones of its own.
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .wait()
                .map_err(|e| RelayError::Zenoh(format!("publisher {}: {e}", cfg.output_key)))?,
        );
        let shared = Arc::new(Shared {
            pipeline: Mutex::new(pipeline),
            release_error: Mutex::new(LatencyHistogram::new()),
            published: AtomicU64::new(0),
            publish_errors: AtomicU64::new(0),
            published_without_subscriber: AtomicU64::new(0),
            output_present: AtomicBool::new(false),
            queue_len: AtomicUsize::new(0),
            max_queue_len: AtomicUsize::new(0),
            records_dropped: AtomicU64::new(0),
            stats_publish_errors: AtomicU64::new(0),
        });
        let trace = spawn_trace_writer(&cfg, clock)?;
        let scheduler = spawn_release(&cfg, clock, &publisher, &shared)?;
        let output = Output { publisher: publisher.clone(), scheduler: scheduler.clone(), shared: shared.clone() };
        let subscriber = subscribe_input(session, &cfg, clock, output, trace.as_ref().map(|t| t.0.clone()))?;
        let stats_thread = match &cfg.stats_key {
            Some(key) => Some(spawn_stats(session, key, &shared, trace.as_ref().map(|t| t.0.clone()), clock)?),
            None => None,
        };
        let (flag, key) = (shared.clone(), cfg.output_key.clone());
        let presence = teleop_node::net::SubscriberPresence::watch(&publisher, move |present| {
            flag.output_present.store(present, Ordering::Relaxed);
            if present {
                tracing::info!(%key, "a subscriber takes the relayed packets again");
            } else {
                tracing::warn!(%key, "nobody subscribes to the relayed packets (patient gone): they are lost and counted");
            }
        })
        .map_err(|e| RelayError::Zenoh(e.to_string()))?;
        shared.output_present.store(presence.present(), Ordering::Relaxed);
        Ok(Relay { shared, _presence: presence, subscriber: Some(subscriber), scheduler, trace, stats_thread })
    }

    /// The statistics so far.
    pub fn report(&self) -> RelayReport {
        self.shared.report()
    }

    /// Stops taking packets, releases what is queued (each at its time), closes the trace,
    /// and returns the final report.
    pub fn stop(mut self) -> Result<RelayReport, RelayError> {
        if let Some(s) = self.subscriber.take() {
            if let Err(e) = s.undeclare().wait() {
                tracing::warn!(error = %e, "undeclaring the relay's subscriber");
            }
        }
        if let Ok(mut s) = self.scheduler.lock() {
            if let Some(s) = s.take() {
                s.stop();
            }
        }
        if let Some((stop, h)) = self.stats_thread.take() {
            stop.store(true, Ordering::Relaxed);
            if h.join().is_err() {
                tracing::error!("the relay's statistics thread panicked");
            }
        }
        if let Some((tx, h)) = self.trace.take() {
            // A failed send means the trace thread has already ended; its join says why.
            if tx.send(Record::End).is_err() {
                tracing::warn!("the trace thread ended before the relay stopped");
            }
            h.join()
                .map_err(|_| RelayError::Trace { path: String::new(), message: "trace thread panicked".into() })??;
        }
        Ok(self.shared.report())
    }
}

/// Where a packet the pipeline delivers goes: published at once, or queued for release.
struct Output {
    publisher: Arc<zenoh::pubsub::Publisher<'static>>,
    scheduler: Scheduler,
    shared: Arc<Shared>,
}

/// The packet path: the subscriber callback takes each sample through the ingress guard and
/// the pipeline, and publishes, queues or drops it (every drop counted).
fn subscribe_input(
    session: &zenoh::Session,
    cfg: &RelayConfig,
    clock: MonotonicClock,
    output: Output,
    trace: Option<mpsc::Sender<Record>>,
) -> Result<zenoh::pubsub::Subscriber<()>, RelayError> {
    let capacity = cfg.queue_capacity.max(1);
    let ingress = Ingress::new(&cfg.input_key);
    session
        .declare_subscriber(cfg.input_key.clone())
        .callback(move |sample| {
            let now = clock.now_ns();
            let shared = &output.shared;
            // Only the bytes are kept (the guard copies them out of the sample: a clone of
            // its `ZBytes` would keep the whole receive batch it points into alive while the
            // packet waits in the release queue; a 10 kHz stream with a 1.7 s backlog held
            // 1.1 GB that way).
            let admitted = ingress.admit(sample.payload(), now, |m| match m.kind() {
                MessageKind::SurgeonCommand => Ok(()),
                other => Err(format!("unexpected {other:?} on the command key")),
            });
            let Ok((bytes, ())) = admitted else {
                if let Ok(mut p) = shared.pipeline.lock() {
                    p.stats_mut().record_malformed();
                }
                return;
            };
            let Ok(mut pipeline) = shared.pipeline.lock() else { return };
            let (verdict, record) = pipeline.process_traced_len(now, bytes.len());
            let payload = ZBytes::from(bytes);
            if let Verdict::Deliver { release_at_ns, copies } = verdict {
                if release_at_ns <= now {
                    drop(pipeline);
                    put_copies(&output.publisher, payload, copies, shared);
                } else if shared.queue_len.load(Ordering::Relaxed) >= capacity {
                    pipeline.stats_mut().reclassify_as_queue_full();
                } else {
                    drop(pipeline);
                    let len = shared.queue_len.fetch_add(1, Ordering::Relaxed) + 1;
                    shared.max_queue_len.fetch_max(len, Ordering::Relaxed);
                    if let Ok(mut s) = output.scheduler.lock() {
                        if let Some(s) = s.as_mut() {
                            s.schedule(release_at_ns, (payload, copies));
                        }
                    }
                }
            }
            if let Some(tx) = &trace {
                if tx.send(Record::Verdict(record)).is_err() {
                    shared.records_dropped.fetch_add(1, Ordering::Relaxed);
                }
            }
        })
        .wait()
        .map_err(|e| RelayError::Zenoh(format!("subscriber {}: {e}", cfg.input_key)))
}

/// The release thread: publishes each delayed packet at its time and measures how late.
fn spawn_release(
    cfg: &RelayConfig,
    clock: MonotonicClock,
    publisher: &Arc<zenoh::pubsub::Publisher<'static>>,
    shared: &Arc<Shared>,
) -> Result<Scheduler, RelayError> {
    let (sched_pub, sched_shared) = (publisher.clone(), shared.clone());
    let sched = ReleaseScheduler::spawn_with(
        clock,
        ReleaseThreadOptions { realtime_priority: cfg.realtime_priority, cpu: cfg.release_cpu },
        move |(payload, copies): (ZBytes, u8), intended, actual| {
            sched_shared.queue_len.fetch_sub(1, Ordering::Relaxed);
            if let Ok(mut h) = sched_shared.release_error.lock() {
                h.record_ns(actual.saturating_sub(intended));
            }
            put_copies(&sched_pub, payload, copies, &sched_shared);
        },
    )?;
    match (cfg.realtime_priority, sched.realtime()) {
        (Some(p), Ok(())) => tracing::info!(priority = p, "release thread runs under SCHED_FIFO"),
        (Some(_), Err(why)) => tracing::warn!(%why, "release thread stays at normal priority"),
        (None, _) => {}
    }
    match (cfg.release_cpu, sched.pinned()) {
        (Some(c), Ok(())) => tracing::info!(cpu = c, "release thread pinned"),
        (Some(_), Err(why)) => tracing::warn!(%why, "release thread not pinned"),
        (None, _) => {}
    }
    Ok(Arc::new(Mutex::new(Some(sched))))
}

/// The statistics thread: the report as JSON on `key` once a second, and to the recording.
fn spawn_stats(
    session: &zenoh::Session,
    key: &str,
    shared: &Arc<Shared>,
    rec_tx: Option<mpsc::Sender<Record>>,
    clock: MonotonicClock,
) -> Result<(Arc<AtomicBool>, JoinHandle<()>), RelayError> {
    let stats_pub = session
        .declare_publisher(key.to_string())
        .wait()
        .map_err(|e| RelayError::Zenoh(format!("publisher {key}: {e}")))?;
    let stop = Arc::new(AtomicBool::new(false));
    let (s2, sh) = (stop.clone(), shared.clone());
    let h = std::thread::Builder::new().name("netem-stats".into()).spawn(move || {
        let mut ticks = 0u32;
        while !s2.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(50));
            ticks += 1;
            if !ticks.is_multiple_of(20) {
                continue;
            }
            let Ok(v) = serde_json::to_value(sh.report()) else { continue };
            if stats_pub.put(v.to_string()).wait().is_err() {
                sh.stats_publish_errors.fetch_add(1, Ordering::Relaxed);
            }
            if let Some(tx) = &rec_tx {
                if tx.send(Record::Stats(clock.now_ns(), v)).is_err() {
                    sh.records_dropped.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    })?;
    Ok((stop, h))
}

/// The writer thread's files: the CSV trace and the MCAP recording, each with its path.
type TraceFiles =
    (Option<(TraceWriter<std::io::BufWriter<std::fs::File>>, String)>, Option<(teleop_record::Recorder, String)>);

/// Opens the CSV trace and the MCAP recording (each if asked for) for the writer thread.
fn open_trace_files(cfg: &RelayConfig, clock: MonotonicClock) -> Result<TraceFiles, RelayError> {
    let err = |path: &std::path::Path, e: String| RelayError::Trace { path: path.display().to_string(), message: e };
    let csv = match &cfg.trace_out {
        Some(path) => {
            let file = std::fs::File::create(path).map_err(|e| err(path, e.to_string()))?;
            let w = TraceWriter::new(std::io::BufWriter::new(file)).map_err(|e| err(path, e.to_string()))?;
            Some((w, path.display().to_string()))
        }
        None => None,
    };
    let offset_ns = teleop_node::clock::unix_time_ns().saturating_sub(clock.now_ns());
    let mcap = match &cfg.record_mcap {
        Some((path, meta)) => {
            let mut r =
                teleop_record::Recorder::create(path, offset_ns, meta.clone()).map_err(|e| err(path, e.to_string()))?;
            r.add_topics(&[records::NETEM_VERDICT.channel(), records::NETEM_STATS.channel()])
                .map_err(|e| err(path, e.to_string()))?;
            Some((r, path.display().to_string()))
        }
        None => None,
    };
    Ok((csv, mcap))
}

/// One writer thread for the CSV trace and the MCAP recording: file I/O stays off the packet
/// path. `Record::End` stops it (the callback's sender may outlive `stop`).
fn spawn_trace_writer(cfg: &RelayConfig, clock: MonotonicClock) -> Result<Option<TraceChannel>, RelayError> {
    if cfg.trace_out.is_none() && cfg.record_mcap.is_none() {
        return Ok(None);
    }
    let (mut csv, mut mcap) = open_trace_files(cfg, clock)?;
    let (tx, rx) = mpsc::channel::<Record>();
    let h = std::thread::Builder::new().name("netem-trace".into()).spawn(move || {
        let err = |p: &str, e: String| RelayError::Trace { path: p.to_string(), message: e };
        for r in rx {
            match r {
                Record::Verdict(v) => {
                    if let Some((w, p)) = csv.as_mut() {
                        w.write(&v).map_err(|e| err(p, e.to_string()))?;
                    }
                    if let Some((m, p)) = mcap.as_mut() {
                        m.record(&records::NETEM_VERDICT, v.arrival_ns, &verdict_record(&v))
                            .map_err(|e| err(p, e.to_string()))?;
                    }
                }
                Record::Stats(t, json) => {
                    if let Some((m, p)) = mcap.as_mut() {
                        m.record(&records::NETEM_STATS, t, &json).map_err(|e| err(p, e.to_string()))?;
                    }
                }
                Record::End => break,
            }
        }
        if let Some((w, p)) = csv {
            w.finish().map_err(|e| err(&p, e.to_string()))?;
        }
        if let Some((m, p)) = mcap {
            m.finish().map_err(|e| err(&p, e.to_string()))?;
        }
        Ok(())
    })?;
    Ok(Some((tx, h)))
}

/// A verdict as the `/netem/verdict` record.
fn verdict_record(v: &TraceRecord) -> records::VerdictRecord {
    let (outcome, delay_ns, copies) = match v.outcome {
        netem::trace::Outcome::Deliver { delay_ns, copies } => ("deliver", delay_ns, copies),
        netem::trace::Outcome::Loss => ("loss", 0, 0),
        netem::trace::Outcome::Outage => ("outage", 0, 0),
    };
    records::VerdictRecord { index: v.index, outcome: outcome.into(), delay_ns, copies: copies.into() }
}
