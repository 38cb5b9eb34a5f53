/* The plain C reference builder of the contract: single-threaded, every step
 * written the obvious way. It is the oracle the device path is tested
 * against, and it stands for the paper's CPU builder in the benchmark.
 * With its cell indices found ray by ray instead of from tables it is also
 * the engine's host path for tiny batches (rt_host_build). */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "proto/util.h"
#include "server/engine/contract.h"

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

/* One reference build in flight. */
typedef struct {
  const rt_batch_t *batch;
  const rt_options_t *opt;
  uint32_t n, depth;
  float (*p)[RT_DIMS]; /* the 5D point of each ray */
  uint8_t *face;       /* its root, or 0xff when invalid */
  keyed_ray_t *keyed;  /* the valid rays, sorted in step 4 */
  uint32_t n_valid;
  uint32_t *invalid; /* invalid ray indices, ascending */
  uint32_t n_invalid, first_invalid;
  rt_ray_status_t why; /* of the first invalid ray */
  uint32_t root_count[RT_ROOTS];
  node_list_t nodes;
  int direct; /* cell indices by rt_cell_direct, not from tables */
} ref_build_t;

static void ref_free(ref_build_t *r) {
  free(r->p), free(r->face), free(r->keyed), free(r->invalid);
  free(r->nodes.first), free(r->nodes.count), free(r->nodes.child_first);
  free(r->nodes.child_count), free(r->nodes.level), free(r->nodes.cell);
  memset(r, 0, sizeof(*r));
}

/* 1. Classify (SPEC section 2). */
static rt_code_t classify(ref_build_t *r, rt_error_t *err) {
  size_t n1 = r->n ? r->n : 1;
  r->p = malloc(sizeof(*r->p) * n1);
  r->face = malloc(n1);
  r->keyed = malloc(sizeof(*r->keyed) * n1);
  r->invalid = malloc(sizeof(uint32_t) * n1);
  if (!r->p || !r->face || !r->keyed || !r->invalid)
    return rt_set_error(err, RT_EOUT_OF_MEMORY,
                        "out of host memory for %u rays", r->n);
  for (uint32_t i = 0; i < r->n; i++) {
    unsigned f = 0;
    rt_ray_status_t s =
        rt_classify_ray(r->batch->origins + 3 * (size_t)i,
                        r->batch->directions + 3 * (size_t)i, r->p[i], &f);
    if (s != RT_RAY_VALID) {
      if (r->n_invalid == 0) {
        r->first_invalid = i;
        r->why = s;
      }
      r->invalid[r->n_invalid++] = i;
      r->face[i] = 0xff;
      continue;
    }
    r->face[i] = (uint8_t)f;
    r->root_count[f]++;
  }
  if (r->n_invalid > 0 && r->opt->invalid == RT_INVALID_REJECT)
    return rt_invalid_error(err, r->n_invalid, r->first_invalid, r->why);
  return RT_EOK;
}

/* 2. Root bounds (SPEC section 3); empty roots keep the zeros of *rb. */
static void root_bounds(const ref_build_t *r, float rb[RT_ROOTS][2][RT_DIMS]) {
  int seen[RT_ROOTS] = {0};
  for (uint32_t i = 0; i < r->n; i++) {
    unsigned f = r->face[i];
    if (f == 0xff)
      continue;
    for (int k = 0; k < RT_DIMS; k++) {
      if (!seen[f] || r->p[i][k] < rb[f][0][k])
        rb[f][0][k] = r->p[i][k];
      if (!seen[f] || r->p[i][k] > rb[f][1][k])
        rb[f][1][k] = r->p[i][k];
    }
    seen[f] = 1;
  }
  for (int f = 0; f < RT_ROOTS; f++)
    if (seen[f] && r->opt->uv_bounds == RT_UV_FULL)
      for (int k = 3; k < RT_DIMS; k++) {
        rb[f][0][k] = -1.0f;
        rb[f][1][k] = 1.0f;
      }
}

/* 3. Exact cell indices and keys (SPEC section 4), from a full table of
 * boundaries per root and dimension. */
/* 3 for rt_host_build: each cell index found directly, no tables. */
static void make_keys_direct(ref_build_t *r,
                             const float rb[RT_ROOTS][2][RT_DIMS]) {
  for (uint32_t i = 0; i < r->n; i++) {
    unsigned f = r->face[i];
    if (f == 0xff)
      continue;
    uint32_t q[RT_DIMS];
    for (int k = 0; k < RT_DIMS; k++)
      q[k] = rt_cell_direct(r->p[i][k], rb[f][0][k], rb[f][1][k], r->depth);
    r->keyed[r->n_valid].key = rt_make_key(f, q, r->depth);
    r->keyed[r->n_valid++].index = i;
  }
}

static rt_code_t make_keys(ref_build_t *r, const float rb[RT_ROOTS][2][RT_DIMS],
                           rt_error_t *err) {
  if (r->direct) {
    make_keys_direct(r, rb);
    return RT_EOK;
  }
  const uint32_t cells = 1u << r->depth;
  float *bnd = malloc(sizeof(float) * RT_ROOTS * RT_DIMS * cells);
  if (bnd == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY,
                        "out of host memory for the boundaries");
  for (int f = 0; f < RT_ROOTS; f++)
    for (int k = 0; k < RT_DIMS; k++)
      rt_fill_boundaries(rb[f][0][k], rb[f][1][k], r->depth, r->depth,
                         bnd + ((size_t)f * RT_DIMS + k) * cells);
  for (uint32_t i = 0; i < r->n; i++) {
    if (r->face[i] == 0xff)
      continue;
    uint32_t q[RT_DIMS];
    for (int k = 0; k < RT_DIMS; k++)
      q[k] = rt_cell_index(r->p[i][k],
                           bnd + ((size_t)r->face[i] * RT_DIMS + k) * cells,
                           r->depth);
    r->keyed[r->n_valid].key = rt_make_key(r->face[i], q, r->depth);
    r->keyed[r->n_valid].index = i;
    r->n_valid++;
  }
  free(bnd);
  return RT_EOK;
}

/* 5. The breadth-first tree (SPEC section 6): the node array is its own
 * queue, so children are numbered level by level in cell order. */
static rt_code_t build_nodes(ref_build_t *r, rt_error_t *err) {
  node_list_t *nodes = &r->nodes;
  uint32_t offset = 0;
  for (uint32_t f = 0; f < RT_ROOTS; f++) {
    if (node_push(nodes, offset, r->root_count[f], 0, f) < 0)
      goto oom;
    offset += r->root_count[f];
  }
  for (uint32_t i = 0; i < nodes->n; i++) {
    uint32_t lvl = nodes->level[i];
    if (nodes->count[i] <= r->opt->leaf_size || lvl >= r->depth)
      continue;
    unsigned shift = 5 * (r->depth - lvl - 1);
    uint32_t end = nodes->first[i] + nodes->count[i];
    nodes->child_first[i] = nodes->n;
    for (uint32_t k = nodes->first[i]; k < end;) {
      uint64_t cell = r->keyed[k].key >> shift;
      uint32_t s = k;
      while (k < end && r->keyed[k].key >> shift == cell)
        k++;
      if (node_push(nodes, s, k - s, (uint8_t)(lvl + 1), cell) < 0)
        goto oom;
      nodes->child_count[i]++;
    }
  }
  return RT_EOK;
oom:
  return rt_set_error(err, RT_EOUT_OF_MEMORY,
                      "out of host memory for the tree");
}

/* Moves the nodes into out, and lists the leaves: every node without
 * children that holds rays, by first. */
static rt_code_t take_nodes(ref_build_t *r, rt_tree_t *out, rt_error_t *err) {
  out->n_nodes = r->nodes.n;
  out->first = r->nodes.first;
  out->count = r->nodes.count;
  out->child_first = r->nodes.child_first;
  out->child_count = r->nodes.child_count;
  out->level = r->nodes.level;
  out->cell = r->nodes.cell;
  memset(&r->nodes, 0, sizeof(r->nodes));
  out->depth = out->level[out->n_nodes - 1];
  out->leaves = malloc(sizeof(uint32_t) * out->n_nodes);
  if (out->leaves == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY,
                        "out of host memory for the leaves");
  for (uint32_t i = 0; i < out->n_nodes; i++)
    if (out->child_count[i] == 0 && out->count[i] > 0)
      out->leaves[out->n_leaves++] = i;
  qsort_r(out->leaves, out->n_leaves, sizeof(uint32_t), compare_first,
          out->first);
  return RT_EOK;
}

static int compare_u32(const void *a, const void *b) {
  uint32_t x = *(const uint32_t *)a, y = *(const uint32_t *)b;
  return x < y ? -1 : x > y;
}

/* leaf_order = index (SPEC section 5): each leaf's range of perm by
 * ascending ray index. */
static void index_order(rt_tree_t *out) {
  for (uint32_t l = 0; l < out->n_leaves; l++) {
    uint32_t i = out->leaves[l];
    qsort(out->perm + out->first[i], out->count[i], sizeof(uint32_t),
          compare_u32);
  }
}

/* 6. Node bounds (SPEC section 7): each node's box over its rays. */
static rt_code_t node_bounds(const ref_build_t *r, rt_tree_t *out,
                             rt_error_t *err) {
  out->node_bounds = calloc((size_t)out->n_nodes * 2 * RT_DIMS, sizeof(float));
  if (out->node_bounds == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY,
                        "out of host memory for node bounds");
  for (uint32_t i = 0; i < out->n_nodes; i++) {
    float *lo = out->node_bounds + (size_t)i * 2 * RT_DIMS, *hi = lo + RT_DIMS;
    if (out->count[i] == 0)
      continue;
    const uint32_t *perm = out->perm + out->first[i];
    for (int k = 0; k < RT_DIMS; k++)
      lo[k] = hi[k] = r->p[perm[0]][k];
    for (uint32_t j = 0; j < out->count[i]; j++)
      for (int k = 0; k < RT_DIMS; k++) {
        lo[k] = fminf(lo[k], r->p[perm[j]][k]);
        hi[k] = fmaxf(hi[k], r->p[perm[j]][k]);
      }
    rt_widen_uv(&lo[3], &hi[3]);
    rt_widen_uv(&lo[4], &hi[4]);
  }
  return RT_EOK;
}

/* Seconds since *t, which moves to now. */
/* The steps in order, each timed as its phase. */
static rt_code_t run_steps(ref_build_t *r, rt_tree_t *out, rt_error_t *err) {
  double t = rt_now_s();
  rt_code_t rc;
  if ((rc = classify(r, err)) != RT_EOK)
    return rc;
  out->timings.classify = rt_lap_s(&t);
  root_bounds(r, out->root_bounds);
  out->timings.bounds = rt_lap_s(&t);
  if ((rc = make_keys(r, out->root_bounds, err)) != RT_EOK)
    return rc;
  out->timings.keys = rt_lap_s(&t);
  /* 4. Sort by (key, index) (SPEC section 5). */
  qsort(r->keyed, r->n_valid, sizeof(*r->keyed), compare_keyed);
  out->perm = malloc(sizeof(uint32_t) * (r->n_valid ? r->n_valid : 1));
  if (out->perm == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of memory for perm");
  for (uint32_t i = 0; i < r->n_valid; i++)
    out->perm[i] = r->keyed[i].index;
  out->timings.sort = rt_lap_s(&t);
  if ((rc = build_nodes(r, err)) != RT_EOK ||
      (rc = take_nodes(r, out, err)) != RT_EOK)
    return rc;
  if (r->opt->leaf_order == RT_LEAF_ORDER_INDEX)
    index_order(out);
  out->timings.tree = rt_lap_s(&t);
  if ((r->opt->want & RT_WANT_NODE_BOUNDS) &&
      (rc = node_bounds(r, out, err)) != RT_EOK)
    return rc;
  out->timings.node_bounds = rt_lap_s(&t);
  return RT_EOK;
}

static rt_code_t build(const rt_batch_t *batch, const rt_options_t *opt,
                       int direct, rt_tree_t *out, rt_error_t *err) {
  double t_start = rt_now_s();
  memset(out, 0, sizeof(*out));
  rt_code_t rc = rt_build_check(batch, opt, err);
  if (rc != RT_EOK)
    return rc;
  ref_build_t r = {.batch = batch,
                   .opt = opt,
                   .n = (uint32_t)batch->n,
                   .depth = opt->max_depth,
                   .direct = direct};
  if ((rc = run_steps(&r, out, err)) != RT_EOK) {
    ref_free(&r);
    rt_tree_free(out);
    return rc;
  }
  /* 7. Only what was asked for goes out. */
  double t = rt_now_s();
  out->n_rays = r.n;
  out->n_valid = r.n_valid;
  if (opt->invalid == RT_INVALID_SEPARATE) {
    out->n_invalid = r.n_invalid;
    out->invalid = r.invalid;
    r.invalid = NULL;
  }
  rt_tree_keep_wanted(out, opt->want);
  ref_free(&r);
  out->timings.output = rt_now_s() - t;
  out->timings.total = rt_now_s() - t_start;
  return RT_EOK;
}

rt_code_t rt_reference_build(const rt_batch_t *batch, const rt_options_t *opt,
                             rt_tree_t *out, rt_error_t *err) {
  return build(batch, opt, 0, out, err);
}

rt_code_t rt_host_build(const rt_batch_t *batch, const rt_options_t *opt,
                        rt_tree_t *out, rt_error_t *err) {
  return build(batch, opt, 1, out, err);
}
