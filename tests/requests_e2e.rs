//! End to end: the console's reset is re-sent with its id until the patient acknowledges it.
//! The real `master-console` binary streams over Zenoh on loopback to a scripted patient peer
//! (this test) that announces an E-Stop, drops the first reset it gets, as a lossy path
//! would, and acknowledges the second with the mode event a real patient sends.

use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use teleop_e2e::{binary, endpoint, free_ports, Proc};
use teleop_node::net::{open_session, ZenohOptions};
use teleop_protocol::keys::SessionKeys;
use teleop_protocol::wire::{Message, Mode, ModeEvent, TransitionReason};
use zenoh::Wait;

fn mode_event(event_seq: u32, from: Mode, to: Mode, reason: TransitionReason) -> Vec<u8> {
    Message::ModeEvent(ModeEvent { session_id: 9, event_seq, time_ns: 0, from, to, reason, head_seq: 0 }).encode()
}

#[test]
fn an_unacknowledged_reset_is_resent_with_its_id_until_acknowledged() {
    let dir = tempfile::tempdir().unwrap();
    let ports = free_ports(2);
    let peer = open_session(&ZenohOptions { listen: vec![endpoint(ports[0])], connect: vec![], config_file: None })
        .expect("patient peer session");
    let keys = SessionKeys::new(9);
    let resets: Arc<Mutex<Vec<u32>>> = Arc::default();
    let seen = resets.clone();
    let _reset_sub = peer
        .declare_subscriber(keys.reset.clone())
        .callback(move |s| {
            if let Ok(Message::ResetRequest(r)) = Message::decode(&s.payload().to_bytes()) {
                seen.lock().unwrap().push(r.request_id);
            }
        })
        .wait()
        .unwrap();
    // Take the commands as a relay would (the console waits for a subscriber before streaming).
    let _cmd_sub = peer.declare_subscriber(keys.console_cmd.clone()).callback(|_| {}).wait().unwrap();
    let mode_pub = peer.declare_publisher(keys.mode.clone()).wait().unwrap();

    let mut console = Proc::spawn(
        "console",
        Command::new(binary("master-console")).args([
            "stream",
            "--session",
            "9",
            "--duration-s",
            "4",
            "--reset-after-estop-s",
            "0.2",
            "--listen",
            &endpoint(ports[1]),
            "--connect",
            &endpoint(ports[0]),
        ]),
        dir.path(),
    );
    // Announce the E-Stop once the console follows the mode events.
    let deadline = Instant::now() + Duration::from_secs(10);
    while !mode_pub.matching_status().wait().unwrap().matching() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    mode_pub
        .put(mode_event(0, Mode::LongTermRecovery, Mode::EStop, TransitionReason::SafeStateReached))
        .wait()
        .unwrap();
    // Drop it: wait for the retry, then acknowledge.
    while resets.lock().unwrap().len() < 2 && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(10));
    }
    mode_pub.put(mode_event(1, Mode::EStop, Mode::Teleoperation, TransitionReason::SurgeonReset)).wait().unwrap();
    let status = console.wait(Duration::from_secs(30));
    assert!(status.success(), "console failed:\n{}", console.log());
    let stats = console.stdout_json();
    let got = resets.lock().unwrap().clone();

    assert!(got.len() >= 2, "the reset was not re-sent: {got:?}\n{}", console.log());
    assert!(got.iter().all(|id| *id == got[0]), "a retry must carry the request's id: {got:?}");
    assert_eq!(stats["resets_sent"].as_u64(), Some(1), "{stats:#}");
    assert_eq!(stats["resets_acknowledged"].as_u64(), Some(1), "{stats:#}");
    assert_eq!(stats["resets_pending_at_exit"].as_bool(), Some(false), "{stats:#}");
    assert_eq!(stats["reset_attempts"].as_u64(), Some(got.len() as u64), "every attempt arrived: {stats:#}");
    // Acknowledged: the retries stopped (≤ one more could have crossed the acknowledgement).
    std::thread::sleep(Duration::from_millis(100));
    assert!(resets.lock().unwrap().len() <= 3, "retries went on after the acknowledgement: {got:?}");
}
