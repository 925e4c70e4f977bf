//! CSFlow, one file per concept of the paper (read beside `../shared/spec/csflow-network.md`):
//! `encoder` (feature and context encoders), `strip_corr` (Cross Strip Correlation), `corr` (the
//! two-channel correlation pyramid and its lookup), `cri` (Correlation Regression Initialisation),
//! `update` (motion encoder, SepConvGRU, flow and mask heads), `upsample` (convex upsampling),
//! `padding`, and `csflow`, which runs them in order with the shared `ctx`. `build` makes the convolutions for each precision
//! and `quant` holds the int8 profile's quantization points, calibration and file section.

pub mod build;
pub mod consistency;
pub mod corr;
pub mod cri;
pub mod csflow;
pub mod ctx;
pub mod encoder;
pub mod padding;
pub mod quant;
pub mod real_flow_conv;
pub mod stream;
pub mod strip_corr;
pub mod update;
pub mod upsample;
pub mod warm_start;
