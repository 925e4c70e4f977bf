//! `csflow eval`: a benchmark's pairs through one or more precision profiles in one pass, scored by the
//! benchmark's protocol, with a summary table on stdout and every pair's figures as JSON.

use crate::common::{self, CliResult, Common, Run};
use crate::datasets::{self, Dataset, Pair};
use csflow::formats::{self, FlowMap};
use csflow::metrics::FlowErrors;
use csflow::{FlowOutput, Isa, PadMode, Precision, Session};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::{json, Value};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// Layout of ROOT.
    #[arg(long, value_enum)]
    dataset: Dataset,
    /// The dataset's root directory (for `list`: the list file, `FRAME1 FRAME2 [GT]` per line).
    root: PathBuf,
    /// Split directory (Sintel, KITTI: default training) or FlyingChairs split (training,
    /// validation (default) or all, by FlyingChairs_train_val.txt).
    #[arg(long)]
    split: Option<String>,
    /// Sintel passes, comma-separated.
    #[arg(long = "pass", value_delimiter = ',', default_value = "clean,final")]
    passes: Vec<String>,
    /// Profiles to run on every pair, comma-separated; with f32 among them, the others are also
    /// compared with its flow.
    #[arg(long, value_delimiter = ',', default_value = "f32", value_parser = common::parse_precision)]
    precision: Vec<Precision>,
    /// Refinement iterations (default: the paper's 32 for Sintel and 24 for KITTI; 32, the official
    /// evaluation script's default, for the others).
    #[arg(long)]
    iters: Option<usize>,
    /// Padding mode (default: kitti for KITTI, sintel for the others).
    #[arg(long, value_parser = common::parse_pad)]
    pad: Option<PadMode>,
    /// Model file; default: the bundled model.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Widest instruction set: scalar, avx2, avx512 or vnni.
    #[arg(long, value_parser = common::parse_isa)]
    max_isa: Option<Isa>,
    /// Worker threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// At most this many pairs of each set (Sintel pass, split).
    #[arg(long)]
    limit: Option<usize>,
    /// Write the per-pair results and the summary here as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

/// One profile's figures on one pair.
struct Scored {
    seconds: f64,
    gt: Option<FlowErrors>,
    /// Over the pixels outside Sintel's invalid mask.
    gt_masked: Option<FlowErrors>,
    vs_f32: Option<FlowErrors>,
}

struct PairResult<'p> {
    pair: &'p Pair,
    width: usize,
    height: usize,
    valid_pixels: Option<u64>,
    /// In the order of `--precision`.
    profiles: Vec<Scored>,
}

pub fn run(args: &Args) -> CliResult<()> {
    let passes = &args.passes;
    if let Some(p) = passes
        .iter()
        .find(|p| !["clean", "final"].contains(&p.as_str()))
    {
        return Err(format!("--pass {p}: Sintel has clean and final"));
    }
    let precisions = unique(&args.precision);
    let mut pairs = datasets::pairs(args.dataset, &args.root, args.split.as_deref(), passes)?;
    if let Some(limit) = args.limit {
        limit_per_set(&mut pairs, limit);
    }
    if let Some(path) = &args.json {
        // Fail now rather than after the whole dataset.
        std::fs::File::create(path).map_err(|e| format!("cannot write {}: {e}", path.display()))?;
    }
    let common = protocol(args);
    let (max_width, max_height) = largest_frame(&pairs)?;
    let model = common::load_model(&common.model, &precisions)?;
    let mut sessions: Vec<Session> = precisions
        .iter()
        .map(|&precision| {
            let run = Run {
                threads: args.threads,
                precision,
            };
            common::session(&common, run, &model, max_width, max_height)
        })
        .collect::<CliResult<_>>()?;
    let bar = progress_bar(pairs.len(), args.quiet);
    let mut results = Vec::with_capacity(pairs.len());
    for pair in &pairs {
        bar.set_message(format!("{} {}", pair.set, pair.name));
        results.push(evaluate(pair, &precisions, &mut sessions)?);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let summaries = summarize(args.dataset, &results, &precisions);
    let settings = json!({
        "dataset": format!("{:?}", args.dataset).to_ascii_lowercase(),
        "root": args.root.display().to_string(),
        "model": common.model.as_ref().map_or("bundled".into(), |p| p.display().to_string()),
        "iters": sessions[0].iters(),
        "pad": format!("{:?}", common.pad).to_ascii_lowercase(),
        "isa": sessions[0].isa().name(),
        "threads": common::rayon_threads(args.threads),
        "precisions": precisions.iter().map(|&p| common::profile_name(p)).collect::<Vec<_>>(),
    });
    println!(
        "csflow eval: {} pairs of {root}, {iters} iterations, {pad} padding, {model} model, ISA {isa}, {threads} threads",
        results.len(),
        root = settings["root"].as_str().unwrap_or(""),
        iters = settings["iters"],
        pad = settings["pad"].as_str().unwrap_or(""),
        model = settings["model"].as_str().unwrap_or(""),
        isa = settings["isa"].as_str().unwrap_or(""),
        threads = settings["threads"],
    );
    print_table(args.dataset, &summaries, &precisions);
    if let Some(path) = &args.json {
        let mut document = settings;
        document["summary"] = summaries.iter().map(Summary::to_json).collect();
        document["pairs"] = results.iter().map(|r| pair_json(r, &precisions)).collect();
        let text = serde_json::to_string_pretty(&document).map_err(|e| e.to_string())?;
        std::fs::write(path, text + "\n")
            .map_err(|e| format!("cannot write {}: {e}", path.display()))?;
    }
    Ok(())
}

/// The benchmark's protocol (iterations, padding) unless the options override it.
fn protocol(args: &Args) -> Common {
    let (iters, pad) = match args.dataset {
        Dataset::Kitti => (24, PadMode::Kitti),
        _ => (32, PadMode::Sintel),
    };
    Common {
        model: args.model.clone(),
        iters: Some(args.iters.unwrap_or(iters)),
        pad: args.pad.unwrap_or(pad),
        max_isa: args.max_isa,
        encoder_bands: csflow::EncoderBands::Auto,
    }
}

/// The precisions in the order given, each once.
fn unique(precisions: &[Precision]) -> Vec<Precision> {
    let mut seen = Vec::new();
    for &p in precisions {
        if !seen.contains(&p) {
            seen.push(p);
        }
    }
    seen
}

fn limit_per_set(pairs: &mut Vec<Pair>, limit: usize) {
    let mut counts: Vec<(String, usize)> = Vec::new();
    pairs.retain(|pair| {
        let index = match counts.iter().position(|(set, _)| *set == pair.set) {
            Some(i) => i,
            None => {
                counts.push((pair.set.clone(), 0));
                counts.len() - 1
            }
        };
        counts[index].1 += 1;
        counts[index].1 <= limit
    });
}

/// The largest width and height among the first frames (read from the file headers), so that one
/// session per profile serves every pair.
fn largest_frame(pairs: &[Pair]) -> CliResult<(u32, u32)> {
    pairs.iter().try_fold((0, 0), |(w, h), pair| {
        let (pw, ph) = image::image_dimensions(&pair.frame1)
            .map_err(|e| format!("cannot read image {}: {e}", pair.frame1.display()))?;
        Ok((w.max(pw), h.max(ph)))
    })
}

fn progress_bar(pairs: usize, quiet: bool) -> ProgressBar {
    if quiet || !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let style = ProgressStyle::with_template(
        "{bar:30} {pos}/{len} pairs, {elapsed_precise} elapsed, ETA {eta_precise}  {msg}",
    )
    .expect("the template is valid");
    ProgressBar::new(pairs as u64).with_style(style)
}

/// The ground truth of a pair, checked against the frame size, and Sintel's masked copy.
fn ground_truth(
    pair: &Pair,
    width: usize,
    height: usize,
) -> CliResult<Option<(FlowMap, Option<FlowMap>)>> {
    let Some(path) = &pair.gt else {
        return Ok(None);
    };
    let gt = formats::read_flow(path).map_err(|e| e.to_string())?;
    let size_error = |what: &Path, w: usize, h: usize| {
        format!(
            "{} is {w}x{h}, but the frame {} is {width}x{height}",
            what.display(),
            pair.frame1.display()
        )
    };
    if (gt.width, gt.height) != (width, height) {
        return Err(size_error(path, gt.width, gt.height));
    }
    let masked = match &pair.invalid_mask {
        None => None,
        Some(mask_path) => {
            let mask = image::open(mask_path)
                .map_err(|e| format!("cannot read image {}: {e}", mask_path.display()))?
                .to_luma8();
            if mask.dimensions() != (width as u32, height as u32) {
                return Err(size_error(
                    mask_path,
                    mask.width() as usize,
                    mask.height() as usize,
                ));
            }
            let mut masked = gt.clone();
            for (valid, invalid) in masked.valid.iter_mut().zip(mask.as_raw()) {
                *valid &= *invalid < 128;
            }
            Some(masked)
        }
    };
    Ok(Some((gt, masked)))
}

/// Runs one pair through every session and scores each flow.
fn evaluate<'p>(
    pair: &'p Pair,
    precisions: &[Precision],
    sessions: &mut [Session],
) -> CliResult<PairResult<'p>> {
    let (a, b) = (
        common::load_rgb(&pair.frame1)?,
        common::load_rgb(&pair.frame2)?,
    );
    let (f1, f2) = common::frames(&a, &b).map_err(|e| {
        format!(
            "{} and {}: {e}",
            pair.frame1.display(),
            pair.frame2.display()
        )
    })?;
    let (width, height) = (f1.width, f1.height);
    let gt = ground_truth(pair, width, height)?;
    let mut flows = Vec::with_capacity(sessions.len());
    let mut seconds = Vec::with_capacity(sessions.len());
    for session in sessions.iter_mut() {
        let mut flow = vec![0f32; 2 * width * height];
        let start = Instant::now();
        session
            .run(&f1, &f2, &mut FlowOutput::dense(&mut flow, width))
            .map_err(|e| format!("pair {} ({}): {e}", pair.name, pair.frame1.display()))?;
        seconds.push(start.elapsed().as_secs_f64());
        flows.push(flow);
    }
    let reference = precisions
        .iter()
        .position(|&p| p == Precision::F32)
        .map(|i| FlowMap::dense(width, height, flows[i].clone()));
    let mut profiles = Vec::with_capacity(flows.len());
    for ((flow, seconds), &precision) in flows.iter().zip(seconds).zip(precisions) {
        let score = |against: Option<&FlowMap>| {
            against
                .map(|map| FlowErrors::measure(flow, map))
                .transpose()
                .map_err(|e| format!("pair {}: {e}", pair.name))
        };
        profiles.push(Scored {
            seconds,
            gt: score(gt.as_ref().map(|(g, _)| g))?,
            gt_masked: score(gt.as_ref().and_then(|(_, m)| m.as_ref()))?,
            vs_f32: score(reference.as_ref().filter(|_| precision != Precision::F32))?,
        });
    }
    Ok(PairResult {
        pair,
        width,
        height,
        valid_pixels: gt
            .as_ref()
            .map(|(g, _)| g.valid.iter().filter(|&&v| v).count() as u64),
        profiles,
    })
}

/// One set's figures for one profile.
struct Summary {
    set: String,
    precision: Precision,
    pairs: usize,
    /// KITTI: the mean of the per-image EPEs; the others: over all pixels pooled.
    epe: f64,
    pooled: Option<FlowErrors>,
    masked: Option<FlowErrors>,
    vs_f32: Option<FlowErrors>,
    mean_seconds: f64,
}

fn pool<'a>(errors: impl Iterator<Item = Option<&'a FlowErrors>>) -> Option<FlowErrors> {
    errors.flatten().fold(None, |total, e| {
        let mut total = total.unwrap_or_default();
        total.add(e);
        Some(total)
    })
}

fn summarize(dataset: Dataset, results: &[PairResult], precisions: &[Precision]) -> Vec<Summary> {
    let mut sets: Vec<&str> = Vec::new();
    for r in results {
        if !sets.contains(&r.pair.set.as_str()) {
            sets.push(&r.pair.set);
        }
    }
    let mut summaries = Vec::new();
    for set in sets {
        let in_set: Vec<&PairResult> = results.iter().filter(|r| r.pair.set == set).collect();
        for (index, &precision) in precisions.iter().enumerate() {
            let scored: Vec<&Scored> = in_set.iter().map(|r| &r.profiles[index]).collect();
            let pooled = pool(scored.iter().map(|s| s.gt.as_ref()));
            let per_image: Vec<f64> = scored
                .iter()
                .filter_map(|s| s.gt.map(|e| e.epe()))
                .filter(|e| e.is_finite())
                .collect();
            let epe = match dataset {
                Dataset::Kitti => per_image.iter().sum::<f64>() / per_image.len() as f64,
                _ => pooled.map_or(f64::NAN, |p| p.epe()),
            };
            summaries.push(Summary {
                set: set.to_string(),
                precision,
                pairs: scored.len(),
                epe,
                pooled,
                masked: pool(scored.iter().map(|s| s.gt_masked.as_ref())),
                vs_f32: pool(scored.iter().map(|s| s.vs_f32.as_ref())),
                mean_seconds: scored.iter().map(|s| s.seconds).sum::<f64>() / scored.len() as f64,
            });
        }
    }
    summaries
}

fn or_nan(errors: &Option<FlowErrors>, metric: fn(&FlowErrors) -> f64) -> f64 {
    errors.as_ref().map_or(f64::NAN, metric)
}

impl Summary {
    /// The summary's fields; the pooled metrics (all but `epe`, which follows the protocol) only with
    /// ground truth.
    fn to_json(&self) -> Value {
        let mut value = json!({
            "set": self.set,
            "precision": common::profile_name(self.precision),
            "pairs": self.pairs,
            "epe": self.epe,
            "epe_valid": self.masked.map(|m| m.epe()),
            "epe_vs_f32": self.vs_f32.map(|e| e.epe()),
            "mean_time_s": self.mean_seconds,
        });
        if let Value::Object(pooled) = errors_json(&self.pooled) {
            for (key, metric) in pooled.into_iter().filter(|(key, _)| key != "epe") {
                value[key] = metric;
            }
        }
        value
    }
}

fn errors_json(errors: &Option<FlowErrors>) -> Value {
    match errors {
        None => Value::Null,
        Some(e) => {
            let [under1, under3, under5] = e.under_percent();
            json!({
                "epe": e.epe(),
                "fl_all_percent": e.fl_all_percent(),
                "angular_error_deg": e.angular_error_deg(),
                "under_1px_percent": under1,
                "under_3px_percent": under3,
                "under_5px_percent": under5,
            })
        }
    }
}

fn pair_json(result: &PairResult, precisions: &[Precision]) -> Value {
    let profiles: serde_json::Map<String, Value> = precisions
        .iter()
        .zip(&result.profiles)
        .map(|(&p, s)| {
            let profile = json!({
                "time_s": s.seconds,
                "gt": errors_json(&s.gt),
                "epe_valid": s.gt_masked.map(|m| m.epe()),
                "epe_vs_f32": s.vs_f32.map(|e| e.epe()),
            });
            (common::profile_name(p), profile)
        })
        .collect();
    let pair = result.pair;
    json!({
        "set": pair.set,
        "name": pair.name,
        "frame1": pair.frame1.display().to_string(),
        "frame2": pair.frame2.display().to_string(),
        "gt": pair.gt.as_ref().map(|g| g.display().to_string()),
        "width": result.width,
        "height": result.height,
        "valid_pixels": result.valid_pixels,
        "profiles": profiles,
    })
}

type Column = (&'static str, fn(&Summary) -> f64);

/// The benchmark's own figures first, then the comparison with f32 and the time.
fn columns(dataset: Dataset, masked: bool, vs_f32: bool) -> Vec<Column> {
    let mut columns: Vec<Column> = vec![("EPE", |s| s.epe)];
    match dataset {
        Dataset::Sintel => {
            if masked {
                columns.push(("EPE valid", |s| or_nan(&s.masked, FlowErrors::epe)));
            }
            columns.push(("<1px %", |s| or_nan(&s.pooled, |e| e.under_percent()[0])));
            columns.push(("<3px %", |s| or_nan(&s.pooled, |e| e.under_percent()[1])));
            columns.push(("<5px %", |s| or_nan(&s.pooled, |e| e.under_percent()[2])));
        }
        Dataset::Kitti => columns.push(("Fl-all %", |s| {
            or_nan(&s.pooled, FlowErrors::fl_all_percent)
        })),
        Dataset::Middlebury => columns.push(("AE deg", |s| {
            or_nan(&s.pooled, FlowErrors::angular_error_deg)
        })),
        Dataset::Chairs => {}
        Dataset::List => {
            columns.push(("Fl-all %", |s| {
                or_nan(&s.pooled, FlowErrors::fl_all_percent)
            }));
            columns.push(("AE deg", |s| {
                or_nan(&s.pooled, FlowErrors::angular_error_deg)
            }));
        }
    }
    if vs_f32 {
        columns.push(("EPE vs f32", |s| or_nan(&s.vs_f32, FlowErrors::epe)));
    }
    columns.push(("s/pair", |s| s.mean_seconds));
    columns
}

fn print_table(dataset: Dataset, summaries: &[Summary], precisions: &[Precision]) {
    let masked = summaries.iter().any(|s| s.masked.is_some());
    let vs_f32 = precisions.contains(&Precision::F32) && precisions.len() > 1;
    let columns = columns(dataset, masked, vs_f32);
    let set_width = summaries
        .iter()
        .map(|s| s.set.len())
        .max()
        .unwrap_or(0)
        .max(3)
        + 2;
    let mut header = format!("{:<set_width$}{:<10}{:>6}", "set", "profile", "pairs");
    for (name, _) in &columns {
        header += &format!("{name:>12}");
    }
    println!("{header}");
    for s in summaries {
        let mut line = format!(
            "{:<set_width$}{:<10}{:>6}",
            s.set,
            common::profile_name(s.precision),
            s.pairs
        );
        for (_, value) in &columns {
            let v = value(s);
            line += &if v.is_finite() {
                format!("{v:>12.4}")
            } else {
                format!("{:>12}", "-")
            };
        }
        println!("{line}");
    }
}
