// The C++17 wrapper (csflow.hpp): RAII handles, Result/Status error reporting, a run through it.
#include <csflow/csflow.hpp>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <type_traits>
#include <vector>

static int passed, failed;

// Handles are plain members: default-constructible, nothrow-movable; sessions are not copyable.
static_assert(std::is_nothrow_default_constructible_v<csflow::Model>);
static_assert(std::is_nothrow_default_constructible_v<csflow::Session>);
static_assert(std::is_nothrow_default_constructible_v<csflow::ImageData>);
static_assert(std::is_nothrow_move_constructible_v<csflow::Session>);
static_assert(std::is_nothrow_move_assignable_v<csflow::Session>);
static_assert(std::is_nothrow_move_constructible_v<csflow::Model>);
static_assert(!std::is_copy_constructible_v<csflow::Session>);
static_assert(!std::is_convertible_v<csflow::Session&, bool>,
              "operator bool is explicit");

// The members of cv::Mat that csflow.hpp uses, without OpenCV.
struct FakeMat {
    unsigned char* data;
    size_t step;
    int cols, rows;
    int channel_count;
    size_t element_size;
    int channels() const { return channel_count; }
    size_t elemSize() const { return element_size; }
};

struct Camera {  // a class holding its handles as plain members
    csflow::Model model;
    csflow::Session session;
};

static void expect(const char* name, bool condition, const std::string& detail = "") {
    (condition ? passed : failed)++;
    std::printf("%s %s %s\n", condition ? "ok  " : "FAIL", name, detail.c_str());
}

int main() {
    expect("abi", csflow::check_abi().ok());
    expect("version", std::strlen(csflow::version()) > 0, csflow::version());

    auto missing = csflow::Model::from_file("/nonexistent/model.safetensors");
    expect("missing model is an IO error", !missing && missing.status().code() == CSFLOW_STATUS_IO,
           missing.status().message());
    const unsigned char junk[16] = {1, 2, 3};
    auto corrupt = csflow::Model::from_memory(junk, sizeof junk);
    expect("corrupt model", !corrupt && corrupt.status().code() == CSFLOW_STATUS_MODEL_FORMAT,
           corrupt.status().message());

    auto model = csflow::Model::bundled();
    expect("bundled model", model.ok(), model.status().message());
    if (!model) {
        std::printf("%d passed, %d failed\n", passed, failed + 1);
        return 1;
    }
    csflow::Model shared = *model;  // copies share the weights
    auto info = shared.info();
    expect("model info", info && info->default_iterations == 12);

    CsflowSessionOptions options = csflow::default_options();
    options.max_width = 128;
    options.max_height = 128;
    options.iterations = 1;
    options.precision = 42;
    auto invalid = csflow::Session::create(shared, options);
    expect("unknown precision", !invalid && invalid.status().code() == CSFLOW_STATUS_INVALID_ARGUMENT,
           invalid.status().message());
    options.precision = CSFLOW_PRECISION_INT8;
    auto int8 = csflow::Session::create(shared, options);
    expect("int8 session", int8.ok(), int8.status().message());
    options.precision = CSFLOW_PRECISION_F32;
    auto session = csflow::Session::create(shared, options);
    expect("session", session.ok(), session.status().message());
    if (!session) {
        std::printf("%d passed, %d failed\n", passed, failed + 1);
        return 1;
    }
    csflow::Session moved = std::move(*session);
    expect("moved-from session is empty", !session->valid() && !*session && moved.valid() && static_cast<bool>(moved));
    auto sinfo = moved.info();
    expect("session info", sinfo && sinfo->iterations == 1 && sinfo->max_width == 128);

    std::vector<unsigned char> a(128 * 128), b(128 * 128);
    for (int y = 0; y < 128; y++)
        for (int x = 0; x < 128; x++) {
            a[y * 128 + x] = static_cast<unsigned char>(128 + 100 * std::sin(x * 0.3) * std::cos(y * 0.2));
            b[y * 128 + x] = static_cast<unsigned char>(128 + 100 * std::sin((x - 2) * 0.3) * std::cos(y * 0.2));
        }
    auto va = csflow::image_view(a.data(), 128, 128, 128, CSFLOW_PIXEL_FORMAT_GRAY8);
    auto vb = csflow::image_view(b.data(), 128, 128, 128, CSFLOW_PIXEL_FORMAT_GRAY8);
    std::vector<float> flow;
    csflow::Status st = moved.run(va, vb, flow);
    expect("run", st.ok(), st.message());
    expect("flow size", flow.size() == 128 * 128 * 2);

    auto big = csflow::image_view(a.data(), 120, 130, 120, CSFLOW_PIXEL_FORMAT_GRAY8);
    st = moved.run(big, big, flow);
    expect("size exceeds plan", st.code() == CSFLOW_STATUS_SIZE_EXCEEDS_PLAN && st.message().find("130") != std::string::npos,
           st.message());
    expect("status name", std::strcmp(st.name(), "size exceeds plan") == 0);

    auto stream = csflow::Stream::create(shared, options);
    expect("stream", stream.ok(), stream.status().message());
    if (stream) {
        flow.assign(128 * 128 * 2, 0.0f);
        auto out = csflow::stream_output(flow.data(), 128 * 2 * sizeof(float));
        auto first = stream->push(va, out);
        expect("first push keeps the frame", first && first->has_flow == 0, first.status().message());
        auto second = stream->push(vb, out);
        expect("second push gives the flow", second && second->has_flow == 1 && second->iterations == 1,
               second.status().message());
        std::vector<float> pair;
        st = moved.run(va, vb, pair);
        expect("streamed flow equals the pair's", st.ok() && pair == flow);
        auto budget = csflow::default_budget();
        budget.max_iterations = 1;
        expect("stream budget", stream->set_budget(budget).ok());
        expect("reset", stream->reset().ok());
    }

    // Empty handles: calls report NULL_ARGUMENT instead of crashing.
    Camera camera;
    expect("default handles are empty", !camera.model && !camera.session.valid());
    st = camera.session.run(va, vb, flow);
    expect("run on an empty session", st.code() == CSFLOW_STATUS_NULL_ARGUMENT, st.message());
    expect("info of an empty model", camera.model.info().status().code() == CSFLOW_STATUS_NULL_ARGUMENT);
    camera.model = shared;
    camera.session = std::move(moved);
    expect("handles assigned into members", camera.model.valid() && camera.session.valid() && !moved.valid());
    csflow::Model taken = std::move(camera.model);
    expect("moved-from model is empty", !camera.model.valid() && taken.valid());
    csflow::ImageData none;
    expect("empty image data", !none && none.width() == 0);

    // cv::Mat-like buffers: a 3-channel ROI of a wider buffer, NV12 as (h * 3 / 2) x w, CV_32FC2 flow.
    std::vector<unsigned char> wide(160 * 3 * 128), nv12(128 * 192), nv12_uv(64 * 140);
    for (int y = 0; y < 128; y++)
        for (int x = 0; x < 128; x++) {
            for (int c = 0; c < 3; c++) wide[y * 480 + (x + 16) * 3 + c] = a[y * 128 + x];
            nv12[y * 128 + x] = a[y * 128 + x];
        }
    for (size_t i = 128 * 128; i < nv12.size(); i++) nv12[i] = 128;  // neutral chroma
    for (size_t i = 0; i < nv12_uv.size(); i++) nv12_uv[i] = 128;
    FakeMat roi{wide.data() + 16 * 3, 480, 128, 128, 3, 3};
    auto bgr = csflow::mat_image(roi, CSFLOW_PIXEL_FORMAT_BGR8);
    expect("mat_image BGR8 ROI", bgr && bgr->stride == 480 && bgr->width == 128 && bgr->height == 128,
           bgr.status().message());
    auto wrong = csflow::mat_image(roi, CSFLOW_PIXEL_FORMAT_GRAY8);
    expect("mat_image channel mismatch", !wrong && wrong.status().code() == CSFLOW_STATUS_INVALID_ARGUMENT,
           wrong.status().message());
    FakeMat floats{wide.data(), 480, 40, 128, 3, 12};
    expect("mat_image rejects CV_32FC3", !csflow::mat_image(floats, CSFLOW_PIXEL_FORMAT_BGR8));
    FakeMat yuv{nv12.data(), 128, 128, 192, 1, 1};
    auto nv = csflow::mat_image(yuv, CSFLOW_PIXEL_FORMAT_NV12);
    expect("mat_image NV12", nv && nv->height == 128 && nv->width == 128, nv.status().message());
    FakeMat odd_rows{nv12.data(), 128, 128, 191, 1, 1};
    expect("mat_image NV12 rows not h*3/2", !csflow::mat_image(odd_rows, CSFLOW_PIXEL_FORMAT_NV12));

    options.max_width = 128;
    options.max_height = 128;
    auto s2 = csflow::Session::create(shared, options);
    expect("second session", s2.ok(), s2.status().message());
    if (s2 && bgr && nv) {
        std::vector<float> flow_mat_buf(128 * 128 * 2 + 64);
        FakeMat flow_mat{reinterpret_cast<unsigned char*>(flow_mat_buf.data()), 128 * 8 + 256, 128, 128, 2, 8};
        flow_mat_buf.resize(flow_mat.step / 4 * 128);
        flow_mat.data = reinterpret_cast<unsigned char*>(flow_mat_buf.data());
        st = s2->run_into(*bgr, *bgr, flow_mat);
        expect("run_into a CV_32FC2 Mat", st.ok(), st.message());
        FakeMat bad_flow{flow_mat.data, flow_mat.step, 128, 127, 2, 8};
        st = s2->run_into(*bgr, *bgr, bad_flow);
        expect("run_into checks the Mat", st.code() == CSFLOW_STATUS_INVALID_ARGUMENT, st.message());
        // NV12 with neutral chroma is the grey frame (limited range stretches luma: compare NV12
        // paths with each other): one buffer and separate planes agree.
        std::vector<float> f_one, f_planes(128 * 128 * 2);
        st = s2->run(*nv, *nv, f_one);
        expect("NV12 from a Mat", st.ok(), st.message());
        auto planar = csflow::planar_view(CSFLOW_PIXEL_FORMAT_NV12, 128, 128, nv12.data(), 128,
                                          nv12_uv.data(), 140);
        st = s2->run_planar(planar, planar, f_planes.data(), 128 * 8);
        expect("NV12 from separate planes", st.ok() && f_planes == f_one, st.message());
        auto odd = csflow::planar_view(CSFLOW_PIXEL_FORMAT_NV12, 127, 128, nv12.data(), 128,
                                       nv12_uv.data(), 140);
        st = s2->run_planar(odd, odd, f_planes.data(), 128 * 8);
        expect("odd NV12 width", st.code() == CSFLOW_STATUS_INVALID_ARGUMENT &&
                                     st.message().find("even width") != std::string::npos,
               st.message());
    }
    std::printf("%d passed, %d failed\n", passed, failed);
    return failed == 0 ? 0 : 1;
}
