//! `master-console top`: the dashboard process (`master_console::dashboard`). It subscribes
//! to the session's mode events, feedback, live statuses and relay statistics, and shows
//! them in a terminal UI (`master_console::dashboard_tui`, ratatui) or, with `--plain`, as a
//! line a second. With `--allow-reset`, `r` sends the surgeon's reset and `a` the abort
//! (`r` + Enter, `a` + Enter in the plain view), through the console's own
//! [`SurgeonRequests`](master_console::requests::SurgeonRequests).

use std::io::{BufRead, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{anyhow, Result};
use clap::Args;
use master_console::dashboard::Dashboard;
use master_console::requests::{Acks, SurgeonRequests};
use teleop_node::cli::ZenohArgs;
use teleop_node::clock::{unix_time_ns, Clock, MonotonicClock};
use teleop_node::net::open_session;
use teleop_protocol::keys::SessionKeys;
use teleop_protocol::status::{ConsoleStatus, PatientStatus};
use teleop_protocol::wire::{Message, TransitionReason};
use zenoh::Wait;

use crate::surgeon_requests::RequestPublishers;

#[derive(Args)]
pub struct TopArgs {
    /// Session id (selects the key expressions teleop/<session>/...).
    #[arg(long, default_value_t = 1)]
    session: u32,
    /// Print one line a second, starting with the patient's mode, instead of the terminal
    /// UI (for logs, pipes and terminals without a UI).
    #[arg(long)]
    plain: bool,
    /// Let `r` send the surgeon's reset and `a` the abort of the autonomy (in the plain view
    /// `r` + Enter and `a` + Enter). Without it the dashboard only reads.
    #[arg(long)]
    allow_reset: bool,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long, value_name = "SECONDS")]
    duration_s: Option<f64>,
    /// Where the terminal UI writes its log (it owns the terminal, so by default it writes
    /// none; `--plain` logs to stderr as every node does).
    #[arg(long, value_name = "FILE")]
    log: Option<std::path::PathBuf>,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

/// What both views share: the session's state and the requests the keys make.
struct Live {
    clock: MonotonicClock,
    dash: Arc<Mutex<Dashboard>>,
    acks: Arc<Mutex<Acks>>,
    requests: SurgeonRequests,
    pubs: RequestPublishers,
}

impl Live {
    /// Sends what a key asked for and what is due (retries), at `now`.
    fn poll(&mut self, now: u64, typed: &[char]) {
        for c in typed {
            match c {
                'r' => self.requests.reset.request(),
                'a' => self.requests.abort.request(),
                _ => {}
            }
        }
        let mode = self.dash.lock().ok().and_then(|d| d.mode());
        let seen = self.acks.lock().map(|k| *k).unwrap_or_default();
        let sends = self.requests.poll((now, unix_time_ns()), mode, seen);
        self.pubs.put(&sends, now, None);
    }
}

impl TopArgs {
    /// Whether this run draws the terminal UI (and so must not log to the terminal).
    pub fn owns_terminal(&self) -> bool {
        !self.plain
    }
}

pub fn run(a: TopArgs) -> Result<()> {
    if a.owns_terminal() {
        teleop_node::cli::init_logging_to_file(a.log.as_deref())
            .map_err(|e| anyhow!("--log {}: {e}", a.log.as_deref().unwrap_or(std::path::Path::new("-")).display()))?;
        if !std::io::IsTerminal::is_terminal(&std::io::stdout()) {
            return Err(anyhow!(
                "stdout is not a terminal: the terminal UI needs one; use `master-console top --plain`"
            ));
        }
    }
    let keys = SessionKeys::new(a.session);
    let session = open_session(&a.zenoh.options())?;
    let clock = MonotonicClock::new();
    let dash = Arc::new(Mutex::new(Dashboard::default()));
    let acks: Arc<Mutex<Acks>> = Arc::default();
    let subs = subscribe(&session, &keys, a.session, &dash, &acks, clock)?;
    let pubs = RequestPublishers::declare(&session, a.session)?;
    let stop = Arc::new(AtomicBool::new(false));
    let handler_stop = stop.clone();
    ctrlc::set_handler(move || handler_stop.store(true, Ordering::SeqCst))?;
    let mut live =
        Live { clock, dash: dash.clone(), acks, requests: SurgeonRequests::new(crate::new_stream_id()), pubs };
    let end_ns = a.duration_s.map(|d| (d.max(0.0) * 1e9) as u64);
    let running = || !stop.load(Ordering::SeqCst) && end_ns.is_none_or(|e| clock.now_ns() < e);
    if a.plain {
        plain_view(&mut live, a.allow_reset, running)?;
    } else {
        exit_when_the_terminal_hangs_up()?;
        tui_view(&mut live, a.session, a.allow_reset, running)?;
    }
    drop(subs);
    let (mode_events, feedback) = dash.lock().map(|d| (d.mode_events, d.feedback)).unwrap_or_default();
    tracing::info!(
        mode_events,
        feedback,
        resets = live.requests.reset.requested,
        resets_acknowledged = live.requests.reset.acknowledged,
        "top done"
    );
    Ok(())
}

/// Terminal events taken per round of the UI loop.
const MAX_EVENTS_PER_ROUND: usize = 16;

/// How often the watchdog looks for a hang-up of the terminal.
const HANGUP_CHECK_PERIOD: Duration = Duration::from_millis(200);

/// Exit status when the terminal hung up under the UI (as a shell reports death by SIGHUP).
const EXIT_TERMINAL_HUNG_UP: i32 = 129;

/// Ends the process when its terminal hangs up (tmux killed, ssh dropped). The UI loop cannot
/// notice: once the tty is gone, crossterm's `event::poll` keeps re-reading a file descriptor
/// that is always readable and returns nothing, and never returns, whatever its timeout
/// (crossterm-rs/crossterm#793, open). The loop then spins on a core and never looks at
/// `running` again, so neither `--duration-s` nor SIGTERM ends it. `poll(2)` reports POLLHUP
/// even with no events asked for, so the watchdog sees the hang-up without reading the tty.
fn exit_when_the_terminal_hangs_up() -> Result<()> {
    std::thread::Builder::new().name("tty-watchdog".into()).spawn(|| loop {
        if terminal_hung_up(libc::STDOUT_FILENO) {
            tracing::warn!("the terminal hung up: exiting (there is no terminal left to restore)");
            std::process::exit(EXIT_TERMINAL_HUNG_UP);
        }
        std::thread::sleep(HANGUP_CHECK_PERIOD);
    })?;
    Ok(())
}

/// Whether `fd`'s terminal hung up, or `fd` is no longer open.
fn terminal_hung_up(fd: libc::c_int) -> bool {
    let mut probe = libc::pollfd { fd, events: 0, revents: 0 };
    // SAFETY: one pollfd owned here, a timeout of 0 (poll only reports, it reads nothing).
    let ready = unsafe { libc::poll(&mut probe, 1, 0) };
    ready > 0 && probe.revents & (libc::POLLHUP | libc::POLLERR | libc::POLLNVAL) != 0
}

/// The terminal UI: redrawn 5 times a second; `r`, `a` (when allowed), `q`, Esc, Ctrl-C.
/// The terminal is restored on every way out, errors included.
fn tui_view(live: &mut Live, session: u32, allow_reset: bool, running: impl Fn() -> bool) -> Result<()> {
    use ratatui::crossterm::event::{self, Event, KeyCode, KeyEventKind, KeyModifiers};
    let mut terminal = ratatui::try_init().map_err(|e| anyhow!("starting the terminal UI: {e} (try --plain)"))?;
    let outcome = (|| -> Result<()> {
        let mut next_draw_ns = 0u64;
        while running() {
            let now = live.clock.now_ns();
            let mut typed = Vec::new();
            // At most a few events per round: a terminal that went away (tmux killed, ssh
            // dropped) can report events without end, and the loop must still see `running`.
            for _ in 0..MAX_EVENTS_PER_ROUND {
                if !event::poll(Duration::from_millis(20))? {
                    break;
                }
                let Event::Key(k) = event::read()? else { continue };
                if k.kind != KeyEventKind::Press {
                    continue;
                }
                match k.code {
                    KeyCode::Char('q') | KeyCode::Esc => return Ok(()),
                    KeyCode::Char('c') if k.modifiers.contains(KeyModifiers::CONTROL) => return Ok(()),
                    KeyCode::Char(c @ ('r' | 'a')) if allow_reset => typed.push(c),
                    _ => {}
                }
            }
            live.poll(now, &typed);
            if now >= next_draw_ns || !typed.is_empty() {
                next_draw_ns = now + 200_000_000;
                if let Ok(d) = live.dash.lock() {
                    terminal.draw(|f| master_console::dashboard_tui::draw(f, &d, now, session, allow_reset))?;
                }
            }
        }
        Ok(())
    })();
    let restored = ratatui::try_restore();
    outcome?;
    restored.map_err(|e| anyhow!("restoring the terminal: {e} (type `reset`)"))
}

/// A line a second on stdout; `r` + Enter and `a` + Enter on stdin when allowed.
fn plain_view(live: &mut Live, allow_reset: bool, running: impl Fn() -> bool) -> Result<()> {
    let typed: Arc<Mutex<Vec<char>>> = Arc::default();
    if allow_reset {
        let typed = typed.clone();
        std::thread::Builder::new().name("keys".into()).spawn(move || {
            for line in std::io::stdin().lock().lines().map_while(Result::ok) {
                if let (Some(c), Ok(mut t)) = (line.trim().chars().next(), typed.lock()) {
                    t.push(c.to_ascii_lowercase());
                }
            }
        })?;
    }
    let mut next_line_ns = 0u64;
    while running() {
        let now = live.clock.now_ns();
        let keys = typed.lock().map(|mut t| std::mem::take(&mut *t)).unwrap_or_default();
        live.poll(now, &keys);
        if now >= next_line_ns {
            next_line_ns = now + 1_000_000_000;
            if let Ok(d) = live.dash.lock() {
                // Not `println!`, which panics once stdout is gone (a closed pipe or terminal).
                writeln!(std::io::stdout(), "{}", d.plain_line(now, allow_reset))
                    .map_err(|e| anyhow!("writing the status line to stdout: {e}"))?;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}

type Subscribers = Vec<zenoh::pubsub::Subscriber<()>>;

/// Mode events, feedback and relay statistics into the dashboard; acknowledgements counted
/// (resets, aborts) for the retried requests.
fn subscribe(
    session: &zenoh::Session,
    keys: &SessionKeys,
    session_id: u32,
    dash: &Arc<Mutex<Dashboard>>,
    acks: &Arc<Mutex<Acks>>,
    clock: MonotonicClock,
) -> Result<Subscribers> {
    let (d, k) = (dash.clone(), acks.clone());
    let mode = session
        .declare_subscriber(keys.mode.clone())
        .callback(move |s| {
            if let Ok(Message::ModeEvent(e)) = Message::decode(&s.payload().to_bytes()) {
                if e.session_id != session_id {
                    return;
                }
                if let Ok(mut k) = k.lock() {
                    match e.reason {
                        TransitionReason::SurgeonReset => k.resets += 1,
                        TransitionReason::SurgeonAbort => k.aborts += 1,
                        _ => {}
                    }
                }
                if let Ok(mut d) = d.lock() {
                    d.on_mode_event(clock.now_ns(), &e);
                }
            }
        })
        .wait()
        .map_err(|e| anyhow!("subscriber {}: {e}", keys.mode))?;
    let d = dash.clone();
    let feedback = session
        .declare_subscriber(keys.feedback.clone())
        .callback(move |s| {
            if let Ok(Message::RobotFeedback(f)) = Message::decode(&s.payload().to_bytes()) {
                if let (true, Ok(mut d)) = (f.session_id == session_id, d.lock()) {
                    d.on_feedback(clock.now_ns(), &f);
                }
            }
        })
        .wait()
        .map_err(|e| anyhow!("subscriber {}: {e}", keys.feedback))?;
    let stats = subscribe_json(session, &keys.netem_stats, dash, move |d, v: serde_json::Value| d.on_relay_stats(&v))?;
    let patient_status = subscribe_json(session, &keys.patient_status, dash, move |d, v: PatientStatus| {
        d.on_patient_status(clock.now_ns(), &v)
    })?;
    let console_status =
        subscribe_json(session, &keys.console_status, dash, |d, v: ConsoleStatus| d.on_console_status(&v))?;
    Ok(vec![mode, feedback, stats, patient_status, console_status])
}

/// A JSON stream into the dashboard: what does not parse as `T` is skipped (a dashboard
/// shows what it understands).
fn subscribe_json<T: serde::de::DeserializeOwned>(
    session: &zenoh::Session,
    key: &str,
    dash: &Arc<Mutex<Dashboard>>,
    take: impl Fn(&mut Dashboard, T) + Send + Sync + 'static,
) -> Result<zenoh::pubsub::Subscriber<()>> {
    let d = dash.clone();
    session
        .declare_subscriber(key.to_string())
        .callback(move |s| {
            let v: Option<T> = serde_json::from_slice(&s.payload().to_bytes()).ok();
            if let (Some(v), Ok(mut d)) = (v, d.lock()) {
                take(&mut d, v);
            }
        })
        .wait()
        .map_err(|e| anyhow!("subscriber {key}: {e}"))
}
