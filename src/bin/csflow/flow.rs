//! `csflow flow`: the flow of one pair, written as `.flo`, KITTI PNG and/or a colour picture.

use crate::common::{self, CliResult, Common, Run};
use csflow::formats::FlowMap;
use csflow::{FlowOutput, Precision};
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    frame1: PathBuf,
    frame2: PathBuf,
    /// Write the flow here as Middlebury .flo.
    #[arg(short, long)]
    output: Option<PathBuf>,
    /// Write the flow here as a KITTI 16-bit flow PNG (1/64 px steps, |u|, |v| up to 512 px).
    #[arg(long)]
    kitti_png: Option<PathBuf>,
    /// Also write the colour-wheel visualisation here.
    #[arg(long)]
    png: Option<PathBuf>,
    /// Worker threads (default: all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// f32 (reference), f16 or int8 (int8 needs a quantized model, as the bundled one is).
    #[arg(long, default_value = "f32", value_parser = common::parse_precision)]
    precision: Precision,
    #[command(flatten)]
    common: Common,
}

pub fn run(args: &Args) -> CliResult<()> {
    if args.output.is_none() && args.kitti_png.is_none() && args.png.is_none() {
        return Err("no output: give -o FILE.flo, --kitti-png FILE or --png FILE".into());
    }
    let (a, b) = (
        common::load_rgb(&args.frame1)?,
        common::load_rgb(&args.frame2)?,
    );
    let (f1, f2) = common::frames(&a, &b)?;
    let model = common::load_model(&args.common.model, &[args.precision])?;
    let threads = common::rayon_threads(args.threads);
    let run = Run {
        threads: args.threads,
        precision: args.precision,
    };
    let mut session = common::session(&args.common, run, &model, a.width(), a.height())?;
    let (w, h) = (f1.width, f1.height);
    let mut flow = vec![0f32; w * h * 2];
    let start = Instant::now();
    session
        .run(&f1, &f2, &mut FlowOutput::dense(&mut flow, w))
        .map_err(|e| e.to_string())?;
    let seconds = start.elapsed().as_secs_f64();
    let (iters, isa) = (session.iters(), session.isa());
    // The arena and the weights are done with: the outputs are encoded without them in memory.
    drop((session, model));
    if let Some(output) = &args.output {
        csflow::flo::write(output, &flow, w, h, 2 * w).map_err(|e| e.to_string())?;
    }
    if let Some(png) = &args.png {
        let rgb = csflow::visualize::flow_to_rgb(&flow, w, h, 2 * w);
        image::save_buffer(png, &rgb, w as u32, h as u32, image::ColorType::Rgb8)
            .map_err(|e| format!("cannot write {}: {e}", png.display()))?;
    }
    if let Some(path) = &args.kitti_png {
        csflow::formats::kitti::write(path, &FlowMap::dense(w, h, flow))
            .map_err(|e| e.to_string())?;
    }
    eprintln!("{w}x{h}, {iters} iterations, {threads} threads, {isa}: {seconds:.3} s");
    Ok(())
}
