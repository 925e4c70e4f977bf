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
        /// Worker threads (default: all cores).
        #[arg(long, default_value_t = 0)]
        threads: usize,
        /// f32 (reference), f16 or int8 (int8 needs a quantized model, as the bundled one is).
        #[arg(long, default_value = "f32", value_parser = parse_precision)]
        precision: Precision,
        #[command(flatten)]
        common: Common,
    },
    /// Per precision profile: median time per frame, arena, peak RSS, speed and flow error against f32
    /// (frames are resized copies of FRAME1/FRAME2; each profile runs in its own process).
    Bench(BenchArgs),
    /// Per quantization point, the relative RMS error of a profile's tensors against f32 on one pair.
    QuantReport {
        frame1: PathBuf,
        frame2: PathBuf,
        #[arg(long, default_value = "int8", value_parser = parse_precision)]
        precision: Precision,
        #[arg(long, default_value_t = 0)]
        threads: usize,
        #[command(flatten)]
        common: Common,
    },
    /// Calibrate the int8 profile on frame pairs and write a model file with its int8 quantization
    /// (the float weights are kept, so the file serves every precision).
    Quantize {
        /// Calibration pairs: a directory (its images in name order, taken two at a time) or
        /// `FRAME1,FRAME2`; repeatable.
        #[arg(long, required = true, num_args = 1..)]
        calib: Vec<String>,
        #[arg(short, long)]
        output: PathBuf,
        /// Worker threads (0: all cores).
        #[arg(long, default_value_t = 0)]
        threads: usize,
        /// Fraction of each tensor's values left outside its int8 range at each end.
        #[arg(long, default_value_t = 1e-4)]
        clip: f64,
        #[command(flatten)]
        common: Common,
    },
}

#[derive(clap::Args)]
struct BenchArgs {
    #[arg(default_value = "examples/frame1.png")]
    frame1: PathBuf,
    #[arg(default_value = "examples/frame2.png")]
    frame2: PathBuf,
    #[arg(long, default_value_t = 436)]
    height: u32,
    #[arg(long, default_value_t = 1024)]
    width: u32,
    /// Timed frames per profile, after one warm-up frame.
    #[arg(long, default_value_t = 5)]
    runs: usize,
    /// Worker threads (0: all cores).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Profiles to measure, comma-separated.
    #[arg(long, default_value = "f32,f16,int8", value_delimiter = ',', value_parser = parse_precision)]
    precision: Vec<Precision>,
    /// Internal: measure the one profile in this process, write its flow to this .flo file and print
    /// one `key=value` line for the parent.
    #[arg(long, hide = true)]
    child: Option<PathBuf>,
    #[command(flatten)]
    common: Common,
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

/// What a session needs beyond the common options.
struct Run {
    threads: usize,
    precision: Precision,
}

fn session(
    common: &Common,
    run: Run,
    model: &Model,
    width: u32,
    height: u32,
) -> CliResult<Session<'static>> {
    let options = SessionOptions {
        max_width: width as usize,
        max_height: height as usize,
        iters: common.iters.unwrap_or(0),
        threads: run.threads,
        pad_mode: common.pad,
        precision: run.precision,
        max_isa: common.max_isa,
        ..Default::default()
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
    run: Run,
    common: &Common,
) -> CliResult<()> {
    let (a, b) = (load_rgb(frame1)?, load_rgb(frame2)?);
    let (f1, f2) = frames(&a, &b)?;
    let model = load_model(&common.model)?;
    let threads = rayon_threads(run.threads);
    let mut session = session(common, run, &model, a.width(), a.height())?;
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
        "{w}x{h}, {} iterations, {threads} threads, {}: {:.3} s",
        session.iters(),
        session.isa(),
        seconds
    );
    Ok(())
}

/// The calibration pairs named by `--calib` values, in order.
fn calibration_pairs(values: &[String]) -> CliResult<Vec<(PathBuf, PathBuf)>> {
    let mut pairs = Vec::new();
    for value in values {
        let path = Path::new(value);
        if path.is_dir() {
            let mut images: Vec<PathBuf> = std::fs::read_dir(path)
                .map_err(|e| format!("cannot list {value}: {e}"))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    let ext = p.extension().and_then(|e| e.to_str()).unwrap_or("");
                    ["png", "jpg", "jpeg", "ppm"].contains(&ext.to_ascii_lowercase().as_str())
                })
                .collect();
            images.sort();
            if images.is_empty() || images.len() % 2 != 0 {
                return Err(format!(
                    "{value} holds {} images: a calibration directory needs pairs (an even, non-zero count)",
                    images.len()
                ));
            }
            pairs.extend(images.chunks_exact(2).map(|p| (p[0].clone(), p[1].clone())));
        } else {
            match value.split_once(',') {
                Some((a, b)) => pairs.push((a.into(), b.into())),
                None => {
                    return Err(format!(
                        "--calib {value}: not a directory nor FRAME1,FRAME2"
                    ))
                }
            }
        }
    }
    Ok(pairs)
}

fn quantize(
    calib: &[String],
    output: &Path,
    threads: usize,
    clip: f64,
    common: &Common,
) -> CliResult<()> {
    let pairs = calibration_pairs(calib)?;
    let images: Vec<(image::RgbImage, image::RgbImage)> = pairs
        .iter()
        .map(|(a, b)| Ok((load_rgb(a)?, load_rgb(b)?)))
        .collect::<CliResult<_>>()?;
    let frames: Vec<(Image, Image)> = images
        .iter()
        .map(|(a, b)| frames(a, b))
        .collect::<CliResult<_>>()?;
    let model_bytes = match &common.model {
        Some(p) => {
            std::fs::read(p).map_err(|e| format!("cannot read model {}: {e}", p.display()))?
        }
        None => csflow::bundled_model_bytes()
            .ok_or("this build has no bundled model: pass --model")?
            .to_vec(),
    };
    let name = |p: &Path| {
        p.file_name()
            .map_or_else(String::new, |n| n.to_string_lossy().into_owned())
    };
    let description = pairs
        .iter()
        .map(|(a, b)| format!("{}+{}", name(a), name(b)))
        .collect::<Vec<_>>()
        .join(" ");
    if common.iters == Some(0) {
        return Err("--iters must be at least 1".into());
    }
    let options = csflow::QuantizeOptions {
        iters: common.iters.unwrap_or(0),
        pad_mode: common.pad,
        threads,
        max_isa: common.max_isa,
        clip,
        description,
    };
    let start = Instant::now();
    let bytes = csflow::quantize(&model_bytes, &frames, &options).map_err(|e| e.to_string())?;
    std::fs::write(output, &bytes)
        .map_err(|e| format!("cannot write {}: {e}", output.display()))?;
    eprintln!(
        "calibrated on {} pairs in {:.1} s; wrote {} ({} bytes)",
        pairs.len(),
        start.elapsed().as_secs_f64(),
        output.display(),
        bytes.len()
    );
    Ok(())
}

fn quant_report(
    frame1: &Path,
    frame2: &Path,
    precision: Precision,
    threads: usize,
    common: &Common,
) -> CliResult<()> {
    let (a, b) = (load_rgb(frame1)?, load_rgb(frame2)?);
    let (f1, f2) = frames(&a, &b)?;
    let model = load_model(&common.model)?;
    let run = Run { threads, precision };
    let options = *session(common, run, &model, a.width(), a.height())?.options();
    let report =
        csflow::quantization_report(&model, &f1, &f2, options).map_err(|e| e.to_string())?;
    println!(
        "{:<44} {:>5} {:>12} {:>12}",
        "point", "times", "rel RMS 1st", "rel RMS last"
    );
    for p in report {
        println!(
            "{:<44} {:>5} {:>12.5} {:>12.5}",
            p.name, p.occurrences, p.first, p.last
        );
    }
    Ok(())
}

fn rayon_threads(threads: usize) -> usize {
    if threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        threads
    }
}

fn profile_name(precision: Precision) -> String {
    format!("{precision:?}").to_ascii_lowercase()
}

/// One profile measured by a child process.
struct Measured {
    isa: String,
    median_s: f64,
    runs: String,
    arena_bytes: usize,
    peak_rss_bytes: usize,
    flow: Vec<f32>,
}

/// `csflow bench`: runs every profile in a child process of this executable (so that each peak RSS is that
/// profile's alone), then prints one row per profile, compared with f32, and a JSON summary line.
fn bench(args: &BenchArgs) -> CliResult<()> {
    if let Some(out) = &args.child {
        return bench_child(args, out);
    }
    let iters = match args.common.iters {
        Some(n) => n,
        None => load_model(&args.common.model)?.info().default_iters,
    };
    let isa = Isa::resolve(args.common.max_isa)?;
    let threads = rayon_threads(args.threads);
    println!(
        "csflow bench: {}x{} (WxH), {iters} iterations, {threads} threads, CPU ISA {isa} (detected {}), median of {} frames after 1 warm-up",
        args.width,
        args.height,
        Isa::detected(),
        args.runs
    );
    let results: Vec<(Precision, CliResult<Measured>)> = args
        .precision
        .iter()
        .map(|&p| (p, bench_in_child(args, p)))
        .collect();
    let reference = results.iter().find_map(|(p, r)| match r {
        Ok(m) if *p == Precision::F32 => Some(m),
        _ => None,
    });
    println!(
        "{:<8}{:<8}{:>10}{:>11}{:>11}{:>10}{:>10}{:>10}{:>10}",
        "profile",
        "isa",
        "s/frame",
        "arena MiB",
        "peak MiB",
        "speed",
        "arena",
        "EPE mean",
        "EPE p99"
    );
    let mib = |bytes: usize| bytes as f64 / (1 << 20) as f64;
    let mut json = Vec::new();
    for (p, result) in &results {
        let name = profile_name(*p);
        let m = match result {
            Ok(m) => m,
            Err(e) => {
                println!("{name:<8}error: {e}");
                json.push(format!(
                    "{{\"precision\":\"{name}\",\"error\":\"{}\"}}",
                    json_escape(e)
                ));
                continue;
            }
        };
        let (speed, arena, (mean, p99)) = match reference {
            Some(r) => (
                r.median_s / m.median_s,
                m.arena_bytes as f64 / r.arena_bytes as f64,
                epe_stats(&m.flow, &r.flow),
            ),
            None => (f64::NAN, f64::NAN, (f64::NAN, f64::NAN)),
        };
        println!(
            "{name:<8}{:<8}{:>10.3}{:>11.1}{:>11.1}{:>10.2}{:>10.2}{:>10.4}{:>10.4}",
            m.isa,
            m.median_s,
            mib(m.arena_bytes),
            mib(m.peak_rss_bytes),
            speed,
            arena,
            mean,
            p99
        );
        json.push(format!(
            "{{\"precision\":\"{name}\",\"isa\":\"{}\",\"median_s\":{:.4},\"runs\":[{}],\"arena_bytes\":{},\"peak_rss_bytes\":{},\"epe_mean\":{},\"epe_p99\":{}}}",
            m.isa, m.median_s, m.runs, m.arena_bytes, m.peak_rss_bytes, json_number(mean), json_number(p99)
        ));
    }
    println!("speed = f32 s/frame / profile s/frame; arena = profile arena / f32 arena; EPE against the f32 flow");
    // The summary keeps the single-profile fields of earlier versions (f32's) for tools/bench_compare.py.
    let f32_fields = reference.map_or(String::new(), |r| {
        format!(
            "\"precision\":\"F32\",\"isa\":\"{}\",\"median_s\":{:.4},\"runs\":[{}],\"arena_bytes\":{},",
            r.isa, r.median_s, r.runs, r.arena_bytes
        )
    });
    println!(
        "{{\"runtime\":\"csflow\",\"height\":{},\"width\":{},\"iters\":{iters},\"threads\":{threads},{f32_fields}\"profiles\":[{}]}}",
        args.height,
        args.width,
        json.join(",")
    );
    match results.iter().find(|(p, _)| *p == Precision::F32) {
        Some((_, Err(e))) => Err(format!("f32 failed: {e}")),
        _ => Ok(()),
    }
}

/// Runs `csflow bench --child` for one profile and reads back its result line and flow.
fn bench_in_child(args: &BenchArgs, precision: Precision) -> CliResult<Measured> {
    let name = profile_name(precision);
    let flo = std::env::temp_dir().join(format!("csflow-bench-{}-{name}.flo", std::process::id()));
    let exe = std::env::current_exe().map_err(|e| format!("cannot find this executable: {e}"))?;
    let mut command = std::process::Command::new(exe);
    command.arg("bench").arg(&args.frame1).arg(&args.frame2);
    for (flag, value) in [
        ("--width", args.width.to_string()),
        ("--height", args.height.to_string()),
        ("--runs", args.runs.to_string()),
        ("--threads", args.threads.to_string()),
        ("--precision", name),
        ("--pad", format!("{:?}", args.common.pad)),
    ] {
        command.arg(flag).arg(value);
    }
    if let Some(model) = &args.common.model {
        command.arg("--model").arg(model);
    }
    if let Some(iters) = args.common.iters {
        command.arg("--iters").arg(iters.to_string());
    }
    if let Some(isa) = args.common.max_isa {
        command.arg("--max-isa").arg(isa.name());
    }
    let output = command
        .arg("--child")
        .arg(&flo)
        .output()
        .map_err(|e| format!("cannot start the child process: {e}"))?;
    let flow = csflow::flo::read(&flo);
    let _ = std::fs::remove_file(&flo);
    if !output.status.success() {
        let stderr = String::from_utf8_lossy(&output.stderr);
        let last = stderr.lines().rev().find(|l| !l.trim().is_empty());
        return Err(match last {
            Some(line) => line.trim_start_matches("csflow: error: ").to_string(),
            None => format!("the child process failed ({})", output.status),
        });
    }
    let stdout = String::from_utf8_lossy(&output.stdout);
    let fields: std::collections::HashMap<&str, &str> = stdout
        .split_whitespace()
        .filter_map(|kv| kv.split_once('='))
        .collect();
    let field = |key: &str| {
        fields
            .get(key)
            .copied()
            .ok_or_else(|| format!("the child printed no {key}: {stdout:?}"))
    };
    let number =
        |key: &str| -> CliResult<usize> { field(key)?.parse().map_err(|e| format!("{key}: {e}")) };
    Ok(Measured {
        isa: field("isa")?.to_string(),
        median_s: field("median_s")?
            .parse()
            .map_err(|e| format!("median_s: {e}"))?,
        runs: field("runs")?.to_string(),
        arena_bytes: number("arena_bytes")?,
        peak_rss_bytes: number("peak_rss_bytes")?,
        flow: flow.map_err(|e| e.to_string())?.2,
    })
}

/// The child: one profile, one warm-up frame, `runs` timed frames; writes the last flow to `out`.
fn bench_child(args: &BenchArgs, out: &Path) -> CliResult<()> {
    let &[precision] = args.precision.as_slice() else {
        return Err("--child measures exactly one --precision".into());
    };
    let (width, height) = (args.width, args.height);
    let resize = |i: image::RgbImage| {
        image::imageops::resize(&i, width, height, image::imageops::FilterType::Triangle)
    };
    let (a, b) = (
        resize(load_rgb(&args.frame1)?),
        resize(load_rgb(&args.frame2)?),
    );
    let (f1, f2) = frames(&a, &b)?;
    let model = load_model(&args.common.model)?;
    let run = Run {
        threads: args.threads,
        precision,
    };
    let mut session = session(&args.common, run, &model, width, height)?;
    let (w, h) = (f1.width, f1.height);
    let mut flow = vec![0f32; w * h * 2];
    let mut times = Vec::with_capacity(args.runs);
    for run in 0..=args.runs {
        let start = Instant::now();
        session
            .run(&f1, &f2, &mut FlowOutput::dense(&mut flow, w))
            .map_err(|e| e.to_string())?;
        if run > 0 {
            times.push(start.elapsed().as_secs_f64());
        }
    }
    csflow::flo::write(out, &flow, w, h, 2 * w).map_err(|e| e.to_string())?;
    let runs = times
        .iter()
        .map(|t| format!("{t:.4}"))
        .collect::<Vec<_>>()
        .join(",");
    times.sort_by(f64::total_cmp);
    let median = times.get(times.len() / 2).copied().unwrap_or(f64::NAN);
    println!(
        "isa={} median_s={median:.6} runs={runs} arena_bytes={} peak_rss_bytes={}",
        session.isa(),
        session.arena_bytes(),
        peak_rss_bytes()?
    );
    Ok(())
}

/// This process's peak resident set (`VmHWM`), in bytes.
fn peak_rss_bytes() -> CliResult<usize> {
    let status = std::fs::read_to_string("/proc/self/status")
        .map_err(|e| format!("cannot read /proc/self/status: {e}"))?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<usize>().ok())
        .map(|kib| kib * 1024)
        .ok_or_else(|| "no VmHWM in /proc/self/status".into())
}

/// Mean and 99th-percentile (nearest rank) end-point error between two interleaved flows.
fn epe_stats(flow: &[f32], reference: &[f32]) -> (f64, f64) {
    if flow.len() != reference.len() || flow.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mut epe: Vec<f64> = flow
        .chunks_exact(2)
        .zip(reference.chunks_exact(2))
        .map(|(a, b)| f64::from(a[0] - b[0]).hypot(f64::from(a[1] - b[1])))
        .collect();
    let mean = epe.iter().sum::<f64>() / epe.len() as f64;
    let rank = ((0.99 * epe.len() as f64).ceil() as usize).clamp(1, epe.len()) - 1;
    let (_, p99, _) = epe.select_nth_unstable_by(rank, f64::total_cmp);
    (mean, *p99)
}

fn json_escape(s: &str) -> String {
    s.chars()
        .flat_map(|c| match c {
            '"' | '\\' => vec!['\\', c],
            c if c.is_control() => format!("\\u{:04x}", c as u32).chars().collect(),
            c => vec![c],
        })
        .collect()
}

fn json_number(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.6}")
    } else {
        "null".into()
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Flow {
            frame1,
            frame2,
            output,
            png,
            threads,
            precision,
            common,
        } => {
            let run = Run {
                threads: *threads,
                precision: *precision,
            };
            flow(frame1, frame2, output, png.as_deref(), run, common)
        }
        Command::Bench(args) => bench(args),
        Command::QuantReport {
            frame1,
            frame2,
            precision,
            threads,
            common,
        } => quant_report(frame1, frame2, *precision, *threads, common),
        Command::Quantize {
            calib,
            output,
            threads,
            clip,
            common,
        } => quantize(calib, output, *threads, *clip, common),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("csflow: error: {message}");
            ExitCode::FAILURE
        }
    }
}
