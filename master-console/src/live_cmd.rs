//! The shells of the live sources (`stream --source keyboard` and `--source gamepad`): a
//! thread reads the terminal or the gamepad and hands [`LiveEvent`]s to the send loop, which
//! applies them to the sans-IO [`LiveTeleop`] at its own sample times.

use std::io::Read;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, Sender, TryRecvError};
use std::sync::Arc;

use anyhow::{anyhow, Result};
use master_console::live_input::{key_event, KeyParser, LiveConfig, LiveEvent, LiveTeleop, Request, KEYBOARD_HELP};
use master_console::source::{CommandSource, SourceInfo, SourceSample};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::wire::ARM_COUNT;

/// The surgeon's requests asked for by a key (the live sources, `--interactive`), taken by
/// the send loop, and what the live source counts for the exit statistics.
#[derive(Clone, Default)]
pub(crate) struct KeyRequests {
    pub reset: Arc<AtomicBool>,
    pub abort: Arc<AtomicBool>,
    /// Motion keys pressed while the dead-man clutch was released (they moved nothing).
    pub ignored_while_released: Arc<AtomicU64>,
}

/// Which device a live source reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Device {
    Keyboard,
    Gamepad,
}

impl Device {
    pub fn from_spec(spec: &str) -> Option<Device> {
        match spec {
            "keyboard" => Some(Device::Keyboard),
            "gamepad" => Some(Device::Gamepad),
            _ => None,
        }
    }
}

/// A person driving the arms live.
pub(crate) struct LiveSource {
    teleop: LiveTeleop,
    device: Device,
    events: Receiver<LiveEvent>,
    requests: KeyRequests,
    input_gone: bool,
    status: String,
    /// Restores the terminal when the source is dropped (keyboard only).
    _terminal: Option<TerminalMode>,
}

/// Opens the device and starts its reader thread.
pub(crate) fn open_live(device: Device, config: LiveConfig, requests: KeyRequests) -> Result<LiveSource> {
    let (tx, rx) = mpsc::channel();
    let terminal = match device {
        Device::Keyboard => {
            let mode = TerminalMode::keys_without_echo()?;
            eprintln!("master-console: keyboard teleoperation\n{KEYBOARD_HELP}");
            spawn_keyboard_reader(tx)?;
            Some(mode)
        }
        Device::Gamepad => {
            gamepad::spawn_reader(tx)?;
            eprintln!("master-console: gamepad teleoperation\n{}", master_console::live_input::GAMEPAD_HELP);
            None
        }
    };
    let teleop = LiveTeleop::new(config, [ArmPose::identity(); ARM_COUNT]);
    Ok(LiveSource {
        teleop,
        device,
        events: rx,
        requests,
        input_gone: false,
        status: String::new(),
        _terminal: terminal,
    })
}

impl LiveSource {
    fn take_events(&mut self, t_s: f64) {
        loop {
            match self.events.try_recv() {
                Ok(event) => match self.teleop.apply(t_s, event) {
                    Some(Request::Reset) => self.requests.reset.store(true, Ordering::SeqCst),
                    Some(Request::Abort) => self.requests.abort.store(true, Ordering::SeqCst),
                    None => {}
                },
                Err(TryRecvError::Empty) => {
                    self.requests.ignored_while_released.store(self.teleop.ignored_while_released, Ordering::Relaxed);
                    break;
                }
                Err(TryRecvError::Disconnected) => {
                    if !self.input_gone {
                        self.input_gone = true;
                        self.teleop.apply(t_s, LiveEvent::Disconnected);
                        tracing::warn!(device = ?self.device, "the input device is gone: the clutch is released, streaming goes on still");
                    }
                    break;
                }
            }
        }
    }

    /// One status line on stderr when the arm, the scale or the clutch changes.
    fn say_status(&mut self) {
        let clutch = if self.teleop.engaged() { "ENGAGED" } else { "released" };
        let status =
            format!("live: PSM{} · scale {:.2} · clutch {clutch}", self.teleop.selected_arm() + 1, self.teleop.scale());
        if status != self.status {
            eprintln!("{status}");
            self.status = status;
        }
    }
}

impl CommandSource for LiveSource {
    fn sample(&mut self, t_s: f64) -> Option<SourceSample> {
        self.take_events(t_s);
        let s = self.teleop.sample(t_s);
        self.say_status();
        Some(s)
    }

    fn duration_s(&self) -> Option<f64> {
        None
    }

    fn describe(&self) -> String {
        format!("live {:?} teleoperation", self.device).to_lowercase()
    }

    fn info(&self) -> SourceInfo {
        SourceInfo {
            kind: format!("{:?}", self.device).to_lowercase(),
            name: "live input".into(),
            samples: None,
            duration_s: None,
            rate_hz: None,
            arms: ARM_COUNT,
            motion_primitive_counts: vec![Default::default(); ARM_COUNT],
            synthetic: false,
            notes: vec!["a person drives the arms; see `master-console stream --help`".into()],
        }
    }
}

fn spawn_keyboard_reader(tx: Sender<LiveEvent>) -> Result<()> {
    std::thread::Builder::new().name("keyboard".into()).spawn(move || {
        let mut parser = KeyParser::default();
        let (mut buf, mut keys) = ([0u8; 64], Vec::new());
        let mut stdin = std::io::stdin().lock();
        loop {
            let n = match stdin.read(&mut buf) {
                Ok(0) => return,
                Ok(n) => n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => {
                    tracing::warn!(error = %e, "reading the keyboard");
                    return;
                }
            };
            keys.clear();
            parser.push(&buf[..n], &mut keys);
            for event in keys.iter().filter_map(|k| key_event(*k)) {
                if tx.send(event).is_err() {
                    return;
                }
            }
        }
    })?;
    Ok(())
}

/// The terminal in non-canonical mode without echo (keys arrive one by one, unprinted);
/// output processing and signals stay as they were, so log lines and Ctrl-C work as usual.
/// Restored on drop.
pub(crate) struct TerminalMode {
    saved: libc::termios,
}

impl TerminalMode {
    fn keys_without_echo() -> Result<Self> {
        // SAFETY: isatty, tcgetattr and tcsetattr on fd 0 with a termios owned here.
        unsafe {
            if libc::isatty(libc::STDIN_FILENO) != 1 {
                return Err(anyhow!(
                    "--source keyboard needs a terminal on stdin (run it in a terminal or in tmux; \
                     scripted input goes through --source mcap:FILE or console-csv:FILE)"
                ));
            }
            let mut saved: libc::termios = std::mem::zeroed();
            if libc::tcgetattr(libc::STDIN_FILENO, &mut saved) != 0 {
                return Err(anyhow!("reading the terminal's mode: {}", std::io::Error::last_os_error()));
            }
            let mut raw = saved;
            raw.c_lflag &= !(libc::ICANON | libc::ECHO);
            raw.c_cc[libc::VMIN] = 1;
            raw.c_cc[libc::VTIME] = 0;
            if libc::tcsetattr(libc::STDIN_FILENO, libc::TCSANOW, &raw) != 0 {
                return Err(anyhow!("setting the terminal's mode: {}", std::io::Error::last_os_error()));
            }
            Ok(Self { saved })
        }
    }
}

impl Drop for TerminalMode {
    fn drop(&mut self) {
        // SAFETY: restores the attributes read from fd 0 in `keys_without_echo`.
        if unsafe { libc::tcsetattr(libc::STDIN_FILENO, libc::TCSANOW, &self.saved) } != 0 {
            eprintln!("master-console: could not restore the terminal (type `stty sane`)");
        }
    }
}

#[cfg(feature = "gamepad")]
mod gamepad {
    use std::sync::mpsc::Sender;
    use std::time::Duration;

    use anyhow::{anyhow, Result};
    use gilrs::{Axis, Button, EventType, Gilrs};
    use master_console::live_input::{pad_events, LiveEvent, PadAxis, PadButton, PadInput};

    pub fn spawn_reader(tx: Sender<LiveEvent>) -> Result<()> {
        let mut gilrs = Gilrs::new().map_err(|e| anyhow!("opening the gamepads: {e}"))?;
        let Some((id, pad)) = gilrs.gamepads().next() else {
            return Err(anyhow!("no gamepad found (plug one in; `--source keyboard` needs none)"));
        };
        tracing::info!(name = pad.name(), "gamepad");
        std::thread::Builder::new().name("gamepad".into()).spawn(move || {
            let mut triggers = [0.0; 2];
            loop {
                let Some(event) = gilrs.next_event_blocking(Some(Duration::from_millis(100))) else { continue };
                if event.id != id {
                    continue;
                }
                let Some(input) = pad_input(event.event) else { continue };
                for e in pad_events(input, &mut triggers) {
                    if tx.send(e).is_err() {
                        return;
                    }
                }
            }
        })?;
        Ok(())
    }

    fn pad_input(event: EventType) -> Option<PadInput> {
        let button = |b: Button, pressed: bool, value: f32| {
            pad_button(b).map(|button| PadInput::Button { button, pressed, value: f64::from(value) })
        };
        match event {
            EventType::ButtonPressed(b, _) => button(b, true, 1.0),
            EventType::ButtonReleased(b, _) => button(b, false, 0.0),
            EventType::ButtonChanged(b @ (Button::LeftTrigger2 | Button::RightTrigger2), v, _) => button(b, v > 0.0, v),
            EventType::AxisChanged(a, v, _) => {
                let axis = match a {
                    Axis::LeftStickX => PadAxis::LeftStickX,
                    Axis::LeftStickY => PadAxis::LeftStickY,
                    Axis::RightStickX => PadAxis::RightStickX,
                    Axis::RightStickY => PadAxis::RightStickY,
                    _ => return None,
                };
                Some(PadInput::Axis(axis, f64::from(v)))
            }
            EventType::Disconnected => Some(PadInput::Disconnected),
            _ => None,
        }
    }

    fn pad_button(b: Button) -> Option<PadButton> {
        Some(match b {
            Button::LeftTrigger => PadButton::LeftShoulder,
            Button::RightTrigger => PadButton::RightShoulder,
            Button::LeftTrigger2 => PadButton::LeftTrigger,
            Button::RightTrigger2 => PadButton::RightTrigger,
            Button::DPadUp => PadButton::DPadUp,
            Button::DPadDown => PadButton::DPadDown,
            Button::DPadLeft => PadButton::DPadLeft,
            Button::DPadRight => PadButton::DPadRight,
            Button::North => PadButton::North,
            Button::East => PadButton::East,
            Button::West => PadButton::West,
            Button::Start => PadButton::Start,
            Button::Select => PadButton::Select,
            _ => return None,
        })
    }
}

#[cfg(not(feature = "gamepad"))]
mod gamepad {
    use std::sync::mpsc::Sender;

    use anyhow::{anyhow, Result};
    use master_console::live_input::LiveEvent;

    pub fn spawn_reader(_tx: Sender<LiveEvent>) -> Result<()> {
        Err(anyhow!(
            "this master-console was built without gamepad support: build it with \
             `cargo build --release -p master-console --features gamepad` (needs libudev-dev: \
             apt-get install libudev-dev pkg-config); `--source keyboard` needs nothing"
        ))
    }
}
