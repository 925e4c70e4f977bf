//! Session behaviour: argument checks, planning limits, determinism across threads and ISA paths.

mod common;
use common::*;
use csflow::{
    EncoderBands, Error, FlowOutput, Image, Isa, PixelFormat, Precision, Session, SessionOptions,
};

fn frame(data: &[u8], w: usize, h: usize) -> Image<'_> {
    Image::packed(data, w, h, PixelFormat::Rgb8).unwrap()
}

#[test]
fn bad_frames_and_buffers_are_reported() {
    let fx = Fixture::load("bundled-kitti-1");
    let mut session = Session::new(&fx.model(), fx.options()).unwrap();
    let (w, h) = (fx.width, fx.height);
    let mut flow = vec![0f32; 2 * w * h];
    let f1 = frame(&fx.image1, w, h);
    let small = frame(&fx.image2[..3 * (w - 1) * h], w - 1, h);
    let err = session
        .run(&f1, &small, &mut FlowOutput::dense(&mut flow, w))
        .unwrap_err();
    assert!(
        matches!(&err, Error::InvalidArgument(m) if m.contains("differ in size")),
        "{err}"
    );

    let big = vec![0u8; 3 * (w + 8) * h];
    let err = session
        .run(
            &frame(&big, w + 8, h),
            &frame(&big, w + 8, h),
            &mut FlowOutput::dense(&mut flow, w + 8),
        )
        .unwrap_err();
    assert!(matches!(err, Error::SizeExceedsPlan(_)), "{err}");

    let err = session
        .run(&f1, &f1, &mut FlowOutput::dense(&mut flow[..10], w))
        .unwrap_err();
    assert!(
        matches!(&err, Error::InvalidArgument(m) if m.contains("flow buffer")),
        "{err}"
    );

    let tiny = vec![0u8; 3 * 100 * 100];
    let err = session
        .run(
            &frame(&tiny, 100, 100),
            &frame(&tiny, 100, 100),
            &mut FlowOutput::dense(&mut flow, 100),
        )
        .unwrap_err();
    assert!(
        matches!(&err, Error::InvalidArgument(m) if m.contains("too small")),
        "{err}"
    );

    assert!(Image::packed(&fx.image1[..100], w, h, PixelFormat::Rgb8).is_err());
    assert!(Image::new(&fx.image1, w, h, w, PixelFormat::Rgb8).is_err());
}

#[test]
fn options_are_checked() {
    let model = Model::bundled().unwrap();
    let options = |o: SessionOptions| Session::new(&model, o).map(|_| ()).unwrap_err();
    assert!(matches!(
        options(SessionOptions {
            max_width: 0,
            ..Default::default()
        }),
        Error::InvalidArgument(_)
    ));
    // A model file without an int8 section has no int8 profile.
    let float_only =
        Model::from_file(common::repo("tests/fixtures/random-weights.safetensors")).unwrap();
    let err = Session::new(
        &float_only,
        SessionOptions {
            precision: Precision::Int8,
            ..Default::default()
        },
    )
    .err()
    .expect("int8 without quantization");
    assert!(matches!(err, Error::Unsupported(_)) && err.to_string().contains("csflow quantize"));
    let arena_bytes = SessionOptions::default().arena_bytes().unwrap();
    let mut short = vec![0f32; arena_bytes / 4 - 1];
    assert!(Session::with_arena(&model, SessionOptions::default(), &mut short).is_err());
}
use csflow::Model;

#[test]
fn caller_arena_threads_and_isa_paths_agree() {
    let fx = Fixture::load("bundled-sintel-12");
    let model = fx.model();
    let reference = run(
        &mut Session::new(
            &model,
            SessionOptions {
                threads: 1,
                ..fx.options()
            },
        )
        .unwrap(),
        &fx,
    )
    .flow;
    let two_threads = run(
        &mut Session::new(
            &model,
            SessionOptions {
                threads: 2,
                ..fx.options()
            },
        )
        .unwrap(),
        &fx,
    )
    .flow;
    assert_eq!(reference, two_threads, "thread count changed the result");
    let mut arena = vec![0f32; fx.options().arena_bytes().unwrap() / 4];
    let borrowed = run(
        &mut Session::with_arena(
            &model,
            SessionOptions {
                threads: 1,
                ..fx.options()
            },
            &mut arena,
        )
        .unwrap(),
        &fx,
    )
    .flow;
    assert_eq!(reference, borrowed);
    // A smaller frame in a session planned for a larger one: the same answer as an exact plan.
    let larger = SessionOptions {
        max_width: fx.width + 40,
        max_height: fx.height + 24,
        threads: 1,
        ..fx.options()
    };
    assert_eq!(
        reference,
        run(&mut Session::new(&model, larger).unwrap(), &fx).flow
    );
    for isa in Isa::available() {
        let mut session = Session::new(
            &model,
            SessionOptions {
                max_isa: Some(isa),
                ..fx.options()
            },
        )
        .unwrap();
        let flow = run(&mut session, &fx).flow;
        let err = max_abs_diff(&flow, &reference);
        assert!(
            err <= 1e-3,
            "{isa} differs from {} by {err}",
            Isa::detected()
        );
    }
}

#[test]
fn pixel_formats_agree() {
    let fx = Fixture::load("bundled-kitti-1");
    let mut session = Session::new(&fx.model(), fx.options()).unwrap();
    let (w, h) = (fx.width, fx.height);
    let reference = run(&mut session, &fx).flow;
    let convert = |rgb: &[u8], format: PixelFormat| -> Vec<u8> {
        rgb.chunks_exact(3)
            .flat_map(|p| match format {
                PixelFormat::Bgr8 => vec![p[2], p[1], p[0]],
                PixelFormat::Rgba8 => vec![p[0], p[1], p[2], 255],
                _ => vec![p[2], p[1], p[0], 7],
            })
            .collect()
    };
    for format in [PixelFormat::Bgr8, PixelFormat::Rgba8, PixelFormat::Bgra8] {
        let (a, b) = (convert(&fx.image1, format), convert(&fx.image2, format));
        // Rows padded to a stride larger than the pixels, as an OpenCV ROI would be.
        let bpp = format.bytes_per_pixel();
        let stride = w * bpp + 5;
        let pad = |d: &[u8]| {
            d.chunks_exact(w * bpp)
                .flat_map(|r| r.iter().copied().chain([0; 5]))
                .collect::<Vec<u8>>()
        };
        let (a, b) = (pad(&a), pad(&b));
        let f1 = Image::new(&a, w, h, stride, format).unwrap();
        let f2 = Image::new(&b, w, h, stride, format).unwrap();
        let mut flow = vec![0f32; (h - 1) * (2 * w + 3) + 2 * w];
        session
            .run(
                &f1,
                &f2,
                &mut FlowOutput {
                    flow: &mut flow,
                    stride: 2 * w + 3,
                    low: None,
                    initial: None,
                },
            )
            .unwrap();
        let packed: Vec<f32> = flow
            .chunks(2 * w + 3)
            .flat_map(|r| r[..2 * w].to_vec())
            .collect();
        assert_eq!(packed, reference, "{format:?}");
    }
}

/// At 1920×1080 the f32 encoders run in bands by default, which keeps the arena within 250 MiB;
/// `EncoderBands::Never` plans whole tensors (more memory). At 1024×440 both plan the same.
#[test]
fn large_frames_plan_banded_encoders_unless_asked_not_to() {
    let model = csflow::Model::bundled().unwrap();
    let mib = |o: SessionOptions| o.arena_bytes_for(&model).unwrap() as f64 / (1 << 20) as f64;
    let never = |o: SessionOptions| SessionOptions {
        encoder_bands: EncoderBands::Never,
        ..o
    };
    let hd = SessionOptions {
        max_width: 1920,
        max_height: 1080,
        ..Default::default()
    };
    assert!(
        mib(hd) <= 250.0 && mib(never(hd)) > 300.0,
        "{} {}",
        mib(hd),
        mib(never(hd))
    );
    let sd = SessionOptions::default();
    assert_eq!(mib(sd), mib(never(sd)));
}
