//! `run --live`: a real WebSocket client (tungstenite) speaks the Foxglove WebSocket protocol to
//! the running binary — the handshake with the `foxglove.sdk.v1` subprotocol, the server's
//! `serverInfo` and `advertise`, a `subscribe` — and receives the robot state and a B-scan image
//! while the run goes on; the run still finishes as it would without a viewer.

use serde_json::{json, Value};
use std::collections::HashMap;
use std::io::ErrorKind;
use std::net::TcpListener;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use tungstenite::client::IntoClientRequest;
use tungstenite::Message;

mod common;

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port()).expect("a free port")
}

#[test]
fn a_websocket_client_receives_the_state_and_an_image_while_the_run_goes_on() {
    let port = free_port();
    let dir = common::scratch("live-view", "run");
    let child = Command::new(env!("CARGO_BIN_EXE_subretinal"))
        .args(["run", "--scenario", "nominal_image", "--seed", "3", "--live-wait", "--live"])
        .arg(format!("127.0.0.1:{port}"))
        .arg("--out")
        .arg(&dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the run");

    // Connect (the server starts within a second or so), offering the SDK's subprotocol.
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut socket = loop {
        let mut request = format!("ws://127.0.0.1:{port}").into_client_request().expect("request");
        request.headers_mut().insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse().expect("header"));
        match tungstenite::connect(request) {
            Ok((socket, response)) => {
                assert_eq!(response.headers().get("Sec-WebSocket-Protocol").and_then(|v| v.to_str().ok()), Some("foxglove.sdk.v1"));
                break socket;
            }
            Err(e) if Instant::now() < deadline => {
                let _ = e;
                std::thread::sleep(Duration::from_millis(50));
            }
            Err(e) => panic!("no live view on port {port}: {e}"),
        }
    };
    if let tungstenite::stream::MaybeTlsStream::Plain(tcp) = socket.get_ref() {
        tcp.set_read_timeout(Some(Duration::from_millis(500))).expect("read timeout");
    }

    let wanted = ["/robot/state", "/oct/bscan"];
    let mut channel_ids: HashMap<u64, String> = HashMap::new();
    let mut subscriptions: HashMap<u32, String> = HashMap::new();
    let mut received: HashMap<String, Value> = HashMap::new();
    let mut server_info = false;
    let deadline = Instant::now() + Duration::from_secs(90);
    while received.len() < wanted.len() && Instant::now() < deadline {
        let message = match socket.read() {
            Ok(m) => m,
            Err(tungstenite::Error::Io(e)) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => continue,
            Err(e) => panic!("the live view closed before both arrived ({:?} received): {e}", received.keys().collect::<Vec<_>>()),
        };
        match message {
            Message::Text(text) => {
                let op: Value = serde_json::from_str(&text).expect("a JSON control message");
                match op["op"].as_str() {
                    Some("serverInfo") => server_info = true,
                    Some("advertise") => {
                        let mut subscribe = Vec::new();
                        for channel in op["channels"].as_array().into_iter().flatten() {
                            let (Some(id), Some(topic)) = (channel["id"].as_u64(), channel["topic"].as_str()) else { continue };
                            channel_ids.insert(id, topic.to_string());
                            if wanted.contains(&topic) {
                                assert_eq!(channel["encoding"], "json", "{topic}");
                                let sub = subscriptions.len() as u32 + 1;
                                subscriptions.insert(sub, topic.to_string());
                                subscribe.push(json!({ "id": sub, "channelId": id }));
                            }
                        }
                        if !subscribe.is_empty() {
                            socket.send(Message::Text(json!({ "op": "subscribe", "subscriptions": subscribe }).to_string().into())).expect("subscribe");
                        }
                    }
                    _ => {}
                }
            }
            Message::Binary(data) => {
                // Message data: opcode 1, subscription id (u32 LE), log time (u64 LE), payload.
                if data.first() != Some(&1) || data.len() < 13 {
                    continue;
                }
                let sub = u32::from_le_bytes(data[1..5].try_into().expect("4 bytes"));
                if let Some(topic) = subscriptions.get(&sub) {
                    let body: Value = serde_json::from_slice(&data[13..]).expect("a JSON message");
                    received.entry(topic.clone()).or_insert(body);
                }
            }
            _ => {}
        }
    }
    drop(socket);
    let output = child.wait_with_output().expect("the run ends");
    assert!(server_info, "no serverInfo");
    assert!(channel_ids.values().any(|t| t == "/oct/bscan/annotations"), "the annotations are advertised: {channel_ids:?}");
    let state = received.get("/robot/state").unwrap_or_else(|| panic!("no robot state; got {:?}", received.keys().collect::<Vec<_>>()));
    assert!(state["phase"].is_string() && state["encoders"].as_array().is_some_and(|e| e.len() == 5), "{state}");
    let image = received.get("/oct/bscan").expect("no B-scan");
    assert_eq!(image["format"], "png");
    let png = subretinal::recording::base64_decode(image["data"].as_str().expect("data")).expect("base64");
    assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"), "not a PNG");
    assert!(output.status.success(), "the run failed: {}", String::from_utf8_lossy(&output.stderr));
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(stdout.contains("live view"), "{stdout}");
}

/// Every topic the saved layout shows is a channel of the recording (and of the live view), and
/// every plotted field is a property of that channel's schema.
#[test]
fn the_saved_layout_shows_channels_that_exist() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("specs/foxglove-layout.json");
    let layout: Value = serde_json::from_str(&std::fs::read_to_string(&path).expect("the layout")).expect("the layout is JSON");
    let schemas: HashMap<&str, Value> =
        subretinal::recording::schemas::all().into_iter().map(|s| (s.name, serde_json::from_str(&s.text).expect("schema JSON"))).collect();
    let channel_schema: HashMap<&str, &str> = subretinal::recording::topics::ALL.into_iter().collect();
    let mut seen = Vec::new();
    let mut check = |reference: &str| {
        let (topic, field) = reference.split_once('.').map_or((reference, None), |(t, f)| (t, Some(f)));
        let schema = channel_schema.get(topic).unwrap_or_else(|| panic!("{reference}: no channel {topic}"));
        if let Some(field) = field {
            assert!(schemas[schema]["properties"].get(field).is_some(), "{reference}: {schema} has no field {field}");
        }
        seen.push(reference.to_string());
    };
    for (id, config) in layout["configById"].as_object().expect("panels") {
        if let Some(image) = config["imageMode"].as_object() {
            check(image["imageTopic"].as_str().expect("image topic"));
            for topic in image["annotations"].as_object().expect("annotations").keys() {
                check(topic);
            }
        }
        for path in config["paths"].as_array().into_iter().flatten() {
            check(path["value"].as_str().unwrap_or_else(|| panic!("{id}: a path without a value")));
        }
        for topic in config["topics"].as_object().into_iter().flat_map(|t| t.keys()) {
            check(topic);
        }
    }
    for wanted in [
        "/oct/bscan",
        "/oct/bscan/annotations",
        "/safety/status.d_rcm",
        "/safety/status.rcm_tolerance",
        "/safety/status.true_depth",
        "/safety/status.target_depth",
        "/robot/state.phase",
        "/scene",
    ] {
        assert!(seen.iter().any(|s| s == wanted), "the layout does not show {wanted}");
    }
}
