/**
 * @file csflow.hpp
 * @brief Header-only C++17 RAII wrapper over the csflow C API (csflow.h).
 *
 * Error handling: results, not exceptions. Every call that can fail returns a `[[nodiscard]]`
 * csflow::Status or csflow::Result<T> (an `std::expected`-style value-or-status). Reasons: automotive
 * C++ code bases are often built with `-fno-exceptions` or restrict exceptions (AUTOSAR C++14,
 * MISRA C++), `std::expected` itself is C++23, and a status you cannot ignore maps one-to-one onto
 * the C API's ::CsflowStatus and its per-thread message. This header works with and without
 * exceptions; it never throws itself (std::string may still report allocation failure the way the
 * build handles it).
 *
 * Ownership and threading follow csflow.h: csflow::Model is a shared, thread-safe handle (copies share
 * the same weights); csflow::Session, csflow::Stream and csflow::ImageData are move-only and owned; a
 * Session or Stream is used by one thread at a time. Every handle is default-constructible and empty after being moved from:
 * `valid()` / `explicit operator bool` tell, and calls on an empty handle return
 * `CSFLOW_STATUS_NULL_ARGUMENT` (they never crash), so handles can be plain class members.
 *
 * cv::Mat-like buffers (anything with `data`, `step`, `cols`, `rows`, `channels()` and `elemSize()`,
 * e.g. cv::Mat) are taken by csflow::mat_image and csflow::Session::run_into without this header
 * needing OpenCV.
 *
 * @code
 * auto model = csflow::Model::bundled();
 * if (!model) { std::fprintf(stderr, "%s\n", model.status().message().c_str()); return 1; }
 * auto options = csflow::default_options();
 * options.max_width = 1024; options.max_height = 436;
 * auto session = csflow::Session::create(*model, options);
 * // cv::Mat bgr1, bgr2 (CV_8UC3); cv::Mat flow(436, 1024, CV_32FC2);
 * auto a = csflow::mat_image(bgr1, CSFLOW_PIXEL_FORMAT_BGR8);   // Result<CsflowImage>: checks the Mat
 * auto b = csflow::mat_image(bgr2, CSFLOW_PIXEL_FORMAT_BGR8);
 * csflow::Status st = session->run_into(*a, *b, flow);
 * @endcode
 */
#ifndef CSFLOW_HPP
#define CSFLOW_HPP

#include "csflow.h"

#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>

namespace csflow {

/** Outcome of a call: a ::CsflowStatus and, on failure, the library's message. */
class [[nodiscard]] Status {
public:
    /** Success. */
    Status() noexcept = default;
    Status(CsflowStatus code, std::string message) : code_(code), message_(std::move(message)) {}

    /** Turns a C status into a Status, taking the calling thread's message on failure. */
    static Status from(CsflowStatus code) {
        if (code == CSFLOW_STATUS_OK) {
            return Status();
        }
        size_t needed = 0;
        (void)csflow_last_error(nullptr, 0, &needed);
        std::string message(needed > 0 ? needed - 1 : 0, '\0');
        if (needed > 1) {
            (void)csflow_last_error(&message[0], needed, nullptr);
        }
        return Status(code, std::move(message));
    }

    bool ok() const noexcept { return code_ == CSFLOW_STATUS_OK; }
    explicit operator bool() const noexcept { return ok(); }
    CsflowStatus code() const noexcept { return code_; }
    /** The detailed message ("csflow_session_run: size exceeds plan: ..."); empty on success. */
    const std::string& message() const noexcept { return message_; }
    /** Short name of the status ("size exceeds plan"). */
    const char* name() const noexcept { return csflow_status_str(code_); }

private:
    CsflowStatus code_ = CSFLOW_STATUS_OK;
    std::string message_;
};

/**
 * A value or the Status of why there is none. Accessing the value of a failed Result is a
 * programming error and aborts (as `std::expected` with exceptions disabled would).
 */
template <class T>
class [[nodiscard]] Result {
public:
    Result(T value) : value_(std::move(value)) {}  // NOLINT: implicit by design
    Result(Status status) : status_(std::move(status)) {
        if (status_.ok()) {
            status_ = Status(CSFLOW_STATUS_INTERNAL, "csflow::Result made from a success status");
        }
    }

    bool ok() const noexcept { return value_.has_value(); }
    explicit operator bool() const noexcept { return ok(); }
    /** Success, or why the call failed. */
    const Status& status() const noexcept { return status_; }

    T& value() & {
        checked();
        return *value_;
    }
    const T& value() const& {
        checked();
        return *value_;
    }
    T&& value() && {
        checked();
        return std::move(*value_);
    }
    T& operator*() & { return value(); }
    const T& operator*() const& { return value(); }
    T&& operator*() && { return std::move(*this).value(); }
    T* operator->() { return &value(); }
    const T* operator->() const { return &value(); }

private:
    void checked() const {
        if (!value_) {
            std::abort();
        }
    }
    std::optional<T> value_;
    Status status_;
};

/** The loaded library's version, "MAJOR.MINOR.PATCH". */
inline const char* version() noexcept { return csflow_version(); }

/** Start-up check that the loaded library implements the ABI this header declares. */
inline Status check_abi() { return Status::from(csflow_check_abi(CSFLOW_ABI_VERSION)); }

/** Session options of this version, filled by ::csflow_session_options_default. */
inline CsflowSessionOptions default_options() noexcept {
    CsflowSessionOptions options{};
    (void)csflow_session_options_default(&options);
    return options;
}

/** A frame descriptor (e.g. from a cv::Mat: data, cols, rows, step). The pixels are not copied. */
inline CsflowImage image_view(const void* data, uint32_t width, uint32_t height, size_t stride,
                              CsflowPixelFormat format) noexcept {
    CsflowImage image{};
    image.data = data;
    image.width = width;
    image.height = height;
    image.stride = stride;
    image.pixel_format = format;
    return image;
}

/** A descriptor for frames whose planes have their own buffers and strides (NV12: Y, UV; NV21: Y,
 *  VU; I420: Y, U, V; one-plane formats: only the first), for Session::run_planar. */
inline CsflowPlanarImage planar_view(CsflowPixelFormat format, uint32_t width, uint32_t height,
                                     const void* plane0, size_t stride0,
                                     const void* plane1 = nullptr, size_t stride1 = 0,
                                     const void* plane2 = nullptr, size_t stride2 = 0) noexcept {
    CsflowPlanarImage image{};
    image.struct_size = sizeof image;
    image.width = width;
    image.height = height;
    image.pixel_format = format;
    image.planes[0] = plane0;
    image.planes[1] = plane1;
    image.planes[2] = plane2;
    image.strides[0] = stride0;
    image.strides[1] = stride1;
    image.strides[2] = stride2;
    return image;
}

/**
 * A frame descriptor for a cv::Mat-like 8-bit buffer (`data`, `step`, `cols`, `rows`, `channels()`,
 * `elemSize()`), checked: RGB8/BGR8 need 3 channels, RGBA8/BGRA8 4, GRAY8 1, YUYV/UYVY 2 (a CV_8UC2
 * Mat); NV12, NV21 and I420 take one channel and `rows = height * 3 / 2` (the layout OpenCV's
 * cvtColor uses for them: the chroma rows follow the luma rows). A Mat ROI works (its `step`
 * is kept); the Mat must outlive the run.
 */
template <class Mat>
Result<CsflowImage> mat_image(const Mat& mat, CsflowPixelFormat format) {
    size_t bytes_per_pixel = 0;
    Status st = Status::from(csflow_pixel_format_size(format, &bytes_per_pixel));
    if (!st) return st;
    const bool planar = format == CSFLOW_PIXEL_FORMAT_NV12 || format == CSFLOW_PIXEL_FORMAT_NV21 ||
                        format == CSFLOW_PIXEL_FORMAT_I420;
    const size_t channels = static_cast<size_t>(mat.channels());
    if (static_cast<size_t>(mat.elemSize()) != channels || channels != bytes_per_pixel) {
        return Status(CSFLOW_STATUS_INVALID_ARGUMENT,
                      "csflow::mat_image: the Mat has " + std::to_string(channels) +
                          " channel(s) of " +
                          std::to_string(channels ? mat.elemSize() / channels : 0) +
                          " byte(s), the pixel format needs " + std::to_string(bytes_per_pixel) +
                          " 8-bit channel(s)");
    }
    if (mat.rows < 0 || mat.cols < 0 || (planar && mat.rows % 3 != 0)) {
        return Status(CSFLOW_STATUS_INVALID_ARGUMENT,
                      "csflow::mat_image: a " + std::to_string(mat.rows) + "-row Mat is not " +
                          (planar ? "height * 3 / 2 rows of a planar YUV frame" : "a frame"));
    }
    return image_view(mat.data, static_cast<uint32_t>(mat.cols),
                      static_cast<uint32_t>(planar ? mat.rows / 3 * 2 : mat.rows),
                      static_cast<size_t>(mat.step), format);
}

/** Immutable weights; copies share them. Thread-safe. Default-constructed or moved-from: empty. */
class Model {
public:
    /** An empty handle (see valid()). */
    Model() noexcept = default;

    /** The model compiled into the library. */
    static Result<Model> bundled() {
        CsflowModel* raw = nullptr;
        Status st = Status::from(csflow_model_load_bundled(&raw));
        if (!st) return st;
        return Model(raw);
    }
    /** A csflow weight file. */
    static Result<Model> from_file(const std::string& path) {
        CsflowModel* raw = nullptr;
        Status st = Status::from(csflow_model_load_file(path.c_str(), &raw));
        if (!st) return st;
        return Model(raw);
    }
    /** A weight file in memory; `data` is not retained after the call. */
    static Result<Model> from_memory(const void* data, size_t size) {
        CsflowModel* raw = nullptr;
        Status st = Status::from(
            csflow_model_load_memory(data, size, CSFLOW_MODEL_MEMORY_FLAGS_COPY, &raw));
        if (!st) return st;
        return Model(raw);
    }

    Result<CsflowModelInfo> info() const {
        CsflowModelInfo info{};
        info.struct_size = sizeof info;
        Status st = Status::from(csflow_model_get_info(get(), &info));
        if (!st) return st;
        return info;
    }

    /** The C handle, for calls this wrapper does not cover. */
    const CsflowModel* get() const noexcept { return model_.get(); }
    /** Holds a model (false when default-constructed or moved from). */
    bool valid() const noexcept { return model_ != nullptr; }
    explicit operator bool() const noexcept { return valid(); }

private:
    explicit Model(CsflowModel* raw) : model_(raw, &csflow_model_free) {}
    std::shared_ptr<CsflowModel> model_;
};

/** Pixels decoded from a PNG/JPEG file by the library (the same decoding as the csflow CLI).
 *  Move-only; default-constructed or moved-from: empty. */
class ImageData {
public:
    ImageData() noexcept = default;

    static Result<ImageData> load(const std::string& path,
                                  CsflowPixelFormat format = CSFLOW_PIXEL_FORMAT_RGB8) {
        CsflowImageData* raw = nullptr;
        Status st = Status::from(csflow_image_data_load(path.c_str(), format, &raw));
        if (!st) return st;
        return ImageData(raw);
    }
    /** A descriptor of the pixels, valid while this object lives. */
    CsflowImage view() const noexcept {
        CsflowImage image{};
        (void)csflow_image_data_view(image_.get(), &image);
        return image;
    }
    uint32_t width() const noexcept { return view().width; }
    uint32_t height() const noexcept { return view().height; }
    bool valid() const noexcept { return image_ != nullptr; }
    explicit operator bool() const noexcept { return valid(); }

private:
    struct Free {
        void operator()(CsflowImageData* p) const noexcept { csflow_image_data_free(p); }
    };
    explicit ImageData(CsflowImageData* raw) : image_(raw) {}
    std::unique_ptr<CsflowImageData, Free> image_;
};

/** One camera's session. Move-only; one thread at a time. Default-constructed or moved-from: empty
 *  (its calls return CSFLOW_STATUS_NULL_ARGUMENT). */
class Session {
public:
    Session() noexcept = default;

    /** Bytes of arena a session with `options` needs (for a caller-owned `options.arena`). */
    static Result<size_t> arena_size(const Model& model, const CsflowSessionOptions& options) {
        size_t size = 0;
        Status st = Status::from(csflow_session_arena_size(model.get(), &options, &size));
        if (!st) return st;
        return size;
    }

    static Result<Session> create(const Model& model,
                                  const CsflowSessionOptions& options = default_options()) {
        CsflowSession* raw = nullptr;
        Status st = Status::from(csflow_session_create(model.get(), &options, &raw));
        if (!st) return st;
        return Session(raw);
    }

    /** Flow into a caller buffer of (u, v) floats with `flow_stride` bytes per row. */
    Status run(const CsflowImage& frame1, const CsflowImage& frame2, float* flow,
               size_t flow_stride) {
        return Status::from(csflow_session_run(get(), &frame1, &frame2, flow, flow_stride));
    }

    /** Flow into `flow`, resized to width * height * 2 dense floats. */
    Status run(const CsflowImage& frame1, const CsflowImage& frame2, std::vector<float>& flow) {
        flow.resize(size_t{frame1.width} * frame1.height * 2);
        return run(frame1, frame2, flow.data(), size_t{frame1.width} * 2 * sizeof(float));
    }

    /** Flow into a cv::Mat-like CV_32FC2 buffer of the frames' size (`data`, `step`, `cols`, `rows`,
     *  `channels()`, `elemSize()`), e.g. `cv::Mat flow(rows, cols, CV_32FC2)`; checked. */
    template <class Mat>
    Status run_into(const CsflowImage& frame1, const CsflowImage& frame2, Mat& flow) {
        if (flow.channels() != 2 || static_cast<size_t>(flow.elemSize()) != 2 * sizeof(float) ||
            flow.cols != static_cast<int>(frame1.width) ||
            flow.rows != static_cast<int>(frame1.height)) {
            return Status(CSFLOW_STATUS_INVALID_ARGUMENT,
                          "csflow::Session::run_into: the flow Mat must be CV_32FC2 of " +
                              std::to_string(frame1.width) + "x" + std::to_string(frame1.height) +
                              ", it is " + std::to_string(flow.cols) + "x" +
                              std::to_string(flow.rows) + " with " +
                              std::to_string(flow.elemSize()) + "-byte elements");
        }
        return run(frame1, frame2, reinterpret_cast<float*>(flow.data),
                   static_cast<size_t>(flow.step));
    }

    /** Flow of frames with separate planes (see csflow::planar_view and ::CsflowFlowOutput). */
    Status run_planar(const CsflowPlanarImage& frame1, const CsflowPlanarImage& frame2,
                      float* flow, size_t flow_stride) {
        CsflowFlowOutput output{};
        output.struct_size = sizeof output;
        output.flow = flow;
        output.flow_stride = flow_stride;
        return Status::from(csflow_session_run_planar(get(), &frame1, &frame2, &output));
    }

    /** Flow with optional 1/8-resolution outputs (see ::CsflowFlowOutput). */
    Status run(const CsflowImage& frame1, const CsflowImage& frame2,
               const CsflowFlowOutput& output) {
        return Status::from(csflow_session_run_ex(get(), &frame1, &frame2, &output));
    }

    /** `run` within `budget` for this call only, reporting what the iterations did. */
    Result<CsflowRunReport> run(const CsflowImage& frame1, const CsflowImage& frame2,
                                const CsflowFlowOutput& output, const CsflowBudget& budget) {
        CsflowRunReport report{};
        report.struct_size = sizeof report;
        Status st = Status::from(
            csflow_session_run_budgeted(get(), &frame1, &frame2, &output, &budget, &report));
        if (!st) return st;
        return report;
    }

    /** Limits every later run (see ::CsflowBudget); `default_budget()` lifts them. */
    Status set_budget(const CsflowBudget& budget) {
        return Status::from(csflow_session_set_budget(get(), &budget));
    }

    Result<CsflowSessionInfo> info() const {
        CsflowSessionInfo info{};
        info.struct_size = sizeof info;
        Status st = Status::from(csflow_session_get_info(session_.get(), &info));
        if (!st) return st;
        return info;
    }

    /** The C handle, for calls this wrapper does not cover. */
    CsflowSession* get() const noexcept { return session_.get(); }
    bool valid() const noexcept { return session_ != nullptr; }
    explicit operator bool() const noexcept { return valid(); }

private:
    struct Free {
        void operator()(CsflowSession* p) const noexcept { csflow_session_free(p); }
    };
    explicit Session(CsflowSession* raw) : session_(raw) {}
    std::unique_ptr<CsflowSession, Free> session_;
};

/** No limits (filled by ::csflow_budget_default). */
inline CsflowBudget default_budget() noexcept {
    CsflowBudget budget{};
    (void)csflow_budget_default(&budget);
    return budget;
}

/** Stream options of this version, filled by ::csflow_stream_options_default. */
inline CsflowStreamOptions default_stream_options() noexcept {
    CsflowStreamOptions options{};
    (void)csflow_stream_options_default(&options);
    return options;
}

/** An empty ::CsflowStreamOutput with `struct_size` set: fill in the buffers you want. */
inline CsflowStreamOutput stream_output(float* flow, size_t flow_stride) noexcept {
    CsflowStreamOutput output{};
    output.struct_size = sizeof output;
    output.flow = flow;
    output.flow_stride = flow_stride;
    return output;
}

/**
 * A video stream: frames pushed one at a time, each frame's encodings computed once (see
 * ::csflow_stream_create). Move-only; one thread at a time.
 */
class Stream {
public:
    Stream() noexcept = default;

    static Result<size_t> arena_size(const Model& model, const CsflowSessionOptions& options,
                                     const CsflowStreamOptions& stream_options) {
        size_t size = 0;
        Status st = Status::from(
            csflow_stream_arena_size(model.get(), &options, &stream_options, &size));
        if (!st) return st;
        return size;
    }

    static Result<Stream> create(const Model& model,
                                 const CsflowSessionOptions& options = default_options(),
                                 const CsflowStreamOptions& stream_options =
                                     default_stream_options()) {
        CsflowStream* raw = nullptr;
        Status st =
            Status::from(csflow_stream_create(model.get(), &options, &stream_options, &raw));
        if (!st) return st;
        return Stream(raw);
    }

    /**
     * Pushes the next frame; from the second frame on, writes the flow from the previous one into
     * `output`. The report's `has_flow` says whether it did.
     */
    Result<CsflowStreamReport> push(const CsflowImage& frame, const CsflowStreamOutput& output) {
        CsflowStreamReport report{};
        report.struct_size = sizeof report;
        Status st = Status::from(csflow_stream_push(get(), &frame, &output, &report));
        if (!st) return st;
        return report;
    }

    /** Forgets the kept frame: the next push starts a new stream (e.g. at another size). */
    Status reset() { return Status::from(csflow_stream_reset(get())); }

    /** Limits every later push (see ::CsflowBudget). */
    Status set_budget(const CsflowBudget& budget) {
        return Status::from(csflow_stream_set_budget(get(), &budget));
    }

    /** The C handle, for calls this wrapper does not cover. */
    CsflowStream* get() const noexcept { return stream_.get(); }
    /** False for a default-constructed or moved-from stream (its calls return NULL_ARGUMENT). */
    bool valid() const noexcept { return stream_ != nullptr; }
    explicit operator bool() const noexcept { return valid(); }

private:
    struct Free {
        void operator()(CsflowStream* p) const noexcept { csflow_stream_free(p); }
    };
    explicit Stream(CsflowStream* raw) : stream_(raw) {}
    std::unique_ptr<CsflowStream, Free> stream_;
};

}  // namespace csflow

#endif  // CSFLOW_HPP
