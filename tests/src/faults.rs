//! Fault runs of the real `limbrigd` on the simulated ring (the firmware issue's acceptance):
//! power cuts (SIGKILL of the daemon and its simulated ring at random moments of a capture and
//! of the spool write, in a loop, with restarts and host reconnects), a full spool filesystem
//! (a small tmpfs), and a day of use (many captures in one run, with the daemon's memory and file
//! descriptors sampled). `limbrig-faults` (`tests/src/bin/faults.rs`) runs them at full length;
//! `tests/tests/faults.rs` runs short versions in CI.
//!
//! The host here is a scripted one over the real encrypted protocol: it stores what arrives
//! through the host's own session store (`limbrig_host::session`), acknowledges it, counts
//! resends and checks every byte, so losses, duplicates and corrupt files are counted rather
//! than assumed.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::io::Write as _;
use std::os::unix::process::CommandExt as _;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context as _, anyhow, bail};
use limbrig_host::session::{Session, SessionWriter, sha256_hex};
use limbrig_protocol::acquisition::Acquisition;
use limbrig_protocol::capture::CaptureTrigger;
use limbrig_protocol::control::{Ack, ErrorCode};
use limbrig_protocol::handshake::{HostHello, HostIdentity};
use limbrig_protocol::session::{ArmSide, SessionId, SessionStart};
use limbrig_protocol::status::StatusRequest;
use limbrig_protocol::transport::{self, Receiver, Sender};
use limbrig_protocol::{Message, PairingKey, encode_message};
use rand::{Rng as _, SeedableRng as _};
use tokio::io::{ReadHalf, WriteHalf};
use tokio::net::TcpStream;

/// How long a daemon may take to start (the simulated ring builds its world first).
const START_TIMEOUT: Duration = Duration::from_secs(180);
/// How long one capture may take before the run is declared stuck.
const CAPTURE_TIMEOUT: Duration = Duration::from_secs(120);

/// Where the harness finds `limbrigd`: `$LIMBRIGD`, else beside the running executable
/// (`target/<profile>/limbrigd`, whose `deps/` holds the test binaries).
///
/// # Errors
/// When no `limbrigd` is found (build it: `cargo build --release -p limbrig-daemon`).
pub fn find_limbrigd() -> anyhow::Result<PathBuf> {
    if let Some(p) = std::env::var_os("LIMBRIGD") {
        return Ok(PathBuf::from(p));
    }
    let exe = std::env::current_exe().context("finding the running executable")?;
    for dir in exe.ancestors().skip(1).take(3) {
        let candidate = dir.join("limbrigd");
        if candidate.is_file() {
            return Ok(candidate);
        }
    }
    bail!(
        "no limbrigd beside {} (build it with `cargo build --release -p limbrig-daemon`, or set LIMBRIGD)",
        exe.display()
    )
}

/// How to run the daemon.
#[derive(Debug, Clone)]
pub struct RingOptions {
    /// The `limbrigd` binary.
    pub limbrigd: PathBuf,
    /// Working directory (config, key, calibration, logs; the spool unless `spool_dir` is set).
    pub dir: PathBuf,
    /// The spool directory.
    pub spool_dir: PathBuf,
    /// Hand landmarks on (needs ONNX Runtime and the models) or off.
    pub landmarks: bool,
    /// Let the harness press Enter on the daemon's stdin (the host away: no host triggers).
    pub stdin_trigger: bool,
    /// The simulated ring's seed.
    pub seed: u64,
}

/// A daemon configuration on disk and the processes started from it.
#[derive(Debug)]
pub struct Bench {
    opts: RingOptions,
    config: PathBuf,
    /// Where the daemon listens.
    pub addr: std::net::SocketAddr,
    /// The pairing key.
    pub key: PairingKey,
    starts: u32,
}

/// One running `limbrigd` (its own process group: a power cut takes the simulated ring too).
#[derive(Debug)]
pub struct Ring {
    child: Child,
    stdin: Option<ChildStdin>,
    /// Its log (stderr).
    pub log: PathBuf,
    /// Its process id (also its process group).
    pub pid: u32,
    /// The simulated ring's process id, from the log.
    pub sim_pid: Option<u32>,
}

fn strip_ansi(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut chars = s.chars().peekable();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for d in chars.by_ref() {
                if d.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

fn log_text(path: &Path) -> String {
    std::fs::read(path)
        .map(|b| strip_ansi(&String::from_utf8_lossy(&b)))
        .unwrap_or_default()
}

/// `key=value` from a log line.
fn field<'a>(line: &'a str, key: &str) -> Option<&'a str> {
    let at = line.find(&format!(" {key}="))?;
    let rest = &line[at + key.len() + 2..];
    Some(rest.split(' ').next().unwrap_or(rest))
}

impl Bench {
    /// Write the key, a calibration (the simulated ring's true camera poses) and the config.
    ///
    /// # Errors
    /// File and simulator errors.
    pub fn new(opts: RingOptions) -> anyhow::Result<Self> {
        std::fs::create_dir_all(&opts.dir)
            .with_context(|| format!("creating {}", opts.dir.display()))?;
        let key = PairingKey::from_bytes(rand::random());
        let key_path = opts.dir.join("pairing.key");
        limbrig_protocol::pairing::write_key_file(&key_path, &key, true)
            .context("writing the pairing key")?;
        let sim = limbrig_daemon::simring::SimSession::new(
            limbrig_sim::Preset::Healthy,
            limbrig_sim::Side::Right,
            opts.seed,
            6,
        )
        .context("building the simulated ring")?;
        let calibration = sim.truth_calibration().context("the true calibration")?;
        let calibration_path = opts.dir.join("calibration.toml");
        std::fs::write(&calibration_path, &calibration.toml).context("writing the calibration")?;
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .context("finding a free port")?
            .port();
        let addr = std::net::SocketAddr::from(([127, 0, 0, 1], port));
        let config = opts.dir.join("limbrigd.toml");
        let mut text = String::new();
        let _ = writeln!(text, "backend = \"sim\"\nlisten = \"{addr}\"");
        let _ = writeln!(text, "pairing_key = {:?}", key_path.display().to_string());
        let _ = writeln!(
            text,
            "calibration = {:?}",
            calibration_path.display().to_string()
        );
        let _ = writeln!(
            text,
            "spool_dir = {:?}",
            opts.spool_dir.display().to_string()
        );
        let _ = writeln!(
            text,
            "[sim]\nseed = {}\n[landmarks]\nenabled = {}",
            opts.seed, opts.landmarks
        );
        if opts.landmarks {
            // This checkout's models and runtime (scripts/setup), named rather than left to the
            // daemon's defaults, which depend on where its binary lies.
            let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
            let _ = writeln!(
                text,
                "model_dir = {:?}\nruntime_library = {:?}",
                repo.join("assets/hand").display().to_string(),
                repo.join(".cache/onnxruntime/libonnxruntime.so.1.31.1")
                    .display()
                    .to_string()
            );
        }
        std::fs::write(&config, text).context("writing the config")?;
        Ok(Self {
            opts,
            config,
            addr,
            key,
            starts: 0,
        })
    }

    /// The options it was made with.
    #[must_use]
    pub fn options(&self) -> &RingOptions {
        &self.opts
    }

    /// Start `limbrigd` and wait until it is ready.
    ///
    /// # Errors
    /// When it exits or is not ready in time.
    pub fn start(&mut self) -> anyhow::Result<Ring> {
        self.starts += 1;
        let log = self
            .opts
            .dir
            .join(format!("limbrigd-{:04}.log", self.starts));
        let err = std::fs::File::create(&log).context("creating the log")?;
        let mut cmd = Command::new(&self.opts.limbrigd);
        cmd.arg("--config").arg(&self.config);
        if self.opts.stdin_trigger {
            cmd.arg("--stdin-trigger");
        }
        cmd.env("RUST_LOG", "limbrig_daemon=info,limbrigd=info")
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(err)
            .process_group(0);
        let mut child = cmd
            .spawn()
            .with_context(|| format!("starting {}", self.opts.limbrigd.display()))?;
        let stdin = child.stdin.take();
        let pid = child.id();
        let t0 = Instant::now();
        loop {
            let text = log_text(&log);
            if text.contains("ready") {
                let sim_pid = text
                    .lines()
                    .find(|l| l.contains("simulated ring running in its own process"))
                    .and_then(|l| field(l, "pid"))
                    .and_then(|p| p.parse().ok());
                return Ok(Ring {
                    child,
                    stdin,
                    log,
                    pid,
                    sim_pid,
                });
            }
            if let Some(status) = child.try_wait().context("watching limbrigd")? {
                bail!("limbrigd exited ({status}) before it was ready:\n{text}");
            }
            if t0.elapsed() > START_TIMEOUT {
                let _ = child.kill();
                bail!("limbrigd not ready after {START_TIMEOUT:?}:\n{text}");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Ring {
    /// A power cut: SIGKILL to the daemon's whole process group (the daemon and its simulated
    /// ring), then reap it.
    ///
    /// # Errors
    /// When `kill` cannot be run.
    pub fn power_cut(&mut self) -> anyhow::Result<()> {
        let status = Command::new("kill")
            .args(["-KILL", "--", &format!("-{}", self.pid)])
            .status()
            .context("running kill")?;
        if !status.success() {
            // Already gone (it crashed on its own?): reap and report below.
            tracing_free_note(&format!("kill -KILL -{} reported {status}", self.pid));
        }
        let _ = self.child.wait();
        Ok(())
    }

    /// SIGTERM and wait (a clean stop).
    ///
    /// # Errors
    /// When `kill` cannot be run.
    pub fn stop(&mut self) -> anyhow::Result<()> {
        let _ = Command::new("kill")
            .args(["-TERM", &self.pid.to_string()])
            .status()
            .context("running kill")?;
        let _ = self.child.wait();
        Ok(())
    }

    /// Press Enter on the daemon's stdin (a capture with the host away).
    ///
    /// # Errors
    /// When the pipe is closed.
    pub fn press(&mut self) -> anyhow::Result<()> {
        let stdin = self
            .stdin
            .as_mut()
            .ok_or_else(|| anyhow!("limbrigd was started without --stdin-trigger"))?;
        stdin.write_all(b"\n").context("pressing Enter")?;
        stdin.flush().context("pressing Enter")?;
        Ok(())
    }

    /// The ids the daemon logged as spooled (`acquisition spooled id=<session>/<seq>`).
    #[must_use]
    pub fn spooled(&self) -> Vec<(u128, u32)> {
        spooled_in(&log_text(&self.log))
    }

    /// The log's text.
    #[must_use]
    pub fn log_text(&self) -> String {
        log_text(&self.log)
    }

    /// Whether the daemon is still running.
    pub fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }
}

fn tracing_free_note(s: &str) {
    eprintln!("faults: {s}");
}

fn spooled_in(text: &str) -> Vec<(u128, u32)> {
    text.lines()
        .filter(|l| l.contains("acquisition spooled"))
        .filter_map(|l| field(l, "id"))
        .filter_map(|id| {
            let (s, q) = id.split_once('/')?;
            Some((u128::from_str_radix(s, 16).ok()?, q.parse().ok()?))
        })
        .collect()
}

/// Resident memory (kB) and open file descriptors of a process.
#[must_use]
pub fn rss_and_fds(pid: u32) -> Option<(u64, usize)> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let rss = status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()?;
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count();
    Some((rss, fds))
}

/// Files in the spool directory by kind: entries, temporaries (writes in progress), corrupt.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SpoolFiles {
    /// `acq-*.bin`.
    pub entries: usize,
    /// Temporary siblings of a write (`.<name>.tmp-*`, `*.tmp`).
    pub temporaries: usize,
    /// `*.corrupt` (damaged entries moved aside).
    pub corrupt: usize,
}

/// Count the spool's files.
#[must_use]
pub fn spool_files(dir: &Path) -> SpoolFiles {
    let mut f = SpoolFiles::default();
    let Ok(items) = std::fs::read_dir(dir) else {
        return f;
    };
    for item in items.flatten() {
        let name = item.file_name().to_string_lossy().into_owned();
        if name.ends_with(".corrupt") {
            f.corrupt += 1;
        } else if name.contains(".tmp") {
            f.temporaries += 1;
        } else if name.starts_with("acq-") && name.ends_with(".bin") {
            f.entries += 1;
        }
    }
    f
}

/// What the scripted host saw.
#[derive(Debug, Clone, Default)]
pub struct HostCounts {
    /// Acquisition messages received (resends included).
    pub received: u64,
    /// Acquisitions stored (first arrivals).
    pub stored: u64,
    /// Arrivals of an acquisition already stored, byte for byte the same (a resend after a lost
    /// acknowledgement: stored once, acknowledged again).
    pub resent: u64,
    /// Arrivals of an id already stored with different bytes (a reused id: a loss).
    pub conflicting: u64,
    /// Acquisitions whose cloud did not decode (corrupt).
    pub undecodable: u64,
    /// Errors the ring reported, by code name.
    pub ring_errors: BTreeMap<String, u64>,
    /// The last error message the ring reported.
    pub last_error: Option<String>,
    /// Connections made.
    pub connections: u64,
}

/// How the host keeps what arrives.
#[derive(Debug)]
enum Store {
    /// In the host's session store (one session directory per session id).
    Sessions {
        dir: PathBuf,
        writers: BTreeMap<u128, SessionWriter>,
    },
    /// Only each acquisition's SHA-256 (long runs that would fill the disk).
    Hashes,
}

/// One encrypted connection to the ring, split into its halves.
type Link = (Receiver<ReadHalf<TcpStream>>, Sender<WriteHalf<TcpStream>>);

/// The scripted host.
#[derive(Debug)]
pub struct Host {
    addr: std::net::SocketAddr,
    key: PairingKey,
    /// The host's session.
    pub session: u128,
    store: Store,
    /// Every acquisition stored: id -> (SHA-256, bytes).
    pub acquisitions: BTreeMap<(u128, u32), (String, usize)>,
    /// Counters.
    pub counts: HostCounts,
    link: Option<Link>,
    /// Hold acknowledgements (a host that has not stored yet) until [`Host::release_acks`].
    pub hold_acks: bool,
    held: Vec<(u128, u32)>,
    request: u32,
}

/// What one receive step produced.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// An acquisition arrived (id), stored or not.
    Acquisition((u128, u32)),
    /// A status: the spool depth.
    Status(u32),
    /// The ring reported an error: code, message.
    Error(ErrorCode, String),
    /// Something else.
    Other,
    /// Nothing within the wait.
    Timeout,
    /// The link ended.
    Closed,
}

impl Host {
    /// A host for the ring at `addr`, storing into session directories under `dir` (or hashes
    /// only when `dir` is `None`).
    #[must_use]
    pub fn new(addr: std::net::SocketAddr, key: PairingKey, dir: Option<PathBuf>) -> Self {
        Self {
            addr,
            key,
            session: rand::random(),
            store: match dir {
                Some(dir) => Store::Sessions {
                    dir,
                    writers: BTreeMap::new(),
                },
                None => Store::Hashes,
            },
            acquisitions: BTreeMap::new(),
            counts: HostCounts::default(),
            link: None,
            hold_acks: false,
            held: Vec::new(),
            request: 0,
        }
    }

    /// Connect (retrying while the ring starts) and open the host's session.
    ///
    /// # Errors
    /// When the ring stays unreachable or refuses.
    pub async fn connect(&mut self) -> anyhow::Result<()> {
        self.link = None;
        let t0 = Instant::now();
        let hello = HostHello {
            host: HostIdentity {
                host_name: "limbrig-faults".into(),
                software_version: env!("CARGO_PKG_VERSION").into(),
            },
        };
        let conn = loop {
            let attempt = async {
                let stream = TcpStream::connect(self.addr).await?;
                let _ = stream.set_nodelay(true);
                let (conn, _welcome) = transport::connect(stream, &self.key, &hello)
                    .await
                    .map_err(std::io::Error::other)?;
                Ok::<_, std::io::Error>(conn)
            };
            match attempt.await {
                Ok(c) => break c,
                Err(e) if t0.elapsed() > START_TIMEOUT => {
                    bail!("ring at {} unreachable: {e}", self.addr)
                }
                Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
            }
        };
        self.counts.connections += 1;
        let (rx, mut tx) = conn.into_split();
        tx.send(&Message::SessionStart(SessionStart {
            session: SessionId(self.session),
            arm_side: ArmSide::Right,
            expected_captures: 0,
        }))
        .await
        .context("opening the session")?;
        self.link = Some((rx, tx));
        Ok(())
    }

    /// Drop the link (the host walks away).
    pub fn disconnect(&mut self) {
        self.link = None;
    }

    /// Whether a link is up.
    #[must_use]
    pub fn connected(&self) -> bool {
        self.link.is_some()
    }

    async fn send(&mut self, m: &Message) -> bool {
        let Some((_, tx)) = self.link.as_mut() else {
            return false;
        };
        if tx.send(m).await.is_err() {
            self.link = None;
            return false;
        }
        true
    }

    /// Ask for a capture.
    pub async fn trigger(&mut self) -> bool {
        self.request += 1;
        let m = Message::CaptureTrigger(CaptureTrigger {
            session: SessionId(self.session),
            request_id: self.request,
        });
        self.send(&m).await
    }

    /// Ask for the ring's status (the answer comes as [`Event::Status`]).
    pub async fn ask_status(&mut self) -> bool {
        self.send(&Message::StatusRequest(StatusRequest {})).await
    }

    /// Ask for the ring's status and wait for it (handling what arrives meanwhile); returns the
    /// spool depth.
    ///
    /// # Errors
    /// When the link drops or no answer comes.
    pub async fn status(&mut self) -> anyhow::Result<u32> {
        if !self.ask_status().await {
            bail!("the link dropped asking for the status");
        }
        let t0 = Instant::now();
        while t0.elapsed() < CAPTURE_TIMEOUT {
            match self.step(Duration::from_millis(500)).await? {
                Event::Status(depth) => return Ok(depth),
                Event::Closed => bail!("the link dropped asking for the status"),
                _ => {}
            }
        }
        bail!("no status within {CAPTURE_TIMEOUT:?}")
    }

    /// Send the acknowledgements held back.
    pub async fn release_acks(&mut self) {
        self.hold_acks = false;
        for (session, seq) in std::mem::take(&mut self.held) {
            let id = limbrig_protocol::session::AcquisitionId {
                session: SessionId(session),
                seq,
            };
            self.send(&Message::Ack(Ack { id })).await;
        }
    }

    /// Receive one message (up to `wait`) and handle it: store and acknowledge an acquisition.
    ///
    /// # Errors
    /// When storing fails.
    pub async fn step(&mut self, wait: Duration) -> anyhow::Result<Event> {
        let Some((rx, _)) = self.link.as_mut() else {
            return Ok(Event::Closed);
        };
        let m = match tokio::time::timeout(wait, rx.recv()).await {
            Err(_) => return Ok(Event::Timeout),
            Ok(Ok(Some(m))) => m,
            Ok(Ok(None) | Err(_)) => {
                self.link = None;
                return Ok(Event::Closed);
            }
        };
        match m {
            Message::Acquisition(a) => self.acquisition(a).await,
            Message::Status(s) => Ok(Event::Status(s.spool_depth)),
            Message::Error(e) => {
                *self
                    .counts
                    .ring_errors
                    .entry(e.code.name().to_owned())
                    .or_default() += 1;
                self.counts.last_error = Some(e.message.clone());
                Ok(Event::Error(e.code, e.message))
            }
            _ => Ok(Event::Other),
        }
    }

    async fn acquisition(&mut self, a: Acquisition) -> anyhow::Result<Event> {
        self.counts.received += 1;
        let id = (a.id.session.0, a.id.seq);
        let encoded = encode_message(&Message::Acquisition(a.clone()))
            .context("re-encoding an acquisition")?;
        let sum = sha256_hex(&encoded);
        if let Some((stored, _)) = self.acquisitions.get(&id) {
            if *stored == sum {
                self.counts.resent += 1;
            } else {
                self.counts.conflicting += 1;
            }
        } else {
            if a.cloud.decode().is_err() || a.quality.points == 0 {
                self.counts.undecodable += 1;
            }
            if let Store::Sessions { dir, writers } = &mut self.store {
                let w = match writers.entry(id.0) {
                    std::collections::btree_map::Entry::Occupied(o) => o.into_mut(),
                    std::collections::btree_map::Entry::Vacant(v) => {
                        v.insert(SessionWriter::create(
                            &dir.join(format!("session-{:032x}", id.0)),
                            &format!("{:032x}", id.0),
                            "right",
                            serde_json::json!({"ring_id": "limbrig-faults"}),
                        )?)
                    }
                };
                w.store(
                    id.1,
                    &encoded,
                    serde_json::json!({"points": a.quality.points}),
                )?;
            }
            self.acquisitions.insert(id, (sum, encoded.len()));
            self.counts.stored += 1;
        }
        if self.hold_acks {
            self.held.push(id);
        } else {
            self.send(&Message::Ack(Ack { id: a.id })).await;
        }
        Ok(Event::Acquisition(id))
    }

    /// Receive until the ring's spool is empty (everything delivered and acknowledged).
    ///
    /// # Errors
    /// When the link drops or this takes longer than `limit`.
    pub async fn drain(&mut self, limit: Duration) -> anyhow::Result<()> {
        let t0 = Instant::now();
        while t0.elapsed() < limit {
            if !self.ask_status().await {
                bail!("the link dropped while draining the spool");
            }
            let asked = Instant::now();
            loop {
                match self.step(Duration::from_millis(200)).await? {
                    Event::Status(0) => return Ok(()),
                    Event::Status(_) => break,
                    Event::Closed => bail!("the link dropped while draining the spool"),
                    _ => {}
                }
                if asked.elapsed() > Duration::from_secs(5) {
                    break;
                }
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        bail!("the ring's spool did not empty within {limit:?}")
    }

    /// Finish every session directory and open it again through the host's reader, which checks
    /// each file's SHA-256; decode each acquisition. Returns (sessions, acquisitions verified).
    ///
    /// # Errors
    /// A session that does not verify (a corrupt file accepted).
    pub fn finish_and_verify(&mut self) -> anyhow::Result<(usize, usize)> {
        let Store::Sessions { writers, .. } = &mut self.store else {
            return Ok((0, self.acquisitions.len()));
        };
        let mut verified = 0;
        let mut sessions = 0;
        for (_, w) in std::mem::take(writers) {
            let dir = w.finish().context("finishing a session")?;
            let s = Session::open(&dir).with_context(|| format!("verifying {}", dir.display()))?;
            for e in &s.manifest.acquisitions {
                s.acquisition(e)
                    .with_context(|| format!("decoding {} in {}", e.file, dir.display()))?;
                verified += 1;
            }
            sessions += 1;
        }
        Ok((sessions, verified))
    }
}

/// Where a power cut landed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CutCounts {
    /// Kills aimed at a random moment between the trigger and the acquisition's arrival.
    pub aimed_at_capture: u32,
    /// Kills aimed at the spool write (fired when its temporary file appeared).
    pub aimed_at_write: u32,
    /// Kills that found a write's temporary file in the spool (cut mid-write).
    pub mid_write: u32,
    /// Kills before the acquisition was spooled (cut mid-capture or mid-processing).
    pub before_spooled: u32,
    /// Kills after it was spooled but before the host had it.
    pub spooled_not_delivered: u32,
    /// Kills after the host had it.
    pub after_delivery: u32,
    /// Temporaries left by a cut and removed by the next start.
    pub temporaries_cleaned: u32,
}

/// The power-cut run's result.
#[derive(Debug, Clone, Default)]
pub struct PowerCutReport {
    /// Kills done.
    pub kills: u32,
    /// Where they landed.
    pub cuts: CutCounts,
    /// Acquisitions the daemon logged as spooled, over all runs.
    pub spooled: usize,
    /// Of those, not stored by the host at the end (losses).
    pub lost: usize,
    /// The host's counters.
    pub host: HostCounts,
    /// Sessions and acquisitions the host's reader verified at the end.
    pub verified: (usize, usize),
    /// Spool files at the end.
    pub spool_end: SpoolFiles,
    /// `.corrupt` files seen in the spool over the run.
    pub corrupt_seen: usize,
    /// Mean trigger-to-arrival time of the unkilled captures, milliseconds.
    pub capture_ms: f64,
    /// Wall time of the run, seconds.
    pub wall_s: f64,
}

impl PowerCutReport {
    /// Whether nothing was lost, duplicated or corrupt.
    #[must_use]
    pub fn passed(&self) -> bool {
        self.lost == 0
            && self.host.conflicting == 0
            && self.host.undecodable == 0
            && self.corrupt_seen == 0
            && self.spool_end.temporaries == 0
            && self.spool_end.entries == 0
            && self.verified.1 == self.acquisitions_stored()
    }

    fn acquisitions_stored(&self) -> usize {
        self.host.stored as usize
    }
}

impl std::fmt::Display for PowerCutReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let c = &self.cuts;
        writeln!(
            f,
            "power cuts: {} SIGKILLs of limbrigd + its simulated ring ({} aimed at a random moment of a capture, {} at the spool write) in {:.0} s; capture trigger-to-host {:.0} ms",
            self.kills, c.aimed_at_capture, c.aimed_at_write, self.wall_s, self.capture_ms
        )?;
        writeln!(
            f,
            "  landed: {} mid spool write (temporary file present), {} before the acquisition was spooled, {} spooled but not yet at the host, {} after delivery; {} torn temporaries removed at restart",
            c.mid_write,
            c.before_spooled,
            c.spooled_not_delivered,
            c.after_delivery,
            c.temporaries_cleaned
        )?;
        writeln!(
            f,
            "  acquisitions spooled (daemon log): {}; stored by the host: {}; lost: {}; resent after a cut and stored once: {}; id reused with other bytes: {}; undecodable: {}",
            self.spooled,
            self.host.stored,
            self.lost,
            self.host.resent,
            self.host.conflicting,
            self.host.undecodable
        )?;
        writeln!(
            f,
            "  host reconnects: {}; sessions verified by the host's reader: {} ({} acquisitions, SHA-256 + decode); .corrupt files in the spool: {}; spool at the end: {} entries, {} temporaries",
            self.host.connections,
            self.verified.0,
            self.verified.1,
            self.corrupt_seen,
            self.spool_end.entries,
            self.spool_end.temporaries
        )?;
        write!(
            f,
            "  verdict: {}",
            if self.passed() { "PASS" } else { "FAIL" }
        )
    }
}

fn temporaries_in(dir: &Path) -> usize {
    spool_files(dir).temporaries
}

/// Whether an acquisition's write is in progress (fsio's temporary `.acq-*.tmp-*` exists).
fn acquisition_write_in(dir: &Path) -> bool {
    std::fs::read_dir(dir).is_ok_and(|items| {
        items.flatten().any(|i| {
            let n = i.file_name();
            let n = n.to_string_lossy();
            n.starts_with(".acq-") && n.contains(".tmp-")
        })
    })
}

/// Wait for a capture's acquisition to arrive (handling everything else).
async fn wait_for_acquisition(host: &mut Host, limit: Duration) -> anyhow::Result<(u128, u32)> {
    let t0 = Instant::now();
    while t0.elapsed() < limit {
        match host.step(Duration::from_millis(500)).await? {
            Event::Acquisition(id) => return Ok(id),
            Event::Error(code, message) => bail!("the ring refused: {message} ({})", code.name()),
            Event::Closed => bail!("the link dropped while waiting for an acquisition"),
            _ => {}
        }
    }
    bail!("no acquisition within {limit:?}")
}

/// The power-cut loop: `kills` SIGKILLs, alternately at a uniformly random moment of a capture
/// (trigger to the acquisition's arrival at the host) and at the spool write (the moment its
/// temporary file appears, plus up to 2 ms), each followed by a restart and a reconnect; then
/// everything must be delivered once, and verify.
///
/// # Errors
/// Harness failures (a daemon that does not start, a stuck capture).
pub async fn power_cuts(
    bench: &mut Bench,
    kills: u32,
    seed: u64,
) -> anyhow::Result<PowerCutReport> {
    let t_run = Instant::now();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let spool_dir = bench.options().spool_dir.clone();
    let host_dir = bench.options().dir.join("host");
    let mut host = Host::new(bench.addr, bench.key.clone(), Some(host_dir));
    let mut report = PowerCutReport::default();
    let mut spooled: BTreeSet<(u128, u32)> = BTreeSet::new();
    let mut ring = bench.start()?;
    host.connect().await?;
    // Unkilled captures first: how long a capture takes, trigger to arrival.
    let mut times = Vec::new();
    for _ in 0..3 {
        let t0 = Instant::now();
        host.trigger().await;
        wait_for_acquisition(&mut host, CAPTURE_TIMEOUT).await?;
        times.push(t0.elapsed().as_secs_f64());
    }
    let capture_s = times.iter().sum::<f64>() / times.len() as f64;
    report.capture_ms = capture_s * 1e3;
    for k in 0..kills {
        host.drain(CAPTURE_TIMEOUT).await?;
        report.corrupt_seen = report.corrupt_seen.max(spool_files(&spool_dir).corrupt);
        let aim_write = k % 2 == 1;
        let delivered_before = host.counts.stored;
        let spooled_before = ring.spooled().len();
        host.trigger().await;
        let t0 = Instant::now();
        if aim_write {
            report.cuts.aimed_at_write += 1;
            // Poll the spool for the write's temporary file; receive meanwhile without blocking
            // the poll for long.
            let give_up = Duration::from_secs_f64(capture_s * 3.0 + 5.0);
            loop {
                if acquisition_write_in(&spool_dir) {
                    let extra = rng.gen_range(0..=2_000u64);
                    std::thread::sleep(Duration::from_micros(extra));
                    break;
                }
                if t0.elapsed() > give_up {
                    break;
                }
                // Missed the write (it was over between two looks): cut after delivery instead.
                if let Event::Acquisition(_) = host.step(Duration::from_micros(300)).await? {
                    break;
                }
            }
        } else {
            report.cuts.aimed_at_capture += 1;
            let at = Duration::from_secs_f64(rng.gen_range(0.0..capture_s));
            while t0.elapsed() < at {
                let left = at.saturating_sub(t0.elapsed());
                let _ = host.step(left.min(Duration::from_millis(20))).await?;
            }
        }
        let mid_write = temporaries_in(&spool_dir) > 0;
        ring.power_cut()?;
        report.kills += 1;
        // Whatever the host had already received before the cut.
        while let Event::Acquisition(_) | Event::Other | Event::Status(_) | Event::Error(..) =
            host.step(Duration::from_millis(50)).await?
        {}
        host.disconnect();
        let now_spooled = ring.spooled();
        let this_one_spooled = now_spooled.len() > spooled_before;
        spooled.extend(now_spooled);
        let left = spool_files(&spool_dir).temporaries;
        if mid_write || left > 0 {
            report.cuts.mid_write += 1;
        }
        if host.counts.stored > delivered_before {
            report.cuts.after_delivery += 1;
        } else if this_one_spooled {
            report.cuts.spooled_not_delivered += 1;
        } else {
            report.cuts.before_spooled += 1;
        }
        ring = bench.start()?;
        let after = spool_files(&spool_dir);
        if left > 0 && after.temporaries == 0 {
            report.cuts.temporaries_cleaned += left as u32;
        }
        report.corrupt_seen = report.corrupt_seen.max(after.corrupt);
        host.connect().await?;
    }
    host.drain(CAPTURE_TIMEOUT).await?;
    spooled.extend(ring.spooled());
    ring.stop()?;
    report.spooled = spooled.len();
    report.lost = spooled
        .iter()
        .filter(|id| !host.acquisitions.contains_key(id))
        .count();
    report.spool_end = spool_files(&spool_dir);
    report.corrupt_seen = report.corrupt_seen.max(report.spool_end.corrupt);
    report.verified = host.finish_and_verify()?;
    report.host = host.counts.clone();
    report.wall_s = t_run.elapsed().as_secs_f64();
    Ok(report)
}

/// One sample of the daemon's and the simulated ring's memory and descriptors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sample {
    /// Captures done when it was taken.
    pub captures: u32,
    /// limbrigd's VmRSS, kB.
    pub rss_kb: u64,
    /// limbrigd's open file descriptors.
    pub fds: usize,
    /// The simulated ring's VmRSS, kB (0 when unknown).
    pub sim_rss_kb: u64,
    /// The simulated ring's open file descriptors.
    pub sim_fds: usize,
}

/// The day-of-use run's result.
#[derive(Debug, Clone, Default)]
pub struct DayReport {
    /// Captures asked for.
    pub captures: u32,
    /// Acquisitions the daemon logged as spooled.
    pub spooled: usize,
    /// Acquisitions the host stored.
    pub delivered: usize,
    /// Spooled but not delivered.
    pub lost: usize,
    /// Captures after which memory counts as warmed up.
    pub warmup: u32,
    /// Samples, the first right after start-up.
    pub samples: Vec<Sample>,
    /// Mean trigger-to-arrival, milliseconds.
    pub capture_ms: f64,
    /// Wall time, seconds.
    pub wall_s: f64,
    /// The host's counters.
    pub host: HostCounts,
}

impl DayReport {
    fn after_warmup(&self) -> Option<&Sample> {
        self.samples.iter().find(|s| s.captures >= self.warmup)
    }

    /// Largest relative RSS change after warm-up (daemon), against the warm-up sample.
    #[must_use]
    pub fn rss_growth(&self) -> f64 {
        let Some(w) = self.after_warmup() else {
            return f64::INFINITY;
        };
        self.samples
            .iter()
            .filter(|s| s.captures >= self.warmup)
            .map(|s| (s.rss_kb as f64 - w.rss_kb as f64) / w.rss_kb as f64)
            .fold(0.0, f64::max)
    }

    /// Largest relative RSS change after warm-up of the simulated ring's process.
    #[must_use]
    pub fn sim_rss_growth(&self) -> f64 {
        let Some(w) = self.after_warmup() else {
            return f64::INFINITY;
        };
        if w.sim_rss_kb == 0 {
            return 0.0;
        }
        self.samples
            .iter()
            .filter(|s| s.captures >= self.warmup)
            .map(|s| (s.sim_rss_kb as f64 - w.sim_rss_kb as f64) / w.sim_rss_kb as f64)
            .fold(0.0, f64::max)
    }

    /// Descriptors gained after warm-up (daemon, simulated ring).
    #[must_use]
    pub fn fd_growth(&self) -> (i64, i64) {
        let Some(w) = self.after_warmup() else {
            return (i64::MAX, i64::MAX);
        };
        let max = |f: fn(&Sample) -> usize| {
            self.samples
                .iter()
                .filter(|s| s.captures >= self.warmup)
                .map(|s| f(s) as i64 - f(w) as i64)
                .max()
                .unwrap_or(0)
        };
        (max(|s| s.fds), max(|s| s.sim_fds))
    }

    /// Every acquisition delivered, RSS within 5 % after warm-up, no descriptor growth.
    #[must_use]
    pub fn passed(&self) -> bool {
        self.lost == 0
            && self.delivered == self.captures as usize
            && self.rss_growth() <= 0.05
            && self.fd_growth() == (0, 0)
            && self.host.conflicting == 0
            && self.host.undecodable == 0
    }
}

impl std::fmt::Display for DayReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let first = self.samples.first();
        let w = self.after_warmup();
        let last = self.samples.last();
        let mib = |kb: u64| kb as f64 / 1024.0;
        writeln!(
            f,
            "day of use: {} captures in {:.0} s ({:.0} ms each, trigger to host); spooled {}, delivered {}, lost {}, resent {}, undecodable {}",
            self.captures,
            self.wall_s,
            self.capture_ms,
            self.spooled,
            self.delivered,
            self.lost,
            self.host.resent,
            self.host.undecodable
        )?;
        if let (Some(a), Some(w), Some(z)) = (first, w, last) {
            writeln!(
                f,
                "  limbrigd VmRSS: start {:.1} MiB, after {} captures (warm-up) {:.1} MiB, end {:.1} MiB; largest growth after warm-up {:+.2} %; fds start {}, warm-up {}, end {} (growth {})",
                mib(a.rss_kb),
                w.captures,
                mib(w.rss_kb),
                mib(z.rss_kb),
                100.0 * self.rss_growth(),
                a.fds,
                w.fds,
                z.fds,
                self.fd_growth().0
            )?;
            writeln!(
                f,
                "  simulated ring VmRSS: start {:.1} MiB, warm-up {:.1} MiB, end {:.1} MiB ({:+.2} %); fds {} -> {} -> {}",
                mib(a.sim_rss_kb),
                mib(w.sim_rss_kb),
                mib(z.sim_rss_kb),
                100.0 * self.sim_rss_growth(),
                a.sim_fds,
                w.sim_fds,
                z.sim_fds
            )?;
        }
        let line: Vec<String> = self
            .samples
            .iter()
            .map(|s| format!("{}:{:.1}", s.captures, mib(s.rss_kb)))
            .collect();
        writeln!(f, "  limbrigd RSS MiB by capture: {}", line.join(" "))?;
        write!(
            f,
            "  verdict: {}",
            if self.passed() { "PASS" } else { "FAIL" }
        )
    }
}

fn sample(ring: &Ring, captures: u32) -> Sample {
    let (rss_kb, fds) = rss_and_fds(ring.pid).unwrap_or((0, 0));
    let (sim_rss_kb, sim_fds) = ring.sim_pid.and_then(rss_and_fds).unwrap_or((0, 0));
    Sample {
        captures,
        rss_kb,
        fds,
        sim_rss_kb,
        sim_fds,
    }
}

/// A day of use: `captures` host-triggered captures in one run of the daemon, memory and
/// descriptors sampled every `every` captures (and after `warmup`), every acquisition delivered.
///
/// # Errors
/// Harness failures, a refused or stuck capture.
pub async fn day_of_use(
    bench: &mut Bench,
    captures: u32,
    warmup: u32,
    every: u32,
) -> anyhow::Result<DayReport> {
    let t_run = Instant::now();
    let mut ring = bench.start()?;
    let mut host = Host::new(bench.addr, bench.key.clone(), None);
    host.connect().await?;
    let mut report = DayReport {
        captures,
        warmup,
        ..DayReport::default()
    };
    host.status().await?;
    report.samples.push(sample(&ring, 0));
    let mut total = 0.0;
    for i in 1..=captures {
        let t0 = Instant::now();
        host.trigger().await;
        wait_for_acquisition(&mut host, CAPTURE_TIMEOUT)
            .await
            .with_context(|| format!("capture {i}"))?;
        total += t0.elapsed().as_secs_f64();
        if i % every.max(1) == 0 || i == warmup || i == captures {
            // Sampled at rest: the ring answers a status request from its capture loop, so the
            // answer means the capture has finished (its frames dropped), not merely arrived.
            host.status().await?;
            report.samples.push(sample(&ring, i));
        }
    }
    host.drain(CAPTURE_TIMEOUT).await?;
    let spooled: BTreeSet<_> = ring.spooled().into_iter().collect();
    ring.stop()?;
    report.capture_ms = 1e3 * total / f64::from(captures.max(1));
    report.spooled = spooled.len();
    report.delivered = host.acquisitions.len();
    report.lost = spooled
        .iter()
        .filter(|id| !host.acquisitions.contains_key(id))
        .count();
    report.host = host.counts.clone();
    report.wall_s = t_run.elapsed().as_secs_f64();
    Ok(report)
}

/// The full-disk run's result.
#[derive(Debug, Clone, Default)]
pub struct FullDiskReport {
    /// The tmpfs size, bytes.
    pub fs_bytes: u64,
    /// Mean acquisition size at the host, bytes.
    pub acquisition_bytes: u64,
    /// Acquisitions spooled with the host away before the disk filled.
    pub spooled_while_away: usize,
    /// The ring's own verdict on the refused capture (its log line).
    pub ring_verdict: String,
    /// What the host was told about the capture it asked for on the full disk.
    pub host_verdict: String,
    /// The waiting acquisitions delivered intact after the refusal.
    pub delivered_after_refusal: usize,
    /// Captures that succeeded once the host had taken the waiting ones (space back, ballast
    /// still there) and once the ballast was removed.
    pub recovered: (bool, bool),
    /// Acquisitions the daemon logged as spooled, and those the host stored.
    pub spooled_total: usize,
    /// Stored by the host.
    pub delivered_total: usize,
    /// Spooled but not stored.
    pub lost: usize,
    /// Spool files right after the refusal (entries, temporaries, corrupt).
    pub spool_after_refusal: SpoolFiles,
    /// The host's counters.
    pub host: HostCounts,
    /// Sessions and acquisitions verified by the host's reader.
    pub verified: (usize, usize),
}

impl FullDiskReport {
    /// Refused with a clear verdict on both sides, nothing lost or damaged, recovered.
    #[must_use]
    pub fn passed(&self) -> bool {
        self.ring_verdict.contains("storage is full")
            && self.host_verdict.contains("storage is full")
            && self.host_verdict.contains("spool-full")
            && self.delivered_after_refusal == self.spooled_while_away
            && self.spooled_while_away > 0
            && self.recovered == (true, true)
            && self.lost == 0
            && self.spool_after_refusal.temporaries == 0
            && self.spool_after_refusal.corrupt == 0
            && self.host.undecodable == 0
            && self.host.conflicting == 0
            && self.verified.1 == self.delivered_total
    }
}

impl std::fmt::Display for FullDiskReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "full disk: spool on a {} MiB tmpfs, acquisitions ~{} kB; {} spooled with the host away, then the disk full",
            self.fs_bytes >> 20,
            self.acquisition_bytes / 1000,
            self.spooled_while_away
        )?;
        writeln!(f, "  ring: {}", self.ring_verdict)?;
        writeln!(f, "  host: {}", self.host_verdict)?;
        writeln!(
            f,
            "  spool right after the refusal: {} entries, {} temporaries, {} corrupt; delivered after the refusal: {} of {}",
            self.spool_after_refusal.entries,
            self.spool_after_refusal.temporaries,
            self.spool_after_refusal.corrupt,
            self.delivered_after_refusal,
            self.spooled_while_away
        )?;
        writeln!(
            f,
            "  recovered: capture once the host took the waiting ones {}, after the ballast was removed {}; spooled {}, delivered {}, lost {}; verified {} acquisitions in {} sessions",
            self.recovered.0,
            self.recovered.1,
            self.spooled_total,
            self.delivered_total,
            self.lost,
            self.verified.1,
            self.verified.0
        )?;
        write!(
            f,
            "  verdict: {}",
            if self.passed() { "PASS" } else { "FAIL" }
        )
    }
}

fn run(cmd: &str, args: &[&str]) -> anyhow::Result<()> {
    let out = Command::new(cmd)
        .args(args)
        .output()
        .with_context(|| format!("running {cmd}"))?;
    if !out.status.success() {
        bail!(
            "{cmd} {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(())
}

fn available_bytes(path: &Path) -> anyhow::Result<u64> {
    let out = Command::new("df")
        .args(["--output=avail", "-B1"])
        .arg(path)
        .output()
        .context("running df")?;
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .nth(1)
        .and_then(|l| l.trim().parse().ok())
        .ok_or_else(|| anyhow!("df gave no free space for {}", path.display()))
}

/// A mounted tmpfs, unmounted on drop.
#[derive(Debug)]
pub struct Tmpfs {
    /// Its mount point.
    pub path: PathBuf,
}

impl Tmpfs {
    /// Mount a tmpfs of `bytes` at `path` (needs root, as on the CI machine).
    ///
    /// # Errors
    /// When `mount` fails (not root, or no mounting in this container).
    pub fn mount(path: &Path, bytes: u64) -> anyhow::Result<Self> {
        std::fs::create_dir_all(path)?;
        let size = format!("size={bytes},mode=0700");
        let p = path.display().to_string();
        run("mount", &["-t", "tmpfs", "-o", &size, "tmpfs", &p]).context(
            "mounting a tmpfs for the spool (the full-disk run needs root and mount -t tmpfs)",
        )?;
        Ok(Self {
            path: path.to_owned(),
        })
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let p = self.path.display().to_string();
        if let Err(e) = run("umount", &[&p]) {
            eprintln!("faults: {e}");
        }
    }
}

async fn wait_log(ring: &Ring, what: &str, count: usize, limit: Duration) -> anyhow::Result<()> {
    let t0 = Instant::now();
    while ring.log_text().matches(what).count() < count {
        if t0.elapsed() > limit {
            bail!(
                "limbrigd's log has no {count} x {what:?} after {limit:?}:\n{}",
                ring.log_text()
            );
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    Ok(())
}

/// The full-disk run: the spool on a small tmpfs, filled with the host away until a capture is
/// refused; the host comes back, asks for a capture on the full disk (refused, with the reason),
/// takes the waiting acquisitions; then captures work again, and again once space is freed.
///
/// # Errors
/// Harness failures (no tmpfs, a stuck daemon).
pub async fn full_disk(
    limbrigd: &Path,
    dir: &Path,
    seed: u64,
    landmarks: bool,
) -> anyhow::Result<FullDiskReport> {
    let fs_bytes = 48u64 << 20;
    let fs = Tmpfs::mount(&dir.join("spool-fs"), fs_bytes)?;
    let spool_dir = fs.path.join("spool");
    let mut bench = Bench::new(RingOptions {
        limbrigd: limbrigd.to_owned(),
        dir: dir.join("ring"),
        spool_dir: spool_dir.clone(),
        landmarks,
        stdin_trigger: true,
        seed,
    })?;
    let mut report = FullDiskReport {
        fs_bytes,
        ..FullDiskReport::default()
    };
    let mut ring = bench.start()?;
    let mut host = Host::new(bench.addr, bench.key.clone(), Some(dir.join("host")));
    host.connect().await?;
    // Two captures with room to spare: the acquisitions' size.
    for _ in 0..2 {
        host.trigger().await;
        wait_for_acquisition(&mut host, CAPTURE_TIMEOUT).await?;
    }
    host.drain(CAPTURE_TIMEOUT).await?;
    let sizes: Vec<usize> = host.acquisitions.values().map(|(_, b)| *b).collect();
    report.acquisition_bytes = (sizes.iter().sum::<usize>() / sizes.len().max(1)) as u64;
    // The host walks away; the disk fills (ballast: everything else on the board's partition)
    // to room for two and a half acquisitions.
    host.disconnect();
    let avail = available_bytes(&fs.path)?;
    let room = report.acquisition_bytes * 5 / 2;
    let ballast = fs.path.join("ballast");
    let ballast_bytes = avail.saturating_sub(room) / 4096 * 4096;
    std::fs::write(&ballast, vec![0u8; ballast_bytes as usize]).context("writing the ballast")?;
    let spooled_before = ring.log_text().matches("acquisition spooled").count();
    for n in 1..=2 {
        ring.press()?;
        wait_log(
            &ring,
            "acquisition spooled",
            spooled_before + n,
            CAPTURE_TIMEOUT,
        )
        .await?;
    }
    report.spooled_while_away =
        ring.log_text().matches("acquisition spooled").count() - spooled_before;
    ring.press()?;
    wait_log(&ring, "capture refused", 1, CAPTURE_TIMEOUT).await?;
    report.ring_verdict = ring
        .log_text()
        .lines()
        .find(|l| l.contains("capture failed") || l.contains("capture refused"))
        .map(|l| l.trim().to_owned())
        .unwrap_or_default();
    report.spool_after_refusal = spool_files(&spool_dir);
    // The host is back: it gets the waiting acquisitions but has not stored them yet (acks held)
    // when it asks for a capture, which the full disk refuses.
    host.hold_acks = true;
    host.connect().await?;
    let received_before = host.counts.stored;
    host.trigger().await;
    let t0 = Instant::now();
    while t0.elapsed() < CAPTURE_TIMEOUT {
        match host.step(Duration::from_millis(500)).await? {
            Event::Error(code, message) => {
                report.host_verdict = format!("{message} ({})", code.name());
                break;
            }
            Event::Closed => bail!("the link dropped on the full disk"),
            _ => {}
        }
    }
    while host.counts.stored < received_before + report.spooled_while_away as u64
        && t0.elapsed() < CAPTURE_TIMEOUT
    {
        let _ = host.step(Duration::from_millis(200)).await?;
    }
    report.delivered_after_refusal = (host.counts.stored - received_before) as usize;
    host.release_acks().await;
    host.drain(CAPTURE_TIMEOUT).await?;
    // Space is back (the delivered ones left the spool): capture again, ballast still there.
    host.trigger().await;
    report.recovered.0 = wait_for_acquisition(&mut host, CAPTURE_TIMEOUT)
        .await
        .is_ok();
    std::fs::remove_file(&ballast).context("removing the ballast")?;
    host.trigger().await;
    report.recovered.1 = wait_for_acquisition(&mut host, CAPTURE_TIMEOUT)
        .await
        .is_ok();
    host.drain(CAPTURE_TIMEOUT).await?;
    let spooled: BTreeSet<_> = ring.spooled().into_iter().collect();
    ring.stop()?;
    report.spooled_total = spooled.len();
    report.delivered_total = host.acquisitions.len();
    report.lost = spooled
        .iter()
        .filter(|id| !host.acquisitions.contains_key(id))
        .count();
    report.verified = host.finish_and_verify()?;
    report.host = host.counts.clone();
    drop(fs);
    Ok(report)
}
