//! The surgeon's reset and abort as the console and the dashboard send them: each a
//! [`RetriedRequest`] (re-sent with its id until the patient's mode event acknowledges it),
//! put on the session's keys, and recorded when a recorder is given. One mechanism for both
//! processes.

use master_console::requests::{Attempt, RetriedRequest};
use teleop_node::clock::unix_time_ns;
use teleop_protocol::wire::{AbortRequest, Message, Mode, ResetRequest};
use teleop_record::records::{self, ResetRecord};
use teleop_record::RecordSender;
use zenoh::Wait;

/// Acknowledgements seen so far: mode events with reason `SurgeonReset`, `SurgeonAbort`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub(crate) struct Acks {
    pub resets: u64,
    pub aborts: u64,
}

pub(crate) struct Requests {
    pub reset: RetriedRequest,
    pub abort: RetriedRequest,
    acks_seen: Acks,
    pub send_errors: u64,
}

impl Requests {
    /// Request ids from a random base per run: a restarted process's ids are not those the
    /// patient already honoured.
    pub fn new(random: u64) -> Self {
        Self {
            reset: RetriedRequest::new(random as u32),
            abort: RetriedRequest::new((random >> 32) as u32),
            acks_seen: Acks::default(),
            send_errors: 0,
        }
    }

    /// Takes the acknowledgements `acks`, then sends what is due at `now_ns` with the
    /// patient last seen in `mode`, recording each send to `rec` (at `now_ns`) if given.
    pub fn poll(
        &mut self,
        session_id: u32,
        now_ns: u64,
        (mode, acks): (Option<Mode>, Acks),
        pubs: [&zenoh::pubsub::Publisher<'_>; 2],
        rec: Option<&RecordSender>,
    ) {
        if acks.resets != self.acks_seen.resets {
            self.reset.acknowledge();
        }
        if acks.aborts != self.acks_seen.aborts {
            self.abort.acknowledge();
        }
        self.acks_seen = acks;
        if let Some(send) = self.reset.poll(now_ns, mode == Some(Mode::EStop)) {
            let r = ResetRequest { session_id, request_id: send.request_id, time_ns: unix_time_ns() };
            self.put(pubs[0], Message::ResetRequest(r.clone()), send, "reset");
            record(rec, now_ns, ResetRecord { request_id: r.request_id.into(), time_ns: r.time_ns, abort: false });
        }
        if let Some(send) = self.abort.poll(now_ns, mode == Some(Mode::LongTermRecovery)) {
            let r = AbortRequest { session_id, request_id: send.request_id, time_ns: unix_time_ns() };
            self.put(pubs[1], Message::AbortRequest(r.clone()), send, "abort of the autonomy");
            record(rec, now_ns, ResetRecord { request_id: r.request_id.into(), time_ns: r.time_ns, abort: true });
        }
    }

    fn put(&mut self, publisher: &zenoh::pubsub::Publisher<'_>, msg: Message, send: Attempt, what: &str) {
        if let Err(e) = publisher.put(msg.encode()).wait() {
            self.send_errors += 1;
            tracing::warn!(error = %e, request_id = send.request_id, "could not send the {what}");
        }
        // Say the first attempt, then retries 2, 4, 8, ...: the patient has not acknowledged.
        if send.attempt == 1 {
            tracing::info!(request_id = send.request_id, "sent the surgeon's {what}");
        } else if send.attempt.is_power_of_two() {
            tracing::warn!(
                request_id = send.request_id,
                attempt = send.attempt,
                "the {what} is not acknowledged yet: re-sent"
            );
        }
    }
}

fn record(rec: Option<&RecordSender>, now_ns: u64, r: ResetRecord) {
    if let Some(rec) = rec {
        rec.send(&records::RESET_SENT, now_ns, r);
    }
}
