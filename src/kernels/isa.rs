//! Instruction-set selection: every optimized kernel sits beside a scalar reference and is picked at run time.

use std::fmt;

/// Kernel families, ordered from the most portable to the widest.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    /// Plain Rust; the arithmetic specification every other path is tested against.
    Scalar,
    /// AVX2 + FMA + F16C (256-bit).
    Avx2,
    /// AVX-512 F, BW and VL (512-bit), with AVX2's.
    Avx512,
    /// AVX-512 with VNNI (`vpdpbusd`, the int8 dot product); float kernels are those of `Avx512`.
    Vnni,
}

impl Isa {
    pub const ALL: [Isa; 4] = [Isa::Scalar, Isa::Avx2, Isa::Avx512, Isa::Vnni];

    /// The widest family this CPU supports.
    pub fn detected() -> Isa {
        // Each family needs every feature its kernels and vector copies are compiled with.
        #[cfg(target_arch = "x86_64")]
        {
            let avx2 = is_x86_feature_detected!("avx2")
                && is_x86_feature_detected!("fma")
                && is_x86_feature_detected!("f16c");
            let avx512 = avx2
                && is_x86_feature_detected!("avx512f")
                && is_x86_feature_detected!("avx512bw")
                && is_x86_feature_detected!("avx512vl");
            if avx512 && is_x86_feature_detected!("avx512vnni") {
                return Isa::Vnni;
            }
            if avx512 {
                return Isa::Avx512;
            }
            if avx2 {
                return Isa::Avx2;
            }
        }
        Isa::Scalar
    }

    /// Families this CPU can run, narrowest first.
    pub fn available() -> impl Iterator<Item = Isa> {
        let best = Isa::detected();
        Isa::ALL.into_iter().filter(move |isa| *isa <= best)
    }

    /// Parses the names accepted by `CSFLOW_MAX_ISA` and the CLI.
    pub fn parse(name: &str) -> Option<Isa> {
        match name.trim().to_ascii_lowercase().as_str() {
            "scalar" => Some(Isa::Scalar),
            "avx2" => Some(Isa::Avx2),
            "avx512" | "avx-512" => Some(Isa::Avx512),
            "vnni" | "avx512vnni" => Some(Isa::Vnni),
            _ => None,
        }
    }

    /// The family a session uses: the detected one, lowered by the caller's cap and by `CSFLOW_MAX_ISA`.
    /// An unreadable `CSFLOW_MAX_ISA` is reported rather than ignored, so a CI job cannot silently test
    /// the wrong path.
    pub fn resolve(cap: Option<Isa>) -> Result<Isa, String> {
        IsaToken::resolve(cap).map(IsaToken::isa)
    }

    pub fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
            Isa::Vnni => "vnni",
        }
    }
}

impl fmt::Display for Isa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An [`Isa`] this CPU has been found to run: the only way to hand a kernel an instruction set. Its
/// constructors check the CPU, so safe code cannot make a kernel execute instructions the CPU lacks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct IsaToken(Isa);

impl IsaToken {
    /// The portable family, which every CPU runs.
    pub const SCALAR: IsaToken = IsaToken(Isa::Scalar);

    /// `isa`, if this CPU runs it.
    pub fn new(isa: Isa) -> Option<IsaToken> {
        (isa <= Isa::detected()).then_some(IsaToken(isa))
    }

    /// The widest family this CPU supports.
    pub fn detected() -> IsaToken {
        IsaToken(Isa::detected())
    }

    /// Families this CPU can run, narrowest first.
    pub fn available() -> impl Iterator<Item = IsaToken> {
        Isa::available().map(IsaToken)
    }

    /// See [`Isa::resolve`].
    pub fn resolve(cap: Option<Isa>) -> Result<IsaToken, String> {
        let mut isa = Isa::detected();
        if let Some(cap) = cap {
            isa = isa.min(cap);
        }
        if let Ok(value) = std::env::var("CSFLOW_MAX_ISA") {
            if !value.is_empty() {
                let env_cap = Isa::parse(&value).ok_or_else(|| {
                    format!("CSFLOW_MAX_ISA={value:?} is not one of scalar, avx2, avx512, vnni")
                })?;
                isa = isa.min(env_cap);
            }
        }
        Ok(IsaToken(isa))
    }

    pub const fn isa(self) -> Isa {
        self.0
    }

    /// Runs `work` compiled for this ISA's vector width: plain loops inlined into it vectorise with
    /// AVX2 or AVX-512 instead of baseline SSE2, and `work` is handed the copy's way of converting
    /// halves (`Halves`). The arithmetic is the same IEEE operations in the same order in every copy
    /// (Rust never fuses a multiply and an add by itself, and both ways of converting halves are
    /// exact), so the results are identical whichever copy runs.
    ///
    /// Pass an `#[inline(always)]` closure: otherwise LLVM may keep the closure as a function of its
    /// own, compiled for baseline x86-64, and only the call sits in the ISA's copy (the Winograd
    /// transforms and the int8 profile's real-flow layers ran as SSE2 code that way).
    #[inline(always)]
    pub fn vectorised<R>(self, work: impl FnOnce(Halves) -> R) -> R {
        match self.0 {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: a token is only made for an ISA this CPU runs (`detected` checks every feature
            // `with_avx512` enables), and it has no other requirement (it is safe code compiled with
            // more instructions available).
            Isa::Avx512 | Isa::Vnni => unsafe { with_avx512(work) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above, for AVX2, FMA and F16C.
            Isa::Avx2 => unsafe { with_avx2(work) },
            _ => work(Halves::INTEGER),
        }
    }
}

/// How the code `IsaToken::vectorised` runs converts between f16 and f32: with F16C instructions,
/// which only the copies compiled with F16C are handed (so the conversions inline into them), or
/// with `Element for f16`'s integer arithmetic. Both round to nearest even: the values are the same
/// (NaN payloads aside).
#[derive(Clone, Copy, Debug)]
pub struct Halves {
    f16c: bool,
}

impl Halves {
    /// The integer conversions, which every CPU runs.
    pub const INTEGER: Halves = Halves { f16c: false };

    /// Whether F16C may be used: true only inside a copy compiled with it, on a CPU that has it.
    pub fn f16c(self) -> bool {
        self.f16c
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
fn with_avx512<R>(work: impl FnOnce(Halves) -> R) -> R {
    work(Halves { f16c: true })
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,f16c")]
fn with_avx2<R>(work: impl FnOnce(Halves) -> R) -> R {
    work(Halves { f16c: true })
}

impl fmt::Display for IsaToken {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.0.fmt(f)
    }
}
