//! `csflow video`: the flow of every consecutive pair of a frame sequence, through a stream (each
//! frame's encoders run once), with the latency budget, warm start and forward-backward validity.

use crate::common::{self, CliResult, Common};
use csflow::{
    Budget, Consistency, FlowOutput, PlaneMut, Precision, StopReason, Stream, StreamOptions,
    StreamOutput, WarmStart,
};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

#[derive(clap::Args)]
pub struct Args {
    /// Frames in order, or one directory whose PNG/JPEG files are taken in name order.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Directory for the results: pair_NNNNN.flo (flow from frame N to N+1), and the optional pictures.
    #[arg(short, long)]
    output: PathBuf,
    /// Also write each flow's colour-wheel picture (pair_NNNNN.png).
    #[arg(long)]
    png: bool,
    /// Also write each pair's validity map (pair_NNNNN_valid.png: white where the forward and backward
    /// flows agree); implies --bidirectional.
    #[arg(long)]
    confidence: bool,
    /// Compute the backward flow too (pair_NNNNN_backward.flo), from the kept encodings.
    #[arg(long)]
    bidirectional: bool,
    /// Forward-backward test |f + b|^2 < alpha (|f|^2 + |b|^2) + beta: alpha.
    #[arg(long, default_value_t = Consistency::default().alpha)]
    alpha: f32,
    /// The test's beta (squared pixels).
    #[arg(long, default_value_t = Consistency::default().beta)]
    beta: f32,
    /// Start each pair from the previous pair's flow, added to the initial flow V0 (the official
    /// scheme).
    #[arg(long)]
    warm_start: bool,
    /// How the previous flow combines with V0: add or replace (implies --warm-start).
    #[arg(long, value_parser = parse_warm)]
    warm_start_mode: Option<WarmStart>,
    /// Wall-clock budget for each pair's refinement iterations, in milliseconds (at least one runs).
    #[arg(long)]
    deadline_ms: Option<f64>,
    /// Stop a pair's iterations once their mean update of the 1/8 flow is below this (1/8-scale px).
    #[arg(long)]
    converge_below: Option<f32>,
    /// Worker threads (default: all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// f32 (reference), f16 or int8.
    #[arg(long, default_value = "f32", value_parser = common::parse_precision)]
    precision: Precision,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
    #[command(flatten)]
    common: Common,
}

fn parse_warm(s: &str) -> Result<WarmStart, String> {
    match s {
        "add" => Ok(WarmStart::AddToInitial),
        "replace" => Ok(WarmStart::ReplaceInitial),
        _ => Err(format!("{s:?} is not add or replace")),
    }
}

/// The frames: a directory's images in name order, or the files as given.
fn frame_paths(inputs: &[PathBuf]) -> CliResult<Vec<PathBuf>> {
    let paths = match inputs {
        [dir] if dir.is_dir() => {
            let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
                .map_err(|e| format!("cannot list {}: {e}", dir.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| is_image(p))
                .collect();
            files.sort();
            files
        }
        _ => inputs.to_vec(),
    };
    if paths.len() < 2 {
        return Err(format!(
            "a video needs at least two frames, {} given",
            paths.len()
        ));
    }
    Ok(paths)
}

fn is_image(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
}

fn budget(args: &Args) -> CliResult<Budget> {
    let deadline = match args.deadline_ms {
        None => None,
        Some(ms) if ms.is_finite() && ms >= 0.0 => Some(Duration::from_secs_f64(ms / 1e3)),
        Some(ms) => return Err(format!("--deadline-ms {ms} must be a non-negative number")),
    };
    Ok(Budget {
        deadline,
        converge_below: args.converge_below,
        ..Default::default()
    })
}

fn progress(frames: usize, quiet: bool) -> ProgressBar {
    let bar = ProgressBar::new(frames as u64);
    if quiet || !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    } else {
        bar.set_draw_target(ProgressDrawTarget::stderr());
    }
    if let Ok(style) =
        ProgressStyle::with_template("{bar:40} {pos}/{len} frames, {per_sec}, ETA {eta} {msg}")
    {
        bar.set_style(style);
    }
    bar
}

pub fn run(args: &Args) -> CliResult<()> {
    common::check_iters(&args.common)?;
    let paths = frame_paths(&args.inputs)?;
    let first = common::load_rgb(&paths[0])?;
    let (w, h) = (first.width() as usize, first.height() as usize);
    let model = common::load_model(&args.common.model, &[args.precision])?;
    let bidirectional = args.bidirectional || args.confidence;
    let run = common::Run {
        threads: args.threads,
        precision: args.precision,
    };
    let session = common::session_options(&args.common, run, w, h);
    let options = StreamOptions {
        warm_start: match (args.warm_start_mode, args.warm_start) {
            (Some(mode), _) => mode,
            (None, true) => WarmStart::AddToInitial,
            (None, false) => WarmStart::Off,
        },
        bidirectional,
        consistency: Consistency {
            alpha: args.alpha,
            beta: args.beta,
        },
    };
    let mut stream = Stream::new(&model, session, options).map_err(|e| e.to_string())?;
    stream
        .session_mut()
        .set_budget(budget(args)?)
        .map_err(|e| e.to_string())?;
    std::fs::create_dir_all(&args.output)
        .map_err(|e| format!("cannot create {}: {e}", args.output.display()))?;

    let digits = (paths.len() - 1).to_string().len().max(5);
    let name = |k: usize, suffix: &str| args.output.join(format!("pair_{k:0digits$}{suffix}"));
    let (mut flow, mut backward) = (vec![0f32; 2 * w * h], vec![0f32; 2 * w * h]);
    let mut valid = vec![0u8; w * h];
    let mut times = Vec::with_capacity(paths.len());
    let mut iterations = Vec::with_capacity(paths.len());
    let mut stops = [0usize; 4];
    let bar = progress(paths.len(), args.quiet);
    for (k, path) in paths.iter().enumerate() {
        let rgb = if k == 0 {
            first.clone()
        } else {
            common::load_rgb(path)?
        };
        if (rgb.width() as usize, rgb.height() as usize) != (w, h) {
            return Err(format!(
                "{} is {}x{}, the first frame {w}x{h}: all frames of a video must have one size",
                path.display(),
                rgb.width(),
                rgb.height()
            ));
        }
        let frame = csflow::Image::packed(rgb.as_raw(), w, h, csflow::PixelFormat::Rgb8)
            .map_err(|e| e.to_string())?;
        let mut out = StreamOutput {
            flow: FlowOutput::dense(&mut flow, w),
            backward: bidirectional.then(|| PlaneMut {
                data: &mut backward[..],
                stride: 2 * w,
            }),
            validity: args.confidence.then(|| PlaneMut {
                data: &mut valid[..],
                stride: w,
            }),
        };
        let start = Instant::now();
        let report = stream
            .push(&frame, &mut out)
            .map_err(|e| format!("{}: {e}", path.display()))?;
        let took = start.elapsed();
        bar.inc(1);
        let Some(report) = report else { continue };
        times.push(took);
        iterations.push(report.forward.iterations);
        stops[report.forward.stop as usize] += 1;
        let pair = k - 1;
        write_flo(&name(pair, ".flo"), &flow, w, h)?;
        if bidirectional {
            write_flo(&name(pair, "_backward.flo"), &backward, w, h)?;
        }
        if args.png {
            let rgb = csflow::visualize::flow_to_rgb(&flow, w, h, 2 * w);
            save(&name(pair, ".png"), &rgb, w, h, image::ColorType::Rgb8)?;
        }
        if args.confidence {
            save(
                &name(pair, "_valid.png"),
                &valid,
                w,
                h,
                image::ColorType::L8,
            )?;
        }
    }
    bar.finish_and_clear();
    summary(&stream, &times, &iterations, stops, w, h);
    Ok(())
}

fn write_flo(path: &Path, flow: &[f32], w: usize, h: usize) -> CliResult<()> {
    csflow::flo::write(path, flow, w, h, 2 * w).map_err(|e| e.to_string())
}

fn save(path: &Path, data: &[u8], w: usize, h: usize, color: image::ColorType) -> CliResult<()> {
    image::save_buffer(path, data, w as u32, h as u32, color)
        .map_err(|e| format!("cannot write {}: {e}", path.display()))
}

fn summary(
    stream: &Stream,
    times: &[Duration],
    iterations: &[usize],
    stops: [usize; 4],
    w: usize,
    h: usize,
) {
    let mut ms: Vec<f64> = times.iter().map(|t| t.as_secs_f64() * 1e3).collect();
    ms.sort_by(f64::total_cmp);
    let pairs = ms.len();
    let mean_iters = iterations.iter().sum::<usize>() as f64 / pairs.max(1) as f64;
    let reasons = [
        StopReason::Completed,
        StopReason::MaxIterations,
        StopReason::Deadline,
        StopReason::Converged,
    ];
    let stopped: Vec<String> = reasons
        .iter()
        .zip(stops)
        .filter(|(_, n)| *n > 0)
        .map(|(r, n)| format!("{r:?} {n}"))
        .collect();
    println!(
        "{pairs} pairs of {w}x{h}, {} iterations max, {}: per frame median {:.1} ms, mean {:.1} ms, min {:.1} ms, max {:.1} ms; iterations mean {mean_iters:.2} (stopped: {})",
        stream.session().iters(),
        stream.session().isa(),
        ms[pairs / 2],
        ms.iter().sum::<f64>() / pairs as f64,
        ms[0],
        ms[pairs - 1],
        stopped.join(", ")
    );
}
