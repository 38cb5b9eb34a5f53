/* The engine's private state: struct rt_engine, one build's state
 * (rt_build_t) and the types every stage of the device pipeline shares.
 * Only the files of server/engine/ (and the engine's tests) include it;
 * everything else sees engine.h.
 *
 * The stages, in the order rt_engine_build (pipeline.c) runs them
 * (docs/ALGORITHM.md, "The device path"), each with the header of what
 * the others call:
 *   classify.c     classify.h     classify, root bounds and counts, keys
 *   sort.c         sort.h         the segmented radix sort, the in-cache
 *                                 local sort and the first, global sort
 *   subtree.c      subtree.h      the in-cache sort that also emits the
 *                                 subtree below
 *   tree.c         tree_stage.h   the tree level by level, refining the
 *                                 sort where needed
 *   leaves.c       leaves.h       the final sort inside each leaf
 *   node_bounds.c  node_bounds.h  node bounds, when asked for
 * launch.c (launch.h) holds what they share: kernel launches, transfers,
 * the argument binder and the host scratch buffer. The constants they are
 * tuned by are in tuning.h.
 *
 * Errors: every function returns rt_code_t and fills an rt_error_t; a
 * failed CL call becomes RT_EDEVICE_ERROR through rt_cl_fail. */
#ifndef RT_STATE_H
#define RT_STATE_H

#include "server/engine/device.h"
#include "server/engine/layout.h"

/* The subtrees rt_subtree emitted, copied to the host: RT_REC_UINTS uints
 * a record (layout.h), child indices into this array. The engine keeps one
 * across builds, so that its memory is faulted in once (rt_engine_warm
 * reserves it). */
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
  uint32_t local_max;          /* RT_LOCAL_MAX (tuning.h; tests lower it) */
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
static inline int rt_has_rec(uint32_t rec) {
  return rec < RT_REC_DEVICE;
}

/* sorted_to of a node whose pairs rt_subtree sorted under leaf_order =
 * index: each split node below it by its children's digit, each leaf in
 * index order. */
#define RT_SORTED_TREE 0xff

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

#endif
