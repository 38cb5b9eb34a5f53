/* rt_engine_warm: builds made up at start-up so that the first real build
 * is as fast as the tenth. PoCL compiles each kernel at its first enqueue,
 * and the resident buffers are allocated (and, on a CPU, touched) when they
 * first grow; both cost a cold first build several times a warm one. */
#include <stdlib.h>

#include "server/engine/state.h"
#include "server/engine/subtree.h"
#include "server/engine/tuning.h"

/* A splitmix64 step: the made-up batch is the same every time. */
static uint64_t next_random(uint64_t *s) {
  uint64_t z = (*s += 0x9e3779b97f4a7c15ULL);
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
  return z ^ (z >> 31);
}

/* A float in [-1, 1). */
static float signed_unit(uint64_t *s) {
  return (float)(next_random(s) >> 40) * 0x1p-23f - 1.0f;
}

/* n rays spread evenly over every root, as most real batches are: their
 * build grows the host arrays of a tree of n rays (perm, nodes, leaves),
 * which the made-up batch below, mostly one cluster, leaves small. */
static void even_rays(float *o, float *d, uint32_t n) {
  uint64_t s = 2;
  for (uint32_t i = 0; i < 3 * n; i++) {
    o[i] = signed_unit(&s);
    d[i] = signed_unit(&s);
  }
  d[0] = 1.0f; /* never a zero direction, should the draws all be 0 */
}

/* n rays shaped to reach every kernel: 3 in 4 in one tight cluster (a
 * node too long for the local sort: the blocked passes and their copies,
 * which sort several levels at once, so under leaf_order = index the
 * short leaves of the spread rays that share its cell are out of index
 * order, for rt_index_sort), 16 in the -X root, which the spread rays
 * share (about 1 in 100 of all: a small root that the first sort takes
 * below its level; one long leaf under the warm-up's leaf size n / 8, for
 * rt_index_keys and a sort), the rest spread over the other roots. */
static void made_up_rays(float *o, float *d, uint32_t n) {
  uint64_t s = 1;
  for (uint32_t i = 0; i < n; i++, o += 3, d += 3) {
    for (int k = 0; k < 3; k++)
      o[k] = signed_unit(&s);
    if (i < 16) {
      d[0] = -1.0f, d[1] = 0.1f * signed_unit(&s),
      d[2] = 0.1f * signed_unit(&s);
    } else if (i % 4) {
      /* Off every cell boundary of the first levels. */
      for (int k = 0; k < 3; k++)
        o[k] = 0.3f + 0.001f * o[k];
      d[0] = 0.3f + 0.01f * signed_unit(&s);
      d[1] = 0.3f + 0.01f * signed_unit(&s);
      d[2] = 1.0f;
    } else {
      d[0] = 0.5f * signed_unit(&s), d[1] = signed_unit(&s);
      d[2] = signed_unit(&s);
    }
  }
}

rt_code_t rt_engine_warm(rt_engine_t *e, size_t n_rays_hint, rt_error_t *err) {
  /* Enough rays for a cluster past the local sort's limit, lowered for the
   * warm-up so that a small hint commits no more memory than it needs: the
   * kernels are the same at any size. */
  const uint32_t local_max = e->local_max;
  e->local_max = RT_LOCAL_MAX_TREE;
  size_t least = (size_t)e->local_max * 3 / 2;
  size_t n = n_rays_hint > least ? n_rays_hint : least;
  if (n > RT_ENGINE_MAX_RAYS)
    n = RT_ENGINE_MAX_RAYS;
  float *rays = malloc(6 * sizeof(float) * n);
  if (rays == NULL) {
    e->local_max = local_max;
    return rt_set_error(err, RT_EOUT_OF_MEMORY,
                        "out of host memory for the warm-up batch");
  }
  made_up_rays(rays, rays + 3 * n, (uint32_t)n);
  rt_batch_t batch = {.origins = rays, .directions = rays + 3 * n, .n = n};
  rt_options_t opt;
  rt_options_default(&opt);
  opt.want = RT_WANT_NODES | RT_WANT_LEAVES | RT_WANT_NODE_BOUNDS;
  rt_code_t rc = RT_EOK;
  /* Both orders; index again with leaves of up to n / 8, so that the -X
   * root is one, past what rt_index_sort takes, while the cluster's root
   * still splits (the first sort then takes a level, below the -X root's);
   * then roots as leaves, longer than the local sort takes (an odd number
   * of blocked passes: rt_sort_copy). */
  const struct {
    rt_leaf_order_t order;
    uint32_t leaf_size;
  } runs[] = {{RT_LEAF_ORDER_KEY, opt.leaf_size},
              {RT_LEAF_ORDER_INDEX, opt.leaf_size},
              {RT_LEAF_ORDER_INDEX, (uint32_t)(n / 8)},
              {RT_LEAF_ORDER_KEY, RT_MAX_LEAF_SIZE}};
  const int n_runs = sizeof(runs) / sizeof(runs[0]);
  const int reduce_apart = e->reduce_apart;
  for (int i = 0; i < n_runs && rc == RT_EOK; i++) {
    opt.leaf_order = runs[i].order;
    opt.leaf_size = runs[i].leaf_size;
    if (i == n_runs - 1)
      e->reduce_apart = 1; /* its kernel too, wherever it is used */
    rt_tree_t tree;
    if ((rc = rt_engine_build(e, &batch, &opt, &tree, err)) == RT_EOK)
      rt_tree_free(&tree);
  }
  e->local_max = local_max;
  e->reduce_apart = reduce_apart;
  /* Last, an even batch with the defaults and the whole tree asked for:
   * the first real build then finds its host arrays faulted in (a caller
   * that keeps freed memory, as raytreed does with rt_malloc_keep, reuses
   * them) and the buffers of an even batch's sorts grown. */
  if (rc == RT_EOK) {
    even_rays(rays, rays + 3 * n, (uint32_t)n);
    rt_options_default(&opt);
    opt.want = RT_WANT_NODES | RT_WANT_LEAVES;
    rt_tree_t tree;
    if ((rc = rt_engine_build(e, &batch, &opt, &tree, err)) == RT_EOK)
      rt_tree_free(&tree);
  }
  free(rays);
  /* Subtree records for a batch of n_rays_hint even rays (their regions
   * hold about 1.2 a ray at leaf size 64; the made-up batch, mostly one
   * cluster, needed fewer), on the device and on the host, faulted in now
   * rather than by the first real build. */
  e->sub.n = 0;
  size_t records = n + n / 4;
  if (rc == RT_EOK &&
      (rc = rt_device_reserve(&e->dev, RT_BUF_tree_rec,
                              sizeof(uint32_t) * RT_REC_UINTS * records,
                              err)) == RT_EOK)
    rc = rt_subtrees_reserve(&e->sub, records, err);
  return rc;
}
