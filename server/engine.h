/* The raytree engine: builds the 5D ray tree of ../shared/SPEC.md (sections
 * 1-9) from a batch of rays. Two builders share this API and must agree bit
 * for bit: the OpenCL device path (rt_engine_*) and the plain C reference
 * (rt_reference_build). Nothing here knows about sockets. */
#ifndef RT_ENGINE_H
#define RT_ENGINE_H

#include <stddef.h>
#include <stdint.h>

#include "rt_error.h"

#define RT_ROOTS 6      /* faces -X, +X, -Y, +Y, -Z, +Z */
#define RT_DIMS 5       /* ox, oy, oz, u, v */
#define RT_MAX_DEPTH 11 /* 3 + 5 * 11 = 58 key bits */
#define RT_MAX_LEAF_SIZE (1u << 31)
#define RT_ENGINE_MAX_RAYS 0x7fffffffu /* indices stay below 2^31 */

typedef enum { RT_UV_TIGHT = 0, RT_UV_FULL = 1 } rt_uv_bounds_t;
typedef enum { RT_INVALID_REJECT = 0, RT_INVALID_SEPARATE = 1 } rt_invalid_t;

/* Bits of rt_options_t.want. The permutation always comes back. */
#define RT_WANT_NODES 1u
#define RT_WANT_LEAVES 2u
#define RT_WANT_NODE_BOUNDS 4u

typedef struct {
  uint32_t leaf_size;       /* 1 .. 2^31; split nodes with more rays */
  uint32_t max_depth;       /* 0 .. 11 */
  rt_uv_bounds_t uv_bounds; /* tight: the batch's own u, v range */
  rt_invalid_t invalid;     /* reject the batch, or list invalid rays */
  unsigned want;            /* RT_WANT_* bits */
} rt_options_t;

/* A batch borrowed from the caller; the engine never frees it. */
typedef struct {
  const float *origins;    /* n x 3 floats: ox, oy, oz per ray */
  const float *directions; /* n x 3 floats: dx, dy, dz per ray */
  size_t n;                /* number of rays */
} rt_batch_t;

/* Phases of a build, in seconds of wall time. */
#define RT_PHASE_MAP(XX)                                                       \
  XX(classify)                                                                 \
  XX(bounds)                                                                   \
  XX(keys)                                                                     \
  XX(sort)                                                                     \
  XX(tree)                                                                     \
  XX(node_bounds)                                                              \
  XX(output)                                                                   \
  XX(total)

typedef struct {
#define XX(name) double name;
  RT_PHASE_MAP(XX)
#undef XX
} rt_timings_t;

/* The result of a build (SPEC section 8). Every array is malloc'ed by the
 * builder and owned by the tree: release all of them with rt_tree_free.
 * Arrays not asked for are NULL with their counts 0. */
typedef struct {
  uint32_t n_rays;       /* rays in the batch, valid or not */
  uint32_t n_valid;      /* length of perm */
  uint32_t *perm;        /* valid ray indices sorted by (key, index) */
  uint32_t n_nodes;      /* nodes, breadth-first; 0 unless nodes were wanted */
  uint32_t *first;       /* offset of the node's first ray in perm */
  uint32_t *count;       /* rays in the node */
  uint32_t *child_first; /* index of the first child, 0 for a leaf */
  uint8_t *child_count;  /* 0 .. 32 */
  uint8_t *level;        /* 0 .. max_depth */
  uint64_t *cell;        /* (face << 5 * level) | digit_1 .. digit_level */
  uint32_t n_leaves;     /* leaves with rays, ascending first */
  uint32_t *leaves;
  float root_bounds[RT_ROOTS][2][RT_DIMS]; /* [face][lo, hi][dim] */
  float *node_bounds;   /* n_nodes x 2 x 5 when asked for, else NULL */
  uint32_t n_invalid;   /* under invalid = separate */
  uint32_t *invalid;    /* ascending indices of invalid rays */
  uint32_t depth;       /* deepest level holding a node */
  rt_timings_t timings; /* per-phase wall time of this build */
} rt_tree_t;

/* The defaults of SPEC section 1. */
void rt_options_default(rt_options_t *opt);

/* RT_EOK if every option is in range, else RT_EINVALID_ARGUMENT with a
 * message naming the option, its range and the value given. */
rt_code_t rt_options_check(const rt_options_t *opt, rt_error_t *err);

/* Frees every array of t and zeroes it; t itself belongs to the caller. */
void rt_tree_free(rt_tree_t *t);

/* The plain C reference builder: single-threaded, written for clarity. It
 * fills *out (which the caller frees with rt_tree_free) and returns RT_EOK,
 * or returns an error code with err filled and *out left empty. */
rt_code_t rt_reference_build(const rt_batch_t *batch, const rt_options_t *opt,
                             rt_tree_t *out, rt_error_t *err);

/* The OpenCL engine: one device, its compiled program and resident buffers,
 * reused across builds. Not thread-safe: one build at a time per engine. */
typedef struct rt_engine rt_engine_t;

typedef struct {
  const char *device;     /* "" or NULL: first GPU, else first device;
                             "cpu", "gpu", or "P:D" (platform, device index) */
  const char *kernel_dir; /* NULL: $RAYTREE_KERNELS if set, else the kernels
                             built into the library; or a folder of .cl
                             files, for kernel work without relinking */
  int verbose;            /* print device and build details to stderr */
} rt_engine_config_t;

/* Opens the device, checks it has what the kernels need (cl_khr_fp64),
 * compiles the program once (PoCL caches it in $POCL_CACHE_DIR) and returns
 * the engine, or NULL with err saying why. Free with rt_engine_close. */
rt_engine_t *rt_engine_open(const rt_engine_config_t *cfg, rt_error_t *err);

/* Releases the device, program and buffers. NULL is allowed. */
void rt_engine_close(rt_engine_t *e);

/* A description of the device ("pthread-skylake-avx512 (CPU, PoCL)"),
 * owned by the engine. */
const char *rt_engine_device_name(const rt_engine_t *e);

/* 1 if the engine's device is a GPU, 0 otherwise. */
int rt_engine_device_is_gpu(const rt_engine_t *e);

/* Builds the tree of batch on the device; same contract and ownership as
 * rt_reference_build. A failed device call gives RT_EDEVICE_ERROR and leaves
 * the engine usable for the next build. */
rt_code_t rt_engine_build(rt_engine_t *e, const rt_batch_t *batch,
                          const rt_options_t *opt, rt_tree_t *out,
                          rt_error_t *err);

/* Sorts (keys[i], vals[i]) pairs stably by bits [lo_bit, hi_bit) of the key
 * with the device radix sort, in place. For tests of the sort itself. */
rt_code_t rt_engine_sort_pairs(rt_engine_t *e, uint64_t *keys, uint32_t *vals,
                               size_t n, unsigned lo_bit, unsigned hi_bit,
                               rt_error_t *err);

#endif
