//! Capture triggers: the ring's button on a GPIO line (Linux GPIO character device), a capture
//! request from the host, or a key on stdin for bench use. Every source pushes [`TriggerEvent`]s
//! into one bounded channel; a press that arrives while the queue is full (a capture still
//! running) is dropped with a log line rather than queued without bound.

use std::sync::Arc;
use std::sync::atomic::{AtomicU8, Ordering};
use std::time::{Duration, Instant};

use limbrig_protocol::status::ButtonState;

use tokio::io::{AsyncBufRead, AsyncBufReadExt as _};
use tokio::sync::mpsc;

/// Where a trigger came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TriggerSource {
    /// The capture button on the ring.
    Button,
    /// A capture request from the connected host.
    Host,
    /// A key on the daemon's standard input (bench use).
    Stdin,
    /// A scripted operator (the in-process demo and tests).
    Script,
}

impl std::fmt::Display for TriggerSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Button => "button",
            Self::Host => "host",
            Self::Stdin => "stdin",
            Self::Script => "script",
        })
    }
}

/// One request to capture a frameset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TriggerEvent {
    /// Who asked.
    pub source: TriggerSource,
    /// When the request was seen (the start of capture-to-sent latency).
    pub at: Instant,
}

/// Errors from trigger sources.
#[derive(Debug, thiserror::Error)]
pub enum TriggerError {
    /// The GPIO chip or line could not be opened.
    #[error(
        "cannot watch the capture button on {chip} line {line}: {reason} (check `gpio.chip` and \
         `gpio.line` in the config, and that the daemon may open the chip)"
    )]
    Gpio {
        /// Chip device path.
        chip: String,
        /// Line offset.
        line: u32,
        /// The kernel's reason.
        reason: String,
    },
}

/// The sending side handed to every trigger source: bounded, never blocks a source.
#[derive(Debug, Clone)]
pub struct TriggerSender {
    tx: mpsc::Sender<TriggerEvent>,
}

/// Outcome of offering a trigger.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Offer {
    /// Queued.
    Queued,
    /// Dropped: a capture is already pending.
    Busy,
    /// Dropped: the daemon is shutting down.
    Closed,
}

impl TriggerSender {
    /// Offer a trigger from `source`, stamped now.
    pub fn fire(&self, source: TriggerSource) -> Offer {
        self.offer(TriggerEvent {
            source,
            at: Instant::now(),
        })
    }

    /// Offer a trigger event.
    pub fn offer(&self, event: TriggerEvent) -> Offer {
        match self.tx.try_send(event) {
            Ok(()) => Offer::Queued,
            Err(mpsc::error::TrySendError::Full(_)) => {
                tracing::info!(source = %event.source, "trigger ignored: a capture is still pending");
                Offer::Busy
            }
            Err(mpsc::error::TrySendError::Closed(_)) => Offer::Closed,
        }
    }

    /// Whether the receiving side has gone (the daemon is stopping).
    #[must_use]
    pub fn is_closed(&self) -> bool {
        self.tx.is_closed()
    }
}

/// A bounded trigger channel. `depth` presses may wait while a capture runs (1 or 2 is right: an
/// operator pressing five times during one capture does not want five more).
#[must_use]
pub fn channel(depth: usize) -> (TriggerSender, mpsc::Receiver<TriggerEvent>) {
    let (tx, rx) = mpsc::channel(depth.max(1));
    (TriggerSender { tx }, rx)
}

/// Read lines from `reader` (the daemon's stdin) and fire a trigger for each Enter; ends at end
/// of input or when the channel closes.
pub async fn run_key_reader<R: AsyncBufRead + Unpin>(reader: R, triggers: TriggerSender) {
    let mut lines = reader.lines();
    loop {
        match lines.next_line().await {
            Ok(Some(_)) => {
                if triggers.fire(TriggerSource::Stdin) == Offer::Closed {
                    break;
                }
            }
            Ok(None) => break,
            Err(e) => {
                tracing::warn!("stdin trigger stopped: {e}");
                break;
            }
        }
    }
}

/// Fire a trigger for each Enter on the process's stdin, from a thread of its own (stdin reads
/// block); ends at end of input or when the channel closes.
///
/// # Errors
/// The OS error when the thread cannot start.
pub fn spawn_stdin_reader(triggers: TriggerSender) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("stdin-trigger".into())
        .spawn(move || {
            for line in std::io::stdin().lines() {
                if line.is_err() || triggers.fire(TriggerSource::Stdin) == Offer::Closed {
                    break;
                }
            }
        })
}

/// The capture button's state as its watcher last saw it, shared with the status report:
/// unknown until a watcher reads the line (no GPIO button configured, the simulated ring).
#[derive(Debug, Clone, Default)]
pub struct ButtonWatch(Arc<AtomicU8>);

// 0 (the default) is unknown.
const BUTTON_RELEASED: u8 = 1;
const BUTTON_PRESSED: u8 = 2;

impl ButtonWatch {
    /// Record the line's logical level (true = held down).
    pub fn set(&self, pressed: bool) {
        self.0.store(
            if pressed {
                BUTTON_PRESSED
            } else {
                BUTTON_RELEASED
            },
            Ordering::Relaxed,
        );
    }

    /// The state for the status report.
    #[must_use]
    pub fn state(&self) -> ButtonState {
        match self.0.load(Ordering::Relaxed) {
            BUTTON_PRESSED => ButtonState::Pressed,
            BUTTON_RELEASED => ButtonState::Released,
            _ => ButtonState::Unknown,
        }
    }
}

/// The button's edges to presses: every edge updates the state, a press edge fires unless it
/// comes within the debounce time of the last press that fired (contact bounce).
#[derive(Debug)]
pub struct ButtonEdges {
    debounce: Duration,
    last_press: Option<Instant>,
    watch: ButtonWatch,
}

impl ButtonEdges {
    /// Edges debounced by `debounce`, reported to `watch`.
    #[must_use]
    pub fn new(debounce: Duration, watch: ButtonWatch) -> Self {
        Self {
            debounce,
            last_press: None,
            watch,
        }
    }

    /// One edge at `at`: `pressed` is the new logical level. Returns whether to fire a capture.
    pub fn edge(&mut self, pressed: bool, at: Instant) -> bool {
        self.watch.set(pressed);
        if !pressed {
            return false;
        }
        if self
            .last_press
            .is_some_and(|t| at.saturating_duration_since(t) < self.debounce)
        {
            return false;
        }
        self.last_press = Some(at);
        true
    }
}

/// Settings of the GPIO capture button.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GpioButtonConfig {
    /// GPIO character device, e.g. `/dev/gpiochip0`.
    pub chip: String,
    /// Line offset on the chip.
    pub line: u32,
    /// The button pulls the line low when pressed (the usual wiring with a pull-up).
    #[serde(default = "default_true")]
    pub active_low: bool,
    /// Presses closer together than this are contact bounce, milliseconds.
    #[serde(default = "default_debounce_ms")]
    pub debounce_ms: u64,
}

fn default_true() -> bool {
    true
}

fn default_debounce_ms() -> u64 {
    50
}

/// Watch the button on a GPIO line in a thread of its own; each press (debounced) fires a trigger,
/// and every edge updates `watch` (the level is read once at the start). The thread ends when the
/// trigger channel closes (checked at the next edge).
///
/// # Errors
/// [`TriggerError::Gpio`] when the chip or line cannot be opened.
pub fn spawn_gpio_button(
    config: &GpioButtonConfig,
    triggers: TriggerSender,
    watch: ButtonWatch,
) -> Result<std::thread::JoinHandle<()>, TriggerError> {
    use gpio_cdev::{Chip, EventRequestFlags, EventType, LineRequestFlags};
    let err = |reason: String| TriggerError::Gpio {
        chip: config.chip.clone(),
        line: config.line,
        reason,
    };
    let mut chip = Chip::new(&config.chip).map_err(|e| err(e.to_string()))?;
    let line = chip.get_line(config.line).map_err(|e| err(e.to_string()))?;
    let mut flags = LineRequestFlags::INPUT;
    if config.active_low {
        flags |= LineRequestFlags::ACTIVE_LOW;
    }
    // With ACTIVE_LOW the kernel reports the press as a rising edge of the logical value.
    let events = line
        .events(flags, EventRequestFlags::BOTH_EDGES, "limbrigd-button")
        .map_err(|e| err(e.to_string()))?;
    let level = events.get_value().map_err(|e| err(e.to_string()))?;
    watch.set(level != 0);
    let mut edges = ButtonEdges::new(Duration::from_millis(config.debounce_ms), watch);
    let chip_name = config.chip.clone();
    let offset = config.line;
    std::thread::Builder::new()
        .name("gpio-button".into())
        .spawn(move || {
            for event in events {
                if triggers.is_closed() {
                    break;
                }
                match event {
                    Ok(e) => {
                        let pressed = e.event_type() == EventType::RisingEdge;
                        if edges.edge(pressed, Instant::now())
                            && triggers.fire(TriggerSource::Button) == Offer::Closed
                        {
                            break;
                        }
                    }
                    Err(e) => {
                        tracing::error!(chip = %chip_name, line = offset, "button watch failed: {e}");
                        break;
                    }
                }
            }
        })
        .map_err(|e| err(format!("cannot start the watcher thread: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn keys_fire_bounded_triggers() {
        let (tx, mut rx) = channel(2);
        let input: &[u8] = b"\n\n\n\n";
        run_key_reader(input, tx.clone()).await;
        // Four presses, room for two: two queued, the rest dropped as busy.
        let a = rx.recv().await.expect("first");
        let b = rx.recv().await.expect("second");
        assert_eq!(a.source, TriggerSource::Stdin);
        assert!(b.at >= a.at);
        assert!(rx.try_recv().is_err());
        assert_eq!(tx.fire(TriggerSource::Host), Offer::Queued);
        drop(rx);
        assert_eq!(tx.fire(TriggerSource::Host), Offer::Closed);
    }

    #[test]
    fn edges_give_the_state_and_debounced_presses() {
        let watch = ButtonWatch::default();
        assert_eq!(watch.state(), ButtonState::Unknown);
        let mut edges = ButtonEdges::new(Duration::from_millis(50), watch.clone());
        let t0 = Instant::now();
        let ms = |m| t0 + Duration::from_millis(m);
        assert!(edges.edge(true, ms(0)), "a press fires");
        assert_eq!(watch.state(), ButtonState::Pressed);
        assert!(!edges.edge(false, ms(5)));
        assert_eq!(watch.state(), ButtonState::Released);
        assert!(!edges.edge(true, ms(10)), "bounce 10 ms after the press");
        assert_eq!(
            watch.state(),
            ButtonState::Pressed,
            "the level still follows the line"
        );
        assert!(!edges.edge(false, ms(300)));
        assert!(
            edges.edge(true, ms(400)),
            "a second press after the debounce time"
        );
        assert!(!edges.edge(false, ms(420)));
        assert_eq!(watch.state(), ButtonState::Released);
    }

    #[test]
    fn missing_gpio_chip_is_a_clear_error() {
        let (tx, _rx) = channel(1);
        let cfg = GpioButtonConfig {
            chip: "/dev/gpiochip-does-not-exist".into(),
            line: 17,
            active_low: true,
            debounce_ms: 50,
        };
        let watch = ButtonWatch::default();
        let e = spawn_gpio_button(&cfg, tx, watch.clone()).expect_err("no such chip");
        assert_eq!(watch.state(), ButtonState::Unknown, "nothing was read");
        let msg = e.to_string();
        assert!(
            msg.contains("/dev/gpiochip-does-not-exist") && msg.contains("line 17"),
            "{msg}"
        );
    }
}
