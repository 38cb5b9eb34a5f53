/* The plain C reference builder of the contract: single-threaded, every step
 * written the obvious way. It is the oracle the device path is tested
 * against, and it stands for the paper's CPU builder in the benchmark. */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "contract.h"
#include "util.h"

typedef struct {
  uint64_t key;
  uint32_t index;
} keyed_ray_t;

static int compare_keyed(const void *a, const void *b) {
  const keyed_ray_t *x = a, *y = b;
  if (x->key != y->key)
    return x->key < y->key ? -1 : 1;
  return x->index < y->index ? -1 : x->index > y->index;
}

/* Growable node arrays of the breadth-first tree. */
typedef struct {
  uint32_t n, cap;
  uint32_t *first, *count, *child_first;
  uint8_t *child_count, *level;
  uint64_t *cell;
} node_list_t;

static int node_push(node_list_t *l, uint32_t first, uint32_t count,
                     uint8_t level, uint64_t cell) {
  if (l->n == l->cap) {
    uint32_t cap = l->cap ? 2 * l->cap : 64;
    void *p;
#define GROW(field)                                                            \
  if ((p = realloc(l->field, sizeof(*l->field) * cap)) == NULL)                \
    return -1;                                                                 \
  l->field = p;
    GROW(first)
    GROW(count)
    GROW(child_first)
    GROW(child_count)
    GROW(level)
    GROW(cell)
#undef GROW
    l->cap = cap;
  }
  l->first[l->n] = first;
  l->count[l->n] = count;
  l->child_first[l->n] = 0;
  l->child_count[l->n] = 0;
  l->level[l->n] = level;
  l->cell[l->n] = cell;
  l->n++;
  return 0;
}

static int compare_first(const void *a, const void *b, void *nodes) {
  const uint32_t *first = nodes;
  uint32_t x = first[*(const uint32_t *)a], y = first[*(const uint32_t *)b];
  return x < y ? -1 : x > y;
}

/* glibc's qsort_r, used where the comparison needs the node array. */
extern void qsort_r(void *, size_t, size_t,
                    int (*)(const void *, const void *, void *), void *);

rt_code_t rt_reference_build(const rt_batch_t *batch, const rt_options_t *opt,
                             rt_tree_t *out, rt_error_t *err) {
  double t_start = rt_now_s(), t;
  memset(out, 0, sizeof(*out));
  rt_code_t rc = rt_options_check(opt, err);
  if (rc != RT_EOK)
    return rc;
  if (batch->n > RT_ENGINE_MAX_RAYS)
    return rt_set_error(err, RT_ETOO_LARGE,
                        "a batch holds at most %u rays, got %zu",
                        RT_ENGINE_MAX_RAYS, batch->n);
  const uint32_t n = (uint32_t)batch->n, depth = opt->max_depth;
  const uint32_t cells = 1u << depth;
  float(*p)[RT_DIMS] = malloc(sizeof(*p) * (n ? n : 1));
  uint8_t *face = malloc(n ? n : 1);
  keyed_ray_t *keyed = malloc(sizeof(*keyed) * (n ? n : 1));
  float *bnd = malloc(sizeof(float) * RT_ROOTS * RT_DIMS * cells);
  uint32_t *invalid = malloc(sizeof(uint32_t) * (n ? n : 1));
  node_list_t nodes = {0};
  if (!p || !face || !keyed || !bnd || !invalid) {
    rc = rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory for %u rays",
                      n);
    goto error;
  }

  /* 1. Classify (SPEC section 2). */
  uint32_t n_invalid = 0, first_invalid = 0;
  rt_ray_status_t why = RT_RAY_VALID;
  uint32_t root_count[RT_ROOTS] = {0};
  for (uint32_t i = 0; i < n; i++) {
    unsigned f = 0;
    rt_ray_status_t s =
        rt_classify_ray(batch->origins + 3 * (size_t)i,
                        batch->directions + 3 * (size_t)i, p[i], &f);
    if (s != RT_RAY_VALID) {
      if (n_invalid == 0) {
        first_invalid = i;
        why = s;
      }
      invalid[n_invalid++] = i;
      face[i] = 0xff;
      continue;
    }
    face[i] = (uint8_t)f;
    root_count[f]++;
  }
  if (n_invalid > 0 && opt->invalid == RT_INVALID_REJECT) {
    rc = rt_invalid_error(err, n_invalid, first_invalid, why);
    goto error;
  }
  t = rt_now_s();
  out->timings.classify = t - t_start;

  /* 2. Root bounds (SPEC section 3). */
  /* memset above zeroed the bounds of empty roots. */
  {
    int seen[RT_ROOTS] = {0};
    for (uint32_t i = 0; i < n; i++) {
      if (face[i] == 0xff)
        continue;
      float(*rb)[RT_DIMS] = out->root_bounds[face[i]];
      for (int k = 0; k < RT_DIMS; k++) {
        if (!seen[face[i]] || p[i][k] < rb[0][k])
          rb[0][k] = p[i][k];
        if (!seen[face[i]] || p[i][k] > rb[1][k])
          rb[1][k] = p[i][k];
      }
      seen[face[i]] = 1;
    }
    for (int f = 0; f < RT_ROOTS; f++)
      if (seen[f] && opt->uv_bounds == RT_UV_FULL)
        for (int k = 3; k < RT_DIMS; k++) {
          out->root_bounds[f][0][k] = -1.0f;
          out->root_bounds[f][1][k] = 1.0f;
        }
  }
  double t2 = rt_now_s();
  out->timings.bounds = t2 - t;

  /* 3. Exact cell indices and keys (SPEC section 4). */
  for (int f = 0; f < RT_ROOTS; f++)
    for (int k = 0; k < RT_DIMS; k++)
      rt_fill_boundaries(out->root_bounds[f][0][k], out->root_bounds[f][1][k],
                         depth, depth, bnd + ((size_t)f * RT_DIMS + k) * cells);
  uint32_t n_valid = 0;
  for (uint32_t i = 0; i < n; i++) {
    if (face[i] == 0xff)
      continue;
    uint32_t q[RT_DIMS];
    for (int k = 0; k < RT_DIMS; k++)
      q[k] = rt_cell_index(
          p[i][k], bnd + ((size_t)face[i] * RT_DIMS + k) * cells, depth);
    keyed[n_valid].key = rt_make_key(face[i], q, depth);
    keyed[n_valid].index = i;
    n_valid++;
  }
  t = rt_now_s();
  out->timings.keys = t - t2;

  /* 4. Sort by (key, index) (SPEC section 5). */
  qsort(keyed, n_valid, sizeof(*keyed), compare_keyed);
  out->perm = malloc(sizeof(uint32_t) * (n_valid ? n_valid : 1));
  if (out->perm == NULL) {
    rc = rt_set_error(err, RT_EOUT_OF_MEMORY, "out of memory for perm");
    goto error;
  }
  for (uint32_t i = 0; i < n_valid; i++)
    out->perm[i] = keyed[i].index;
  t2 = rt_now_s();
  out->timings.sort = t2 - t;

  /* 5. The breadth-first tree (SPEC section 6): the node array is its own
   * queue, so children are numbered level by level in cell order. */
  uint32_t offset = 0;
  for (uint32_t f = 0; f < RT_ROOTS; f++) {
    if (node_push(&nodes, offset, root_count[f], 0, f) < 0)
      goto oom;
    offset += root_count[f];
  }
  for (uint32_t i = 0; i < nodes.n; i++) {
    uint32_t lvl = nodes.level[i];
    if (nodes.count[i] <= opt->leaf_size || lvl >= depth)
      continue;
    unsigned shift = 5 * (depth - lvl - 1);
    uint32_t end = nodes.first[i] + nodes.count[i];
    nodes.child_first[i] = nodes.n;
    for (uint32_t r = nodes.first[i]; r < end;) {
      uint64_t cell = keyed[r].key >> shift;
      uint32_t s = r;
      while (r < end && keyed[r].key >> shift == cell)
        r++;
      if (node_push(&nodes, s, r - s, (uint8_t)(lvl + 1), cell) < 0)
        goto oom;
      nodes.child_count[i]++;
    }
  }
  out->n_nodes = nodes.n;
  out->first = nodes.first;
  out->count = nodes.count;
  out->child_first = nodes.child_first;
  out->child_count = nodes.child_count;
  out->level = nodes.level;
  out->cell = nodes.cell;
  memset(&nodes, 0, sizeof(nodes));
  out->depth = out->level[out->n_nodes - 1];

  /* Leaves: every node without children that holds rays, by first. */
  out->leaves = malloc(sizeof(uint32_t) * out->n_nodes);
  if (out->leaves == NULL)
    goto oom;
  for (uint32_t i = 0; i < out->n_nodes; i++)
    if (out->child_count[i] == 0 && out->count[i] > 0)
      out->leaves[out->n_leaves++] = i;
  qsort_r(out->leaves, out->n_leaves, sizeof(uint32_t), compare_first,
          out->first);
  t = rt_now_s();
  out->timings.tree = t - t2;

  /* 6. Node bounds (SPEC section 7), only when asked for. */
  if (opt->want & RT_WANT_NODE_BOUNDS) {
    out->node_bounds =
        calloc((size_t)out->n_nodes * 2 * RT_DIMS, sizeof(float));
    if (out->node_bounds == NULL)
      goto oom;
    for (uint32_t i = 0; i < out->n_nodes; i++) {
      float *lo = out->node_bounds + (size_t)i * 2 * RT_DIMS,
            *hi = lo + RT_DIMS;
      if (out->count[i] == 0)
        continue;
      for (int k = 0; k < RT_DIMS; k++)
        lo[k] = hi[k] = p[out->perm[out->first[i]]][k];
      for (uint32_t r = out->first[i]; r < out->first[i] + out->count[i]; r++)
        for (int k = 0; k < RT_DIMS; k++) {
          lo[k] = fminf(lo[k], p[out->perm[r]][k]);
          hi[k] = fmaxf(hi[k], p[out->perm[r]][k]);
        }
      rt_widen_uv(&lo[3], &hi[3]);
      rt_widen_uv(&lo[4], &hi[4]);
    }
  }
  t2 = rt_now_s();
  out->timings.node_bounds = t2 - t;

  /* 7. Only what was asked for goes out. */
  out->n_rays = n;
  out->n_valid = n_valid;
  if (opt->invalid == RT_INVALID_SEPARATE) {
    out->n_invalid = n_invalid;
    out->invalid = invalid;
    invalid = NULL;
  }
  rt_tree_keep_wanted(out, opt->want);
  free(p), free(face), free(keyed), free(bnd), free(invalid);
  out->timings.output = rt_now_s() - t2;
  out->timings.total = rt_now_s() - t_start;
  return RT_EOK;

oom:
  rc = rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory for the tree");
error:
  free(p), free(face), free(keyed), free(bnd), free(invalid);
  free(nodes.first), free(nodes.count), free(nodes.child_first);
  free(nodes.child_count), free(nodes.level), free(nodes.cell);
  rt_tree_free(out);
  return rc;
}
