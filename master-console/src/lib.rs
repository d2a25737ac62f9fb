//! # master-console
//!
//! The surgeon side: [`source`]s of surgeon motion (a scripted bimanual peg transfer, recorded
//! COMPASS trials, a person at the keyboard or a gamepad through [`live_input`]) sampled at the send rate and streamed as incremental commands with
//! sequence numbers over Zenoh by the `master-console` binary, which also follows the
//! patient's feedback and mode events and sends the surgeon's reset and abort, each
//! re-sent until acknowledged ([`requests`]).

// Per-arm code indexes parallel `[_; ARM_COUNT]` arrays; index loops read clearer there.
#![allow(clippy::needless_range_loop)]

pub mod dashboard;
pub mod dashboard_tui;
pub mod live_input;
pub mod patient_mode;
pub mod requests;
pub mod round_trip;
pub mod sender;
pub mod source;
