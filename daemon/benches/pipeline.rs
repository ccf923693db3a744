//! Capture-to-sent cost of one acquisition on the daemon, without landmarks: from a simulated
//! frameset in hand (3 x 1280x720 depth + 3 x 1920x1080 colour; the simulator renders it once,
//! outside the measurement) to the encoded acquisition durably in the spool and handed to the
//! delivery queue, i.e. what `server::CaptureLoop` does between `frames_done` and `spooled`:
//! deproject, flying-pixel and isolated-pixel removal, grid normals, ring frame, crop, per-camera
//! and merged voxel thinning, statistical outlier filter, colour, coverage, verdict, protocol
//! encoding, spool write (temp
//! file, fsync, rename, directory fsync) and the `Arc` the delivery task sends.
//!
//! Run on one core: `taskset -c 0 cargo bench -p limbrig-daemon --bench pipeline`. The
//! `capture_to_sent` figure is the acceptance one; `process` and `encode_and_spool` split it.
//! Also prints compact bytes vs raw bytes of the frameset.

use std::sync::Arc;
use std::time::{Duration, Instant};

use criterion::{Criterion, criterion_group, criterion_main};
use limbrig_daemon::camera::sim::{SimFactory, SimUsbBus};
use limbrig_daemon::capture::{Frameset, Rig};
use limbrig_daemon::config::{CaptureConfig, ProcessingConfig};
use limbrig_daemon::feedback::{Verdict, VerdictThresholds};
use limbrig_daemon::landmark::{LandmarkHook, NoLandmarks};
use limbrig_daemon::process::{CameraModel, Processed, Processor};
use limbrig_daemon::simring::SimSession;
use limbrig_daemon::spool::{EntryId, Spool};
use limbrig_daemon::trigger::TriggerSource;
use limbrig_daemon::wire;
use limbrig_sim::{Preset, Side};

/// Landmarks (the no-op hook), verdict and the protocol message.
fn encode(cams: &[CameraModel], fs: &Frameset, processed: &Processed, id: EntryId) -> Vec<u8> {
    let landmarks = NoLandmarks.landmarks(&fs.frames, cams);
    let verdict = Verdict::judge(
        u64::from(id.seq),
        processed.cloud.len(),
        processed.coverage,
        fs.skew_us,
        fs.frames.len(),
        cams.len(),
        &VerdictThresholds::default(),
    );
    let parts = wire::AcquisitionParts {
        id,
        trigger: TriggerSource::Button,
        monotonic_ns: 0,
        wall_time_unix_us: 0,
        calibration_id: "bench",
        cameras: cams,
        frameset: fs,
        processed,
        landmarks: &landmarks,
        verdict: &verdict,
    };
    wire::encode(&parts).expect("encode")
}

/// Spool the body and hand it on as the delivery task does; the entry is removed again outside
/// the timed part by the caller.
fn spool(spool: &mut Spool, id: EntryId, body: Vec<u8>) -> Arc<Vec<u8>> {
    assert!(spool.put(id, &body).expect("spool put"), "new entry");
    Arc::new(body)
}

/// A field of `/proc/self/status` in MiB (Linux), e.g. `VmHWM` (peak RSS).
fn status_mib(field: &str) -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix(field)?.strip_prefix(':').map(str::to_owned))
        })
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

fn bench(c: &mut Criterion) {
    let before_sim = status_mib("VmHWM");
    let sim = SimSession::new(Preset::Healthy, Side::Right, 1, 1).expect("sim");
    let mut rig = Rig::open(
        Box::new(SimFactory::new(sim.world.clone())),
        Some(Box::new(SimUsbBus::new(sim.world.clone()))),
        &sim.serials(),
        sim.stream,
    )
    .expect("rig");
    sim.pose(0, false).expect("pose");
    let with_sim = status_mib("VmHWM");
    let fs = rig.capture(&CaptureConfig::default()).expect("frameset");
    let with_frames = status_mib("VmHWM");
    let processor = Processor::new(sim.cameras.clone(), ProcessingConfig::default());
    // The same with the statistical outlier filter on (off by default), to show what it costs.
    let with_filter = Processor::new(
        sim.cameras.clone(),
        ProcessingConfig {
            outlier_neighbours: 8,
            ..ProcessingConfig::default()
        },
    );
    let cams = sim.cameras.clone();
    let dir = tempfile::tempdir().expect("spool dir");
    let mut sp = Spool::open(dir.path()).expect("spool");

    let first = processor.process(&fs.frames).expect("process");
    let bytes = encode(&cams, &fs, &first, EntryId { session: 1, seq: 1 });
    let after_first = status_mib("VmHWM");
    // Peak RSS in this process, single-threaded: what the simulator takes (world, then one
    // rendered frameset) and what one processed acquisition adds on top.
    eprintln!(
        "peak RSS: {before_sim:.1} MiB at start, {with_sim:.1} with the simulated ring built, \
         {with_frames:.1} after rendering one frameset, {after_first:.1} after processing \
         and encoding it (daemon work on a frameset in hand: +{:.1} MiB)",
        after_first - with_frames
    );
    let raw: usize = fs
        .frames
        .iter()
        .map(|f| f.depth.data().len() * 2 + f.color.data().len())
        .sum();
    eprintln!(
        "compact acquisition: {} bytes; raw frameset: {raw} bytes ({:.2} %)",
        bytes.len(),
        bytes.len() as f64 / raw as f64 * 100.0
    );
    // Output quality, so a faster pipeline can be checked against the same truth.
    let truth = sim.truth_in_ring(0).expect("truth");
    let stats = truth.stats(first.cloud.positions());
    eprintln!(
        "cloud: {} points (per camera {:?}), coverage {:.3}, distance to truth mean {:.4} p95 {:.4} max {:.3} mm",
        first.cloud.len(),
        first
            .points_per_camera
            .iter()
            .map(|(_, n)| *n)
            .collect::<Vec<_>>(),
        first.coverage,
        stats.mean_mm,
        stats.p95_mm,
        stats.max_mm
    );
    let filtered = with_filter.process(&fs.frames).expect("process");
    let u = truth.stats(filtered.cloud.positions());
    eprintln!(
        "with the outlier filter (outlier_neighbours = 8): {} points, distance to truth mean {:.4} \
         p95 {:.4} max {:.3} mm (the filter dropped {})",
        filtered.cloud.len(),
        u.mean_mm,
        u.p95_mm,
        u.max_mm,
        filtered.outliers
    );

    let mut seq = 0u32;
    let mut timed = |iters: u64, what: &str, sp: &mut Spool| {
        let mut total = Duration::ZERO;
        for _ in 0..iters {
            seq += 1;
            let id = EntryId { session: 1, seq };
            let t = Instant::now();
            match what {
                "process" => {
                    std::hint::black_box(processor.process(&fs.frames).expect("process"));
                }
                "process_with_outlier_filter" => {
                    std::hint::black_box(with_filter.process(&fs.frames).expect("process"));
                }
                "encode_and_spool" => {
                    let body = encode(&cams, &fs, &first, id);
                    std::hint::black_box(spool(sp, id, body));
                }
                _ => {
                    let processed = processor.process(&fs.frames).expect("process");
                    let body = encode(&cams, &fs, &processed, id);
                    std::hint::black_box(spool(sp, id, body));
                }
            }
            total += t.elapsed();
            if sp.contains(id) {
                sp.remove(id).expect("spool remove");
            }
        }
        total
    };
    c.bench_function("capture_to_sent", |b| {
        b.iter_custom(|iters| timed(iters, "all", &mut sp));
    });
    c.bench_function("process", |b| {
        b.iter_custom(|iters| timed(iters, "process", &mut sp));
    });
    c.bench_function("process_with_outlier_filter", |b| {
        b.iter_custom(|iters| timed(iters, "process_with_outlier_filter", &mut sp));
    });
    c.bench_function("encode_and_spool", |b| {
        b.iter_custom(|iters| timed(iters, "encode_and_spool", &mut sp));
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10);
    targets = bench
}
criterion_main!(benches);
