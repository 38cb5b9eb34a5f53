/* The last sort of the device path: the order of the rays inside each leaf
 * (SPEC section 5). Under leaf_order = key, every leaf in full key order: a
 * leaf whose pairs are already sorted down to max_depth is left alone; the
 * others are sorted whole, in cache when short enough, else by radix passes
 * over the device. Under index, no key bit below a leaf is sorted: only the
 * leaves that a sort took below their own level are put back in index
 * order: a few after the first sort or a long node's passes, which sort
 * whole levels at once, and every leaf below a node that the local sort
 * took whole by key (past RT_SUBTREE_MAX rays: tree.c, refine_level). */
#include <stdlib.h>
#include <string.h>

#include "server/engine/launch.h"
#include "server/engine/leaves.h"
#include "server/engine/sort.h"
#include "server/engine/state.h"

/* Whether node i is a leaf whose pairs need sorting below its level.
 * sorted_to first: most nodes are sorted to max_depth, and it is one byte
 * a node. */
static int needs_sort(const rt_build_t *b, uint32_t i) {
  const nodes_t *nodes = &b->nodes;
  return nodes->sorted_to[i] < b->depth && nodes->child_count[i] == 0 &&
         nodes->count[i] >= 2;
}

/* The leaves that `pick` chooses, as pair ranges: those the local sort
 * takes (up to e->local_max pairs) in (lb, lc), the longer ones in (bb, bc),
 * all in one allocation at lb that the caller frees. */
typedef struct {
  uint32_t *lb, *lc, *bb, *bc;
  uint32_t n_local, n_big;
} leaf_sets_t;

/* Inlined, so that each call's `pick` is inlined into its loops: an
 * indirect call a node cost more than the test (800K nodes: 1.3 ms). */
static inline __attribute__((always_inline)) rt_code_t
pick_leaves(const rt_engine_t *e, const rt_build_t *b,
            int (*pick)(const rt_build_t *, uint32_t), leaf_sets_t *s,
            rt_error_t *err) {
  const nodes_t *nodes = &b->nodes;
  memset(s, 0, sizeof(*s));
  for (uint32_t i = 0; i < nodes->n; i++)
    if (pick(b, i))
      *(nodes->count[i] <= e->local_max ? &s->n_local : &s->n_big) += 1;
  if (s->n_local + s->n_big == 0)
    return RT_EOK;
  if ((s->lb = malloc(8 * (size_t)(s->n_local + s->n_big))) == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory");
  s->lc = s->lb + s->n_local, s->bb = s->lc + s->n_local;
  s->bc = s->bb + s->n_big;
  for (uint32_t i = 0, jl = 0, jb = 0; i < nodes->n; i++) {
    if (!pick(b, i))
      continue;
    if (nodes->count[i] <= e->local_max) {
      s->lb[jl] = nodes->first[i];
      s->lc[jl++] = nodes->count[i];
    } else {
      s->bb[jb] = nodes->first[i];
      s->bc[jb++] = nodes->count[i];
    }
  }
  return RT_EOK;
}

static rt_code_t key_order(rt_engine_t *e, rt_build_t *b, rt_error_t *err) {
  const nodes_t *nodes = &b->nodes;
  const unsigned depth = b->depth;
  leaf_sets_t s;
  rt_code_t rc = pick_leaves(e, b, needs_sort, &s, err);
  if (rc != RT_EOK || s.n_local + s.n_big == 0)
    return rc;
  unsigned local_from = depth; /* the least sorted_to of the short leaves */
  unsigned big_from = depth;   /* the least level of the long ones */
  for (uint32_t i = 0; i < nodes->n; i++) {
    if (!needs_sort(b, i))
      continue;
    if (nodes->count[i] <= e->local_max) {
      if (nodes->sorted_to[i] < local_from)
        local_from = nodes->sorted_to[i];
    } else if (nodes->level[i] < big_from) {
      big_from = nodes->level[i];
    }
  }
  /* The local sort takes each run of equal prefix at level sorted_to (the
   * pairs are sorted that far) and sorts it by the bits below. The radix
   * passes sort whole segments, least significant digit first, so they
   * must cover every bit below the prefix a leaf's pairs share, that of
   * its own level: passes over only the bits below sorted_to would undo
   * the order of the levels between. */
  if (s.n_big > 0)
    rc = rt_sort_segments(e, s.bb, s.bc, s.n_big, 0,
                          b->dbits * (depth - big_from), 0, err);
  if (rc == RT_EOK && s.n_local > 0)
    rc =
        rt_sort_local(e, s.lb, s.lc, s.n_local, b->dbits * (depth - local_from),
                      b->dbits * (depth - local_from), err);
  free(s.lb);
  return rc;
}

/* Whether leaf i's pairs were sorted below its level, so no longer in index
 * order. rt_subtree's index walk never does that (RT_SORTED_TREE). */
static int out_of_index_order(const rt_build_t *b, uint32_t i) {
  const nodes_t *nodes = &b->nodes;
  return nodes->sorted_to[i] != RT_SORTED_TREE &&
         nodes->sorted_to[i] > nodes->level[i] && nodes->child_count[i] == 0 &&
         nodes->count[i] >= 2;
}

/* Launches kernel k over the ranges (begin, count) of the pairs: its
 * arguments the keys (with_keys), the values, the ranges and the chunk of
 * them a work-item takes (rt_index_keys, rt_index_sort). */
static rt_code_t launch_on_ranges(rt_engine_t *e, rt_kernel_id_t k,
                                  int with_keys, const uint32_t *begin,
                                  const uint32_t *count, uint32_t n_segs,
                                  rt_error_t *err) {
  rt_code_t rc;
  if ((rc = rt_upload(e, RT_BUF_seg_begin, begin, 4 * (size_t)n_segs, err)) ||
      (rc = rt_upload(e, RT_BUF_seg_count, count, 4 * (size_t)n_segs, err)))
    return rc;
  cl_uint chunk;
  uint32_t items = rt_task_items(e, n_segs, &chunk);
  rt_args_t a = rt_args(e, k);
  if (with_keys)
    rt_arg_buf(&a, RT_BUF_keys);
  rt_arg_buf(&a, RT_BUF_vals);
  rt_arg_buf(&a, RT_BUF_seg_begin);
  rt_arg_buf(&a, RT_BUF_seg_count);
  rt_arg_u32(&a, n_segs);
  rt_arg_u32(&a, chunk);
  if ((rc = rt_args_done(&a, err)))
    return rc;
  return rt_launch(e, k, items, err);
}

/* Sorts the ranges [begin[s], begin[s] + count[s]) by ray index: the keys
 * there become the indices (rt_index_keys), then a sort by their low
 * `bits` bits. */
static rt_code_t sort_by_index(rt_engine_t *e, const uint32_t *begin,
                               const uint32_t *count, uint32_t n_segs,
                               unsigned bits, int local, rt_error_t *err) {
  rt_code_t rc =
      launch_on_ranges(e, RT_K_rt_index_keys, 1, begin, count, n_segs, err);
  if (rc != RT_EOK)
    return rc;
  if (local)
    return rt_sort_local(e, begin, count, n_segs, bits, bits, err);
  return rt_sort_segments(e, begin, count, n_segs, 0, bits, 0, err);
}

/* Sorts the ray indices of the n_segs ranges (begin, count), each of at
 * most RT_INDEX_SORT_MAX, in one launch (rt_index_sort): a few dozen rays,
 * where the radix sort's histograms and the keys' rewrite cost more than
 * the rays (1M clustered rays: most of their 160K leaves). */
static rt_code_t sort_short_by_index(rt_engine_t *e, const uint32_t *begin,
                                     const uint32_t *count, uint32_t n_segs,
                                     rt_error_t *err) {
  return launch_on_ranges(e, RT_K_rt_index_sort, 0, begin, count, n_segs, err);
}

/* Moves the ranges of at most RT_INDEX_SORT_MAX rays to the front of
 * (begin, count), in any order, and returns how many there are. */
static uint32_t short_first(uint32_t *begin, uint32_t *count, uint32_t n) {
  uint32_t j = 0;
  for (uint32_t i = 0; i < n; i++)
    if (count[i] <= RT_INDEX_SORT_MAX) {
      uint32_t tb = begin[i], tc = count[i];
      begin[i] = begin[j], count[i] = count[j];
      begin[j] = tb, count[j++] = tc;
    }
  return j;
}

static rt_code_t index_order(rt_engine_t *e, rt_build_t *b, rt_error_t *err) {
  leaf_sets_t s;
  rt_code_t rc = pick_leaves(e, b, out_of_index_order, &s, err);
  if (rc != RT_EOK || s.n_local + s.n_big == 0)
    return rc;
  unsigned bits = 1; /* indices are below n <= 2^bits */
  while (bits < 31 && (1u << bits) < b->n)
    bits++;
  uint32_t n_short = short_first(s.lb, s.lc, s.n_local);
  if (s.n_big > 0)
    rc = sort_by_index(e, s.bb, s.bc, s.n_big, bits, 0, err);
  if (rc == RT_EOK && n_short > 0)
    rc = sort_short_by_index(e, s.lb, s.lc, n_short, err);
  if (rc == RT_EOK && s.n_local > n_short)
    rc = sort_by_index(e, s.lb + n_short, s.lc + n_short, s.n_local - n_short,
                       bits, 1, err);
  free(s.lb);
  return rc;
}

rt_code_t rt_stage_sort_leaves(rt_engine_t *e, rt_build_t *b, rt_error_t *err) {
  if (b->opt->leaf_order == RT_LEAF_ORDER_INDEX)
    return index_order(e, b, err);
  return key_order(e, b, err);
}
