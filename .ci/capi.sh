#!/usr/bin/env bash
# CI for the C API (issue #5), called by .ci/run. From the repository root:
#   1. the header compiles as C11 and C++17 with -Wall -Wextra -Werror (csflow.h and csflow.hpp);
#   2. the CMake package builds and installs to a temporary prefix, which is then moved;
#   3. the SONAME, the symlink and the pkg-config file of the moved prefix work;
#   4. the C11 and C++17 examples build against the moved prefix with find_package(csflow)
#      (and the C one once more statically), run on examples/frame1.png + frame2.png, and their .flo
#      files are bit-identical to the CLI's; the C streaming example's pairs equal the CLI's pairs;
#   5. the C++ NV12 example streams NV12 frames made from the sample frames, and its flow is within a
#      stated tolerance of the CLI's flow of the RGB frames;
#   6. the C bad-input tests and the C++ wrapper tests (tests/c) pass;
#   7. valgrind: the C tests and the C example run with no errors and no definite/indirect leaks;
#   8. every C/C++ snippet of the READMEs compiles with -Wall -Wextra -Werror (.ci/snippets.sh).
# Installs cmake, valgrind, pkg-config and a C++ compiler with apt-get when missing.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD

step() { printf '\n=== capi: %s\n' "$*"; }

need=()
command -v cmake >/dev/null || need+=(cmake)
command -v valgrind >/dev/null || need+=(valgrind)
command -v pkg-config >/dev/null || need+=(pkg-config)
command -v g++ >/dev/null || need+=(g++)
command -v cc >/dev/null || need+=(gcc)
command -v readelf >/dev/null || need+=(binutils)
if ((${#need[@]})); then
    step "installing ${need[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi

WORK=$(mktemp -d /tmp/csflow-capi.XXXXXX)
trap 'rm -rf "$WORK"' EXIT
JOBS=$(nproc)

step "header compiles as C11 and C++17 (-Wall -Wextra -Werror -Wpedantic)"
printf '#include "csflow.h"\nint main(void) { return csflow_check_abi(CSFLOW_ABI_VERSION) == CSFLOW_STATUS_OK ? 0 : 1; }\n' >"$WORK/h.c"
printf '#include "csflow.hpp"\nint main() { return csflow::check_abi().ok() ? 0 : 1; }\n' >"$WORK/h.cpp"
cc -std=c11 -Wall -Wextra -Werror -Wpedantic -I include -c "$WORK/h.c" -o "$WORK/h_c.o"
c++ -std=c++17 -Wall -Wextra -Werror -Wpedantic -x c++ -I include -c "$WORK/h.c" -o "$WORK/h_cxx.o"
c++ -std=c++17 -Wall -Wextra -Werror -Wpedantic -I include -c "$WORK/h.cpp" -o "$WORK/hpp.o"

step "build and install the CMake package"
cmake -S cmake -B "$WORK/build" -DCMAKE_BUILD_TYPE=Release >/dev/null
cmake --build "$WORK/build" -j "$JOBS"
cmake --install "$WORK/build" --prefix "$WORK/prefix-original"
mv "$WORK/prefix-original" "$WORK/prefix"
PREFIX=$WORK/prefix
abi=$(sed -n 's/^#define CSFLOW_ABI_VERSION \([0-9]*\)$/\1/p' include/csflow.h)
soname=$(readelf -d "$PREFIX/lib/libcsflow.so.$abi" | sed -n 's/.*Library soname: \[\(.*\)\].*/\1/p')
[[ $soname == "libcsflow.so.$abi" ]] || { echo "SONAME is '$soname', expected libcsflow.so.$abi"; exit 1; }
[[ $(readlink "$PREFIX/lib/libcsflow.so") == "libcsflow.so.$abi" ]]
for f in include/csflow/csflow.h include/csflow/csflow.hpp lib/libcsflow.a \
         lib/cmake/csflow/csflowConfig.cmake lib/cmake/csflow/csflowConfigVersion.cmake \
         lib/pkgconfig/csflow.pc; do
    [[ -f $PREFIX/$f ]] || { echo "missing $PREFIX/$f"; exit 1; }
done
if grep -rq "prefix-original" "$PREFIX/lib/cmake" "$PREFIX/lib/pkgconfig"; then
    echo "the installed package refers to its original prefix: not relocatable"; exit 1
fi

step "pkg-config on the moved prefix"
export PKG_CONFIG_PATH=$PREFIX/lib/pkgconfig
pkg-config --modversion csflow
printf '#include <csflow/csflow.h>\n#include <string.h>\nint main(void) { return strcmp(csflow_version(), "%s") != 0; }\n' \
    "$(pkg-config --modversion csflow)" >"$WORK/pc.c"
# shellcheck disable=SC2046
cc -std=c11 -Wall -Wextra -Werror "$WORK/pc.c" -o "$WORK/pc_shared" $(pkg-config --cflags --libs csflow) \
    -Wl,-rpath,"$PREFIX/lib"
"$WORK/pc_shared"
# shellcheck disable=SC2046
cc -std=c11 -Wall -Wextra -Werror "$WORK/pc.c" -o "$WORK/pc_static" $(pkg-config --cflags csflow) \
    "$PREFIX/lib/libcsflow.a" $(pkg-config --static --libs-only-l csflow | sed 's/-lcsflow//')
"$WORK/pc_static"

step "build the examples against the moved prefix (find_package)"
cmake -S c_examples/c -B "$WORK/ex-c" -DCMAKE_PREFIX_PATH="$PREFIX" -DCMAKE_BUILD_TYPE=Release >/dev/null
cmake --build "$WORK/ex-c" -j "$JOBS"
cmake -S c_examples/c -B "$WORK/ex-c-static" -DCMAKE_PREFIX_PATH="$PREFIX" -DCMAKE_BUILD_TYPE=Release \
    -DCSFLOW_EXAMPLE_STATIC=ON >/dev/null
cmake --build "$WORK/ex-c-static" -j "$JOBS"
cmake -S c_examples/cpp -B "$WORK/ex-cpp" -DCMAKE_PREFIX_PATH="$PREFIX" -DCMAKE_BUILD_TYPE=Release >/dev/null
cmake --build "$WORK/ex-cpp" -j "$JOBS"
cmake -S c_examples/cpp_nv12 -B "$WORK/ex-nv12" -DCMAKE_PREFIX_PATH="$PREFIX" -DCMAKE_BUILD_TYPE=Release >/dev/null
cmake --build "$WORK/ex-nv12" -j "$JOBS"
if readelf -d "$WORK/ex-c-static/csflow_flow_c" | grep -q libcsflow; then
    echo "the static example links libcsflow.so"; exit 1
fi

step "examples vs CLI on examples/frame1.png, frame2.png (bit-identical .flo)"
F1=examples/frame1.png
F2=examples/frame2.png
cargo run --release --locked --quiet -- flow "$F1" "$F2" -o "$WORK/cli.flo"
"$WORK/ex-c/csflow_flow_c" "$F1" "$F2" "$WORK/c.flo"
"$WORK/ex-c-static/csflow_flow_c" "$F1" "$F2" "$WORK/c-static.flo"
"$WORK/ex-cpp/csflow_flow_cpp" "$F1" "$F2" "$WORK/cpp.flo"
for f in c c-static cpp; do
    cmp "$WORK/cli.flo" "$WORK/$f.flo" || { echo "$f.flo differs from the CLI's"; exit 1; }
done
# Same with non-default options.
opts=(--iters 3 --pad kitti --max-isa avx2)
cargo run --release --locked --quiet -- flow "$F1" "$F2" -o "$WORK/cli-opts.flo" "${opts[@]}"
"$WORK/ex-c/csflow_flow_c" "$F1" "$F2" "$WORK/c-opts.flo" "${opts[@]}"
"$WORK/ex-cpp/csflow_flow_cpp" "$F1" "$F2" "$WORK/cpp-opts.flo" "${opts[@]}"
cmp "$WORK/cli-opts.flo" "$WORK/c-opts.flo"
cmp "$WORK/cli-opts.flo" "$WORK/cpp-opts.flo"
for p in f16 int8; do
    cargo run --release --locked --quiet -- flow "$F1" "$F2" -o "$WORK/cli-$p.flo" --precision "$p" --iters 3
    "$WORK/ex-c/csflow_flow_c" "$F1" "$F2" "$WORK/c-$p.flo" --precision "$p" --iters 3
    cmp "$WORK/cli-$p.flo" "$WORK/c-$p.flo"
done
# The streaming example on a directory of three frames: its first pair's flow equals the pair run's.
mkdir -p "$WORK/frames" "$WORK/stream-out"
cp tests/c/data/small1.png "$WORK/frames/f0.png"
cp tests/c/data/small2.png "$WORK/frames/f1.png"
cp tests/c/data/small1.png "$WORK/frames/f2.png"
"$WORK/ex-c/csflow_stream_c" "$WORK/frames" -o "$WORK/stream-out" --iters 3
cargo run --release --locked --quiet -- flow tests/c/data/small1.png tests/c/data/small2.png \
    -o "$WORK/pair-small.flo" --iters 3
cmp "$WORK/pair-small.flo" "$WORK/stream-out/pair_00000.flo"
cargo run --release --locked --quiet -- flow tests/c/data/small2.png tests/c/data/small1.png \
    -o "$WORK/pair-small-back.flo" --iters 3
cmp "$WORK/pair-small-back.flo" "$WORK/stream-out/pair_00001.flo"
echo "examples' .flo files are bit-identical to the CLI's"

step "NV12 stream example vs the CLI's flow of the RGB frames"
# NV12 halves the chroma resolution and rounds to 8-bit YUV, so the flows differ a little: measured
# mean end-point difference 0.46 px on the sample frames (bundled model, 12 iterations).
"$WORK/ex-nv12/csflow_nv12_stream" "$F1" "$F2" "$WORK/nv12.flo" --frames 3 \
    --reference "$WORK/cli.flo" --tolerance 0.75

step "C bad-input tests and C++ wrapper tests (tests/c)"
cmake -S tests/c -B "$WORK/tests-c" -DCMAKE_PREFIX_PATH="$PREFIX" -DCMAKE_BUILD_TYPE=Release >/dev/null
cmake --build "$WORK/tests-c" -j "$JOBS"
ctest --test-dir "$WORK/tests-c" --output-on-failure

step "valgrind: C tests and C example"
# Scalar kernels: valgrind runs them ~10x faster than its emulation of AVX2 (it has no AVX-512).
# Threads of rayon's pools are still parked at exit, so their blocks count as "possibly lost": only
# definite and indirect leaks are errors.
export CSFLOW_MAX_ISA=scalar
vg=(valgrind --quiet --fair-sched=yes --error-exitcode=99 --leak-check=full --show-leak-kinds=definite,indirect
    --errors-for-leak-kinds=definite,indirect)
# The C tests run on one core while the examples run on the other: valgrind is single-threaded, and
# these steps are most of this script's time.
"${vg[@]}" "$WORK/tests-c/capi_bad_input" >"$WORK/vg-tests.log" 2>&1 &
vg_tests=$!
# Small frames (192x144 crops of the sample frames) and 2 iterations keep valgrind's run short.
"${vg[@]}" "$WORK/ex-c/csflow_flow_c" tests/c/data/small1.png tests/c/data/small2.png \
    "$WORK/vg.flo" --iters 2 --threads 1
cargo run --release --locked --quiet -- flow tests/c/data/small1.png tests/c/data/small2.png \
    -o "$WORK/vg-cli.flo" --iters 2 --threads 1
cmp "$WORK/vg-cli.flo" "$WORK/vg.flo"
# The streaming example on two frames (one pair, both directions) keeps valgrind's run short too.
mkdir -p "$WORK/vg-frames"
cp "$WORK/frames/f0.png" "$WORK/frames/f1.png" "$WORK/vg-frames/"
"${vg[@]}" "$WORK/ex-c/csflow_stream_c" "$WORK/vg-frames" --iters 1 --threads 1 --bidirectional >/dev/null
wait "$vg_tests" || { cat "$WORK/vg-tests.log"; exit 1; }
tail -n 1 "$WORK/vg-tests.log"
unset CSFLOW_MAX_ISA
echo "valgrind: no errors, no definite or indirect leaks"

step "README snippets compile (-Wall -Wextra -Werror)"
bash .ci/snippets.sh "$PREFIX/include"

step "all C API checks passed"
