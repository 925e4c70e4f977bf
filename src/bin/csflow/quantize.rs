//! `csflow quantize`: int8 calibration on frame pairs, written as a model file with an `int8.` section.

use crate::common::{self, CliResult, Common};
use csflow::Image;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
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
    /// Flow error against f32 on the calibration pairs (mean EPE px) that the sensitivity search keeps
    /// layers out of int8 to meet.
    #[arg(long, default_value_t = 0.3)]
    target_mean: f64,
    /// Likewise, the largest 99th-percentile EPE (px).
    #[arg(long, default_value_t = 3.0)]
    target_p99: f64,
    /// Let the search also keep the feature encoder in f32: the largest cut in int8's error on real
    /// frames, for about a quarter more time and nearly three times the arena; the int8 flow is then
    /// no longer bit-identical across instruction sets.
    #[arg(long)]
    float_features: bool,
    #[command(flatten)]
    common: Common,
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
            if images.is_empty() || !images.len().is_multiple_of(2) {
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

pub fn run(args: &Args) -> CliResult<()> {
    let pairs = calibration_pairs(&args.calib)?;
    let images: Vec<(image::RgbImage, image::RgbImage)> = pairs
        .iter()
        .map(|(a, b)| Ok((common::load_rgb(a)?, common::load_rgb(b)?)))
        .collect::<CliResult<_>>()?;
    let frames: Vec<(Image, Image)> = images
        .iter()
        .map(|(a, b)| common::frames(a, b))
        .collect::<CliResult<_>>()?;
    let model_bytes = common::model_bytes(&args.common.model)?;
    let name = |p: &Path| {
        p.file_name()
            .map_or_else(String::new, |n| n.to_string_lossy().into_owned())
    };
    let description = pairs
        .iter()
        .map(|(a, b)| format!("{}+{}", name(a), name(b)))
        .collect::<Vec<_>>()
        .join(" ");
    common::check_iters(&args.common)?;
    let options = csflow::QuantizeOptions {
        iters: args.common.iters.unwrap_or(0),
        pad_mode: args.common.pad,
        threads: args.threads,
        max_isa: args.common.max_isa,
        clip: args.clip,
        description,
        target: (args.target_mean, args.target_p99),
        float_features: args.float_features,
    };
    let start = Instant::now();
    let (bytes, search) =
        csflow::quantize_with_log(&model_bytes, &frames, &options).map_err(|e| e.to_string())?;
    eprintln!("sensitivity search (int8 time: all calibration pairs, one pass; noisy):");
    for step in search {
        eprintln!("  {step}");
    }
    std::fs::write(&args.output, &bytes)
        .map_err(|e| format!("cannot write {}: {e}", args.output.display()))?;
    eprintln!(
        "calibrated on {} pairs in {:.1} s; wrote {} ({} bytes)",
        pairs.len(),
        start.elapsed().as_secs_f64(),
        args.output.display(),
        bytes.len()
    );
    Ok(())
}
