/* The vocabulary every part of raytree shares: a batch of rays, the options
 * of a build and the tree that comes back (docs/TREE.md sections 1-8).
 * The engine fills these, the protocol carries them, the client library
 * hands them to renderers. */
#ifndef RAYTREE_TREE_H
#define RAYTREE_TREE_H

#include <stddef.h>
#include <stdint.h>

#include "error.h"

#ifdef __cplusplus
extern "C" {
#endif

#define RT_ROOTS 6      /* faces -X, +X, -Y, +Y, -Z, +Z */
#define RT_DIMS 5       /* ox, oy, oz, u, v */
#define RT_MAX_DEPTH 11 /* 3 + 5 * 11 = 58 key bits */
#define RT_MAX_LEAF_SIZE (1u << 31)
#define RT_ENGINE_MAX_RAYS 0x7fffffffu /* indices stay below 2^31 */

typedef enum { RT_UV_TIGHT = 0, RT_UV_FULL = 1 } rt_uv_bounds_t;
typedef enum { RT_INVALID_REJECT = 0, RT_INVALID_SEPARATE = 1 } rt_invalid_t;
/* The order of the rays inside each leaf (docs/TREE.md sections 1 and 5). */
typedef enum {
  RT_LEAF_ORDER_KEY = 0,  /* by full key, then index: perm sorted by key */
  RT_LEAF_ORDER_INDEX = 1 /* by ray index: no key bit below the leaf sorted */
} rt_leaf_order_t;

/* Bits of rt_options_t.want. The permutation always comes back. */
#define RT_WANT_NODES 1u
#define RT_WANT_LEAVES 2u
#define RT_WANT_NODE_BOUNDS 4u

/* leaf_size bounds a leaf from above; it is not a group size. A split
 * spreads a node's rays over up to 32 children, so leaves are far smaller:
 * at the default 64, 1M uniform rays make leaves of 5.4 rays on average,
 * 1M AO rays from a plane 13.7 (docs/TREE.md section 10). A tracer that
 * wants groups of G rays takes G consecutive rays of perm, with leaf_size
 * at or below its default (docs/USING.md section 4). */
typedef struct {
  uint32_t leaf_size;       /* 1 .. 2^31; split nodes with more rays */
  uint32_t max_depth;       /* 0 .. 11 */
  rt_uv_bounds_t uv_bounds; /* tight: the batch's own u, v range */
  rt_invalid_t invalid;     /* reject the batch, or list invalid rays */
  unsigned want;            /* RT_WANT_* bits */
  /* The rays inside each leaf by full key, or by ray index (last, so
   * older initializers keep the default). */
  rt_leaf_order_t leaf_order;
} rt_options_t;

/* A batch borrowed from the caller; nothing in raytree frees it. */
typedef struct {
  const float *origins;    /* n x 3 floats: ox, oy, oz per ray */
  const float *directions; /* n x 3 floats: dx, dy, dz per ray */
  size_t n;                /* number of rays */
} rt_batch_t;

/* Phases of a build, in seconds of wall time. */
/* clang-format off */
#define RT_PHASE_MAP(XX)                                                       \
  XX(classify)                                                                 \
  XX(bounds)                                                                   \
  XX(keys)                                                                     \
  XX(sort)                                                                     \
  XX(tree)                                                                     \
  XX(node_bounds)                                                              \
  XX(output)                                                                   \
  XX(total)
/* clang-format on */

typedef struct {
#define XX(name) double name;
  RT_PHASE_MAP(XX)
#undef XX
} rt_timings_t;

/* The arrays of a tree, in the order they travel in a BuildResponse's data
 * section (docs/PROTOCOL.md). XX(name, C type, numpy dtype, the count field
 * that sizes it, elements per count, the RT_WANT_* bit that asks for it or
 * 0 for arrays that always come when they apply). Every list of the tree's
 * arrays in raytree (freeing, dropping what was not asked for, the wire
 * encoder and decoder, the tests' diff) is generated from this one. */
/* clang-format off */
#define RT_TREE_ARRAY_MAP(XX)                                                  \
  XX(perm, uint32_t, "<u4", n_valid, 1, 0)                                     \
  XX(first, uint32_t, "<u4", n_nodes, 1, RT_WANT_NODES)                        \
  XX(count, uint32_t, "<u4", n_nodes, 1, RT_WANT_NODES)                        \
  XX(child_first, uint32_t, "<u4", n_nodes, 1, RT_WANT_NODES)                  \
  XX(child_count, uint8_t, "<u1", n_nodes, 1, RT_WANT_NODES)                   \
  XX(level, uint8_t, "<u1", n_nodes, 1, RT_WANT_NODES)                         \
  XX(cell, uint64_t, "<u8", n_nodes, 1, RT_WANT_NODES)                         \
  XX(leaves, uint32_t, "<u4", n_leaves, 1, RT_WANT_LEAVES)                     \
  XX(invalid, uint32_t, "<u4", n_invalid, 1, 0)                                \
  XX(node_bounds, float, "<f4", n_nodes, 2 * RT_DIMS, RT_WANT_NODE_BOUNDS)
/* clang-format on */

/* The result of a build (docs/TREE.md section 8). Arrays not asked for are
 * NULL with their counts 0 (n_nodes stays set when only node_bounds were
 * asked for). A tree either owns its arrays (malloc'ed: an inline answer,
 * view 0) or is a view (view 1: a shared-memory answer, its arrays in the
 * region's output area, valid until that area is reused or the region
 * freed). rt_tree_free is right for both: it frees what the tree owns,
 * nothing of a view, and zeroes it. */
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
  uint32_t view;        /* 1: the arrays are a region's, not the tree's */
} rt_tree_t;

/* The defaults of docs/TREE.md section 1. */
void rt_options_default(rt_options_t *opt);

/* RT_EOK if every option is in range, else RT_EINVALID_ARGUMENT with a
 * message naming the option, its range and the value given. NULL is the
 * defaults, as it is in every call that takes options. */
rt_code_t rt_options_check(const rt_options_t *opt, rt_error_t *err);

/* The most nodes (n_nodes) a tree of n rays can have under opt (NULL:
 * the defaults), from n, leaf_size and max_depth alone: a proven upper
 * bound (proto/tree.c), nearly reached by some batches. rt_shm_out_bytes
 * sizes output areas with it. */
uint64_t rt_tree_max_nodes(uint64_t n, const rt_options_t *opt);

/* Frees every array t owns (none of a view) and zeroes t; t itself
 * belongs to the caller. NULL, a zeroed tree and a tree freed already are
 * allowed. */
void rt_tree_free(rt_tree_t *t);

/* Drops the arrays opt->want did not ask for (docs/TREE.md section 1:
 * nothing that is not asked for comes back), freeing those t owns. */
void rt_tree_keep_wanted(rt_tree_t *t, unsigned want);

/* RT_EOK if t's structure holds together, in O(n_rays + n_nodes) time and
 * n_rays / 8 bytes: perm and invalid together are a permutation of the
 * rays (invalid ascending), every array its count calls for is there, the
 * node arrays come all or none, the six roots and every node's children
 * partition their parent's range of perm in order (levels, cells and
 * breadth-first numbering consistent), and the leaves are childless nodes
 * that tile perm in order. Else RT_EPROTOCOL naming the first fault
 * (RT_EOUT_OF_MEMORY if the n_rays / 8 bytes are not there). Every index
 * and range a renderer reads off a tree that passes lies in bounds. The C
 * client checks every answer with it; a renderer may call it on a tree it
 * got some other way. */
rt_code_t rt_tree_check(const rt_tree_t *t, rt_error_t *err);

#ifdef __cplusplus
}
#endif

#endif
