//! `limbrig capture`: connect to a ring, open a session, receive acquisitions, store each one
//! durably (see [`crate::session`]) before acknowledging it, and finish the session atomically.
//! A dropped connection is re-established (bounded retries); the ring resends whatever it has
//! not seen acknowledged, and the store ignores what it already holds, so nothing is lost or
//! stored twice.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use limbrig_protocol::acquisition::Acquisition;
use limbrig_protocol::control::{Ack, ErrorCode};
use limbrig_protocol::handshake::{DeviceIdentity, HandshakeError, HostHello, HostIdentity};
use limbrig_protocol::session::{ArmSide, SessionEnd, SessionId, SessionStart};
use limbrig_protocol::transport::{self, TransportError};
use limbrig_protocol::{Message, PairingKey, encode_message};
use tokio::net::TcpStream;

use crate::session::{PartialCapture, SessionError, SessionWriter};

/// The port `limbrigd` listens on by default (an address given without a port gets it).
pub const DEFAULT_PORT: u16 = 7870;

/// `host:port` for a ring address given as `host`, `host:port`, `[v6]` or `[v6]:port`: a
/// missing port is the daemon's default, [`DEFAULT_PORT`].
#[must_use]
pub fn ring_addr(addr: &str) -> String {
    let addr = addr.trim();
    if let Some(rest) = addr.strip_prefix('[') {
        return match rest.split_once(']') {
            Some((_, "")) => format!("{addr}:{DEFAULT_PORT}"),
            _ => addr.to_owned(),
        };
    }
    match addr.rsplit_once(':') {
        // A bare IPv6 address has several colons and no brackets.
        Some((host, _)) if host.contains(':') => format!("[{addr}]:{DEFAULT_PORT}"),
        Some(_) => addr.to_owned(),
        None => format!("{addr}:{DEFAULT_PORT}"),
    }
}

/// How long a refusal as busy is waited out: [`BUSY_RETRIES`] tries [`BUSY_WAIT`] apart.
const BUSY_RETRIES: u32 = 25;
/// See [`BUSY_RETRIES`].
const BUSY_WAIT: Duration = Duration::from_millis(200);

/// Errors from a capture.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    /// Could not reach the ring.
    #[error(
        "cannot connect to the ring at {addr}: {source} (is limbrigd running and the address right?)"
    )]
    Connect {
        /// Address.
        addr: String,
        /// OS error.
        source: std::io::Error,
    },
    /// The encrypted link failed (wrong key, version, refused, I/O).
    #[error("link to the ring at {addr}: {source}")]
    Transport {
        /// Address.
        addr: String,
        /// What failed.
        source: TransportError,
    },
    /// Storing failed.
    #[error(transparent)]
    Store(#[from] SessionError),
    /// The ring went away and did not come back.
    #[error(
        "the ring at {addr} stayed unreachable after {attempts} reconnects; {stored} of {wanted} acquisitions are stored in the partial session (run the same command again to resume)"
    )]
    GaveUp {
        /// Address.
        addr: String,
        /// Reconnect attempts.
        attempts: u32,
        /// Stored so far.
        stored: usize,
        /// Wanted.
        wanted: usize,
    },
    /// The ring reported an error.
    #[error("the ring reported: {0}")]
    Ring(String),
    /// The ring has no usable calibration, so it would refuse every capture.
    #[error(
        "the ring at {addr} is not calibrated, so it refuses captures: calibrate it first \
         (`limbrig calibrate --daemon {addr}`, or install a calibration file with \
         `limbrig calibrate --daemon {addr} --upload FILE`)"
    )]
    NotCalibrated {
        /// Address.
        addr: String,
    },
    /// Nothing arrived within the timeout.
    #[error(
        "no acquisition arrived within {waited_s} s ({stored} of {wanted} stored){}",
        if *stored > 0 { "; the partial session keeps them: run the same command again to resume" } else { "" }
    )]
    TimedOut {
        /// The timeout, seconds.
        waited_s: u64,
        /// Stored so far.
        stored: usize,
        /// Wanted.
        wanted: usize,
    },
}

/// How a capture waits, and what it does with a partial capture in its way.
#[derive(Debug, Clone, Default)]
pub struct CaptureControl {
    /// Give up when no acquisition arrives for this long (`None`: wait as long as it takes).
    pub timeout: Option<Duration>,
    /// Move a partial capture of the same `--out` aside (`NAME.partial.discarded-<time>`) and
    /// start afresh, instead of resuming it.
    pub discard_partial: bool,
}

/// What a capture reports as it goes, for the person running it.
#[derive(Debug)]
pub enum Progress<'a> {
    /// An empty partial capture (a refused or killed capture's manifest) was removed.
    RemovedEmptyPartial(&'a std::path::Path),
    /// A partial capture was moved aside (`--discard-partial`).
    DiscardedPartial(&'a std::path::Path),
    /// A partial capture is resumed: its session id is used, the ring resends what it holds.
    Resuming(&'a PartialCapture),
    /// Connected to the ring.
    Connected(&'a DeviceIdentity),
    /// Waiting for `remaining` more acquisitions: from the ring's button (`button`), or
    /// requested from here.
    Waiting {
        /// Acquisitions still to come.
        remaining: usize,
        /// Whether they come from the ring's button.
        button: bool,
    },
    /// One acquisition was stored.
    Stored(&'a Received, usize),
}

/// Options of a capture.
#[derive(Debug, Clone)]
pub struct CaptureOptions {
    /// `host:port` of the ring.
    pub daemon: String,
    /// The pairing key.
    pub key: PairingKey,
    /// Session directory to create.
    pub out: PathBuf,
    /// Acquisitions to receive.
    pub count: usize,
    /// Arm side.
    pub side: ArmSide,
    /// Session id (random if `None`).
    pub session: Option<u128>,
    /// Reconnect attempts after a drop.
    pub reconnects: u32,
    /// Send a capture trigger for each acquisition instead of waiting for the button.
    pub trigger: bool,
}

/// One received acquisition.
#[derive(Debug, Clone)]
pub struct Received {
    /// The message.
    pub acquisition: Acquisition,
    /// When it arrived.
    pub received_at: Instant,
    /// Encoded size.
    pub bytes: usize,
}

/// The outcome.
#[derive(Debug)]
pub struct CaptureOutcome {
    /// The stored session.
    pub dir: PathBuf,
    /// What arrived (first arrival of each).
    pub received: Vec<Received>,
    /// Connections made.
    pub connections: u32,
}

fn session_id(opts: &CaptureOptions) -> u128 {
    opts.session.unwrap_or_else(|| {
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        t ^ (u128::from(std::process::id()) << 96)
    })
}

/// Run a capture to completion, waiting as long as it takes, reporting nothing.
///
/// # Errors
/// [`CaptureError`].
pub async fn capture(opts: &CaptureOptions) -> Result<CaptureOutcome, CaptureError> {
    capture_with(opts, &CaptureControl::default(), &mut |_| {}).await
}

/// Run a capture to completion, reporting progress to `on`.
///
/// A partial capture at `opts.out` is resumed (its session id is used, so the ring resends
/// what it still holds) unless `control.discard_partial` moves it aside; one without any
/// acquisition (a refused or killed capture's) is removed. A capture that fails before storing
/// anything leaves nothing behind, so the same command can be run again.
///
/// # Errors
/// [`CaptureError`].
pub async fn capture_with(
    opts: &CaptureOptions,
    control: &CaptureControl,
    on: &mut (dyn FnMut(Progress<'_>) + Send),
) -> Result<CaptureOutcome, CaptureError> {
    let mut opts = opts.clone();
    opts.daemon = ring_addr(&opts.daemon);
    if control.discard_partial {
        if let Some(aside) = SessionWriter::discard_partial(&opts.out)? {
            on(Progress::DiscardedPartial(&aside));
        }
    } else if let Some(partial) = SessionWriter::partial(&opts.out)? {
        if partial.stored == 0 {
            SessionWriter::remove_empty_partial(&opts.out)?;
            on(Progress::RemovedEmptyPartial(&partial.path));
        } else {
            if opts.session.is_none() {
                opts.session = u128::from_str_radix(&partial.session, 16).ok();
            }
            on(Progress::Resuming(&partial));
        }
    }
    let mut writer: Option<SessionWriter> = None;
    let result = receive(&opts, control, &mut writer, on).await;
    match result {
        Ok((received, connections)) => {
            let Some(w) = writer else {
                return Err(CaptureError::Ring("no session was opened".into()));
            };
            let dir = w.finish()?;
            Ok(CaptureOutcome {
                dir,
                received,
                connections,
            })
        }
        Err(e) => {
            if let Some(w) = writer {
                // An empty partial directory would only be in the way of the retry.
                if let Err(cleanup) = w.abandon() {
                    tracing::warn!("cannot remove the empty partial session: {cleanup}");
                }
            }
            Err(e)
        }
    }
}

#[allow(clippy::too_many_lines)]
async fn receive(
    opts: &CaptureOptions,
    control: &CaptureControl,
    writer: &mut Option<SessionWriter>,
    on: &mut (dyn FnMut(Progress<'_>) + Send),
) -> Result<(Vec<Received>, u32), CaptureError> {
    let session = session_id(opts);
    let sid = SessionId(session);
    let side = match opts.side {
        ArmSide::Left => "left",
        ArmSide::Right => "right",
    };
    let mut received = Vec::new();
    let mut connections = 0;
    let mut failures = 0;
    let mut busy = 0;
    let mut last_progress = Instant::now();
    let hello = HostHello {
        host: HostIdentity {
            host_name: "limbrig".into(),
            software_version: env!("CARGO_PKG_VERSION").into(),
        },
    };
    while writer.as_ref().map_or(0, SessionWriter::len) < opts.count {
        let stream = match TcpStream::connect(&opts.daemon).await {
            Ok(s) => s,
            Err(source) => {
                if connections == 0 {
                    return Err(CaptureError::Connect {
                        addr: opts.daemon.clone(),
                        source,
                    });
                }
                failures += 1;
                if failures > opts.reconnects {
                    return Err(CaptureError::GaveUp {
                        addr: opts.daemon.clone(),
                        attempts: failures - 1,
                        stored: writer.as_ref().map_or(0, SessionWriter::len),
                        wanted: opts.count,
                    });
                }
                tokio::time::sleep(Duration::from_millis(200)).await;
                continue;
            }
        };
        let _ = stream.set_nodelay(true);
        let transport_err = |source| CaptureError::Transport {
            addr: opts.daemon.clone(),
            source,
        };
        let (mut conn, welcome) = match transport::connect(stream, &opts.key, &hello).await {
            Ok(c) => c,
            // The ring takes one host at a time and frees its slot a moment after a host hangs
            // up (the demo's calibration link, or this capture's own previous connection): a
            // refusal as busy is waited out for a few seconds before it is reported.
            Err(TransportError::Handshake(HandshakeError::Refused(e)))
                if e.code == ErrorCode::BUSY && busy < BUSY_RETRIES =>
            {
                busy += 1;
                tokio::time::sleep(BUSY_WAIT).await;
                continue;
            }
            Err(e) => return Err(transport_err(e)),
        };
        busy = 0;
        connections += 1;
        if welcome.device.calibration_id.is_none() {
            return Err(CaptureError::NotCalibrated {
                addr: opts.daemon.clone(),
            });
        }
        if connections == 1 {
            on(Progress::Connected(&welcome.device));
        }
        if writer.is_none() {
            let device = serde_json::json!({
                "ring_id": welcome.device.ring_id,
                "software_version": welcome.device.software_version,
                "calibration_id": welcome.device.calibration_id,
                "cameras": welcome.device.cameras.iter().map(|c| serde_json::json!({
                    "slot": c.slot, "serial": c.serial, "firmware": c.firmware, "model": c.model,
                })).collect::<Vec<_>>(),
            });
            *writer = Some(SessionWriter::create(
                &opts.out,
                &format!("{session:032x}"),
                side,
                device,
            )?);
        }
        let Some(w) = writer.as_mut() else {
            continue;
        };
        let start = Message::SessionStart(SessionStart {
            session: sid,
            arm_side: opts.side,
            expected_captures: u16::try_from(opts.count).unwrap_or(u16::MAX),
        });
        if conn.send(&start).await.is_err() {
            continue;
        }
        let mut asked = w.len();
        on(Progress::Waiting {
            remaining: opts.count - w.len(),
            button: !opts.trigger,
        });
        if opts.trigger && asked < opts.count {
            let _ = conn
                .send(&Message::CaptureTrigger(
                    limbrig_protocol::capture::CaptureTrigger {
                        session: sid,
                        request_id: asked as u32,
                    },
                ))
                .await;
            asked += 1;
        }
        // Receive until done or the link drops.
        while w.len() < opts.count {
            let next = match control.timeout {
                Some(t) => {
                    match tokio::time::timeout_at((last_progress + t).into(), conn.recv()).await {
                        Ok(r) => r,
                        Err(_) => {
                            return Err(CaptureError::TimedOut {
                                waited_s: t.as_secs(),
                                stored: w.len(),
                                wanted: opts.count,
                            });
                        }
                    }
                }
                None => conn.recv().await,
            };
            let m = match next {
                Ok(Some(m)) => m,
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!("link dropped: {e}; reconnecting");
                    break;
                }
            };
            match m {
                Message::Acquisition(a) => {
                    let arrived = Instant::now();
                    let id = a.id;
                    if id.session != sid {
                        // An acquisition of another session still spooled on the ring.
                        continue;
                    }
                    let encoded = match encode_message(&Message::Acquisition(a.clone())) {
                        Ok(b) => b,
                        Err(e) => return Err(CaptureError::Ring(e.to_string())),
                    };
                    let summary = serde_json::json!({
                        "points": a.quality.points,
                        "coverage": a.quality.coverage,
                        "skew_us": a.skew_us,
                        "cameras_used": a.quality.cameras_used,
                        "good": a.quality.good,
                    });
                    if w.store(id.seq, &encoded, summary)? {
                        let r = Received {
                            acquisition: a,
                            received_at: arrived,
                            bytes: encoded.len(),
                        };
                        last_progress = arrived;
                        on(Progress::Stored(&r, opts.count.saturating_sub(w.len())));
                        received.push(r);
                        if !opts.trigger && w.len() < opts.count {
                            on(Progress::Waiting {
                                remaining: opts.count - w.len(),
                                button: true,
                            });
                        }
                    }
                    // Stored (or already stored): acknowledge so the ring can drop it.
                    if conn.send(&Message::Ack(Ack { id })).await.is_err() {
                        break;
                    }
                    if opts.trigger && asked < opts.count && w.len() == asked {
                        let _ = conn
                            .send(&Message::CaptureTrigger(
                                limbrig_protocol::capture::CaptureTrigger {
                                    session: sid,
                                    request_id: asked as u32,
                                },
                            ))
                            .await;
                        asked += 1;
                    }
                }
                Message::Error(e) => {
                    use limbrig_protocol::control::ErrorCode;
                    // A ring that cannot capture at all will not get better by waiting: stop
                    // with its words (what is stored so far stays stored).
                    if e.code == ErrorCode::NOT_CALIBRATED
                        || e.code == ErrorCode::CAMERA_UNAVAILABLE
                    {
                        return Err(CaptureError::Ring(format!(
                            "{} ({})",
                            e.message,
                            e.code.name()
                        )));
                    }
                    tracing::warn!("ring: {} ({})", e.message, e.code.name());
                }
                _ => {}
            }
        }
        if w.len() >= opts.count {
            let _ = conn
                .send(&Message::SessionEnd(SessionEnd { session: sid }))
                .await;
        }
    }
    Ok((received, connections))
}

/// The ring's verdict on one acquisition, as one line for the operator.
#[must_use]
pub fn verdict_line(a: &Acquisition) -> String {
    let q = &a.quality;
    let warnings: Vec<String> = q.warnings.iter().map(|w| format!("{:#06x}", w.0)).collect();
    format!(
        "acquisition {}: {} - {} points, coverage {:.0} %, {} cameras, skew {} us{}",
        a.id.seq,
        if q.good { "good" } else { "RETAKE" },
        q.points,
        q.coverage * 100.0,
        q.cameras_used,
        a.skew_us,
        if warnings.is_empty() {
            String::new()
        } else {
            format!(", warnings {}", warnings.join(" "))
        }
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A ring that refuses every host as busy: the capture waits it out ([`BUSY_RETRIES`] more
    /// tries), then reports the refusal; nothing is stored.
    #[tokio::test]
    async fn a_busy_ring_is_waited_out_then_reported() {
        let key = limbrig_protocol::pairing::generate_key().expect("key");
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let addr = listener.local_addr().expect("addr").to_string();
        let ring_key = key.clone();
        let ring = tokio::spawn(async move {
            let mut refused = 0u32;
            while let Ok(Ok((stream, _))) =
                tokio::time::timeout(Duration::from_secs(3), listener.accept()).await
            {
                let _ = transport::accept_with(stream, &ring_key, |_| {
                    limbrig_protocol::handshake::busy_refusal()
                })
                .await;
                refused += 1;
            }
            refused
        });
        let dir = tempfile::tempdir().expect("tempdir");
        let opts = CaptureOptions {
            daemon: addr,
            key,
            out: dir.path().join("session"),
            count: 6,
            side: ArmSide::Right,
            session: Some(1),
            reconnects: 3,
            trigger: true,
        };
        let err = capture(&opts).await.expect_err("a busy ring refuses");
        assert!(
            matches!(
                &err,
                CaptureError::Transport {
                    source: TransportError::Handshake(HandshakeError::Refused(e)),
                    ..
                } if e.code == ErrorCode::BUSY
            ),
            "{err}"
        );
        assert_eq!(ring.await.expect("ring"), BUSY_RETRIES + 1);
        assert!(!opts.out.exists(), "nothing stored");
    }

    #[test]
    fn an_address_without_a_port_gets_the_daemons() {
        assert_eq!(ring_addr("127.0.0.1"), "127.0.0.1:7870");
        assert_eq!(ring_addr("ring.local"), "ring.local:7870");
        assert_eq!(ring_addr("127.0.0.1:7890"), "127.0.0.1:7890");
        assert_eq!(ring_addr("[::1]"), "[::1]:7870");
        assert_eq!(ring_addr("[::1]:7890"), "[::1]:7890");
        assert_eq!(ring_addr("::1"), "[::1]:7870");
    }
}
