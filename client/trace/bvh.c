/* The scene: Embree 3's SAH builder (rtcBuildBVH) makes an 8-wide tree of
 * our own temporary nodes, which is then flattened depth first into
 * tr_node_t array and packed leaves (bvh.h). */
#include "client/trace/bvh.h"

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>

#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wstrict-prototypes"
#include <embree3/rtcore.h>
#pragma GCC diagnostic pop

/* What the builder's callbacks make, in Embree's thread-local memory. */
typedef struct {
  int leaf;
  unsigned n;
  void *child[TR_W];
  struct RTCBounds b[TR_W];
} bnode_t;
typedef struct {
  int leaf;
  unsigned n;
  uint32_t prim[TR_W];
} bleaf_t;

static void *create_node(RTCThreadLocalAllocator a, unsigned n, void *user) {
  (void)user;
  bnode_t *nd = rtcThreadLocalAlloc(a, sizeof(bnode_t), 16);
  nd->leaf = 0;
  nd->n = n;
  return nd;
}

static void set_children(void *p, void **child, unsigned n, void *user) {
  (void)user;
  bnode_t *nd = p;
  for (unsigned j = 0; j < n; j++)
    nd->child[j] = child[j];
}

static void set_bounds(void *p, const struct RTCBounds **b, unsigned n,
                       void *user) {
  (void)user;
  bnode_t *nd = p;
  for (unsigned j = 0; j < n; j++)
    nd->b[j] = *b[j];
}

static void *create_leaf(RTCThreadLocalAllocator a,
                         const struct RTCBuildPrimitive *prims, size_t n,
                         void *user) {
  (void)user;
  bleaf_t *lf = rtcThreadLocalAlloc(a, sizeof(bleaf_t), 16);
  lf->leaf = 1;
  lf->n = (unsigned)n;
  for (size_t j = 0; j < n; j++)
    lf->prim[j] = prims[j].primID;
  return lf;
}

static void count_tree(const void *p, size_t *nodes, size_t *units) {
  const bnode_t *nd = p;
  if (nd->leaf) {
    *units += tr_leaf_units(nd->n);
    return;
  }
  (*nodes)++;
  for (unsigned j = 0; j < nd->n; j++)
    count_tree(nd->child[j], nodes, units);
}

static void fill_leaf(rt_trace_scene_t *s, const bleaf_t *b, uint32_t *at) {
  tr_leaf_t *lf = (tr_leaf_t *)at;
  lf->n = b->n;
  float *c = (float *)(lf->prim + b->n);
  for (unsigned j = 0; j < b->n; j++) {
    const uint32_t *t = s->indices + 3 * (size_t)b->prim[j];
    for (int v = 0; v < 3; v++)
      for (int a = 0; a < 3; a++)
        c[(3 * v + a) * b->n + j] = s->vertices[3 * (size_t)t[v] + a];
    lf->prim[j] = b->prim[j];
  }
}

/* The used slots nearest first along -x, +x, -y, +y, -z, +z by their
 * boxes' centres, 3 bits a slot (bvh.h). */
static void axis_orders(tr_node_t *nd) {
  for (int dir = 0; dir < 6; dir++) {
    int a = dir / 2, ord[TR_W];
    float sign = dir % 2 ? 1.0f : -1.0f, key[TR_W];
    for (unsigned j = 0; j < nd->n; j++) {
      float k = sign * (nd->lo[a][j] + nd->hi[a][j]);
      unsigned at = j;
      while (at > 0 && key[at - 1] > k)
        key[at] = key[at - 1], ord[at] = ord[at - 1], at--;
      key[at] = k, ord[at] = (int)j;
    }
    nd->axis_order[dir] = 0;
    for (unsigned i = 0; i < nd->n; i++)
      nd->axis_order[dir] |= (uint32_t)ord[i] << (3 * i);
  }
}

/* Depth first, a node's children stored before their subtrees so that the
 * first child's subtree follows its parent closely. Returns the reference. */
static int32_t flatten(rt_trace_scene_t *s, const void *p) {
  const bnode_t *b = p;
  if (b->leaf) {
    size_t at = s->leaf_units;
    s->leaf_units += tr_leaf_units(b->n);
    s->n_leaves++, s->leaf_triangles += b->n;
    fill_leaf(s, p, s->leafdata + 4 * at);
    return ~(int32_t)at;
  }
  size_t at = s->n_nodes++;
  tr_node_t *nd = &s->nodes[at];
  memset(nd, 0, sizeof(*nd));
  for (unsigned j = 0; j < TR_W; j++) {
    nd->child[j] = TR_EMPTY;
    for (int a = 0; a < 3; a++)
      nd->lo[a][j] = INFINITY, nd->hi[a][j] = -INFINITY;
  }
  for (unsigned j = 0; j < b->n; j++) {
    nd->lo[0][j] = b->b[j].lower_x, nd->hi[0][j] = b->b[j].upper_x;
    nd->lo[1][j] = b->b[j].lower_y, nd->hi[1][j] = b->b[j].upper_y;
    nd->lo[2][j] = b->b[j].lower_z, nd->hi[2][j] = b->b[j].upper_z;
  }
  nd->n = b->n;
  nd->live = (1u << b->n) - 1u;
  axis_orders(nd);
  for (unsigned j = 0; j < b->n; j++) {
    int32_t ref = flatten(s, b->child[j]);
    s->nodes[at].child[j] = ref; /* s->nodes does not move: sized first */
  }
  return (int32_t)at;
}

/* The BVH's arrays, in mappings of their own on 2 MB boundaries with
 * MADV_HUGEPAGE where they are big: a big scene's nodes and leaves span
 * tens of MB, and with 4 KB pages an incoherent stream's node and leaf
 * fetches also miss the TLB. Their own mappings, not the heap's, so that
 * the advice goes with them (on heap memory it outlives the block, and
 * the renderer's later allocations would fault in huge pages). Smaller
 * arrays come from the heap (*mapped 0). Zeroed either way. */
#define HUGE_PAGE ((size_t)2 << 20)
static void *bvh_alloc(size_t bytes, size_t *mapped) {
  *mapped = 0;
  if (bytes < HUGE_PAGE / 2) {
    size_t n = (bytes + 63) / 64 * 64;
    void *p = aligned_alloc(64, n);
    if (p != NULL)
      memset(p, 0, n);
    return p;
  }
  size_t len = (bytes + HUGE_PAGE - 1) / HUGE_PAGE * HUGE_PAGE;
  char *p = mmap(NULL, len + HUGE_PAGE, PROT_READ | PROT_WRITE,
                 MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
  if (p == MAP_FAILED)
    return NULL;
  size_t head = (HUGE_PAGE - (uintptr_t)p % HUGE_PAGE) % HUGE_PAGE;
  if (head > 0) /* trim to the 2 MB boundary and to len */
    munmap(p, head);
  munmap(p + head + len, HUGE_PAGE - head);
#ifdef MADV_HUGEPAGE
  (void)madvise(p + head, len, MADV_HUGEPAGE); /* a hint: 4 KB pages work */
#endif
  *mapped = len;
  return p + head;
}

static void bvh_release(void *p, size_t mapped) {
  if (mapped > 0)
    munmap(p, mapped);
  else
    free(p);
}

static int triangle_box(const rt_trace_scene_t *s, size_t t,
                        struct RTCBuildPrimitive *bp) {
  float lo[3] = {INFINITY, INFINITY, INFINITY};
  float hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  for (int k = 0; k < 3; k++) {
    const float *p = s->vertices + 3 * (size_t)s->indices[3 * t + k];
    for (int a = 0; a < 3; a++) {
      if (!isfinite(p[a]))
        return 0; /* never hit: left out of the BVH */
      lo[a] = fminf(lo[a], p[a]);
      hi[a] = fmaxf(hi[a], p[a]);
    }
  }
  bp->lower_x = lo[0], bp->lower_y = lo[1], bp->lower_z = lo[2];
  bp->upper_x = hi[0], bp->upper_y = hi[1], bp->upper_z = hi[2];
  bp->geomID = 0;
  bp->primID = (unsigned)t;
  return 1;
}

/* SAH over the triangles' boxes, 8 children a node, leaves of 1 .. 8. A
 * leaf's 8 triangles cost one SIMD test, so the SAH counts a leaf in
 * blocks of 8 (sahBlockSize), as the lanes pay for it. (Counted a
 * triangle at a time, splits looked cheap: leaves of 2 triangles on
 * average, held at 6 with minLeafSize; this measured 3-6 % faster at
 * bounces 1-3 and the same for camera rays: docs/TRACE.md. Embree still
 * fills a node's 8 slots where it can: 3.3 triangles a leaf.) */
static void *embree_build(RTCDevice dev, RTCBVH bvh,
                          struct RTCBuildPrimitive *bp, size_t n) {
  struct RTCBuildArguments a = rtcDefaultBuildArguments();
  a.buildQuality = RTC_BUILD_QUALITY_HIGH;
  a.maxBranchingFactor = TR_W;
  a.maxDepth = 48;
  a.sahBlockSize = TR_W;
  a.minLeafSize = 1;
  a.maxLeafSize = TR_W;
  a.traversalCost = 1.0f;
  a.intersectionCost = 1.0f; /* a block's test, as a node's (2: the same) */
  a.bvh = bvh;
  a.primitives = bp;
  a.primitiveCount = n;
  a.primitiveArrayCapacity = n;
  a.createNode = create_node;
  a.setNodeChildren = set_children;
  a.setNodeBounds = set_bounds;
  a.createLeaf = create_leaf;
  (void)dev;
  return rtcBuildBVH(&a);
}

static rt_code_t build(rt_trace_scene_t *s, rt_error_t *err) {
  struct RTCBuildPrimitive *bp = malloc(sizeof(*bp) * (s->n_triangles + 1));
  if (bp == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "no memory for %zu boxes",
                        s->n_triangles);
  size_t n = 0;
  for (size_t t = 0; t < s->n_triangles; t++)
    n += (size_t)triangle_box(s, t, &bp[n]);
  for (int a = 0; a < 3; a++)
    s->lo[a] = INFINITY, s->hi[a] = -INFINITY;
  for (size_t i = 0; i < n; i++) {
    s->lo[0] = fminf(s->lo[0], bp[i].lower_x),
    s->hi[0] = fmaxf(s->hi[0], bp[i].upper_x);
    s->lo[1] = fminf(s->lo[1], bp[i].lower_y),
    s->hi[1] = fmaxf(s->hi[1], bp[i].upper_y);
    s->lo[2] = fminf(s->lo[2], bp[i].lower_z),
    s->hi[2] = fmaxf(s->hi[2], bp[i].upper_z);
  }
  RTCDevice dev = rtcNewDevice("threads=1");
  RTCBVH bvh = dev ? rtcNewBVH(dev) : NULL;
  void *root = n && bvh ? embree_build(dev, bvh, bp, n) : NULL;
  rt_code_t rc = RT_EOK;
  if (root == NULL && n > 0) {
    rc = rt_set_error(err, RT_EOUT_OF_MEMORY, "Embree could not build the BVH");
  } else if (root != NULL) {
    size_t nodes = 0, units = 0;
    count_tree(root, &nodes, &units);
    s->nodes = bvh_alloc(sizeof(tr_node_t) * (nodes + 1), &s->nodes_mapped);
    size_t bytes = 16 * units + 4 * (TR_W + 16); /* the loads' slack */
    s->leafdata = bvh_alloc(bytes, &s->leafdata_mapped);
    if (units > 0x7fffffffu)
      rc = rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "the BVH's leaves are "
                        "too many for 31-bit references");
    else if (s->nodes == NULL || s->leafdata == NULL)
      rc = rt_set_error(err, RT_EOUT_OF_MEMORY, "no memory for the BVH");
    else
      s->root = flatten(s, root);
  }
  if (bvh)
    rtcReleaseBVH(bvh);
  if (dev)
    rtcReleaseDevice(dev);
  free(bp);
  return rc;
}

static rt_code_t check_input(const float *vertices, size_t n_vertices,
                             const uint32_t *indices, size_t n_triangles,
                             rt_error_t *err) {
  if (n_triangles == 0 || vertices == NULL || indices == NULL)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "a scene needs vertices and at least one triangle");
  if (n_triangles > 0x7fffffffu || n_vertices > 0xffffffffu)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "at most 2^31 triangles and 2^32 vertices, got %zu "
                        "and %zu",
                        n_triangles, n_vertices);
  for (size_t i = 0; i < 3 * n_triangles; i++)
    if (indices[i] >= n_vertices)
      return rt_set_error(err, RT_EINVALID_ARGUMENT,
                          "triangle %zu names vertex %u of %zu", i / 3,
                          indices[i], n_vertices);
  return RT_EOK;
}

rt_code_t rt_trace_scene_new(const float *vertices, size_t n_vertices,
                             const uint32_t *indices, size_t n_triangles,
                             rt_trace_scene_t **out, rt_error_t *err) {
  *out = NULL;
  rt_clear_error(err);
  rt_code_t rc = check_input(vertices, n_vertices, indices, n_triangles, err);
  if (rc != RT_EOK)
    return rc;
  rt_trace_scene_t *s = calloc(1, sizeof(*s));
  if (s == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "no memory for a scene");
  s->n_vertices = n_vertices, s->n_triangles = n_triangles;
  s->vertices = malloc(12 * n_vertices);
  s->indices = malloc(12 * n_triangles);
  if (s->vertices == NULL || s->indices == NULL) {
    rt_trace_scene_free(s);
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "no memory for %zu triangles",
                        n_triangles);
  }
  memcpy(s->vertices, vertices, 12 * n_vertices);
  memcpy(s->indices, indices, 12 * n_triangles);
  s->root = TR_EMPTY;
  rc = build(s, err);
  if (rc != RT_EOK) {
    rt_trace_scene_free(s);
    return rc;
  }
  *out = s;
  return RT_EOK;
}

void rt_trace_scene_free(rt_trace_scene_t *s) {
  if (s == NULL)
    return;
  bvh_release(s->nodes, s->nodes_mapped);
  bvh_release(s->leafdata, s->leafdata_mapped);
  free(s->vertices);
  free(s->indices);
  free(s);
}

void rt_trace_scene_info(const rt_trace_scene_t *s,
                         rt_trace_scene_info_t *info) {
  memset(info, 0, sizeof(*info));
  info->nodes = s->n_nodes, info->leaves = s->n_leaves;
  info->triangles = s->n_triangles;
  size_t tris = s->leaf_triangles, kids = 0;
  for (size_t i = 0; i < s->n_nodes; i++)
    for (int j = 0; j < TR_W; j++)
      kids += s->nodes[i].child[j] != TR_EMPTY;
  info->mean_leaf_triangles = s->n_leaves ? (double)tris / s->n_leaves : 0;
  info->mean_node_children = s->n_nodes ? (double)kids / s->n_nodes : 0;
  info->bytes = s->n_nodes * sizeof(tr_node_t) + 16 * s->leaf_units;
}
