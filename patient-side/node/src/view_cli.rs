//! `patient-side view`: the live 3D view. A node of its own (nothing is added to the patient's
//! loop) that subscribes to a session's feedback, live status and mode events and serves them
//! to Foxglove over its WebSocket protocol ([`crate::foxglove_server`]), on the topics and with
//! the schemas of the recordings, so `deploy/foxglove/teleop.json` shows a live session and a
//! recorded one alike:
//!
//! - `/tf`: world → `psmN_base` (each second) and `psmN_base` → `psmN_tool` (each feedback);
//! - `/psmN/tool_pose`: the measured tool poses (each feedback, 100 Hz);
//! - `/psmN/commanded_path`, `/psmN/executed_path`: the last [`PATH_S`] seconds of the
//!   commanded (the patient's reference) and measured tool tips, 5 times a second;
//! - `/patient/mode_event`: the mode events; `/patient/status`: `T_switch`, the time since the
//!   last packet, the tracking error (20 Hz).

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{anyhow, Result};
use clap::Args;
use nalgebra::{UnitQuaternion, Vector3};
use patient_stack::frames::{world_from_base, ARM_FRAMES, TOOL_FRAMES};
use teleop_node::cli::ZenohArgs;
use teleop_node::clock::unix_time_ns;
use teleop_node::net::open_session;
use teleop_protocol::keys::SessionKeys;
use teleop_protocol::pose::ArmPose;
use teleop_protocol::status::PatientStatus;
use teleop_protocol::wire::{Message, ARM_COUNT};
use teleop_record::foxglove_ws::Channel;
use teleop_record::records::{self, ModeEventRecord};
use teleop_record::{frame_transform, pose_in_frame, poses_in_frame};
use zenoh::Wait;

use crate::foxglove_server::LiveServer;

/// How far back the paths reach, s.
pub const PATH_S: f64 = 10.0;
/// Path points per second (every fifth 100 Hz feedback; the 20 Hz status).
const PATH_HZ: f64 = 20.0;

#[derive(Args)]
pub struct ViewArgs {
    /// Session id (selects the key expressions teleop/<session>/...).
    #[arg(long, default_value_t = 1)]
    session: u32,
    /// Where Foxglove connects: open `ws://<this>` in Foxglove (Open connection → Foxglove
    /// WebSocket). Loopback by default; give an address of this host to serve others.
    #[arg(long, default_value = "127.0.0.1:8765", value_name = "ADDR:PORT")]
    bind: String,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long, value_name = "SECONDS")]
    duration_s: Option<f64>,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

/// Channel ids, in the order of [`channels`].
mod id {
    pub const TF: u32 = 1;
    pub const TOOL_POSE: [u32; 2] = [2, 3];
    pub const COMMANDED_PATH: [u32; 2] = [4, 5];
    pub const EXECUTED_PATH: [u32; 2] = [6, 7];
    pub const MODE_EVENT: u32 = 8;
    pub const STATUS: u32 = 9;
}

fn channels() -> Vec<Channel> {
    let c = |id, t: &records::Topic<_>| Channel { id, topic: t.name, schema: t.schema };
    let mut v = vec![c(id::TF, &records::TF)];
    for a in 0..ARM_COUNT {
        v.push(c(id::TOOL_POSE[a], &records::TOOL_POSE[a]));
        v.push(c(id::COMMANDED_PATH[a], &records::COMMANDED_PATH[a]));
        v.push(c(id::EXECUTED_PATH[a], &records::EXECUTED_PATH[a]));
    }
    v.push(Channel {
        id: id::MODE_EVENT,
        topic: records::PATIENT_MODE_EVENT.name,
        schema: records::PATIENT_MODE_EVENT.schema,
    });
    v.push(c(id::STATUS, &records::PATIENT_STATUS));
    v
}

/// The paths, newest last.
#[derive(Default)]
struct Paths {
    commanded: [VecDeque<ArmPose>; ARM_COUNT],
    executed: [VecDeque<ArmPose>; ARM_COUNT],
    feedback: u64,
}

fn push_bounded(path: &mut VecDeque<ArmPose>, pose: ArmPose) {
    path.push_back(pose);
    while path.len() > (PATH_S * PATH_HZ) as usize {
        path.pop_front();
    }
}

pub fn run(a: ViewArgs) -> Result<()> {
    let keys = SessionKeys::new(a.session);
    let server = Arc::new(LiveServer::start(&a.bind, &format!("teleop session {}", a.session), channels())?);
    eprintln!(
        "patient-side view: open ws://{} in Foxglove (Open connection → Foxglove WebSocket), \
         layout deploy/foxglove/teleop.json",
        server.local_addr()
    );
    let session = open_session(&a.zenoh.options())?;
    let paths: Arc<Mutex<Paths>> = Arc::default();
    let _subs = subscribe(&session, &keys, a.session, &server, &paths)?;
    let stop = Arc::new(AtomicBool::new(false));
    let handler_stop = stop.clone();
    ctrlc::set_handler(move || handler_stop.store(true, Ordering::SeqCst))?;
    let started = std::time::Instant::now();
    let mut round = 0u64;
    while !stop.load(Ordering::SeqCst) && a.duration_s.is_none_or(|d| started.elapsed().as_secs_f64() < d) {
        std::thread::sleep(Duration::from_millis(200));
        let now = unix_time_ns();
        if round.is_multiple_of(5) {
            for arm in 0..ARM_COUNT {
                let tf = frame_transform(now, "world", ARM_FRAMES[arm], &world_from_base(arm));
                server.publish(id::TF, now, tf.to_string().as_bytes());
            }
        }
        round += 1;
        if let Ok(p) = paths.lock() {
            for arm in 0..ARM_COUNT {
                let path = |poses: &VecDeque<ArmPose>| {
                    let poses: Vec<ArmPose> = poses.iter().copied().collect();
                    poses_in_frame(now, ARM_FRAMES[arm], &poses).to_string()
                };
                server.publish(id::COMMANDED_PATH[arm], now, path(&p.commanded[arm]).as_bytes());
                server.publish(id::EXECUTED_PATH[arm], now, path(&p.executed[arm]).as_bytes());
            }
        }
    }
    drop(_subs);
    let s = &server.stats;
    println!(
        "{}",
        serde_json::json!({
            "clients_connected": s.clients_connected.load(Ordering::Relaxed),
            "frames_sent": s.frames_sent.load(Ordering::Relaxed),
            "frames_dropped": s.frames_dropped.load(Ordering::Relaxed),
            "client_errors": s.client_errors.load(Ordering::Relaxed),
        })
    );
    session.close().wait().map_err(|e| anyhow!("closing the zenoh session: {e}"))
}

type Subscribers = Vec<zenoh::pubsub::Subscriber<()>>;

/// Feedback → `/tf` and tool poses (and the executed path); the status → `/patient/status`
/// (and the commanded path); mode events → `/patient/mode_event`.
fn subscribe(
    session: &zenoh::Session,
    keys: &SessionKeys,
    session_id: u32,
    server: &Arc<LiveServer>,
    paths: &Arc<Mutex<Paths>>,
) -> Result<Subscribers> {
    let (srv, p) = (server.clone(), paths.clone());
    let feedback = session
        .declare_subscriber(keys.feedback.clone())
        .callback(move |s| {
            let Ok(Message::RobotFeedback(f)) = Message::decode(&s.payload().to_bytes()) else { return };
            if f.session_id != session_id {
                return;
            }
            let now = unix_time_ns();
            for (arm, measured) in f.measured.iter().enumerate() {
                let tf = frame_transform(now, ARM_FRAMES[arm], TOOL_FRAMES[arm], measured);
                srv.publish(id::TF, now, tf.to_string().as_bytes());
                let pose = pose_in_frame(now, ARM_FRAMES[arm], measured);
                srv.publish(id::TOOL_POSE[arm], now, pose.to_string().as_bytes());
            }
            if let Ok(mut p) = p.lock() {
                p.feedback += 1;
                if p.feedback.is_multiple_of(5) {
                    for (arm, measured) in f.measured.iter().enumerate() {
                        push_bounded(&mut p.executed[arm], *measured);
                    }
                }
            }
        })
        .wait()
        .map_err(|e| anyhow!("subscriber {}: {e}", keys.feedback))?;
    let (srv, p) = (server.clone(), paths.clone());
    let status = session
        .declare_subscriber(keys.patient_status.clone())
        .callback(move |s| {
            let bytes = s.payload().to_bytes();
            let Ok(st) = serde_json::from_slice::<PatientStatus>(&bytes) else { return };
            srv.publish(id::STATUS, unix_time_ns(), &bytes);
            if let Ok(mut p) = p.lock() {
                for (arm, r) in st.reference_m.iter().take(ARM_COUNT).enumerate() {
                    let pose = ArmPose {
                        position_m: Vector3::from(*r),
                        orientation: UnitQuaternion::identity(),
                        gripper_rad: 0.0,
                    };
                    push_bounded(&mut p.commanded[arm], pose);
                }
            }
        })
        .wait()
        .map_err(|e| anyhow!("subscriber {}: {e}", keys.patient_status))?;
    let srv = server.clone();
    let modes = session
        .declare_subscriber(keys.mode.clone())
        .callback(move |s| {
            let Ok(Message::ModeEvent(e)) = Message::decode(&s.payload().to_bytes()) else { return };
            let record = ModeEventRecord::from(&e);
            if let Ok(json) = serde_json::to_vec(&record) {
                srv.publish(id::MODE_EVENT, unix_time_ns(), &json);
            }
        })
        .wait()
        .map_err(|e| anyhow!("subscriber {}: {e}", keys.mode))?;
    Ok(vec![feedback, status, modes])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every topic the shipped layout names, from its 3D topics, plot paths and topic paths.
    fn layout_topics() -> Vec<String> {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/foxglove/teleop.json");
        let layout: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        let mut topics = Vec::new();
        for panel in layout["configById"].as_object().unwrap().values() {
            if let Some(t) = panel["topics"].as_object() {
                topics.extend(t.keys().cloned());
            }
            for p in panel["paths"].as_array().into_iter().flatten() {
                let value = p["value"].as_str().unwrap();
                topics.push(value.split('.').next().unwrap().to_string());
            }
            if let Some(t) = panel["topicPath"].as_str() {
                topics.push(t.to_string());
            }
        }
        topics
    }

    #[test]
    fn the_shipped_layout_names_only_topics_the_view_serves_or_the_recordings_hold() {
        let served: Vec<&str> = channels().iter().map(|c| c.topic).collect();
        let recorded = [
            records::PATIENT_STATE.name,
            records::MONITOR.name,
            records::PLANNED_PATH[0].name,
            records::PLANNED_PATH[1].name,
        ];
        let topics = layout_topics();
        assert!(topics.len() >= 10, "{topics:?}");
        for t in &topics {
            assert!(
                served.contains(&t.as_str()) || recorded.contains(&t.as_str()),
                "{t} is neither served nor recorded"
            );
        }
        // (`/tf` is not named: the 3D panel takes every transform.)
        for t in
            ["/psm1/tool_pose", "/psm2/commanded_path", "/psm1/executed_path", "/patient/mode_event", "/patient/status"]
        {
            assert!(topics.iter().any(|x| x == t), "the layout does not show {t}");
        }
    }

    #[test]
    fn channel_ids_are_distinct_and_paths_are_bounded() {
        let ids: std::collections::BTreeSet<u32> = channels().iter().map(|c| c.id).collect();
        assert_eq!(ids.len(), channels().len());
        let mut path = VecDeque::new();
        for _ in 0..1000 {
            push_bounded(&mut path, ArmPose::identity());
        }
        assert_eq!(path.len(), (PATH_S * PATH_HZ) as usize);
    }
}
