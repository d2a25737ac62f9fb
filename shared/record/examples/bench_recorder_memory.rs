//! How much memory a recording keeps per chunk: the MCAP writer holds one chunk index per
//! finished chunk (for the summary section it writes at the end), so a recorder's resident
//! memory grows with the recording's length. Writes `--hours` of chunks at the recorder's
//! flush period on 15 channels (a patient recording's) as fast as it can, and prints the
//! resident-memory growth per chunk and per hour of recording (Linux, `/proc/self/status`).
//!
//!   cargo run --release -p teleop-record --example bench_recorder_memory -- --hours 10

use std::collections::BTreeMap;

use teleop_record::{Recorder, SchemaDef};

fn rss_kb() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let hours: f64 =
        args.iter().position(|a| a == "--hours").and_then(|i| args.get(i + 1)).map_or(Ok(10.0), |h| h.parse())?;
    let chunks_per_hour = 3600.0 / Recorder::FLUSH_PERIOD.as_secs_f64();
    let chunks = (hours * chunks_per_hour) as u64;
    let dir = tempfile::tempdir()?;
    let mut rec = Recorder::create(&dir.path().join("bench.mcap"), 0, BTreeMap::new())?;
    let schema = SchemaDef { name: "bench.Value", jsonschema: "{}" };
    let topics: Vec<String> = (0..15).map(|i| format!("/bench/topic_{i}")).collect();
    for t in &topics {
        rec.add_channel(t, schema)?;
    }
    let value = serde_json::json!({"seq": 1, "x": [0.1, 0.2, 0.3]});
    let warm = (chunks / 10).max(100);
    let mut rss_after_warmup = 0;
    for c in 0..chunks {
        if c == warm {
            rss_after_warmup = rss_kb();
        }
        for (i, t) in topics.iter().enumerate() {
            rec.write(t, c * 500_000_000 + i as u64, &value)?;
        }
        rec.flush()?;
    }
    let grown_kb = rss_kb().saturating_sub(rss_after_warmup) as f64;
    let per_chunk_b = grown_kb * 1024.0 / (chunks - warm) as f64;
    println!(
        "{chunks} chunks ({hours} h at one per {:?}): {:.0} bytes per chunk after warm-up, {:.0} KiB per hour of recording",
        Recorder::FLUSH_PERIOD,
        per_chunk_b,
        per_chunk_b * chunks_per_hour / 1024.0
    );
    rec.finish()?;
    Ok(())
}
