//! Fuzz the simulated ring's pipe framing (`limbrig_daemon::camera::simproc`): arbitrary bytes
//! read as the daemon reads the ring's replies (frame headers followed by their images) or as
//! the ring reads the daemon's requests must give messages or errors, never a panic and never an
//! allocation beyond the checked limits; every decoded message must re-encode to bytes that
//! decode to the same bytes again.
#![no_main]

use std::io::Cursor;

use libfuzzer_sys::fuzz_target;
use limbrig_daemon::camera::simproc::{
    MAX_MESSAGE_BYTES, Reply, Request, read_frame_images, read_message, write_frame, write_message,
};

fn round_trip<T: serde::Serialize + serde::de::DeserializeOwned>(m: &T) {
    let mut once = Vec::new();
    write_message(&mut once, m).expect("a decoded message re-encodes");
    assert!(once.len() <= MAX_MESSAGE_BYTES as usize + 4);
    let back: T = read_message(&mut Cursor::new(&once))
        .expect("a re-encoded message decodes")
        .expect("and is there");
    let mut twice = Vec::new();
    write_message(&mut twice, &back).expect("re-encodes");
    assert_eq!(once, twice);
}

fuzz_target!(|data: &[u8]| {
    let Some((&side, rest)) = data.split_first() else {
        return;
    };
    let mut r = Cursor::new(rest);
    // At most a few messages per input: each may carry a frame's images.
    for _ in 0..16 {
        if side & 1 == 0 {
            match read_message::<_, Reply>(&mut r) {
                Ok(Some(Reply::Frame(h))) => match read_frame_images(&mut r, h) {
                    Ok(frame) => {
                        let mut bytes = Vec::new();
                        write_frame(&mut bytes, &frame).expect("a decoded frame re-encodes");
                        let mut again = Cursor::new(&bytes);
                        let Ok(Some(Reply::Frame(h2))) = read_message::<_, Reply>(&mut again)
                        else {
                            panic!("a re-encoded frame header decodes");
                        };
                        let back = read_frame_images(&mut again, h2).expect("its images decode");
                        assert_eq!(back.depth, frame.depth);
                        assert_eq!(back.color, frame.color);
                    }
                    Err(_) => return,
                },
                Ok(Some(m)) => round_trip(&m),
                Ok(None) | Err(_) => return,
            }
        } else {
            match read_message::<_, Request>(&mut r) {
                Ok(Some(m)) => round_trip(&m),
                Ok(None) | Err(_) => return,
            }
        }
    }
});
