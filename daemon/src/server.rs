//! The daemon's service: the capture loop (trigger -> synchronised frameset -> processing ->
//! landmarks -> verdict -> spool) and the server (the encrypted protocol, one host at a time).
//!
//! `run(listener, parts, shutdown)` takes the shutdown signal as a future so tests drive it. On
//! shutdown the accept loop stops first, a capture in progress is finished and spooled, then the
//! delivery task ends: the spool is always consistent (every file in it complete).

use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use limbrig_protocol::Message;
use limbrig_protocol::PairingKey;
use limbrig_protocol::control::{Ack, ErrorCode, ErrorMessage, Pong};
use limbrig_protocol::handshake::{DeviceIdentity, DeviceWelcome, HandshakeReply, busy_refusal};
use limbrig_protocol::message::decode_messages;
use limbrig_protocol::session::{SessionEnded, SessionStarted};
use limbrig_protocol::transport;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, oneshot};

use crate::capture::Rig;
use crate::config::CaptureConfig;
use crate::delivery::{self, DeliveryHandle, HostEvent, HostLink};
use crate::feedback::{Indicator, Signal, Verdict, VerdictThresholds};
use crate::landmark::LandmarkHook;
use crate::process::Processor;
use crate::spool::{EntryId, Spool};
use crate::trigger::{self, TriggerEvent, TriggerSender, TriggerSource};

/// What one capture produced, for operator displays, the demo and benchmarks.
#[derive(Debug, Clone)]
pub struct CaptureReport {
    /// Its id.
    pub id: EntryId,
    /// The verdict.
    pub verdict: Verdict,
    /// Trigger to frameset complete, milliseconds.
    pub frames_ms: f64,
    /// Frameset complete to spooled (processing, landmarks, encoding, spool write), milliseconds.
    pub process_to_spooled_ms: f64,
    /// Encoded bytes.
    pub encoded_bytes: usize,
    /// Raw bytes of the frameset (depth Z16 + colour RGB8).
    pub raw_bytes: usize,
    /// When the trigger was seen.
    pub triggered_at: Instant,
}

/// Everything the service needs.
#[derive(Debug)]
pub struct DaemonParts {
    /// The opened cameras.
    pub rig: Rig,
    /// The frameset processor (built from the calibration).
    pub processor: Processor,
    /// Hand landmarks.
    pub landmarks: Arc<dyn LandmarkHook>,
    /// LED / buzzer.
    pub indicator: Box<dyn Indicator>,
    /// The spool.
    pub spool: Spool,
    /// The pairing key.
    pub key: PairingKey,
    /// How the ring introduces itself.
    pub identity: DeviceIdentity,
    /// Calibration id.
    pub calibration_id: String,
    /// Capture settings.
    pub capture: CaptureConfig,
    /// Verdict thresholds.
    pub thresholds: VerdictThresholds,
    /// Whether the host may trigger captures.
    pub host_triggers: bool,
    /// Optional stream of capture reports (dropped when full).
    pub reports: Option<mpsc::Sender<CaptureReport>>,
}

/// Handles to a running service.
#[derive(Debug)]
pub struct Running {
    /// Where it listens.
    pub addr: SocketAddr,
    /// Fire triggers (button, stdin, scripted operator).
    pub triggers: TriggerSender,
    /// Ends with the spool when the service has stopped.
    pub task: tokio::task::JoinHandle<Spool>,
}

/// The session acquisitions are filed under: the host's, or a standalone one per boot.
#[derive(Debug)]
struct SessionState {
    current: Mutex<u128>,
}

fn now_unix_us() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_micros() as i64)
        .unwrap_or(0)
}

/// Start the service on a bound listener. It stops when `shutdown` resolves.
#[must_use]
pub fn start(
    listener: TcpListener,
    parts: DaemonParts,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Running {
    let addr = listener
        .local_addr()
        .unwrap_or_else(|_| SocketAddr::from(([127, 0, 0, 1], 0)));
    let (triggers, trigger_rx) = trigger::channel(parts.capture.trigger_queue);
    let (delivery_stop_tx, delivery_stop_rx) = oneshot::channel::<()>();
    let (handle, delivery_task) = delivery::spawn(parts.spool, parts.capture.send_queue, async {
        let _ = delivery_stop_rx.await;
    });
    let session = Arc::new(SessionState {
        current: Mutex::new((u128::from(now_unix_us().unsigned_abs()) << 64) | 0x5a5a),
    });
    let (accept_stop_tx, accept_stop_rx) = oneshot::channel::<()>();
    let server = tokio::spawn(accept_loop(
        listener,
        parts.key,
        parts.identity,
        handle.clone(),
        session.clone(),
        parts.host_triggers.then(|| triggers.clone()),
        accept_stop_rx,
    ));
    let capture = CaptureLoop {
        rig: Some(parts.rig),
        processor: Arc::new(parts.processor),
        landmarks: parts.landmarks,
        indicator: parts.indicator,
        delivery: handle,
        session,
        calibration_id: parts.calibration_id,
        capture: parts.capture,
        thresholds: parts.thresholds,
        reports: parts.reports,
    };
    let task = tokio::spawn(async move {
        capture.run(trigger_rx, shutdown).await;
        let _ = accept_stop_tx.send(());
        let _ = server.await;
        let _ = delivery_stop_tx.send(());
        match delivery_task.await {
            Ok(spool) => spool,
            Err(e) => {
                tracing::error!("delivery task failed: {e}");
                std::process::abort()
            }
        }
    });
    Running {
        addr,
        triggers,
        task,
    }
}

struct CaptureLoop {
    rig: Option<Rig>,
    processor: Arc<Processor>,
    landmarks: Arc<dyn LandmarkHook>,
    indicator: Box<dyn Indicator>,
    delivery: DeliveryHandle,
    session: Arc<SessionState>,
    calibration_id: String,
    capture: CaptureConfig,
    thresholds: VerdictThresholds,
    reports: Option<mpsc::Sender<CaptureReport>>,
}

impl CaptureLoop {
    async fn run(
        mut self,
        mut triggers: mpsc::Receiver<TriggerEvent>,
        shutdown: impl Future<Output = ()>,
    ) {
        tokio::pin!(shutdown);
        self.indicator.show(&Signal::Ready);
        loop {
            tokio::select! {
                biased;
                () = &mut shutdown => break,
                event = triggers.recv() => {
                    let Some(event) = event else { break };
                    // A capture in progress always completes, shutdown or not.
                    self.one(event).await;
                }
            }
        }
        // A press the daemon already accepted is honoured before stopping (at most
        // `trigger_queue` of them): the operator was told nothing else.
        while let Ok(event) = triggers.try_recv() {
            self.one(event).await;
        }
        if let Some(rig) = self.rig.as_mut() {
            rig.stop();
        }
    }

    async fn one(&mut self, event: TriggerEvent) {
        let Some(mut rig) = self.rig.take() else {
            return;
        };
        self.indicator.show(&Signal::Capturing);
        let processor = Arc::clone(&self.processor);
        let hook = Arc::clone(&self.landmarks);
        let cfg = self.capture.clone();
        let joined = tokio::task::spawn_blocking(move || {
            let fs = rig.capture(&cfg);
            let frames_done = Instant::now();
            let result = fs.map_err(|e| e.to_string()).and_then(|fs| {
                let processed = processor.process(&fs.frames).map_err(|e| e.to_string())?;
                let cams: Vec<_> = processor.cameras().cloned().collect();
                let landmarks = hook.landmarks(&fs.frames, &cams);
                Ok((fs, processed, landmarks, cams))
            });
            (rig, frames_done, result)
        })
        .await;
        let (rig, frames_done, result) = match joined {
            Ok(v) => v,
            Err(e) => {
                tracing::error!("capture worker failed: {e}; the cameras are lost until restart");
                self.indicator.show(&Signal::Failed(e.to_string()));
                return;
            }
        };
        self.rig = Some(rig);
        let (fs, processed, landmarks, cams) = match result {
            Ok(v) => v,
            Err(e) => {
                self.indicator.show(&Signal::Failed(e));
                return;
            }
        };
        let session = *self
            .session
            .current
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let id = match self.delivery.allocate(session).await {
            Ok(id) => id,
            Err(e) => {
                self.indicator.show(&Signal::Failed(e.to_string()));
                return;
            }
        };
        let mut verdict = Verdict::judge(
            u64::from(id.seq),
            processed.cloud.len(),
            processed.coverage,
            fs.skew_us,
            fs.frames.len(),
            cams.len(),
            &self.thresholds,
        );
        verdict.count_landmarks(&landmarks, &self.thresholds);
        let parts = crate::wire::AcquisitionParts {
            id,
            trigger: event.source,
            monotonic_ns: event.at.elapsed().as_nanos() as u64,
            wall_time_unix_us: now_unix_us(),
            calibration_id: &self.calibration_id,
            cameras: &cams,
            frameset: &fs,
            processed: &processed,
            landmarks: &landmarks,
            verdict: &verdict,
        };
        let bytes = match crate::wire::encode(&parts) {
            Ok(b) => b,
            Err(e) => {
                self.indicator.show(&Signal::Failed(e.to_string()));
                return;
            }
        };
        let encoded_bytes = bytes.len();
        if let Err(e) = self.delivery.submit(id, bytes).await {
            self.indicator.show(&Signal::Failed(e.to_string()));
            return;
        }
        let spooled = Instant::now();
        let raw_bytes = fs
            .frames
            .iter()
            .map(|f| f.depth.data().len() * 2 + f.color.data().len())
            .sum();
        tracing::info!(
            %id, points = verdict.points, coverage = verdict.coverage, skew_us = fs.skew_us,
            bytes = encoded_bytes, raw_bytes,
            frames_ms = frames_done.duration_since(event.at).as_secs_f64() * 1e3,
            process_ms = spooled.duration_since(frames_done).as_secs_f64() * 1e3,
            "acquisition spooled"
        );
        self.indicator.show(&Signal::Judged(verdict.clone()));
        if let Some(r) = &self.reports {
            let _ = r.try_send(CaptureReport {
                id,
                verdict,
                frames_ms: frames_done.duration_since(event.at).as_secs_f64() * 1e3,
                process_to_spooled_ms: spooled.duration_since(frames_done).as_secs_f64() * 1e3,
                encoded_bytes,
                raw_bytes,
                triggered_at: event.at,
            });
        }
    }
}

async fn accept_loop(
    listener: TcpListener,
    key: PairingKey,
    identity: DeviceIdentity,
    delivery: DeliveryHandle,
    session: Arc<SessionState>,
    triggers: Option<TriggerSender>,
    stop: oneshot::Receiver<()>,
) {
    let connected = Arc::new(AtomicBool::new(false));
    let welcome = DeviceWelcome { device: identity };
    let mut connections = tokio::task::JoinSet::new();
    tokio::pin!(stop);
    loop {
        tokio::select! {
            biased;
            _ = &mut stop => break,
            accepted = listener.accept() => {
                let (stream, peer) = match accepted {
                    Ok(v) => v,
                    Err(e) => {
                        tracing::warn!("accept failed: {e}");
                        continue;
                    }
                };
                connections.spawn(connection(
                    stream,
                    peer,
                    key.clone(),
                    welcome.clone(),
                    Arc::clone(&connected),
                    delivery.clone(),
                    Arc::clone(&session),
                    triggers.clone(),
                ));
            }
            Some(_) = connections.join_next(), if !connections.is_empty() => {}
        }
    }
    connections.shutdown().await;
}

async fn connection(
    stream: TcpStream,
    peer: SocketAddr,
    key: PairingKey,
    welcome: DeviceWelcome,
    connected: Arc<AtomicBool>,
    delivery: DeliveryHandle,
    session: Arc<SessionState>,
    triggers: Option<TriggerSender>,
) {
    let _ = stream.set_nodelay(true);
    let claimed = Arc::clone(&connected);
    let welcomed = Arc::new(AtomicBool::new(false));
    let welcomed_here = Arc::clone(&welcomed);
    // `decide` runs only after the host has proven the pairing key.
    let accepted = transport::accept_with(stream, &key, move |_hello| {
        if claimed.swap(true, Ordering::SeqCst) {
            busy_refusal()
        } else {
            welcomed_here.store(true, Ordering::SeqCst);
            HandshakeReply::Welcome(welcome)
        }
    })
    .await;
    let (conn, hello) = match accepted {
        Ok(v) => v,
        Err(e) => {
            tracing::warn!(%peer, "connection refused: {e}");
            if welcomed.load(Ordering::SeqCst) {
                // We had given this peer the slot; the handshake failed after that.
                connected.store(false, Ordering::SeqCst);
            }
            return;
        }
    };
    // From here on this connection holds the one host slot.
    tracing::info!(%peer, host = %hello.host.host_name, "host connected");
    let (mut rx, mut tx) = conn.into_split();
    let (to_host, mut outgoing) = mpsc::channel::<delivery::Outgoing>(2);
    let (events_tx, from_host) = mpsc::channel::<HostEvent>(16);
    let (replies_tx, mut replies) = mpsc::channel::<Message>(8);
    if delivery
        .attach(HostLink { to_host, from_host })
        .await
        .is_err()
    {
        connected.store(false, Ordering::SeqCst);
        return;
    }
    let writer = tokio::spawn(async move {
        loop {
            tokio::select! {
                biased;
                reply = replies.recv() => {
                    let Some(m) = reply else { break };
                    if tx.send(&m).await.is_err() { break; }
                }
                out = outgoing.recv() => {
                    let Some(out) = out else { break };
                    match decode_messages(&out.body) {
                        Ok(messages) => {
                            for m in messages {
                                if tx.send(&m).await.is_err() {
                                    return;
                                }
                            }
                        }
                        Err(e) => tracing::error!(id = %out.id, "spooled acquisition does not decode: {e}"),
                    }
                }
            }
        }
        let _ = tx.shutdown().await;
    });
    loop {
        let message = match rx.recv().await {
            Ok(Some(m)) => m,
            Ok(None) => break,
            Err(e) => {
                tracing::warn!(%peer, "connection error: {e}");
                break;
            }
        };
        let reply = match message {
            Message::Ack(Ack { id }) => {
                let _ = events_tx
                    .send(HostEvent::Ack(EntryId {
                        session: id.session.0,
                        seq: id.seq,
                    }))
                    .await;
                None
            }
            Message::Ping(p) => Some(Message::Pong(Pong { nonce: p.nonce })),
            Message::SessionStart(s) => {
                *session
                    .current
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner) = s.session.0;
                Some(Message::SessionStarted(SessionStarted {
                    session: s.session,
                }))
            }
            Message::SessionEnd(s) => {
                let pending = delivery.pending().await.unwrap_or_default();
                let unacknowledged =
                    pending.iter().filter(|e| e.session == s.session.0).count() as u32;
                Some(Message::SessionEnded(SessionEnded {
                    session: s.session,
                    acquisitions: 0,
                    unacknowledged,
                }))
            }
            Message::CaptureTrigger(_) => match &triggers {
                Some(t) => {
                    t.fire(TriggerSource::Host);
                    None
                }
                None => Some(error(
                    ErrorCode::BAD_REQUEST,
                    "host triggers are disabled on this ring",
                )),
            },
            other => Some(error(
                ErrorCode::UNSUPPORTED_MESSAGE,
                &format!("{} is not handled by this ring", other.kind().name()),
            )),
        };
        if let Some(r) = reply {
            if replies_tx.send(r).await.is_err() {
                break;
            }
        }
    }
    drop(events_tx);
    writer.abort();
    connected.store(false, Ordering::SeqCst);
    tracing::info!(%peer, "host disconnected");
}

fn error(code: ErrorCode, message: &str) -> Message {
    Message::Error(ErrorMessage {
        code,
        message: message.to_owned(),
        in_reply_to: None,
    })
}
