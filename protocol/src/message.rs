//! Every message type with its stable 16-bit type code, and encoding to / decoding from frames.
//!
//! The body of a frame is the postcard encoding of the message struct (not of the [`Message`]
//! enum: the type code lives in the frame header, so an unknown type is a typed error that leaves
//! the stream usable). Decoding is strict: trailing bytes in a body are an error.

use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::acquisition::Acquisition;
use crate::bytes_flavor::AppendVec;
use crate::calibration::{
    CalibrationCheck, CalibrationCheckResult, CalibrationData, CalibrationGet,
    CalibrationPlacement, CalibrationPrompt, CalibrationResult, CalibrationRun, CalibrationSet,
};
use crate::capture::{ButtonPressed, CaptureTrigger};
use crate::control::{Ack, ErrorMessage, Ping, Pong};
use crate::frame::{Frame, FrameDecoder, FrameError, HEADER_LEN, seal_frame};
use crate::session::{
    ListUnacknowledged, Resend, SessionEnd, SessionEnded, SessionStart, SessionStarted,
    UnacknowledgedList,
};
use crate::status::{Status, StatusRequest};
use crate::version::PROTOCOL_VERSION;

/// Errors turning messages into frame bodies and back.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MessageError {
    /// The frame carries a type code this version does not know. The frame itself was intact, so
    /// the stream can go on; answer with `ErrorCode::UNSUPPORTED_MESSAGE`.
    #[error(
        "message type {code:#06x} is not known to protocol {PROTOCOL_VERSION}: the peer runs a \
         newer minor version; update this side to use that message"
    )]
    UnknownMessageType {
        /// The type code.
        code: u16,
    },
    /// The body does not decode as the message its type code names.
    #[error("malformed {kind} body: the peer's encoder is broken or the versions differ")]
    Malformed {
        /// Message type name.
        kind: &'static str,
        /// What postcard reported.
        #[source]
        source: postcard::Error,
    },
    /// The body decoded but bytes were left over.
    #[error("{kind} body has {extra} bytes after the message; the peer's encoder is broken")]
    TrailingBytes {
        /// Message type name.
        kind: &'static str,
        /// Bytes left.
        extra: usize,
    },
    /// The body decoded but is inconsistent.
    #[error("invalid {kind}: {reason}")]
    Invalid {
        /// Message type name.
        kind: &'static str,
        /// What is inconsistent.
        reason: String,
    },
    /// The message could not be encoded.
    #[error("cannot encode {kind}")]
    Encode {
        /// Message type name.
        kind: &'static str,
        /// What postcard reported.
        #[source]
        source: postcard::Error,
    },
    /// The encoded message is larger than a frame may be.
    #[error("cannot send {kind}")]
    TooLarge {
        /// Message type name.
        kind: &'static str,
        /// The frame error.
        #[source]
        source: FrameError,
    },
}

fn decode_body<T: DeserializeOwned>(kind: &'static str, body: &[u8]) -> Result<T, MessageError> {
    let (value, rest) = postcard::take_from_bytes::<T>(body)
        .map_err(|source| MessageError::Malformed { kind, source })?;
    if !rest.is_empty() {
        return Err(MessageError::TrailingBytes {
            kind,
            extra: rest.len(),
        });
    }
    Ok(value)
}

fn encode_body<T: Serialize>(
    kind: &'static str,
    value: &T,
    out: Vec<u8>,
) -> Result<Vec<u8>, MessageError> {
    postcard::serialize_with_flavor(value, AppendVec(out))
        .map_err(|source| MessageError::Encode { kind, source })
}

macro_rules! messages {
    ($( $(#[$doc:meta])* $name:ident($ty:ty) = $code:literal, )*) => {
        /// Every message, by type.
        // An `Acquisition` is ~600 bytes on the stack (its cloud and camera list are on the heap);
        // messages are built once and passed by reference, so boxing it would buy nothing.
        #[allow(clippy::large_enum_variant)]
        #[derive(Debug, Clone, PartialEq)]
        pub enum Message {
            $( $(#[$doc])* $name($ty), )*
        }

        /// The type of a message, with its stable code.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum MessageKind {
            $( $(#[$doc])* $name, )*
        }

        impl MessageKind {
            /// Every message type, in code order.
            pub const ALL: &'static [MessageKind] = &[ $( MessageKind::$name, )* ];

            /// The stable 16-bit type code.
            #[must_use]
            pub fn code(self) -> u16 {
                match self { $( MessageKind::$name => $code, )* }
            }

            /// The type for a code, if this version knows it.
            #[must_use]
            pub fn from_code(code: u16) -> Option<Self> {
                match code { $( $code => Some(MessageKind::$name), )* _ => None }
            }

            /// The type's name.
            #[must_use]
            pub fn name(self) -> &'static str {
                match self { $( MessageKind::$name => stringify!($name), )* }
            }
        }

        impl Message {
            /// This message's type.
            #[must_use]
            pub fn kind(&self) -> MessageKind {
                match self { $( Message::$name(_) => MessageKind::$name, )* }
            }

            fn encode_body_into(&self, out: Vec<u8>) -> Result<Vec<u8>, MessageError> {
                match self { $( Message::$name(m) => encode_body(stringify!($name), m, out), )* }
            }

            /// Decode a body of the given type code.
            ///
            /// # Errors
            /// [`MessageError::UnknownMessageType`] for an unknown code; otherwise
            /// [`MessageError::Malformed`], [`MessageError::TrailingBytes`] or
            /// [`MessageError::Invalid`].
            pub fn decode_body(code: u16, body: &[u8]) -> Result<Self, MessageError> {
                let message = match code {
                    $( $code => Message::$name(decode_body::<$ty>(stringify!($name), body)?), )*
                    _ => return Err(MessageError::UnknownMessageType { code }),
                };
                message.validate()?;
                Ok(message)
            }
        }

        $(
            impl From<$ty> for Message {
                fn from(m: $ty) -> Self {
                    Message::$name(m)
                }
            }
        )*
    };
}

messages! {
    /// Either side: liveness check.
    Ping(Ping) = 0x0001,
    /// The answer to a ping.
    Pong(Pong) = 0x0002,
    /// Host -> ring: an acquisition is stored.
    Ack(Ack) = 0x0003,
    /// Either side: a request failed.
    Error(ErrorMessage) = 0x0004,
    /// Host -> ring: open a session.
    SessionStart(SessionStart) = 0x0101,
    /// Ring -> host: the session is open.
    SessionStarted(SessionStarted) = 0x0102,
    /// Host -> ring: close the session.
    SessionEnd(SessionEnd) = 0x0103,
    /// Ring -> host: the session is closed.
    SessionEnded(SessionEnded) = 0x0104,
    /// Host -> ring: list unacknowledged acquisitions.
    ListUnacknowledged(ListUnacknowledged) = 0x0105,
    /// Ring -> host: the unacknowledged acquisitions.
    UnacknowledgedList(UnacknowledgedList) = 0x0106,
    /// Host -> ring: send acquisitions again.
    Resend(Resend) = 0x0107,
    /// Host -> ring: capture now.
    CaptureTrigger(CaptureTrigger) = 0x0201,
    /// Ring -> host: the button was pressed.
    ButtonPressed(ButtonPressed) = 0x0202,
    /// Ring -> host: one acquisition.
    Acquisition(Acquisition) = 0x0301,
    /// Host -> ring: send the calibration.
    CalibrationGet(CalibrationGet) = 0x0401,
    /// Ring -> host: the calibration in use.
    CalibrationData(CalibrationData) = 0x0402,
    /// Host -> ring: use this calibration.
    CalibrationSet(CalibrationSet) = 0x0403,
    /// Host -> ring: run the calibration routine.
    CalibrationRun(CalibrationRun) = 0x0404,
    /// Ring -> host: the calibration run's outcome.
    CalibrationResult(CalibrationResult) = 0x0405,
    /// Ring -> host: place the target, press capture.
    CalibrationPrompt(CalibrationPrompt) = 0x0406,
    /// Ring -> host: the placement's quality.
    CalibrationPlacement(CalibrationPlacement) = 0x0407,
    /// Host -> ring: re-measure the seam with the stored calibration.
    CalibrationCheck(CalibrationCheck) = 0x0408,
    /// Ring -> host: the check's outcome.
    CalibrationCheckResult(CalibrationCheckResult) = 0x0409,
    /// Host -> ring: send the status.
    StatusRequest(StatusRequest) = 0x0501,
    /// Ring -> host: the status.
    Status(Status) = 0x0502,
}

impl Message {
    fn validate(&self) -> Result<(), MessageError> {
        match self {
            Message::Acquisition(a) => a.validate().map_err(|reason| MessageError::Invalid {
                kind: "Acquisition",
                reason,
            }),
            _ => Ok(()),
        }
    }
}

/// Encode a message as one complete frame (header + body).
///
/// # Errors
/// [`MessageError::Encode`] or [`MessageError::TooLarge`].
pub fn encode_message(message: &Message) -> Result<Vec<u8>, MessageError> {
    let kind = message.kind();
    let mut out = Vec::with_capacity(256);
    out.resize(HEADER_LEN, 0);
    let mut out = message.encode_body_into(out)?;
    seal_frame(kind.code(), &mut out).map_err(|source| MessageError::TooLarge {
        kind: kind.name(),
        source,
    })?;
    Ok(out)
}

/// Decode a checked frame into a message.
///
/// # Errors
/// See [`Message::decode_body`].
pub fn decode_message(frame: &Frame) -> Result<Message, MessageError> {
    Message::decode_body(frame.kind, &frame.body)
}

/// Errors reading messages from a byte stream.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReadError {
    /// The framing broke; the stream cannot continue.
    #[error(transparent)]
    Frame(#[from] FrameError),
    /// One frame held a bad or unknown message; the stream can continue.
    #[error(transparent)]
    Message(#[from] MessageError),
}

impl ReadError {
    /// Whether reading can go on after this error (the frame boundaries are intact).
    #[must_use]
    pub fn is_recoverable(&self) -> bool {
        matches!(self, ReadError::Message(_))
    }
}

/// Frames plus message decoding: bytes in, messages out.
#[derive(Debug, Default)]
pub struct MessageDecoder {
    frames: FrameDecoder,
}

impl MessageDecoder {
    /// A decoder with the protocol's maximum body length.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// A decoder around a configured frame decoder.
    #[must_use]
    pub fn with_frame_decoder(frames: FrameDecoder) -> Self {
        Self { frames }
    }

    /// Consume bytes from `input` until one message is complete or `input` is exhausted.
    ///
    /// # Errors
    /// [`ReadError::Frame`] (fatal) or [`ReadError::Message`] (that frame is skipped; call
    /// again to go on).
    pub fn decode(&mut self, input: &mut &[u8]) -> Result<Option<Message>, ReadError> {
        match self.frames.decode(input)? {
            None => Ok(None),
            Some(frame) => Ok(Some(decode_message(&frame)?)),
        }
    }

    /// End of stream: `Ok(())` if it ended between frames.
    ///
    /// # Errors
    /// [`FrameError::Truncated`] inside a frame.
    pub fn finish(&self) -> Result<(), FrameError> {
        self.frames.finish()
    }

    /// The frame decoder (for its buffer capacity, state).
    #[must_use]
    pub fn frames(&self) -> &FrameDecoder {
        &self.frames
    }
}

/// Decode every message in a complete buffer (for example a spool file).
///
/// # Errors
/// The first [`ReadError`], or a truncation at the end.
pub fn decode_messages(mut bytes: &[u8]) -> Result<Vec<Message>, ReadError> {
    let mut decoder = MessageDecoder::new();
    let mut out = Vec::new();
    while !bytes.is_empty() {
        if let Some(m) = decoder.decode(&mut bytes)? {
            out.push(m);
        }
    }
    decoder.finish()?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::encode_frame;

    #[test]
    fn codes_are_unique_and_round_trip() {
        let mut seen = std::collections::HashSet::new();
        for &k in MessageKind::ALL {
            assert!(seen.insert(k.code()), "duplicate code {:#06x}", k.code());
            assert_eq!(MessageKind::from_code(k.code()), Some(k));
        }
        assert_eq!(MessageKind::from_code(0xffff), None);
    }

    #[test]
    fn unknown_type_is_typed_and_recoverable() {
        let unknown = encode_frame(0x7777, &[1, 2, 3]).expect("small");
        let ping = encode_message(&Message::Ping(Ping { nonce: 42 })).expect("encodes");
        let stream = [unknown, ping].concat();
        let mut d = MessageDecoder::new();
        let mut input: &[u8] = &stream;
        let err = d.decode(&mut input).expect_err("unknown type");
        assert_eq!(
            err,
            ReadError::Message(MessageError::UnknownMessageType { code: 0x7777 })
        );
        assert!(err.is_recoverable());
        assert_eq!(
            d.decode(&mut input),
            Ok(Some(Message::Ping(Ping { nonce: 42 })))
        );
        d.finish().expect("clean");
    }

    #[test]
    fn trailing_and_malformed_bodies_are_rejected() {
        let mut body = postcard::to_allocvec(&Ping { nonce: 5 }).expect("encodes");
        body.push(0);
        assert_eq!(
            Message::decode_body(MessageKind::Ping.code(), &body),
            Err(MessageError::TrailingBytes {
                kind: "Ping",
                extra: 1
            })
        );
        assert!(matches!(
            Message::decode_body(MessageKind::Pong.code(), &[]),
            Err(MessageError::Malformed { kind: "Pong", .. })
        ));
    }
}
