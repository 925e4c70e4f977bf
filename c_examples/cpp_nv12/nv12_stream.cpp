// csflow C++17 example: camera-native input. Two PNG frames stand in for a camera: they are encoded
// once into NV12 buffers (BT.601 limited range, separate Y and UV planes with padded strides, the way
// a V4L2 multi-planar driver or a hardware decoder hands them out), and a stream of FRAMES frames
// alternating between them runs through one csflow::Session, each frame paired with the previous
// one. The engine converts NV12 itself (no RGB copy in the caller); running a frame allocates
// nothing. The first pair's flow is written as Middlebury .flo; with --reference REF.flo (e.g. the
// CLI's flow of the same RGB frames) the mean end-point difference to it is printed and checked
// against --tolerance (px): NV12 halves the chroma resolution, so the flows are close, not equal.
//
//   csflow_nv12_stream FRAME1 FRAME2 OUT.flo [--frames N] [--iters N] [--threads N]
//                      [--reference REF.flo --tolerance PX]
#include <csflow/csflow.hpp>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <string>
#include <vector>

namespace {

int fail(const char* what, const csflow::Status& status) {
    std::fprintf(stderr, "csflow_nv12_stream: %s failed: %s: %s\n", what, status.name(),
                 status.message().c_str());
    return 1;
}

/** An NV12 frame as a camera driver delivers it: two planes, rows padded to 64 bytes. */
struct Nv12Frame {
    uint32_t width = 0, height = 0;
    size_t stride = 0;
    std::vector<uint8_t> y, uv;

    CsflowPlanarImage view() const {
        return csflow::planar_view(CSFLOW_PIXEL_FORMAT_NV12, width, height, y.data(), stride,
                                   uv.data(), stride);
    }
};

uint8_t clamp_u8(double v) { return static_cast<uint8_t>(std::min(255.0, std::max(0.0, std::round(v)))); }

/** The camera's encoder: BT.601 limited range, chroma of each 2x2 block averaged. */
Nv12Frame encode_nv12(const CsflowImage& rgb) {
    Nv12Frame f;
    f.width = rgb.width & ~1u;
    f.height = rgb.height & ~1u;
    f.stride = (f.width + 63) / 64 * 64;
    f.y.assign(f.stride * f.height, 0);
    f.uv.assign(f.stride * (f.height / 2), 0);
    const auto* px = static_cast<const uint8_t*>(rgb.data);
    auto at = [&](uint32_t x, uint32_t y, int c) { return double(px[y * rgb.stride + 3 * x + c]); };
    for (uint32_t y = 0; y < f.height; y++) {
        for (uint32_t x = 0; x < f.width; x++) {
            f.y[y * f.stride + x] =
                clamp_u8(16 + (65.481 * at(x, y, 0) + 128.553 * at(x, y, 1) + 24.966 * at(x, y, 2)) / 255);
        }
    }
    for (uint32_t by = 0; by < f.height / 2; by++) {
        for (uint32_t bx = 0; bx < f.width / 2; bx++) {
            double r = 0, g = 0, b = 0;
            for (uint32_t k = 0; k < 4; k++) {
                r += at(2 * bx + k % 2, 2 * by + k / 2, 0) / 4;
                g += at(2 * bx + k % 2, 2 * by + k / 2, 1) / 4;
                b += at(2 * bx + k % 2, 2 * by + k / 2, 2) / 4;
            }
            f.uv[by * f.stride + 2 * bx] = clamp_u8(128 + (-37.797 * r - 74.203 * g + 112.0 * b) / 255);
            f.uv[by * f.stride + 2 * bx + 1] = clamp_u8(128 + (112.0 * r - 93.786 * g - 18.214 * b) / 255);
        }
    }
    return f;
}

void put(std::ofstream& out, const void* v) { out.write(static_cast<const char*>(v), 4); }

bool write_flo(const std::string& path, const std::vector<float>& flow, uint32_t w, uint32_t h) {
    std::ofstream out(path, std::ios::binary);
    const float magic = 202021.25f;
    put(out, &magic);
    put(out, &w);
    put(out, &h);
    out.write(reinterpret_cast<const char*>(flow.data()), std::streamsize(flow.size() * sizeof(float)));
    return static_cast<bool>(out);
}

/** A .flo file's (u, v) values, with its size; empty on error. (Little-endian hosts, as csflow.) */
std::vector<float> read_flo(const std::string& path, uint32_t& w, uint32_t& h) {
    std::ifstream in(path, std::ios::binary);
    float magic = 0;
    in.read(reinterpret_cast<char*>(&magic), 4);
    in.read(reinterpret_cast<char*>(&w), 4);
    in.read(reinterpret_cast<char*>(&h), 4);
    if (!in || magic != 202021.25f) return {};
    std::vector<float> flow(size_t{w} * h * 2);
    in.read(reinterpret_cast<char*>(flow.data()), std::streamsize(flow.size() * sizeof(float)));
    return in ? flow : std::vector<float>{};
}

int usage() {
    std::fprintf(stderr,
                 "usage: csflow_nv12_stream FRAME1 FRAME2 OUT.flo [--frames N] [--iters N] "
                 "[--threads N] [--reference REF.flo --tolerance PX]\n");
    return 2;
}

}  // namespace

int main(int argc, char** argv) {
    if (argc < 4) return usage();
    if (csflow::Status st = csflow::check_abi(); !st) return fail("csflow::check_abi", st);
    CsflowSessionOptions options = csflow::default_options();
    int frames = 3;
    std::string reference;
    double tolerance = 0;
    for (int i = 4; i < argc; i += 2) {
        if (i + 1 >= argc) return usage();
        const std::string name = argv[i], value = argv[i + 1];
        if (name == "--frames") {
            frames = std::atoi(value.c_str());
        } else if (name == "--iters") {
            options.iterations = static_cast<uint32_t>(std::strtoul(value.c_str(), nullptr, 10));
        } else if (name == "--threads") {
            options.threads = static_cast<uint32_t>(std::strtoul(value.c_str(), nullptr, 10));
        } else if (name == "--reference") {
            reference = value;
        } else if (name == "--tolerance") {
            tolerance = std::atof(value.c_str());
        } else {
            return usage();
        }
    }
    if (frames < 2) return usage();

    // The "camera": two sample frames, NV12-encoded once.
    Nv12Frame camera[2];
    for (int i = 0; i < 2; i++) {
        auto png = csflow::ImageData::load(argv[1 + i], CSFLOW_PIXEL_FORMAT_RGB8);
        if (!png) return fail("csflow::ImageData::load", png.status());
        camera[i] = encode_nv12(png->view());
    }
    const uint32_t w = camera[0].width, h = camera[0].height;
    if (camera[1].width != w || camera[1].height != h) {
        std::fprintf(stderr, "csflow_nv12_stream: the frames differ in size\n");
        return 1;
    }

    // Set up once: model, session planned for the stream's size (YUV encoding of the camera: BT.601
    // limited range, the defaults), output buffers.
    auto model = csflow::Model::bundled();
    if (!model) return fail("csflow::Model::bundled", model.status());
    options.max_width = w;
    options.max_height = h;
    options.yuv_matrix = CSFLOW_YUV_MATRIX_BT601;
    options.yuv_range = CSFLOW_YUV_RANGE_LIMITED;
    csflow::Session session;  // empty until created: a plain member in a real program
    if (auto created = csflow::Session::create(*model, options); created) {
        session = std::move(*created);
    } else {
        return fail("csflow::Session::create", created.status());
    }
    std::vector<float> flow(size_t{w} * h * 2), first;

    // The stream: frame k is camera[k % 2]; each run pairs it with frame k - 1.
    for (int k = 1; k < frames; k++) {
        const CsflowPlanarImage previous = camera[(k - 1) % 2].view(), current = camera[k % 2].view();
        const auto start = std::chrono::steady_clock::now();
        csflow::Status st = session.run_planar(previous, current, flow.data(), size_t{w} * 8);
        const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
        if (!st) return fail("csflow::Session::run_planar", st);
        std::printf("frame %d: %ux%u NV12, flow in %.3f s\n", k, w, h, seconds);
        if (k == 1) first = flow;
    }
    if (!write_flo(argv[3], first, w, h)) {
        std::fprintf(stderr, "csflow_nv12_stream: cannot write %s\n", argv[3]);
        return 1;
    }
    if (reference.empty()) return 0;

    uint32_t rw = 0, rh = 0;
    const std::vector<float> ref = read_flo(reference, rw, rh);
    if (ref.empty() || rw < w || rh < h) {
        std::fprintf(stderr, "csflow_nv12_stream: cannot read a %ux%u flow from %s\n", w, h, reference.c_str());
        return 1;
    }
    double sum = 0, worst = 0;
    for (uint32_t y = 0; y < h; y++) {
        for (uint32_t x = 0; x < w; x++) {
            const float* a = &first[(size_t{y} * w + x) * 2];
            const float* b = &ref[(size_t{y} * rw + x) * 2];
            const double d = std::hypot(a[0] - b[0], a[1] - b[1]);
            sum += d;
            worst = std::max(worst, d);
        }
    }
    const double mean = sum / (double(w) * h);
    std::printf("NV12 flow vs %s: mean end-point difference %.4f px, max %.3f px (tolerance %.3f)\n",
                reference.c_str(), mean, worst, tolerance);
    return mean <= tolerance ? 0 : 1;
}
