/* The engine's private half: struct rt_engine, the state of one build, and
 * the helpers every stage of the device pipeline shares. Only the files of
 * server/engine/ include it; everything else sees engine.h.
 *
 * The stages, in the order rt_engine_build (pipeline.c) runs them
 * (docs/ALGORITHM.md, "The device path"):
 *   classify.c     classify, root bounds and counts, exact keys
 *   sort.c         the segmented radix sort and the in-cache local sort
 *   subtree.c      the in-cache sort that also emits the subtree below
 *   tree.c         the tree level by level, refining the sort where needed
 *   leaves.c       the final sort inside each leaf
 *   node_bounds.c  node bounds, when asked for
 * launch.c holds what they share: kernel launches, transfers, the argument
 * binder and the host scratch buffer.
 *
 * Errors: every function returns rt_code_t and fills an rt_error_t; a
 * failed CL call becomes RT_EDEVICE_ERROR through rt_cl_fail. */
#ifndef RT_PIPELINE_H
#define RT_PIPELINE_H

#include "device.h"
#include "layout.h"

/* Widest radix digit of one device sort pass; more bits mean fewer passes
 * but a histogram that spills out of L1 on a CPU. */
#define RT_SORT_PASS_BITS 8
#if RT_SORT_PASS_BITS > RT_MAX_RADIX_BITS
#error "a sort pass is wider than the kernels' histograms"
#endif
/* Segments up to this many pairs are sorted whole by one work-item
 * (rt_sort_local); longer ones by blocked radix passes over the device.
 * Past the cache, one work-item's radix passes still beat blocked passes,
 * each with a copy back, over a few long segments (CPU a build: 1M
 * clustered rays, 256K against 64K, 47-53 -> 38-40 ms; 4M clustered rays,
 * 1M against 256K, 224 -> 174 ms). Under leaf_order = index the local sort
 * of a node up to RT_LOCAL_MAX_TREE walks its subtree, a pass a level,
 * within cache; a longer one is sorted whole by key as under key order
 * (4M clustered rays: 0.77 against 0.90 of the yardstick with blocked
 * passes a level). The first, global sort goes deep enough to bring the
 * segments of an even batch below RT_LOCAL_TARGET. */
#define RT_LOCAL_MAX 1048576
#define RT_LOCAL_MAX_TREE 65536
#define RT_LOCAL_TARGET 32768
/* The longest node for which the in-cache sort also emits the subtree
 * below it (rt_sort_subtree): longer ones are few, and one work-item's sort
 * and walk of one would leave the other compute units idle (1M clustered
 * rays: the tree and sort phases 11 -> 23 ms with every node up to
 * RT_LOCAL_MAX). Nodes already sorted are walked up to the local sort's
 * limit (tree.c, walk_candidate). */
#define RT_SUBTREE_MAX RT_LOCAL_MAX_TREE
/* A global radix pass over this many pairs or more writes them with
 * non-temporal stores where the device has them (sort.c, stream_pass):
 * 12 bytes a pair, 6 MiB, past this machine's two 2 MiB L2 caches, so the
 * pairs go to memory anyway; shorter passes keep them in cache for the
 * next one (1M clustered rays under index: blocked passes over ~131K-ray
 * nodes, 1.05x slower streamed). */
#define RT_STREAM_MIN_PAIRS 524288
/* Levels of this many children or more are numbered by two host threads
 * (tree.c, split_level). */
#define RT_NUMBER_APART 65536
/* Trees of this many nodes or more have their leaves walked while perm is
 * copied (pipeline.c, output_and_perm). */
#define RT_WALK_MEANWHILE 65536
/* The longest segment for which the local sort gives each work-item its
 * own scratch region (reused segment after segment, so it stays in
 * cache). */
#define RT_LOCAL_REGION 65536
/* The local sort radix-sorts this many levels past those the tree needs:
 * the perm orders rays inside leaves by full key anyway, and a radix pass
 * in cache is cheaper than insertion-sorting the runs it leaves (1M
 * uniform rays: local sort 10 -> 5.5 ms). */
#define RT_LOCAL_EXTRA_LEVELS 2
/* On a CPU device, batches of up to this many rays are built on the host
 * (rt_host_build, contract.h): each device launch and wait costs 60-75 us,
 * a 64-ray device build about 0.19 ms against 0.011 ms on the host. In
 * process the host falls behind past about 1500 rays (1024: host/device
 * 0.6-0.8; 2048: 1.2-1.3; uniform, camera and clustered rays, medians of
 * 41), but in raytreed, one connection, one build in flight, 1024-ray
 * requests went from 3740 to 3230 a second on the host while 512-ray ones
 * went from 3.9-4.7K to 5.1-5.2K (and 64-ray ones from 4.4-5.4K to
 * 8.7-9.1K): the daemon's own thread shares the cores. */
#define RT_HOST_MAX 512
/* Batches of up to this many rays go from classify to the keys with no
 * wait for the host (pipeline.c): 4K rays 0.28 -> 0.25 ms, 16K 0.93x (15
 * alternating rounds of 41 builds); longer ones wait, so that the two
 * phases' times are apart. */
#define RT_OVERLAP_MAX 32768
/* sorted_to of a node whose pairs rt_subtree sorted under leaf_order =
 * index: each split node below it by its children's digit, each leaf in
 * index order. */
#define RT_SORTED_TREE 0xff

/* The subtrees rt_subtree emitted, copied to the host: RT_REC_UINTS uints
 * a record (layout.h), child indices into this array. The engine keeps one across builds, so
 * that its memory is faulted in once (rt_engine_warm reserves it). */
typedef struct {
  uint32_t *rec;
  size_t n, cap; /* records, and room for them */
} subtrees_t;

struct rt_engine {
  rt_device_t dev;
  uint32_t *scratch;           /* host scratch, see rt_scratch */
  size_t scratch_cap;          /* uint32s */
  int profile;                 /* $RAYTREE_PROFILE: time every kernel apart */
  int pending;                 /* kernels enqueued since the last finish */
  uint32_t local_max;          /* RT_LOCAL_MAX (tests lower it) */
  int reduce_apart;            /* stage 2 as a launch of its own (not on a
                                  CPU: kernels/classify.cl; tests set it) */
  uint32_t rec_cap_most;       /* tests: the most records a subtree region
                                  gets, to reach the overflow path (0: no
                                  limit) */
  size_t host_max;             /* batches up to this many rays are built on
                                  the host (rt_host_build), CPU devices only:
                                  RT_HOST_MAX, 0 for none */
  uint64_t host_builds;        /* builds the host path took */
  uint32_t number_apart;       /* RT_NUMBER_APART (tests lower it) */
  uint32_t stream_min_pairs;   /* RT_STREAM_MIN_PAIRS (tests lower it) */
  uint64_t passes_streamed;    /* global passes told to stream (sort.c) */
  uint64_t long_sorted_whole;  /* nodes past RT_SUBTREE_MAX the local sort
                                  took whole (tree.c, refine_short) */
  uint64_t levels_apart;       /* levels two threads numbered */
  int hist_in_keys;            /* the keys stage may count the first sort's
                                  digits (CPU devices; tests clear it) */
  double kernel_s[RT_K_COUNT]; /* with profile: seconds per kernel, past
                                  its first call (which compiles it) */
  double first_s[RT_K_COUNT];  /* the first call's seconds */
  uint32_t kernel_calls[RT_K_COUNT]; /* with profile: launches per kernel */
  subtrees_t sub;                    /* the build's subtree records */
  /* Where each digit of the counted first sort begins in the sorted pairs
   * (its scan's offsets for the first block), and the pair count after
   * the last: the tree stage reads the levels that sort covers from them
   * (tree.c, first_sort_children). Valid while b->starts_bits > 0. */
  uint32_t first_starts[(1u << RT_FLAT_BITS_MAX) + 1];
  uint64_t levels_from_starts; /* levels split from first_starts */
};

/* Growable node arrays, the host's half of the tree (tree.c). */
typedef struct {
  uint32_t n, cap;       /* nodes, and room for them */
  uint32_t *first;       /* offset of the node's first pair */
  uint32_t *count;       /* pairs in the node */
  uint32_t *child_first; /* first child, 0 for a leaf */
  uint8_t *child_count;  /* 0 .. 32 */
  uint8_t *level;        /* 0 .. max_depth */
  uint8_t *sorted_to;    /* the node's pairs are sorted by their key down
                            to this level (docs/ALGORITHM.md, section 3) */
  uint64_t *cell;        /* (face << 5 * level) | digits */
  uint32_t *rec;         /* the record of the node's first child in the
                            build's subtree records (child_count, set with
                            it, says how many follow), or RT_NO_REC or
                            RT_REC_DEVICE: its children are then found on
                            the device (tree.c) */
} nodes_t;

/* rec of a node whose children have no subtree records. */
#define RT_NO_REC UINT32_MAX
/* rec of a node whose subtree outgrew its records' region, and of the
 * nodes below it: no walk is tried there again. */
#define RT_REC_DEVICE (UINT32_MAX - 1)
/* Whether a node's children come from its subtree record. */
static inline int rt_has_rec(uint32_t rec) { return rec < RT_REC_DEVICE; }


/* One build in flight: what the stages hand each other. */
typedef struct {
  const rt_batch_t *batch;      /* borrowed from the caller */
  const rt_options_t *opt;      /* checked */
  uint32_t n, depth;            /* rays; opt->max_depth */
  cl_uint stride;               /* floats between point components */
  uint32_t items;               /* work-items of classify and keys */
  cl_uint chunk;                /* rays a work-item, a multiple of 8 */
  uint32_t totals[RT_COUNTERS]; /* the reduced counter block */
  unsigned first_levels;        /* levels the first sort covers */
  /* > 0: the keys stage wrote the keys in index order and counted key
   * bits [hist_shift, hist_shift + hist_bits), the face and the first
   * sort's levels, for each of its work-items (rt_plan_first_sort). */
  unsigned hist_shift, hist_bits;
  /* > 0: that sort ran, and e->first_starts holds its digit starts, of
   * this many bits. */
  unsigned starts_bits;
  /* The dimensions that vary in the batch (bit k: dimension k varies in
   * some root), and how many: only they take key bits, dbits a level
   * (docs/ALGORITHM.md, section 3). full_digit maps a level's key digit to
   * the 5-bit digit of the contract's cells. */
  unsigned dims, dbits;
  uint8_t full_digit[RT_CHILD_SLOTS];
  nodes_t nodes;                          /* the tree so far */
  subtrees_t *sub;                        /* the subtrees emitted so far */
  uint32_t level_start[RT_MAX_DEPTH + 2]; /* first node of each level */
  double refine_s; /* sorting time inside the tree stage */
} rt_build_t;

/* Jumps to the function's `error:` label with rc set when expr fails. */
#define RT_TRY(expr)                                                           \
  do {                                                                         \
    if ((rc = (expr)) != RT_EOK)                                               \
      goto error;                                                              \
  } while (0)

/* The resident buffer `id` of engine e. */
#define RT_BUF(e, id) ((e)->dev.buf[RT_BUF_##id])

/* launch.c: the device calls of every stage. */

/* Enqueues kernel k over `items` work-items (rounded up to the fixed
 * work-group size; the kernels ignore the excess). */
rt_code_t rt_launch(rt_engine_t *e, rt_kernel_id_t k, size_t items,
                    rt_error_t *err);
/* Grows buffer id to `bytes` and writes src there, blocking. */
rt_code_t rt_upload(rt_engine_t *e, rt_buffer_id_t id, const void *src,
                    size_t bytes, rt_error_t *err);
/* Reads `bytes` of buffer id from `offset` into dst, blocking. */
rt_code_t rt_download(rt_engine_t *e, rt_buffer_id_t id, size_t offset,
                      void *dst, size_t bytes, rt_error_t *err);
/* Starts reading `bytes` of buffer id from `offset` into dst, through the
 * queue even on a CPU device, where one of its threads copies: the host
 * may work meanwhile. dst must not be read or freed before rt_finish;
 * then rt_download_done says whether the read succeeded (clFinish does not
 * report a command that failed) and releases *done, which is NULL when
 * nothing was started. */
rt_code_t rt_download_start(rt_engine_t *e, rt_buffer_id_t id, size_t offset,
                            void *dst, size_t bytes, cl_event *done,
                            rt_error_t *err);
rt_code_t rt_download_done(cl_event *done, rt_error_t *err);
/* Read access to the first `bytes` of buffer id, after everything
 * enqueued: the engine's own memory on a CPU, else a copy in *copy, which
 * the caller frees. NULL with err filled on failure. */
const void *rt_view(rt_engine_t *e, rt_buffer_id_t id, size_t bytes,
                    void **copy, rt_error_t *err);
/* Waits for everything enqueued. */
rt_code_t rt_finish(rt_engine_t *e, rt_error_t *err);

/* Puts n rays' worth of one input array (3 floats a ray) where the
 * kernels read it; see launch.c for why the CPU reads it in place. */
rt_code_t rt_stage_input(rt_engine_t *e, rt_buffer_id_t id, const float *src,
                         uint32_t n, rt_error_t *err);
/* Swaps the roles (and sizes) of two resident buffers. */
void rt_swap_buffers(rt_engine_t *e, rt_buffer_id_t a, rt_buffer_id_t b);

/* The host scratch buffer: room for n uint32s, or NULL with err filled.
 * A later rt_scratch call may move it, so a caller takes one region, uses
 * it and drops it before calling anything else that takes scratch (the
 * sorts do): no pointer into scratch lives across such a call. */
uint32_t *rt_scratch(rt_engine_t *e, size_t n, rt_error_t *err);

/* How many work-items take a batch of n rays, one contiguous chunk each. */
uint32_t rt_ray_items(const rt_engine_t *e, uint32_t n);
/* Spreads n small independent tasks over the device; returns the
 * work-items and sets *chunk to the tasks of each. */
uint32_t rt_task_items(const rt_engine_t *e, uint32_t n, cl_uint *chunk);

/* The kernel-argument binder. Arguments are bound in the kernel's order,
 * each call numbering the next; the first failure is kept, and
 * rt_args_done reports it (kernel and argument index) or a count that
 * differs from the kernel's CL_KERNEL_NUM_ARGS. A buffer is bound as the
 * cl_mem it is now, so bind after every rt_device_reserve or rt_upload
 * that may grow it:
 *   rt_args_t a = rt_args(e, RT_K_rt_keys);
 *   rt_arg_buf(&a, RT_BUF_pts);
 *   rt_arg_u32(&a, stride);
 *   ...
 *   rc = rt_args_done(&a, err); */
typedef struct {
  rt_engine_t *e;    /* whose kernel */
  rt_kernel_id_t k;  /* the kernel being bound */
  cl_uint next;      /* index of the next argument */
  cl_int status;     /* first failure, CL_SUCCESS while none */
  cl_uint failed_at; /* the argument that failed */
} rt_args_t;

rt_args_t rt_args(rt_engine_t *e, rt_kernel_id_t k);
void rt_arg_buf(rt_args_t *a, rt_buffer_id_t id);
void rt_arg_u32(rt_args_t *a, cl_uint v);
rt_code_t rt_args_done(rt_args_t *a, rt_error_t *err);

/* classify.c: stages 1 to 3; the keys read the root bounds on the device,
 * so they may follow classify with no wait (pipeline.c), and
 * rt_stage_root_bounds brings the bounds back after both. */
/* Launches classify and the reduction of root bounds and totals. */
rt_code_t rt_stage_classify(rt_engine_t *e, rt_build_t *b, rt_error_t *err);
/* Launches the exact keys. */
rt_code_t rt_stage_keys(rt_engine_t *e, rt_build_t *b, rt_error_t *err);
/* Waits for both, and reads the root bounds into `bounds` and the totals
 * into b->totals; RT_EINVALID_RAY when the batch holds invalid rays and
 * opt rejects them; else which dimensions vary (b->dims, b->dbits,
 * b->full_digit). */
rt_code_t rt_stage_root_bounds(rt_engine_t *e, rt_build_t *b,
                               float bounds[RT_ROOTS][2][RT_DIMS],
                               rt_error_t *err);

/* sort.c */
/* The fewest levels below a node of `count` rays that could bring every
 * part of it to leaf size, were its rays spread evenly over the 2^dbits
 * children a level (at most `most`). */
unsigned rt_levels_needed(uint64_t count, uint32_t leaf_size, unsigned most,
                          unsigned dbits);
/* Reserves the keys, vals and their ping-pong partners for n pairs. */
rt_code_t rt_reserve_pairs(rt_engine_t *e, size_t n, rt_error_t *err);
/* Sorts each segment [begin[s], begin[s] + count[s]) of the device's
 * (keys, vals) stably by key bits [lo_bit, hi_bit); `whole`: the segments
 * cover the array, so the ping-pong buffers may swap. Takes scratch. */
rt_code_t rt_sort_segments(rt_engine_t *e, const uint32_t *begin,
                           const uint32_t *count, uint32_t n_segs,
                           unsigned lo_bit, unsigned hi_bit, int whole,
                           rt_error_t *err);
/* Sets *vary to the key bits that differ between two pairs of one segment,
 * for any of the segments (0: every segment holds one key). Takes scratch. */
rt_code_t rt_varying_bits(rt_engine_t *e, const uint32_t *begin,
                          const uint32_t *count, uint32_t n_segs,
                          uint64_t *vary, rt_error_t *err);
/* Sorts segments of at most e->local_max pairs into full (key, index)
 * order, first by key bits [lo, hi) (kernels/sort.cl, rt_sort_local). */
rt_code_t rt_sort_local(rt_engine_t *e, const uint32_t *begin,
                        const uint32_t *count, uint32_t n_segs, unsigned lo,
                        unsigned hi, rt_error_t *err);
/* What the local sorts need: the segments on the device, and on a CPU
 * one scratch region a work-item as long as the longest segment (reused,
 * so it stays in cache; elsewhere segments use their own offsets). Sets
 * *items, *chunk and *stride (0: no per-item regions). */
rt_code_t rt_local_setup(rt_engine_t *e, const uint32_t *begin,
                         const uint32_t *count, uint32_t n_segs,
                         uint32_t *items, cl_uint *chunk, cl_uint *stride,
                         rt_error_t *err);
/* Binds the arguments every local sort starts with. */
rt_args_t rt_local_args(rt_engine_t *e, rt_kernel_id_t k, uint32_t n_segs,
                        cl_uint chunk);
/* subtree.c: sorts the n_segs segments (split nodes at `level`, each of
 * at most e->local_max pairs) in cache, and emits the subtree below each
 * (kernels/subtree.cl) into b->sub; sets rec[s] to the record of segment
 * s, or RT_REC_DEVICE where its region ran out. Under leaf_order = key the
 * segments end in full key order, with key bits [lo, hi) taken first;
 * under index, sorted as their subtrees split; under either, with
 * `sorted`, they are in full key order already and only walked. */
rt_code_t rt_sort_subtree(rt_engine_t *e, rt_build_t *b, const uint32_t *begin,
                          const uint32_t *count, uint32_t n_segs,
                          unsigned level, unsigned lo, unsigned hi, int sorted,
                          uint32_t *rec, rt_error_t *err);
/* How deep the first sort goes (b->first_levels, from b->totals and
 * b->dbits), and whether the keys stage counts its digits (b->hist_bits):
 * may_count (the keys are still to launch), e->hist_in_keys, a first sort
 * to do, and a digit of at most e->dev.counted_bits bits (a CPU device).
 * Before rt_stage_first_sort. */
void rt_plan_first_sort(rt_engine_t *e, rt_build_t *b, int may_count);
/* The first, global sort: by face and the levels every root needs. */
rt_code_t rt_stage_first_sort(rt_engine_t *e, rt_build_t *b, rt_error_t *err);

/* tree.c */
/* Makes room for `more` nodes past l->n. */
rt_code_t rt_nodes_reserve(nodes_t *l, uint32_t more, rt_error_t *err);
rt_code_t rt_nodes_push(nodes_t *l, uint32_t first, uint32_t count,
                        uint8_t level, uint64_t cell, uint8_t sorted_to,
                        rt_error_t *err);
void rt_subtrees_free(subtrees_t *s);
/* Makes room for `more` records past s->n, and touches it. */
rt_code_t rt_subtrees_reserve(subtrees_t *s, size_t more, rt_error_t *err);
void rt_nodes_free(nodes_t *l);
/* The roots and every level below them; sorting time into b->refine_s. */
rt_code_t rt_stage_tree(rt_engine_t *e, rt_build_t *b, rt_error_t *err);

/* leaves.c */
rt_code_t rt_stage_sort_leaves(rt_engine_t *e, rt_build_t *b, rt_error_t *err);

/* node_bounds.c: fills out (n_nodes boxes). */
rt_code_t rt_stage_node_bounds(rt_engine_t *e, const rt_build_t *b, float *out,
                               rt_error_t *err);

#endif
