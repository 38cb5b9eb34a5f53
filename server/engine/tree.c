/* Stage 5 of the device path: the tree below the roots, level by level
 * (SPEC section 6; docs/ALGORITHM.md, section 3). Before a level is split,
 * the parents whose pairs are not yet sorted deep enough are sorted further
 * (refine_level); then each parent's children are found on the device as
 * the runs of equal key prefix (kernels/tree.cl) and numbered here,
 * breadth-first (split_level). */
#include <pthread.h>
#include <stdlib.h>
#include <string.h>

#include "proto/util.h"
#include "server/engine/launch.h"
#include "server/engine/sort.h"
#include "server/engine/state.h"
#include "server/engine/subtree.h"
#include "server/engine/tree_stage.h"
#include "server/engine/tuning.h"

rt_code_t rt_nodes_reserve(nodes_t *l, uint32_t more, rt_error_t *err) {
  if ((uint64_t)l->n + more <= l->cap)
    return RT_EOK;
  /* Doubling until the nodes fit, never to the exact need: a level that
   * filled the arrays exactly made the next one, however short, move all
   * of them (4M bunny AO rays: 2.2-2.8 ms to add 156 nodes to 468K). */
  uint64_t want = l->cap ? 2 * (uint64_t)l->cap : 1024;
  while (want < (uint64_t)l->n + more)
    want *= 2;
  if (want > UINT32_MAX) {
    if ((uint64_t)l->n + more > UINT32_MAX)
      return rt_set_error(err, RT_EOUT_OF_MEMORY, "too many nodes");
    want = UINT32_MAX;
  }
  uint32_t cap = (uint32_t)want;
  void *p;
#define GROW(field)                                                            \
  if ((p = realloc(l->field, sizeof(*l->field) * cap)) == NULL)                \
    return rt_set_error(err, RT_EOUT_OF_MEMORY,                                \
                        "out of host memory for "                              \
                        "the tree's nodes");                                   \
  l->field = p;
  GROW(first)
  GROW(count)
  GROW(child_first)
  GROW(child_count)
  GROW(level)
  GROW(sorted_to)
  GROW(cell)
  GROW(rec)
#undef GROW
  l->cap = cap;
  return RT_EOK;
}

/* Writes node i (room for it reserved): the numbering of a level writes
 * its children where their parents' child_first says. */
static inline void put_node_at(nodes_t *l, uint32_t i, uint32_t first,
                               uint32_t count, uint8_t level, uint64_t cell,
                               uint8_t sorted_to, uint32_t rec,
                               uint8_t child_count) {
  l->first[i] = first;
  l->count[i] = count;
  l->child_first[i] = 0;
  l->child_count[i] = child_count;
  l->level[i] = level;
  l->cell[i] = cell;
  l->sorted_to[i] = sorted_to;
  l->rec[i] = rec;
}

/* Appends a node, with rec and child_count as nodes_t says; room for it
 * must be reserved. */
static inline void put_node(nodes_t *l, uint32_t first, uint32_t count,
                            uint8_t level, uint64_t cell, uint8_t sorted_to,
                            uint32_t rec, uint8_t child_count) {
  put_node_at(l, l->n++, first, count, level, cell, sorted_to, rec,
              child_count);
}

rt_code_t rt_nodes_push(nodes_t *l, uint32_t first, uint32_t count,
                        uint8_t level, uint64_t cell, uint8_t sorted_to,
                        rt_error_t *err) {
  rt_code_t rc = rt_nodes_reserve(l, 1, err);
  if (rc == RT_EOK)
    put_node(l, first, count, level, cell, sorted_to, RT_NO_REC, 0);
  return rc;
}

void rt_nodes_free(nodes_t *l) {
  free(l->first), free(l->count), free(l->child_first);
  free(l->child_count), free(l->level), free(l->sorted_to), free(l->cell);
  free(l->rec);
  memset(l, 0, sizeof(*l));
}

/* Gives node i the subtree below it from record r of the build's subtree
 * records (or RT_REC_DEVICE): where its children's records are, and how
 * many. */
static void take_record(rt_build_t *b, uint32_t i, uint32_t r) {
  nodes_t *nodes = &b->nodes;
  nodes->rec[i] = r;
  if (!rt_has_rec(r))
    return;
  const uint32_t *p = b->sub->rec + RT_REC_UINTS * (size_t)r;
  uint32_t children = p[RT_REC_META] >> RT_REC_COUNT_SHIFT;
  /* A segment is a node that splits, so its record has children; should
   * one have none, the device finds them. */
  nodes->rec[i] = children ? p[RT_REC_CHILD] : RT_NO_REC;
  nodes->child_count[i] = (uint8_t)children;
}

/* Sorts the j long nodes (over e->local_max pairs) [nb[i], nb[i] + nc[i])
 * of level m, sorted to m, by radix passes over the device, and sets
 * *sorted_to to the level they are sorted to then. The levels just below m
 * where no node's keys vary (a tight cluster stays in one cell for several
 * levels) are skipped: the passes start at the first level that varies in
 * some node, and go as deep as the largest needs from there. */
static rt_code_t refine_long(rt_engine_t *e, rt_build_t *b, const uint32_t *nb,
                             const uint32_t *nc, uint32_t j, unsigned m,
                             uint32_t need_max, uint8_t *sorted_to,
                             rt_error_t *err) {
  const unsigned w = b->dbits, depth = b->depth; /* w: key bits a level */
  uint64_t vary;
  rt_code_t rc = rt_varying_bits(e, nb, nc, j, &vary, err);
  if (rc != RT_EOK)
    return rc;
  if (vary == 0) { /* every node holds one key: sorted all the way */
    *sorted_to = (uint8_t)depth;
    return RT_EOK;
  }
  /* The highest varying bit lies in the digit of level top + 1; the keys
   * are the same down to level top, which is at least m. */
  unsigned top = depth - 1 - (63 - (unsigned)__builtin_clzll(vary)) / w;
  if (top < m) /* cannot happen: a node's keys share its level-m prefix */
    top = m;
  unsigned k = rt_levels_needed(need_max, b->opt->leaf_size, depth - top, w);
  *sorted_to = (uint8_t)(top + k);
  return rt_sort_segments(e, nb, nc, j, w * (depth - top - k),
                          w * (depth - top), 0, err);
}

/* Sorts short nodes of level m whole in cache: the n_sub first of
 * (lb, lc), nodes lid, emit their subtrees too (rt_sort_subtree), and get
 * their records; the n_mid after them (past RT_SUBTREE_MAX pairs) are
 * only sorted, by key under either order, and split level by level on the
 * device or walked (walk_level), since one work-item's sort and walk of a
 * long node would leave the other compute units idle. The sort takes the
 * levels the largest node needs, need_max pairs, and some more first. */
static rt_code_t refine_short(rt_engine_t *e, rt_build_t *b, const uint32_t *lb,
                              const uint32_t *lc, const uint32_t *lid,
                              uint32_t n_sub, uint32_t n_mid, unsigned m,
                              uint32_t need_max, rt_error_t *err) {
  const unsigned w = b->dbits, depth = b->depth;
  unsigned k = rt_levels_needed(need_max, b->opt->leaf_size, depth - m, w);
  /* As many key bits past the tree's as RT_LOCAL_EXTRA_LEVELS full levels
   * would hold. */
  unsigned extra = (RT_DIMS * RT_LOCAL_EXTRA_LEVELS + w - 1) / w;
  if (m + k + extra > depth)
    extra = depth - m - k;
  const unsigned lo = w * (depth - m - k - extra), hi = w * (depth - m);
  rt_code_t rc = RT_EOK;
  e->long_sorted_whole += n_mid;
  if (n_mid > 0)
    rc = rt_sort_local(e, lb + n_sub, lc + n_sub, n_mid, lo, hi, err);
  if (rc != RT_EOK || n_sub == 0)
    return rc;
  uint32_t *rec = malloc(sizeof(uint32_t) * n_sub);
  if (rec == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory");
  if ((rc = rt_sort_subtree(e, b, lb, lc, n_sub, m, lo, hi, 0, rec, err)) ==
      RT_EOK)
    for (uint32_t x = 0; x < n_sub; x++)
      take_record(b, lid[x], rec[x]);
  free(rec);
  return rc;
}

/* Sorts the split nodes [ls, le) of level m whose pairs are sorted only to
 * level m: short ones whole in cache, long ones by the levels they need at
 * least, over the whole device. */
static rt_code_t refine_level(rt_engine_t *e, rt_build_t *b, uint32_t ls,
                              uint32_t le, unsigned m, rt_error_t *err) {
  nodes_t *nodes = &b->nodes;
  const uint32_t leaf_size = b->opt->leaf_size;
  const int index = b->opt->leaf_order == RT_LEAF_ORDER_INDEX;
  /* Under either order (under index, a node past RT_SUBTREE_MAX is sorted
   * whole by key and walked, and its leaves are put back in index order
   * after, leaves.c). */
  const uint32_t local_max = e->local_max;
  uint32_t n_need = 0, long_max = 0, short_max = 0;
  for (uint32_t i = ls; i < le; i++)
    if (nodes->count[i] > leaf_size && nodes->sorted_to[i] == m) {
      n_need++;
      uint32_t *most = nodes->count[i] > local_max ? &long_max : &short_max;
      if (nodes->count[i] > *most)
        *most = nodes->count[i];
    }
  if (n_need == 0)
    return RT_EOK;
  /* Five arrays of n_need in one allocation: the long nodes' (nb, nc),
   * the short ones' (lb, lc, lid). No pointer is formed into it before it
   * is known to exist. */
  uint32_t *nb = malloc(5 * sizeof(uint32_t) * (size_t)n_need);
  if (nb == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory");
  uint32_t *nc = nb + n_need, *lb = nc + n_need, *lc = lb + n_need;
  uint32_t *lid = lc + n_need;
  uint32_t j = 0, jl = 0, n_mid = 0;
  /* Short nodes: those for a subtree from the front of (lb, lc, lid), the
   * longer ones from the back (refine_short). */
  for (uint32_t i = ls; i < le; i++)
    if (nodes->count[i] > leaf_size && nodes->sorted_to[i] == m) {
      if (nodes->count[i] <= local_max) {
        uint32_t x =
            nodes->count[i] <= RT_SUBTREE_MAX ? jl++ : n_need - ++n_mid;
        lid[x] = i;
        lb[x] = nodes->first[i];
        lc[x] = nodes->count[i];
        /* Under index only the subtree's walk leaves index order; a
         * longer node is in key order, and so will be its leaves, which
         * the leaf stage puts back in index order (leaves.c). */
        nodes->sorted_to[i] = index && nodes->count[i] <= RT_SUBTREE_MAX
                                  ? RT_SORTED_TREE
                                  : (uint8_t)b->depth;
      } else {
        nb[j] = nodes->first[i];
        nc[j++] = nodes->count[i];
      }
    }
  double t0 = rt_now_s();
  uint8_t long_to = 0;
  rt_code_t rc = RT_EOK;
  if (j > 0 &&
      (rc = refine_long(e, b, nb, nc, j, m, long_max, &long_to, err)) == RT_EOK)
    for (uint32_t i = ls; i < le; i++)
      if (nodes->count[i] > leaf_size && nodes->count[i] > local_max &&
          nodes->sorted_to[i] == m)
        nodes->sorted_to[i] = long_to;
  if (rc == RT_EOK && jl + n_mid > 0) {
    /* The longer ones after the others, in any order. */
    memmove(lb + jl, lb + n_need - n_mid, sizeof(uint32_t) * n_mid);
    memmove(lc + jl, lc + n_need - n_mid, sizeof(uint32_t) * n_mid);
    rc = refine_short(e, b, lb, lc, lid, jl, n_mid, m, short_max, err);
  }
  free(nb);
  if (rc == RT_EOK)
    rc = rt_finish(e, err);
  b->refine_s += rt_now_s() - t0;
  return rc;
}

/* Whether node i is in full key order already (a node the local sort took
 * whole or one below it, or from a long node's passes; under index, only
 * the first kind, past RT_SUBTREE_MAX rays), splits, has no record yet and is
 * no longer than the local sort takes. A walk of sorted pairs reads each key
 * about once, so one work-item walking a long node costs less than the launch a
 * level it saves (1M clustered rays: sort and tree phases 0.91x with nodes up
 * to the local sort's limit walked rather than up to RT_SUBTREE_MAX, 11
 * alternating rounds; 4M 0.99x). */
static int walk_candidate(const rt_engine_t *e, const rt_build_t *b,
                          uint32_t i) {
  const nodes_t *nodes = &b->nodes;
  /* Measured on a CPU only: elsewhere one work-item's walk of a long node
   * may cost more, so only nodes that fit a subtree. */
  const uint32_t most = e->dev.is_gpu ? RT_SUBTREE_MAX : e->local_max;
  return nodes->count[i] > b->opt->leaf_size && nodes->count[i] <= most &&
         nodes->sorted_to[i] == b->depth && nodes->rec[i] == RT_NO_REC;
}

/* Walks the candidates among [ls, le), level m, for their subtrees
 * (rt_sort_subtree, sorted: no sort again), so that the levels below them
 * need no launch each. Under leaf_order = index too: the candidates are in
 * key order (refine_level), and their leaves are put back in index order
 * by the leaf stage. */
static rt_code_t walk_level(rt_engine_t *e, rt_build_t *b, uint32_t ls,
                            uint32_t le, unsigned m, rt_error_t *err) {
  uint32_t n = 0;
  for (uint32_t i = ls; i < le; i++)
    n += walk_candidate(e, b, i);
  if (n == 0)
    return RT_EOK;
  /* Four arrays of n in one allocation, carved once it exists. */
  uint32_t *ids = malloc(4 * sizeof(uint32_t) * (size_t)n);
  if (ids == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory");
  uint32_t *begin = ids + n, *count = begin + n, *rec = count + n, x = 0;
  for (uint32_t i = ls; i < le; i++)
    if (walk_candidate(e, b, i)) {
      ids[x] = i;
      begin[x] = b->nodes.first[i];
      count[x++] = b->nodes.count[i];
    }
  double t0 = rt_now_s();
  rt_code_t rc = rt_sort_subtree(e, b, begin, count, n, m, 0, 0, 1, rec, err);
  for (x = 0; rc == RT_EOK && x < n; x++)
    take_record(b, ids[x], rec[x]);
  free(ids);
  b->refine_s += rt_now_s() - t0;
  return rc;
}

/* Finds on the device the children of the n_dev split nodes among [ls, le)
 * of level m that have no subtree record: the runs of equal key prefix
 * (kernels/tree.cl). Fills *slots_out with per-parent slots (first, then
 * counts, 2^dbits each, in scratch) and *n_children with the non-empty
 * ones. */
static rt_code_t device_children(rt_engine_t *e, rt_build_t *b, uint32_t ls,
                                 uint32_t le, unsigned m, uint32_t n_dev,
                                 const uint32_t **slots_out,
                                 uint32_t *n_children, rt_error_t *err) {
  nodes_t *nodes = &b->nodes;
  const uint32_t leaf_size = b->opt->leaf_size, per = 1u << b->dbits;
  const size_t slots = per * (size_t)n_dev;
  /* One region for this level: parents out, then child slots back. */
  uint32_t *sc = rt_scratch(e, 2 * slots, err), j = 0;
  if (sc == NULL)
    return RT_EOUT_OF_MEMORY;
  uint32_t *pf = sc, *pc = sc + n_dev;
  for (uint32_t i = ls; i < le; i++)
    if (nodes->count[i] > leaf_size && !rt_has_rec(nodes->rec[i])) {
      pf[j] = nodes->first[i];
      pc[j++] = nodes->count[i];
    }
  cl_uint chunk;
  uint32_t items = rt_task_items(e, n_dev, &chunk);
  rt_code_t rc;
  if ((rc = rt_upload(e, RT_BUF_seg_begin, pf, 4 * (size_t)n_dev, err)) ||
      (rc = rt_upload(e, RT_BUF_seg_count, pc, 4 * (size_t)n_dev, err)) ||
      (rc = rt_device_reserve(&e->dev, RT_BUF_slot_first, 4 * slots, err)) ||
      (rc = rt_device_reserve(&e->dev, RT_BUF_slot_count, 4 * slots, err)))
    return rc;
  rt_args_t a = rt_args(e, RT_K_rt_tree_children);
  rt_arg_buf(&a, RT_BUF_keys);
  rt_arg_buf(&a, RT_BUF_seg_begin);
  rt_arg_buf(&a, RT_BUF_seg_count);
  rt_arg_u32(&a, n_dev);
  rt_arg_u32(&a, chunk);
  rt_arg_u32(&a, b->dbits * (b->depth - m - 1));
  rt_arg_u32(&a, per);
  rt_arg_buf(&a, RT_BUF_slot_first);
  rt_arg_buf(&a, RT_BUF_slot_count);
  uint32_t *sf = sc, *scnt = sc + slots;
  if ((rc = rt_args_done(&a, err)) ||
      (rc = rt_launch(e, RT_K_rt_tree_children, items, err)) ||
      (rc = rt_download(e, RT_BUF_slot_first, 0, sf, 4 * slots, err)) ||
      (rc = rt_download(e, RT_BUF_slot_count, 0, scnt, 4 * slots, err)))
    return rc;
  for (size_t x = 0; x < slots; x++)
    *n_children += scnt[x] != 0;
  *slots_out = sc;
  return RT_EOK;
}

/* As device_children, for a level m above the first sort's depth when the
 * keys stage counted that sort (b->starts_bits): the children of every
 * split node of the level are ranges of its digits, whose starts the sort
 * left in e->first_starts, so the host reads them with no launch (each
 * launch and wait of a CPU device's queue costs 60-75 us, a twentieth of
 * a 64K-ray build). A node at level m holds the digits of an aligned
 * block of 2^(dbits * (first_levels - m)); the digit of its first pair is
 * the last whose start is at most its first. */
static rt_code_t first_sort_children(rt_engine_t *e, rt_build_t *b, uint32_t ls,
                                     uint32_t le, unsigned m, uint32_t n_dev,
                                     const uint32_t **slots_out,
                                     uint32_t *n_children, rt_error_t *err) {
  const nodes_t *nodes = &b->nodes;
  const uint32_t leaf_size = b->opt->leaf_size, per = 1u << b->dbits;
  const size_t slots = per * (size_t)n_dev;
  uint32_t *sc = rt_scratch(e, 2 * slots, err);
  if (sc == NULL)
    return RT_EOUT_OF_MEMORY;
  const uint32_t *start = e->first_starts;
  const uint32_t digits = 1u << b->starts_bits;
  const unsigned below = b->dbits * (b->first_levels - m - 1);
  uint32_t *sf = sc, *scnt = sc + slots, j = 0;
  for (uint32_t i = ls; i < le; i++) {
    if (nodes->count[i] <= leaf_size || rt_has_rec(nodes->rec[i]))
      continue;
    uint32_t lo = 0, hi = digits; /* the last digit starting at or before */
    while (hi - lo > 1) {
      uint32_t mid = lo + (hi - lo) / 2;
      if (start[mid] <= nodes->first[i])
        lo = mid;
      else
        hi = mid;
    }
    const uint32_t block = lo >> (below + b->dbits) << (below + b->dbits);
    for (uint32_t d = 0; d < per; d++) {
      uint32_t from = block + (d << below), to = from + (1u << below);
      sf[per * (size_t)j + d] = start[from];
      scnt[per * (size_t)j + d] = start[to] - start[from];
      *n_children += start[to] != start[from];
    }
    j++;
  }
  e->levels_from_starts++;
  *slots_out = sc;
  return RT_EOK;
}

/* One share of a level's numbering: the children of the split parents
 * [from, to) of level m, written where each parent's child_first says;
 * `j` counts the parents before `from` whose children came from the
 * device (their slots, per a parent, in sf and scnt). */
typedef struct {
  const rt_build_t *b;
  nodes_t nodes; /* a copy of the header: the arrays are shared */
  const uint32_t *sf, *scnt;
  uint32_t from, to, j;
  unsigned m;
} numbering_t;

static void number_children(const numbering_t *w) {
  const rt_build_t *b = w->b;
  nodes_t nodes = w->nodes;
  const uint32_t leaf_size = b->opt->leaf_size, per = 1u << b->dbits;
  const uint32_t *rec = b->sub->rec;
  const uint8_t level = (uint8_t)(w->m + 1);
  /* The children's records of a parent lie together, but those of one
   * parent and the next apart (each region is emitted depth first): fetch
   * them this many parents ahead. */
  const uint32_t ahead = 16;
  for (uint32_t i = w->from, j = w->j; i < w->to; i++) {
    if (i + ahead < w->to && rt_has_rec(nodes.rec[i + ahead])) {
      const uint32_t *p = rec + RT_REC_UINTS * (size_t)nodes.rec[i + ahead];
      for (uint32_t c = 0; c < nodes.child_count[i + ahead]; c += 4)
        __builtin_prefetch(p + RT_REC_UINTS * (size_t)c);
    }
    if (nodes.count[i] <= leaf_size)
      continue;
    uint32_t at = nodes.child_first[i];
    const uint64_t cell = nodes.cell[i] << 5;
    const uint8_t sorted_to = nodes.sorted_to[i];
    if (rt_has_rec(nodes.rec[i])) {
      const uint32_t c0 = nodes.rec[i], cn = nodes.child_count[i];
      for (uint32_t c = c0; c < c0 + cn; c++) {
        const uint32_t *x = rec + RT_REC_UINTS * (size_t)c;
        uint32_t meta = x[RT_REC_META], below = meta >> RT_REC_COUNT_SHIFT;
        put_node_at(&nodes, at++, x[RT_REC_FIRST], x[RT_REC_COUNT], level,
                    cell | b->full_digit[meta & 0xff], sorted_to,
                    below ? x[RT_REC_CHILD] : RT_NO_REC, (uint8_t)below);
      }
      continue;
    }
    const uint32_t *f = w->sf + per * (size_t)j, *c = w->scnt + per * (size_t)j;
    /* Key digits and the contract's 5-bit digits are in the same order. */
    for (uint32_t d = 0; d < per; d++)
      if (c[d] != 0)
        put_node_at(&nodes, at++, f[d], c[d], level, cell | b->full_digit[d],
                    sorted_to, nodes.rec[i], 0);
    j++;
  }
}

static void *number_children_thread(void *w) {
  number_children(w);
  return NULL;
}

/* Appends the children of the split nodes among [ls, le) of level m,
 * breadth-first: parents in order, digits in order. A parent with a
 * subtree record has its children there; the others' are found on the
 * device. Each parent's first child is known first, so that a level of
 * e->number_apart children or more (RT_NUMBER_APART) is numbered by two
 * threads, each a half of them: the copy is bound by memory, and the
 * queue's threads sleep meanwhile. */
static rt_code_t split_level(rt_engine_t *e, rt_build_t *b, uint32_t ls,
                             uint32_t le, unsigned m, rt_error_t *err) {
  nodes_t *nodes = &b->nodes;
  const uint32_t leaf_size = b->opt->leaf_size, per = 1u << b->dbits;
  uint32_t n_dev = 0, n_children = 0;
  for (uint32_t i = ls; i < le; i++)
    if (nodes->count[i] > leaf_size) {
      if (!rt_has_rec(nodes->rec[i]))
        n_dev++;
      else
        n_children += nodes->child_count[i];
    }
  const uint32_t *slots = NULL;
  rt_code_t rc;
  if (n_dev > 0 && m < b->first_levels && b->starts_bits > 0)
    rc = first_sort_children(e, b, ls, le, m, n_dev, &slots, &n_children, err);
  else if (n_dev > 0)
    rc = device_children(e, b, ls, le, m, n_dev, &slots, &n_children, err);
  else
    rc = RT_EOK;
  if (rc != RT_EOK)
    return rc;
  if ((rc = rt_nodes_reserve(nodes, n_children, err)) != RT_EOK)
    return rc;
  const uint32_t *sf = slots, *scnt = slots + per * (size_t)n_dev;
  /* Each parent's first child and count, and where the second half of
   * the children begins: at parent `mid`, after j_mid device parents. */
  const uint32_t base = nodes->n;
  uint32_t at = base, mid = le, j_mid = 0;
  for (uint32_t i = ls, j = 0; i < le; i++) {
    if (nodes->count[i] <= leaf_size)
      continue;
    if (mid == le && at - base >= n_children / 2)
      mid = i, j_mid = j;
    nodes->child_first[i] = at;
    if (!rt_has_rec(nodes->rec[i])) {
      const uint32_t *c = scnt + per * (size_t)j++;
      uint32_t k = 0;
      for (uint32_t d = 0; d < per; d++)
        k += c[d] != 0;
      nodes->child_count[i] = (uint8_t)k;
    }
    at += nodes->child_count[i];
  }
  numbering_t first = {b, *nodes, sf, scnt, ls, mid, 0, m};
  numbering_t second = {b, *nodes, sf, scnt, mid, le, j_mid, m};
  pthread_t helper;
  const int apart =
      n_children >= e->number_apart &&
      pthread_create(&helper, NULL, number_children_thread, &second) == 0;
  e->levels_apart += apart;
  first.to = apart ? mid : le;
  number_children(&first);
  if (apart)
    pthread_join(helper, NULL);
  nodes->n = at;
  return RT_EOK;
}

/* The roots, one a face over the sorted pairs, then every level below:
 * the node array is its own queue. Leaves every split node's pairs sorted
 * by the key prefix of its children. */
rt_code_t rt_stage_tree(rt_engine_t *e, rt_build_t *b, rt_error_t *err) {
  nodes_t *nodes = &b->nodes;
  rt_code_t rc;
  uint32_t offset = 0;
  for (uint32_t f = 0; f < RT_ROOTS; f++) {
    if ((rc = rt_nodes_push(nodes, offset, b->totals[f], 0, f,
                            (uint8_t)b->first_levels, err)) != RT_EOK)
      return rc;
    offset += b->totals[f];
  }
  uint32_t ls = 0, le = nodes->n;
  b->level_start[0] = 0;
  unsigned m;
  for (m = 0; m < b->depth; m++) {
    uint32_t n_par = 0;
    for (uint32_t i = ls; i < le; i++)
      n_par += nodes->count[i] > b->opt->leaf_size;
    if (n_par == 0)
      break;
    if ((rc = refine_level(e, b, ls, le, m, err)) != RT_EOK ||
        (rc = walk_level(e, b, ls, le, m, err)) != RT_EOK ||
        (rc = split_level(e, b, ls, le, m, err)) != RT_EOK)
      return rc;
    ls = le;
    le = nodes->n;
    b->level_start[m + 1] = ls;
  }
  for (unsigned l = m + 1; l <= b->depth + 1; l++)
    b->level_start[l] = nodes->n;
  return RT_EOK;
}
