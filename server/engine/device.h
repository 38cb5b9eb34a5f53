/* The OpenCL side of the engine: one device, its queue, the program built
 * once from the kernel .cl files, and buffers that live across builds and only
 * grow. Every cl_int is turned into an rt_error_t here, with the CL error's
 * name and the call that failed. */
#ifndef RT_DEVICE_H
#define RT_DEVICE_H

#define CL_TARGET_OPENCL_VERSION 120
#include <CL/cl.h>

#include "server/engine/engine.h"

/* The kernels of the program, by name. */
/* clang-format off */
#define RT_KERNEL_MAP(XX)                                                      \
  XX(rt_classify)                                                              \
  XX(rt_reduce_bounds)                                                         \
  XX(rt_keys)                                                                  \
  XX(rt_sort_histogram)                                                        \
  XX(rt_sort_scan)                                                             \
  XX(rt_sort_scatter)                                                          \
  XX(rt_sort_copy)                                                             \
  XX(rt_key_spread)                                                            \
  XX(rt_sort_local)                                                            \
  XX(rt_index_keys)                                                            \
  XX(rt_index_sort)                                                            \
  XX(rt_subtree)                                                               \
  XX(rt_tree_children)                                                         \
  XX(rt_leaf_bounds)                                                           \
  XX(rt_combine_bounds)                                                        \
  XX(rt_widen_bounds)
/* clang-format on */

/* The resident buffers, by name. */
/* clang-format off */
#define RT_BUFFER_MAP(XX)                                                      \
  XX(origins)    /* n x 3 floats in */                                         \
  XX(directions) /* n x 3 floats in */                                         \
  XX(pts)        /* 5 x n floats: the 5D points, structure of arrays */        \
  XX(face)       /* n bytes */                                                 \
  XX(records)    /* n x 8 floats: the points as records, for node bounds */    \
  XX(partial)    /* RT_PARTIAL_FLOATS per work-item of classify */             \
  XX(counters)   /* a counter block (layout.h) per work-item of classify */    \
  XX(bounds)     /* RT_BOUNDS_FLOATS: root bounds [face][lo, hi][dim] */       \
  XX(totals)     /* the reduced counter block */                               \
  XX(done)       /* classify's work-items that have finished */                \
  XX(offsets)    /* RT_GROUPS per work-item of keys: where its pairs go */     \
  XX(keys)       /* n keys, the sorted ones */                                 \
  XX(vals)       /* n ray indices, sorted with keys */                         \
  XX(keys_alt)   /* ping-pong partners of keys and vals */                     \
  XX(vals_alt)                                                                 \
  XX(block_begin) /* radix sort blocks */                                      \
  XX(block_end)                                                                \
  XX(hist)      /* per block digit counts, then offsets */                     \
  XX(spread)    /* per block OR and AND of its keys */                         \
  XX(seg_begin) /* radix sort segments, or parents of a tree level */          \
  XX(seg_count)                                                                \
  XX(seg_block_first)                                                          \
  XX(seg_block_count)                                                          \
  XX(slot_first) /* 32 child slots per parent */                               \
  XX(slot_count)                                                               \
  XX(tree_rec)       /* subtree records (layout.h, RT_REC_*) */               \
  XX(tree_rec_begin) /* each segment's first record */                        \
  XX(tree_rec_cap)   /* and how many it may write */                          \
  XX(tree_rec_used)  /* and how many it wrote */                              \
  XX(node_first) /* node arrays, for node bounds */                            \
  XX(node_count)                                                               \
  XX(node_child_first)                                                         \
  XX(node_child_count)                                                         \
  XX(leaf_ids)                                                                 \
  XX(box) /* n_nodes x 2 x 5 floats of node bounds */
/* clang-format on */

typedef enum {
#define XX(name) RT_BUF_##name,
  RT_BUFFER_MAP(XX)
#undef XX
      RT_BUF_COUNT
} rt_buffer_id_t;

typedef enum {
#define XX(name) RT_K_##name,
  RT_KERNEL_MAP(XX)
#undef XX
      RT_K_COUNT
} rt_kernel_id_t;

typedef struct {
  cl_platform_id platform;
  cl_device_id device;
  cl_context context;
  cl_command_queue queue;
  cl_program program;
  cl_kernel kernel[RT_K_COUNT];     /* created once at open */
  cl_uint n_args[RT_K_COUNT];       /* CL_KERNEL_NUM_ARGS of each */
  cl_mem buf[RT_BUF_COUNT];         /* NULL until first needed */
  size_t buf_size[RT_BUF_COUNT];    /* bytes allocated for each */
  void *host_mem[RT_BUF_COUNT];     /* CPU: the memory behind buf, ours */
  size_t host_mapped[RT_BUF_COUNT]; /* CPU: bytes mmap'd at host_mem (a
                                       huge-page buffer), 0: malloc'd */
  char name[256];                   /* "NAME (CPU, PLATFORM)" */
  int is_gpu;                       /* CL_DEVICE_TYPE_GPU */
  cl_uint compute_units;            /* CL_DEVICE_MAX_COMPUTE_UNITS */
  cl_ulong max_alloc;               /* CL_DEVICE_MAX_MEM_ALLOC_SIZE */
  cl_ulong global_mem;              /* CL_DEVICE_GLOBAL_MEM_SIZE */
  size_t local_size;                /* fixed work-group size of every launch */
  unsigned counted_bits;            /* the widest digit rt_keys may count for
                                       the first sort (RT_COUNTED_BITS, set at
                                       build): RT_FLAT_BITS_MAX on a CPU, 0
                                       elsewhere, whose private arrays would
                                       cost every work-item */
  unsigned stream_stores;           /* RT_STREAM_STORES: the global scatter
                                       writes whole lines non-temporally, from
                                       lines gathered in local memory (a CPU:
                                       a GPU writes whole lines itself) */
} rt_device_t;

/* The name of a CL error code ("CL_OUT_OF_RESOURCES"); a static string. */
const char *rt_cl_error_name(cl_int status);

/* The name of kernel k in the program ("rt_keys"); a static string. */
const char *rt_kernel_name(rt_kernel_id_t k);

/* Opens the device cfg->device names, builds the program and its kernels.
 * Returns RT_EOK or an error (RT_ENO_DEVICE, RT_EIO, RT_EDEVICE_ERROR with
 * the build log) with *dev released. */
rt_code_t rt_device_open(rt_device_t *dev, const rt_engine_config_t *cfg,
                         rt_error_t *err);

/* Releases everything rt_device_open and rt_device_reserve made. */
void rt_device_close(rt_device_t *dev);

/* Makes buffer `id` at least `bytes` long (contents are lost when it
 * grows), its memory committed: on a CPU device the engine allocates and
 * touches it itself and wraps it (CL_MEM_USE_HOST_PTR), because PoCL
 * allocates lazily and aborts at the first launch when that fails. Returns
 * RT_EOK; RT_EDEVICE_ERROR when the device cannot hold it (over
 * CL_DEVICE_MAX_MEM_ALLOC_SIZE, or $RAYTREE_MAX_ALLOC) or clCreateBuffer
 * fails; RT_EOUT_OF_MEMORY when the host memory cannot be had. */
rt_code_t rt_device_reserve(rt_device_t *dev, rt_buffer_id_t id, size_t bytes,
                            rt_error_t *err);

/* Releases buffer id and the memory behind it; waits for the queue first
 * when that memory is the engine's, since a queued kernel may still use
 * it. */
void rt_device_release(rt_device_t *dev, rt_buffer_id_t id);

/* Fills err with the failed call and the CL error's name and returns
 * RT_EDEVICE_ERROR. */
rt_code_t rt_cl_fail(rt_error_t *err, const char *call, cl_int status);

#endif
