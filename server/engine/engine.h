/* The raytree engine's interface, the only header of server/engine/ that
 * code outside it includes: builds the 5D ray tree of ../shared/SPEC.md
 * (sections 1-9) from a batch of rays. Two builders share this API and must
 * agree bit for bit: the OpenCL device path (rt_engine_*) and the plain C
 * reference (rt_reference_build). Nothing here knows about sockets. */
#ifndef RT_ENGINE_H
#define RT_ENGINE_H

#include <stddef.h>
#include <stdint.h>

#include "raytree/tree.h"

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

/* Bytes of host memory the engine keeps mapped between builds for the
 * next ones to reuse (its buffers on a CPU device, its scratch): a caller
 * that checks a build against an address-space limit counts them as
 * available, since the build's own estimate already includes them. */
size_t rt_engine_held_bytes(const rt_engine_t *e);

/* Builds the tree of batch on the device; same contract and ownership as
 * rt_reference_build. A failed device call gives RT_EDEVICE_ERROR and leaves
 * the engine usable for the next build. */
rt_code_t rt_engine_build(rt_engine_t *e, const rt_batch_t *batch,
                          const rt_options_t *opt, rt_tree_t *out,
                          rt_error_t *err);

/* Where a build's perm goes: called once with every count of the tree
 * final and every array it will have allocated (t->perm NULL), so that
 * the whole answer's size is known; the leaves may still be filled in
 * while perm is copied. It returns room for t->n_valid uint32s of the
 * caller's, or NULL for memory of the tree's own. */
typedef uint32_t *(*rt_perm_place_fn)(void *ctx, const rt_tree_t *t);

/* rt_engine_build with perm written straight where `place` says (a
 * shared-memory answer's output area, say): so the caller can see that the
 * whole answer fits before any of it is written. out->perm is then the
 * caller's memory, which the tree does not own: the caller sets out->perm
 * to NULL before rt_tree_free. place NULL: as rt_engine_build. perm is the
 * last thing written; on failure nothing of the caller's is freed, and
 * only a device error in that last download leaves part of it written. */
rt_code_t rt_engine_build_into(rt_engine_t *e, const rt_batch_t *batch,
                               const rt_options_t *opt, rt_perm_place_fn place,
                               void *ctx, rt_tree_t *out, rt_error_t *err);

/* Readies the engine for batches of about n_rays_hint rays: builds a
 * made-up batch of that many (at least 98304) under both leaf orders with
 * node bounds, so that every kernel is compiled (PoCL compiles each at its
 * first enqueue) and every resident buffer is allocated and committed, then
 * an even batch of that many, which faults in the host arrays of a real
 * tree (kept for the first build where freed memory is, rt_malloc_keep). A
 * daemon calls it once after rt_engine_open, before it says it is ready, so
 * that its first answer is as fast as its tenth. Returns RT_EOK, or the
 * build's error (RT_EOUT_OF_MEMORY when the hint is more than memory
 * holds); the engine stays usable either way. */
rt_code_t rt_engine_warm(rt_engine_t *e, size_t n_rays_hint, rt_error_t *err);

/* The largest batch rt_engine_build builds on the host rather than the
 * device, with the same bytes (rt_host_build: the reference builder, each
 * cell index found directly): on a CPU device, tiny batches whose launches
 * would cost more than their work; by default RT_HOST_MAX (512) rays, on
 * other devices none. 0 turns the host path off, as for a build that must
 * prove the device works. Returns the previous value. */
size_t rt_engine_set_host_max(rt_engine_t *e, size_t n);

/* Sorts (keys[i], vals[i]) pairs stably by bits [lo_bit, hi_bit) of the key
 * with the device radix sort, in place. For tests of the sort itself. */
rt_code_t rt_engine_sort_pairs(rt_engine_t *e, uint64_t *keys, uint32_t *vals,
                               size_t n, unsigned lo_bit, unsigned hi_bit,
                               rt_error_t *err);

#endif
