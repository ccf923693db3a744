//! `limbrig capture`: connect to a ring, open a session, receive acquisitions, store each one
//! durably (see [`crate::session`]) before acknowledging it, and finish the session atomically.
//! A dropped connection is re-established (bounded retries); the ring resends whatever it has
//! not seen acknowledged, and the store ignores what it already holds, so nothing is lost or
//! stored twice.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use limbrig_protocol::acquisition::Acquisition;
use limbrig_protocol::control::Ack;
use limbrig_protocol::handshake::{HostHello, HostIdentity};
use limbrig_protocol::session::{ArmSide, SessionEnd, SessionId, SessionStart};
use limbrig_protocol::transport::{self, TransportError};
use limbrig_protocol::{Message, PairingKey, encode_message};
use tokio::net::TcpStream;

use crate::session::{SessionError, SessionWriter};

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

/// Run a capture to completion.
///
/// # Errors
/// [`CaptureError`].
pub async fn capture(opts: &CaptureOptions) -> Result<CaptureOutcome, CaptureError> {
    let session = session_id(opts);
    let sid = SessionId(session);
    let side = match opts.side {
        ArmSide::Left => "left",
        ArmSide::Right => "right",
    };
    let mut writer: Option<SessionWriter> = None;
    let mut received = Vec::new();
    let mut connections = 0;
    let mut failures = 0;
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
        let (mut conn, welcome) = transport::connect(stream, &opts.key, &hello)
            .await
            .map_err(transport_err)?;
        connections += 1;
        if writer.is_none() {
            let device = serde_json::json!({
                "ring_id": welcome.device.ring_id,
                "software_version": welcome.device.software_version,
                "calibration_id": welcome.device.calibration_id,
                "cameras": welcome.device.cameras.iter().map(|c| serde_json::json!({
                    "slot": c.slot, "serial": c.serial, "firmware": c.firmware, "model": c.model,
                })).collect::<Vec<_>>(),
            });
            writer = Some(SessionWriter::create(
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
            let m = match conn.recv().await {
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
                        received.push(Received {
                            acquisition: a,
                            received_at: arrived,
                            bytes: encoded.len(),
                        });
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
