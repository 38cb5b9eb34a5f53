/* The last sort of the device path: the rays of every leaf in full key
 * order (SPEC section 5). A leaf whose pairs are already sorted down to
 * max_depth is left alone; the others are sorted whole, in cache when short
 * enough, else by radix passes over the device. */
#include <stdlib.h>

#include "pipeline.h"

/* Whether node i is a leaf whose pairs need sorting below its level. */
static int needs_sort(const nodes_t *nodes, uint32_t i, unsigned depth) {
  return nodes->child_count[i] == 0 && nodes->count[i] >= 2 &&
         nodes->sorted_to[i] < depth;
}

rt_code_t rt_stage_sort_leaves(rt_engine_t *e, rt_build_t *b, rt_error_t *err) {
  const nodes_t *nodes = &b->nodes;
  const unsigned depth = b->depth;
  uint32_t n_local = 0, n_big = 0;
  unsigned local_from = depth, big_from = depth;
  for (uint32_t i = 0; i < nodes->n; i++) {
    if (!needs_sort(nodes, i, depth))
      continue;
    int local = nodes->count[i] <= RT_LOCAL_MAX;
    unsigned *from = local ? &local_from : &big_from;
    *(local ? &n_local : &n_big) += 1;
    if (nodes->sorted_to[i] < *from)
      *from = nodes->sorted_to[i];
  }
  if (n_local + n_big == 0)
    return RT_EOK;
  uint32_t *lb = malloc(8 * (size_t)(n_local + n_big));
  if (lb == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory");
  uint32_t *lc = lb + n_local, *bb = lc + n_local, *bc = bb + n_big;
  uint32_t jl = 0, jb = 0;
  for (uint32_t i = 0; i < nodes->n; i++) {
    if (!needs_sort(nodes, i, depth))
      continue;
    if (nodes->count[i] <= RT_LOCAL_MAX) {
      lb[jl] = nodes->first[i];
      lc[jl++] = nodes->count[i];
    } else {
      bb[jb] = nodes->first[i];
      bc[jb++] = nodes->count[i];
    }
  }
  /* A leaf's pairs share their key above bit 5 * (depth - sorted_to), so
   * sorting from the lowest such bit of all leaves is a full sort of each. */
  rt_code_t rc = RT_EOK;
  if (n_big > 0)
    rc = rt_sort_segments(e, bb, bc, n_big, 0, 5 * (depth - big_from), 0, err);
  if (rc == RT_EOK && n_local > 0)
    rc = rt_sort_local(e, lb, lc, n_local, 5 * (depth - local_from),
                       5 * (depth - local_from), err);
  free(lb);
  return rc;
}
