//! The directory layouts of the standard benchmarks, and plain pair lists: which frame pairs and ground
//! truths a dataset root holds. Every file a pair names is checked to exist, so a wrong root or a
//! missing file is reported before any pair runs.

use crate::common::CliResult;
use std::path::{Path, PathBuf};

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dataset {
    Sintel,
    Kitti,
    Middlebury,
    Chairs,
    List,
}

/// One pair to evaluate.
pub struct Pair {
    /// The subset it is reported in: the Sintel pass, or the split.
    pub set: String,
    /// A short name (scene and frame, or the list's line).
    pub name: String,
    pub frame1: PathBuf,
    pub frame2: PathBuf,
    pub gt: Option<PathBuf>,
    /// Sintel's mask of pixels excluded from its "valid" EPE (white = invalid), where present.
    pub invalid_mask: Option<PathBuf>,
}

/// The pairs of `root` in `dataset`'s layout, per set in order.
pub fn pairs(
    dataset: Dataset,
    root: &Path,
    split: Option<&str>,
    passes: &[String],
) -> CliResult<Vec<Pair>> {
    let needs_dir = |path: PathBuf, what: &str| {
        if path.is_dir() {
            Ok(path)
        } else {
            Err(format!(
                "{} is not a directory: {} is not {what}",
                path.display(),
                root.display()
            ))
        }
    };
    if dataset != Dataset::List {
        needs_dir(root.to_path_buf(), "a dataset root")?;
    }
    if split.is_some() && matches!(dataset, Dataset::Middlebury | Dataset::List) {
        return Err(format!("--split: the {dataset:?} layout has no splits"));
    }
    let pairs = match dataset {
        Dataset::Sintel => {
            let split = root.join(split.unwrap_or("training"));
            let mut pairs = Vec::new();
            for pass in passes {
                let frames = needs_dir(split.join(pass), "an MPI-Sintel root")?;
                pairs.extend(sintel(&split, &frames, pass)?);
            }
            pairs
        }
        Dataset::Kitti => {
            let split = root.join(split.unwrap_or("training"));
            let images = ["image_2", "colored_0"]
                .iter()
                .map(|d| split.join(d))
                .find(|d| d.is_dir())
                .ok_or_else(|| {
                    format!(
                        "{} has neither image_2 (KITTI 2015) nor colored_0 (KITTI 2012): {} is not a KITTI root",
                        split.display(),
                        root.display()
                    )
                })?;
            let gt = needs_dir(split.join("flow_occ"), "a KITTI root with ground truth")?;
            kitti(&images, &gt)?
        }
        Dataset::Middlebury => {
            let frames = needs_dir(root.join("other-data"), "a Middlebury root")?;
            let gt = needs_dir(root.join("other-gt-flow"), "a Middlebury root")?;
            middlebury(&frames, &gt)?
        }
        Dataset::Chairs => {
            let data = needs_dir(root.join("data"), "a FlyingChairs root")?;
            chairs(root, &data, split.unwrap_or("validation"))?
        }
        Dataset::List => list(root)?,
    };
    if pairs.is_empty() {
        return Err(format!("{}: no pairs found", root.display()));
    }
    for pair in &pairs {
        let files = [Some(&pair.frame1), Some(&pair.frame2), pair.gt.as_ref()];
        if let Some(missing) = files.into_iter().flatten().find(|f| !f.is_file()) {
            return Err(format!(
                "missing file {} (pair {})",
                missing.display(),
                pair.name
            ));
        }
    }
    Ok(pairs)
}

/// The sorted entries of `dir` that `keep` accepts.
fn entries(dir: &Path, keep: impl Fn(&Path) -> bool) -> CliResult<Vec<PathBuf>> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| format!("cannot list {}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| keep(p))
        .collect();
    paths.sort();
    Ok(paths)
}

fn file_name(path: &Path) -> &str {
    path.file_name().and_then(|n| n.to_str()).unwrap_or("")
}

/// Consecutive frames of every scene; the ground truth of `frame_N.png` is `flow/SCENE/frame_N.flo`.
fn sintel(split: &Path, frames: &Path, pass: &str) -> CliResult<Vec<Pair>> {
    let mut pairs = Vec::new();
    let invalid = split.join("invalid");
    for scene in entries(frames, Path::is_dir)? {
        let scene_name = file_name(&scene).to_string();
        let images = entries(&scene, |p| file_name(p).ends_with(".png"))?;
        for two in images.windows(2) {
            let stem = file_name(&two[0]).trim_end_matches(".png");
            let mask = invalid.join(&scene_name).join(format!("{stem}.png"));
            pairs.push(Pair {
                set: pass.to_string(),
                name: format!("{scene_name}/{stem}"),
                frame1: two[0].clone(),
                frame2: two[1].clone(),
                gt: Some(
                    split
                        .join("flow")
                        .join(&scene_name)
                        .join(format!("{stem}.flo")),
                ),
                invalid_mask: mask.is_file().then_some(mask),
            });
        }
    }
    Ok(pairs)
}

/// `NAME_10.png` and `NAME_11.png`, ground truth `flow_occ/NAME_10.png`.
fn kitti(images: &Path, gt: &Path) -> CliResult<Vec<Pair>> {
    let firsts = entries(images, |p| file_name(p).ends_with("_10.png"))?;
    Ok(firsts
        .into_iter()
        .map(|frame1| {
            let name = file_name(&frame1).trim_end_matches("_10.png").to_string();
            Pair {
                set: "kitti".into(),
                frame2: images.join(format!("{name}_11.png")),
                gt: Some(gt.join(file_name(&frame1))),
                frame1,
                name,
                invalid_mask: None,
            }
        })
        .collect())
}

/// Every scene with ground truth: `other-data/SCENE/frame10.png`, `frame11.png`,
/// `other-gt-flow/SCENE/flow10.flo`.
fn middlebury(frames: &Path, gt: &Path) -> CliResult<Vec<Pair>> {
    Ok(entries(gt, Path::is_dir)?
        .into_iter()
        .map(|scene| {
            let name = file_name(&scene).to_string();
            Pair {
                set: "middlebury".into(),
                frame1: frames.join(&name).join("frame10.png"),
                frame2: frames.join(&name).join("frame11.png"),
                gt: Some(scene.join("flow10.flo")),
                name,
                invalid_mask: None,
            }
        })
        .collect())
}

/// The split file's name in a FlyingChairs root: one line per pair, 1 = training, 2 = validation.
const CHAIRS_SPLIT: &str = "FlyingChairs_train_val.txt";

/// `data/N_img1.ppm`, `N_img2.ppm`, `N_flow.flo`, restricted to `split` (`training`, `validation` or
/// `all`) by the split file.
fn chairs(root: &Path, data: &Path, split: &str) -> CliResult<Vec<Pair>> {
    let label = match split {
        "training" => Some("1"),
        "validation" => Some("2"),
        "all" => None,
        _ => {
            return Err(format!(
                "--split {split}: FlyingChairs has training, validation or all"
            ))
        }
    };
    let firsts = entries(data, |p| file_name(p).ends_with("_img1.ppm"))?;
    let labels = match label {
        None => vec![String::new(); firsts.len()],
        Some(_) => {
            let path = root.join(CHAIRS_SPLIT);
            let text = std::fs::read_to_string(&path).map_err(|e| {
                format!(
                    "cannot read the split file {} ({e}); --split all takes every pair",
                    path.display()
                )
            })?;
            let labels: Vec<String> = text.split_whitespace().map(String::from).collect();
            if labels.len() != firsts.len() {
                return Err(format!(
                    "{} has {} labels for {} pairs in {}",
                    path.display(),
                    labels.len(),
                    firsts.len(),
                    data.display()
                ));
            }
            labels
        }
    };
    Ok(firsts
        .into_iter()
        .zip(labels)
        .filter(|(_, l)| label.is_none_or(|want| l == want))
        .map(|(frame1, _)| {
            let name = file_name(&frame1).trim_end_matches("_img1.ppm").to_string();
            Pair {
                set: split.to_string(),
                frame2: data.join(format!("{name}_img2.ppm")),
                gt: Some(data.join(format!("{name}_flow.flo"))),
                frame1,
                name,
                invalid_mask: None,
            }
        })
        .collect())
}

/// A text file of `FRAME1 FRAME2 [GT]` lines (paths relative to the file's directory; blank lines and
/// `#` comments skipped).
fn list(file: &Path) -> CliResult<Vec<Pair>> {
    let text = std::fs::read_to_string(file)
        .map_err(|e| format!("cannot read the pair list {}: {e}", file.display()))?;
    let dir = file.parent().unwrap_or(Path::new(""));
    let mut pairs = Vec::new();
    for (number, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split_whitespace().collect();
        if !(2..=3).contains(&fields.len()) {
            return Err(format!(
                "{}:{}: expected FRAME1 FRAME2 [GT], found {} fields",
                file.display(),
                number + 1,
                fields.len()
            ));
        }
        pairs.push(Pair {
            set: "list".into(),
            name: fields[0].to_string(),
            frame1: dir.join(fields[0]),
            frame2: dir.join(fields[1]),
            gt: fields.get(2).map(|g| dir.join(g)),
            invalid_mask: None,
        });
    }
    Ok(pairs)
}
