//! `netem-relay router`: a site's Zenoh router (two-site deployments, `deploy/two-site.sh`).
//!
//! Zenoh in router mode from a json5 config (`configs/zenoh/router-*.json5`), with the
//! access-control list made from the keys module (`teleop_node::acl`) put into it, and the
//! list's denials counted: zenoh reports each decision of its ACL as a trace event, which a
//! logging layer of ours reads whatever `RUST_LOG` says, leaving out the decisions zenoh
//! computes ahead for its cache. The counts are logged as they grow and written, with the
//! endpoints, to the exit statistics. An identity that matches no subject gets no decision
//! events for messages it sends on keys never cached: it is counted once, when it connects
//! (`acl_unknown_identities`).
//!
//! Why our own node and not zenohd: zenohd is a separate crate that builds zenoh with its
//! default features (every transport, the plugin loader) beside ours, so a second zenoh
//! tree; this is the same zenoh the nodes link, in the relay's binary, and adds no build.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use clap::Args;
use teleop_node::cli::ZenohArgs;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::Layer;
use zenoh::Wait;

/// The module whose trace events say what the access-control list allowed and denied.
const ACL_TARGET: &str = "zenoh::net::routing::interceptor::access_control";

#[derive(Args)]
pub struct RouterArgs {
    /// Identities (certificate common names) of the routers this one forwards `teleop/**`
    /// to and from (repeatable).
    #[arg(long = "router-identity", value_name = "CN", default_values_t = ["router-console".to_string(), "router-patient".to_string()])]
    router_identities: Vec<String>,
    /// Run without the access-control list: any peer may put any key. Only for trying a
    /// router on loopback; a deployment keeps the list.
    #[arg(long)]
    no_acl: bool,
    /// Print the access-control list this router enforces (zenoh's `access_control` section,
    /// JSON) and exit.
    #[arg(long)]
    print_acl: bool,
    /// Stop after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long, value_name = "SECONDS")]
    duration_s: Option<f64>,
    /// Also write the exit statistics (JSON) to this file.
    #[arg(long, value_name = "FILE")]
    stats_out: Option<PathBuf>,
    /// The router's Zenoh config: `--zenoh-config configs/zenoh/router-patient.json5`; `--listen`
    /// and `--connect` override its endpoints. The mode is always `router`.
    #[command(flatten)]
    zenoh: ZenohArgs,
}

/// Denials the access-control list reported, counted by a logging layer.
#[derive(Default)]
struct AclDenials {
    /// Messages denied (a put, a declaration, ...).
    denied: AtomicU64,
    /// Connections whose identity matched no subject (everything from them is denied).
    unknown_identities: AtomicU64,
    last: Mutex<String>,
}

struct Message(String);

impl tracing::field::Visit for Message {
    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0 = format!("{value:?}");
        }
    }
}

struct DenialLayer(Arc<AclDenials>);

/// When zenoh first sees a key expression on a link it computes the list's answer for all
/// nine message kinds at once ("caching permissions for ..."), one decision event each, on
/// the same thread, before any message is judged. Those are not denials of a message.
const DECISIONS_PER_CACHE: u32 = 9;

thread_local! {
    /// Decision events still to come from the cache computation under way on this thread.
    static CACHE_DECISIONS_LEFT: std::cell::Cell<u32> = const { std::cell::Cell::new(0) };
}

impl<S: tracing::Subscriber> Layer<S> for DenialLayer {
    fn on_event(&self, event: &tracing::Event<'_>, _: tracing_subscriber::layer::Context<'_, S>) {
        let mut m = Message(String::new());
        event.record(&mut m);
        if m.0.contains("caching permissions for") {
            CACHE_DECISIONS_LEFT.with(|left| left.set(DECISIONS_PER_CACHE));
            return;
        }
        let is_decision = m.0.contains(" is authorized to ") || m.0.contains(" is unauthorized to ");
        // A cached answer is always a message being judged; an uncached one may be the cache
        // being computed (one event per kind for an identity with one subject, as ours have).
        if is_decision && !m.0.starts_with("Using cached result") {
            let in_cache = CACHE_DECISIONS_LEFT.with(|left| {
                let n = left.get();
                left.set(n.saturating_sub(1));
                n > 0
            });
            if in_cache {
                return;
            }
        }
        let counter = if m.0.contains("is unauthorized to") {
            &self.0.denied
        } else if m.0.contains("did not match any configured ACL subject") {
            &self.0.unknown_identities
        } else {
            return;
        };
        counter.fetch_add(1, Ordering::Relaxed);
        if let Ok(mut last) = self.0.last.lock() {
            *last = m.0;
        }
    }
}

/// Logging to stderr as the other commands (`RUST_LOG`, default `info,zenoh=warn`), plus the
/// denial counter on the ACL module's trace events.
fn init_logging_counting_denials() -> Arc<AclDenials> {
    let denials = Arc::new(AclDenials::default());
    let env = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info,zenoh=warn".into());
    let fmt = tracing_subscriber::fmt::layer().with_writer(std::io::stderr).with_filter(env);
    let acl = tracing_subscriber::filter::Targets::new().with_target(ACL_TARGET, tracing::Level::TRACE);
    tracing_subscriber::registry().with(fmt).with(DenialLayer(denials.clone()).with_filter(acl)).init();
    denials
}

/// Every endpoint string under a config key, whatever its shape (a list, or one per mode).
fn endpoints(config: &zenoh::Config, key: &str) -> Vec<String> {
    fn collect(v: &serde_json::Value, out: &mut Vec<String>) {
        match v {
            serde_json::Value::String(s) => out.push(s.clone()),
            serde_json::Value::Array(a) => a.iter().for_each(|x| collect(x, out)),
            serde_json::Value::Object(o) => o.values().for_each(|x| collect(x, out)),
            _ => {}
        }
    }
    let mut out = Vec::new();
    if let Some(v) = config.get_json(key).ok().and_then(|j| serde_json::from_str(&j).ok()) {
        collect(&v, &mut out);
    }
    out
}

fn router_config(a: &RouterArgs) -> Result<(zenoh::Config, Option<serde_json::Value>)> {
    let mut config = teleop_node::net::zenoh_config(&a.zenoh.options())?;
    config.insert_json5("mode", "\"router\"").map_err(|e| anyhow!("setting the router mode: {e}"))?;
    if a.no_acl {
        return Ok((config, None));
    }
    let ids: Vec<&str> = a.router_identities.iter().map(String::as_str).collect();
    let acl = teleop_node::acl::access_control(&ids);
    config.insert_json5("access_control", &acl.to_string()).map_err(|e| anyhow!("the access-control list: {e}"))?;
    Ok((config, Some(acl)))
}

pub fn run(a: RouterArgs) -> Result<()> {
    if a.print_acl {
        let ids: Vec<&str> = a.router_identities.iter().map(String::as_str).collect();
        println!("{}", serde_json::to_string_pretty(&teleop_node::acl::access_control(&ids))?);
        return Ok(());
    }
    let denials = init_logging_counting_denials();
    let (config, acl) = router_config(&a)?;
    let (listen, connect) = (endpoints(&config, "listen/endpoints"), endpoints(&config, "connect/endpoints"));
    // QUIC is this build's one mutually authenticated transport (TLS 1.3 with client certificates).
    let mtls_only = !listen.is_empty() && listen.iter().chain(&connect).all(|e| e.starts_with("quic/"));
    if acl.is_none() {
        tracing::warn!("no access-control list (--no-acl): any peer may put any key");
    }
    if !mtls_only {
        tracing::warn!(
            "not every endpoint is quic/: peers are not authenticated (listen {listen:?}, connect {connect:?})"
        );
    }
    let session = zenoh::open(config).wait().map_err(|e| anyhow!("could not open the router: {e}"))?;
    tracing::info!(zid = %session.zid(), ?listen, ?connect, acl = acl.is_some(), "router up");
    let stop = Arc::new(AtomicBool::new(false));
    let handler_stop = stop.clone();
    ctrlc::set_handler(move || handler_stop.store(true, Ordering::SeqCst)).context("installing the signal handler")?;
    let started = Instant::now();
    let mut reported = (0, 0);
    while !stop.load(Ordering::SeqCst) && !a.duration_s.is_some_and(|d| started.elapsed().as_secs_f64() >= d) {
        std::thread::sleep(Duration::from_millis(100));
        let now = (denials.denied.load(Ordering::Relaxed), denials.unknown_identities.load(Ordering::Relaxed));
        if now != reported {
            let last = denials.last.lock().map(|l| l.clone()).unwrap_or_default();
            tracing::warn!(denied = now.0, unknown_identities = now.1, "access-control denials; last: {last}");
            reported = now;
        }
    }
    session.close().wait().map_err(|e| anyhow!("closing the router: {e}"))?;
    let stats = serde_json::json!({
        "router": true, "acl": acl.is_some(), "router_identities": a.router_identities,
        "listen": listen, "connect": connect, "mtls_only": mtls_only,
        "acl_denied": denials.denied.load(Ordering::Relaxed),
        "acl_unknown_identities": denials.unknown_identities.load(Ordering::Relaxed),
        "acl_last_denial": denials.last.lock().map(|l| l.clone()).unwrap_or_default(),
        "uptime_s": started.elapsed().as_secs_f64(),
    });
    let text = serde_json::to_string_pretty(&stats)?;
    println!("{text}");
    if let Some(path) = &a.stats_out {
        std::fs::write(path, &text).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
