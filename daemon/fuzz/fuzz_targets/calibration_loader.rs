//! Fuzz the calibration file loader (`limbrig_calibration::file::Calibration::from_toml`, what
//! `limbrigd` reads at start and what a host's `CalibrationSet` carries): any text must load or
//! give an error, never panic; a file that loads must save to text that loads again as the same
//! calibration (id, cameras); and the daemon's own check of a calibration (`calib::Stored`)
//! must not panic either.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use limbrig_calibration::file::Calibration;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(stored) =
        limbrig_daemon::calib::Stored::from_toml(text.to_owned(), Path::new("fuzz.toml"))
    {
        let _ = stored.models();
        let _ = stored.serials();
    }
    let Ok(calibration) = Calibration::from_toml(text, Path::new("fuzz.toml")) else {
        return;
    };
    let saved = calibration.to_toml().expect("a loaded calibration saves");
    let again =
        Calibration::from_toml(&saved, Path::new("saved.toml")).expect("a saved calibration loads");
    // Not byte-for-byte: loading re-orthonormalises each rotation, so a save after a load may
    // differ in the last digit (the first run of this target found it on the sim's own file;
    // ~1e-16, harmless). What must hold: the same calibration (id, cameras, serials).
    assert_eq!(calibration.id().ok(), again.id().ok());
    assert_eq!(calibration.cameras.len(), again.cameras.len());
    for (a, b) in calibration.cameras.iter().zip(&again.cameras) {
        assert_eq!(a.serial, b.serial);
    }
});
