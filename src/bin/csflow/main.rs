//! `csflow` command line. Each subcommand lives in its own file; `common` holds what they share
//! (model and session options, frame and model loading, opening a session).

mod bench;
mod bench_stream;
mod common;
mod datasets;
mod eval;
mod flow;
mod quant_report;
mod quantize;
mod video;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

#[derive(Parser)]
#[command(name = "csflow", version, about = "CSFlow optical flow on the CPU")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Flow from FRAME1 to FRAME2, written as Middlebury .flo, KITTI 16-bit PNG and/or a colour PNG.
    Flow(flow::Args),
    /// Per precision profile: median time per frame, arena, peak RSS, speed and flow error against f32
    /// (frames are resized copies of FRAME1/FRAME2; each profile runs in its own process).
    Bench(bench::Args),
    /// Per precision profile: median time per frame of a stream against pairs, and of bidirectional
    /// streams (frames are resized copies of FRAME1/FRAME2, alternating).
    BenchStream(bench_stream::Args),
    /// Flow of every consecutive pair of a frame sequence (a directory or a list of files) through a
    /// stream: each frame's encoders run once; optional warm start, latency budget, backward flow and
    /// forward-backward validity.
    Video(video::Args),
    /// Per quantization point, the relative RMS error of a profile's tensors against f32 on one pair.
    QuantReport(quant_report::Args),
    /// Calibrate the int8 profile on frame pairs and write a model file with its int8 quantization
    /// (the float weights are kept, so the file serves every precision).
    Quantize(quantize::Args),
    /// Evaluate on a benchmark's layout (Sintel, KITTI, Middlebury, FlyingChairs or a pair list) with
    /// its protocol, for one or more precision profiles in one pass.
    Eval(eval::Args),
}

fn main() -> ExitCode {
    let result = match &Cli::parse().command {
        Command::Flow(args) => flow::run(args),
        Command::Bench(args) => bench::run(args),
        Command::BenchStream(args) => bench_stream::run(args),
        Command::Video(args) => video::run(args),
        Command::QuantReport(args) => quant_report::run(args),
        Command::Quantize(args) => quantize::run(args),
        Command::Eval(args) => eval::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("csflow: error: {message}");
            ExitCode::FAILURE
        }
    }
}
