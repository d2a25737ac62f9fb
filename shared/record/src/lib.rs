//! MCAP recording and reading.
//!
//! Every channel is JSON-encoded with a jsonschema, so recordings open in Foxglove: tool poses
//! use the well-known `foxglove.PoseInFrame` / `foxglove.FrameTransform` schemas (3D panel),
//! the project's own messages use the `teleop.*` schemas in [`schemas`]. Chunks are zstd
//! compressed and flushed at least every [`Recorder::FLUSH_PERIOD`], so a recording cut by a
//! crash or `kill -9` is readable up to the last flush ([`read_recording`] reports the cut).
//!
//! Log times are Unix nanoseconds: a node records its monotonic time plus the Unix time at
//! which its monotonic clock started (`time_offset_ns`, also stored in the metadata).

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::Serialize;
use thiserror::Error;

use teleop_protocol::pose::ArmPose;

#[derive(Debug, Error)]
pub enum RecordError {
    #[error("recording {path}: {message}")]
    Create { path: PathBuf, message: String },
    #[error("recording: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("recording: cannot serialise message: {0}")]
    Json(#[from] serde_json::Error),
    #[error("recording: unknown channel {0}")]
    UnknownChannel(String),
    #[error("reading {path}: {message}")]
    Read { path: PathBuf, message: String },
    #[error("recording: {0}")]
    Thread(String),
    #[error("record {sequence} on {topic} does not have the topic's shape: {message}")]
    Shape { topic: &'static str, sequence: u32, message: String },
}

pub mod foxglove_ws;
mod thread;
// The typed records, their topics and schemas are pure (`teleop-topics`); re-exported here
// so a writer or reader names them beside the MCAP code that handles them.
pub use teleop_topics::{records, schemas, SchemaDef, Topic};
pub use thread::{RecordSender, RecorderThread};

/// Writes one MCAP file.
pub struct Recorder {
    writer: mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    schemas: HashMap<&'static str, u16>,
    channels: HashMap<String, (u16, u32)>,
    last_flush: Instant,
    time_offset_ns: u64,
    scratch: Vec<u8>,
}

impl Recorder {
    /// Longest time between two chunk flushes.
    pub const FLUSH_PERIOD: Duration = Duration::from_millis(500);

    /// Creates `path` and writes `metadata` (session, configs, seeds, version) as the
    /// `session` metadata record.
    pub fn create(
        path: &Path,
        time_offset_ns: u64,
        mut metadata: BTreeMap<String, String>,
    ) -> Result<Self, RecordError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .map_err(|e| RecordError::Create { path: path.into(), message: e.to_string() })?;
        }
        let file = File::create(path).map_err(|e| RecordError::Create { path: path.into(), message: e.to_string() })?;
        // Chunks are built in memory and written whole (`disable_seeking`): a kill -9 leaves
        // only complete chunks on disk, never an open one whose length field still reads
        // 2^64 − 1, which standard (seeking) readers cannot get past. `flush` ends a chunk every
        // FLUSH_PERIOD, so a crash loses at most that much.
        let mut writer = mcap::WriteOptions::new()
            .disable_seeking(true)
            .compression(Some(mcap::Compression::Zstd))
            .profile("")
            .library(concat!("teleop-record/", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(file))?;
        metadata.insert("time_offset_ns".into(), time_offset_ns.to_string());
        metadata.insert("software_version".into(), env!("CARGO_PKG_VERSION").into());
        writer.write_metadata(&mcap::records::Metadata { name: "session".into(), metadata })?;
        Ok(Self {
            writer,
            path: path.into(),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            last_flush: Instant::now(),
            time_offset_ns,
            scratch: Vec::with_capacity(1024),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Declares `topic` with `schema` (idempotent).
    pub fn add_channel(&mut self, topic: &str, schema: SchemaDef) -> Result<(), RecordError> {
        if self.channels.contains_key(topic) {
            return Ok(());
        }
        let schema_id = match self.schemas.get(schema.name) {
            Some(id) => *id,
            None => {
                let id = self.writer.add_schema(schema.name, "jsonschema", schema.jsonschema.as_bytes())?;
                self.schemas.insert(schema.name, id);
                id
            }
        };
        let id = self.writer.add_channel(schema_id, topic, "json", &BTreeMap::new())?;
        self.channels.insert(topic.to_string(), (id, 0));
        Ok(())
    }

    /// Declares every topic of `topics` (idempotent).
    pub fn add_topics(&mut self, topics: &[(&'static str, SchemaDef)]) -> Result<(), RecordError> {
        topics.iter().try_for_each(|(name, schema)| self.add_channel(name, *schema))
    }

    /// Writes `record` on its typed topic (declared first if it was not).
    pub fn record<R: Serialize>(&mut self, topic: &Topic<R>, time_ns: u64, record: &R) -> Result<(), RecordError> {
        self.add_channel(topic.name, topic.schema)?;
        self.write(topic.name, time_ns, record)
    }

    /// Writes `value` as JSON on `topic` at monotonic time `time_ns`; flushes the chunk when
    /// the flush period has passed.
    pub fn write<T: Serialize>(&mut self, topic: &str, time_ns: u64, value: &T) -> Result<(), RecordError> {
        let (id, seq) = self.channels.get_mut(topic).ok_or_else(|| RecordError::UnknownChannel(topic.into()))?;
        *seq = seq.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id: *id,
            sequence: *seq,
            log_time: self.time_offset_ns.saturating_add(time_ns),
            publish_time: self.time_offset_ns.saturating_add(time_ns),
        };
        self.scratch.clear();
        serde_json::to_writer(&mut self.scratch, value)?;
        self.writer.write_to_known_channel(&header, &self.scratch)?;
        self.maybe_flush()?;
        Ok(())
    }

    /// Flushes if the flush period has passed since the last flush.
    pub fn maybe_flush(&mut self) -> Result<(), RecordError> {
        if self.last_flush.elapsed() >= Self::FLUSH_PERIOD {
            self.flush()?;
        }
        Ok(())
    }

    pub fn flush(&mut self) -> Result<(), RecordError> {
        self.writer.flush()?;
        self.last_flush = Instant::now();
        Ok(())
    }

    /// Writes the summary section and closes the file.
    pub fn finish(mut self) -> Result<(), RecordError> {
        self.writer.finish()?;
        Ok(())
    }
}

/// One message read back from a recording.
#[derive(Clone, Debug)]
pub struct RecordedMessage {
    pub topic: String,
    /// The channel's schema name (e.g. `teleop.SurgeonCommand`), empty if it has none.
    pub schema: String,
    /// The record's sequence number on its channel.
    pub sequence: u32,
    pub log_time_ns: u64,
    pub value: serde_json::Value,
}

/// What [`read_recording`] found.
#[derive(Clone, Debug, Default)]
pub struct RecordingContents {
    pub metadata: BTreeMap<String, String>,
    pub messages: Vec<RecordedMessage>,
    /// Set when the file ends early (crash, `kill -9`): everything before the cut was read.
    pub truncated: Option<String>,
    /// Messages skipped because their channel is not JSON-encoded, by topic.
    pub skipped_non_json: BTreeMap<String, u64>,
    /// Every message read, by topic, kept in `messages` or not (see [`read_recording_topics`]).
    pub counts: BTreeMap<String, u64>,
}

impl RecordingContents {
    /// How many messages the file holds on `topic` (kept or only counted).
    pub fn count(&self, topic: &str) -> u64 {
        self.counts.get(topic).copied().unwrap_or(0)
    }

    pub fn on_topic<'a>(&'a self, topic: &'a str) -> impl Iterator<Item = &'a RecordedMessage> + 'a {
        self.messages.iter().filter(move |m| m.topic == topic)
    }

    /// The records on a typed topic, in recording order, each with its log time; a record
    /// that does not have the topic's shape is an error naming its channel sequence number.
    pub fn records<'a, R: serde::de::DeserializeOwned + 'a>(
        &'a self,
        topic: &'a Topic<R>,
    ) -> impl Iterator<Item = Result<(u64, R), RecordError>> + 'a {
        self.on_topic(topic.name).map(move |m| {
            R::deserialize(&m.value).map(|r| (m.log_time_ns, r)).map_err(|e| RecordError::Shape {
                topic: topic.name,
                sequence: m.sequence,
                message: e.to_string(),
            })
        })
    }
}

/// The first bytes of every MCAP file.
const MCAP_MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// Reads every JSON message of an MCAP file, tolerating a file cut short.
pub fn read_recording(path: &Path) -> Result<RecordingContents, RecordError> {
    read_recording_topics(path, |_| true)
}

/// Reads an MCAP file keeping only the JSON messages on topics `keep` accepts, and counting
/// the rest: a long session's 1 kHz tick and pose records would otherwise take gigabytes as
/// JSON values in a reader that needs only their number.
pub fn read_recording_topics(path: &Path, keep: impl Fn(&str) -> bool) -> Result<RecordingContents, RecordError> {
    let bytes = std::fs::read(path).map_err(|e| RecordError::Read { path: path.into(), message: e.to_string() })?;
    if !bytes.starts_with(MCAP_MAGIC) {
        return Err(RecordError::Read {
            path: path.into(),
            message: "not an MCAP file (it does not start with the MCAP magic bytes)".into(),
        });
    }
    let mut out = RecordingContents::default();
    let options = enumset::EnumSet::only(mcap::read::Options::IgnoreEndMagic);
    let stream = mcap::MessageStream::new_with_options(&bytes, options)
        .map_err(|e| RecordError::Read { path: path.into(), message: e.to_string() })?;
    for item in stream {
        match item {
            Ok(m) => {
                *out.counts.entry(m.channel.topic.clone()).or_insert(0) += 1;
                if !keep(&m.channel.topic) {
                    continue;
                }
                if m.channel.message_encoding != "json" {
                    *out.skipped_non_json.entry(m.channel.topic.clone()).or_insert(0) += 1;
                    continue;
                }
                match serde_json::from_slice(&m.data) {
                    Ok(value) => out.messages.push(RecordedMessage {
                        topic: m.channel.topic.clone(),
                        schema: m.channel.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default(),
                        sequence: m.sequence,
                        log_time_ns: m.log_time,
                        value,
                    }),
                    Err(e) => {
                        return Err(RecordError::Read {
                            path: path.into(),
                            message: format!("message {} on {}: bad JSON: {e}", m.sequence, m.channel.topic),
                        })
                    }
                }
            }
            Err(e) => {
                out.truncated = Some(e.to_string());
                break;
            }
        }
    }
    // Metadata records (read from the start of the file, so they survive a cut at the end).
    if let Ok(reader) = mcap::read::LinearReader::new_with_options(&bytes, options) {
        for rec in reader {
            match rec {
                Ok(mcap::records::Record::Metadata(m)) if m.name == "session" => out.metadata = m.metadata,
                Ok(_) => {}
                Err(_) => break,
            }
        }
    }
    Ok(out)
}

/// Foxglove `Time` for a Unix-nanosecond timestamp.
pub fn foxglove_time(unix_ns: u64) -> serde_json::Value {
    serde_json::json!({ "sec": unix_ns / 1_000_000_000, "nsec": unix_ns % 1_000_000_000 })
}

/// `foxglove.PoseInFrame` for an arm pose.
pub fn pose_in_frame(unix_ns: u64, frame_id: &str, pose: &ArmPose) -> serde_json::Value {
    let q = pose.orientation.quaternion();
    serde_json::json!({
        "timestamp": foxglove_time(unix_ns),
        "frame_id": frame_id,
        "pose": {
            "position": {"x": pose.position_m.x, "y": pose.position_m.y, "z": pose.position_m.z},
            "orientation": {"x": q.i, "y": q.j, "z": q.k, "w": q.w},
        }
    })
}

/// `foxglove.PosesInFrame` for a path of arm poses (Foxglove's 3D panel draws it as a line).
pub fn poses_in_frame(unix_ns: u64, frame_id: &str, poses: &[ArmPose]) -> serde_json::Value {
    let pose = |p: &ArmPose| {
        let q = p.orientation.quaternion();
        serde_json::json!({
            "position": {"x": p.position_m.x, "y": p.position_m.y, "z": p.position_m.z},
            "orientation": {"x": q.i, "y": q.j, "z": q.k, "w": q.w},
        })
    };
    serde_json::json!({
        "timestamp": foxglove_time(unix_ns),
        "frame_id": frame_id,
        "poses": poses.iter().map(pose).collect::<Vec<_>>(),
    })
}

/// `foxglove.FrameTransform` `parent_from_child` for an arm pose.
pub fn frame_transform(unix_ns: u64, parent: &str, child: &str, pose: &ArmPose) -> serde_json::Value {
    let q = pose.orientation.quaternion();
    serde_json::json!({
        "timestamp": foxglove_time(unix_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": {"x": pose.position_m.x, "y": pose.position_m.y, "z": pose.position_m.z},
        "rotation": {"x": q.i, "y": q.j, "z": q.k, "w": q.w},
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_read_round_trip_and_truncation_is_reported() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.mcap");
        let mut meta = BTreeMap::new();
        meta.insert("session_id".to_string(), "3".to_string());
        let mut r = Recorder::create(&path, 1_000, meta).unwrap();
        r.add_channel("/a", schemas::STATS).unwrap();
        r.add_channel("/pose", schemas::POSE_IN_FRAME).unwrap();
        for i in 0..100u64 {
            r.write("/a", i * 10, &serde_json::json!({"i": i})).unwrap();
        }
        r.write("/pose", 5, &pose_in_frame(5, "psm1_base", &ArmPose::identity())).unwrap();
        assert!(r.write("/missing", 0, &1).is_err());
        r.flush().unwrap();
        // Snapshot of the file after a flush, before finish: what a crash would leave.
        let cut = std::fs::read(&path).unwrap();
        // More records after the flush, past the file buffer: still no chunk is open on disk
        // (an open chunk's length field is 2^64 − 1).
        for i in 0..2000u64 {
            r.write("/a", 2_000 + i, &serde_json::json!({"i": i, "pad": "x".repeat(40)})).unwrap();
        }
        let mid = std::fs::read(&path).unwrap();
        let open_chunk = [0x06u8, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff];
        assert!(!mid.windows(9).any(|w| w == open_chunk), "an open chunk is on disk");
        r.finish().unwrap();

        let full = read_recording(&path).unwrap();
        assert!(full.truncated.is_none());
        assert_eq!(full.on_topic("/a").count(), 2100);
        assert_eq!(full.on_topic("/a").nth(99).unwrap().log_time_ns, 1_000 + 990);
        assert_eq!(full.metadata.get("session_id").map(String::as_str), Some("3"));

        let cut_path = dir.path().join("cut.mcap");
        // Chop a few bytes off as well, as a kill in the middle of a write would.
        std::fs::write(&cut_path, &cut[..cut.len()]).unwrap();
        let partial = read_recording(&cut_path).unwrap();
        assert_eq!(partial.on_topic("/a").count(), 100, "flushed messages must survive");
        // A file that is not MCAP says so.
        let junk = dir.path().join("junk.mcap");
        std::fs::write(&junk, "hello").unwrap();
        let e = read_recording(&junk).unwrap_err().to_string();
        assert!(e.contains("not an MCAP file") && e.contains("junk.mcap"), "{e}");
        let chopped = dir.path().join("chopped.mcap");
        std::fs::write(&chopped, &cut[..cut.len() - 7]).unwrap();
        let p2 = read_recording(&chopped).unwrap();
        assert!(p2.truncated.is_some());
    }
}
