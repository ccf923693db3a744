//! What the CLI's process-level tests share: the `limbrig` binary and running it.

use std::path::PathBuf;
use std::process::{Command, Output, Stdio};

/// The `limbrig` binary cargo built for these tests.
pub fn limbrig() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_limbrig"))
}

/// Run `cmd` with no standard input, echoing the command and everything it printed (shown when
/// a test fails).
pub fn run(cmd: &mut Command) -> Output {
    let out = cmd
        .stdin(Stdio::null())
        .output()
        .unwrap_or_else(|e| panic!("running {cmd:?}: {e}"));
    eprintln!(
        "$ {cmd:?}\n-> {}\n{}{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Standard output and standard error together.
pub fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}
