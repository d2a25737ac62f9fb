//! Zenoh session set-up shared by the three node shells: peer mode, multicast scouting off,
//! explicit listen and connect endpoints (the reproducible set-up for loopback, namespaces and
//! two-host sessions). A Zenoh json5 config file (`--zenoh-config`) can replace the defaults.

use std::path::PathBuf;

use thiserror::Error;

/// Endpoint options every node accepts (flattened into each binary's CLI).
#[derive(Clone, Debug, Default)]
pub struct ZenohOptions {
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// A Zenoh json5 config; `listen`/`connect` given on the command line override it.
    pub config_file: Option<PathBuf>,
}

#[derive(Debug, Error)]
pub enum NetError {
    #[error("zenoh config {path}: {message}")]
    ConfigFile { path: String, message: String },
    #[error("invalid zenoh endpoint `{endpoint}` (expected e.g. tcp/127.0.0.1:7447): {message}")]
    Endpoint { endpoint: String, message: String },
    #[error("zenoh config key `{key}`: {message}")]
    Config { key: String, message: String },
    #[error("could not open the zenoh session: {0} (is another process listening on the same endpoint?)")]
    Open(String),
}

fn json_list(items: &[String]) -> String {
    let quoted: Vec<String> =
        items.iter().map(|s| serde_json::to_string(s).unwrap_or_else(|_| "\"\"".into())).collect();
    format!("[{}]", quoted.join(","))
}

fn insert(config: &mut zenoh::Config, key: &str, value: &str) -> Result<(), NetError> {
    config.insert_json5(key, value).map_err(|e| NetError::Config { key: key.to_string(), message: e.to_string() })
}

/// Builds the Zenoh config described by `opts`.
pub fn zenoh_config(opts: &ZenohOptions) -> Result<zenoh::Config, NetError> {
    let mut config = match &opts.config_file {
        Some(path) => zenoh::Config::from_file(path)
            .map_err(|e| NetError::ConfigFile { path: path.display().to_string(), message: e.to_string() })?,
        None => {
            let mut c = zenoh::Config::default();
            insert(&mut c, "mode", "\"peer\"")?;
            insert(&mut c, "scouting/multicast/enabled", "false")?;
            c
        }
    };
    for e in opts.listen.iter().chain(&opts.connect) {
        validate_endpoint(e)?;
    }
    if !opts.listen.is_empty() {
        insert(&mut config, "listen/endpoints", &json_list(&opts.listen))?;
    }
    if !opts.connect.is_empty() {
        insert(&mut config, "connect/endpoints", &json_list(&opts.connect))?;
    }
    Ok(config)
}

/// Checks the `proto/host:port` shape so a typo fails at start with a clear message.
pub fn validate_endpoint(e: &str) -> Result<(), NetError> {
    let err = |m: &str| NetError::Endpoint { endpoint: e.to_string(), message: m.to_string() };
    let (proto, addr) = e.split_once('/').ok_or_else(|| err("missing `proto/`"))?;
    if proto != "tcp" && proto != "quic" {
        return Err(err("this build supports the tcp and quic (mutual TLS) transports only"));
    }
    let (_, port) = addr.rsplit_once(':').ok_or_else(|| err("missing `:port`"))?;
    port.parse::<u16>().map_err(|_| err("port is not a number in 0..=65535"))?;
    Ok(())
}

/// Opens a session with the given options. Says so first: a client whose config waits for
/// its router (`connect.timeout_ms: -1`, as the two-site configs do) blocks here until the
/// router answers, and the line tells where it is waiting.
pub fn open_session(opts: &ZenohOptions) -> Result<zenoh::Session, NetError> {
    use zenoh::Wait;
    let config = zenoh_config(opts)?;
    tracing::info!(
        connect = ?opts.connect,
        listen = ?opts.listen,
        config = ?opts.config_file,
        "opening the zenoh session (a client waits here until its router answers)"
    );
    zenoh::open(config).wait().map_err(|e| NetError::Open(e.to_string()))
}

/// Whether a publisher has any subscriber right now, kept current by Zenoh's matching
/// listener. A `put` with no subscriber succeeds and the sample is gone; this is how a node
/// notices that its peer died and counts what it could not deliver.
pub struct SubscriberPresence {
    present: std::sync::Arc<std::sync::atomic::AtomicBool>,
    _listener: zenoh::matching::MatchingListener<()>,
}

impl SubscriberPresence {
    /// Watches `publisher`; `on_change(present)` runs on every change (Zenoh's thread).
    pub fn watch(
        publisher: &zenoh::pubsub::Publisher<'_>,
        on_change: impl Fn(bool) + Send + Sync + 'static,
    ) -> Result<Self, NetError> {
        use std::sync::atomic::Ordering;
        use zenoh::Wait;
        let initial =
            publisher.matching_status().wait().map_err(|e| NetError::Open(format!("matching status: {e}")))?.matching();
        let present = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(initial));
        let flag = present.clone();
        let listener = publisher
            .matching_listener()
            .callback(move |status| {
                flag.store(status.matching(), Ordering::Relaxed);
                on_change(status.matching());
            })
            .wait()
            .map_err(|e| NetError::Open(format!("matching listener: {e}")))?;
        Ok(Self { present, _listener: listener })
    }

    /// Some subscriber matches the publisher's key now.
    pub fn present(&self) -> bool {
        self.present.load(std::sync::atomic::Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two real peers on loopback: the publisher sees a subscriber come and go.
    #[test]
    fn presence_follows_a_subscriber_coming_and_going() {
        use zenoh::Wait;
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let a = open_session(&ZenohOptions { listen: vec![format!("tcp/127.0.0.1:{port}")], ..Default::default() })
            .unwrap();
        let b = open_session(&ZenohOptions { connect: vec![format!("tcp/127.0.0.1:{port}")], ..Default::default() })
            .unwrap();
        let publisher = a.declare_publisher("teleop/test/presence").wait().unwrap();
        let changes = std::sync::Arc::new(std::sync::atomic::AtomicU32::new(0));
        let seen = changes.clone();
        let presence = SubscriberPresence::watch(&publisher, move |_| {
            seen.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        })
        .unwrap();
        let wait_for = |want: bool| {
            let t0 = std::time::Instant::now();
            while presence.present() != want && t0.elapsed() < std::time::Duration::from_secs(10) {
                std::thread::sleep(std::time::Duration::from_millis(10));
            }
            presence.present() == want
        };
        assert!(!presence.present());
        let sub = b.declare_subscriber("teleop/test/presence").callback(|_| {}).wait().unwrap();
        assert!(wait_for(true), "the subscriber was not seen");
        drop(sub);
        assert!(wait_for(false), "the subscriber's departure was not seen");
        assert!(changes.load(std::sync::atomic::Ordering::Relaxed) >= 2);
    }

    #[test]
    fn endpoint_validation_names_the_problem() {
        assert!(validate_endpoint("tcp/127.0.0.1:7447").is_ok());
        assert!(validate_endpoint("tcp/[::1]:7447").is_ok());
        assert!(matches!(validate_endpoint("127.0.0.1:7447"), Err(NetError::Endpoint { .. })));
        assert!(validate_endpoint("quic/10.77.2.2:7447").is_ok());
        assert!(matches!(validate_endpoint("tls/10.77.2.2:7447"), Err(NetError::Endpoint { .. })));
        assert!(matches!(validate_endpoint("udp/127.0.0.1:7447"), Err(NetError::Endpoint { .. })));
        assert!(matches!(validate_endpoint("tcp/127.0.0.1:99999"), Err(NetError::Endpoint { .. })));
    }

    #[test]
    fn config_has_peer_mode_and_no_multicast() {
        let opts = ZenohOptions {
            listen: vec!["tcp/127.0.0.1:17447".into()],
            connect: vec!["tcp/127.0.0.1:17448".into()],
            config_file: None,
        };
        let c = zenoh_config(&opts).unwrap();
        assert_eq!(c.get_json("mode").unwrap(), "\"peer\"");
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert!(c.get_json("listen/endpoints").unwrap().contains("17447"));
        assert!(c.get_json("connect/endpoints").unwrap().contains("17448"));
    }
}
