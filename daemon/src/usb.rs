//! USB enumeration of the ring's D415s: serial numbers and link speed, a warning on a USB 2 link,
//! and a port reset for a camera that stopped delivering.
//!
//! [`UsbBus`] is a small object-safe trait so tests substitute the simulated bus; [`RusbBus`]
//! implements it over libusb through `rusb`, always with its own `rusb::Context` (the global
//! context panics on machines without usbfs; a private one returns an error instead).

use std::fmt;
use std::time::Duration;

use rusb::UsbContext as _;

/// Intel's USB vendor id.
pub const INTEL_VID: u16 = 0x8086;
/// The D415's USB product id.
pub const D415_PID: u16 = 0x0AD3;

/// Errors from the USB layer.
#[derive(Debug, thiserror::Error)]
pub enum UsbError {
    /// libusb could not start (no usbfs, no permission, no libusb).
    #[error(
        "cannot open the USB subsystem: {0} (is /dev/bus/usb mounted and readable? run as a user \
         in the plugdev group, or install the udev rules)"
    )]
    Init(String),
    /// Listing devices failed.
    #[error("cannot list USB devices: {0}")]
    List(String),
    /// No D415 with this serial is on the bus.
    #[error("no D415 with serial {serial} is on the USB bus")]
    NotFound {
        /// The serial asked for.
        serial: String,
    },
    /// Resetting a device failed.
    #[error("USB reset of camera {serial} failed: {reason}")]
    Reset {
        /// The camera's serial.
        serial: String,
        /// libusb's reason.
        reason: String,
    },
}

/// Negotiated USB link speed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LinkSpeed {
    /// USB 1 (low/full speed).
    Usb1,
    /// USB 2 high speed, 480 Mb/s: too slow for depth + colour at full rate.
    Usb2,
    /// USB 3 SuperSpeed, 5 Gb/s or more.
    Usb3,
    /// The OS does not know.
    Unknown,
}

impl LinkSpeed {
    /// Whether the link carries depth 1280x720 and colour 1080p at 30 fps (~1.4 Gb/s per camera).
    #[must_use]
    pub fn is_usb3(self) -> bool {
        self == Self::Usb3
    }
}

impl fmt::Display for LinkSpeed {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Usb1 => "USB 1",
            Self::Usb2 => "USB 2",
            Self::Usb3 => "USB 3",
            Self::Unknown => "unknown USB speed",
        })
    }
}

impl From<rusb::Speed> for LinkSpeed {
    fn from(s: rusb::Speed) -> Self {
        match s {
            rusb::Speed::Low | rusb::Speed::Full => Self::Usb1,
            rusb::Speed::High => Self::Usb2,
            rusb::Speed::Super | rusb::Speed::SuperPlus => Self::Usb3,
            _ => Self::Unknown,
        }
    }
}

/// One D415 on the bus.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct UsbCamera {
    /// Serial number from the string descriptor (empty if it could not be read).
    pub serial: String,
    /// Bus number.
    pub bus: u8,
    /// Device address on the bus.
    pub address: u8,
    /// Negotiated link speed.
    pub link: LinkSpeed,
}

/// A USB bus the daemon can enumerate and reset cameras on. Object-safe.
pub trait UsbBus: Send + Sync + fmt::Debug {
    /// The D415s (VID 0x8086, PID 0x0AD3) on the bus.
    ///
    /// # Errors
    /// [`UsbError`] when the bus cannot be read.
    fn cameras(&self) -> Result<Vec<UsbCamera>, UsbError>;
    /// Port-reset the camera with this serial (it re-enumerates).
    ///
    /// # Errors
    /// [`UsbError::NotFound`], [`UsbError::Reset`].
    fn reset(&self, serial: &str) -> Result<(), UsbError>;
}

/// Log a warning for every camera on a link slower than USB 3; returns the serials warned about.
pub fn warn_slow_links(cameras: &[UsbCamera]) -> Vec<String> {
    let mut slow = Vec::new();
    for c in cameras {
        if matches!(c.link, LinkSpeed::Usb1 | LinkSpeed::Usb2) {
            tracing::warn!(
                serial = %c.serial, bus = c.bus, address = c.address, link = %c.link,
                "camera is on a {} link: depth + colour at full rate need USB 3; use a USB 3 port \
                 and cable (blue) or expect dropped frames", c.link
            );
            slow.push(c.serial.clone());
        }
    }
    slow
}

/// The real bus through libusb, with a private context.
pub struct RusbBus {
    context: rusb::Context,
}

impl fmt::Debug for RusbBus {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("RusbBus").finish_non_exhaustive()
    }
}

impl RusbBus {
    /// Open libusb with a private context.
    ///
    /// # Errors
    /// [`UsbError::Init`] where libusb cannot start (for example without usbfs).
    pub fn new() -> Result<Self, UsbError> {
        let context = rusb::Context::new().map_err(|e| UsbError::Init(e.to_string()))?;
        Ok(Self { context })
    }

    fn d415s(&self) -> Result<Vec<rusb::Device<rusb::Context>>, UsbError> {
        let list = self
            .context
            .devices()
            .map_err(|e| UsbError::List(e.to_string()))?;
        Ok(list
            .iter()
            .filter(|d| {
                d.device_descriptor()
                    .is_ok_and(|dd| dd.vendor_id() == INTEL_VID && dd.product_id() == D415_PID)
            })
            .collect())
    }
}

fn read_serial(device: &rusb::Device<rusb::Context>) -> Option<String> {
    let desc = device.device_descriptor().ok()?;
    let handle = device.open().ok()?;
    let timeout = Duration::from_millis(200);
    let lang = *handle.read_languages(timeout).ok()?.first()?;
    handle.read_serial_number_string(lang, &desc, timeout).ok()
}

impl UsbBus for RusbBus {
    fn cameras(&self) -> Result<Vec<UsbCamera>, UsbError> {
        Ok(self
            .d415s()?
            .into_iter()
            .map(|d| UsbCamera {
                serial: read_serial(&d).unwrap_or_default(),
                bus: d.bus_number(),
                address: d.address(),
                link: d.speed().into(),
            })
            .collect())
    }

    fn reset(&self, serial: &str) -> Result<(), UsbError> {
        for d in self.d415s()? {
            if read_serial(&d).as_deref() == Some(serial) {
                let handle = d.open().map_err(|e| UsbError::Reset {
                    serial: serial.to_owned(),
                    reason: e.to_string(),
                })?;
                return handle.reset().map_err(|e| UsbError::Reset {
                    serial: serial.to_owned(),
                    reason: e.to_string(),
                });
            }
        }
        Err(UsbError::NotFound {
            serial: serial.to_owned(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// On a machine without usbfs (CI, containers) enumeration must give an empty list or a clear
    /// error, never a panic. On a machine with a ring attached it lists the D415s.
    #[test]
    fn enumeration_without_usbfs_does_not_panic() {
        let outcome = std::panic::catch_unwind(|| match RusbBus::new() {
            Ok(bus) => match bus.cameras() {
                Ok(list) => Ok(list.len()),
                Err(e) => Err(e.to_string()),
            },
            Err(e) => Err(e.to_string()),
        });
        let result = outcome.expect("USB enumeration must not panic");
        if let Err(message) = result {
            assert!(message.contains("USB"), "error should name USB: {message}");
        }
        // Resetting an unknown serial is a clear error, not a panic.
        if let Ok(bus) = RusbBus::new() {
            let err = bus.reset("no-such-serial").expect_err("no such camera");
            assert!(err.to_string().contains("no-such-serial"));
        }
    }

    #[test]
    fn slow_links_are_reported() {
        let cams = vec![
            UsbCamera {
                serial: "A".into(),
                bus: 1,
                address: 2,
                link: LinkSpeed::Usb3,
            },
            UsbCamera {
                serial: "B".into(),
                bus: 1,
                address: 3,
                link: LinkSpeed::Usb2,
            },
        ];
        assert_eq!(warn_slow_links(&cams), vec!["B".to_owned()]);
        assert_eq!(LinkSpeed::from(rusb::Speed::High), LinkSpeed::Usb2);
        assert_eq!(LinkSpeed::from(rusb::Speed::SuperPlus), LinkSpeed::Usb3);
    }
}
