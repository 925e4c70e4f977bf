#!/usr/bin/env bash
# Coverage-guided fuzzing of csflow's parsers with libFuzzer, on stable Rust: the coverage
# instrumentation is asked of LLVM directly (-Cpasses=sancov-module), so no nightly toolchain and no
# cargo-fuzz are needed; libfuzzer-sys builds libFuzzer itself with the C++ compiler.
#
#   bash fuzz/run.sh [SECONDS_PER_TARGET] [TARGET...]     # default: 60 s each, every target
#
# Targets: model_bytes (any bytes as a model file), model_int8 (the bundled model with its int8 section
# overwritten: structure-aware), image (PNG/JPEG decoding), flo (.flo decoding). Seeds are in
# fuzz/seeds/TARGET; findings go to fuzz/artifacts/TARGET (a crash fails the script). The corpus grows
# in a temporary directory unless FUZZ_CORPUS names a directory to keep it in.
set -euo pipefail
cd "$(dirname "$0")"
SECONDS_EACH=${1:-60}
shift || true
TARGETS=("$@")
((${#TARGETS[@]})) || TARGETS=(model_bytes model_int8 image flo)

export RUSTFLAGS="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4 \
-Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table \
-Cllvm-args=-sanitizer-coverage-trace-compares --cfg fuzzing -Cdebug-assertions -Coverflow-checks"
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$PWD/target}
# An explicit --target keeps RUSTFLAGS (the instrumentation) off build scripts and proc macros.
HOST=$(rustc -vV | sed -n 's/^host: //p')
cargo build --release --locked --bins --target "$HOST"
BIN=$CARGO_TARGET_DIR/$HOST/release

CORPUS_ROOT=${FUZZ_CORPUS:-$(mktemp -d /tmp/csflow-fuzz.XXXXXX)}
for t in "${TARGETS[@]}"; do
    mkdir -p "$CORPUS_ROOT/$t" "artifacts/$t"
    echo "=== fuzz $t for ${SECONDS_EACH}s"
    "$BIN/$t" "$CORPUS_ROOT/$t" "seeds/$t" \
        -max_total_time="$SECONDS_EACH" -rss_limit_mb=4096 -timeout=120 -report_slow_units=120 -max_len=65536 \
        -artifact_prefix="artifacts/$t/" -print_final_stats=1 2>&1 |
        grep -E "^(#[0-9]+.*(INITED|DONE)|stat::number_of_executed_units|stat::average_exec_per_sec|==[0-9]+==|SUMMARY|.*panicked)" || true
    # Slow units are reported, not failures (a loaded machine makes any input slow); crashes, leaks,
    # out-of-memory and timeouts (2 minutes for one input) fail.
    rm -f artifacts/"$t"/slow-unit-*
    if compgen -G "artifacts/$t/*" >/dev/null; then
        echo "fuzz $t: findings in fuzz/artifacts/$t:"; ls "artifacts/$t"; exit 1
    fi
done
[[ -n ${FUZZ_CORPUS:-} ]] || rm -rf "$CORPUS_ROOT"
echo "fuzz: no crashes"
