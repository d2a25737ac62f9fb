//! End to end: the live 3D view. `patient-side view` serves a real session (patient and
//! console) over the Foxglove WebSocket protocol; a client speaking that protocol (as
//! Foxglove does) reads the advertised channels, subscribes, and gets both PSMs' transforms
//! and tool poses, the commanded and executed paths and the patient's status, in the
//! recordings' schemas. A client without the Foxglove subprotocol is refused.

use std::collections::BTreeMap;
use std::net::TcpStream;
use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::{json, Value};
use teleop_e2e::{binary, endpoint, free_ports, Proc};
use tungstenite::client::IntoClientRequest;
use tungstenite::{Message, WebSocket};

const SUBPROTOCOL: &str = "foxglove.websocket.v1";

fn connect(addr: &str, subprotocol: Option<&str>) -> Result<WebSocket<TcpStream>, String> {
    let mut request = format!("ws://{addr}/").into_client_request().map_err(|e| e.to_string())?;
    if let Some(p) = subprotocol {
        request.headers_mut().insert("Sec-WebSocket-Protocol", p.parse().unwrap());
    }
    let stream = TcpStream::connect(addr).map_err(|e| e.to_string())?;
    stream.set_read_timeout(Some(Duration::from_millis(500))).unwrap();
    tungstenite::client(request, stream).map(|(ws, _)| ws).map_err(|e| e.to_string())
}

fn text(ws: &mut WebSocket<TcpStream>) -> Value {
    match ws.read().expect("a message") {
        Message::Text(t) => serde_json::from_str(t.as_str()).expect("JSON"),
        other => panic!("expected a text message, got {other:?}"),
    }
}

#[test]
fn foxglove_gets_the_arms_paths_and_status_of_a_live_session() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ports = free_ports(4);
    let view_addr = format!("127.0.0.1:{}", ports[3]);
    let mut patient = Proc::spawn(
        "patient",
        Command::new(binary("patient-side")).args([
            "run",
            "--direct",
            "--session",
            "9",
            "--duration-s",
            "40",
            "--listen",
            &endpoint(ports[0]),
        ]),
        d,
    );
    let mut view = Proc::spawn(
        "view",
        Command::new(binary("patient-side"))
            .args(["view", "--session", "9", "--duration-s", "30", "--bind", &view_addr])
            .args(["--listen", &endpoint(ports[1]), "--connect", &endpoint(ports[0])]),
        d,
    );
    let mut console = Proc::spawn(
        "console",
        Command::new(binary("master-console")).args([
            "stream",
            "--session",
            "9",
            "--duration-s",
            "12",
            "--listen",
            &endpoint(ports[2]),
            "--connect",
            &endpoint(ports[0]),
        ]),
        d,
    );
    let until = Instant::now() + Duration::from_secs(15);
    let mut ws = loop {
        match connect(&view_addr, Some(SUBPROTOCOL)) {
            Ok(ws) => break ws,
            Err(_) if Instant::now() < until => std::thread::sleep(Duration::from_millis(200)),
            Err(e) => panic!("no live view at {view_addr}: {e}\n{}", view.log()),
        }
    };
    let refused = connect(&view_addr, None);
    assert!(refused.is_err(), "a client without the Foxglove subprotocol was accepted");

    let info = text(&mut ws);
    assert_eq!(info["op"], "serverInfo", "{info}");
    let adv = text(&mut ws);
    assert_eq!(adv["op"], "advertise", "{adv}");
    let topics: BTreeMap<String, (u64, String)> = adv["channels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            (
                c["topic"].as_str().unwrap().to_string(),
                (c["id"].as_u64().unwrap(), c["schemaName"].as_str().unwrap().to_string()),
            )
        })
        .collect();
    for (topic, schema) in [
        ("/tf", "foxglove.FrameTransform"),
        ("/psm1/tool_pose", "foxglove.PoseInFrame"),
        ("/psm2/tool_pose", "foxglove.PoseInFrame"),
        ("/psm1/commanded_path", "foxglove.PosesInFrame"),
        ("/psm2/executed_path", "foxglove.PosesInFrame"),
        ("/patient/mode_event", "teleop.ModeEvent"),
        ("/patient/status", "teleop.Stats"),
    ] {
        assert_eq!(topics.get(topic).map(|t| t.1.as_str()), Some(schema), "{topic} in {adv}");
    }
    let wanted = ["/tf", "/psm1/tool_pose", "/psm1/commanded_path", "/psm2/executed_path", "/patient/status"];
    let mut subscriptions: Vec<Value> =
        wanted.iter().enumerate().map(|(i, t)| json!({"id": i, "channelId": topics[*t].0})).collect();
    subscriptions.push(json!({"id": 99, "channelId": 12345}));
    ws.send(Message::text(json!({"op": "subscribe", "subscriptions": subscriptions}).to_string())).unwrap();

    // Collect until every subscription has given what it must, or time runs out.
    let mut got: BTreeMap<&str, Vec<Value>> = BTreeMap::new();
    let mut warned = false;
    let until = Instant::now() + Duration::from_secs(20);
    let done = |got: &BTreeMap<&str, Vec<Value>>| {
        wanted.iter().all(|t| got.get(t).is_some_and(|v| v.len() >= 3))
            && got["/psm2/executed_path"].last().is_some_and(|p| p["poses"].as_array().is_some_and(|a| a.len() >= 10))
            // The status once the patient has packets (its first ones come before the stream).
            && got["/patient/status"].last().is_some_and(|s| s["t_switch_ms"].as_f64().is_some_and(|t| t > 0.0))
    };
    while Instant::now() < until && !(done(&got) && warned) {
        match ws.read() {
            Ok(Message::Binary(b)) => {
                assert_eq!(b[0], 0x01, "message data opcode");
                let sub = u32::from_le_bytes(b[1..5].try_into().unwrap()) as usize;
                let value: Value = serde_json::from_slice(&b[13..]).expect("a JSON payload");
                got.entry(wanted[sub]).or_default().push(value);
            }
            Ok(Message::Text(t)) => {
                let v: Value = serde_json::from_str(t.as_str()).unwrap();
                warned |= v["op"] == "status" && v["message"].as_str().is_some_and(|m| m.contains("12345"));
            }
            Ok(_) => {}
            Err(tungstenite::Error::Io(e))
                if e.kind() == std::io::ErrorKind::WouldBlock || e.kind() == std::io::ErrorKind::TimedOut => {}
            Err(e) => panic!("the live view closed: {e}\n{}", view.log()),
        }
    }
    assert!(warned, "no status for the unknown channel");
    assert!(
        done(&got),
        "not everything arrived: {:?}\nview log:\n{}",
        got.iter().map(|(k, v)| (k, v.len())).collect::<Vec<_>>(),
        view.log()
    );
    let tf = &got["/tf"];
    let children: Vec<&str> = tf.iter().filter_map(|t| t["child_frame_id"].as_str()).collect();
    assert!(children.contains(&"psm1_tool") && children.contains(&"psm2_tool"), "{children:?}");
    let poses = &got["/psm1/tool_pose"];
    assert_eq!(poses[0]["frame_id"], "psm1_base");
    let status = got["/patient/status"].last().unwrap();
    assert!(status["t_switch_ms"].as_f64().is_some_and(|t| t > 0.0), "{status}");
    assert_eq!(status["reference_m"].as_array().map(Vec::len), Some(2), "{status}");
    drop(ws);

    assert!(console.wait(Duration::from_secs(60)).success(), "console failed:\n{}", console.log());
    view.terminate();
    patient.terminate();
    assert!(view.wait(Duration::from_secs(30)).success(), "view failed:\n{}", view.log());
    let stats = view.stdout_json();
    assert!(stats["frames_sent"].as_u64().is_some_and(|n| n > 100), "{stats}");
    assert!(patient.wait(Duration::from_secs(30)).success(), "patient failed:\n{}", patient.log());
}
