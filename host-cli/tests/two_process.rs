//! The README's two-process flow with the two real binaries as separate processes: `limbrigd`
//! started from the shipped example config (its paths made local, as the README's `sed` does) on
//! the sim backend, `limbrig` pairing, checking, calibrating through it, capturing six
//! acquisitions with `--trigger`, uploading a calibration and stopping it; plus the failure cases
//! a new user meets: a wrong key, a capture refused by the uncalibrated ring and retried, end of
//! standard input during an interactive wait, a second daemon on the same spool.
//!
//! `limbrigd` is taken from beside `limbrig` (`cargo test --workspace` builds both; with
//! `-p limbrig-host` alone, build it first: `cargo build --release -p limbrig-daemon --bin
//! limbrigd`). Every wait below is bounded so a broken daemon fails the test instead of hanging
//! it; none of the bounds is a timing assertion.

mod common;
use common::{limbrig, run, text};
use std::io::Read as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn limbrigd() -> PathBuf {
    let path = limbrig().with_file_name("limbrigd");
    assert!(
        path.is_file(),
        "{} is missing: build it with `cargo build --release -p limbrig-daemon --bin limbrigd` \
         (`cargo test --workspace` builds it)",
        path.display()
    );
    path
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// The README's transformation of the shipped example config, on another port.
fn ring_config(dir: &Path, port: u16) -> PathBuf {
    let example = include_str!("../../daemon/limbrigd.example.toml");
    let text = example
        .replace("/etc/limbrig/", "")
        .replace("/var/lib/limbrig/", "")
        .replace("0.0.0.0:7870", &format!("127.0.0.1:{port}"));
    let path = dir.join("limbrigd.toml");
    std::fs::write(&path, text).expect("write the config");
    path
}

struct Daemon {
    child: Child,
    log: PathBuf,
}

impl Daemon {
    fn start(config: &Path, log: &Path) -> Self {
        let stderr = std::fs::File::create(log).expect("log file");
        let child = Command::new(limbrigd())
            .arg("--config")
            .arg(config)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(stderr)
            .spawn()
            .expect("start limbrigd");
        Self {
            child,
            log: log.to_owned(),
        }
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Wait (bounded) until the log holds `needle`; panics with the log if the daemon exits.
    fn wait_for(&mut self, needle: &str) {
        let deadline = Instant::now() + Duration::from_secs(300);
        while !self.log().contains(needle) {
            if let Ok(Some(status)) = self.child.try_wait() {
                panic!(
                    "limbrigd exited ({status}) before {needle:?}:\n{}",
                    self.log()
                );
            }
            assert!(
                Instant::now() < deadline,
                "no {needle:?} from limbrigd:\n{}",
                self.log()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn terminate(mut self) -> (std::process::ExitStatus, String) {
        let pid = self.child.id().to_string();
        let killed = Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .expect("kill");
        assert!(killed.success());
        let status = self.child.wait().expect("wait for limbrigd");
        let log = self.log();
        std::mem::forget(self);
        (status, log)
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[test]
fn the_readme_flow_and_its_failure_cases_with_two_processes() {
    let work = tempfile::tempdir().expect("tempdir");
    let ring = work.path().join("ring");
    std::fs::create_dir_all(&ring).expect("mkdir");
    let key = ring.join("pairing.key");
    let out = run(Command::new(limbrig()).args(["pair", "--out"]).arg(&key));
    assert!(out.status.success());
    let port = free_port();
    let addr = format!("127.0.0.1:{port}");
    let config = ring_config(&ring, port);

    // The example runs as shipped on the sim backend: every check passes; uncalibrated warns.
    let out = run(Command::new(limbrigd())
        .arg("--config")
        .arg(&config)
        .arg("--check-config"));
    let check = text(&out);
    assert!(out.status.success(), "{check}");
    assert!(check.contains("thinning_spacing_m = 0.001\n"), "{check}");
    assert!(check.contains("# warn calibration"), "{check}");
    assert!(!check.contains("FAIL"), "{check}");

    let mut daemon = Daemon::start(&config, &ring.join("limbrigd.log"));
    daemon.wait_for("ready");

    // A second daemon on the same spool is refused, naming the first.
    let other = ring.join("second.toml");
    std::fs::write(
        &other,
        std::fs::read_to_string(&config)
            .expect("config")
            .replace(&addr, &format!("127.0.0.1:{}", free_port())),
    )
    .expect("write");
    let out = run(Command::new(limbrigd()).arg("--config").arg(&other));
    let second = text(&out);
    assert!(!out.status.success(), "{second}");
    assert!(
        second.contains(&format!("in use by limbrigd process {}", daemon.child.id())),
        "{second}"
    );

    // A wrong key: refused with the words, nothing left behind.
    let wrong = work.path().join("wrong.key");
    assert!(
        run(Command::new(limbrig()).args(["pair", "--out"]).arg(&wrong))
            .status
            .success()
    );
    let session = work.path().join("sessions/patient-01");
    let capture = |key: &Path| {
        let mut c = Command::new(limbrig());
        c.args(["capture", "--daemon", &addr, "--key"])
            .arg(key)
            .args(["--trigger", "--timeout", "120", "--out"])
            .arg(&session);
        c
    };
    let out = run(&mut capture(&wrong));
    assert!(!out.status.success());
    assert!(
        text(&out).contains("pairing key mismatch"),
        "{}",
        text(&out)
    );

    // Uncalibrated, the ring refuses: a clear error, and nothing that blocks the retry.
    let out = run(&mut capture(&key));
    assert!(!out.status.success());
    assert!(text(&out).contains("not calibrated"), "{}", text(&out));
    assert!(!work.path().join("sessions/patient-01.partial").exists());

    // End of standard input during the interactive wait: a clear message and exit 1.
    let out = run(Command::new(limbrig())
        .args(["calibrate", "--daemon", &addr, "--key"])
        .arg(&key)
        .arg("--out")
        .arg(work.path().join("never.toml")));
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    assert!(
        text(&out).contains("standard input ended"),
        "{}",
        text(&out)
    );
    // The ring notices the host has gone and ends that run.
    daemon.wait_for("calibration failed");

    // The technician calibrates through the daemon; the sim ring shows the target.
    let host_copy = work.path().join("ring-calibration.toml");
    let out = run(Command::new(limbrig())
        .args(["calibrate", "--daemon", &addr, "--key"])
        .arg(&key)
        .args(["--trigger", "--timeout", "120", "--out"])
        .arg(&host_copy));
    let cal = text(&out);
    assert!(out.status.success(), "{cal}");
    assert!(cal.contains("the ring stored it and uses it now"), "{cal}");
    assert!(host_copy.is_file() && ring.join("calibration.toml").is_file());

    // A check that measures the seam exits 0.
    let out = run(Command::new(limbrig())
        .args(["calibrate", "check", "--daemon", &addr, "--key"])
        .arg(&key)
        .args(["--trigger", "--timeout", "120"]));
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    assert!(
        text(&out).contains("the calibration is good"),
        "{}",
        text(&out)
    );

    // The operator captures six acquisitions: the refused capture's retry, same command, now
    // with --fit: the session is registered, fitted and reported as soon as it is complete.
    let result = work.path().join("results/patient-01");
    std::fs::create_dir(work.path().join("results")).expect("mkdir");
    let out = run(capture(&key).arg("--fit").arg(&result));
    let captured = text(&out);
    assert!(out.status.success(), "{captured}");
    assert!(captured.contains("stored 6 acquisitions"), "{captured}");
    assert!(captured.contains("requesting 6 capture(s)"), "{captured}");
    assert!(captured.contains("Table 1"), "{captured}");
    let summary: serde_json::Value = serde_json::from_slice(
        &std::fs::read(result.join("summary.json")).expect("summary.json after --fit"),
    )
    .expect("summary JSON");
    assert_eq!(summary["format"], "limbrig-result/1");
    assert!(result.join("model/model.glb").is_file());
    assert!(result.join("report/report.html").is_file());
    let out = run(Command::new(limbrig())
        .args(["session", "show"])
        .arg(&session));
    assert!(out.status.success(), "{}", text(&out));

    // An existing calibration file installed on the running ring: the old one kept as .bak.
    let out = run(Command::new(limbrig())
        .args(["calibrate", "--daemon", &addr, "--key"])
        .arg(&key)
        .arg("--upload")
        .arg(&host_copy));
    assert!(out.status.success(), "{}", text(&out));
    assert!(
        text(&out).contains("installed on the ring"),
        "{}",
        text(&out)
    );
    assert!(ring.join("calibration.toml.bak").is_file());

    // SIGTERM while idle: a clean stop that says what is left; no colour codes in the file.
    let (status, log) = daemon.terminate();
    assert!(status.success(), "{status}\n{log}");
    assert!(
        log.contains("limbrigd stopped; the spool is empty"),
        "{log}"
    );
    assert!(log.contains("every acquisition was acknowledged"), "{log}");
    assert!(
        !log.contains('\u{1b}'),
        "no ANSI codes in a log file:\n{log}"
    );
    let mut spool = String::new();
    for e in std::fs::read_dir(ring.join("spool")).expect("spool") {
        let name = e.expect("entry").file_name();
        spool.push_str(&name.to_string_lossy());
        spool.push(' ');
    }
    assert!(
        !spool.contains("acq-"),
        "nothing left unacknowledged: {spool}"
    );
    let mut lock = String::new();
    std::fs::File::open(ring.join("spool/limbrigd.lock"))
        .and_then(|mut f| f.read_to_string(&mut lock))
        .expect("the lock file stays (its lock went with the process)");
}
