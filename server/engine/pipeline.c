/* The device pipeline that builds one tree (docs/ALGORITHM.md, "The device
 * path"): classify, reduce root bounds, exact keys, a radix sort of only the
 * key bits the tree needs, the tree level by level (refining by more key
 * bits only the nodes that must split further), a final sort inside each
 * leaf, and node bounds when asked for. Each stage is one call; this file
 * only orders them, times them and assembles the output. */
#include <stdlib.h>
#include <string.h>

#include "proto/util.h"
#include "server/engine/classify.h"
#include "server/engine/contract.h"
#include "server/engine/launch.h"
#include "server/engine/leaves.h"
#include "server/engine/node_bounds.h"
#include "server/engine/sort.h"
#include "server/engine/state.h"
#include "server/engine/tree_stage.h"
#include "server/engine/tuning.h"

/* Moves the nodes and the invalid rays (sorted last, in index order) into
 * out, and the leaves when asked for: only counted, with room made, where
 * fill_leaves_later (rt_fill_leaves once perm's copy is under way); perm
 * comes last (place_perm). */
static rt_code_t output(rt_engine_t *e, rt_build_t *b, int fill_leaves_later,
                        rt_tree_t *out, rt_error_t *err) {
  uint32_t n_invalid = b->totals[RT_CNT_INVALID], n_valid = b->n - n_invalid;
  rt_code_t rc;
  out->n_rays = b->n;
  out->n_valid = n_valid;
  if (b->opt->invalid == RT_INVALID_SEPARATE) {
    out->n_invalid = n_invalid;
    out->invalid = malloc(4 * (size_t)(n_invalid ? n_invalid : 1));
    if (out->invalid == NULL)
      return rt_set_error(err, RT_EOUT_OF_MEMORY,
                          "out of host memory for the invalid rays");
    if ((rc = rt_download(e, RT_BUF_vals, 4 * (size_t)n_valid, out->invalid,
                          4 * (size_t)n_invalid, err)) != RT_EOK)
      return rc;
  }
  nodes_t *nodes = &b->nodes;
  out->depth = nodes->level[nodes->n - 1];
  out->n_nodes = nodes->n;
  out->first = nodes->first;
  out->count = nodes->count;
  out->child_first = nodes->child_first;
  out->child_count = nodes->child_count;
  out->level = nodes->level;
  out->cell = nodes->cell;
  free(nodes->sorted_to);
  free(nodes->rec);
  memset(nodes, 0, sizeof(*nodes));
  if (!(b->opt->want & RT_WANT_LEAVES))
    return RT_EOK;
  if (fill_leaves_later)
    return rt_count_leaves(out, err);
  return rt_collect_leaves(out, err);
}

/* Where perm goes: the caller's memory where `place` gives it, once
 * every other array of the tree is final, so that the caller can tell
 * whether the whole answer fits before anything of its is written; else
 * memory of the tree's own. perm_out is the caller's memory, or NULL. */
static uint32_t *perm_room(rt_tree_t *out, rt_perm_place_fn place, void *ctx,
                           uint32_t **perm_out) {
  *perm_out = place != NULL ? place(ctx, out) : NULL;
  if (*perm_out != NULL)
    return *perm_out;
  return malloc(4 * (size_t)(out->n_valid ? out->n_valid : 1));
}

/* The sorted rays into perm, the last array; with `started` the copy is
 * only started (rt_finish waits for it, rt_download_done checks it). */
static rt_code_t place_perm(rt_engine_t *e, rt_tree_t *out,
                            rt_perm_place_fn place, void *ctx,
                            cl_event *started, uint32_t **perm_out,
                            rt_error_t *err) {
  uint32_t *p = perm_room(out, place, ctx, perm_out);
  if (p == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory for perm");
  out->perm = p;
  const size_t bytes = 4 * (size_t)out->n_valid;
  if (started != NULL)
    return rt_download_start(e, RT_BUF_vals, 0, p, bytes, started, err);
  return rt_download(e, RT_BUF_vals, 0, p, bytes, err);
}

/* Node bounds, only when asked for. */
static rt_code_t node_bounds(rt_engine_t *e, rt_build_t *b, rt_tree_t *out,
                             rt_error_t *err) {
  if (!(b->opt->want & RT_WANT_NODE_BOUNDS))
    return RT_EOK;
  out->node_bounds = malloc(sizeof(float) * RT_BOX_FLOATS * b->nodes.n);
  if (out->node_bounds == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY,
                        "out of host memory for node bounds");
  return rt_stage_node_bounds(e, b, out->node_bounds, err);
}

/* output, then perm where `place` says. The walk for the leaves and perm's
 * copy read memory the other does not write, so the walk of a tree of
 * RT_WALK_MEANWHILE nodes or more runs while a thread of the queue copies
 * (4M area-light rays: 2.4 ms each); a smaller one is not worth the round
 * trip to the queue's thread (60-75 us). It needs the node arrays, so only
 * when they are kept. *perm_copied is that copy while it runs: the
 * caller's error path waits for it and releases it. */
static rt_code_t output_and_perm(rt_engine_t *e, rt_build_t *b,
                                 rt_perm_place_fn place, void *ctx,
                                 rt_tree_t *out, uint32_t **perm,
                                 cl_event *perm_copied, rt_error_t *err) {
  const unsigned want = b->opt->want;
  const int walk_meanwhile = (want & RT_WANT_LEAVES) &&
                             (want & RT_WANT_NODES) &&
                             b->nodes.n >= RT_WALK_MEANWHILE;
  rt_code_t rc = output(e, b, walk_meanwhile, out, err);
  if (rc != RT_EOK)
    return rc;
  rt_tree_keep_wanted(out, want);
  rc = place_perm(e, out, place, ctx, walk_meanwhile ? perm_copied : NULL, perm,
                  err);
  if (rc != RT_EOK || !walk_meanwhile)
    return rc;
  rt_fill_leaves(out);
  if ((rc = rt_finish(e, err)) != RT_EOK)
    return rc;
  return rt_download_done(perm_copied, err);
}

rt_code_t rt_engine_build(rt_engine_t *e, const rt_batch_t *batch,
                          const rt_options_t *opt, rt_tree_t *out,
                          rt_error_t *err) {
  return rt_engine_build_into(e, batch, opt, NULL, NULL, out, err);
}

/* The host path, its perm then copied where `place` says. */
static rt_code_t host_build_into(const rt_batch_t *batch,
                                 const rt_options_t *opt,
                                 rt_perm_place_fn place, void *ctx,
                                 rt_tree_t *out, rt_error_t *err) {
  rt_code_t rc = rt_host_build(batch, opt, out, err);
  if (rc != RT_EOK || place == NULL)
    return rc;
  uint32_t *own = out->perm, *p;
  out->perm = NULL; /* as place_perm shows the tree */
  if ((p = place(ctx, out)) != NULL) {
    memcpy(p, own, 4 * (size_t)out->n_valid);
    free(own);
    own = p;
  }
  out->perm = own;
  return RT_EOK;
}

rt_code_t rt_engine_build_into(rt_engine_t *e, const rt_batch_t *batch,
                               const rt_options_t *opt, rt_perm_place_fn place,
                               void *ctx, rt_tree_t *out, rt_error_t *err) {
  if (e->host_max > 0 && batch != NULL && batch->n <= e->host_max) {
    e->host_builds++;
    return host_build_into(batch, opt, place, ctx, out, err);
  }
  uint32_t *perm = NULL;       /* the caller's, once placed */
  cl_event perm_copied = NULL; /* perm's copy, while it runs */
  double t_start = rt_now_s(), t = t_start;
  rt_timings_t *tm = &out->timings;
  memset(out, 0, sizeof(*out));
  rt_code_t rc = rt_build_check(batch, opt, err);
  if (rc != RT_EOK)
    return rc;
  rt_build_t b = {.batch = batch,
                  .opt = opt,
                  .n = (uint32_t)batch->n,
                  .depth = opt->max_depth,
                  .sub = &e->sub};
  e->sub.n = 0;
  b.stride = b.n ? b.n : 1;
  b.items = rt_ray_items(e, b.n);
  /* Chunks are whole groups of 8 rays (the kernels' vector width). */
  b.chunk = ((b.n + b.items - 1) / b.items + 7) / 8 * 8;

  /* Classify with the root bounds' reduction, then the keys, which read
   * the bounds on the device. A batch of up to RT_OVERLAP_MAX rays, whose
   * launches cost about as much as its work, gets no wait between them,
   * and its keys' time counts under classify; a longer one waits, so that
   * the two phases are timed apart. tm->bounds stays 0: the reduction is
   * classify's last work-item, or a launch within its time. */
  const int overlap = b.n <= RT_OVERLAP_MAX;
  RT_TRY(rt_stage_classify(e, &b, err));
  if (!overlap) {
    /* The host has the totals before the keys: the keys may count the
     * first sort's digits (rt_plan_first_sort). */
    RT_TRY(rt_finish(e, err));
    tm->classify = rt_lap_s(&t);
    RT_TRY(rt_stage_root_bounds(e, &b, out->root_bounds, err));
    rt_plan_first_sort(e, &b, 1);
  }
  RT_TRY(rt_stage_keys(e, &b, err));
  if (overlap) {
    RT_TRY(rt_stage_root_bounds(e, &b, out->root_bounds, err));
    rt_plan_first_sort(e, &b, 0); /* the keys ran: they counted nothing */
  } else
    RT_TRY(rt_finish(e, err));
  *(overlap ? &tm->classify : &tm->keys) = rt_lap_s(&t);
  RT_TRY(rt_stage_first_sort(e, &b, err));
  tm->sort = rt_lap_s(&t);
  /* The sorts inside the tree stage count as sorting. */
  RT_TRY(rt_stage_tree(e, &b, err));
  RT_TRY(rt_stage_sort_leaves(e, &b, err));
  RT_TRY(rt_finish(e, err));
  tm->tree = rt_lap_s(&t) - b.refine_s;
  tm->sort += b.refine_s;
  RT_TRY(node_bounds(e, &b, out, err));
  tm->node_bounds = rt_lap_s(&t);
  RT_TRY(output_and_perm(e, &b, place, ctx, out, &perm, &perm_copied, err));
  tm->output = rt_lap_s(&t);
  tm->total = t - t_start;
  return RT_EOK;

error:
  clFinish(e->dev.queue);
  if (perm_copied != NULL)
    clReleaseEvent(perm_copied);
  rt_nodes_free(&b.nodes);
  if (perm != NULL && out->perm == perm)
    out->perm = NULL; /* the caller's */
  rt_tree_free(out);
  return rc;
}
