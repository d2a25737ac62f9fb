//! The shell of the surgeon's requests: puts the reset and abort that
//! [`SurgeonRequests`](master_console::requests::SurgeonRequests) says are due on the session's
//! keys, logs them (the first attempt, then retries 2, 4, 8, ...) and records them when a
//! recorder is given. One mechanism for the console and the dashboard.

use anyhow::{anyhow, Result};
use master_console::requests::RequestSend;
use teleop_protocol::keys::SessionKeys;
use teleop_record::records::{self, ResetRecord};
use teleop_record::RecordSender;
use zenoh::Wait;

/// The reset and abort publishers of a session, and the puts that failed.
pub(crate) struct RequestPublishers {
    session_id: u32,
    reset: zenoh::pubsub::Publisher<'static>,
    abort: zenoh::pubsub::Publisher<'static>,
    pub send_errors: u64,
}

impl RequestPublishers {
    pub fn declare(session: &zenoh::Session, session_id: u32) -> Result<Self> {
        let keys = SessionKeys::new(session_id);
        let declare =
            |key: &String| session.declare_publisher(key.clone()).wait().map_err(|e| anyhow!("publisher {key}: {e}"));
        Ok(Self { session_id, reset: declare(&keys.reset)?, abort: declare(&keys.abort)?, send_errors: 0 })
    }

    /// Puts `sends`, recording each (at `now_ns`) to `rec` if given.
    pub fn put(&mut self, sends: &[RequestSend], now_ns: u64, rec: Option<&RecordSender>) {
        for send in sends {
            let (publisher, what) = (if send.abort { &self.abort } else { &self.reset }, send.what());
            let (request_id, time_ns) = (send.attempt.request_id, send.time_ns);
            if let Err(e) = publisher.put(send.message(self.session_id).encode()).wait() {
                self.send_errors += 1;
                tracing::warn!(error = %e, request_id, "could not send the {what}");
            }
            if send.attempt.attempt == 1 {
                tracing::info!(request_id, "sent the surgeon's {what}");
            } else if send.attempt.attempt.is_power_of_two() {
                tracing::warn!(
                    request_id,
                    attempt = send.attempt.attempt,
                    "the {what} is not acknowledged yet: re-sent"
                );
            }
            if let Some(rec) = rec {
                let record = ResetRecord { request_id: request_id.into(), time_ns, abort: send.abort };
                rec.send(&records::RESET_SENT, now_ns, record);
            }
        }
    }
}
