//! Verdict traces: every packet's fate written to a CSV file, and replayed instead of the
//! models so that an experiment repeats with exactly the same losses and delays.
//!
//! ```text
//! index,arrival_ns,outcome,delay_ns,copies
//! 0,0,deliver,1250000,1
//! 1,2000000,loss,0,0
//! 2,4000000,outage,0,0
//! ```
//!
//! `index` counts packets in arrival order; replay matches by index, so the replayed run sees
//! the same verdict for its n-th packet, whatever its arrival time.

use std::io::{BufRead, Write};
use std::path::Path;

use thiserror::Error;

/// One packet's fate.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    Deliver { delay_ns: u64, copies: u8 },
    Loss,
    Outage,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TraceRecord {
    pub index: u64,
    pub arrival_ns: u64,
    pub outcome: Outcome,
}

#[derive(Debug, Error)]
pub enum TraceError {
    #[error("trace {path}: {message}")]
    Io { path: String, message: String },
    #[error("trace {path}:{line}: {message}")]
    Parse { path: String, line: usize, message: String },
}

pub const HEADER: &str = "index,arrival_ns,outcome,delay_ns,copies";

/// Writes records as CSV lines.
pub struct TraceWriter<W: Write> {
    out: W,
}

impl<W: Write> TraceWriter<W> {
    pub fn new(mut out: W) -> std::io::Result<Self> {
        writeln!(out, "{HEADER}")?;
        Ok(Self { out })
    }

    pub fn write(&mut self, r: &TraceRecord) -> std::io::Result<()> {
        let (name, delay, copies) = match r.outcome {
            Outcome::Deliver { delay_ns, copies } => ("deliver", delay_ns, copies),
            Outcome::Loss => ("loss", 0, 0),
            Outcome::Outage => ("outage", 0, 0),
        };
        writeln!(self.out, "{},{},{},{},{}", r.index, r.arrival_ns, name, delay, copies)
    }

    pub fn finish(mut self) -> std::io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
}

/// Reads a trace file.
pub fn read_trace(path: &Path) -> Result<Vec<TraceRecord>, TraceError> {
    let p = path.display().to_string();
    let f = std::fs::File::open(path).map_err(|e| TraceError::Io { path: p.clone(), message: e.to_string() })?;
    let mut out = Vec::new();
    for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
        let line = line.map_err(|e| TraceError::Io { path: p.clone(), message: e.to_string() })?;
        let err = |m: &str| TraceError::Parse { path: p.clone(), line: i + 1, message: m.to_string() };
        if i == 0 {
            if line.trim() != HEADER {
                return Err(err(&format!("expected the header `{HEADER}`")));
            }
            continue;
        }
        if line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.trim().split(',').collect();
        if f.len() != 5 {
            return Err(err("expected 5 comma-separated fields"));
        }
        let num =
            |s: &str, what: &str| s.parse::<u64>().map_err(|_| err(&format!("{what} is not a non-negative integer")));
        let index = num(f[0], "index")?;
        if index != out.len() as u64 {
            return Err(err(&format!("index {index} out of sequence (expected {})", out.len())));
        }
        let outcome = match f[2] {
            "deliver" => Outcome::Deliver {
                delay_ns: num(f[3], "delay_ns")?,
                copies: u8::try_from(num(f[4], "copies")?).map_err(|_| err("copies must be at most 255"))?,
            },
            "loss" => Outcome::Loss,
            "outage" => Outcome::Outage,
            other => return Err(err(&format!("unknown outcome `{other}` (deliver | loss | outage)"))),
        };
        out.push(TraceRecord { index, arrival_ns: num(f[1], "arrival_ns")?, outcome });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_read_round_trip_and_errors_name_the_line() {
        let recs = vec![
            TraceRecord { index: 0, arrival_ns: 0, outcome: Outcome::Deliver { delay_ns: 5, copies: 2 } },
            TraceRecord { index: 1, arrival_ns: 7, outcome: Outcome::Loss },
            TraceRecord { index: 2, arrival_ns: 9, outcome: Outcome::Outage },
        ];
        let dir = std::env::temp_dir().join(format!("netem-trace-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.csv");
        let mut w = TraceWriter::new(std::fs::File::create(&path).unwrap()).unwrap();
        for r in &recs {
            w.write(r).unwrap();
        }
        w.finish().unwrap();
        assert_eq!(read_trace(&path).unwrap(), recs);
        std::fs::write(&path, format!("{HEADER}\n0,0,deliver,1,1\n1,5,teleport,0,0\n")).unwrap();
        let e = read_trace(&path).unwrap_err().to_string();
        assert!(e.contains("t.csv:3") && e.contains("teleport"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
