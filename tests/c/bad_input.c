/* The C API called from C with bad input: each case must return its documented status and leave a
 * message naming the problem. Ends with a small valid run. Prints "N passed, M failed". */
#include <csflow/csflow.h>

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static int passed, failed;

static void check(const char *name, CsflowStatus got, CsflowStatus want, const char *needle) {
    char message[1024];
    size_t needed = 0;
    csflow_last_error(message, sizeof message, &needed);
    int ok = got == want && (needle == NULL || strstr(message, needle) != NULL);
    if (ok) {
        passed++;
        printf("ok   %-40s %s\n", name, message);
    } else {
        failed++;
        printf("FAIL %-40s status %d (%s), wanted %d (%s); message \"%s\" should mention \"%s\"\n",
               name, (int)got, csflow_status_str(got), (int)want, csflow_status_str(want), message,
               needle ? needle : "");
    }
}

static void expect_true(const char *name, int condition) {
    if (condition) {
        passed++;
        printf("ok   %s\n", name);
    } else {
        failed++;
        printf("FAIL %s\n", name);
    }
}

/* A textured w x h RGB frame, shifted by (dx, dy). */
static uint8_t *frame(uint32_t w, uint32_t h, int dx, int dy) {
    uint8_t *p = malloc((size_t)w * h * 3);
    for (uint32_t y = 0; y < h; y++) {
        for (uint32_t x = 0; x < w; x++) {
            int u = (int)x - dx, v = (int)y - dy;
            uint8_t *px = p + ((size_t)y * w + x) * 3;
            px[0] = (uint8_t)(128 + 100 * sin(u * 0.21) * cos(v * 0.17));
            px[1] = (uint8_t)((u * 7 + v * 3) & 0xff);
            px[2] = (uint8_t)(((u / 9) ^ (v / 7)) * 37);
        }
    }
    return p;
}

static CsflowImage view(const uint8_t *data, uint32_t w, uint32_t h) {
    CsflowImage image;
    memset(&image, 0, sizeof image);
    image.data = data;
    image.width = w;
    image.height = h;
    image.stride = (size_t)w * 3;
    image.pixel_format = CSFLOW_PIXEL_FORMAT_RGB8;
    return image;
}

/* A newer header's options: extra fields after the ones this library knows. */
struct NewerOptions {
    CsflowSessionOptions known;
    uint64_t extra[2];
};

int main(void) {
    enum { W = 128, H = 128 };
    CsflowStatus st;
    check("abi check", csflow_check_abi(CSFLOW_ABI_VERSION), CSFLOW_STATUS_OK, NULL);
    check("abi mismatch", csflow_check_abi(CSFLOW_ABI_VERSION + 1), CSFLOW_STATUS_ABI_MISMATCH, "ABI");
    char version[32];
    snprintf(version, sizeof version, "%d.%d.%d", CSFLOW_VERSION_MAJOR, CSFLOW_VERSION_MINOR,
             CSFLOW_VERSION_PATCH);
    expect_true("version macros match csflow_version()", strcmp(version, csflow_version()) == 0);
    expect_true("unknown status string", strcmp(csflow_status_str(77), "unknown status") == 0);

    /* NULL pointers. */
    CsflowModel *model = (CsflowModel *)&passed; /* must become NULL on failure */
    check("NULL path", csflow_model_load_file(NULL, &model), CSFLOW_STATUS_NULL_ARGUMENT, "`path`");
    expect_true("out handle reset to NULL", model == NULL);
    check("NULL model out", csflow_model_load_bundled(NULL), CSFLOW_STATUS_NULL_ARGUMENT, "`model`");
    CsflowSessionOptions options;
    check("NULL options", csflow_session_options_default(NULL), CSFLOW_STATUS_NULL_ARGUMENT, "`options`");
    check("defaults", csflow_session_options_default(&options), CSFLOW_STATUS_OK, NULL);
    options.max_width = W;
    options.max_height = H;
    options.iterations = 1;
    CsflowSession *session = NULL;
    check("NULL model", csflow_session_create(NULL, &options, &session), CSFLOW_STATUS_NULL_ARGUMENT, "`model`");

    /* Corrupt model buffers. */
    unsigned char junk[256];
    for (size_t i = 0; i < sizeof junk; i++) junk[i] = (unsigned char)(i * 131 + 7);
    check("corrupt model buffer", csflow_model_load_memory(junk, sizeof junk, CSFLOW_MODEL_MEMORY_FLAGS_COPY, &model),
          CSFLOW_STATUS_MODEL_FORMAT, "model format");
    check("empty model buffer", csflow_model_load_memory(junk, 0, CSFLOW_MODEL_MEMORY_FLAGS_BORROW, &model),
          CSFLOW_STATUS_MODEL_FORMAT, "csflow_model_load_memory");
    check("unknown memory flags", csflow_model_load_memory(junk, sizeof junk, 5, &model),
          CSFLOW_STATUS_INVALID_ARGUMENT, "flags value 5");
    check("missing model file", csflow_model_load_file("/nonexistent/csflow.safetensors", &model),
          CSFLOW_STATUS_IO, "/nonexistent/csflow.safetensors");

    st = csflow_model_load_bundled(&model);
    check("bundled model", st, CSFLOW_STATUS_OK, NULL);
    if (st != CSFLOW_STATUS_OK) {
        printf("%d passed, %d failed\n", passed, failed + 1);
        return 1;
    }
    CsflowModelInfo info;
    memset(&info, 0, sizeof info);
    info.struct_size = sizeof info;
    check("model info", csflow_model_get_info(model, &info), CSFLOW_STATUS_OK, NULL);
    expect_true("model info values", info.format_version == 1 && info.default_iterations == 12 &&
                                         info.precisions == ((1u << CSFLOW_PRECISION_F32) |
                                                             (1u << CSFLOW_PRECISION_F16) |
                                                             (1u << CSFLOW_PRECISION_INT8)) &&
                                         strcmp(info.architecture, "csflow") == 0);
    check("NULL session out", csflow_session_create(model, &options, NULL), CSFLOW_STATUS_NULL_ARGUMENT, "`session`");

    /* struct_size. */
    CsflowSessionOptions small = options;
    small.struct_size = 16;
    check("struct_size too small", csflow_session_create(model, &small, &session), CSFLOW_STATUS_INVALID_ARGUMENT,
          "struct_size is 16");
    CsflowSessionOptions garbage = options;
    garbage.struct_size = (size_t)1 << 30;
    check("struct_size garbage", csflow_session_create(model, &garbage, &session), CSFLOW_STATUS_INVALID_ARGUMENT,
          "struct_size");
    struct NewerOptions newer;
    memset(&newer, 0, sizeof newer);
    newer.known = options;
    newer.known.struct_size = sizeof newer;
    newer.extra[0] = 1;
    check("struct_size too large, unknown field set", csflow_session_create(model, &newer.known, &session),
          CSFLOW_STATUS_UNSUPPORTED, "newer header");
    newer.extra[0] = 0;
    check("struct_size too large, unknown fields zero", csflow_session_create(model, &newer.known, &session),
          CSFLOW_STATUS_OK, NULL);
    csflow_session_free(session);
    session = NULL;

    /* Unknown enumeration values. */
    CsflowSessionOptions bad = options;
    bad.precision = 42;
    check("unknown precision", csflow_session_create(model, &bad, &session), CSFLOW_STATUS_INVALID_ARGUMENT,
          "unknown precision value 42");
    bad = options;
    bad.pad_mode = -1;
    check("unknown pad mode", csflow_session_create(model, &bad, &session), CSFLOW_STATUS_INVALID_ARGUMENT, "pad_mode");
    bad = options;
    bad.max_isa = 99;
    check("unknown isa", csflow_session_create(model, &bad, &session), CSFLOW_STATUS_INVALID_ARGUMENT, "max_isa");

    size_t arena_size = 0;
    check("arena size", csflow_session_arena_size(model, &options, &arena_size), CSFLOW_STATUS_OK, NULL);
    expect_true("arena size positive", arena_size > 0);
    check("session", csflow_session_create(model, &options, &session), CSFLOW_STATUS_OK, NULL);

    uint8_t *p1 = frame(W + 32, H, 0, 0), *p2 = frame(W + 32, H, 3, 1);
    CsflowImage a = view(p1, W, H), b = view(p2, W, H);
    a.stride = b.stride = (W + 32) * 3;
    float *flow = malloc((size_t)(W + 32) * H * 2 * sizeof(float));
    const size_t stride = W * 2 * sizeof(float);

    check("NULL session", csflow_session_run(NULL, &a, &b, flow, stride), CSFLOW_STATUS_NULL_ARGUMENT, "`session`");
    check("NULL frame", csflow_session_run(session, &a, NULL, flow, stride), CSFLOW_STATUS_NULL_ARGUMENT, "`frame2`");
    check("NULL flow", csflow_session_run(session, &a, &b, NULL, stride), CSFLOW_STATUS_NULL_ARGUMENT, "`flow`");
    CsflowImage no_data = a;
    no_data.data = NULL;
    check("NULL frame data", csflow_session_run(session, &no_data, &b, flow, stride), CSFLOW_STATUS_NULL_ARGUMENT,
          "frame1->data");
    check("NULL output", csflow_session_run_ex(session, &a, &b, NULL), CSFLOW_STATUS_NULL_ARGUMENT, "`output`");
    CsflowImage odd = b;
    odd.pixel_format = 17;
    check("unknown pixel format", csflow_session_run(session, &a, &odd, flow, stride), CSFLOW_STATUS_INVALID_ARGUMENT,
          "pixel_format value 17");
    CsflowImage wide_a = view(p1, W + 32, H), wide_b = view(p2, W + 32, H);
    check("frame larger than the plan", csflow_session_run(session, &wide_a, &wide_b, flow, (W + 32) * 8),
          CSFLOW_STATUS_SIZE_EXCEEDS_PLAN, "larger than the session's planned 128x128");
    CsflowImage shorter = b;
    shorter.height = H - 2;
    check("frames of different sizes", csflow_session_run(session, &a, &shorter, flow, stride),
          CSFLOW_STATUS_INVALID_ARGUMENT, "frames differ in size");
    check("output stride too small", csflow_session_run(session, &a, &b, flow, stride - 8),
          CSFLOW_STATUS_INVALID_ARGUMENT, "flow_stride");
    CsflowImage tiny_a = view(p1, 100, 100), tiny_b = view(p2, 100, 100);
    tiny_a.stride = tiny_b.stride = (W + 32) * 3;
    check("frame too small", csflow_session_run(session, &tiny_a, &tiny_b, flow, stride),
          CSFLOW_STATUS_INVALID_ARGUMENT, "too small");

    /* Camera formats: NV12 in one buffer (the RGB buffer is large enough), odd sizes, planar frames. */
    CsflowImage nv12 = a;
    nv12.pixel_format = CSFLOW_PIXEL_FORMAT_NV12;
    nv12.stride = W; /* 1.5 rows of W bytes per pixel row: inside the RGB buffer */
    check("NV12 in one buffer", csflow_session_run(session, &nv12, &nv12, flow, stride), CSFLOW_STATUS_OK, NULL);
    CsflowImage nv12_odd = nv12;
    nv12_odd.width = W - 1;
    check("NV12 of odd width", csflow_session_run(session, &nv12_odd, &nv12_odd, flow, stride),
          CSFLOW_STATUS_INVALID_ARGUMENT, "even width and height");
    CsflowImage yuyv_odd = a;
    yuyv_odd.pixel_format = CSFLOW_PIXEL_FORMAT_YUYV;
    yuyv_odd.width = W - 1;
    check("YUYV of odd width", csflow_session_run(session, &yuyv_odd, &yuyv_odd, flow, stride),
          CSFLOW_STATUS_INVALID_ARGUMENT, "even width");
    CsflowPlanarImage planar;
    memset(&planar, 0, sizeof planar);
    planar.struct_size = sizeof planar;
    planar.width = W;
    planar.height = H;
    planar.pixel_format = CSFLOW_PIXEL_FORMAT_I420;
    planar.planes[0] = p1;
    planar.strides[0] = W;
    planar.planes[1] = p2;
    planar.strides[1] = W / 2;
    CsflowFlowOutput planar_out;
    memset(&planar_out, 0, sizeof planar_out);
    planar_out.struct_size = sizeof planar_out;
    planar_out.flow = flow;
    planar_out.flow_stride = stride;
    check("I420 without a V plane", csflow_session_run_planar(session, &planar, &planar, &planar_out),
          CSFLOW_STATUS_NULL_ARGUMENT, "frame1->planes[2]");
    planar.planes[2] = p2 + W;
    planar.strides[2] = W / 2;
    check("I420 planes", csflow_session_run_planar(session, &planar, &planar, &planar_out), CSFLOW_STATUS_OK, NULL);
    CsflowSessionOptions refused = options;
    const uint32_t no_such_cpu[] = {1023};
    refused.cpu_cores = no_such_cpu;
    refused.cpu_core_count = 1;
    CsflowSession *pinned = NULL;
    check("affinity refused", csflow_session_create(model, &refused, &pinned), CSFLOW_STATUS_UNSUPPORTED,
          "cannot pin worker");
    expect_true("no session on refusal", pinned == NULL);

    /* A valid run, with the 1/8-resolution outputs. */
    uint32_t lw = 0, lh = 0;
    check("low-res size", csflow_low_res_size(W, H, &lw, &lh), CSFLOW_STATUS_OK, NULL);
    float *low = malloc((size_t)lw * lh * 2 * sizeof(float));
    CsflowFlowOutput out;
    memset(&out, 0, sizeof out);
    out.struct_size = sizeof out;
    out.flow = flow;
    out.flow_stride = stride;
    out.low = low;
    check("run", csflow_session_run_ex(session, &a, &b, &out), CSFLOW_STATUS_OK, NULL);
    int finite = 1;
    for (size_t i = 0; i < (size_t)W * H * 2; i++) finite &= isfinite(flow[i]) != 0;
    for (size_t i = 0; i < (size_t)lw * lh * 2; i++) finite &= isfinite(low[i]) != 0;
    expect_true("flow is finite", finite);
    char message[8];
    size_t needed = 99;
    csflow_last_error(message, sizeof message, &needed);
    expect_true("message cleared after success", needed == 1 && message[0] == '\0');

    /* Streams and budgets. */
    CsflowStream *stream = NULL;
    CsflowStreamOutput sout;
    memset(&sout, 0, sizeof sout);
    sout.struct_size = sizeof sout;
    sout.flow = flow;
    sout.flow_stride = stride;
    CsflowStreamReport report;
    memset(&report, 0, sizeof report);
    report.struct_size = sizeof report;
    check("push before create", csflow_stream_push(stream, &a, &sout, &report), CSFLOW_STATUS_NULL_ARGUMENT,
          "`stream`");
    CsflowStreamOptions sopts;
    check("stream options default", csflow_stream_options_default(&sopts), CSFLOW_STATUS_OK, NULL);
    CsflowStreamOptions small_sopts = sopts;
    small_sopts.struct_size = 4;
    check("stream options struct_size too small", csflow_stream_create(model, &options, &small_sopts, &stream),
          CSFLOW_STATUS_INVALID_ARGUMENT, "struct_size is 4");
    expect_true("failed create leaves NULL", stream == NULL);
    sopts.bidirectional = 1;
    CsflowSessionOptions three = options;
    three.iterations = 3;
    check("stream", csflow_stream_create(model, &three, &sopts, &stream), CSFLOW_STATUS_OK, NULL);
    check("push NULL frame", csflow_stream_push(stream, NULL, &sout, &report), CSFLOW_STATUS_NULL_ARGUMENT,
          "`frame`");
    check("first push without output", csflow_stream_push(stream, &a, NULL, &report), CSFLOW_STATUS_OK, NULL);
    expect_true("first push has no flow", report.has_flow == 0);
    check("second push without output", csflow_stream_push(stream, &b, NULL, &report),
          CSFLOW_STATUS_NULL_ARGUMENT, "`output`");
    CsflowStreamOutput bad_out = sout;
    bad_out.struct_size = 16;
    check("stream output struct_size too small", csflow_stream_push(stream, &b, &bad_out, &report),
          CSFLOW_STATUS_INVALID_ARGUMENT, "struct_size is 16");
    CsflowStreamReport bad_report = report;
    bad_report.struct_size = 0;
    check("stream report struct_size zero", csflow_stream_push(stream, &b, &sout, &bad_report),
          CSFLOW_STATUS_INVALID_ARGUMENT, "report->struct_size is 0");
    check("size change", csflow_stream_push(stream, &shorter, &sout, &report), CSFLOW_STATUS_INVALID_ARGUMENT,
          "128x126");
    CsflowBudget budget;
    check("budget default", csflow_budget_default(&budget), CSFLOW_STATUS_OK, NULL);
    CsflowBudget bad_budget = budget;
    bad_budget.struct_size = 1;
    check("budget struct_size too small", csflow_stream_set_budget(stream, &bad_budget),
          CSFLOW_STATUS_INVALID_ARGUMENT, "budget->struct_size is 1");
    budget.deadline_us = 0;
    check("zero deadline", csflow_stream_set_budget(stream, &budget), CSFLOW_STATUS_OK, NULL);
    uint8_t *validity = malloc((size_t)W * H);
    float *backward = malloc((size_t)W * H * 2 * sizeof(float));
    sout.backward = backward;
    sout.backward_stride = stride;
    sout.validity = validity;
    sout.validity_stride = W;
    check("bidirectional push", csflow_stream_push(stream, &b, &sout, &report), CSFLOW_STATUS_OK, NULL);
    expect_true("one iteration each way, stopped by the deadline",
                report.has_flow == 1 && report.has_backward == 1 && report.iterations == 1 &&
                    report.backward_iterations == 1 && report.stop_reason == CSFLOW_STOP_REASON_DEADLINE);
    check("reset", csflow_stream_reset(stream), CSFLOW_STATUS_OK, NULL);
    check("NULL budget session", csflow_session_set_budget(NULL, &budget), CSFLOW_STATUS_NULL_ARGUMENT,
          "`session`");
    csflow_stream_free(stream);
    csflow_stream_free(NULL);
    free(validity);
    free(backward);

    free(low);
    free(flow);
    free(p1);
    free(p2);
    csflow_session_free(session);
    csflow_model_free(model);
    csflow_session_free(NULL);
    csflow_model_free(NULL);
    csflow_image_data_free(NULL);
    printf("%d passed, %d failed\n", passed, failed);
    return failed == 0 ? 0 : 1;
}
