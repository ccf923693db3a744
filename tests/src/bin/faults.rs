//! `limbrig-faults`: the firmware's fault runs on the real `limbrigd` and the simulated ring
//! (see `limbrig_tests::faults` and `scripts/fault-runs`).
//!
//!   limbrig-faults power-cuts [--kills 200] [--seed 1]
//!   limbrig-faults full-disk
//!   limbrig-faults day [--captures 1000] [--warmup 50] [--every 50]
//!
//! Each prints its figures and exits non-zero when the run fails its checks.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use limbrig_tests::faults::{self, Bench, RingOptions};

#[derive(Debug, Parser)]
#[command(
    name = "limbrig-faults",
    about = "limbrigd's fault runs on the simulated ring"
)]
struct Cli {
    /// The limbrigd binary (default: $LIMBRIGD, else beside this program).
    #[arg(long, global = true)]
    limbrigd: Option<PathBuf>,
    /// Working directory (default: a new temporary one, removed at the end unless --keep).
    #[arg(long, global = true)]
    dir: Option<PathBuf>,
    /// Keep the working directory (logs, spool, the host's sessions).
    #[arg(long, global = true)]
    keep: bool,
    /// Run the hand landmarks too (needs ONNX Runtime: scripts/setup).
    #[arg(long, global = true)]
    landmarks: bool,
    /// The simulated ring's seed and the kill schedule's.
    #[arg(long, global = true, default_value_t = 1)]
    seed: u64,
    #[command(subcommand)]
    run: Run,
}

#[derive(Debug, Subcommand)]
enum Run {
    /// SIGKILL limbrigd and its simulated ring at random moments of a capture and of the spool
    /// write, restart, reconnect; then check nothing was lost, duplicated or corrupt.
    PowerCuts {
        /// Kills.
        #[arg(long, default_value_t = 200)]
        kills: u32,
    },
    /// The spool's filesystem (a small tmpfs) full: refused with a verdict on the ring and the
    /// host, the waiting acquisitions intact and delivered, captures again once space is back.
    FullDisk,
    /// Many captures in one run: every acquisition delivered, RSS and descriptors flat.
    Day {
        /// Captures.
        #[arg(long, default_value_t = 1000)]
        captures: u32,
        /// Captures before memory counts as warmed up.
        #[arg(long, default_value_t = 50)]
        warmup: u32,
        /// Sample memory every this many captures.
        #[arg(long, default_value_t = 50)]
        every: u32,
    },
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::FAILURE,
        Err(e) => {
            eprintln!("limbrig-faults: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<bool> {
    let limbrigd = match cli.limbrigd {
        Some(p) => p,
        None => faults::find_limbrigd()?,
    };
    let temp = tempfile::Builder::new()
        .prefix("limbrig-faults-")
        .tempdir()
        .context("making a working directory")?;
    let dir = cli.dir.clone().unwrap_or_else(|| temp.path().to_owned());
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let options = |name: &str| RingOptions {
        limbrigd: limbrigd.clone(),
        dir: dir.join(name),
        spool_dir: dir.join(name).join("spool"),
        landmarks: cli.landmarks,
        stdin_trigger: false,
        seed: cli.seed,
    };
    let passed = rt.block_on(async {
        match cli.run {
            Run::PowerCuts { kills } => {
                let mut bench = Bench::new(options("power-cuts"))?;
                let r = faults::power_cuts(&mut bench, kills, cli.seed).await?;
                println!("{r}");
                anyhow::Ok(r.passed())
            }
            Run::FullDisk => {
                let r =
                    faults::full_disk(&limbrigd, &dir.join("full-disk"), cli.seed, cli.landmarks)
                        .await?;
                println!("{r}");
                Ok(r.passed())
            }
            Run::Day {
                captures,
                warmup,
                every,
            } => {
                let mut bench = Bench::new(options("day"))?;
                let r = faults::day_of_use(&mut bench, captures, warmup, every).await?;
                println!("{r}");
                Ok(r.passed())
            }
        }
    })?;
    if cli.keep {
        let kept = temp.keep();
        println!("kept {}", cli.dir.unwrap_or(kept).display());
    }
    Ok(passed)
}
