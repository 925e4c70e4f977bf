// The C++17 wrapper (csflow.hpp): RAII handles, Result/Status error reporting, a run through it.
#include <csflow/csflow.hpp>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <vector>

static int passed, failed;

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
    std::printf("%d passed, %d failed\n", passed, failed);
    return failed == 0 ? 0 : 1;
}
