//! The node's inputs: the surgeon's commands, resets and aborts from Zenoh, through the
//! ingress guard, time-stamped, recorded and handed to the control thread.

use super::*;

pub(super) enum Input {
    Command(ReceivedCommand),
    Request(SurgeonRequest),
}

/// The Zenoh subscriptions feeding the control thread (kept alive while they are held).
pub(super) struct Inputs {
    pub(super) rx: Receiver<Input>,
    pub(super) malformed: Arc<AtomicU64>,
    /// Resets and aborts refused: malformed, of another kind, or of another session.
    pub(super) requests_refused: Arc<AtomicU64>,
    /// Inputs the control thread had already stopped taking (only at shutdown).
    pub(super) undelivered: Arc<AtomicU64>,
    pub(super) _cmd_sub: zenoh::pubsub::Subscriber<()>,
    pub(super) _reset_sub: zenoh::pubsub::Subscriber<()>,
    pub(super) _abort_sub: zenoh::pubsub::Subscriber<()>,
}

/// Subscribes to the surgeon's commands and resets: through the ingress guard, stamp
/// `recv_ns`, record, hand on.
pub(super) fn subscribe_inputs(
    session: &zenoh::Session,
    keys: [&str; 3],
    session_id: u32,
    clock: MonotonicClock,
    recording: &Recording,
) -> Result<Inputs> {
    let [cmd_key, reset_key, abort_key] = keys;
    let (tx, rx) = mpsc::channel::<Input>();
    let (malformed, requests_refused) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    let undelivered = Arc::new(AtomicU64::new(0));
    let (cmd_tx, cmd_undelivered, cmd_rec) = (tx.clone(), undelivered.clone(), recording.clone());
    let ingress = Ingress::counting_into(cmd_key, malformed.clone());
    let cmd_sub = session
        .declare_subscriber(cmd_key.to_string())
        .callback(move |sample| {
            let now = clock.now_ns();
            match ingress.admit(sample.payload(), now, |m| match m {
                Message::SurgeonCommand(command) => Ok(command),
                other => Err(format!("unexpected {:?} on the command key", other.kind())),
            }) {
                Ok((_, command)) => {
                    cmd_rec.send(&records::COMMAND_RECEIVED, now, CommandRecord::new(&command, Some(now)));
                    if cmd_tx.send(Input::Command(ReceivedCommand { recv_ns: now, command })).is_err() {
                        cmd_undelivered.fetch_add(1, Ordering::Relaxed);
                    }
                }
                Err(Refused { len, error }) => cmd_rec.send(&records::MALFORMED, now, MalformedRecord { len, error }),
            }
        })
        .wait()
        .map_err(|e| anyhow!("subscriber {cmd_key}: {e}"))?;
    let requests =
        RequestInputs { session_id, clock, recording, tx: &tx, undelivered: &undelivered, refused: &requests_refused };
    let reset_sub = requests.subscribe(session, reset_key)?;
    let abort_sub = requests.subscribe(session, abort_key)?;
    Ok(Inputs {
        rx,
        malformed,
        requests_refused,
        undelivered,
        _cmd_sub: cmd_sub,
        _reset_sub: reset_sub,
        _abort_sub: abort_sub,
    })
}

/// What the reset and abort subscribers share.
pub(super) struct RequestInputs<'a> {
    pub(super) session_id: u32,
    pub(super) clock: MonotonicClock,
    pub(super) recording: &'a Recording,
    pub(super) tx: &'a mpsc::Sender<Input>,
    pub(super) undelivered: &'a Arc<AtomicU64>,
    /// Requests refused: malformed, of another kind, or of another session.
    pub(super) refused: &'a Arc<AtomicU64>,
}

impl RequestInputs<'_> {
    /// Subscribes to the surgeon's resets or aborts on `key` (this session's only): record
    /// each (`/patient/reset`, with its kind) and hand it to the control thread.
    pub(super) fn subscribe(&self, session: &zenoh::Session, key: &str) -> Result<zenoh::pubsub::Subscriber<()>> {
        let (rec, undelivered, tx) = (self.recording.clone(), self.undelivered.clone(), self.tx.clone());
        let (clock, session_id) = (self.clock, self.session_id);
        let ingress = Ingress::counting_into(key, self.refused.clone());
        session
            .declare_subscriber(key.to_string())
            .callback(move |sample| {
                let now = clock.now_ns();
                let Ok((_, (kind, request_id, time_ns))) = ingress.admit(sample.payload(), now, |m| match m {
                    Message::ResetRequest(r) if r.session_id == session_id => {
                        Ok((RequestKind::Reset, r.request_id, r.time_ns))
                    }
                    Message::AbortRequest(r) if r.session_id == session_id => {
                        Ok((RequestKind::Abort, r.request_id, r.time_ns))
                    }
                    Message::ResetRequest(_) | Message::AbortRequest(_) => Err("a request of another session".into()),
                    other => Err(format!("unexpected {:?} on a request key", other.kind())),
                }) else {
                    return;
                };
                let abort = kind == RequestKind::Abort;
                let record = ResetRecord { request_id: request_id.into(), time_ns, abort };
                rec.send(&records::PATIENT_RESET, now, record);
                if tx.send(Input::Request(SurgeonRequest { request_id, kind })).is_err() {
                    undelivered.fetch_add(1, Ordering::Relaxed);
                }
            })
            .wait()
            .map_err(|e| anyhow!("subscriber {key}: {e}"))
    }
}
