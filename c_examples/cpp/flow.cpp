// csflow C++17 example: flow from FRAME1 to FRAME2 with the bundled model (or --model), written as
// Middlebury .flo, through the RAII wrapper csflow.hpp. Same defaults as
// `csflow flow FRAME1 FRAME2 -o OUT.flo`, so the outputs are bit-identical.
//
//   csflow_flow_cpp FRAME1 FRAME2 OUT.flo [--iters N] [--pad sintel|kitti] [--threads N]
//                   [--max-isa scalar|avx2|avx512] [--model FILE]
#include <csflow/csflow.hpp>

#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <string>
#include <vector>

namespace {

int fail(const char* what, const csflow::Status& status) {
    std::fprintf(stderr, "csflow_flow_cpp: %s failed: %s (%d): %s\n", what, status.name(),
                 static_cast<int>(status.code()), status.message().c_str());
    return 1;
}

void put_u32(std::ofstream& out, uint32_t v) {
    const char b[4] = {static_cast<char>(v), static_cast<char>(v >> 8),
                       static_cast<char>(v >> 16), static_cast<char>(v >> 24)};
    out.write(b, 4);
}

void put_f32(std::ofstream& out, float x) {
    uint32_t v;
    std::memcpy(&v, &x, sizeof v);
    put_u32(out, v);
}

// Middlebury .flo: magic 202021.25f, width, height, then (u, v) rows, little-endian.
bool write_flo(const std::string& path, const std::vector<float>& flow, uint32_t width,
               uint32_t height) {
    std::ofstream out(path, std::ios::binary);
    put_f32(out, 202021.25f);
    put_u32(out, width);
    put_u32(out, height);
    for (float v : flow) {
        put_f32(out, v);
    }
    out.close();
    return static_cast<bool>(out);
}

int usage() {
    std::fprintf(stderr,
                 "usage: csflow_flow_cpp FRAME1 FRAME2 OUT.flo [--iters N] [--pad sintel|kitti] "
                 "[--threads N] [--max-isa scalar|avx2|avx512] [--model FILE]\n");
    return 2;
}

}  // namespace

int main(int argc, char** argv) {
    if (argc < 4) {
        return usage();
    }
    if (csflow::Status st = csflow::check_abi(); !st) {
        return fail("csflow::check_abi", st);
    }
    CsflowSessionOptions options = csflow::default_options();
    std::string model_path;
    for (int i = 4; i < argc; i += 2) {
        if (i + 1 >= argc) {
            return usage();
        }
        const std::string name = argv[i], value = argv[i + 1];
        if (name == "--iters") {
            options.iterations = static_cast<uint32_t>(std::strtoul(value.c_str(), nullptr, 10));
            if (options.iterations == 0) return usage();
        } else if (name == "--threads") {
            options.threads = static_cast<uint32_t>(std::strtoul(value.c_str(), nullptr, 10));
        } else if (name == "--pad" && (value == "sintel" || value == "kitti")) {
            options.pad_mode = value == "sintel" ? CSFLOW_PAD_MODE_SINTEL : CSFLOW_PAD_MODE_KITTI;
        } else if (name == "--max-isa" && value == "scalar") {
            options.max_isa = CSFLOW_ISA_SCALAR;
        } else if (name == "--max-isa" && value == "avx2") {
            options.max_isa = CSFLOW_ISA_AVX2;
        } else if (name == "--max-isa" && value == "avx512") {
            options.max_isa = CSFLOW_ISA_AVX512;
        } else if (name == "--model") {
            model_path = value;
        } else {
            return usage();
        }
    }

    auto frame1 = csflow::ImageData::load(argv[1]);
    if (!frame1) return fail("loading frame 1", frame1.status());
    auto frame2 = csflow::ImageData::load(argv[2]);
    if (!frame2) return fail("loading frame 2", frame2.status());
    auto model = model_path.empty() ? csflow::Model::bundled() : csflow::Model::from_file(model_path);
    if (!model) return fail("loading the model", model.status());

    const CsflowImage a = frame1->view(), b = frame2->view();
    options.max_width = a.width;  // plan for exactly this size, like the CLI
    options.max_height = a.height;
    auto session = csflow::Session::create(*model, options);
    if (!session) return fail("creating the session", session.status());

    std::vector<float> flow;
    if (csflow::Status st = session->run(a, b, flow); !st) {
        return fail("running the session", st);
    }
    if (!write_flo(argv[3], flow, a.width, a.height)) {
        std::fprintf(stderr, "csflow_flow_cpp: cannot write %s\n", argv[3]);
        return 1;
    }
    std::printf("csflow %s: %ux%u flow written to %s\n", csflow::version(), a.width, a.height,
                argv[3]);
    return 0;
}
