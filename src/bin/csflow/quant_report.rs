//! `csflow quant-report`: per quantization point, a profile's relative error against f32 on one pair.

use crate::common::{self, CliResult, Common, Run};
use csflow::Precision;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    frame1: PathBuf,
    frame2: PathBuf,
    #[arg(long, default_value = "int8", value_parser = common::parse_precision)]
    precision: Precision,
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Also measure each group of int8 points alone: f32 runs with int8 simulated at that group only.
    #[arg(long)]
    sensitivity: bool,
    #[command(flatten)]
    common: Common,
}

pub fn run(args: &Args) -> CliResult<()> {
    let (a, b) = (
        common::load_rgb(&args.frame1)?,
        common::load_rgb(&args.frame2)?,
    );
    let (f1, f2) = common::frames(&a, &b)?;
    let model = common::load_model(&args.common.model, &[Precision::F32, args.precision])?;
    let run = Run {
        threads: args.threads,
        precision: args.precision,
    };
    let options = *common::session(&args.common, run, &model, a.width(), a.height())?.options();
    let report =
        csflow::quantization_report(&model, &f1, &f2, options).map_err(|e| e.to_string())?;
    println!(
        "{:<44} {:>5} {:>12} {:>12}",
        "point", "times", "rel RMS 1st", "rel RMS last"
    );
    for p in &report.points {
        println!(
            "{:<44} {:>5} {:>12.5} {:>12.5}",
            p.name, p.occurrences, p.first, p.last
        );
    }
    let f = report.flow;
    println!(
        "flow EPE against f32: mean {:.4} px, p99 {:.4} px, max {:.3} px",
        f.mean, f.p99, f.max
    );
    if args.sensitivity {
        let bytes = common::model_bytes(&args.common.model)?;
        let groups =
            csflow::sensitivity(&bytes, &[(f1, f2)], options).map_err(|e| e.to_string())?;
        println!(
            "\nint8 simulated at one group of points only (f32 elsewhere), flow EPE against f32:"
        );
        println!("{:<32} {:>10} {:>10}", "group", "mean px", "p99 px");
        for (group, errors) in groups {
            println!(
                "{:<32} {:>10.4} {:>10.4}",
                group, errors[0].mean, errors[0].p99
            );
        }
    }
    Ok(())
}
