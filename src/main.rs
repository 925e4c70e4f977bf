//! `csflow` command line: flow for two frames, and the benchmark.

use clap::{Parser, Subcommand};
use csflow::{
    FlowOutput, Image, Isa, Model, PadMode, PixelFormat, Precision, Session, SessionOptions,
};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

#[derive(Parser)]
#[command(name = "csflow", version, about = "CSFlow optical flow on the CPU")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Args)]
struct Common {
    /// Model file (safetensors from tools/convert.py); default: the bundled model.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Refinement iterations (default: the model's, 12 for the bundled one).
    #[arg(long)]
    iters: Option<usize>,
    /// Padding mode: sintel (rows split top/bottom) or kitti (rows at the bottom).
    #[arg(long, default_value = "sintel", value_parser = parse_pad)]
    pad: PadMode,
    /// Worker threads (default: all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// f32 (f16 and int8 are not implemented yet).
    #[arg(long, default_value = "f32", value_parser = parse_precision)]
    precision: Precision,
    /// Widest instruction set: scalar, avx2, avx512 or vnni.
    #[arg(long, value_parser = parse_isa)]
    max_isa: Option<Isa>,
}

#[derive(Subcommand)]
enum Command {
    /// Flow from FRAME1 to FRAME2, written as Middlebury .flo (and optionally a colour PNG).
    Flow {
        frame1: PathBuf,
        frame2: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        /// Also write the colour-wheel visualisation here.
        #[arg(long)]
        png: Option<PathBuf>,
        #[command(flatten)]
        common: Common,
    },
    /// Median time per frame at a given size (frames are resized copies of FRAME1/FRAME2).
    Bench {
        frame1: PathBuf,
        frame2: PathBuf,
        #[arg(long, default_value_t = 436)]
        height: u32,
        #[arg(long, default_value_t = 1024)]
        width: u32,
        #[arg(long, default_value_t = 5)]
        runs: usize,
        #[command(flatten)]
        common: Common,
    },
}

fn parse_pad(s: &str) -> Result<PadMode, String> {
    PadMode::parse(s).ok_or_else(|| format!("{s:?} is not sintel or kitti"))
}
fn parse_precision(s: &str) -> Result<Precision, String> {
    Precision::parse(s).ok_or_else(|| format!("{s:?} is not f32, f16 or int8"))
}
fn parse_isa(s: &str) -> Result<Isa, String> {
    Isa::parse(s).ok_or_else(|| format!("{s:?} is not scalar, avx2, avx512 or vnni"))
}

type CliResult<T> = Result<T, String>;

fn load_rgb(path: &Path) -> CliResult<image::RgbImage> {
    Ok(image::open(path)
        .map_err(|e| format!("cannot read image {}: {e}", path.display()))?
        .to_rgb8())
}

fn load_model(path: &Option<PathBuf>) -> CliResult<Model> {
    match path {
        Some(p) => Model::from_file(p),
        None => Model::bundled(),
    }
    .map_err(|e| e.to_string())
}

fn session(common: &Common, model: &Model, width: u32, height: u32) -> CliResult<Session<'static>> {
    let options = SessionOptions {
        max_width: width as usize,
        max_height: height as usize,
        iters: common.iters.unwrap_or(0),
        threads: common.threads,
        pad_mode: common.pad,
        precision: common.precision,
        max_isa: common.max_isa,
    };
    if common.iters == Some(0) {
        return Err("--iters must be at least 1".into());
    }
    Session::new(model, options).map_err(|e| e.to_string())
}

fn frames<'a>(a: &'a image::RgbImage, b: &'a image::RgbImage) -> CliResult<(Image<'a>, Image<'a>)> {
    if a.dimensions() != b.dimensions() {
        return Err(format!(
            "frames differ in size: {}x{} and {}x{}",
            a.width(),
            a.height(),
            b.width(),
            b.height()
        ));
    }
    let image = |i: &'a image::RgbImage| {
        Image::packed(
            i.as_raw(),
            i.width() as usize,
            i.height() as usize,
            PixelFormat::Rgb8,
        )
        .map_err(|e| e.to_string())
    };
    Ok((image(a)?, image(b)?))
}

fn flow(
    frame1: &Path,
    frame2: &Path,
    output: &Path,
    png: Option<&Path>,
    common: &Common,
) -> CliResult<()> {
    let (a, b) = (load_rgb(frame1)?, load_rgb(frame2)?);
    let (f1, f2) = frames(&a, &b)?;
    let model = load_model(&common.model)?;
    let mut session = session(common, &model, a.width(), a.height())?;
    let (w, h) = (f1.width, f1.height);
    let mut flow = vec![0f32; w * h * 2];
    let start = Instant::now();
    session
        .run(&f1, &f2, &mut FlowOutput::dense(&mut flow, w))
        .map_err(|e| e.to_string())?;
    let seconds = start.elapsed().as_secs_f64();
    csflow::flo::write(output, &flow, w, h, 2 * w).map_err(|e| e.to_string())?;
    if let Some(png) = png {
        let rgb = csflow::visualize::flow_to_rgb(&flow, w, h, 2 * w);
        image::save_buffer(png, &rgb, w as u32, h as u32, image::ColorType::Rgb8)
            .map_err(|e| format!("cannot write {}: {e}", png.display()))?;
    }
    eprintln!(
        "{w}x{h}, {} iterations, {} threads, {}: {:.3} s",
        session.iters(),
        rayon_threads(common),
        session.isa(),
        seconds
    );
    Ok(())
}

fn rayon_threads(common: &Common) -> usize {
    if common.threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        common.threads
    }
}

fn bench(
    frame1: &Path,
    frame2: &Path,
    width: u32,
    height: u32,
    runs: usize,
    common: &Common,
) -> CliResult<()> {
    let resize = |i: image::RgbImage| {
        image::imageops::resize(&i, width, height, image::imageops::FilterType::Triangle)
    };
    let (a, b) = (resize(load_rgb(frame1)?), resize(load_rgb(frame2)?));
    let (f1, f2) = frames(&a, &b)?;
    let model = load_model(&common.model)?;
    let mut session = session(common, &model, width, height)?;
    let (w, h) = (f1.width, f1.height);
    let mut flow = vec![0f32; w * h * 2];
    let mut times = Vec::with_capacity(runs);
    for run in 0..=runs {
        let start = Instant::now();
        session
            .run(&f1, &f2, &mut FlowOutput::dense(&mut flow, w))
            .map_err(|e| e.to_string())?;
        if run > 0 {
            times.push(start.elapsed().as_secs_f64());
        }
    }
    times.sort_by(f64::total_cmp);
    let median = if times.is_empty() {
        f64::NAN
    } else {
        times[times.len() / 2]
    };
    let list = times
        .iter()
        .map(|t| format!("{t:.4}"))
        .collect::<Vec<_>>()
        .join(",");
    println!(
        "{{\"runtime\":\"csflow\",\"precision\":\"{:?}\",\"isa\":\"{}\",\"height\":{h},\"width\":{w},\"iters\":{},\"threads\":{},\"median_s\":{median:.4},\"runs\":[{list}],\"arena_bytes\":{}}}",
        common.precision,
        session.isa(),
        session.iters(),
        rayon_threads(common),
        session.arena_bytes()
    );
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Flow {
            frame1,
            frame2,
            output,
            png,
            common,
        } => flow(frame1, frame2, output, png.as_deref(), common),
        Command::Bench {
            frame1,
            frame2,
            height,
            width,
            runs,
            common,
        } => bench(frame1, frame2, *width, *height, *runs, common),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("csflow: error: {message}");
            ExitCode::FAILURE
        }
    }
}
