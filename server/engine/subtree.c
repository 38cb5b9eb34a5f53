/* The in-cache sort that also emits the subtree below each segment
 * (kernels/subtree.cl; docs/ALGORITHM.md, section 3). One launch sorts
 * every short split node of a level and hands back the nodes of all the
 * levels below them, so the tree stage numbers them on the host with no
 * kernel launch, download or scan of keys a level. */
#include <stdlib.h>
#include <string.h>

#include "server/engine/launch.h"
#include "server/engine/sort.h"
#include "server/engine/state.h"
#include "server/engine/subtree.h"

void rt_subtrees_free(subtrees_t *s) {
  free(s->rec);
  memset(s, 0, sizeof(*s));
}

rt_code_t rt_subtrees_reserve(subtrees_t *s, size_t more, rt_error_t *err) {
  if (s->n + more <= s->cap)
    return RT_EOK;
  size_t cap = s->cap ? 2 * s->cap : 4096;
  if (cap < s->n + more)
    cap = s->n + more;
  uint32_t *p = realloc(s->rec, sizeof(uint32_t) * RT_REC_UINTS * cap);
  if (p == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY,
                        "out of host memory for the tree's nodes");
  /* Fault the new room in now, not record by record in a build. */
  memset(p + RT_REC_UINTS * s->cap, 0,
         sizeof(uint32_t) * RT_REC_UINTS * (cap - s->cap));
  s->rec = p;
  s->cap = cap;
  return RT_EOK;
}

/* The records a region for a node of n pairs at `level` gets. The
 * subtree has at most 1 + n + (depth - level) * (n / (leaf_size + 1)): its
 * own, a leaf per pair at most, and at each level split nodes that are
 * disjoint and hold over leaf_size pairs each. Past 2n + 64 (tiny leaves)
 * the region is cut there instead; a subtree that outgrows it takes the
 * device path (its region reports no records used). */
static uint32_t region_records(const rt_engine_t *e, const rt_build_t *b,
                               uint32_t n, unsigned level) {
  uint64_t most =
      1 + (uint64_t)n +
      (uint64_t)(b->depth - level) * (n / ((uint64_t)b->opt->leaf_size + 1));
  uint64_t cut = 2 * (uint64_t)n + 64;
  if (most > cut)
    most = cut;
  if (e->rec_cap_most && most > e->rec_cap_most)
    most = e->rec_cap_most;
  return (uint32_t)most;
}

/* Lays out the segments' regions: begin and cap, n_segs each. Returns the
 * records in all, or 0 when they would not fit a buffer (every region then
 * gets none, and the subtrees all take the device path). */
static uint64_t lay_regions(const rt_engine_t *e, const rt_build_t *b,
                            const uint32_t *count, uint32_t n_segs,
                            unsigned level, uint32_t *begin, uint32_t *cap) {
  uint64_t total = 0;
  for (uint32_t s = 0; s < n_segs; s++) {
    begin[s] = (uint32_t)total;
    cap[s] = region_records(e, b, count[s], level);
    total += cap[s];
    if (total > UINT32_MAX ||
        total * sizeof(uint32_t) * RT_REC_UINTS > e->dev.max_alloc) {
      memset(begin, 0, sizeof(uint32_t) * n_segs);
      memset(cap, 0, sizeof(uint32_t) * n_segs);
      return 0;
    }
  }
  return total;
}

/* Copies each region's records into b->sub, its child indices made
 * indices of b->sub, and sets rec[s]. */
static rt_code_t collect_regions(rt_engine_t *e, rt_build_t *b,
                                 const uint32_t *begin, const uint32_t *used,
                                 uint32_t n_segs, uint64_t total, uint32_t *rec,
                                 rt_error_t *err) {
  size_t all = 0;
  for (uint32_t s = 0; s < n_segs; s++)
    all += used[s];
  rt_code_t rc = rt_subtrees_reserve(b->sub, all, err);
  if (rc != RT_EOK)
    return rc;
  void *copy = NULL;
  const uint32_t *dev =
      all ? rt_view(e, RT_BUF_tree_rec,
                    sizeof(uint32_t) * RT_REC_UINTS * (size_t)total, &copy, err)
          : NULL;
  if (all && dev == NULL)
    return err->code;
  for (uint32_t s = 0; s < n_segs; s++) {
    rec[s] = RT_REC_DEVICE;
    if (used[s] == 0)
      continue;
    uint32_t base = (uint32_t)b->sub->n;
    uint32_t *to = b->sub->rec + RT_REC_UINTS * (size_t)base;
    memcpy(to, dev + RT_REC_UINTS * (size_t)begin[s],
           sizeof(uint32_t) * RT_REC_UINTS * used[s]);
    for (uint32_t r = 0; r < used[s]; r++, to += RT_REC_UINTS)
      if (to[RT_REC_META] >> RT_REC_COUNT_SHIFT)
        to[RT_REC_CHILD] += base;
    rec[s] = base;
    b->sub->n += used[s];
  }
  free(copy);
  return RT_EOK;
}

rt_code_t rt_sort_subtree(rt_engine_t *e, rt_build_t *b, const uint32_t *begin,
                          const uint32_t *count, uint32_t n_segs,
                          unsigned level, unsigned lo, unsigned hi, int sorted,
                          uint32_t *rec, rt_error_t *err) {
  uint32_t items;
  cl_uint chunk, stride;
  rt_code_t rc =
      rt_local_setup(e, begin, count, n_segs, &items, &chunk, &stride, err);
  if (rc != RT_EOK)
    return rc;
  uint32_t *rb = malloc(sizeof(uint32_t) * 3 * (size_t)n_segs);
  if (rb == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory");
  uint32_t *rcap = rb + n_segs, *used = rcap + n_segs;
  uint64_t total = lay_regions(e, b, count, n_segs, level, rb, rcap);
  rt_device_t *d = &e->dev;
  if ((rc = rt_upload(e, RT_BUF_tree_rec_begin, rb, 4 * (size_t)n_segs, err)) ||
      (rc = rt_upload(e, RT_BUF_tree_rec_cap, rcap, 4 * (size_t)n_segs, err)) ||
      (rc = rt_device_reserve(d, RT_BUF_tree_rec,
                              sizeof(uint32_t) * RT_REC_UINTS * total, err)) ||
      (rc =
           rt_device_reserve(d, RT_BUF_tree_rec_used, 4 * (size_t)n_segs, err)))
    goto done;
  rt_args_t a = rt_local_args(e, RT_K_rt_subtree, n_segs, chunk);
  rt_arg_u32(&a, level);
  rt_arg_u32(&a, b->depth);
  rt_arg_u32(&a, b->dbits);
  rt_arg_u32(&a, b->opt->leaf_size);
  /* Pairs sorted already are walked under either order (tree.c,
   * walk_level); else index order walks and moves, key order sorts. */
  rt_arg_u32(&a, sorted                                      ? RT_SUBTREE_WALK
                 : b->opt->leaf_order == RT_LEAF_ORDER_INDEX ? RT_SUBTREE_INDEX
                                                             : RT_SUBTREE_KEY);
  rt_arg_u32(&a, lo);
  rt_arg_u32(&a, hi);
  rt_arg_u32(&a, stride);
  rt_arg_buf(&a, RT_BUF_tree_rec);
  rt_arg_buf(&a, RT_BUF_tree_rec_begin);
  rt_arg_buf(&a, RT_BUF_tree_rec_cap);
  rt_arg_buf(&a, RT_BUF_tree_rec_used);
  if ((rc = rt_args_done(&a, err)) ||
      (rc = rt_launch(e, RT_K_rt_subtree, items, err)) ||
      (rc = rt_download(e, RT_BUF_tree_rec_used, 0, used, 4 * (size_t)n_segs,
                        err)))
    goto done;
  rc = collect_regions(e, b, rb, used, n_segs, total, rec, err);
done:
  free(rb);
  return rc;
}
