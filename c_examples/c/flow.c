/* csflow C11 example: flow from FRAME1 to FRAME2 with the bundled model (or --model), written as
 * Middlebury .flo. Same defaults as `csflow flow FRAME1 FRAME2 -o OUT.flo`, so the outputs are
 * bit-identical.
 *
 *   csflow_flow_c FRAME1 FRAME2 OUT.flo [--iters N] [--pad sintel|kitti] [--threads N]
 *                 [--max-isa scalar|avx2|avx512] [--model FILE]
 */
#include <csflow/csflow.h>

#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "flo.h"

/* Prints what failed with the library's message for this thread; returns 1 for `return fail(...)`. */
static int fail(const char *what, CsflowStatus status) {
    char message[1024];
    csflow_last_error(message, sizeof message, NULL);
    fprintf(stderr, "csflow_flow_c: %s failed: %s (%d): %s\n", what, csflow_status_str(status),
            (int)status, message);
    return 1;
}

static int usage(void) {
    fprintf(stderr, "usage: csflow_flow_c FRAME1 FRAME2 OUT.flo [--iters N] [--pad sintel|kitti] "
                    "[--threads N] [--max-isa scalar|avx2|avx512|vnni] [--precision f32|f16|int8] [--model FILE]\n");
    return 2;
}

int main(int argc, char **argv) {
    if (argc < 4) {
        return usage();
    }
    const char *frame_paths[2] = {argv[1], argv[2]};
    const char *output = argv[3];
    const char *model_path = NULL;

    CsflowStatus st = csflow_check_abi(CSFLOW_ABI_VERSION);
    if (st != CSFLOW_STATUS_OK) {
        return fail("csflow_check_abi", st);
    }

    CsflowSessionOptions options;
    csflow_session_options_default(&options);
    for (int i = 4; i < argc; i += 2) {
        if (i + 1 >= argc) {
            return usage();
        }
        const char *name = argv[i], *value = argv[i + 1];
        if (strcmp(name, "--iters") == 0) {
            options.iterations = (uint32_t)strtoul(value, NULL, 10);
            if (options.iterations == 0) {
                return usage();
            }
        } else if (strcmp(name, "--threads") == 0) {
            options.threads = (uint32_t)strtoul(value, NULL, 10);
        } else if (strcmp(name, "--pad") == 0) {
            if (strcmp(value, "sintel") == 0) {
                options.pad_mode = CSFLOW_PAD_MODE_SINTEL;
            } else if (strcmp(value, "kitti") == 0) {
                options.pad_mode = CSFLOW_PAD_MODE_KITTI;
            } else {
                return usage();
            }
        } else if (strcmp(name, "--max-isa") == 0) {
            if (strcmp(value, "scalar") == 0) {
                options.max_isa = CSFLOW_ISA_SCALAR;
            } else if (strcmp(value, "avx2") == 0) {
                options.max_isa = CSFLOW_ISA_AVX2;
            } else if (strcmp(value, "avx512") == 0) {
                options.max_isa = CSFLOW_ISA_AVX512;
            } else if (strcmp(value, "vnni") == 0) {
                options.max_isa = CSFLOW_ISA_VNNI;
            } else {
                return usage();
            }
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
        } else if (strcmp(name, "--model") == 0) {
            model_path = value;
        } else {
            return usage();
        }
    }

    int rc = 1;
    CsflowImageData *frames[2] = {NULL, NULL};
    CsflowModel *model = NULL;
    CsflowSession *session = NULL;
    float *flow = NULL;
    CsflowImage views[2];

    for (int i = 0; i < 2; i++) {
        st = csflow_image_data_load(frame_paths[i], CSFLOW_PIXEL_FORMAT_RGB8, &frames[i]);
        if (st != CSFLOW_STATUS_OK) {
            rc = fail("csflow_image_data_load", st);
            goto done;
        }
        csflow_image_data_view(frames[i], &views[i]);
    }
    st = model_path ? csflow_model_load_file(model_path, &model) : csflow_model_load_bundled(&model);
    if (st != CSFLOW_STATUS_OK) {
        rc = fail("loading the model", st);
        goto done;
    }

    /* Plan the session for exactly this frame size, like the CLI. */
    const uint32_t width = views[0].width, height = views[0].height;
    options.max_width = width;
    options.max_height = height;
    st = csflow_session_create(model, &options, &session);
    if (st != CSFLOW_STATUS_OK) {
        rc = fail("csflow_session_create", st);
        goto done;
    }

    const size_t stride = (size_t)width * 2 * sizeof(float);
    flow = malloc(stride * height);
    if (flow == NULL) {
        fprintf(stderr, "csflow_flow_c: out of memory\n");
        goto done;
    }
    st = csflow_session_run(session, &views[0], &views[1], flow, stride);
    if (st != CSFLOW_STATUS_OK) {
        rc = fail("csflow_session_run", st);
        goto done;
    }
    if (write_flo(output, flow, width, height, stride)) {
        printf("csflow %s: %ux%u flow written to %s\n", csflow_version(), (unsigned)width,
               (unsigned)height, output);
        rc = 0;
    }

done:
    free(flow);
    csflow_session_free(session);
    csflow_model_free(model);
    csflow_image_data_free(frames[0]);
    csflow_image_data_free(frames[1]);
    return rc;
}
