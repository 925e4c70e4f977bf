//! What every subcommand shares: the model and session options, loading frames and the model, opening a
//! session.

use csflow::{
    EncoderBands, Image, Isa, Model, PadMode, PixelFormat, Precision, Session, SessionOptions,
};
use std::path::{Path, PathBuf};

pub type CliResult<T> = Result<T, String>;

#[derive(clap::Args)]
pub struct Common {
    /// Model file (safetensors from tools/convert.py); default: the bundled model.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Refinement iterations (default: the model's, 12 for the bundled one).
    #[arg(long)]
    pub iters: Option<usize>,
    /// Padding mode: sintel (rows split top/bottom) or kitti (rows at the bottom).
    #[arg(long, default_value = "sintel", value_parser = parse_pad)]
    pub pad: PadMode,
    /// Widest instruction set: scalar, avx2, avx512 or vnni.
    #[arg(long, value_parser = parse_isa)]
    pub max_isa: Option<Isa>,
    /// Encoders in row bands at large frames (auto: less memory, slower encoders) or never.
    #[arg(long, default_value = "auto", value_parser = parse_encoder_bands)]
    pub encoder_bands: EncoderBands,
}

pub fn parse_pad(s: &str) -> Result<PadMode, String> {
    PadMode::parse(s).ok_or_else(|| format!("{s:?} is not sintel or kitti"))
}
pub fn parse_precision(s: &str) -> Result<Precision, String> {
    Precision::parse(s).ok_or_else(|| format!("{s:?} is not f32, f16 or int8"))
}
pub fn parse_isa(s: &str) -> Result<Isa, String> {
    Isa::parse(s).ok_or_else(|| format!("{s:?} is not scalar, avx2, avx512 or vnni"))
}

pub fn parse_encoder_bands(s: &str) -> Result<EncoderBands, String> {
    [EncoderBands::Auto, EncoderBands::Never]
        .into_iter()
        .find(|b| encoder_bands_name(*b) == s)
        .ok_or_else(|| format!("{s:?} is not auto or never"))
}
pub fn encoder_bands_name(bands: EncoderBands) -> &'static str {
    match bands {
        EncoderBands::Auto => "auto",
        EncoderBands::Never => "never",
    }
}

pub fn load_rgb(path: &Path) -> CliResult<image::RgbImage> {
    Ok(image::open(path)
        .map_err(|e| format!("cannot read image {}: {e}", path.display()))?
        .to_rgb8())
}

/// The model file (or the bundled model) with the networks of `precisions` built (none: only its
/// description), so that a process holds no more weights than it runs.
pub fn load_model(path: &Option<PathBuf>, precisions: &[Precision]) -> CliResult<Model> {
    match path {
        Some(p) => Model::from_file_for(p, precisions),
        None => Model::bundled_for(precisions),
    }
    .map_err(|e| e.to_string())
}

/// The bytes of the model file `path`, or of the bundled model.
pub fn model_bytes(path: &Option<PathBuf>) -> CliResult<Vec<u8>> {
    match path {
        Some(p) => std::fs::read(p).map_err(|e| format!("cannot read model {}: {e}", p.display())),
        None => csflow::bundled_model_bytes()
            .map(<[u8]>::to_vec)
            .ok_or_else(|| "this build has no bundled model: pass --model".into()),
    }
}

/// What a session needs beyond the common options.
pub struct Run {
    pub threads: usize,
    pub precision: Precision,
}

pub fn check_iters(common: &Common) -> CliResult<()> {
    if common.iters == Some(0) {
        return Err("--iters must be at least 1".into());
    }
    Ok(())
}

/// The session options the command line asks for, planned for `width × height` frames.
pub fn session_options(common: &Common, run: Run, width: usize, height: usize) -> SessionOptions {
    SessionOptions {
        max_width: width,
        max_height: height,
        iters: common.iters.unwrap_or(0),
        threads: run.threads,
        pad_mode: common.pad,
        precision: run.precision,
        max_isa: common.max_isa,
        encoder_bands: common.encoder_bands,
        ..Default::default()
    }
}

pub fn session(
    common: &Common,
    run: Run,
    model: &Model,
    width: u32,
    height: u32,
) -> CliResult<Session<'static>> {
    check_iters(common)?;
    let options = session_options(common, run, width as usize, height as usize);
    Session::new(model, options).map_err(|e| e.to_string())
}

/// Views of two decoded frames as session inputs; they must have the same size.
pub fn frames<'a>(
    a: &'a image::RgbImage,
    b: &'a image::RgbImage,
) -> CliResult<(Image<'a>, Image<'a>)> {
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

pub fn rayon_threads(threads: usize) -> usize {
    if threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        threads
    }
}

pub fn profile_name(precision: Precision) -> String {
    format!("{precision:?}").to_ascii_lowercase()
}
