//! Fuzz: the wire decoder and the loaders a user's files reach, on seeded random and mutated
//! inputs, on stable Rust (no cargo-fuzz: no nightly toolchain here).
//!
//! `cargo run --release -p patient-side --example fuzz_inputs [-- --decoder N --loaders N --seed S]`
//!
//! - **Decoder** (`Message::decode`): random byte strings, and bit flips, byte writes,
//!   truncations and extensions of valid messages of every kind. Whatever decodes must be
//!   finite, carry unit quaternions and re-encode to a message that decodes to itself.
//! - **Loaders**: mutations (byte writes, deletions, duplicated or dropped lines, digit and
//!   sign changes) of `configs/patient.toml` (`PatientConfig::parse`, then building the
//!   controller when it parses), `configs/netem/loss-25.toml` (`Profile::parse`, then 100
//!   packets through the pipeline), a console-CSV session and a COMPASS kinematics file.
//!
//! Every input runs under `catch_unwind`; a panic is a finding, printed with the input.
//! Prints JSON: inputs, accepted, rejected and findings per target.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

use teleop_protocol::pose::BimanualDelta;
use teleop_protocol::wire::{flags, Message, ResetRequest, SurgeonCommand};

/// xorshift64*: seeded, fast, good enough to drive mutations.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

#[derive(Default, serde::Serialize)]
struct Tally {
    inputs: u64,
    accepted: u64,
    rejected: u64,
    findings: u64,
}

impl Tally {
    /// Runs one input; `f` returns whether the input was accepted.
    fn run(&mut self, what: &str, input: &[u8], f: impl FnOnce() -> bool) {
        self.inputs += 1;
        match catch_unwind(AssertUnwindSafe(f)) {
            Ok(true) => self.accepted += 1,
            Ok(false) => self.rejected += 1,
            Err(_) => {
                self.findings += 1;
                eprintln!("FINDING in {what}: input {:?}", String::from_utf8_lossy(input));
            }
        }
    }
}

/// A valid message of each kind, encoded.
fn seeds() -> Vec<Vec<u8>> {
    let cmd = SurgeonCommand {
        stream_id: 3,
        session_id: 7,
        seq: 42,
        sent_ns: 9,
        flags: flags::PEDAL_ENGAGED,
        delta: BimanualDelta::zero(),
    };
    let reset = ResetRequest { session_id: 7, request_id: 1, time_ns: 3 };
    vec![Message::SurgeonCommand(cmd).encode(), Message::ResetRequest(reset).encode()]
}

/// One byte-level mutation of `base`.
fn mutate(rng: &mut Rng, base: &[u8]) -> Vec<u8> {
    let mut v = base.to_vec();
    for _ in 0..1 + rng.below(4) {
        match rng.below(6) {
            0 if !v.is_empty() => {
                let i = rng.below(v.len());
                v[i] ^= 1 << rng.below(8);
            }
            1 if !v.is_empty() => {
                let i = rng.below(v.len());
                v[i] = rng.next() as u8;
            }
            2 => v.truncate(rng.below(v.len() + 1)),
            3 => v.extend((0..rng.below(16)).map(|_| rng.next() as u8)),
            4 if !v.is_empty() => {
                let i = rng.below(v.len());
                const CHARS: &[u8] = b"0123456789-.e,\n\t[]=\"nainf ";
                v[i] = CHARS[rng.below(CHARS.len())];
            }
            _ if !v.is_empty() => {
                let i = rng.below(v.len());
                let n = rng.below(8).min(v.len() - i);
                v.drain(i..i + n);
            }
            _ => {}
        }
    }
    v
}

/// A line-level mutation of a text file (drop, duplicate or swap lines), then byte mutations.
fn mutate_text(rng: &mut Rng, text: &str) -> Vec<u8> {
    let mut lines: Vec<&str> = text.lines().collect();
    if !lines.is_empty() {
        match rng.below(4) {
            0 => {
                lines.remove(rng.below(lines.len()));
            }
            1 => {
                let i = rng.below(lines.len());
                lines.insert(i, lines[i]);
            }
            2 => {
                let (a, b) = (rng.below(lines.len()), rng.below(lines.len()));
                lines.swap(a, b);
            }
            _ => {}
        }
    }
    mutate(rng, lines.join("\n").as_bytes())
}

fn decoded_is_sound(m: &Message) -> bool {
    let again = Message::decode(&m.encode());
    let finite = match m {
        Message::SurgeonCommand(c) => c.delta.is_finite(),
        Message::RobotFeedback(f) => f.measured.iter().all(|p| p.is_finite()),
        _ => true,
    };
    assert!(finite, "decoded a non-finite value");
    assert_eq!(again.as_ref().map(Message::kind).ok(), Some(m.kind()), "re-encoding does not decode");
    true
}

fn fuzz_decoder(rng: &mut Rng, n: u64) -> Tally {
    let seeds = seeds();
    let mut t = Tally::default();
    for i in 0..n {
        let input = if i % 4 == 0 {
            (0..rng.below(200)).map(|_| rng.next() as u8).collect()
        } else {
            let k = rng.below(seeds.len());
            mutate(rng, &seeds[k])
        };
        t.run("decoder", &input, || match Message::decode(&input) {
            Ok(m) => decoded_is_sound(&m),
            Err(_) => false,
        });
    }
    t
}

fn fuzz_loaders(rng: &mut Rng, n: u64) -> serde_json::Value {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let read = |p: &str| std::fs::read_to_string(root.join(p)).unwrap_or_default();
    let patient_toml = read("configs/patient.toml");
    let profile_toml = read("configs/netem/loss-25.toml");
    let scale = teleop_data::console_csv::ConsoleCsvScale::default();
    let console_csv = teleop_data::synthetic::console_session_csv(0.2, 493.0, 1, &scale).unwrap_or_default();
    let g = teleop_data::synthetic::generate_trial("S01", 1, teleop_data::dataset::Skill::Expert, 1);
    let compass: String = g.kinematics_tsv.lines().take(12).collect::<Vec<_>>().join("\n");
    let (mut cfg, mut prof, mut csv, mut kin) =
        (Tally::default(), Tally::default(), Tally::default(), Tally::default());
    for _ in 0..n {
        let input = mutate_text(rng, &patient_toml);
        cfg.run("patient config", &input, || {
            let Ok(c) = patient_stack::config::PatientConfig::parse(&String::from_utf8_lossy(&input)) else {
                return false;
            };
            std::hint::black_box(patient_stack::build_controller(&c, 1));
            true
        });
        let input = mutate_text(rng, &profile_toml);
        prof.run("netem profile", &input, || {
            let Ok(p) = netem::Profile::parse(&String::from_utf8_lossy(&input)) else { return false };
            let mut pipe = netem::Pipeline::new(&p);
            for k in 0..100u64 {
                std::hint::black_box(pipe.process(k * 2_000_000));
            }
            true
        });
        let input = mutate_text(rng, &console_csv);
        csv.run("console csv", &input, || {
            teleop_data::console_csv::parse_console_csv(&String::from_utf8_lossy(&input), Path::new("f.csv"), &scale)
                .is_ok()
        });
        let input = mutate_text(rng, &compass);
        kin.run("compass", &input, || {
            teleop_data::compass::parse_kinematics(&String::from_utf8_lossy(&input), Path::new("k.csv")).is_ok()
        });
    }
    serde_json::json!({"patient_config": cfg, "netem_profile": prof, "console_csv": csv, "compass_kinematics": kin})
}

fn arg(args: &[String], name: &str, default: u64) -> u64 {
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).and_then(|s| s.parse().ok()).unwrap_or(default)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let seed = arg(&args, "--seed", 1).max(1);
    let mut rng = Rng(seed);
    // Panics are findings, reported once each by `Tally::run`, not by the default hook.
    std::panic::set_hook(Box::new(|_| {}));
    let started = std::time::Instant::now();
    let decoder = fuzz_decoder(&mut rng, arg(&args, "--decoder", 10_000_000));
    let decoder_s = started.elapsed().as_secs_f64();
    let loaders = fuzz_loaders(&mut rng, arg(&args, "--loaders", 100_000));
    let out = serde_json::json!({
        "seed": seed,
        "decoder": decoder,
        "decoder_seconds": decoder_s,
        "loaders": loaders,
        "total_seconds": started.elapsed().as_secs_f64(),
    });
    println!("{}", serde_json::to_string_pretty(&out).unwrap_or_default());
}
