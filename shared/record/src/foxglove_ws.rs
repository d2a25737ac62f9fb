//! The Foxglove WebSocket protocol v1 (subprotocol `foxglove.websocket.v1`), server side,
//! sans-IO: the messages a server sends (server info, advertise, message data) and parsing
//! what a client sends (subscribe, unsubscribe). The live view (`patient-side view`) serves
//! the same topics and schemas as the recordings, so one Foxglove layout shows both.
//!
//! Spec: <https://github.com/foxglove/ws-protocol/blob/main/docs/spec.md>. Only JSON channels
//! with JSON-schema schemas, and no optional capability (no client publishing, parameters,
//! services or time): a viewer only reads.

use std::collections::BTreeMap;

use serde::Deserialize;
use serde_json::json;
use thiserror::Error;

use crate::SchemaDef;

/// The WebSocket subprotocol a Foxglove client asks for.
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";

/// Opcode of a binary Message Data frame.
pub const OP_MESSAGE_DATA: u8 = 0x01;

/// One channel the server offers.
#[derive(Clone, Copy, Debug)]
pub struct Channel {
    pub id: u32,
    pub topic: &'static str,
    pub schema: SchemaDef,
}

/// The Server Info message, sent first to every client.
pub fn server_info(name: &str, session_id: &str) -> String {
    json!({"op": "serverInfo", "name": name, "capabilities": [], "supportedEncodings": [], "metadata": {},
        "sessionId": session_id})
    .to_string()
}

/// The Advertise message for `channels`: JSON messages, JSON-schema schemas.
pub fn advertise(channels: &[Channel]) -> String {
    let channels: Vec<_> = channels
        .iter()
        .map(|c| {
            json!({"id": c.id, "topic": c.topic, "encoding": "json", "schemaName": c.schema.name,
                "schema": c.schema.jsonschema, "schemaEncoding": "jsonschema"})
        })
        .collect();
    json!({"op": "advertise", "channels": channels}).to_string()
}

/// A Status message (`level` 0 info, 1 warning, 2 error).
pub fn status(level: u8, message: &str) -> String {
    json!({"op": "status", "level": level, "message": message}).to_string()
}

/// A binary Message Data frame: opcode, subscription id, receive time (ns), payload.
pub fn message_data(subscription_id: u32, timestamp_ns: u64, payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(13 + payload.len());
    out.push(OP_MESSAGE_DATA);
    out.extend_from_slice(&subscription_id.to_le_bytes());
    out.extend_from_slice(&timestamp_ns.to_le_bytes());
    out.extend_from_slice(payload);
    out
}

#[derive(Debug, Error, PartialEq)]
pub enum ClientMessageError {
    #[error("not a JSON object with an `op`: {0}")]
    NotJson(String),
    #[error("`{op}` is not supported by this server (it only serves subscriptions)")]
    Unsupported { op: String },
}

/// What a client asked for.
#[derive(Debug, PartialEq)]
pub enum ClientOp {
    /// `(subscription id, channel id)` pairs.
    Subscribe(Vec<(u32, u32)>),
    Unsubscribe(Vec<u32>),
}

#[derive(Deserialize)]
#[serde(tag = "op", rename_all = "camelCase")]
enum Incoming {
    Subscribe {
        subscriptions: Vec<SubscriptionIn>,
    },
    Unsubscribe {
        #[serde(rename = "subscriptionIds")]
        subscription_ids: Vec<u32>,
    },
}

#[derive(Deserialize)]
struct SubscriptionIn {
    id: u32,
    #[serde(rename = "channelId")]
    channel_id: u32,
}

/// Parses a client's text message.
pub fn parse_client(text: &str) -> Result<ClientOp, ClientMessageError> {
    match serde_json::from_str::<Incoming>(text) {
        Ok(Incoming::Subscribe { subscriptions }) => {
            Ok(ClientOp::Subscribe(subscriptions.into_iter().map(|s| (s.id, s.channel_id)).collect()))
        }
        Ok(Incoming::Unsubscribe { subscription_ids }) => Ok(ClientOp::Unsubscribe(subscription_ids)),
        Err(e) => {
            let op =
                serde_json::from_str::<serde_json::Value>(text).ok().and_then(|v| v["op"].as_str().map(str::to_string));
            match op {
                Some(op) if op != "subscribe" && op != "unsubscribe" => Err(ClientMessageError::Unsupported { op }),
                _ => Err(ClientMessageError::NotJson(e.to_string())),
            }
        }
    }
}

/// One client's subscriptions: which subscription id receives each channel.
#[derive(Debug, Default)]
pub struct Subscriptions {
    by_channel: BTreeMap<u32, u32>,
}

impl Subscriptions {
    /// Applies a client's request against the channels offered; returns a warning for each
    /// part refused (an unknown channel, a reused subscription id), for a Status message.
    pub fn apply(&mut self, op: ClientOp, channels: &[Channel]) -> Vec<String> {
        let mut warnings = Vec::new();
        match op {
            ClientOp::Subscribe(pairs) => {
                for (sub, channel) in pairs {
                    if !channels.iter().any(|c| c.id == channel) {
                        warnings.push(format!("no channel {channel}"));
                    } else if self.by_channel.values().any(|s| *s == sub) {
                        warnings.push(format!("subscription id {sub} is already in use"));
                    } else {
                        self.by_channel.insert(channel, sub);
                    }
                }
            }
            ClientOp::Unsubscribe(subs) => self.by_channel.retain(|_, s| !subs.contains(s)),
        }
        warnings
    }

    /// The subscription id that receives `channel`, if subscribed.
    pub fn subscription_for(&self, channel: u32) -> Option<u32> {
        self.by_channel.get(&channel).copied()
    }

    pub fn is_empty(&self) -> bool {
        self.by_channel.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::schemas;

    const CHANNELS: [Channel; 2] = [
        Channel { id: 1, topic: "/tf", schema: schemas::FRAME_TRANSFORM },
        Channel { id: 2, topic: "/psm1/tool_pose", schema: schemas::POSE_IN_FRAME },
    ];

    #[test]
    fn advertise_names_json_channels_with_their_json_schemas() {
        let v: serde_json::Value = serde_json::from_str(&advertise(&CHANNELS)).unwrap();
        assert_eq!(v["op"], "advertise");
        assert_eq!(v["channels"][0]["topic"], "/tf");
        assert_eq!(v["channels"][0]["schemaName"], "foxglove.FrameTransform");
        assert_eq!(v["channels"][1]["encoding"], "json");
        assert_eq!(v["channels"][1]["schemaEncoding"], "jsonschema");
        let schema: serde_json::Value = serde_json::from_str(v["channels"][1]["schema"].as_str().unwrap()).unwrap();
        assert!(schema.is_object(), "the schema is a JSON schema in a string");
    }

    #[test]
    fn message_data_is_opcode_subscription_time_payload_little_endian() {
        let m = message_data(7, 0x0102_0304_0506_0708, b"{}");
        assert_eq!(m[0], OP_MESSAGE_DATA);
        assert_eq!(&m[1..5], &[7, 0, 0, 0]);
        assert_eq!(&m[5..13], &[8, 7, 6, 5, 4, 3, 2, 1]);
        assert_eq!(&m[13..], b"{}");
    }

    #[test]
    fn subscriptions_follow_subscribe_and_unsubscribe_and_refuse_what_does_not_exist() {
        let mut s = Subscriptions::default();
        let op = parse_client(r#"{"op":"subscribe","subscriptions":[{"id":0,"channelId":2},{"id":1,"channelId":9}]}"#);
        assert_eq!(s.apply(op.unwrap(), &CHANNELS), vec!["no channel 9".to_string()]);
        assert_eq!(s.subscription_for(2), Some(0));
        let again = parse_client(r#"{"op":"subscribe","subscriptions":[{"id":0,"channelId":1}]}"#).unwrap();
        assert_eq!(s.apply(again, &CHANNELS).len(), 1, "a subscription id in use");
        assert_eq!(s.subscription_for(1), None);
        let un = parse_client(r#"{"op":"unsubscribe","subscriptionIds":[0]}"#).unwrap();
        assert!(s.apply(un, &CHANNELS).is_empty());
        assert!(s.is_empty());
    }

    #[test]
    fn other_client_messages_are_clear_errors() {
        assert_eq!(
            parse_client(r#"{"op":"getParameters","parameterNames":[]}"#),
            Err(ClientMessageError::Unsupported { op: "getParameters".into() })
        );
        assert!(matches!(parse_client("not json"), Err(ClientMessageError::NotJson(_))));
        assert!(matches!(parse_client(r#"{"op":"subscribe"}"#), Err(ClientMessageError::NotJson(_))));
    }
}
