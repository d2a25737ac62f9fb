//! The ingress guard: every message a node takes from a Zenoh key goes through one
//! [`Ingress`], the relay's command input and the patient's command, reset and abort keys alike.
//!
//! A payload longer than any message is refused before it is copied (a huge payload cannot
//! grow the node's memory); the rest is copied out of the sample (a clone of its `ZBytes`
//! would keep the whole receive batch alive) and decoded, and the node's `accept` says
//! whether the message belongs on this key (its kind, its session). A refusal is counted,
//! warned about at most once a second with the number suppressed, and returned as
//! [`Refused`] for the node to record; nothing panics on input.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use teleop_protocol::wire::{Message, MAX_MESSAGE_LEN};
use teleop_protocol::RateLimiter;

/// A payload the guard refused: its length and why.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Refused {
    pub len: usize,
    pub error: String,
}

/// One key's guard. Shared by the key's callback (it is `Sync`).
pub struct Ingress {
    key: String,
    refused: Arc<AtomicU64>,
    warn: Mutex<RateLimiter>,
}

impl Ingress {
    /// Warnings about refused payloads at most once per this, ns.
    pub const WARN_PERIOD_NS: u64 = 1_000_000_000;

    /// A guard for `key` (named in its warnings).
    pub fn new(key: &str) -> Self {
        Self::counting_into(key, Arc::default())
    }

    /// A guard that counts its refusals into `refused` (shared by several keys).
    pub fn counting_into(key: &str, refused: Arc<AtomicU64>) -> Self {
        Self { key: key.to_string(), refused, warn: Mutex::new(RateLimiter::new(Self::WARN_PERIOD_NS)) }
    }

    /// Payloads refused so far.
    pub fn refused(&self) -> u64 {
        self.refused.load(Ordering::Relaxed)
    }

    /// The payload's bytes and what `accept` makes of its message, when the payload is no
    /// longer than any message, decodes and `accept` takes it (`Err(why)` otherwise); else
    /// the refusal, counted and warned about.
    pub fn admit<T>(
        &self,
        payload: &zenoh::bytes::ZBytes,
        now_ns: u64,
        accept: impl FnOnce(Message) -> Result<T, String>,
    ) -> Result<(Vec<u8>, T), Refused> {
        self.check(payload.len(), || payload.to_bytes().into_owned(), now_ns, accept)
    }

    /// [`admit`](Self::admit) on a payload of `len` bytes that `copy` copies out.
    fn check<T>(
        &self,
        len: usize,
        copy: impl FnOnce() -> Vec<u8>,
        now_ns: u64,
        accept: impl FnOnce(Message) -> Result<T, String>,
    ) -> Result<(Vec<u8>, T), Refused> {
        let verdict = if len > MAX_MESSAGE_LEN {
            Err(format!("payload of {len} bytes, longer than any message ({MAX_MESSAGE_LEN})"))
        } else {
            let bytes = copy();
            match Message::decode(&bytes) {
                Ok(message) => accept(message).map(|t| (bytes, t)),
                Err(e) => Err(e.to_string()),
            }
        };
        verdict.map_err(|error| self.refuse(len, error, now_ns))
    }

    fn refuse(&self, len: usize, error: String, now_ns: u64) -> Refused {
        self.refused.fetch_add(1, Ordering::Relaxed);
        if let Some(suppressed) = self.warn.lock().ok().and_then(|mut w| w.allow(now_ns)) {
            tracing::warn!(key = %self.key, len, %error, suppressed, "dropping a payload");
        }
        Refused { len, error }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop_protocol::wire::ResetRequest;

    fn reset(session_id: u32) -> Vec<u8> {
        Message::ResetRequest(ResetRequest { session_id, request_id: 3, time_ns: 9 }).encode()
    }

    fn resets_of_session_1(m: Message) -> Result<u32, String> {
        match m {
            Message::ResetRequest(r) if r.session_id == 1 => Ok(r.request_id),
            Message::ResetRequest(r) => Err(format!("a reset of session {}", r.session_id)),
            other => Err(format!("unexpected {:?}", other.kind())),
        }
    }

    #[test]
    fn a_message_the_key_accepts_comes_through_with_its_bytes() {
        let g = Ingress::new("k");
        let bytes = reset(1);
        let (copied, request_id) = g.check(bytes.len(), || bytes.clone(), 0, resets_of_session_1).unwrap();
        assert_eq!((copied, request_id), (bytes, 3));
        assert_eq!(g.refused(), 0);
    }

    #[test]
    fn an_oversized_payload_is_refused_without_being_copied() {
        let g = Ingress::new("k");
        let r = g.check(MAX_MESSAGE_LEN + 1, || panic!("copied"), 0, resets_of_session_1).unwrap_err();
        assert_eq!(r.len, MAX_MESSAGE_LEN + 1);
        assert!(r.error.contains("longer than any message"), "{}", r.error);
        assert_eq!(g.refused(), 1);
    }

    #[test]
    fn garbage_a_foreign_session_and_a_wrong_kind_are_refused_and_counted_once_each() {
        let shared = Arc::new(AtomicU64::new(0));
        let (a, b) = (Ingress::counting_into("a", shared.clone()), Ingress::counting_into("b", shared.clone()));
        let garbage = vec![0xff; 12];
        assert!(a.check(garbage.len(), || garbage.clone(), 0, resets_of_session_1).is_err());
        let foreign = reset(2);
        let e = a.check(foreign.len(), || foreign.clone(), 1, resets_of_session_1).unwrap_err();
        assert!(e.error.contains("session 2"), "{}", e.error);
        let abort =
            Message::AbortRequest(teleop_protocol::wire::AbortRequest { session_id: 1, request_id: 1, time_ns: 0 });
        let bytes = abort.encode();
        assert!(b.check(bytes.len(), || bytes.clone(), 2, resets_of_session_1).is_err());
        assert_eq!((a.refused(), b.refused(), shared.load(Ordering::Relaxed)), (3, 3, 3));
    }
}
