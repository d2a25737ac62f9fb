//! End to end: a real short session (the three debug binaries over Zenoh on loopback, each
//! recording), `patient-side summarize`, then `patient-side report`, then headless Chromium
//! (Debian's package) screenshots the page. The figures must have rendered: the page with
//! its figures must paint many times the pixels of the same page with the figures taken out.
//!
//! Without Chromium the screenshot part says so and is skipped, unless
//! `TELEOP_REQUIRE_CHROMIUM=1` (CI installs it and sets that).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use teleop_e2e::{binary, endpoint, free_ports, workspace_file, Proc};

/// Runs a 6 s session with the 25 % loss profile into `d` and summarizes it.
fn session(d: &Path) {
    let ports = free_ports(3);
    let (p_patient, p_relay, p_console) = (ports[0], ports[1], ports[2]);
    let mut patient = Proc::spawn(
        "patient",
        Command::new(binary("patient-side"))
            .args(["run", "--duration-s", "30", "--listen", &endpoint(p_patient)])
            .arg("--record")
            .arg(d.join("session.mcap"))
            .arg("--summary-out")
            .arg(d.join("patient-summary.json")),
        d,
    );
    let mut relay = Proc::spawn(
        "relay",
        Command::new(binary("netem-relay"))
            .args(["run", "--duration-s", "30", "--listen", &endpoint(p_relay), "--connect", &endpoint(p_patient)])
            .arg("--profile")
            .arg(workspace_file("configs/netem/loss-25.toml"))
            .arg("--record")
            .arg(d.join("relay.mcap"))
            .arg("--stats-out")
            .arg(d.join("relay-stats.json")),
        d,
    );
    std::thread::sleep(Duration::from_millis(800));
    let mut console = Proc::spawn(
        "console",
        Command::new(binary("master-console"))
            .args(["stream", "--duration-s", "6", "--listen", &endpoint(p_console)])
            .args(["--connect", &endpoint(p_relay), "--connect", &endpoint(p_patient)])
            .arg("--record")
            .arg(d.join("console.mcap"))
            .arg("--stats-out")
            .arg(d.join("console-stats.json")),
        d,
    );
    assert!(console.wait(Duration::from_secs(60)).success(), "console failed:\n{}", console.log());
    relay.terminate();
    patient.terminate();
    assert!(relay.wait(Duration::from_secs(30)).success(), "relay failed:\n{}", relay.log());
    assert!(patient.wait(Duration::from_secs(30)).success(), "patient failed:\n{}", patient.log());
    let status = Command::new(binary("patient-side"))
        .arg("summarize")
        .args(["--patient-mcap".as_ref(), d.join("session.mcap").as_os_str()])
        .args(["--patient-summary".as_ref(), d.join("patient-summary.json").as_os_str()])
        .args(["--console-mcap".as_ref(), d.join("console.mcap").as_os_str()])
        .args(["--console-summary".as_ref(), d.join("console-stats.json").as_os_str()])
        .args(["--relay-stats".as_ref(), d.join("relay-stats.json").as_os_str()])
        .args(["--out".as_ref(), d.join("summary.json").as_os_str()])
        .stdout(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(status.success(), "summarize failed");
}

fn chromium() -> Option<PathBuf> {
    ["/usr/bin/chromium", "/usr/bin/chromium-browser"].iter().map(PathBuf::from).find(|p| p.exists())
}

/// Screenshots `page` into `shot` with headless Chromium (flags for a closed network).
fn screenshot(chrome: &Path, page: &Path, shot: &Path, profile: &Path) {
    let status = Command::new(chrome)
        .args(["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run"])
        .args(["--disable-background-networking", "--disable-component-update", "--disable-sync", "--hide-scrollbars"])
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg(format!("--screenshot={}", shot.display()))
        .arg("--window-size=1600,4200")
        .arg(format!("file://{}", page.display()))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .expect("running chromium");
    assert!(status.success() && shot.exists(), "chromium did not write {}", shot.display());
}

/// Pixels of an RGB(A) PNG that are not near-white.
fn painted_pixels(png_path: &Path) -> usize {
    let decoder = png::Decoder::new(std::fs::File::open(png_path).unwrap());
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    let channels = info.color_type.samples();
    assert!(channels >= 3, "unexpected PNG colour type {:?}", info.color_type);
    buf[..info.buffer_size()].chunks(channels).filter(|p| p[0] < 230 || p[1] < 230 || p[2] < 230).count()
}

#[test]
fn a_session_report_renders_its_figures_in_a_browser() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    session(d);
    let out = Command::new(binary("patient-side")).arg("report").arg(d).output().unwrap();
    assert!(out.status.success(), "report failed: {}", String::from_utf8_lossy(&out.stderr));
    let page = d.join("report.html");
    let html = std::fs::read_to_string(&page).unwrap();
    for fig in ["paths.png", "projections.png", "timers.png", "bursts.png"] {
        assert!(html.contains(&format!("src=\"{fig}\"")), "{fig} missing from the page:\n{html}");
        assert!(std::fs::metadata(d.join(fig)).unwrap().len() > 10_000, "{fig} is nearly empty");
    }
    assert!(html.contains("SYNTHETIC"), "the scripted source must be labelled synthetic");
    assert!(html.contains("packets: sent"), "no summary table:\n{html}");

    let Some(chrome) = chromium() else {
        assert!(
            std::env::var("TELEOP_REQUIRE_CHROMIUM").is_err(),
            "TELEOP_REQUIRE_CHROMIUM is set and chromium is missing"
        );
        eprintln!("chromium not installed (apt-get install chromium): the screenshot check is skipped");
        return;
    };
    // The same page without its figures, as the baseline of what text and table paint.
    let bare = d.join("bare.html");
    let stripped: String = html.lines().filter(|l| !l.contains("<img ")).collect::<Vec<_>>().join("\n");
    std::fs::write(&bare, stripped).unwrap();
    screenshot(&chrome, &page, &d.join("shot.png"), &d.join("chrome-1"));
    screenshot(&chrome, &bare, &d.join("bare.png"), &d.join("chrome-2"));
    let (full, base) = (painted_pixels(&d.join("shot.png")), painted_pixels(&d.join("bare.png")));
    assert!(
        full > 5 * base.max(1) && full > 200_000,
        "the figures did not render: {full} painted pixels, {base} without figures"
    );
}
