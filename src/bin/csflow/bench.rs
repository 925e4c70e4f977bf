//! `csflow bench`: every precision profile on the same frames, each in its own process (so that each
//! peak RSS is that profile's alone), compared with f32; with `--rounds`, the profiles take turns, so
//! that a slow spell of the machine falls on every profile instead of on one.

use crate::common::{self, CliResult, Common, Run};
use csflow::{FlowOutput, Isa, Precision, Stage, StageTimes};
use std::path::{Path, PathBuf};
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
    /// Timed frames per profile and round, after one warm-up frame.
    #[arg(long, default_value_t = 5)]
    runs: usize,
    /// Rounds: each measures every profile once, in turn (a process per profile and round); speeds are
    /// the median over the rounds of each round's ratio to f32.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=100))]
    rounds: u32,
    /// Worker threads (0: all cores).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Profiles to measure, comma-separated.
    #[arg(long, default_value = "f32,f16,int8", value_delimiter = ',', value_parser = common::parse_precision)]
    precision: Vec<Precision>,
    /// Peak multiply-accumulate rate of this machine for the stage table, in GMAC/s (default: the
    /// figures of ../shared/perf/anchors.md for the ISA and precision, int8 without VNNI at twice the
    /// f32 peak, scaled by the threads).
    #[arg(long)]
    peak_gmacs: Option<f64>,
    /// Internal: measure the one profile in this process, write its flow to this .flo file and print
    /// one `key=value` line for the parent.
    #[arg(long, hide = true)]
    child: Option<PathBuf>,
    #[command(flatten)]
    common: Common,
}

/// One profile measured by a child process, or by one per round (`merge`).
struct Measured {
    isa: String,
    median_s: f64,
    /// The median of each round's frames.
    round_medians: Vec<f64>,
    /// Every timed frame's seconds, round after round.
    runs: Vec<f64>,
    arena_bytes: usize,
    peak_rss_bytes: usize,
    /// Median seconds, MACs and calls of each stage over the timed frames.
    stages: Vec<(f64, u64, u32)>,
    flow: Vec<f32>,
}

/// `csflow bench`: runs every profile in a child process of this executable (so that each peak RSS is that
/// profile's alone), then prints one row per profile, compared with f32, and a JSON summary line.
pub fn run(args: &Args) -> CliResult<()> {
    if let Some(out) = &args.child {
        return bench_child(args, out);
    }
    let iters = match args.common.iters {
        Some(n) => n,
        None => {
            common::load_model(&args.common.model, &[])?
                .info()
                .default_iters
        }
    };
    let isa = Isa::resolve(args.common.max_isa)?;
    let threads = common::rayon_threads(args.threads);
    println!(
        "csflow bench: {}x{} (WxH), {iters} iterations, {threads} threads, CPU ISA {isa} (detected {}), median of {} frames after 1 warm-up, {} round(s)",
        args.width,
        args.height,
        Isa::detected(),
        args.runs,
        args.rounds
    );
    let results = measure_in_rounds(args);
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
        let name = common::profile_name(*p);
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
                median(
                    r.round_medians
                        .iter()
                        .zip(&m.round_medians)
                        .map(|(r, m)| r / m)
                        .collect(),
                ),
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
            "{{\"precision\":\"{name}\",\"isa\":\"{}\",\"median_s\":{:.4},\"runs\":[{}],\"round_medians\":[{}],\"speed\":{},\"arena_bytes\":{},\"peak_rss_bytes\":{},\"epe_mean\":{},\"epe_p99\":{},\"stages\":[{}]}}",
            m.isa, m.median_s, seconds_list(&m.runs), seconds_list(&m.round_medians), json_number(speed), m.arena_bytes, m.peak_rss_bytes, json_number(mean), json_number(p99), stages_json(m)
        ));
    }
    println!("speed = f32 s/frame / profile s/frame (with rounds: the median of each round's ratio); arena = profile arena / f32 arena; EPE against the f32 flow");
    if args.rounds > 1 {
        for (p, result) in &results {
            if let Ok(m) = result {
                println!(
                    "  {} s/frame by round: {}",
                    common::profile_name(*p),
                    seconds_list(&m.round_medians)
                );
            }
        }
    }
    for (p, result) in &results {
        if let Ok(m) = result {
            let peak = args
                .peak_gmacs
                .unwrap_or_else(|| assumed_peak(*p, &m.isa, threads));
            print_stages(&common::profile_name(*p), m, peak);
        }
    }
    // The summary keeps the single-profile fields of earlier versions (f32's) for tools/bench_compare.py.
    let f32_fields = reference.map_or(String::new(), |r| {
        format!(
            "\"precision\":\"F32\",\"isa\":\"{}\",\"median_s\":{:.4},\"runs\":[{}],\"arena_bytes\":{},",
            r.isa, r.median_s, seconds_list(&r.runs), r.arena_bytes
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

/// Every profile in a child process per round, the profiles in turn within each round; a profile that
/// fails keeps its first error and is not run again.
fn measure_in_rounds(args: &Args) -> Vec<(Precision, CliResult<Measured>)> {
    let mut rounds: Vec<(Precision, CliResult<Vec<Measured>>)> = args
        .precision
        .iter()
        .map(|&p| (p, Ok(Vec::new())))
        .collect();
    for _ in 0..args.rounds {
        for (p, result) in &mut rounds {
            if let Ok(done) = result {
                match bench_in_child(args, *p) {
                    Ok(m) => done.push(m),
                    Err(e) => *result = Err(e),
                }
            }
        }
    }
    rounds
        .into_iter()
        .map(|(p, result)| (p, result.map(merge)))
        .collect()
}

/// One profile's rounds as one measurement: the median over all frames, each stage's median over the
/// rounds' medians, the largest peak RSS, the last round's flow (every round's is the same).
fn merge(rounds: Vec<Measured>) -> Measured {
    let stages = (0..Stage::ALL.len())
        .map(|i| {
            let (_, macs, calls) = rounds[0].stages[i];
            (
                median(rounds.iter().map(|m| m.stages[i].0).collect()),
                macs,
                calls,
            )
        })
        .collect();
    let runs: Vec<f64> = rounds.iter().flat_map(|m| m.runs.iter().copied()).collect();
    let peak_rss_bytes = rounds.iter().map(|m| m.peak_rss_bytes).max().unwrap_or(0);
    let round_medians = rounds.iter().map(|m| m.median_s).collect();
    let last = rounds.into_iter().last().expect("at least one round");
    Measured {
        median_s: median(runs.clone()),
        round_medians,
        runs,
        peak_rss_bytes,
        stages,
        ..last
    }
}

/// The median (of an even count, the mean of the middle two; NaN for none).
fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    match values.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => values[n / 2],
        n => (values[n / 2 - 1] + values[n / 2]) / 2.0,
    }
}

fn seconds_list(values: &[f64]) -> String {
    values
        .iter()
        .map(|t| format!("{t:.4}"))
        .collect::<Vec<_>>()
        .join(",")
}

/// Runs `csflow bench --child` for one profile and reads back its result line and flow.
fn bench_in_child(args: &Args, precision: Precision) -> CliResult<Measured> {
    let name = common::profile_name(precision);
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
        (
            "--encoder-bands",
            common::encoder_bands_name(args.common.encoder_bands).into(),
        ),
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
    let median_s: f64 = field("median_s")?
        .parse()
        .map_err(|e| format!("median_s: {e}"))?;
    let runs = field("runs")?
        .split(',')
        .filter(|t| !t.is_empty())
        .map(|t| t.parse().map_err(|e| format!("runs: {e}")))
        .collect::<CliResult<_>>()?;
    Ok(Measured {
        isa: field("isa")?.to_string(),
        median_s,
        round_medians: vec![median_s],
        runs,
        arena_bytes: number("arena_bytes")?,
        peak_rss_bytes: number("peak_rss_bytes")?,
        stages: parse_stages(field("stages")?)?,
        flow: flow.map_err(|e| e.to_string())?.2,
    })
}

/// The child: one profile, one warm-up frame, `runs` timed frames; writes the last flow to `out`.
fn bench_child(args: &Args, out: &Path) -> CliResult<()> {
    let &[precision] = args.precision.as_slice() else {
        return Err("--child measures exactly one --precision".into());
    };
    let (width, height) = (args.width, args.height);
    let resize = |i: image::RgbImage| {
        image::imageops::resize(&i, width, height, image::imageops::FilterType::Triangle)
    };
    let (a, b) = (
        resize(common::load_rgb(&args.frame1)?),
        resize(common::load_rgb(&args.frame2)?),
    );
    let (f1, f2) = common::frames(&a, &b)?;
    let model = common::load_model(&args.common.model, &[precision])?;
    let run = Run {
        threads: args.threads,
        precision,
    };
    let mut session = common::session(&args.common, run, &model, width, height)?;
    session.set_stage_timing(true);
    let (w, h) = (f1.width, f1.height);
    let mut flow = vec![0f32; w * h * 2];
    let mut times = Vec::with_capacity(args.runs);
    let mut stages = Vec::with_capacity(args.runs);
    for run in 0..=args.runs {
        let start = Instant::now();
        session
            .run(&f1, &f2, &mut FlowOutput::dense(&mut flow, w))
            .map_err(|e| e.to_string())?;
        if run > 0 {
            times.push(start.elapsed().as_secs_f64());
            stages.push(session.stage_times());
        }
    }
    csflow::flo::write(out, &flow, w, h, 2 * w).map_err(|e| e.to_string())?;
    println!(
        "isa={} median_s={:.6} runs={} arena_bytes={} peak_rss_bytes={} stages={}",
        session.isa(),
        median(times.clone()),
        seconds_list(&times),
        session.arena_bytes(),
        peak_rss_bytes()?,
        format_stages(&stages)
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

/// Each stage's median seconds over the runs, with its MACs and calls, as `s:macs:calls` joined by `;`.
fn format_stages(runs: &[StageTimes]) -> String {
    Stage::ALL
        .iter()
        .map(|&stage| {
            let median = median(runs.iter().map(|r| r.get(stage).seconds).collect());
            let last = runs.last().map(|r| r.get(stage)).unwrap_or_default();
            format!("{median:.6}:{}:{}", last.macs, last.calls)
        })
        .collect::<Vec<_>>()
        .join(";")
}

fn parse_stages(text: &str) -> CliResult<Vec<(f64, u64, u32)>> {
    let stages: Vec<(f64, u64, u32)> = text
        .split(';')
        .map(|stage| {
            let mut parts = stage.split(':');
            let mut next = || parts.next().ok_or("short stage record");
            Ok((
                next()?.parse().map_err(|_| "bad stage seconds")?,
                next()?.parse().map_err(|_| "bad stage MACs")?,
                next()?.parse().map_err(|_| "bad stage calls")?,
            ))
        })
        .collect::<Result<_, &str>>()?;
    if stages.len() != Stage::ALL.len() {
        return Err(format!("the child reported {} stages", stages.len()));
    }
    Ok(stages)
}

/// The machine's peak GMAC/s for a profile: anchors.md's two-thread figures (AVX-512 FMA 207, AVX2
/// FMA 106, VNNI 760; f16 computes in f32; the scalar path's 13 is an estimate, not measured), scaled
/// linearly by the worker threads. Without VNNI, int8 multiplies with `vpmaddwd`, 16 (AVX2) or 32
/// (AVX-512) products per instruction where an FMA makes 8 or 16, at the FMA's issue rate (measured on
/// an AVX2 host; assumed for AVX-512): twice the f32 peak.
fn assumed_peak(precision: Precision, isa: &str, threads: usize) -> f64 {
    let two_threads = match (precision, isa) {
        (Precision::Int8, "vnni") => 760.0,
        (Precision::Int8, "avx512") => 414.0,
        (Precision::Int8, "avx2") => 212.0,
        (_, "avx512" | "vnni") => 207.0,
        (_, "avx2") => 106.0,
        _ => 13.0,
    };
    two_threads * threads as f64 / 2.0
}

/// The stage table of one profile: median time per stage, its share, and the rate it achieved.
fn print_stages(name: &str, m: &Measured, peak: f64) {
    println!(
        "  {name} by stage (medians; GMAC = nominal multiply-accumulates; peak {peak:.0} GMAC/s):"
    );
    println!(
        "  {:<26}{:>7}{:>10}{:>8}{:>9}{:>9}{:>8}",
        "stage", "calls", "ms", "share", "GMAC", "GMAC/s", "% peak"
    );
    let total: f64 = m.stages.iter().map(|s| s.0).sum();
    for (stage, &(seconds, macs, calls)) in Stage::ALL.iter().zip(&m.stages) {
        let gmac = macs as f64 * 1e-9;
        let rate = gmac / seconds;
        println!(
            "  {:<26}{calls:>7}{:>10.1}{:>7.1}%{gmac:>9.2}{rate:>9.1}{:>7.1}%",
            stage.name(),
            seconds * 1e3,
            100.0 * seconds / total,
            100.0 * rate / peak
        );
    }
    let gmac: f64 = m.stages.iter().map(|s| s.1 as f64 * 1e-9).sum();
    println!(
        "  {:<26}{:>7}{:>10.1}{:>7.1}%{gmac:>9.2}{:>9.1}{:>7.1}%",
        "all stages",
        "",
        total * 1e3,
        100.0,
        gmac / total,
        100.0 * gmac / total / peak
    );
}

fn stages_json(m: &Measured) -> String {
    Stage::ALL
        .iter()
        .zip(&m.stages)
        .map(|(stage, (seconds, macs, calls))| {
            format!(
                "{{\"stage\":\"{}\",\"median_s\":{seconds:.6},\"macs\":{macs},\"calls\":{calls}}}",
                stage.name()
            )
        })
        .collect::<Vec<_>>()
        .join(",")
}
