//! Short versions of the firmware's fault runs (`scripts/fault-runs` runs them at full length):
//! the real `limbrigd` binary on the simulated ring, killed and restarted, its spool filled, and
//! many captures in one run. They need `target/release/limbrigd` (built with the workspace's
//! tests; or set `LIMBRIGD`). One test runs them in turn: each starts daemons of its own, and the
//! machine's two cores are better spent on one at a time.

use limbrig_tests::faults::{self, Bench, RingOptions};

fn options(dir: &std::path::Path, name: &str) -> RingOptions {
    RingOptions {
        limbrigd: faults::find_limbrigd().expect("limbrigd"),
        dir: dir.join(name),
        spool_dir: dir.join(name).join("spool"),
        landmarks: false,
        stdin_trigger: false,
        seed: 3,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn power_cuts_full_disk_and_many_captures() {
    let dir = tempfile::tempdir().expect("tempdir");

    let mut bench = Bench::new(options(dir.path(), "cuts")).expect("bench");
    let cuts = faults::power_cuts(&mut bench, 4, 11)
        .await
        .expect("power cuts");
    eprintln!("{cuts}");
    assert!(cuts.passed(), "{cuts}");
    assert_eq!(cuts.kills, 4);
    assert!(cuts.host.stored >= 3, "{cuts}");

    // The full-disk run needs a tmpfs (root, as CI runs); say so rather than pass silently.
    match faults::full_disk(
        &faults::find_limbrigd().expect("limbrigd"),
        &dir.path().join("full"),
        3,
        false,
    )
    .await
    {
        Ok(full) => {
            eprintln!("{full}");
            assert!(full.passed(), "{full}");
        }
        Err(e) if format!("{e:#}").contains("mounting a tmpfs") && !running_as_root() => {
            eprintln!("full-disk run skipped (not root): {e:#}");
        }
        Err(e) => panic!("full-disk run: {e:#}"),
    }

    let mut bench = Bench::new(options(dir.path(), "day")).expect("bench");
    let day = faults::day_of_use(&mut bench, 30, 10, 10)
        .await
        .expect("day");
    eprintln!("{day}");
    assert_eq!(day.delivered, 30, "{day}");
    assert_eq!(day.lost, 0, "{day}");
    assert_eq!(day.fd_growth(), (0, 0), "{day}");
}

fn running_as_root() -> bool {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("Uid:"))
                .map(|l| l.split_whitespace().nth(1) == Some("0"))
        })
        .unwrap_or(false)
}
