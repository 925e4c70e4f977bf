//! Build script: gives the C shared library (cdylib) its SONAME so that programs link against
//! `libcsflow.so.<ABI>` and keep working across compatible updates. The number must equal
//! `CSFLOW_ABI_VERSION` in src/capi (.ci/capi.sh checks the SONAME of the built library).

const ABI_VERSION: u32 = 1;

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    let os = std::env::var("CARGO_CFG_TARGET_OS").unwrap_or_default();
    if os == "linux" || os == "android" || os.ends_with("bsd") {
        println!("cargo:rustc-cdylib-link-arg=-Wl,-soname,libcsflow.so.{ABI_VERSION}");
    }
}
