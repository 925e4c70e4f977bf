/* Writing Middlebury .flo files, shared by the C examples. */
#ifndef CSFLOW_EXAMPLE_FLO_H
#define CSFLOW_EXAMPLE_FLO_H

#include <stdint.h>
#include <stdio.h>
#include <string.h>

static inline int put_u32(FILE *f, uint32_t v) {
    unsigned char b[4] = {(unsigned char)v, (unsigned char)(v >> 8), (unsigned char)(v >> 16),
                          (unsigned char)(v >> 24)};
    return fwrite(b, 1, 4, f) == 4;
}

static inline int put_f32(FILE *f, float x) {
    uint32_t v;
    memcpy(&v, &x, sizeof v);
    return put_u32(f, v);
}

/* Middlebury .flo: "PIEH" magic (202021.25f), width, height, then rows of (u, v), little-endian. */
static inline int write_flo(const char *path, const float *flow, uint32_t width, uint32_t height,
                     size_t stride_bytes) {
    FILE *f = fopen(path, "wb");
    int ok = f != NULL;
    ok = ok && put_f32(f, 202021.25f) && put_u32(f, width) && put_u32(f, height);
    for (uint32_t y = 0; ok && y < height; y++) {
        const float *row = (const float *)((const unsigned char *)flow + y * stride_bytes);
        for (uint32_t i = 0; ok && i < 2 * width; i++) {
            ok = put_f32(f, row[i]);
        }
    }
    if (f != NULL && fclose(f) != 0) {
        ok = 0;
    }
    if (!ok) {
        fprintf(stderr, "cannot write %s\n", path);
    }
    return ok;
}

#endif
