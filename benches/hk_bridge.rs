//! The bridge's step latency on loopback at the paper's frame size (1275x711): a Step sent,
//! keys changed, the window captured (xcap), the frame encoded and sent, and decoded by the
//! trainer side, under Xvfb. The bridge runs with its pacing off (`--fps 1000`), so a step
//! costs what the work costs; the margin is how many times 9 steps a second that allows.
//! Also times the capture alone, in process.
//!
//! `cargo bench --features bridge --bench hk_bridge` (`OCTORM_BENCH_STEPS`, default 200).

#[path = "../tests/common/mod.rs"]
mod common;

use common::hk_game::{BridgeProcess, GameWindow, Xvfb};
use octorm::env::hollow_knight::protocol::{self, Hello, Message, PROTOCOL_VERSION, Step};
use octorm::hk_bridge::capture::{Capture, Crop, WindowCapture};
use std::net::TcpStream;
use std::time::{Duration, Instant};

const W: u16 = 1275;
const H: u16 = 711;

fn summary(name: &str, mut ms: Vec<f64>) {
    ms.sort_by(f64::total_cmp);
    let mean = ms.iter().sum::<f64>() / ms.len() as f64;
    let p = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
    println!(
        "{name:<34} mean {mean:7.2} ms  p50 {:7.2}  p95 {:7.2}  max {:7.2}  -> {:6.1} steps/s, {:5.1}x the 9 steps/s needed",
        p(0.5),
        p(0.95),
        p(1.0),
        1000.0 / mean,
        1000.0 / mean / 9.0
    );
}

fn main() {
    let steps: usize = std::env::var("OCTORM_BENCH_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(200);
    let x = Xvfb::start();
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("custom_log.log");
    let title = "Hollow Knight bench";
    let _window = GameWindow::open(&x.display, title, W, H, &log);

    // SAFETY: set before any other thread of this process reads the environment.
    unsafe { std::env::set_var("DISPLAY", &x.display) };
    let mut cap = WindowCapture::open(title, Crop::default()).unwrap();
    let mut times = Vec::new();
    for i in 0..steps / 2 + 5 {
        let t = Instant::now();
        let f = cap.grab().unwrap();
        assert_eq!((f.width, f.height), (W as usize, H as usize));
        if i >= 5 {
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    println!("frame {W}x{H}, {steps} steps per case, bridge at --fps 1000 (pacing off)");
    summary("capture alone (xcap, in process)", times);

    for encoding in ["rgb8", "png"] {
        let log_arg = log.to_str().unwrap();
        let bridge = BridgeProcess::start(
            &x.display,
            &[
                "--window",
                title,
                "--log",
                log_arg,
                "--listen",
                "127.0.0.1:0",
                "--fps",
                "1000",
                "--encoding",
                encoding,
                "--first-reset-script",
                "none",
                "--reset-script",
                "none",
            ],
        );
        let mut s = TcpStream::connect(&bridge.address).unwrap();
        s.set_nodelay(true).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        protocol::write_message(
            &mut s,
            &Message::Hello(Hello {
                version: PROTOCOL_VERSION,
                token: String::new(),
                client: "bench".into(),
            }),
        )
        .unwrap();
        protocol::read_message(&mut s).unwrap();
        protocol::write_message(&mut s, &Message::Reset(protocol::Reset {})).unwrap();
        protocol::read_skipping_heartbeats(&mut s).unwrap();
        let mut times = Vec::new();
        let mut bytes = 0usize;
        for i in 0..steps + 5 {
            // Two keys change every step: the worst case for key events.
            let keys = if i % 2 == 0 { 0b11 } else { 0b1100 };
            let t = Instant::now();
            protocol::write_message(&mut s, &Message::Step(Step { keys })).unwrap();
            let Message::Observation(o) = protocol::read_skipping_heartbeats(&mut s).unwrap()
            else {
                panic!("expected an Observation");
            };
            let frame = protocol::decode_frame(&o).unwrap();
            assert_eq!(frame.width, W as usize);
            if i >= 5 {
                times.push(t.elapsed().as_secs_f64() * 1e3);
                bytes += o.frame.len();
            }
        }
        println!(
            "{encoding}: {:.0} kB a frame on the wire",
            bytes as f64 / steps as f64 / 1e3
        );
        summary(&format!("step round trip ({encoding})"), times);
    }
}
