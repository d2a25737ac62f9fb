//! What every node binary shares on its command line: the Zenoh endpoint options and the
//! logging set-up. Behind the `cli` feature so the library crates do not pull in clap.

use std::path::PathBuf;

use crate::net::ZenohOptions;

/// Zenoh endpoint options, flattened into each binary's CLI.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct ZenohArgs {
    /// Zenoh endpoint to listen on (repeatable), e.g. tcp/127.0.0.1:7447.
    #[arg(long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Zenoh endpoint to connect to (repeatable), e.g. tcp/10.0.0.2:7448.
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Zenoh json5 config file (default: peer mode, multicast scouting off).
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
}

impl ZenohArgs {
    pub fn options(&self) -> ZenohOptions {
        ZenohOptions {
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            config_file: self.zenoh_config.clone(),
        }
    }
}

/// Logs to stderr; `RUST_LOG` overrides the default `info,zenoh=warn`.
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
}

/// Logging into `file` instead of stderr, or nowhere when `None`: for a terminal UI, which
/// owns the terminal (a log line written over it would break the screen).
pub fn init_logging_to_file(file: Option<&std::path::Path>) -> std::io::Result<()> {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info,zenoh=warn".into());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_ansi(false);
    match file {
        Some(path) => {
            let f = std::fs::OpenOptions::new().create(true).append(true).open(path)?;
            builder.with_writer(std::sync::Mutex::new(f)).init();
        }
        None => builder.with_writer(std::io::sink).init(),
    }
    Ok(())
}

/// Ends a node binary. An error the user can fix prints one clear message, its causes joined
/// by ": " (`{:#}`), and exits 1. It never prints a stack trace, even with `RUST_BACKTRACE`
/// set: backtraces are for bugs (panics).
pub fn exit_code<E: std::fmt::Display>(result: Result<(), E>) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
