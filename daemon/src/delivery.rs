//! Delivery: every processed acquisition goes to the spool first, then to the connected host;
//! it leaves the spool only when the host acknowledges it. On each new connection everything
//! still in the spool is sent again, oldest first, once per connection; the host stores by
//! acquisition id and acknowledges duplicates without storing them twice, so after any number of
//! drops and reconnects every acquisition is stored exactly once.
//!
//! The delivery task is transport-agnostic: a connection is a [`HostLink`], a pair of bounded
//! channels that the server's connection task (which owns the encrypted socket) drains and feeds.
//! Tests drive it with in-memory links. All queues are bounded: a slow host makes `to_host.send`
//! wait, which fills the producer queue, which makes the capture loop refuse triggers as busy.

use std::future::Future;
use std::sync::Arc;

use tokio::sync::{mpsc, oneshot};

use crate::spool::{EntryId, Spool, SpoolError};

/// One encoded acquisition on its way to the host.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Outgoing {
    /// Its id.
    pub id: EntryId,
    /// The encoded protocol message.
    pub body: Arc<Vec<u8>>,
}

/// What the connection task reports from the host.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HostEvent {
    /// The host stored this acquisition.
    Ack(EntryId),
}

/// One host connection as the delivery task sees it. Dropping `from_host`'s sender (the
/// connection task ending) closes the link.
#[derive(Debug)]
pub struct HostLink {
    /// Acquisitions to send.
    pub to_host: mpsc::Sender<Outgoing>,
    /// Acknowledgements from the host.
    pub from_host: mpsc::Receiver<HostEvent>,
}

/// A processed acquisition handed to delivery, with a reply once it is durably spooled.
#[derive(Debug)]
pub struct Produced {
    /// Its id (allocated with [`DeliveryHandle::allocate`]).
    pub id: EntryId,
    /// The encoded message.
    pub body: Vec<u8>,
    /// Told when the acquisition is on disk (or why not).
    pub spooled: Option<oneshot::Sender<Result<(), Refusal>>>,
}

/// Counters for tests and status.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DeliveryStats {
    /// Acquisitions spooled.
    pub spooled: u64,
    /// Sends (including resends).
    pub sent: u64,
    /// Acknowledgements that removed an entry.
    pub acknowledged: u64,
    /// Connections seen.
    pub connections: u64,
}

/// Why the spool did not take an acquisition (or could not number one).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refusal {
    /// The spool's error, as text.
    pub message: String,
    /// Whether the spool's filesystem is full ([`SpoolError::is_storage_full`]).
    pub storage_full: bool,
}

impl From<SpoolError> for Refusal {
    fn from(e: SpoolError) -> Self {
        Self {
            storage_full: e.is_storage_full(),
            message: e.to_string(),
        }
    }
}

/// Requests other tasks may make of the delivery task.
#[derive(Debug)]
enum Request {
    Allocate(u128, oneshot::Sender<Result<EntryId, Refusal>>),
    Pending(oneshot::Sender<Vec<EntryId>>),
    Backlog(oneshot::Sender<Backlog>),
    Stats(oneshot::Sender<DeliveryStats>),
}

/// What waits in the spool for the host's acknowledgement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Backlog {
    /// Acquisitions.
    pub entries: usize,
    /// Bytes their files take on disk.
    pub disk_bytes: u64,
}

/// A handle to the running delivery task.
#[derive(Debug, Clone)]
pub struct DeliveryHandle {
    produced: mpsc::Sender<Produced>,
    links: mpsc::Sender<HostLink>,
    requests: mpsc::Sender<Request>,
}

/// Errors talking to the delivery task.
#[derive(Debug, thiserror::Error)]
pub enum DeliveryError {
    /// The delivery task has stopped (shutdown).
    #[error("the delivery task has stopped (the daemon is shutting down)")]
    Stopped,
    /// The spool refused the acquisition (or its id): a full disk, a failing one.
    #[error("{}", spool_message(.0))]
    Spool(Refusal),
}

fn spool_message(r: &Refusal) -> String {
    if r.storage_full {
        format!(
            "the ring's storage is full, the acquisition was not kept: {} (let the host take the \
             waiting acquisitions, or free space on the spool's filesystem)",
            r.message
        )
    } else {
        format!("spooling failed: {}", r.message)
    }
}

impl DeliveryHandle {
    /// Reserve the next acquisition id of a session.
    ///
    /// # Errors
    /// [`DeliveryError`].
    pub async fn allocate(&self, session: u128) -> Result<EntryId, DeliveryError> {
        let (tx, rx) = oneshot::channel();
        self.requests
            .send(Request::Allocate(session, tx))
            .await
            .map_err(|_| DeliveryError::Stopped)?;
        rx.await
            .map_err(|_| DeliveryError::Stopped)?
            .map_err(DeliveryError::Spool)
    }

    /// Hand over an acquisition and wait until it is durably spooled. Waits (backpressure) while
    /// the delivery queue is full.
    ///
    /// # Errors
    /// [`DeliveryError`].
    pub async fn submit(&self, id: EntryId, body: Vec<u8>) -> Result<(), DeliveryError> {
        let (tx, rx) = oneshot::channel();
        self.produced
            .send(Produced {
                id,
                body,
                spooled: Some(tx),
            })
            .await
            .map_err(|_| DeliveryError::Stopped)?;
        rx.await
            .map_err(|_| DeliveryError::Stopped)?
            .map_err(DeliveryError::Spool)
    }

    /// Attach a new host connection (replacing any previous one).
    ///
    /// # Errors
    /// [`DeliveryError::Stopped`].
    pub async fn attach(&self, link: HostLink) -> Result<(), DeliveryError> {
        self.links
            .send(link)
            .await
            .map_err(|_| DeliveryError::Stopped)
    }

    /// The ids waiting for acknowledgement.
    ///
    /// # Errors
    /// [`DeliveryError::Stopped`].
    pub async fn pending(&self) -> Result<Vec<EntryId>, DeliveryError> {
        let (tx, rx) = oneshot::channel();
        self.requests
            .send(Request::Pending(tx))
            .await
            .map_err(|_| DeliveryError::Stopped)?;
        rx.await.map_err(|_| DeliveryError::Stopped)
    }

    /// The spool's backlog: acquisitions and their bytes on disk.
    ///
    /// # Errors
    /// [`DeliveryError::Stopped`].
    pub async fn backlog(&self) -> Result<Backlog, DeliveryError> {
        let (tx, rx) = oneshot::channel();
        self.requests
            .send(Request::Backlog(tx))
            .await
            .map_err(|_| DeliveryError::Stopped)?;
        rx.await.map_err(|_| DeliveryError::Stopped)
    }

    /// Counters.
    ///
    /// # Errors
    /// [`DeliveryError::Stopped`].
    pub async fn stats(&self) -> Result<DeliveryStats, DeliveryError> {
        let (tx, rx) = oneshot::channel();
        self.requests
            .send(Request::Stats(tx))
            .await
            .map_err(|_| DeliveryError::Stopped)?;
        rx.await.map_err(|_| DeliveryError::Stopped)
    }
}

/// Start the delivery task over an opened spool. `queue` bounds the acquisitions waiting to be
/// spooled. The task ends when `shutdown` resolves (after finishing the step in progress: a
/// spool write is never cut short) or when every handle is dropped.
pub fn spawn(
    spool: Spool,
    queue: usize,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> (DeliveryHandle, tokio::task::JoinHandle<Spool>) {
    let (produced_tx, produced) = mpsc::channel(queue.max(1));
    let (links_tx, links) = mpsc::channel(1);
    let (requests_tx, requests) = mpsc::channel(8);
    let task = tokio::spawn(run(spool, produced, links, requests, shutdown));
    (
        DeliveryHandle {
            produced: produced_tx,
            links: links_tx,
            requests: requests_tx,
        },
        task,
    )
}

struct State {
    spool: Spool,
    link: Option<HostLink>,
    stats: DeliveryStats,
}

impl State {
    /// Send one spooled entry on the current link; drops the link if the host has gone.
    async fn send(&mut self, id: EntryId) {
        let Some(link) = &self.link else {
            return;
        };
        let body = match self.spool.get(id) {
            Ok(b) => Arc::new(b),
            Err(e) => {
                tracing::error!(%id, "cannot read a spooled acquisition: {e}");
                return;
            }
        };
        if link.to_host.send(Outgoing { id, body }).await.is_err() {
            tracing::info!("host connection closed; {}", self.spooled_line());
            self.link = None;
        } else {
            self.stats.sent += 1;
        }
    }

    /// What waits in the spool, as the end of a log line.
    fn spooled_line(&self) -> String {
        match self.spool.len() {
            0 => "every acquisition was acknowledged; the spool is empty".to_owned(),
            1 => "1 unacknowledged acquisition stays spooled until the host is back".to_owned(),
            n => format!("{n} unacknowledged acquisitions stay spooled until the host is back"),
        }
    }

    fn ack(&mut self, id: EntryId) {
        match self.spool.remove(id) {
            Ok(true) => self.stats.acknowledged += 1,
            Ok(false) => tracing::debug!(%id, "duplicate acknowledgement"),
            Err(e) => tracing::error!(%id, "cannot remove an acknowledged acquisition: {e}"),
        }
    }
}

async fn run(
    spool: Spool,
    mut produced: mpsc::Receiver<Produced>,
    mut links: mpsc::Receiver<HostLink>,
    mut requests: mpsc::Receiver<Request>,
    shutdown: impl Future<Output = ()>,
) -> Spool {
    let mut state = State {
        spool,
        link: None,
        stats: DeliveryStats::default(),
    };
    tokio::pin!(shutdown);
    loop {
        let has_link = state.link.is_some();
        tokio::select! {
            biased;
            () = &mut shutdown => break,
            link = links.recv() => {
                let Some(link) = link else { break };
                state.link = Some(link);
                state.stats.connections += 1;
                let pending = state.spool.pending();
                if !pending.is_empty() {
                    tracing::info!(count = pending.len(), "sending spooled acquisitions to the host");
                }
                for id in pending {
                    state.send(id).await;
                }
            }
            event = async {
                match state.link.as_mut() {
                    Some(l) => l.from_host.recv().await,
                    None => None,
                }
            }, if has_link => {
                match event {
                    Some(HostEvent::Ack(id)) => state.ack(id),
                    None => {
                        tracing::info!("host disconnected; {}", state.spooled_line());
                        state.link = None;
                    }
                }
            }
            request = requests.recv() => match request {
                Some(Request::Allocate(session, reply)) => {
                    let _ = reply.send(state.spool.allocate(session).map_err(Refusal::from));
                }
                Some(Request::Pending(reply)) => {
                    let _ = reply.send(state.spool.pending());
                }
                Some(Request::Backlog(reply)) => {
                    let _ = reply.send(Backlog {
                        entries: state.spool.len(),
                        disk_bytes: state.spool.disk_bytes(),
                    });
                }
                Some(Request::Stats(reply)) => {
                    let _ = reply.send(state.stats);
                }
                None => {}
            },
            item = produced.recv() => {
                let Some(item) = item else { break };
                let result = state.spool.put(item.id, &item.body).map(|_| ());
                let ok = result.is_ok();
                if let Some(reply) = item.spooled {
                    let _ = reply.send(result.map_err(Refusal::from));
                }
                if ok {
                    state.stats.spooled += 1;
                    state.send(item.id).await;
                }
            }
        }
    }
    state.spool
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u128 = 42;

    fn link(depth: usize) -> (HostLink, mpsc::Receiver<Outgoing>, mpsc::Sender<HostEvent>) {
        let (to_host, rx) = mpsc::channel(depth);
        let (tx, from_host) = mpsc::channel(depth);
        (HostLink { to_host, from_host }, rx, tx)
    }

    #[tokio::test]
    async fn spooled_before_sent_removed_on_ack() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (stop_tx, stop_rx) = oneshot::channel::<()>();
        let (h, task) = spawn(Spool::open(dir.path()).expect("spool"), 2, async {
            let _ = stop_rx.await;
        });
        let (l, mut rx, acks) = link(4);
        h.attach(l).await.expect("attach");
        let id = h.allocate(S).await.expect("id");
        h.submit(id, b"acq one".to_vec()).await.expect("submit");
        // On disk before the host has even read it.
        assert_eq!(h.pending().await.expect("pending"), vec![id]);
        let got = rx.recv().await.expect("sent");
        assert_eq!((got.id, got.body.as_slice()), (id, &b"acq one"[..]));
        acks.send(HostEvent::Ack(id)).await.expect("ack");
        // The ack is processed before the next request (biased select, same task).
        tokio::task::yield_now().await;
        let mut tries = 0;
        while !h.pending().await.expect("pending").is_empty() && tries < 100 {
            tokio::task::yield_now().await;
            tries += 1;
        }
        assert!(h.pending().await.expect("pending").is_empty());
        let _ = stop_tx.send(());
        let spool = task.await.expect("join");
        assert!(spool.is_empty());
    }

    #[tokio::test]
    async fn backlog_is_what_the_spool_files_take_on_disk() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (h, _task) = spawn(
            Spool::open(dir.path()).expect("spool"),
            4,
            std::future::pending(),
        );
        assert_eq!(h.backlog().await.expect("backlog"), Backlog::default());
        for size in [1_000usize, 25_000] {
            let id = h.allocate(S).await.expect("id");
            h.submit(id, vec![7; size]).await.expect("submit");
        }
        let on_disk: u64 = std::fs::read_dir(dir.path())
            .expect("list")
            .filter_map(Result::ok)
            .filter(|e| e.file_name().to_string_lossy().starts_with("acq-"))
            .map(|e| e.metadata().expect("metadata").len())
            .sum();
        let b = h.backlog().await.expect("backlog");
        assert_eq!(b.entries, 2);
        assert_eq!(b.disk_bytes, on_disk, "the acquisition files' sizes");
        assert!(b.disk_bytes > 26_000);
    }

    #[tokio::test]
    async fn host_drop_and_reconnect_loses_nothing_and_sends_each_once_per_link() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (h, _task) = spawn(
            Spool::open(dir.path()).expect("spool"),
            4,
            std::future::pending(),
        );
        let (l1, mut rx1, acks1) = link(8);
        h.attach(l1).await.expect("attach");
        let mut ids = Vec::new();
        for i in 0..4u8 {
            let id = h.allocate(S).await.expect("id");
            h.submit(id, vec![i; 100]).await.expect("submit");
            ids.push(id);
        }
        // The host stores and acks the first two, receives the third but drops before acking.
        let mut host_store = std::collections::BTreeMap::new();
        for _ in 0..3 {
            let o = rx1.recv().await.expect("sent");
            host_store.insert(o.id, o.body.clone());
            if host_store.len() <= 2 {
                acks1.send(HostEvent::Ack(o.id)).await.expect("ack");
            }
        }
        drop(rx1);
        drop(acks1);
        // Captured while disconnected.
        let id5 = h.allocate(S).await.expect("id");
        h.submit(id5, vec![5; 100])
            .await
            .expect("submit while offline");
        ids.push(id5);
        let mut pending = h.pending().await.expect("pending");
        for _ in 0..100 {
            if pending.len() == 3 {
                break;
            }
            tokio::task::yield_now().await;
            pending = h.pending().await.expect("pending");
        }
        assert_eq!(pending, ids[2..].to_vec(), "unacknowledged stay spooled");
        // Reconnect: exactly the three unacknowledged, oldest first, once each.
        let (l2, mut rx2, acks2) = link(8);
        h.attach(l2).await.expect("attach");
        let mut resent = Vec::new();
        for _ in 0..3 {
            let o = rx2.recv().await.expect("resent");
            resent.push(o.id);
            host_store.entry(o.id).or_insert(o.body.clone());
            acks2.send(HostEvent::Ack(o.id)).await.expect("ack");
        }
        assert_eq!(resent, ids[2..].to_vec());
        assert!(rx2.try_recv().is_err(), "nothing sent twice on one link");
        assert_eq!(host_store.len(), 5, "every acquisition stored once");
        for _ in 0..100 {
            if h.pending().await.expect("pending").is_empty() {
                break;
            }
            tokio::task::yield_now().await;
        }
        assert!(h.pending().await.expect("pending").is_empty());
        let stats = h.stats().await.expect("stats");
        assert_eq!(
            (stats.spooled, stats.acknowledged, stats.connections),
            (5, 5, 2)
        );
    }

    #[test]
    fn the_disconnect_line_says_what_is_left() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut state = State {
            spool: Spool::open(dir.path()).expect("spool"),
            link: None,
            stats: DeliveryStats::default(),
        };
        assert!(
            state
                .spooled_line()
                .contains("every acquisition was acknowledged")
        );
        for _ in 0..2 {
            let id = state.spool.allocate(S).expect("id");
            state.spool.put(id, b"x").expect("put");
        }
        assert!(
            state.spooled_line().starts_with("2 unacknowledged"),
            "{}",
            state.spooled_line()
        );
    }

    #[tokio::test]
    async fn restart_resends_what_was_spooled() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (stop_tx, stop_rx) = oneshot::channel::<()>();
        let (h, task) = spawn(Spool::open(dir.path()).expect("spool"), 2, async {
            let _ = stop_rx.await;
        });
        let id = h.allocate(S).await.expect("id");
        h.submit(id, b"before the restart".to_vec())
            .await
            .expect("submit");
        let _ = stop_tx.send(());
        drop(task.await.expect("join"));
        // A new daemon on the same spool: the host gets it on connect.
        let (h, _task) = spawn(
            Spool::open(dir.path()).expect("spool"),
            2,
            std::future::pending(),
        );
        let (l, mut rx, _acks) = link(2);
        h.attach(l).await.expect("attach");
        let o = rx.recv().await.expect("resent after restart");
        assert_eq!(o.id, id);
        assert_eq!(o.body.as_slice(), b"before the restart");
        let next = h.allocate(S).await.expect("id");
        assert_eq!(next.seq, id.seq + 1);
    }
}
