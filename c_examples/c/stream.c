/* csflow C11 example: a video stream. Pushes the frames of DIR (PNG/JPEG files in name order) into a
 * csflow stream one at a time and prints, per frame, the wall-clock time of the push and the
 * refinement iterations it ran; optionally writes each pair's flow as OUTDIR/pair_NNNNN.flo.
 *
 *   csflow_stream_c DIR [-o OUTDIR] [--iters N] [--threads N] [--precision f32|f16|int8]
 *                   [--deadline-ms MS] [--warm-start] [--bidirectional]
 *
 * POSIX (opendir, clock_gettime) besides C11.
 */
#define _POSIX_C_SOURCE 200809L
#include <csflow/csflow.h>

#include <dirent.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "flo.h"

static int fail(const char *what, CsflowStatus status) {
    char message[1024];
    csflow_last_error(message, sizeof message, NULL);
    fprintf(stderr, "csflow_stream_c: %s failed: %s (%d): %s\n", what, csflow_status_str(status),
            (int)status, message);
    return 1;
}

static int usage(void) {
    fprintf(stderr, "usage: csflow_stream_c DIR [-o OUTDIR] [--iters N] [--threads N] "
                    "[--precision f32|f16|int8] [--deadline-ms MS] [--warm-start] [--bidirectional]\n");
    return 2;
}

static int is_image(const char *name) {
    const char *dot = strrchr(name, '.');
    return dot && (strcmp(dot, ".png") == 0 || strcmp(dot, ".jpg") == 0 || strcmp(dot, ".jpeg") == 0);
}

static int by_name(const void *a, const void *b) {
    return strcmp(*(char *const *)a, *(char *const *)b);
}

/* The image files of `dir`, sorted by name; NULL-terminated, caller frees. */
static char **list_frames(const char *dir, size_t *count) {
    DIR *d = opendir(dir);
    if (d == NULL) {
        return NULL;
    }
    size_t n = 0, cap = 16;
    char **names = malloc(cap * sizeof *names);
    struct dirent *e;
    while (names != NULL && (e = readdir(d)) != NULL) {
        if (!is_image(e->d_name)) {
            continue;
        }
        if (n + 1 == cap) {
            char **grown = realloc(names, (cap *= 2) * sizeof *names);
            if (grown == NULL) {
                break;
            }
            names = grown;
        }
        size_t len = strlen(dir) + strlen(e->d_name) + 2;
        names[n] = malloc(len);
        snprintf(names[n], len, "%s/%s", dir, e->d_name);
        n++;
    }
    closedir(d);
    if (names != NULL) {
        qsort(names, n, sizeof *names, by_name);
        names[n] = NULL;
    }
    *count = n;
    return names;
}

static double now_ms(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec * 1e3 + t.tv_nsec / 1e6;
}

static const char *stop_name(int32_t reason) {
    switch (reason) {
    case CSFLOW_STOP_REASON_COMPLETED: return "completed";
    case CSFLOW_STOP_REASON_MAX_ITERATIONS: return "max iterations";
    case CSFLOW_STOP_REASON_DEADLINE: return "deadline";
    case CSFLOW_STOP_REASON_CONVERGED: return "converged";
    default: return "?";
    }
}

static int by_value(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

int main(int argc, char **argv) {
    if (argc < 2) {
        return usage();
    }
    const char *dir = argv[1], *outdir = NULL;
    CsflowSessionOptions options;
    CsflowStreamOptions stream_options;
    CsflowBudget budget;
    csflow_session_options_default(&options);
    csflow_stream_options_default(&stream_options);
    csflow_budget_default(&budget);
    for (int i = 2; i < argc; i++) {
        const char *name = argv[i], *value = i + 1 < argc ? argv[i + 1] : NULL;
        if (strcmp(name, "--warm-start") == 0) {
            stream_options.warm_start = CSFLOW_WARM_START_ADD_TO_INITIAL;
            continue;
        }
        if (strcmp(name, "--bidirectional") == 0) {
            stream_options.bidirectional = 1;
            continue;
        }
        if (value == NULL) {
            return usage();
        }
        i++;
        if (strcmp(name, "-o") == 0) {
            outdir = value;
        } else if (strcmp(name, "--iters") == 0) {
            options.iterations = (uint32_t)strtoul(value, NULL, 10);
        } else if (strcmp(name, "--threads") == 0) {
            options.threads = (uint32_t)strtoul(value, NULL, 10);
        } else if (strcmp(name, "--deadline-ms") == 0) {
            budget.deadline_us = (int64_t)(strtod(value, NULL) * 1000.0);
        } else if (strcmp(name, "--precision") == 0) {
            if (strcmp(value, "f32") == 0) {
                options.precision = CSFLOW_PRECISION_F32;
            } else if (strcmp(value, "f16") == 0) {
                options.precision = CSFLOW_PRECISION_F16;
            } else if (strcmp(value, "int8") == 0) {
                options.precision = CSFLOW_PRECISION_INT8;
            } else {
                return usage();
            }
        } else {
            return usage();
        }
    }

    size_t count = 0;
    char **paths = list_frames(dir, &count);
    if (paths == NULL || count < 2) {
        fprintf(stderr, "csflow_stream_c: %s must hold at least two PNG or JPEG frames\n", dir);
        return 1;
    }
    int rc = 1;
    CsflowModel *model = NULL;
    CsflowStream *stream = NULL;
    CsflowImageData *image = NULL;
    float *flow = NULL;
    double *times = calloc(count, sizeof *times);
    CsflowStatus st = csflow_model_load_bundled(&model);
    if (st != CSFLOW_STATUS_OK) {
        rc = fail("csflow_model_load_bundled", st);
        goto done;
    }
    CsflowImage view;
    uint32_t width = 0, height = 0;
    size_t stride = 0;
    for (size_t k = 0; k < count; k++) {
        csflow_image_data_free(image);
        st = csflow_image_data_load(paths[k], CSFLOW_PIXEL_FORMAT_RGB8, &image);
        if (st != CSFLOW_STATUS_OK) {
            rc = fail(paths[k], st);
            goto done;
        }
        csflow_image_data_view(image, &view);
        if (stream == NULL) {
            /* Plan for the first frame's size; every frame of the directory must have it. */
            width = view.width;
            height = view.height;
            options.max_width = width;
            options.max_height = height;
            st = csflow_stream_create(model, &options, &stream_options, &stream);
            if (st == CSFLOW_STATUS_OK) {
                st = csflow_stream_set_budget(stream, &budget);
            }
            if (st != CSFLOW_STATUS_OK) {
                rc = fail("csflow_stream_create", st);
                goto done;
            }
            stride = (size_t)width * 2 * sizeof(float);
            flow = malloc(stride * height);
            if (flow == NULL) {
                fprintf(stderr, "csflow_stream_c: out of memory\n");
                goto done;
            }
        }
        CsflowStreamOutput out;
        memset(&out, 0, sizeof out);
        out.struct_size = sizeof out;
        out.flow = flow;
        out.flow_stride = stride;
        CsflowStreamReport report;
        memset(&report, 0, sizeof report);
        report.struct_size = sizeof report;
        double start = now_ms();
        st = csflow_stream_push(stream, &view, &out, &report);
        times[k] = now_ms() - start;
        if (st != CSFLOW_STATUS_OK) {
            rc = fail(paths[k], st);
            goto done;
        }
        if (!report.has_flow) {
            printf("frame %zu: %.1f ms (first frame: encoded and kept)\n", k, times[k]);
            continue;
        }
        printf("frame %zu: %.1f ms, %u iterations (%s)", k, times[k], (unsigned)report.iterations,
               stop_name(report.stop_reason));
        if (report.has_backward) {
            printf(", backward %u iterations", (unsigned)report.backward_iterations);
        }
        printf("\n");
        if (outdir != NULL) {
            char path[4096];
            snprintf(path, sizeof path, "%s/pair_%05zu.flo", outdir, k - 1);
            if (!write_flo(path, flow, width, height, stride)) {
                goto done;
            }
        }
    }
    qsort(times + 1, count - 1, sizeof *times, by_value);
    printf("%zu frames of %ux%u: median %.1f ms per streamed frame\n", count, (unsigned)width,
           (unsigned)height, times[1 + (count - 1) / 2]);
    rc = 0;

done:
    free(flow);
    free(times);
    csflow_image_data_free(image);
    csflow_stream_free(stream);
    csflow_model_free(model);
    for (size_t k = 0; k < count; k++) {
        free(paths[k]);
    }
    free(paths);
    return rc;
}
