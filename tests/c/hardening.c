/* Bounded work from C (issue 15): limits on options, crafted model buffers and files, and one session
 * used from two threads: the second call gets CSFLOW_STATUS_BUSY, and csflow_session_cancel from the
 * second thread stops the first thread's run with CSFLOW_STATUS_CANCELLED. Prints "N passed, M failed". */
#include <csflow/csflow.h>

#include <pthread.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

enum { W = 320, H = 256 }; /* 100 iterations at this size take several seconds */

static int passed, failed;

static void check(const char *name, CsflowStatus got, CsflowStatus want, const char *needle) {
    char message[1024];
    csflow_last_error(message, sizeof message, NULL);
    if (got == want && (needle == NULL || strstr(message, needle) != NULL)) {
        passed++;
        printf("ok   %-44s %s\n", name, message);
    } else {
        failed++;
        printf("FAIL %-44s status %d (%s), wanted %d (%s); message \"%s\" should mention \"%s\"\n", name, (int)got,
               csflow_status_str(got), (int)want, csflow_status_str(want), message, needle ? needle : "");
    }
}

static void sleep_ms(long ms) {
    struct timespec t = {ms / 1000, (ms % 1000) * 1000000L};
    nanosleep(&t, NULL);
}

struct run_args {
    CsflowSession *session;
    const CsflowImage *a, *b;
    float *flow;
    volatile int started;
    CsflowStatus status;
};

static void *run_thread(void *p) {
    struct run_args *r = p;
    r->started = 1;
    r->status = csflow_session_run(r->session, r->a, r->b, r->flow, (size_t)W * 8);
    return NULL;
}

/* A model buffer: an 8-byte little-endian header length, then `header`, then `data` zero bytes. */
static unsigned char *framed(const char *header, size_t data, size_t *size) {
    size_t n = strlen(header);
    *size = 8 + n + data;
    unsigned char *b = calloc(*size, 1);
    for (int i = 0; i < 8; i++) b[i] = (unsigned char)((uint64_t)n >> (8 * i));
    memcpy(b + 8, header, n);
    return b;
}

int main(void) {
    CsflowModel *model = NULL;
    check("bundled model", csflow_model_load_bundled(&model), CSFLOW_STATUS_OK, NULL);
    CsflowSessionOptions options;
    csflow_session_options_default(&options);
    options.max_width = W;
    options.max_height = H;
    options.threads = 1;

    /* Limits on options. */
    size_t size = 0;
    CsflowSessionOptions bad = options;
    bad.iterations = 100000;
    check("iterations 100000", csflow_session_arena_size(model, &bad, &size), CSFLOW_STATUS_INVALID_ARGUMENT,
          "iters 100000");
    bad = options;
    bad.threads = 1000;
    CsflowSession *session = NULL;
    check("threads 1000", csflow_session_create(model, &bad, &session), CSFLOW_STATUS_INVALID_ARGUMENT,
          "threads 1000");
    bad = options;
    bad.max_width = bad.max_height = 1u << 30;
    check("2^30 x 2^30 arena size", csflow_session_arena_size(model, &bad, &size), CSFLOW_STATUS_INVALID_ARGUMENT,
          "max size");

    /* Crafted model buffers and files. */
    size_t n;
    unsigned char *huge = framed("{\"a\":{\"dtype\":\"F32\",\"shape\":[2],\"data_offsets\":[0,1000000000000]}}", 0, &n);
    CsflowModel *m = NULL;
    check("header announcing 1 TB", csflow_model_load_memory(huge, n, CSFLOW_MODEL_MEMORY_FLAGS_COPY, &m),
          CSFLOW_STATUS_MODEL_FORMAT, "more than a model file may hold");
    free(huge);
    unsigned char *cut = framed("{\"a\":{\"dtype\":\"F32\",\"shape\":[2],\"data_offsets\":[0,8]}}", 3, &n);
    check("truncated model", csflow_model_load_memory(cut, n, CSFLOW_MODEL_MEMORY_FLAGS_COPY, &m),
          CSFLOW_STATUS_MODEL_FORMAT, "file ends at byte");
    free(cut);
    unsigned char *twice =
        framed("{\"a\":{\"dtype\":\"F32\",\"dtype\":\"F32\",\"shape\":[2],\"data_offsets\":[0,8]}}", 8, &n);
    check("duplicate header key", csflow_model_load_memory(twice, n, CSFLOW_MODEL_MEMORY_FLAGS_COPY, &m),
          CSFLOW_STATUS_MODEL_FORMAT, "duplicate key");
    free(twice);
    check("/dev/zero as a model", csflow_model_load_file("/dev/zero", &m), CSFLOW_STATUS_MODEL_FORMAT, "JSON header");

    /* One session, two threads. */
    options.iterations = 100;
    check("session", csflow_session_create(model, &options, &session), CSFLOW_STATUS_OK, NULL);
    uint8_t *pixels = malloc((size_t)W * H * 3);
    for (size_t i = 0; i < (size_t)W * H * 3; i++) pixels[i] = (uint8_t)((i * 2654435761u) >> 24);
    CsflowImage a = {pixels, (size_t)W * 3, W, H, CSFLOW_PIXEL_FORMAT_RGB8};
    float *flow = malloc((size_t)W * H * 2 * sizeof(float));
    float *other = malloc((size_t)W * H * 2 * sizeof(float));
    check("cancel with no run in progress", csflow_session_cancel(session), CSFLOW_STATUS_OK, NULL);
    check("cancel NULL", csflow_session_cancel(NULL), CSFLOW_STATUS_NULL_ARGUMENT, "`session`");
    struct run_args r = {session, &a, &a, flow, 0, CSFLOW_STATUS_OK};
    pthread_t thread;
    pthread_create(&thread, NULL, run_thread, &r);
    while (!r.started) sleep_ms(1);
    sleep_ms(300); /* 100 iterations take seconds: the run is still going */
    check("second thread on a running session", csflow_session_run(session, &a, &a, other, (size_t)W * 8),
          CSFLOW_STATUS_BUSY, "another thread is using this session");
    check("cancel from the second thread", csflow_session_cancel(session), CSFLOW_STATUS_OK, NULL);
    pthread_join(thread, NULL);
    check("the first thread's run was cancelled", r.status, CSFLOW_STATUS_CANCELLED, NULL);
    csflow_session_free(session);

    options.iterations = 1;
    check("session with 1 iteration", csflow_session_create(model, &options, &session), CSFLOW_STATUS_OK, NULL);
    check("the session runs after a cancel", csflow_session_run(session, &a, &a, flow, (size_t)W * 8), CSFLOW_STATUS_OK,
          NULL);
    csflow_session_free(session);
    csflow_model_free(model);
    free(pixels);
    free(flow);
    free(other);
    printf("%d passed, %d failed\n", passed, failed);
    return failed == 0 ? 0 : 1;
}
