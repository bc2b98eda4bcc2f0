//! Move latency (command → MoveDone) of the servo driver against the simulated controller on a
//! real pty, with the realistic motion model, on a clean and on a noisy line.
//!
//! `cargo run --example servo_bench -- [MOVES]` (default 20 random moves per scenario; the
//! latency is physical time plus protocol overhead, so the dev profile measures it fine).

use std::time::Duration;

use focusd::servo::{CountersSnapshot, ServoConfig, ServoHandle};
use focusd_sim::servo::motion::move_time_s;
use focusd_sim::servo::{AxisConfig, Faults, SimCounters, SimServo, SimServoConfig};
use rand::{Rng, SeedableRng};

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

struct Run {
    latency_s: Vec<f64>,
    overhead_s: Vec<f64>,
    host: CountersSnapshot,
    sim: SimCounters,
}

async fn run(name: &str, faults: Faults, targets: &[i32]) -> anyhow::Result<Run> {
    let dir = tempfile::tempdir()?;
    let link = dir.path().join("ttyLENS");
    let axis = AxisConfig::default();
    let mut cfg = SimServoConfig::new(&link);
    cfg.axis = axis.clone();
    cfg.faults = faults;
    cfg.seed = 42;
    let sim = SimServo::start(cfg)?;
    let servo = ServoHandle::connect(ServoConfig::new(link.to_string_lossy())).await?;
    let v = f64::from(axis.max_speed_steps_per_s);
    let a = f64::from(axis.acceleration_steps_per_s2);
    let settle_s = f64::from(axis.settle_time_ms) / 1000.0;
    let mut from = servo.lens_position_steps().unwrap_or(0);
    let (mut latency_s, mut overhead_s) = (Vec::new(), Vec::new());
    for &t in targets {
        let r = servo.move_to(t).await?;
        anyhow::ensure!(r.lens_position_steps == t, "{name}: ended at {r:?}");
        let model = move_time_s(f64::from(t - from), v, a) + settle_s;
        latency_s.push(r.elapsed.as_secs_f64());
        overhead_s.push(r.elapsed.as_secs_f64() - model);
        from = t;
    }
    let host = servo.counters();
    let sim_counters = sim.counters();
    servo.shutdown();
    Ok(Run {
        latency_s,
        overhead_s,
        host,
        sim: sim_counters,
    })
}

fn report(name: &str, mut r: Run) {
    println!(
        "{name}: {} moves, latency median {:.1} ms (p90 {:.1} ms); over the motion model: median {:.1} ms, max {:.1} ms",
        r.latency_s.len(),
        median(&mut r.latency_s) * 1e3,
        percentile(&mut r.latency_s, 0.9) * 1e3,
        median(&mut r.overhead_s) * 1e3,
        r.overhead_s.iter().cloned().fold(f64::MIN, f64::max) * 1e3,
    );
    let h = &r.host;
    let s = &r.sim;
    println!(
        "  host: retransmissions {}, crc_errors {}, bad_crc_naks {}, reply_timeouts {}, status_polls {}, link_losses {}, reconnects {}",
        h.retransmissions, h.crc_errors, h.bad_crc_naks, h.reply_timeouts, h.status_polls, h.link_losses, h.reconnects
    );
    println!(
        "  sim:  frames corrupted rx/tx {}/{}, dropped rx/tx {}/{}, duplicates answered from cache {}",
        s.rx_frames_corrupted, s.tx_frames_corrupted, s.rx_frames_dropped, s.tx_frames_dropped, s.duplicates
    );
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> anyhow::Result<()> {
    let moves: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(20);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let long: Vec<i32> = (0..moves).map(|_| rng.gen_range(0..=12_000)).collect();
    // A focus sweep: 30 steps of 200 (0.5 mm of lens travel each).
    let sweep: Vec<i32> = (0..30).map(|i| 1000 + 200 * i).collect();
    let noisy = Faults {
        bit_error_rate: 1e-3,
        drop_rate: 0.01,
        reply_delay: Duration::ZERO,
        stall_at_steps: None,
    };
    println!("axis: {:?}", AxisConfig::default());
    report(
        "clean line, random moves",
        run("clean", Faults::default(), &long).await?,
    );
    report(
        "clean line, 200-step focus sweep",
        run("sweep", Faults::default(), &sweep).await?,
    );
    report(
        "BER 1e-3 + 1% drops, random moves",
        run("noisy", noisy, &long).await?,
    );
    report(
        "BER 1e-3 + 1% drops, 200-step sweep",
        run("noisy sweep", noisy, &sweep).await?,
    );
    Ok(())
}
