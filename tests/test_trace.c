/* libraytree_trace (include/raytree/trace.h) against Embree 3's
 * rtcIntersect1 / rtcOccluded1 on the same triangles: a terrain with boxes
 * (shared edges everywhere) and random sliver triangles, and the bunny
 * when ../shared/data/bunny.obj is there; camera, random, bounce and
 * axis-aligned rays with tnear / tfar. Every order (natural groups, groups
 * of a real tree's perm from the reference builder, a shuffle), group size,
 * ISA, beam setting, child order and thread count must give
 *   - against Embree: every disagreement classified (a near tie within
 *     REL_TOL, or an edge within EDGE_TOL), none unexplained, and at least
 *     99.5 % the same primitive;
 *   - against each other: the same t bit for bit (the closest t is the
 *     minimum over triangles, whatever the order, since culling is
 *     conservative), a different primitive only at the same t (a tie).
 * Any hit must be exactly "the closest hit exists", and agree with
 * rtcOccluded1 but for rays classified above. The classifier itself must
 * catch a wrong triangle and a wrong t. */
#include <math.h>
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <cmocka.h>

#include "client/examples/common/mesh.h"
#include "raytree/trace.h"
#include "server/engine/engine.h"

#define REL_TOL 1e-4  /* t: relative to the hit's distance + |origin| */
#define EDGE_TOL 1e-5 /* distance to an edge, relative to the coordinates */
#define BUNNY "../shared/data/bunny.obj"

typedef struct {
  demo_mesh_t m;
  RTCDevice dev;
  RTCScene ref;
  rt_trace_scene_t *sc;
} scene_t;

typedef struct {
  size_t n;
  float *o, *d, *tn, *tf;
  uint32_t *tree, *shuffle; /* orders */
} rays_t;

static void *xmalloc(size_t n) {
  void *p = malloc(n ? n : 1);
  assert_non_null(p);
  return p;
}

static float rnd(demo_rng_t *r) {
  return demo_rnd(r);
}

/* Random triangles inside the mesh's box: slivers, crossings, overlaps. */
static void random_triangles(demo_mesh_t *m, int n, demo_rng_t *r) {
  demo_mesh_bounds(m);
  for (int i = 0; i < n; i++) {
    unsigned v[3];
    float c[3];
    for (int a = 0; a < 3; a++)
      c[a] = m->lo[a] + (m->hi[a] - m->lo[a]) * rnd(r);
    for (int k = 0; k < 3; k++)
      v[k] = demo_mesh_vertex(m, c[0] + 0.2f * (rnd(r) - 0.5f),
                              c[1] + 0.2f * (rnd(r) - 0.5f),
                              c[2] + 0.2f * (rnd(r) - 0.5f));
    demo_mesh_triangle(m, v[0], v[1], v[2], 0);
  }
  demo_mesh_bounds(m);
}

static void scene_open(scene_t *s) {
  s->dev = rtcNewDevice("threads=1");
  assert_non_null(s->dev);
  s->ref = demo_mesh_bvh(s->dev, &s->m);
  rt_error_t err;
  assert_int_equal(
      rt_trace_scene_new(s->m.v, s->m.nv, s->m.tri, s->m.nt, &s->sc, &err),
      RT_EOK);
}

/* The two kernel sets, for the tests that run each by hand. */
static const rt_trace_isa_t kernel_isas[2] = {RT_TRACE_ISA_SCALAR,
                                              RT_TRACE_ISA_AVX2};

/* A g x g terrain with its boxes, opened (scene_open). */
static void terrain_open(scene_t *s, int g) {
  memset(s, 0, sizeof(*s));
  demo_rng_t rng = {DEMO_RNG_SEED};
  demo_terrain(&s->m, g, &rng, 0, 1);
  demo_mesh_bounds(&s->m);
  scene_open(s);
}

static void scene_close(scene_t *s) {
  rt_trace_scene_free(s->sc);
  rtcReleaseScene(s->ref);
  rtcReleaseDevice(s->dev);
  demo_mesh_free(&s->m);
}

/* Embree's closest hit of ray i. */
static rt_trace_hit_t embree_hit(const scene_t *s, const rays_t *r, size_t i) {
  rt_trace_hit_t h = {RT_TRACE_MISS, INFINITY, 0, 0};
  if (demo_closest_hit(s->ref, r->o + 3 * i, r->d + 3 * i, r->tn[i], r->tf[i],
                       &h.prim, &h.t, &h.u, &h.v) == 0)
    h = (rt_trace_hit_t){RT_TRACE_MISS, INFINITY, 0, 0};
  return h;
}

static int embree_occluded(const scene_t *s, const rays_t *r, size_t i) {
  struct RTCIntersectContext ctx;
  rtcInitIntersectContext(&ctx);
  struct RTCRay ray;
  memset(&ray, 0, sizeof(ray));
  ray.org_x = r->o[3 * i], ray.org_y = r->o[3 * i + 1],
  ray.org_z = r->o[3 * i + 2];
  ray.dir_x = r->d[3 * i], ray.dir_y = r->d[3 * i + 1],
  ray.dir_z = r->d[3 * i + 2];
  ray.tnear = r->tn[i], ray.tfar = r->tf[i], ray.mask = 0xffffffff;
  rtcOccluded1(s->ref, &ctx, &ray);
  return ray.tfar < 0;
}

static void set_ray(rays_t *r, size_t i, const float o[3], const float d[3],
                    float tn, float tf) {
  memcpy(r->o + 3 * i, o, 12);
  memcpy(r->d + 3 * i, d, 12);
  r->tn[i] = tn, r->tf[i] = tf;
}

/* A quarter camera rays (a 64-wide grid from above), a quarter random
 * (some with finite tfar or tnear > 0), a quarter bounces off Embree's
 * camera hits, and axis-aligned rays (zero direction components). */
static void camera_and_random(const scene_t *s, rays_t *r, demo_rng_t *g) {
  const float *lo = s->m.lo, *hi = s->m.hi;
  float c[3], ext = 0;
  for (int a = 0; a < 3; a++)
    c[a] = 0.5f * (lo[a] + hi[a]), ext = fmaxf(ext, hi[a] - lo[a]);
  float eye[3] = {c[0] + 0.3f * ext, hi[1] + 0.8f * ext, c[2] + 0.9f * ext};
  size_t q = r->n / 4;
  for (size_t i = 0; i < q; i++) {
    float px = (float)(i % 64) / 64 - 0.5f,
          py = (float)(i / 64) / (q / 64.0f) - 0.5f;
    float d[3] = {c[0] - eye[0] + px * ext, c[1] - eye[1] + py * ext,
                  c[2] - eye[2]};
    set_ray(r, i, eye, d, 0, INFINITY);
  }
  for (size_t i = q; i < 2 * q; i++) {
    float o[3], d[3];
    for (int a = 0; a < 3; a++)
      o[a] = lo[a] + (hi[a] - lo[a]) * rnd(g), d[a] = rnd(g) - 0.5f;
    float tf = i % 3 == 0 ? ext * rnd(g) : INFINITY;
    set_ray(r, i, o, d, i % 5 == 0 ? 0.05f * ext * rnd(g) : 0, tf);
  }
}

static void bounces_and_axes(const scene_t *s, rays_t *r, demo_rng_t *g) {
  size_t q = r->n / 4;
  for (size_t i = 2 * q; i < 3 * q; i++) {
    rt_trace_hit_t h = embree_hit(s, r, i - 2 * q);
    float o[3], d[3], n[3];
    if (h.prim == RT_TRACE_MISS) { /* the camera ray again */
      set_ray(r, i, r->o + 3 * (i - 2 * q), r->d + 3 * (i - 2 * q), 0,
              INFINITY);
      continue;
    }
    const unsigned *t = s->m.tri + 3 * (size_t)h.prim;
    const float *p0 = s->m.v + 3 * t[0], *p1 = s->m.v + 3 * t[1],
                *p2 = s->m.v + 3 * t[2];
    float e1[3] = {p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]};
    float e2[3] = {p2[0] - p0[0], p2[1] - p0[1], p2[2] - p0[2]};
    n[0] = e1[1] * e2[2] - e1[2] * e2[1], n[1] = e1[2] * e2[0] - e1[0] * e2[2];
    n[2] = e1[0] * e2[1] - e1[1] * e2[0];
    const float *rd = r->d + 3 * (i - 2 * q);
    float len = sqrtf(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]) + 1e-30f;
    float side = n[0] * rd[0] + n[1] * rd[1] + n[2] * rd[2] > 0 ? -1.0f : 1.0f;
    for (int a = 0; a < 3; a++)
      n[a] *= side / len, o[a] = r->o[3 * (i - 2 * q) + a] + h.t * rd[a];
    demo_cosine_dir(n, rnd(g), rnd(g), d);
    set_ray(r, i, o, d, 1e-4f, INFINITY);
  }
  for (size_t i = 3 * q; i < r->n; i++) {
    float o[3], d[3] = {0, 0, 0};
    for (int a = 0; a < 3; a++)
      o[a] = s->m.lo[a] + (s->m.hi[a] - s->m.lo[a]) * rnd(g);
    d[i % 3] = i % 2 ? 1.0f : -2.0f;
    set_ray(r, i, o, d, 0, INFINITY);
  }
}

/* The tree's order: perm of the reference builder, leaves in order. */
static void tree_order(rays_t *r) {
  rt_options_t opt;
  rt_options_default(&opt);
  opt.leaf_size = 64;
  rt_batch_t b = {r->o, r->d, r->n};
  rt_tree_t t;
  rt_error_t err;
  assert_int_equal(rt_reference_build(&b, &opt, &t, &err), RT_EOK);
  assert_int_equal(t.n_valid, r->n);
  memcpy(r->tree, t.perm, 4 * r->n);
  rt_tree_free(&t);
}

static void rays_make(const scene_t *s, rays_t *r, size_t n) {
  r->n = n;
  r->o = xmalloc(12 * n), r->d = xmalloc(12 * n);
  r->tn = xmalloc(4 * n), r->tf = xmalloc(4 * n);
  r->tree = xmalloc(4 * n), r->shuffle = xmalloc(4 * n);
  demo_rng_t g = {DEMO_RNG_SEED};
  camera_and_random(s, r, &g);
  bounces_and_axes(s, r, &g);
  tree_order(r);
  for (size_t i = 0; i < n; i++)
    r->shuffle[i] = (uint32_t)i;
  for (size_t i = n - 1; i > 0; i--) {
    size_t j = (size_t)(rnd(&g) * (float)(i + 1)) % (i + 1);
    uint32_t t = r->shuffle[i];
    r->shuffle[i] = r->shuffle[j], r->shuffle[j] = t;
  }
}

static void rays_free(rays_t *r) {
  free(r->o), free(r->d), free(r->tn), free(r->tf), free(r->tree);
  free(r->shuffle);
}

static rt_trace_rays_t view(const rays_t *r) {
  return (rt_trace_rays_t){r->o, r->d, r->tn, r->tf, r->n};
}

typedef struct {
  const char *name;
  int order; /* 0 natural, 1 tree, 2 shuffled */
  uint32_t g;
  rt_trace_isa_t isa;
  int beam, threads;
  rt_trace_child_order_t child;
  uint32_t single; /* single_max (4 is the default) */
} config_t;

static const config_t configs[] = {
    {"scalar natural G=1", 0, 1, RT_TRACE_ISA_SCALAR, 0, 1, 0, 4},
    {"scalar natural G=64", 0, 64, RT_TRACE_ISA_SCALAR, 1, 1, 0, 4},
    {"scalar tree G=256", 1, 256, RT_TRACE_ISA_SCALAR, 1, 1, 0, 4},
    {"avx2 natural G=7", 0, 7, RT_TRACE_ISA_AVX2, 1, 1, 0, 4},
    {"avx2 natural G=1024", 0, 1024, RT_TRACE_ISA_AVX2, 1, 1, 0, 4},
    /* groups of 8-ray gathers and a tail of 3 gathered one at a time */
    {"avx2 tree G=1003", 1, 1003, RT_TRACE_ISA_AVX2, 1, 1, 0, 4},
    {"avx2 natural G=4096", 0, 4096, RT_TRACE_ISA_AVX2, 1, 1, 0, 4},
    {"avx2 tree G=64", 1, 64, RT_TRACE_ISA_AVX2, 1, 1, 0, 4},
    {"avx2 tree G=1024 beam off", 1, 1024, RT_TRACE_ISA_AVX2, 0, 1, 0, 4},
    {"avx2 tree G=4096 2 threads", 1, 4096, RT_TRACE_ISA_AVX2, 1, 2, 0, 4},
    {"avx2 tree G=512 axis order", 1, 512, RT_TRACE_ISA_AVX2, 1, 1,
     RT_TRACE_CHILDREN_AXIS, 4},
    {"avx2 tree G=512 stored order", 1, 512, RT_TRACE_ISA_AVX2, 1, 1,
     RT_TRACE_CHILDREN_STORED, 4},
    {"avx2 shuffled G=1024 3 threads", 2, 1024, RT_TRACE_ISA_AVX2, 1, 3, 0, 4},
    {"auto tree G=65536", 1, 65536, RT_TRACE_ISA_AUTO, 1, 1, 0, 4},
    {"avx2 tree G=256 no single rays", 1, 256, RT_TRACE_ISA_AVX2, 1, 1, 0, 0},
    {"avx2 natural G=256 single <= 64", 0, 256, RT_TRACE_ISA_AVX2, 1, 1, 0, 64},
    {"scalar shuffled G=128 single <= 16", 2, 128, RT_TRACE_ISA_SCALAR, 1, 1, 0,
     16},
};
#define N_CONFIGS (sizeof(configs) / sizeof(configs[0]))

static rt_trace_options_t options(const config_t *c, const rays_t *r,
                                  rt_trace_stats_t *st) {
  rt_trace_options_t opt;
  rt_trace_options_default(&opt);
  opt.order = c->order == 1 ? r->tree : c->order == 2 ? r->shuffle : NULL;
  opt.group_size = c->g, opt.isa = c->isa, opt.beam = c->beam;
  opt.threads = c->threads, opt.child_order = c->child, opt.stats = st;
  opt.single_max = c->single;
  return opt;
}

/* Same t bit for bit; a different primitive only in a tie. Returns ties. */
static size_t same_as(const rt_trace_hit_t *a, const rt_trace_hit_t *b,
                      size_t n, const char *name) {
  size_t ties = 0;
  for (size_t i = 0; i < n; i++) {
    if (memcmp(&a[i].t, &b[i].t, 4) != 0)
      fail_msg("%s: ray %zu t %.9g (prim %u) against %.9g (prim %u)", name, i,
               a[i].t, a[i].prim, b[i].t, b[i].prim);
    ties += a[i].prim != b[i].prim;
  }
  return ties;
}

static void check_agreement(const scene_t *s, const rays_t *r,
                            const rt_trace_hit_t *h, const rt_trace_hit_t *ref,
                            const char *name) {
  rt_trace_rays_t v = view(r);
  rt_trace_agreement_t ag;
  rt_trace_agreement(s->sc, &v, h, ref, REL_TOL, EDGE_TOL, &ag);
  print_message("  %-32s same %zu, near ties %zu, edges %zu, unexplained %zu "
                "of %zu (max rel t %.2g)\n",
                name, ag.same_primitive, ag.near_ties, ag.shared_edges,
                ag.unexplained, ag.rays, ag.max_rel_t);
  assert_int_equal(ag.rays, r->n);
  assert_int_equal(ag.unexplained, 0);
  assert_true(ag.same_primitive >= r->n - r->n / 200);
  assert_int_equal(ag.same_primitive + ag.near_ties + ag.shared_edges, r->n);
}

/* Any hit: exactly where a closest hit exists; against rtcOccluded1 only
 * where the closest hits' agreement is a tie or an edge. */
static void check_occlusion(const scene_t *s, const rays_t *r,
                            const rt_trace_options_t *opt,
                            const rt_trace_hit_t *h,
                            const rt_trace_hit_t *ref) {
  uint8_t *occ = xmalloc(r->n);
  rt_trace_rays_t v = view(r);
  rt_error_t err;
  assert_int_equal(rt_trace_occluded(s->sc, &v, opt, occ, &err), RT_EOK);
  size_t odd = 0;
  for (size_t i = 0; i < r->n; i++) {
    assert_int_equal(occ[i], h[i].prim != RT_TRACE_MISS);
    if (occ[i] != embree_occluded(s, r, i)) {
      rt_trace_rays_t one = {r->o + 3 * i, r->d + 3 * i, r->tn + i, r->tf + i,
                             1};
      rt_trace_agreement_t ag;
      rt_trace_agreement(s->sc, &one, h + i, ref + i, REL_TOL, EDGE_TOL, &ag);
      if (ag.unexplained || ag.same_primitive)
        fail_msg("ray %zu: occluded %d, Embree says otherwise", i, occ[i]);
      odd++;
    }
  }
  print_message(
      "  any hit: %zu rays differ from rtcOccluded1, all classified\n", odd);
  free(occ);
}

static void check_scene(scene_t *s, size_t n) {
  rays_t r;
  rays_make(s, &r, n);
  rt_trace_hit_t *ref = xmalloc(sizeof(*ref) * n);
  rt_trace_hit_t *first = xmalloc(sizeof(*ref) * n);
  rt_trace_hit_t *h = xmalloc(sizeof(*ref) * n);
  for (size_t i = 0; i < n; i++)
    ref[i] = embree_hit(s, &r, i);
  rt_trace_rays_t v = view(&r);
  for (size_t c = 0; c < N_CONFIGS; c++) {
    if (!rt_trace_isa_supported(configs[c].isa)) {
      print_message("  %-32s skipped: this CPU lacks it\n", configs[c].name);
      continue;
    }
    rt_trace_stats_t st;
    rt_trace_options_t opt = options(&configs[c], &r, &st);
    rt_error_t err;
    assert_int_equal(rt_trace_intersect(s->sc, &v, &opt, h, &err), RT_EOK);
    check_agreement(s, &r, h, ref, configs[c].name);
    if (c == 0)
      memcpy(first, h, sizeof(*h) * n);
    size_t ties = same_as(h, first, n, configs[c].name);
    assert_true(ties <= n / 1000 + 2);
    assert_int_equal(st.groups, (n + configs[c].g - 1) / configs[c].g);
    if (!configs[c].beam)
      assert_int_equal(st.beam_culls, 0);
    if (c == 0 || c == 5)
      check_occlusion(s, &r, &opt, h, ref);
  }
  free(ref), free(first), free(h);
  rays_free(&r);
}

static void test_terrain_and_slivers(void **state) {
  (void)state;
  scene_t s;
  memset(&s, 0, sizeof(s));
  demo_rng_t g = {DEMO_RNG_SEED};
  demo_terrain(&s.m, 24, &g, 0, 1);
  random_triangles(&s.m, 300, &g);
  scene_open(&s);
  rt_trace_scene_info_t info;
  rt_trace_scene_info(s.sc, &info);
  assert_int_equal(info.triangles, s.m.nt);
  assert_true(info.mean_leaf_triangles >= 1 && info.mean_leaf_triangles <= 8);
  assert_true(info.mean_node_children > 2 && info.mean_node_children <= 8);
  check_scene(&s, 16384);
  scene_close(&s);
}

/* A scene whose leaves take more than 1 MB: its BVH arrays live in
 * mappings of their own on 2 MB boundaries (bvh.c), not on the heap. */
static void test_large_terrain(void **state) {
  (void)state;
  scene_t s;
  terrain_open(&s, 160);
  rt_trace_scene_info_t info;
  rt_trace_scene_info(s.sc, &info);
  assert_true(info.bytes > (size_t)1 << 20);
  check_scene(&s, 4096);
  scene_close(&s);
}

static void test_bunny(void **state) {
  (void)state;
  scene_t s;
  memset(&s, 0, sizeof(s));
  FILE *f = fopen(BUNNY, "r");
  if (f == NULL) {
    print_message("  %s is not here: skipped\n", BUNNY);
    skip();
  }
  fclose(f);
  assert_int_equal(demo_load_obj(&s.m, BUNNY, 0), 0);
  demo_mesh_bounds(&s.m);
  scene_open(&s);
  check_scene(&s, 16384);
  scene_close(&s);
}

/* The beam culls for tree groups of camera rays, never changes a hit
 * (above), and the tree's groups visit far fewer nodes than shuffled ones
 * (each visit amortized over more rays). */
static void test_beam_and_coherence(void **state) {
  (void)state;
  scene_t s;
  terrain_open(&s, 40);
  rays_t r;
  rays_make(&s, &r, 32768);
  rt_trace_rays_t v = view(&r);
  rt_trace_hit_t *h = xmalloc(sizeof(*h) * r.n);
  rt_trace_stats_t tree, shuf, nobeam;
  config_t c = {"", 1, 256, RT_TRACE_ISA_AUTO, 1, 1, 0, 0};
  rt_trace_options_t opt = options(&c, &r, &tree);
  opt.single_max = 0; /* every node a stream: the amortization compared */
  rt_error_t err;
  assert_int_equal(rt_trace_intersect(s.sc, &v, &opt, h, &err), RT_EOK);
  opt.beam = 0, opt.stats = &nobeam;
  assert_int_equal(rt_trace_intersect(s.sc, &v, &opt, h, &err), RT_EOK);
  opt.order = r.shuffle, opt.stats = &shuf;
  assert_int_equal(rt_trace_intersect(s.sc, &v, &opt, h, &err), RT_EOK);
  print_message(
      "  box tests: tree %llu (beam culls %llu), beam off %llu, "
      "shuffled %llu\n",
      (unsigned long long)tree.box_tests, (unsigned long long)tree.beam_culls,
      (unsigned long long)nobeam.box_tests, (unsigned long long)shuf.box_tests);
  assert_true(tree.beam_culls > 0);
  assert_true(tree.box_tests <= nobeam.box_tests);
  assert_true(tree.node_visits * 2 < shuf.node_visits);
  free(h);
  rays_free(&r);
  scene_close(&s);
}

/* The classifier must bite: a far triangle, a t off by 1 %, a hit where
 * Embree finds none in the middle of a triangle are all unexplained. */
static void test_agreement_catches_faults(void **state) {
  (void)state;
  scene_t s;
  terrain_open(&s, 16);
  rays_t r;
  rays_make(&s, &r, 4096);
  rt_trace_rays_t v = view(&r);
  rt_trace_hit_t *h = xmalloc(sizeof(*h) * r.n),
                 *ref = xmalloc(sizeof(*h) * r.n);
  rt_trace_options_t opt;
  rt_trace_options_default(&opt);
  rt_error_t err;
  assert_int_equal(rt_trace_intersect(s.sc, &v, &opt, h, &err), RT_EOK);
  for (size_t i = 0; i < r.n; i++)
    ref[i] = embree_hit(&s, &r, i);
  size_t a = 0, b = 0; /* two camera rays that hit */
  while (h[a].prim == RT_TRACE_MISS || h[a].prim != ref[a].prim ||
         h[a].u < 0.3f || h[a].v < 0.3f)
    a++;
  for (b = a + 1; h[b].prim == RT_TRACE_MISS || h[b].prim != ref[b].prim ||
                  h[b].u < 0.3f || h[b].v < 0.3f;
       b++)
    ;
  rt_trace_agreement_t ag;
  rt_trace_agreement(s.sc, &v, h, ref, REL_TOL, EDGE_TOL, &ag);
  size_t base = ag.unexplained;
  assert_int_equal(base, 0);
  h[a].prim = (h[a].prim + s.m.nt / 2) % (uint32_t)s.m.nt; /* far away */
  h[b].t *= 1.01f;
  rt_trace_agreement(s.sc, &v, h, ref, REL_TOL, EDGE_TOL, &ag);
  assert_int_equal(ag.unexplained, 2);
  h[b].t /= 1.01f;
  ref[a] = h[a] = (rt_trace_hit_t){h[b].prim, h[b].t, h[b].u, h[b].v};
  ref[b].prim = RT_TRACE_MISS; /* Embree "misses" an interior hit */
  rt_trace_agreement(s.sc, &v, h, ref, REL_TOL, EDGE_TOL, &ag);
  assert_int_equal(ag.unexplained, 1);
  free(h), free(ref);
  rays_free(&r);
  scene_close(&s);
}

/* tnear < 0 reaches back behind the origin (tnear < t < tfar holds for
 * any sign): a triangle at t = -1 is hit, by every ISA and path, and
 * occludes. Its box lies wholly at negative t, where a slack that scaled
 * tmax instead of widening it by its magnitude lost it. */
static void test_negative_tnear(void **state) {
  (void)state;
  float v[3 * 3 * 40];
  uint32_t t[3 * 40];
  const float near[9] = {-1, -1, -1, -1, 1, -1, -1, 0, 1};
  memcpy(v, near, sizeof(near));
  for (int i = 1; i < 40; i++) /* far away, so the BVH has inner nodes */
    for (int k = 0; k < 9; k++)
      v[9 * i + k] = near[k] + (k % 3 == 0 ? 100.0f + 3.0f * i : 0.0f);
  for (uint32_t i = 0; i < 3 * 40; i++)
    t[i] = i;
  rt_trace_scene_t *sc;
  rt_error_t err;
  assert_int_equal(rt_trace_scene_new(v, 120, t, 40, &sc, &err), RT_EOK);
  const float o[3] = {0, 0, 0}, d[3] = {1, 0, 0}, tn = -10.0f;
  rt_trace_rays_t rays = {o, d, &tn, NULL, 1};
  for (int i = 0; i < 2; i++) {
    if (!rt_trace_isa_supported(kernel_isas[i]))
      continue;
    for (uint32_t single = 0; single <= 4; single += 4) {
      rt_trace_options_t opt;
      rt_trace_options_default(&opt);
      opt.isa = kernel_isas[i], opt.single_max = single;
      rt_trace_hit_t h;
      uint8_t occ = 0;
      assert_int_equal(rt_trace_intersect(sc, &rays, &opt, &h, &err), RT_EOK);
      assert_int_equal(h.prim, 0);
      assert_true(h.t == -1.0f);
      assert_int_equal(rt_trace_occluded(sc, &rays, &opt, &occ, &err), RT_EOK);
      assert_int_equal(occ, 1);
    }
  }
  rt_trace_scene_free(sc);
}

/* A ray with a NaN or infinite direction is invalid (a miss) and must not
 * spoil its group's mean direction, which orders every node's children
 * for the group: with one such ray among coherent camera rays, the group
 * makes no more box tests than without it. */
static void test_invalid_ray_keeps_group_order(void **state) {
  (void)state;
  scene_t s;
  terrain_open(&s, 40);
  rays_t r;
  rays_make(&s, &r, 4096);
  rt_trace_rays_t v = view(&r);
  v.n = r.n / 4; /* the camera rays: one coherent group */
  rt_trace_hit_t *h = xmalloc(sizeof(*h) * v.n);
  const float d5 = r.d[3 * 5];
  for (int i = 0; i < 2; i++) {
    if (!rt_trace_isa_supported(kernel_isas[i]))
      continue;
    rt_trace_stats_t st[3];
    for (int bad = 0; bad < 3; bad++) {
      if (bad > 0) /* ray 5: a NaN, then an infinite component */
        r.d[3 * 5] = bad == 1 ? NAN : INFINITY;
      rt_trace_options_t opt;
      rt_trace_options_default(&opt);
      opt.isa = kernel_isas[i], opt.group_size = (uint32_t)v.n,
      opt.stats = &st[bad];
      rt_error_t err;
      assert_int_equal(rt_trace_intersect(s.sc, &v, &opt, h, &err), RT_EOK);
      if (bad > 0)
        assert_int_equal(h[5].prim, RT_TRACE_MISS);
    }
    print_message("  %s: box tests %llu, with a NaN ray %llu, an infinite "
                  "one %llu\n",
                  rt_trace_isa_name(kernel_isas[i]),
                  (unsigned long long)st[0].box_tests,
                  (unsigned long long)st[1].box_tests,
                  (unsigned long long)st[2].box_tests);
    assert_true(st[1].box_tests <= st[0].box_tests);
    assert_true(st[2].box_tests <= st[0].box_tests);
    r.d[3 * 5] = d5; /* a valid ray again for the next ISA */
  }
  free(h);
  rays_free(&r);
  scene_close(&s);
}

static void test_refusals(void **state) {
  (void)state;
  float v[9] = {0, 0, 0, 1, 0, 0, 0, 1, 0};
  uint32_t bad[3] = {0, 1, 3}, good[3] = {0, 1, 2};
  rt_trace_scene_t *sc = (rt_trace_scene_t *)1;
  rt_error_t err;
  assert_int_equal(rt_trace_scene_new(v, 3, bad, 1, &sc, &err),
                   RT_EINVALID_ARGUMENT);
  assert_null(sc);
  assert_non_null(strstr(err.msg, "names vertex 3 of 3"));
  assert_int_equal(rt_trace_scene_new(v, 3, good, 0, &sc, &err),
                   RT_EINVALID_ARGUMENT);
  assert_int_equal(rt_trace_scene_new(v, 3, good, 1, &sc, &err), RT_EOK);
  /* One triangle, a root that is a leaf: hit, miss, tfar short of it,
   * a zero direction and a NaN origin (never hit). */
  float o[15] = {0.2f, 0.2f, 1,    2, 2,   1, 0.2f, 0.2f,
                 1,    0.2f, 0.2f, 1, NAN, 0, 1};
  float d[15] = {0, 0, -1, 0, 0, -1, 0, 0, -1, 0, 0, 0, 0, 0, -1};
  float tf[5] = {INFINITY, INFINITY, 0.5f, INFINITY, INFINITY};
  rt_trace_rays_t rays = {o, d, NULL, tf, 5};
  rt_trace_hit_t h[5];
  rt_trace_options_t opt;
  rt_trace_options_default(&opt);
  assert_int_equal(rt_trace_intersect(sc, &rays, &opt, h, &err), RT_EOK);
  assert_int_equal(h[0].prim, 0);
  assert_true(h[0].t == 1.0f);
  assert_true(fabsf(h[0].u - 0.2f) < 1e-6f && fabsf(h[0].v - 0.2f) < 1e-6f);
  for (int i = 1; i < 5; i++)
    assert_int_equal(h[i].prim, RT_TRACE_MISS);
  opt.group_size = 0;
  assert_int_equal(rt_trace_intersect(sc, &rays, &opt, h, &err),
                   RT_EINVALID_ARGUMENT);
  assert_non_null(strstr(err.msg, "group_size must be in 1 .. 65536, got 0"));
  opt.group_size = 64, opt.threads = 0;
  assert_int_equal(rt_trace_intersect(sc, &rays, &opt, h, &err),
                   RT_EINVALID_ARGUMENT);
  opt.threads = 1, opt.isa = RT_TRACE_ISA_AVX2;
  assert_int_equal(rt_trace_intersect(sc, &rays, &opt, h, &err),
                   rt_trace_isa_supported(RT_TRACE_ISA_AVX2)
                       ? RT_EOK
                       : RT_EINVALID_ARGUMENT);
  assert_int_equal(rt_trace_intersect(sc, &rays, &opt, NULL, &err),
                   RT_EINVALID_ARGUMENT);
  rt_trace_scene_free(sc);
  rt_trace_scene_free(NULL);
}

int main(void) {
  const struct CMUnitTest tests[] = {
      cmocka_unit_test(test_refusals),
      cmocka_unit_test(test_terrain_and_slivers),
      cmocka_unit_test(test_large_terrain),
      cmocka_unit_test(test_negative_tnear),
      cmocka_unit_test(test_invalid_ray_keeps_group_order),
      cmocka_unit_test(test_bunny),
      cmocka_unit_test(test_beam_and_coherence),
      cmocka_unit_test(test_agreement_catches_faults),
  };
  return cmocka_run_group_tests(tests, NULL, NULL);
}
