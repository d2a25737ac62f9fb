//! The surgeon's requests to the patient (reset, abort), sent until acknowledged.
//!
//! A request travels on a best-effort path: the patient may be restarting, a router may be
//! down, the sample may be lost. So a request stays *pending* and is re-sent every
//! [`RetriedRequest::RETRY_NS`] with the **same request id** until the patient's mode event
//! acknowledges it, or until it is moot (the patient is no longer in the mode the request
//! answers). The patient honours a request id once per kind (`RecentRequestIds` in
//! `patient_stack::tick::PatientLoop::tick`),
//! so a late retry cannot release a later E-Stop.
//!
//! Sans-IO: `poll` takes the time and what the console last saw, and says which id to send.
//! Request ids start at a random base per console run, so a restarted console's ids do not
//! collide with those its predecessor had honoured.

use teleop_protocol::wire::{AbortRequest, Message, Mode, ResetRequest};

/// One kind of retried request (the console keeps one for resets, one for aborts).
#[derive(Debug)]
pub struct RetriedRequest {
    next_id: u32,
    pending: Option<Pending>,
    /// Requests made (each a new id).
    pub requested: u64,
    /// Sends, first attempts and retries.
    pub attempts: u64,
    /// Requests the patient acknowledged.
    pub acknowledged: u64,
    /// Requests dropped unacknowledged because they became moot.
    pub moot: u64,
}

#[derive(Debug, Clone, Copy)]
struct Pending {
    id: u32,
    last_sent_ns: Option<u64>,
    attempts: u32,
}

/// What `poll` asks the shell to do now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attempt {
    pub request_id: u32,
    /// 1 for the first send, 2.. for retries.
    pub attempt: u32,
}

impl RetriedRequest {
    /// Interval between re-sends of an unacknowledged request, ns.
    pub const RETRY_NS: u64 = 200_000_000;

    /// A request kind whose first id is `first_id` (use a random one per run).
    pub fn new(first_id: u32) -> Self {
        Self { next_id: first_id.max(1), pending: None, requested: 0, attempts: 0, acknowledged: 0, moot: 0 }
    }

    /// Starts a new request (a new id), replacing a pending one.
    pub fn request(&mut self) {
        let id = self.next_id;
        self.next_id = self.next_id.wrapping_add(1).max(1);
        self.requested += 1;
        self.pending = Some(Pending { id, last_sent_ns: None, attempts: 0 });
    }

    /// A request is waiting for its acknowledgement.
    pub fn is_pending(&self) -> bool {
        self.pending.is_some()
    }

    /// The patient acknowledged the pending request (its mode event came).
    pub fn acknowledge(&mut self) {
        if self.pending.take().is_some() {
            self.acknowledged += 1;
        }
    }

    /// At `now_ns`, with `still_needed` (the patient is seen in the mode the request answers):
    /// the id to send now, if any. The first attempt is always sent; retries only while
    /// still needed, and a request no longer needed after its first send is dropped as moot.
    pub fn poll(&mut self, now_ns: u64, still_needed: bool) -> Option<Attempt> {
        let p = self.pending.as_mut()?;
        if p.last_sent_ns.is_some() && !still_needed {
            self.pending = None;
            self.moot += 1;
            return None;
        }
        if p.last_sent_ns.is_some_and(|t| now_ns.saturating_sub(t) < Self::RETRY_NS) {
            return None;
        }
        p.last_sent_ns = Some(now_ns);
        p.attempts += 1;
        self.attempts += 1;
        Some(Attempt { request_id: p.id, attempt: p.attempts })
    }
}

/// Acknowledgements seen so far: mode events with reason `SurgeonReset`, `SurgeonAbort`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Acks {
    pub resets: u64,
    pub aborts: u64,
}

/// A request to put on the session now: which kind, its attempt (with its id) and its send
/// time (Unix ns).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RequestSend {
    /// An abort of the autonomy (else a reset).
    pub abort: bool,
    pub attempt: Attempt,
    pub time_ns: u64,
}

impl RequestSend {
    /// What the request is, for logs.
    pub fn what(&self) -> &'static str {
        if self.abort {
            "abort of the autonomy"
        } else {
            "reset"
        }
    }

    /// The wire message of `session_id`.
    pub fn message(&self, session_id: u32) -> Message {
        let (request_id, time_ns) = (self.attempt.request_id, self.time_ns);
        if self.abort {
            Message::AbortRequest(AbortRequest { session_id, request_id, time_ns })
        } else {
            Message::ResetRequest(ResetRequest { session_id, request_id, time_ns })
        }
    }
}

/// The surgeon's two requests, reset and abort, as the console and the dashboard send them:
/// each a [`RetriedRequest`], acknowledged by the patient's mode events. One mechanism for
/// both processes; the shells put what [`SurgeonRequests::poll`] returns.
#[derive(Debug)]
pub struct SurgeonRequests {
    pub reset: RetriedRequest,
    pub abort: RetriedRequest,
    acks_seen: Acks,
}

impl SurgeonRequests {
    /// Request ids from a random base per run: a restarted process's ids are not those the
    /// patient already honoured.
    pub fn new(random: u64) -> Self {
        Self {
            reset: RetriedRequest::new(random as u32),
            abort: RetriedRequest::new((random >> 32) as u32),
            acks_seen: Acks::default(),
        }
    }

    /// Takes the acknowledgements `acks`, then says what to send at `now_ns` (a monotonic
    /// clock) with the patient last seen in `mode`; the sends carry `wall_ns` (Unix time).
    pub fn poll(&mut self, (now_ns, wall_ns): (u64, u64), mode: Option<Mode>, acks: Acks) -> Vec<RequestSend> {
        if acks.resets != self.acks_seen.resets {
            self.reset.acknowledge();
        }
        if acks.aborts != self.acks_seen.aborts {
            self.abort.acknowledge();
        }
        self.acks_seen = acks;
        let mut sends = Vec::new();
        if let Some(attempt) = self.reset.poll(now_ns, mode == Some(Mode::EStop)) {
            sends.push(RequestSend { abort: false, attempt, time_ns: wall_ns });
        }
        if let Some(attempt) = self.abort.poll(now_ns, mode == Some(Mode::LongTermRecovery)) {
            sends.push(RequestSend { abort: true, attempt, time_ns: wall_ns });
        }
        sends
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn a_request_is_resent_with_its_id_until_acknowledged() {
        let mut r = RetriedRequest::new(77);
        assert_eq!(r.poll(0, true), None, "nothing requested");
        r.request();
        assert_eq!(r.poll(10 * MS, true), Some(Attempt { request_id: 77, attempt: 1 }));
        assert_eq!(r.poll(100 * MS, true), None, "too early for a retry");
        assert_eq!(r.poll(210 * MS, true), Some(Attempt { request_id: 77, attempt: 2 }));
        assert_eq!(r.poll(420 * MS, true), Some(Attempt { request_id: 77, attempt: 3 }));
        r.acknowledge();
        assert_eq!(r.poll(1000 * MS, true), None, "acknowledged: no more sends");
        assert_eq!((r.requested, r.attempts, r.acknowledged, r.moot), (1, 3, 1, 0));
        r.request();
        assert_eq!(r.poll(1100 * MS, true), Some(Attempt { request_id: 78, attempt: 1 }), "a new request, a new id");
    }

    #[test]
    fn the_first_send_goes_out_and_a_moot_request_is_dropped() {
        let mut r = RetriedRequest::new(5);
        r.request();
        assert_eq!(r.poll(0, false), Some(Attempt { request_id: 5, attempt: 1 }), "first attempt always");
        assert_eq!(r.poll(300 * MS, false), None);
        assert!(!r.is_pending());
        assert_eq!(r.moot, 1);
        r.acknowledge();
        assert_eq!(r.acknowledged, 0, "a late acknowledgement of nothing pending counts nothing");
    }

    #[test]
    fn ids_skip_zero_on_wrap() {
        let mut r = RetriedRequest::new(u32::MAX);
        r.request();
        r.request();
        assert_eq!(r.poll(0, true).map(|s| s.request_id), Some(1));
    }

    #[test]
    fn surgeon_requests_send_until_their_mode_event_acknowledges_them() {
        let mut r = SurgeonRequests::new(0x0000_0009_0000_0004);
        r.reset.request();
        r.abort.request();
        let sends = r.poll((0, 42), Some(Mode::EStop), Acks::default());
        assert_eq!(sends.len(), 2);
        let reset = Message::ResetRequest(ResetRequest { session_id: 3, request_id: 4, time_ns: 42 });
        let abort = Message::AbortRequest(AbortRequest { session_id: 3, request_id: 9, time_ns: 42 });
        assert_eq!((sends[0].message(3), sends[1].message(3)), (reset, abort));
        // The abort is moot outside Long-Term Recovery; the reset is re-sent until its ack.
        let sends = r.poll((300 * MS, 43), Some(Mode::EStop), Acks::default());
        assert_eq!(sends.iter().map(|s| (s.abort, s.attempt.attempt)).collect::<Vec<_>>(), [(false, 2)]);
        assert_eq!(r.abort.moot, 1);
        let sends = r.poll((600 * MS, 44), Some(Mode::EStop), Acks { resets: 1, aborts: 0 });
        assert!(sends.is_empty(), "acknowledged: {sends:?}");
        assert_eq!(r.reset.acknowledged, 1);
    }
}
