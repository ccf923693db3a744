//! Fuzz the daemon's configuration loader (`limbrig_daemon::Config::from_toml`): any text must
//! load or give an error, never panic; a configuration that loads must print (as
//! `limbrigd --check-config` does) to text that loads again and prints the same.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use limbrig_daemon::Config;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(config) = Config::from_toml(text, Path::new("fuzz.toml")) else {
        return;
    };
    let printed = toml::to_string_pretty(&config).expect("a loaded configuration prints");
    let again = Config::from_toml(&printed, Path::new("printed.toml"))
        .expect("a printed configuration loads");
    let reprinted = toml::to_string_pretty(&again).expect("prints again");
    assert_eq!(printed, reprinted);
});
