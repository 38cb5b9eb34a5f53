/* Stage 6 of the device path, only when node bounds are asked for (SPEC
 * section 7; kernels/node_bounds.cl): leaves from their rays' point
 * records, then each level's internal nodes from their children, bottom
 * up; then u, v widened. */
#include <stdlib.h>

#include "server/engine/launch.h"
#include "server/engine/node_bounds.h"
#include "server/engine/state.h"

/* The node arrays the kernels read, and the leaves' ids (n_leaf of them). */
static rt_code_t upload_nodes(rt_engine_t *e, const nodes_t *nodes,
                              const uint32_t *leaf, uint32_t n_leaf,
                              rt_error_t *err) {
  size_t nn = nodes->n;
  rt_code_t rc;
  if ((rc = rt_upload(e, RT_BUF_node_first, nodes->first, 4 * nn, err)) ||
      (rc = rt_upload(e, RT_BUF_node_count, nodes->count, 4 * nn, err)) ||
      (rc = rt_upload(e, RT_BUF_node_child_first, nodes->child_first, 4 * nn,
                      err)) ||
      (rc = rt_upload(e, RT_BUF_node_child_count, nodes->child_count, nn,
                      err)) ||
      (rc = rt_upload(e, RT_BUF_leaf_ids, leaf, 4 * (size_t)n_leaf, err)))
    return rc;
  return rt_device_reserve(&e->dev, RT_BUF_box,
                           sizeof(float) * RT_BOX_FLOATS * nn, err);
}

static rt_code_t leaf_bounds(rt_engine_t *e, uint32_t n_leaf, rt_error_t *err) {
  cl_uint chunk;
  uint32_t items = rt_task_items(e, n_leaf, &chunk);
  rt_args_t a = rt_args(e, RT_K_rt_leaf_bounds);
  rt_arg_buf(&a, RT_BUF_records);
  rt_arg_buf(&a, RT_BUF_vals);
  rt_arg_buf(&a, RT_BUF_node_first);
  rt_arg_buf(&a, RT_BUF_node_count);
  rt_arg_buf(&a, RT_BUF_leaf_ids);
  rt_arg_u32(&a, n_leaf);
  rt_arg_u32(&a, chunk);
  rt_arg_buf(&a, RT_BUF_box);
  rt_code_t rc = rt_args_done(&a, err);
  return rc != RT_EOK ? rc : rt_launch(e, RT_K_rt_leaf_bounds, items, err);
}

/* The internal nodes among nodes [begin, end) of one level. */
static rt_code_t combine_level(rt_engine_t *e, uint32_t begin, uint32_t end,
                               rt_error_t *err) {
  cl_uint chunk;
  uint32_t items = rt_task_items(e, end - begin, &chunk);
  rt_args_t a = rt_args(e, RT_K_rt_combine_bounds);
  rt_arg_buf(&a, RT_BUF_node_child_first);
  rt_arg_buf(&a, RT_BUF_node_child_count);
  rt_arg_u32(&a, begin);
  rt_arg_u32(&a, end);
  rt_arg_u32(&a, chunk);
  rt_arg_buf(&a, RT_BUF_box);
  rt_code_t rc = rt_args_done(&a, err);
  return rc != RT_EOK ? rc : rt_launch(e, RT_K_rt_combine_bounds, items, err);
}

static rt_code_t widen(rt_engine_t *e, uint32_t n_nodes, rt_error_t *err) {
  cl_uint chunk;
  uint32_t items = rt_task_items(e, n_nodes, &chunk);
  rt_args_t a = rt_args(e, RT_K_rt_widen_bounds);
  rt_arg_buf(&a, RT_BUF_node_count);
  rt_arg_u32(&a, n_nodes);
  rt_arg_u32(&a, chunk);
  rt_arg_buf(&a, RT_BUF_box);
  rt_code_t rc = rt_args_done(&a, err);
  return rc != RT_EOK ? rc : rt_launch(e, RT_K_rt_widen_bounds, items, err);
}

rt_code_t rt_stage_node_bounds(rt_engine_t *e, const rt_build_t *b, float *out,
                               rt_error_t *err) {
  const nodes_t *nodes = &b->nodes;
  uint32_t *leaf = malloc(4 * (size_t)nodes->n), n_leaf = 0;
  if (leaf == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory");
  for (uint32_t i = 0; i < nodes->n; i++)
    if (nodes->child_count[i] == 0)
      leaf[n_leaf++] = i;
  rt_code_t rc;
  RT_TRY(upload_nodes(e, nodes, leaf, n_leaf, err));
  RT_TRY(leaf_bounds(e, n_leaf, err));
  for (unsigned l = b->depth + 1; l-- > 0;)
    if (b->level_start[l + 1] > b->level_start[l])
      RT_TRY(combine_level(e, b->level_start[l], b->level_start[l + 1], err));
  RT_TRY(widen(e, nodes->n, err));
  RT_TRY(rt_download(e, RT_BUF_box, 0, out,
                     sizeof(float) * RT_BOX_FLOATS * nodes->n, err));
error:
  free(leaf);
  return rc;
}
