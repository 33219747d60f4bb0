/*
 * gaze_detr.h: the C interface of the Gaze-DETR inference engine
 * (libgaze_detr.a / libgaze_detr.so; link the static library with
 * -lpthread -ldl -lm).
 *
 * Contract
 * - Every function that can fail returns a gd_status (GD_OK = 0). Outputs are
 *   written only on success, except that handle outputs are set to NULL on
 *   failure and gd_priority_map reports its grid with GD_ERR_BUFFER_TOO_SMALL.
 *   Every pointer is checked for NULL, every handle for its type tag, every
 *   size and enumerated value for its range before anything is used.
 * - gd_last_error() describes the last failed call of the calling thread
 *   (per thread, fixed buffer of GD_ERROR_CAPACITY bytes, no allocation);
 *   successful calls leave it unchanged.
 * - No Rust panic crosses this interface: a bug becomes GD_ERR_INTERNAL.
 * - Weights: the bytes given to gd_model_open must stay valid and unchanged
 *   until gd_model_free (a later version reads them in place).
 * - Workspace: gd_workspace_init places the workspace, handle included, in the
 *   caller's memory (any alignment, gd_workspace_bytes long) and allocates
 *   nothing; that memory belongs to the workspace until gd_workspace_release.
 *   Inference (gd_infer) allocates nothing.
 * - Threads: a workspace is used by one thread at a time; a model and a pool
 *   may be shared.
 * - Results of gd_infer are read from the workspace and stay valid until the
 *   next gd_infer on it or its release.
 */


#ifndef GAZE_DETR_H
#define GAZE_DETR_H

/* Generated from engine-capi/src by cbindgen (engine-capi/tests/header.rs checks it); do not edit by hand. */

#include <stddef.h>
#include <stdint.h>

/**
 * Bytes of the last-error buffer, its terminating NUL included: longer
 * messages are truncated.
 */
#define GD_ERROR_CAPACITY 512

/**
 * `gd_frame.format`: 8-bit gray, one byte per pixel.
 */
#define GD_PIXELS_GRAY8 0

/**
 * `gd_frame.format`: 8-bit RGB, 3 bytes per pixel, interleaved.
 */
#define GD_PIXELS_RGB8 1

/**
 * `gd_frame.format`: 16-bit gray (raw thermal counts), one native-endian
 * `uint16_t` per pixel, 2-byte aligned.
 */
#define GD_PIXELS_GRAY16 2

/**
 * `gd_infer_options.kernels`: the fastest kernels the CPU features allow.
 */
#define GD_KERNELS_AUTO 0

/**
 * Portable kernels (no explicit SIMD).
 */
#define GD_KERNELS_PORTABLE 1

/**
 * The AVX2 + FMA kernels even where AVX-512F is available.
 */
#define GD_KERNELS_AVX2 2

/**
 * The naive reference loops (slow; the test oracle).
 */
#define GD_KERNELS_REFERENCE 3

/**
 * `gd_infer_options.cpu`: detect the features of the CPU this runs on
 * (CPUID), the default.
 */
#define GD_CPU_HOST 0

/**
 * `gd_infer_options.cpu`: the features are the ones OR-ed with this flag
 * (just `GD_CPU_STATED`: none, the portable path), for firmware that knows
 * its part. Stating a feature the CPU lacks is undefined behaviour (an
 * illegal instruction).
 */
#define GD_CPU_STATED 256

/**
 * With `GD_CPU_STATED`: the CPU has AVX2, FMA and F16C (x86-64).
 */
#define GD_CPU_AVX2_FMA_F16C 1

/**
 * With `GD_CPU_STATED | GD_CPU_AVX2_FMA_F16C`: the CPU also has AVX-512F.
 */
#define GD_CPU_AVX512F 2

/**
 * Version of this C interface: raised on every incompatible change of
 * the header (compare `gd_abi_version()` with it at run time).
 */
#define GD_ABI_VERSION 1

/**
 * Most threads one workspace serves (the core's per-thread scratch slots).
 */
#define GD_MAX_THREADS 256

/**
 * What a call did. `GD_OK` is 0; everything else is an error, described
 * in words by `gd_last_error` on the calling thread.
 */
typedef enum gd_status {
  /**
   * Success.
   */
  GD_OK = 0,
  /**
   * A pointer that must not be NULL was NULL.
   */
  GD_ERR_NULL_POINTER = 1,
  /**
   * A value is out of its range (an enumerated value, a thread count, a
   * threshold, a length beyond what the address space can hold).
   */
  GD_ERR_INVALID_ARGUMENT = 2,
  /**
   * A handle is not a live object of the expected type (NULL-checked
   * already; e.g. a workspace after `gd_workspace_release`).
   */
  GD_ERR_BAD_HANDLE = 3,
  /**
   * The weight file was rejected (malformed, wrong version, a tensor
   * missing or of the wrong shape, ...).
   */
  GD_ERR_MODEL = 4,
  /**
   * A caller buffer is smaller than needed (`gd_workspace_bytes`, the
   * priority-map grid).
   */
  GD_ERR_BUFFER_TOO_SMALL = 5,
  /**
   * 16-bit pixels not on a 2-byte boundary.
   */
  GD_ERR_ALIGNMENT = 6,
  /**
   * The frame was rejected: empty, too large, or its byte count does not
   * match width, height and format.
   */
  GD_ERR_FRAME = 7,
  /**
   * The workspace was initialised for another model.
   */
  GD_ERR_WORKSPACE_MISMATCH = 8,
  /**
   * An index is not below the count (`gd_detection_get`).
   */
  GD_ERR_INDEX = 9,
  /**
   * Nothing to read: no successful `gd_infer` on this workspace yet, or
   * the model has no such output (no priority head, no PAQI).
   */
  GD_ERR_NO_RESULT = 10,
  /**
   * A bug inside the engine (an internal inconsistency or a caught
   * panic); the workspace holds no result afterwards.
   */
  GD_ERR_INTERNAL = 11,
  /**
   * The allocator could not give the memory a plain weight file's
   * decoded weights need (`gd_model_open`).
   */
  GD_ERR_OUT_OF_MEMORY = 12,
} gd_status;

/**
 * A loaded model (opaque). Read-only once open: one model may serve
 * several workspaces and threads at once.
 */
typedef struct gd_model gd_model;

/**
 * A thread pool (opaque). May be shared by threads: concurrent inferences
 * on one pool take turns.
 */
typedef struct gd_pool gd_pool;

/**
 * A workspace (opaque), living at the start of the caller's memory.
 */
typedef struct gd_workspace gd_workspace;

/**
 * Per-call options; `gd_infer_options_default` fills the defaults, and a
 * NULL options pointer means them.
 */
typedef struct gd_infer_options {
  /**
   * Keep detections with score >= this, within 0..1 (default 0: all
   * `max_detections`).
   */
  float score_threshold;
  /**
   * One of `GD_KERNELS_*` (default `GD_KERNELS_AUTO`).
   */
  uint32_t kernels;
  /**
   * `GD_CPU_HOST` (default), or `GD_CPU_STATED` OR-ed with the features.
   */
  uint32_t cpu;
  /**
   * Threads for this frame (NULL, the default: the calling thread only).
   * At most the workspace's thread count work at once.
   */
  const struct gd_pool *pool;
} gd_infer_options;

/**
 * One frame, row-major, no row padding.
 */
typedef struct gd_frame {
  /**
   * The pixels: `width * height` of `format`.
   */
  const void *pixels;
  /**
   * Bytes at `pixels`: exactly `width * height * bytes per pixel`.
   */
  size_t len;
  uint32_t width;
  uint32_t height;
  /**
   * One of `GD_PIXELS_*`.
   */
  uint32_t format;
} gd_frame;

/**
 * Choices made at load (`NULL` options: the defaults).
 */
typedef struct gd_load_options {
  /**
   * Nonzero (default): Winograd filters for the 3x3 convolutions of f32
   * files, faster and larger; 0: direct convolutions only, for a board
   * short of memory.
   */
  uint32_t winograd;
} gd_load_options;

/**
 * What a C caller needs to know of a model to size its arrays.
 */
typedef struct gd_model_info {
  /**
   * The network's input size (frames of any size are resized to it).
   */
  uint32_t input_width;
  uint32_t input_height;
  /**
   * Most detections one frame can give (`num_select`).
   */
  uint32_t max_detections;
  uint32_t num_classes;
  /**
   * The priority map's grid (0 x 0 without the priority head).
   */
  uint32_t priority_width;
  uint32_t priority_height;
  /**
   * PAQI peaks per frame (0 without PAQI).
   */
  uint32_t max_peaks;
  /**
   * The paper's modules present: 1 or 0.
   */
  uint32_t has_priority_head;
  uint32_t has_rpfm;
  uint32_t has_paqi;
} gd_model_info;

/**
 * One detection in pixels of the frame given to `gd_infer`.
 */
typedef struct gd_detection {
  /**
   * Sigmoid score, 0..1.
   */
  float score;
  /**
   * Class index.
   */
  uint32_t label;
  /**
   * The decoder query it came from.
   */
  uint32_t query;
  /**
   * x0, y0, x1, y1.
   */
  float bbox[4];
} gd_detection;

/**
 * One PAQI peak of the priority map.
 */
typedef struct gd_peak {
  /**
   * Grid row and column.
   */
  uint32_t row;
  uint32_t col;
  /**
   * Normalized centre x = (col + 0.5) / grid width, y likewise.
   */
  float x;
  float y;
  /**
   * The priority at the peak.
   */
  float value;
} gd_peak;

/**
 * The PAQI gate's statistics and decision.
 */
typedef struct gd_gate {
  float max;
  float entropy;
  /**
   * top1 / top2 of the peaks (infinity with fewer than 2).
   */
  float ratio;
  /**
   * 1: the anchor queries were injected; 0: rejected.
   */
  uint32_t accepted;
} gd_gate;

#ifdef __cplusplus
extern "C" {
#endif // __cplusplus

/**
 * The last error of the calling thread as NUL-terminated UTF-8 text ("" if
 * none yet). The pointer stays valid for the life of the thread; the text
 * changes when a later call on this thread fails (copy it to keep it).
 */
const char *gd_last_error(void);

/**
 * The name of a status code ("GD_OK", "GD_ERR_MODEL", ...), or "unknown
 * status" for a value that is none: a static NUL-terminated string.
 */
const char *gd_status_str(int32_t status);

/**
 * Fill `*opts` with the defaults (threshold 0, automatic kernels, the host
 * CPU's features, no pool).
 *
 * # Safety
 * `opts` is NULL or writable.
 */
enum gd_status gd_infer_options_default(struct gd_infer_options *opts);

/**
 * Run one frame of `model` in `ws`; the results are read from `ws`
 * afterwards (`gd_detection_*`, `gd_priority_map`, `gd_peaks_copy`,
 * `gd_gate_stats`) and stay valid until the next `gd_infer` on `ws` or its
 * release. On failure `ws` holds no result. Allocates nothing.
 *
 * `opts` may be NULL (the defaults). The pixels are read during the call
 * only.
 *
 * # Safety
 * `model` is a live model, `ws` a live workspace used by no other thread,
 * `frame` a valid `gd_frame` whose pixels are readable, `opts` NULL or a
 * valid `gd_infer_options` whose pool is NULL or live.
 */
enum gd_status gd_infer(const struct gd_model *model,
                        struct gd_workspace *ws,
                        const struct gd_frame *frame,
                        const struct gd_infer_options *opts);

/**
 * Open a model from a converted weight file (`gaze-detr-convert`) of `len`
 * bytes at `bytes`; `*out` receives the model, or NULL on failure
 * (`GD_ERR_MODEL` with the reason in `gd_last_error`; `GD_ERR_OUT_OF_MEMORY`
 * when a plain file's weights do not fit in the heap).
 *
 * Lifetime: the `len` bytes at `bytes` must stay valid and unchanged until
 * `gd_model_free` (a flash region, a mapped file, a buffer the caller
 * keeps). A prepacked file (`gaze-detr-convert convert --layout packed`)
 * is read in place: the model borrows every weight from these bytes and
 * allocates only its small tables (well under 1 MiB for the paper model);
 * its bytes must then start on a 64-byte boundary (e.g. a static array
 * declared `_Alignas(64)`, a mapped file), or the open fails with
 * `GD_ERR_ALIGNMENT` naming the misaligned tensor (never a silent copy). A
 * plain file (any alignment) is decoded into allocated memory.
 *
 * `opts` may be NULL.
 *
 * # Safety
 * `bytes` points to `len` readable bytes; `opts` is NULL or a valid
 * `gd_load_options`; `out` is NULL or writable.
 */
enum gd_status gd_model_open(const uint8_t *bytes,
                             size_t len,
                             const struct gd_load_options *opts,
                             struct gd_model **out);

/**
 * Free a model opened by `gd_model_open` (NULL: nothing). Its workspaces
 * must not be used with it afterwards; after this returns, the weight bytes
 * may be freed.
 *
 * # Safety
 * `model` is NULL or a model from `gd_model_open` not yet freed, in use by
 * no other thread.
 */
enum gd_status gd_model_free(struct gd_model *model);

/**
 * Fill `*info` with the model's sizes and modules.
 *
 * # Safety
 * `model` is a live model; `info` is NULL or writable.
 */
enum gd_status gd_model_query(const struct gd_model *model, struct gd_model_info *info);

/**
 * Start a pool of `threads` threads in all (1..=GD_MAX_THREADS; the
 * calling thread is one of them, so `threads - 1` are started; fewer if the
 * system refuses some, see `gd_pool_threads`). Allocates. `*out` is NULL
 * on failure.
 *
 * # Safety
 * `out` is NULL or writable.
 */
enum gd_status gd_pool_new(size_t threads, struct gd_pool **out);

/**
 * `*threads` = the threads the pool has (the caller's included).
 *
 * # Safety
 * `pool` is a live pool; `threads` is NULL or writable.
 */
enum gd_status gd_pool_threads(const struct gd_pool *pool, size_t *threads);

/**
 * Stop the pool's threads and free it (NULL: nothing). No inference may be
 * using it.
 *
 * # Safety
 * `pool` is NULL or a pool from `gd_pool_new` not yet freed.
 */
enum gd_status gd_pool_free(struct gd_pool *pool);

/**
 * `*count` = the detections of the last frame (best first).
 *
 * # Safety
 * `ws` is a live workspace; `count` is NULL or writable.
 */
enum gd_status gd_detection_count(const struct gd_workspace *ws, size_t *count);

/**
 * `*det` = detection `index` of the last frame (0: the best).
 *
 * # Safety
 * `ws` is a live workspace; `det` is NULL or writable.
 */
enum gd_status gd_detection_get(const struct gd_workspace *ws,
                                size_t index,
                                struct gd_detection *det);

/**
 * Copy the best `min(count, capacity)` detections of the last frame to
 * `out` (NULL allowed when `capacity` is 0); `*count` = all of them.
 *
 * # Safety
 * `ws` is a live workspace; `out` points to `capacity` writable
 * `gd_detection`s; `count` is NULL or writable.
 */
enum gd_status gd_detections_copy(const struct gd_workspace *ws,
                                  struct gd_detection *out,
                                  size_t capacity,
                                  size_t *count);

/**
 * Copy the priority map of the last frame (row-major, `height * width`
 * floats in 0..1) to `out`, which holds `capacity` floats; `*width` and
 * `*height` = its grid. With `capacity` 0 (`out` may be NULL) only the grid
 * is reported; a smaller nonzero `capacity` is `GD_ERR_BUFFER_TOO_SMALL`
 * (grid reported, nothing copied). `GD_ERR_NO_RESULT` without the
 * priority head.
 *
 * # Safety
 * `ws` is a live workspace; `out` points to `capacity` writable floats;
 * `width`, `height` are NULL or writable.
 */
enum gd_status gd_priority_map(const struct gd_workspace *ws,
                               float *out,
                               size_t capacity,
                               uint32_t *width,
                               uint32_t *height);

/**
 * Copy the first `min(count, capacity)` PAQI peaks of the last frame (in
 * selection order) to `out` (NULL allowed when `capacity` is 0); `*count`
 * = all of them (0 without PAQI).
 *
 * # Safety
 * `ws` is a live workspace; `out` points to `capacity` writable
 * `gd_peak`s; `count` is NULL or writable.
 */
enum gd_status gd_peaks_copy(const struct gd_workspace *ws,
                             struct gd_peak *out,
                             size_t capacity,
                             size_t *count);

/**
 * `*gate` = the PAQI gate of the last frame; `GD_ERR_NO_RESULT` without
 * PAQI.
 *
 * # Safety
 * `ws` is a live workspace; `gate` is NULL or writable.
 */
enum gd_status gd_gate_stats(const struct gd_workspace *ws, struct gd_gate *gate);

/**
 * The library version ("0.1.0"), static NUL-terminated.
 */
const char *gd_version(void);

/**
 * `GD_ABI_VERSION` of the library linked in.
 */
uint32_t gd_abi_version(void);

/**
 * The version of the inference contract the engine implements
 * ("gaze-detr-inference/1"), static NUL-terminated.
 */
const char *gd_spec_version(void);

/**
 * `*bytes` = the bytes of memory `gd_workspace_init` needs for `model`
 * and up to `threads` threads working on one frame (1..=GD_MAX_THREADS),
 * at any alignment; known before anything is allocated.
 *
 * # Safety
 * `model` is a live model; `bytes` is NULL or writable.
 */
enum gd_status gd_workspace_bytes(const struct gd_model *model, size_t threads, size_t *bytes);

/**
 * Initialise a workspace for `model` and `threads` threads in the `len`
 * bytes at `mem` (any alignment, at least `gd_workspace_bytes`); `*out`
 * receives the workspace, a pointer into `mem`, or NULL on failure.
 * Allocates nothing.
 *
 * Lifetime: the memory belongs to the workspace from here until
 * `gd_workspace_release`: the caller must not read, write or free it in
 * between, and must keep it valid. The model must outlive the workspace's
 * use (a workspace fits the model it was made for; `gd_infer` with
 * another model fails with `GD_ERR_WORKSPACE_MISMATCH`).
 *
 * # Safety
 * `model` is a live model; `mem` points to `len` writable bytes owned by
 * nothing else until `gd_workspace_release`; `out` is NULL or writable.
 */
enum gd_status gd_workspace_init(const struct gd_model *model,
                                 size_t threads,
                                 uint8_t *mem,
                                 size_t len,
                                 struct gd_workspace **out);

/**
 * End a workspace (NULL: nothing): its memory is the caller's again, to
 * free or reuse. Allocates and frees nothing (forgetting it leaks nothing
 * either, but the handle must not be used after the memory is reused).
 *
 * # Safety
 * `ws` is NULL or a workspace from `gd_workspace_init` whose memory is
 * still valid, in use by no other thread.
 */
enum gd_status gd_workspace_release(struct gd_workspace *ws);

#ifdef __cplusplus
}  // extern "C"
#endif  // __cplusplus

#endif  /* GAZE_DETR_H */
