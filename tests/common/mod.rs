//! Shared helpers for the integration tests: golden fixtures written by tools/reference/make_fixtures.py.
#![allow(dead_code)]

use csflow::{FlowOutput, Image, Model, PadMode, PixelFormat, Session, SessionOptions};
use safetensors::SafeTensors;
use std::collections::HashMap;
use std::path::PathBuf;

pub fn repo(path: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(path)
}

/// The committed procedural pair `tests/fixtures/pairs/{name}_{1,2}.png`.
pub fn pair(name: &str) -> (image::RgbImage, image::RgbImage) {
    let load = |k: u32| {
        image::open(repo(&format!("tests/fixtures/pairs/{name}_{k}.png")))
            .unwrap()
            .to_rgb8()
    };
    (load(1), load(2))
}

/// A packed RGB view of `i`.
pub fn rgb(i: &image::RgbImage) -> Image<'_> {
    Image::packed(
        i.as_raw(),
        i.width() as usize,
        i.height() as usize,
        PixelFormat::Rgb8,
    )
    .unwrap()
}

pub struct Fixture {
    pub name: String,
    pub meta: HashMap<String, String>,
    pub width: usize,
    pub height: usize,
    pub image1: Vec<u8>,
    pub image2: Vec<u8>,
    pub v0: Vec<f32>,
    pub flow_low: Vec<f32>,
    pub flow_up: Vec<f32>,
}

fn floats(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

impl Fixture {
    pub fn load(name: &str) -> Fixture {
        let bytes =
            std::fs::read(repo(&format!("tests/fixtures/{name}.safetensors"))).expect("fixture");
        let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
        let meta = header.metadata().clone().unwrap_or_default();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let image1 = st.tensor("image1").unwrap();
        let (height, width) = (image1.shape()[0], image1.shape()[1]);
        Fixture {
            name: name.to_string(),
            meta,
            width,
            height,
            image1: image1.data().to_vec(),
            image2: st.tensor("image2").unwrap().data().to_vec(),
            v0: floats(st.tensor("v0").unwrap().data()),
            flow_low: floats(st.tensor("flow_low").unwrap().data()),
            flow_up: floats(st.tensor("flow_up").unwrap().data()),
        }
    }

    pub fn model(&self) -> Model {
        Model::from_file(repo(&self.meta["model_file"])).expect("fixture model")
    }

    pub fn options(&self) -> SessionOptions {
        SessionOptions {
            max_width: self.width,
            max_height: self.height,
            iters: self.meta["iters"].parse().unwrap(),
            pad_mode: PadMode::parse(&self.meta["pad"]).unwrap(),
            ..Default::default()
        }
    }

    pub fn low_len(&self) -> usize {
        self.v0.len()
    }
}

pub struct Outputs {
    pub flow: Vec<f32>,
    pub low: Vec<f32>,
    pub v0: Vec<f32>,
}

pub fn run(session: &mut Session, fx: &Fixture) -> Outputs {
    let f1 = Image::packed(&fx.image1, fx.width, fx.height, PixelFormat::Rgb8).unwrap();
    let f2 = Image::packed(&fx.image2, fx.width, fx.height, PixelFormat::Rgb8).unwrap();
    let mut out = Outputs {
        flow: vec![0.0; fx.flow_up.len()],
        low: vec![0.0; fx.low_len()],
        v0: vec![0.0; fx.low_len()],
    };
    let mut target = FlowOutput {
        flow: &mut out.flow,
        stride: 2 * fx.width,
        low: Some(&mut out.low),
        initial: Some(&mut out.v0),
    };
    session.run(&f1, &f2, &mut target).unwrap();
    out
}

pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

pub fn max_abs(a: &[f32]) -> f32 {
    a.iter().map(|x| x.abs()).fold(0.0, f32::max)
}
