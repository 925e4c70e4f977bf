//! `csflow bench-stream`: per-frame time of a stream (each frame encoded once) against pair runs (both
//! frames encoded per pair), and the cost of the bidirectional mode, per precision profile.

use crate::common::{self, CliResult, Common};
use csflow::{
    FlowOutput, Image, PixelFormat, Precision, Session, Stream, StreamOptions, StreamOutput,
};
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    #[arg(default_value = "examples/frame1.png")]
    frame1: PathBuf,
    #[arg(default_value = "examples/frame2.png")]
    frame2: PathBuf,
    #[arg(long, default_value_t = 436)]
    height: u32,
    #[arg(long, default_value_t = 1024)]
    width: u32,
    /// Timed frames per mode, after one warm-up frame.
    #[arg(long, default_value_t = 5)]
    runs: usize,
    /// Worker threads (0: all cores).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Profiles to measure, comma-separated.
    #[arg(long, default_value = "f32,int8", value_delimiter = ',', value_parser = common::parse_precision)]
    precision: Vec<Precision>,
    #[command(flatten)]
    common: Common,
}

fn median(mut seconds: Vec<f64>) -> f64 {
    seconds.sort_by(f64::total_cmp);
    seconds[seconds.len() / 2]
}

pub fn run(args: &Args) -> CliResult<()> {
    common::check_iters(&args.common)?;
    let (w, h) = (args.width as usize, args.height as usize);
    let resized = |p: &PathBuf| -> CliResult<Vec<u8>> {
        let rgb = common::load_rgb(p)?;
        Ok(
            image::imageops::resize(&rgb, args.width, args.height, image::imageops::Triangle)
                .into_raw(),
        )
    };
    let frames = [resized(&args.frame1)?, resized(&args.frame2)?];
    let image = |k: usize| Image::packed(&frames[k % 2], w, h, PixelFormat::Rgb8).unwrap();
    let model = common::load_model(&args.common.model, &args.precision)?;
    let threads = common::rayon_threads(args.threads);
    println!(
        "csflow bench-stream: {w}x{h}, {} iterations, {threads} threads, median of {} frames after 1 warm-up (frames alternate between FRAME1 and FRAME2)",
        args.common.iters.unwrap_or(model.info().default_iters),
        args.runs
    );
    println!(
        "{:<8}{:>14}{:>14}{:>10}{:>16}{:>12}",
        "profile", "pair s/frame", "stream s/fr", "saved", "bidir s/frame", "bidir/strm"
    );
    for &precision in &args.precision {
        let run = common::Run {
            threads: args.threads,
            precision,
        };
        let options = common::session_options(&args.common, run, w, h);
        let mut flow = vec![0f32; 2 * w * h];
        let mut session = Session::new(&model, options).map_err(|e| e.to_string())?;
        let mut pairs = Vec::new();
        for k in 0..=args.runs {
            let start = Instant::now();
            session
                .run(
                    &image(k),
                    &image(k + 1),
                    &mut FlowOutput::dense(&mut flow, w),
                )
                .map_err(|e| e.to_string())?;
            pairs.push(start.elapsed().as_secs_f64());
        }
        let mut streamed = |bidirectional: bool| -> CliResult<f64> {
            let o = StreamOptions {
                bidirectional,
                ..Default::default()
            };
            let mut stream = Stream::new(&model, options, o).map_err(|e| e.to_string())?;
            let mut times = Vec::new();
            for k in 0..args.runs + 2 {
                let start = Instant::now();
                stream
                    .push(
                        &image(k),
                        &mut StreamOutput::new(FlowOutput::dense(&mut flow, w)),
                    )
                    .map_err(|e| e.to_string())?;
                times.push(start.elapsed().as_secs_f64());
            }
            // Frame 0 only encodes; frame 1 is the warm-up pair.
            Ok(median(times.split_off(2)))
        };
        let stream = streamed(false)?;
        let both = streamed(true)?;
        let pair = median(pairs.split_off(1));
        println!(
            "{:<8}{pair:>14.3}{stream:>14.3}{:>9.1}%{both:>16.3}{:>12.2}",
            common::profile_name(precision),
            100.0 * (1.0 - stream / pair),
            both / stream
        );
    }
    Ok(())
}
