/*
 * detect.c: run the Gaze-DETR engine from C on binary PGM frames and print
 * what it finds.
 *
 *   detect [--threshold T] [--threads N] MODEL.safetensors FRAME.pgm...
 *
 * Frames are binary PGM (P5): maxval <= 255 gives 8-bit gray, maxval > 255
 * 16-bit gray (big-endian in the file, as PGM defines; the values are the
 * raw counts whatever maxval says, as the CLI reads a 16-bit PNG).
 *
 * Output, one record per line (numbers with 9 significant digits, enough to
 * round-trip a float):
 *   frame PATH WIDTH HEIGHT gray8|gray16 DETECTIONS
 *   det SCORE LABEL X0 Y0 X1 Y1          (best first)
 *   gate ACCEPTED MAX ENTROPY RATIO      (models with PAQI)
 *   peak ROW COL X Y VALUE               (models with PAQI)
 *   prio GRID_W GRID_H MAX               (models with the priority head)
 *
 * Memory: the weight file is read into one malloc'd buffer that stays until
 * gd_model_free (the contract of gd_model_open); the workspace lives in one
 * malloc'd block of gd_workspace_bytes(); everything is freed at the end.
 *
 * Build (from the repository root, after `cargo build --release -p engine-capi`):
 *   cc -std=c99 -O2 -Wall -Wextra -I engine-capi/include examples/c/detect.c \
 *      target/release/libgaze_detr.a -lpthread -ldl -lm -o detect
 * or `make -C examples/c`.
 */
#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "gaze_detr.h"

/* Report a failed call with its status name and the engine's message. */
static int failed(const char *what, gd_status s) {
    fprintf(stderr, "detect: %s: %s: %s\n", what, gd_status_str((int32_t)s), gd_last_error());
    return 0;
}

#define CHECK(call)                       \
    do {                                  \
        gd_status s_ = (call);            \
        if (s_ != GD_OK) {                \
            failed(#call, s_);            \
            goto done;                    \
        }                                 \
    } while (0)

/* The whole file in a malloc'd buffer, or NULL. */
static unsigned char *read_file(const char *path, size_t *len) {
    FILE *f = fopen(path, "rb");
    unsigned char *buf = NULL;
    long n;
    if (!f) {
        fprintf(stderr, "detect: %s: %s\n", path, strerror(errno));
        return NULL;
    }
    if (fseek(f, 0, SEEK_END) != 0 || (n = ftell(f)) < 0 || fseek(f, 0, SEEK_SET) != 0) {
        fprintf(stderr, "detect: %s: cannot size the file\n", path);
        fclose(f);
        return NULL;
    }
    buf = malloc(n > 0 ? (size_t)n : 1);
    if (buf && fread(buf, 1, (size_t)n, f) != (size_t)n) {
        fprintf(stderr, "detect: %s: short read\n", path);
        free(buf);
        buf = NULL;
    }
    fclose(f);
    *len = (size_t)n;
    return buf;
}

/* One PGM header field: skips whitespace and # comments. */
static int pgm_number(const unsigned char *b, size_t len, size_t *at, unsigned long *out) {
    unsigned long v = 0;
    int digits = 0;
    while (*at < len) {
        if (b[*at] == '#') {
            while (*at < len && b[*at] != '\n') (*at)++;
        } else if (b[*at] == ' ' || b[*at] == '\t' || b[*at] == '\r' || b[*at] == '\n') {
            (*at)++;
        } else {
            break;
        }
    }
    while (*at < len && b[*at] >= '0' && b[*at] <= '9' && digits < 9) {
        v = v * 10 + (unsigned long)(b[*at] - '0');
        (*at)++;
        digits++;
    }
    *out = v;
    return digits > 0;
}

/* A binary PGM frame; pixels are malloc'd (uint8_t or uint16_t). */
typedef struct {
    uint32_t width, height, format;
    void *pixels;
    size_t len;
} pgm_frame;

static int read_pgm(const char *path, pgm_frame *fr) {
    size_t len = 0, at = 2, bytes;
    unsigned long w, h, maxval;
    unsigned char *b = read_file(path, &len);
    int ok = 0;
    if (!b) return 0;
    if (len < 2 || b[0] != 'P' || b[1] != '5' || !pgm_number(b, len, &at, &w) || !pgm_number(b, len, &at, &h) ||
        !pgm_number(b, len, &at, &maxval) || at >= len || w == 0 || h == 0 || maxval == 0 || maxval > 65535) {
        fprintf(stderr, "detect: %s: not a binary PGM (P5)\n", path);
        goto out;
    }
    at++; /* the single whitespace after maxval */
    fr->width = (uint32_t)w;
    fr->height = (uint32_t)h;
    fr->format = maxval > 255 ? GD_PIXELS_GRAY16 : GD_PIXELS_GRAY8;
    bytes = (size_t)w * (size_t)h * (maxval > 255 ? 2 : 1);
    if (len - at < bytes) {
        fprintf(stderr, "detect: %s: %lux%lu pixels need %zu bytes, the file has %zu\n", path, w, h, bytes, len - at);
        goto out;
    }
    fr->pixels = malloc(bytes);
    if (!fr->pixels) goto out;
    fr->len = bytes;
    if (fr->format == GD_PIXELS_GRAY8) {
        memcpy(fr->pixels, b + at, bytes);
    } else {
        /* PGM stores 16-bit samples most significant byte first. */
        uint16_t *p = fr->pixels;
        size_t i;
        for (i = 0; i < bytes / 2; i++) p[i] = (uint16_t)((b[at + 2 * i] << 8) | b[at + 2 * i + 1]);
    }
    ok = 1;
out:
    free(b);
    return ok;
}

int main(int argc, char **argv) {
    float threshold = 0.3f;
    size_t threads = 1, wbytes = 0, n = 0, i;
    int arg = 1, rc = 1, f;
    unsigned char *weights = NULL, *wmem = NULL;
    size_t wlen = 0;
    gd_model *model = NULL;
    gd_workspace *ws = NULL;
    gd_pool *pool = NULL;
    gd_model_info info;
    gd_infer_options opts;
    gd_detection *dets = NULL;
    gd_peak *peaks = NULL;
    float *prio = NULL;

    for (; arg < argc && strncmp(argv[arg], "--", 2) == 0; arg += 2) {
        if (arg + 1 >= argc) break;
        if (strcmp(argv[arg], "--threshold") == 0) {
            threshold = strtof(argv[arg + 1], NULL);
        } else if (strcmp(argv[arg], "--threads") == 0) {
            threads = (size_t)strtoul(argv[arg + 1], NULL, 10);
        } else {
            break;
        }
    }
    if (argc - arg < 2) {
        fprintf(stderr, "usage: detect [--threshold T] [--threads N] MODEL.safetensors FRAME.pgm...\n");
        return 2;
    }
    if (gd_abi_version() != GD_ABI_VERSION) {
        fprintf(stderr, "detect: built for C ABI %d, the library has %u\n", GD_ABI_VERSION, gd_abi_version());
        return 1;
    }
    printf("library %s, spec %s\n", gd_version(), gd_spec_version());

    /* The weights stay in this buffer until gd_model_free. */
    weights = read_file(argv[arg], &wlen);
    if (!weights) goto done;
    CHECK(gd_model_open(weights, wlen, NULL, &model));
    CHECK(gd_model_query(model, &info));

    /* The workspace, its handle included, in memory of our own. */
    CHECK(gd_workspace_bytes(model, threads, &wbytes));
    wmem = malloc(wbytes);
    if (!wmem) goto done;
    CHECK(gd_workspace_init(model, threads, wmem, wbytes, &ws));

    CHECK(gd_infer_options_default(&opts));
    opts.score_threshold = threshold;
    if (threads > 1) {
        CHECK(gd_pool_new(threads, &pool));
        opts.pool = pool;
    }

    dets = calloc(info.max_detections ? info.max_detections : 1, sizeof *dets);
    peaks = calloc(info.max_peaks ? info.max_peaks : 1, sizeof *peaks);
    prio = calloc((size_t)info.priority_width * info.priority_height + 1, sizeof *prio);
    if (!dets || !peaks || !prio) goto done;

    for (f = arg + 1; f < argc; f++) {
        pgm_frame fr = {0, 0, 0, NULL, 0};
        gd_frame frame;
        gd_status s;
        if (!read_pgm(argv[f], &fr)) goto done;
        frame.pixels = fr.pixels;
        frame.len = fr.len;
        frame.width = fr.width;
        frame.height = fr.height;
        frame.format = fr.format;
        s = gd_infer(model, ws, &frame, &opts);
        free(fr.pixels); /* the engine read the pixels during the call only */
        if (s != GD_OK) {
            failed(argv[f], s);
            goto done;
        }
        CHECK(gd_detections_copy(ws, dets, info.max_detections, &n));
        printf("frame %s %u %u %s %zu\n", argv[f], fr.width, fr.height, fr.format == GD_PIXELS_GRAY16 ? "gray16" : "gray8", n);
        for (i = 0; i < n; i++) {
            printf("det %.9g %u %.9g %.9g %.9g %.9g\n", dets[i].score, dets[i].label, dets[i].bbox[0], dets[i].bbox[1], dets[i].bbox[2],
                   dets[i].bbox[3]);
        }
        if (info.has_paqi) {
            gd_gate g;
            CHECK(gd_gate_stats(ws, &g));
            printf("gate %u %.9g %.9g %.9g\n", g.accepted, g.max, g.entropy, g.ratio);
            CHECK(gd_peaks_copy(ws, peaks, info.max_peaks, &n));
            for (i = 0; i < n; i++) printf("peak %u %u %.9g %.9g %.9g\n", peaks[i].row, peaks[i].col, peaks[i].x, peaks[i].y, peaks[i].value);
        }
        if (info.has_priority_head) {
            uint32_t gw = 0, gh = 0;
            size_t cells = (size_t)info.priority_width * info.priority_height;
            float mx = 0.0f;
            CHECK(gd_priority_map(ws, prio, cells, &gw, &gh));
            for (i = 0; i < cells; i++) mx = prio[i] > mx ? prio[i] : mx;
            printf("prio %u %u %.9g\n", gw, gh, mx);
        }
    }
    rc = 0;
done:
    free(dets);
    free(peaks);
    free(prio);
    if (gd_workspace_release(ws) != GD_OK) rc = 1;
    free(wmem); /* the workspace memory is ours again */
    if (gd_pool_free(pool) != GD_OK) rc = 1;
    if (gd_model_free(model) != GD_OK) rc = 1;
    free(weights); /* only now: the model may read it until freed */
    return rc;
}
