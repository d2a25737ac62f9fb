//! Helpers for the end-to-end tests: find the workspace's binaries, pick free loopback
//! ports, run processes that are killed if a test fails, and show their logs.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// The directory holding this build's binaries (`target/<profile>`), found from the test
/// executable's own path (`target/<profile>/deps/<test>`).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("current_exe");
    let deps = exe.parent().expect("deps dir");
    deps.parent().expect("profile dir").to_path_buf()
}

/// Path of a workspace binary. `cargo test --workspace` builds every binary of a package
/// with integration tests, and each node crate has some (`*/tests/cli.rs`).
pub fn binary(name: &str) -> PathBuf {
    let p = bin_dir().join(name);
    assert!(
        p.exists(),
        "{} not built: run `cargo test --workspace` (or `cargo build --workspace --bins`) first",
        p.display()
    );
    p
}

/// A file of the workspace (`configs/...`), from the tests crate's directory.
pub fn workspace_file(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(rel)
}

/// `configs/patient.toml` with Long-Term Recovery pinned to the stop in place, written into
/// `dir`: tests that time the mode chain and the reset get E-Stop ≈ 5.3 s into an
/// outage-only session (the launcher's CI session runs the primitives planner live).
pub fn stop_in_place_config(dir: &Path) -> PathBuf {
    let shipped = std::fs::read_to_string(workspace_file("configs/patient.toml")).expect("configs/patient.toml");
    let pinned = shipped.replace("kind = \"primitives\"", "kind = \"decelerate_to_stop\"");
    assert!(pinned.contains("kind = \"decelerate_to_stop\""), "configs/patient.toml: no [long_term] kind to pin");
    let path = dir.join("patient.toml");
    std::fs::write(&path, pinned).expect("writing the pinned config");
    path
}

/// `n` distinct free TCP ports on 127.0.0.1 (bound together, then released).
pub fn free_ports(n: usize) -> Vec<u16> {
    let listeners: Vec<TcpListener> = (0..n).map(|_| TcpListener::bind("127.0.0.1:0").expect("bind")).collect();
    listeners.iter().map(|l| l.local_addr().expect("addr").port()).collect()
}

pub fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// A child process with its output in files; killed on drop.
pub struct Proc {
    pub name: String,
    child: Option<Child>,
    pub stdout: PathBuf,
    pub stderr: PathBuf,
}

impl Proc {
    pub fn spawn(name: &str, cmd: &mut Command, dir: &Path) -> Proc {
        let stdout = dir.join(format!("{name}.stdout"));
        let stderr = dir.join(format!("{name}.log"));
        let child = cmd
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(&stdout).expect("stdout file"))
            .stderr(std::fs::File::create(&stderr).expect("stderr file"))
            .spawn()
            .unwrap_or_else(|e| panic!("spawning {name}: {e}"));
        Proc { name: name.into(), child: Some(child), stdout, stderr }
    }

    /// Waits for the process to exit, killing it after `timeout`.
    pub fn wait(&mut self, timeout: Duration) -> ExitStatus {
        let deadline = Instant::now() + timeout;
        let child = self.child.as_mut().expect("already waited");
        loop {
            if let Some(status) = child.try_wait().expect("try_wait") {
                self.child = None;
                return status;
            }
            if Instant::now() >= deadline {
                let _ = child.kill();
                let status = child.wait().expect("wait");
                self.child = None;
                panic!("{} did not exit within {timeout:?} ({status}); log:\n{}", self.name, self.log());
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Sends SIGTERM (the nodes' clean stop: flush, close the recording, report).
    pub fn terminate(&self) {
        if let Some(c) = self.child.as_ref() {
            let _ = Command::new("kill").arg("-TERM").arg(c.id().to_string()).status();
        }
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.stderr).unwrap_or_default()
    }

    /// What the process wrote to stdout so far.
    pub fn stdout_text(&self) -> String {
        std::fs::read_to_string(&self.stdout).unwrap_or_default()
    }

    pub fn stdout_json(&self) -> serde_json::Value {
        let text = self.stdout_text();
        serde_json::from_str(&text)
            .unwrap_or_else(|e| panic!("{} stdout is not JSON ({e}):\n{text}\nlog:\n{}", self.name, self.log()))
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(c) = self.child.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Whether tmux can run here. Without it the terminal tests skip and say why, unless
/// `TELEOP_REQUIRE_TMUX=1` (set by `.ci/run`, which installs tmux) makes that a failure.
pub fn tmux_available(test: &str) -> bool {
    let found = Command::new("tmux").arg("-V").output().is_ok_and(|o| o.status.success());
    if !found {
        assert!(std::env::var("TELEOP_REQUIRE_TMUX").as_deref() != Ok("1"), "{test}: tmux is required here");
        eprintln!("{test}: skipped, tmux is not installed (apt-get install tmux)");
    }
    found
}

/// Runs `tmux` with `args`; its stdout.
pub fn tmux(args: &[&str]) -> String {
    let out = Command::new("tmux").args(args).output().expect("tmux (apt-get install tmux)");
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A detached tmux session running a command, in a 400 × 40 window; killed on drop.
pub struct TmuxSession(pub String);

impl TmuxSession {
    pub fn start(name: &str, command: &str) -> TmuxSession {
        tmux(&["new-session", "-d", "-s", name, "-x", "400", "-y", "40", command]);
        TmuxSession(name.to_string())
    }

    pub fn screen(&self) -> String {
        tmux(&["capture-pane", "-p", "-t", &self.0])
    }

    /// Waits until the screen satisfies `done`; the last screen either way.
    pub fn wait_for(&self, timeout: Duration, done: impl Fn(&str) -> bool) -> Result<String, String> {
        let until = Instant::now() + timeout;
        loop {
            let screen = self.screen();
            if done(&screen) {
                return Ok(screen);
            }
            if Instant::now() >= until {
                return Err(screen);
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    pub fn send_keys(&self, keys: &[&str]) {
        let mut args = vec!["send-keys", "-t", self.0.as_str()];
        args.extend_from_slice(keys);
        tmux(&args);
    }
}

impl Drop for TmuxSession {
    fn drop(&mut self) {
        tmux(&["kill-session", "-t", &self.0]);
    }
}

/// `deploy/two-site.sh` on the test build's binaries for `duration_s`, writing to `out`, the
/// patient on `config`; the caller adds the rest.
pub fn two_site_command(duration_s: &str, out: &Path, config: &Path) -> Command {
    let mut cmd = Command::new(workspace_file("deploy/two-site.sh"));
    cmd.arg("--bin-dir").arg(bin_dir()).args(["--duration", duration_s, "--out"]).arg(out);
    cmd.arg("--config").arg(config);
    cmd
}

/// Runs `deploy/two-site.sh` (`cmd`, its arguments given) writing to `out`: `None` when the
/// script skipped (exit 77: no namespaces here), which fails unless namespaces are optional
/// (`TELEOP_REQUIRE_NETNS` is not `1`); otherwise asserts that it succeeded, showing its
/// output and the logs named in `logs` if it did not.
pub fn run_two_site(test: &str, cmd: &mut Command, out: &Path, logs: &[&str]) -> Option<std::process::Output> {
    let run = cmd.output().expect("running deploy/two-site.sh");
    let stderr = String::from_utf8_lossy(&run.stderr);
    if run.status.code() == Some(77) {
        assert!(std::env::var("TELEOP_REQUIRE_NETNS").as_deref() != Ok("1"), "namespaces are required here: {stderr}");
        eprintln!("{test}: skipped: {stderr}");
        return None;
    }
    if !run.status.success() {
        let logs: String = logs
            .iter()
            .map(|name| format!("{name}:\n{}\n", std::fs::read_to_string(out.join(name)).unwrap_or_default()))
            .collect();
        panic!("two-site.sh failed ({}):\n{stderr}\n{}\n{logs}", run.status, String::from_utf8_lossy(&run.stdout));
    }
    Some(run)
}

/// Asserts that `deploy/two-site.sh` removed its namespaces (it is the only user of
/// `teleop-*` names here).
pub fn assert_no_two_site_namespaces_left() {
    let left = Command::new("ip").args(["netns", "list"]).output().expect("ip netns list");
    let left = String::from_utf8_lossy(&left.stdout);
    assert!(!left.lines().any(|l| l.starts_with("teleop-")), "namespaces left behind:\n{left}");
}

/// `deploy/dev-ca.sh --out dir` for the given identities (its defaults when empty): the CA
/// and each identity's certificate and key, as the two-site deployments use them.
pub fn dev_ca(dir: &Path, identities: &[&str]) {
    let out = Command::new(workspace_file("deploy/dev-ca.sh"))
        .arg("--out")
        .arg(dir)
        .args(identities)
        .output()
        .expect("running deploy/dev-ca.sh (needs openssl)");
    assert!(out.status.success(), "deploy/dev-ca.sh failed:\n{}", String::from_utf8_lossy(&out.stderr));
}

/// A QUIC (mutual TLS 1.3) endpoint on loopback: the two-site transport.
pub fn quic_endpoint(port: u16) -> String {
    format!("quic/127.0.0.1:{port}")
}

/// A Zenoh client config for a session opened by the test process itself: the shipped
/// `configs/zenoh/dashboard.json5` (mode client, QUIC with client certificates only) connecting to `endpoint`,
/// with `certs/ca.pem` as the root and `identity`'s certificate and key from `certs` (none
/// when `None`), and a 3 s connect timeout so a refused client fails instead of waiting.
pub fn mtls_client_config(certs: &Path, root_ca: &Path, identity: Option<&str>, endpoint: &str) -> zenoh::Config {
    let opts = teleop_node::net::ZenohOptions {
        listen: vec![],
        connect: vec![endpoint.to_string()],
        config_file: Some(workspace_file("configs/zenoh/dashboard.json5")),
    };
    let mut c = teleop_node::net::zenoh_config(&opts).expect("configs/zenoh/dashboard.json5");
    let set = |c: &mut zenoh::Config, key: &str, value: String| {
        c.insert_json5(key, &value).unwrap_or_else(|e| panic!("{key} = {value}: {e}"));
    };
    let path = |p: PathBuf| serde_json::to_string(&p.display().to_string()).expect("path");
    set(&mut c, "connect/timeout_ms", "3000".into());
    set(&mut c, "transport/link/tls/root_ca_certificate", path(root_ca.to_path_buf()));
    match identity {
        Some(id) => {
            set(&mut c, "transport/link/tls/connect_certificate", path(certs.join(format!("{id}.pem"))));
            set(&mut c, "transport/link/tls/connect_private_key", path(certs.join(format!("{id}.key"))));
        }
        None => {
            set(&mut c, "transport/link/tls/connect_certificate", "null".into());
            set(&mut c, "transport/link/tls/connect_private_key", "null".into());
        }
    }
    c
}
