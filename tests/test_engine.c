/* The device path against the reference builder, byte for byte, on the
 * hard cases of issue #2 and on random batches of every distribution, under
 * both leaf orders; the host path (rt_host_build) against it on the same
 * cases; and the engine's argument binder. The engine's host path is off
 * here (the device builds every batch) except in test_host_path. */
#include <float.h>
#include <math.h>
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/resource.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cmocka.h>

#include "client/rays/rays.h"
#include "server/engine/contract.h"
#include "server/engine/launch.h"
#include "server/engine/state.h"
#include "server/engine/tuning.h"
#include "tests/support/fixture.h"

static rt_engine_t *engine;
static int profile_at_open; /* $RAYTREE_PROFILE's, as the engine took it */

static int open_engine(void **state) {
  (void)state;
  if ((engine = rt_test_engine_open()) == NULL)
    return -1;
  rt_engine_set_host_max(engine, 0);
  profile_at_open = engine->profile;
  return 0;
}

/* After every test, passed or failed: the knobs tests turn back where
 * open_engine left them, so a failure in one does not run the next under
 * its settings. */
static int restore_engine(void **state) {
  (void)state;
  engine->local_max = RT_LOCAL_MAX;
  engine->reduce_apart = engine->dev.is_gpu;
  engine->rec_cap_most = 0;
  engine->hist_in_keys = !engine->dev.is_gpu;
  engine->number_apart = RT_NUMBER_APART;
  engine->stream_min_pairs = RT_STREAM_MIN_PAIRS;
  engine->profile = profile_at_open;
  rt_engine_set_host_max(engine, 0);
  return 0;
}

static int close_engine(void **state) {
  (void)state;
  rt_engine_close(engine);
  return 0;
}

/* The host path is checked on batches up to this long (it finds every
 * cell index by search: slow for big ones, and those go to the device). */
#define TEST_HOST_MOST 70000

typedef rt_code_t (*builder_t)(const rt_batch_t *, const rt_options_t *,
                               rt_tree_t *, rt_error_t *);

static rt_code_t device_build(const rt_batch_t *b, const rt_options_t *opt,
                              rt_tree_t *out, rt_error_t *err) {
  return rt_engine_build(engine, b, opt, out, err);
}

/* Builds with `builder` and the reference and requires the same result:
 * the same tree byte for byte, or the same error code and message. */
static void expect_builder(builder_t builder, const char *name,
                           const rt_rays_t *r, const rt_options_t *opt,
                           const char *what) {
  rt_batch_t b = rt_rays_batch(r);
  rt_tree_t dev, ref;
  rt_error_t e1 = {0}, e2 = {0};
  rt_code_t c1 = builder(&b, opt, &dev, &e1);
  rt_code_t c2 = rt_reference_build(&b, opt, &ref, &e2);
  if (c1 != c2 || strcmp(e1.msg, e2.msg))
    fail_msg("%s: %s %s '%s', reference %s '%s'", what, name, rt_code_name(c1),
             e1.msg, rt_code_name(c2), e2.msg);
  if (c1 == RT_EOK) {
    char msg[256];
    if (rt_tree_diff(&dev, &ref, msg, sizeof(msg)))
      fail_msg("%s, %s (n=%zu leaf %u depth %u uv %d want %u order %d): %s",
               what, name, r->n, opt->leaf_size, opt->max_depth,
               (int)opt->uv_bounds, opt->want, (int)opt->leaf_order, msg);
    rt_tree_free(&dev);
    rt_tree_free(&ref);
  }
}

/* The device path and, on batches it takes, the host path against the
 * reference. */
static void expect_same_order(const rt_rays_t *r, const rt_options_t *opt,
                              const char *what) {
  expect_builder(device_build, "device", r, opt, what);
  if (r->n <= TEST_HOST_MOST)
    expect_builder(rt_host_build, "host path", r, opt, what);
}

/* The same under both leaf orders. */
static void expect_same_opt(const rt_rays_t *r, const rt_options_t *opt,
                            const char *what) {
  rt_options_t o = *opt;
  expect_same_order(r, &o, what);
  o.leaf_order = RT_LEAF_ORDER_INDEX;
  expect_same_order(r, &o, what);
}

/* The same under several option sets: defaults, node bounds, full uv,
 * small leaves and shallow depth. */
static void expect_same(const rt_rays_t *r, const char *what) {
  rt_options_t opt;
  rt_options_default(&opt);
  opt.want |= RT_WANT_NODE_BOUNDS;
  expect_same_opt(r, &opt, what);
  opt.uv_bounds = RT_UV_FULL;
  opt.leaf_size = 3;
  expect_same_opt(r, &opt, what);
  opt.uv_bounds = RT_UV_TIGHT;
  opt.leaf_size = 1;
  opt.max_depth = 4;
  expect_same_opt(r, &opt, what);
}

static void set_ray(rt_rays_t *r, size_t i, float ox, float oy, float oz,
                    float dx, float dy, float dz) {
  float *o = r->origins + 3 * i, *d = r->directions + 3 * i;
  o[0] = ox, o[1] = oy, o[2] = oz, d[0] = dx, d[1] = dy, d[2] = dz;
}

/* Origins exactly on the exact cell boundaries of depth 11, and one ulp
 * either side, between rays that pin the bounds. */
static void test_points_on_boundaries(void **state) {
  (void)state;
  const float bounds[][2] = {{0, 1},
                             {-3, 7},
                             {-FLT_MAX, FLT_MAX},
                             {1e30f, 1.0000001e30f},
                             {-1e-40f, 3e-41f}};
  for (size_t c = 0; c < sizeof(bounds) / sizeof(*bounds); c++) {
    float lo = bounds[c][0], hi = bounds[c][1];
    rt_rays_t r;
    assert_int_equal(rt_rays_alloc(&r, 2 + 3 * 600), 0);
    set_ray(&r, 0, lo, lo, lo, 1, 0.1f, 0.2f);
    set_ray(&r, 1, hi, hi, hi, 1, -0.1f, -0.2f);
    uint64_t s = c + 1;
    for (size_t i = 0; i < 600; i++) {
      uint32_t j = 1 + (uint32_t)(rt_rng_next(&s) % 2047);
      float b = rt_boundary(lo, hi, 11, j);
      float xs[3] = {b, nextafterf(b, -INFINITY), nextafterf(b, INFINITY)};
      for (int k = 0; k < 3; k++) {
        float x = fminf(hi, fmaxf(lo, xs[k]));
        set_ray(&r, 2 + 3 * i + k, x, xs[(k + 1) % 3] < lo ? lo : x, x, 1,
                0.05f, 0.0f);
      }
    }
    expect_same(&r, "points on boundaries");
    rt_rays_free(&r);
  }
}

/* u, v on boundaries: directions whose quotients land on boundaries of
 * the full [-1, 1] range (multiples of 2^-10) and their neighbours. */
static void test_uv_on_boundaries(void **state) {
  (void)state;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 3 * 2048), 0);
  for (int j = 0; j < 2048; j++) {
    float u = -1.0f + j * (1.0f / 1024.0f);
    float us[3] = {u, nextafterf(u, -2), nextafterf(u, 2)};
    for (int k = 0; k < 3; k++)
      set_ray(&r, 3 * j + k, 0, 0, 0, 1, fmaxf(-1, fminf(1, us[k])),
              -fmaxf(-1, fminf(1, us[(k + 1) % 3])));
  }
  rt_options_t opt;
  rt_options_default(&opt);
  opt.uv_bounds = RT_UV_FULL;
  opt.leaf_size = 1;
  expect_same_opt(&r, &opt, "uv on full-range boundaries");
  expect_same(&r, "uv on boundaries");
  rt_rays_free(&r);
}

/* Extreme magnitudes: bounds near +-FLT_MAX, huge offsets with tiny
 * extents, denormal and huge directions. */
static void test_extreme_values(void **state) {
  (void)state;
  rt_rays_t r;
  const size_t n = 4000;
  assert_int_equal(rt_rays_alloc(&r, n), 0);
  uint64_t s = 11;
  for (size_t i = 0; i < n; i++) {
    float t = rt_rng_float(&s) * 2 - 1, w = rt_rng_float(&s) * 2 - 1;
    switch (i % 4) {
    case 0: /* near +-FLT_MAX */
      set_ray(&r, i, t * FLT_MAX, w * FLT_MAX, i & 8 ? FLT_MAX : -FLT_MAX,
              FLT_MAX, t * FLT_MAX, -w * FLT_MAX);
      break;
    case 1: /* a huge offset, a few ulps of extent */
      set_ray(&r, i, 3e37f + (float)(i % 7) * 4e30f, -1e20f, 1e-30f, t, 1.0f,
              w);
      break;
    case 2: /* denormal directions */
      set_ray(&r, i, t, w, 0, 1e-45f * (float)(1 + i % 5), t * 1e-44f,
              -0x1p-149f * (float)(i % 3));
      break;
    default: /* huge and tiny components together */
      set_ray(&r, i, 1e-44f * t, 1e-40f, w, t * 1e38f, 1e-45f, w * 3e38f);
    }
  }
  expect_same(&r, "extreme values");
  rt_rays_free(&r);
}

/* Directions on cube edges and corners (ties of the major axis), and
 * signed zeros everywhere. */
static void test_ties_and_signed_zeros(void **state) {
  (void)state;
  rt_rays_t r;
  const size_t n = 27 * 8 * 4;
  assert_int_equal(rt_rays_alloc(&r, n), 0);
  size_t i = 0;
  const float vals[3] = {-1.0f, 0.0f, 1.0f};
  for (int a = 0; a < 3; a++)
    for (int b = 0; b < 3; b++)
      for (int c = 0; c < 3; c++)
        for (int zs = 0; zs < 8; zs++)
          for (int m = 0; m < 4; m++) {
            float d[3] = {vals[a], vals[b], vals[c]};
            for (int k = 0; k < 3; k++)
              if (d[k] == 0 && (zs >> k & 1))
                d[k] = -0.0f;
            float o0 = zs & 1 ? -0.0f : 0.0f, o1 = m & 1 ? -0.0f : 0.5f;
            set_ray(&r, i++, o0, o1, (float)m, d[0] * (m + 1), d[1] * (m + 1),
                    d[2] * (m + 1));
          }
  rt_options_t opt;
  rt_options_default(&opt);
  opt.invalid = RT_INVALID_SEPARATE; /* (0, 0, 0) directions are in there */
  opt.leaf_size = 2;
  opt.want |= RT_WANT_NODE_BOUNDS;
  expect_same_opt(&r, &opt, "ties and signed zeros");
  opt.invalid = RT_INVALID_REJECT;
  expect_same_opt(&r, &opt, "ties and signed zeros, reject");
  rt_rays_free(&r);
}

/* Every set of varying dimensions that leaves out origin coordinates,
 * and one without u: rt_keys has constant copies of its loop for some
 * sets (all five, the origin alone, u and v alone, all but oy: fixed = 2
 * here) and a general copy for the rest (the other sets here). Batches
 * of 20000 rays (keys launched behind classify) and 70000 (the first sort
 * counted by the keys), against the reference under both orders. */
static void test_varying_dims(void **state) {
  (void)state;
  const size_t sizes[] = {20000, 70000};
  for (size_t z = 0; z < sizeof sizes / sizeof sizes[0]; z++) {
    rt_rays_t r;
    assert_int_equal(rt_rays_alloc(&r, sizes[z]), 0);
    rt_options_t opt;
    rt_options_default(&opt);
    for (unsigned fixed = 1; fixed < 8; fixed++) { /* origin coordinates */
      rt_rays_generate(&r, RT_DIST_UNIFORM, 30 + fixed);
      for (size_t i = 0; i < r.n; i++)
        for (int k = 0; k < 3; k++)
          if (fixed >> k & 1)
            r.origins[3 * i + k] = 0.25f;
      char what[64];
      snprintf(what, sizeof what, "%zu rays, origin axes %u fixed", r.n, fixed);
      expect_same_opt(&r, &opt, what);
    }
    /* Directions in the xz plane, major axis +x: u = dy / dx is 0. */
    uint64_t s = 12;
    for (size_t i = 0; i < r.n; i++)
      set_ray(&r, i, rt_rng_float(&s), rt_rng_float(&s), rt_rng_float(&s), 1.0f,
              0.0f, 1.8f * rt_rng_float(&s) - 0.9f);
    expect_same_opt(&r, &opt, "u fixed");
    rt_rays_free(&r);
  }
}

/* Degenerate batches: identical rays, one origin, one direction, 0 and 1
 * rays. */
static void test_degenerate_batches(void **state) {
  (void)state;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 5000), 0);
  for (size_t i = 0; i < r.n; i++)
    set_ray(&r, i, 1, 2, 3, -0.3f, 0.2f, 0.9f);
  expect_same(&r, "identical rays");
  rt_rays_generate(&r, RT_DIST_CAMERA, 5);
  expect_same(&r, "pinhole camera");
  rt_rays_generate(&r, RT_DIST_DIRECTIONAL, 5);
  expect_same(&r, "directional light");
  /* A dimension constant in one root but not in another keeps its key bits
   * (only those constant in every root are left out): one origin in +Z,
   * origins along y in -X, one direction in +Y; oz is 2 everywhere, so
   * it alone is left out. */
  uint64_t s = 8;
  for (size_t i = 0; i < r.n; i++) {
    float a = rt_rng_float(&s), c = rt_rng_float(&s);
    if (i % 3 == 0)
      set_ray(&r, i, 0.5f, 0.5f, 2.0f, a - 0.5f, c - 0.5f, 1.0f);
    else if (i % 3 == 1)
      set_ray(&r, i, 2.0f, a, 2.0f, -1.0f, 0.3f * c, 0.2f);
    else
      set_ray(&r, i, a, c, 2.0f, 0.1f, 1.0f, 0.2f);
  }
  expect_same(&r, "dimensions constant in some roots");
  /* One dimension varies: origins along x, one direction (1 bit a level). */
  for (size_t i = 0; i < r.n; i++)
    set_ray(&r, i, rt_rng_float(&s), 1.0f, 2.0f, 0.3f, -0.2f, 1.0f);
  expect_same(&r, "one varying dimension");
  r.n = 1;
  expect_same(&r, "one ray");
  r.n = 0;
  expect_same(&r, "no rays");
  r.n = 5000;
  rt_rays_free(&r);
}

/* leaf_size and max_depth at their edges. */
static void test_option_edges(void **state) {
  (void)state;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 20000), 0);
  rt_rays_generate(&r, RT_DIST_CLUSTERED, 9);
  const uint32_t leaves[] = {1, 2, 64, 1000, RT_MAX_LEAF_SIZE};
  const uint32_t depths[] = {0, 1, 2, 11};
  for (size_t a = 0; a < sizeof(leaves) / sizeof(*leaves); a++)
    for (size_t b = 0; b < sizeof(depths) / sizeof(*depths); b++) {
      rt_options_t opt;
      rt_options_default(&opt);
      opt.leaf_size = leaves[a];
      opt.max_depth = depths[b];
      expect_same_opt(&r, &opt, "option edges");
    }
  rt_options_t bad;
  rt_options_default(&bad);
  bad.max_depth = 12;
  expect_same_opt(&r, &bad, "max_depth 12");
  for (unsigned w = 0; w < 8; w++) {
    rt_options_t opt;
    rt_options_default(&opt);
    opt.want = w;
    expect_same_opt(&r, &opt, "want combinations");
  }
  rt_rays_free(&r);
}

/* Invalid rays under both policies: the same count, first index and
 * reason in the error; the same invalid list. */
static void test_invalid_rays(void **state) {
  (void)state;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 30000), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 2);
  r.directions[3 * 20001 + 1] = INFINITY;
  /* 790: in the second half of a classify step of 32 rays, so that the
   * first index counts the half. */
  r.origins[3 * 790] = NAN;
  r.directions[3 * 29999] = r.directions[3 * 29999 + 1] =
      r.directions[3 * 29999 + 2] = -0.0f;
  rt_options_t opt;
  rt_options_default(&opt);
  expect_same_opt(&r, &opt, "invalid, reject");
  rt_batch_t b = rt_rays_batch(&r);
  rt_tree_t t;
  rt_error_t err;
  assert_int_equal(rt_engine_build(engine, &b, &opt, &t, &err),
                   RT_EINVALID_RAY);
  assert_non_null(strstr(err.msg, "3 rays are invalid; the first is ray 790"));
  opt.invalid = RT_INVALID_SEPARATE;
  opt.want |= RT_WANT_NODE_BOUNDS;
  expect_same_opt(&r, &opt, "invalid, separate");
  assert_int_equal(rt_engine_build(engine, &b, &opt, &t, &err), RT_EOK);
  assert_int_equal(t.n_invalid, 3);
  assert_int_equal(t.invalid[0], 790);
  assert_int_equal(t.invalid[2], 29999);
  rt_tree_free(&t);
  /* Every ray invalid. */
  for (size_t i = 0; i < r.n; i++)
    r.origins[3 * i] = -INFINITY;
  expect_same_opt(&r, &opt, "all invalid, separate");
  rt_rays_free(&r);
  /* Enough rays that the first sort takes a level: the keys stage groups
   * the pairs by face with the invalid ones last, and the first sort takes
   * the invalid group as a segment of its own. */
  assert_int_equal(rt_rays_alloc(&r, 300000), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 12);
  for (size_t i = 5; i < r.n; i += 997)
    r.directions[3 * i + i % 3] = NAN;
  expect_same_opt(&r, &opt, "every 997th ray invalid, separate");
  rt_rays_free(&r);
}

/* Random batches of several sizes and every distribution; sizes go up and
 * down so resident buffers are reused and grown. */
static void test_random_batches(void **state) {
  (void)state;
  const size_t sizes[] = {1000, 65543, 7, 250000, 4096};
  for (size_t s = 0; s < sizeof(sizes) / sizeof(*sizes); s++)
    for (int d = 0; d < RT_DIST_COUNT; d++) {
      rt_rays_t r;
      assert_int_equal(rt_rays_alloc(&r, sizes[s]), 0);
      rt_rays_generate(&r, (rt_dist_t)d, 100 + s);
      char what[64];
      snprintf(what, sizeof(what), "%s n=%zu", rt_dist_name(d), sizes[s]);
      rt_options_t opt;
      rt_options_default(&opt);
      if (sizes[s] > 100000)
        expect_same_opt(&r, &opt, what);
      else
        expect_same(&r, what);
      rt_rays_free(&r);
    }
}

/* The local sort's limit in the tests that go past it: RT_LOCAL_MAX itself
 * would make them 4x longer. */
#define TEST_LOCAL_MAX 262144

/* A cluster too long for the local sort (over its limit in one
 * cell for several levels) takes the blocked radix passes, which skip the
 * levels where no key varies; half the rays elsewhere. */
static void test_long_cluster(void **state) {
  (void)state;
  rt_rays_t r;
  engine->local_max = TEST_LOCAL_MAX;
  assert_int_equal(rt_rays_alloc(&r, TEST_LOCAL_MAX + TEST_LOCAL_MAX / 2), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 21);
  uint64_t s = 5;
  for (size_t i = 0; i < r.n; i++) /* 3 in 4 in the cluster, in pairs */
    for (size_t k = 0; k < 3 && i % 4; k++) {
      float o = 0.3f + 1e-4f * rt_rng_float(&s);
      float d = (k == 2 ? 1.0f : 0.2f) + 1e-3f * rt_rng_float(&s);
      r.origins[3 * i + k] = i % 4 == 3 ? r.origins[3 * i - 3 + k] : o;
      r.directions[3 * i + k] = i % 4 == 3 ? r.directions[3 * i - 3 + k] : d;
    }
  rt_options_t opt;
  rt_options_default(&opt);
  expect_same_opt(&r, &opt, "a cluster over the local sort's limit");
  /* Roots as leaves over the limit: blocked passes over all key
   * bits, an odd number of them (7 of 55 bits), copied back at the end. */
  opt.leaf_size = RT_MAX_LEAF_SIZE;
  expect_same_opt(&r, &opt, "leaves over the local sort's limit");
  rt_rays_free(&r);
  /* Leaves longer than the local sort takes beside nodes that split, in
   * one level: the long nodes' radix passes sort those leaves no further,
   * so they must still get the leaf sort (a bug until 2026-12: leaf_size
   * over RT_LOCAL_MAX left such leaves in index order). */
  engine->local_max = 30;
  assert_int_equal(rt_rays_alloc(&r, 20000), 0);
  rt_rays_generate(&r, RT_DIST_CLUSTERED, 7);
  opt.leaf_size = 64;
  opt.max_depth = 8;
  expect_same_opt(&r, &opt, "leaves over the local sort's limit beside splits");
  rt_rays_free(&r);
  engine->local_max = RT_LOCAL_MAX;
}

/* Under leaf_order = index, a node longer than the subtree walk takes
 * (RT_SUBTREE_MAX) but within the local sort's limit is sorted whole by
 * key and walked, and its leaves are put back in index order after
 * (tree.c, refine_level; leaves.c): a tight cluster of 150K of 200K rays,
 * the reference's trees under both orders, with two leaf sizes. */
static void test_index_long_nodes(void **state) {
  (void)state;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 200000), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 23);
  uint64_t s = 9;
  for (size_t i = 0; i < r.n; i++) /* 3 in 4 in the cluster */
    for (size_t k = 0; k < 3 && i % 4; k++) {
      r.origins[3 * i + k] = 0.3f + 1e-3f * rt_rng_float(&s);
      r.directions[3 * i + k] =
          (k == 2 ? 1.0f : 0.2f) + 1e-2f * rt_rng_float(&s);
    }
  rt_options_t opt;
  rt_options_default(&opt);
  opt.leaf_order = RT_LEAF_ORDER_INDEX;
  const uint64_t whole = engine->long_sorted_whole;
  expect_same_order(&r, &opt, "a cluster past the subtree walk's limit");
  if (engine->long_sorted_whole == whole)
    fail_msg("under index, no long node was sorted whole by key");
  opt.leaf_order = RT_LEAF_ORDER_KEY; /* expect_same_opt takes both */
  expect_same_opt(&r, &opt, "the same, both orders");
  opt.leaf_size = 5;
  expect_same_opt(&r, &opt, "the same, leaves of 5");
  rt_rays_free(&r);
}

/* Under leaf_order = key, segments of coherent rays (pixel order) whose
 * leaves keep few bits below them take the index walk and then a sort of
 * each leaf (kernels/subtree.cl, coherent_leaves), against the reference:
 * 200K rays, 16 segments at level 2 of 2-bit levels; leaves at max_depth
 * (nothing below), with 2 to 6 bits below, and leaves of 3 (sorted by
 * insertion); once with subtree regions too small (the walk still sorts
 * every leaf, the host finds the children); and camera rays in random
 * order, which take the radix passes. */
static void test_coherent_key_walk(void **state) {
  (void)state;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 200000), 0);
  const rt_dist_t dists[] = {RT_DIST_PIXELS, RT_DIST_CAMERA};
  const struct {
    unsigned depth;
    uint32_t leaf_size, rec_cap_most;
  } cases[] = {{7, 16, 0},  {8, 16, 0}, {9, 64, 0},
               {10, 16, 0}, {11, 3, 0}, {9, 64, 40}};
  for (size_t d = 0; d < sizeof(dists) / sizeof(*dists); d++) {
    rt_rays_generate(&r, dists[d], 41 + d);
    for (size_t c = 0; c < sizeof(cases) / sizeof(*cases); c++) {
      rt_options_t opt;
      rt_options_default(&opt);
      opt.max_depth = cases[c].depth;
      opt.leaf_size = cases[c].leaf_size;
      engine->rec_cap_most = cases[c].rec_cap_most;
      char what[96];
      snprintf(what, sizeof(what), "%s, max_depth %u, leaves of %u%s",
               rt_dist_name(dists[d]), opt.max_depth, opt.leaf_size,
               cases[c].rec_cap_most ? ", regions of 40" : "");
      expect_same_order(&r, &opt, what);
    }
  }
  engine->rec_cap_most = 0;
  rt_rays_free(&r);
}

/* Subtree regions too small for their subtrees (rt_sort_subtree): such a
 * segment's children are found on the device level by level instead,
 * alone (every region full at its first child) or beside segments whose
 * subtrees fit, in the same level. */
static void test_subtree_overflow(void **state) {
  (void)state;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 120000), 0);
  const rt_dist_t dists[] = {RT_DIST_UNIFORM, RT_DIST_CAMERA,
                             RT_DIST_CLUSTERED};
  const uint32_t caps[] = {1, 40, 400};
  for (size_t d = 0; d < sizeof(dists) / sizeof(*dists); d++) {
    rt_rays_generate(&r, dists[d], 80 + d);
    for (size_t c = 0; c < sizeof(caps) / sizeof(*caps); c++) {
      engine->rec_cap_most = caps[c];
      char what[64];
      snprintf(what, sizeof(what), "%s, regions of %u records",
               rt_dist_name(dists[d]), caps[c]);
      rt_options_t opt;
      rt_options_default(&opt);
      opt.want |= RT_WANT_NODE_BOUNDS;
      expect_same_opt(&r, &opt, what);
      opt.leaf_size = 5;
      expect_same_opt(&r, &opt, what);
    }
  }
  /* A cluster past RT_SUBTREE_MAX: the local sort takes it whole, and the
   * nodes below it are walked (already in key order) once short enough,
   * some of them outgrowing their regions. */
  rt_rays_free(&r);
  assert_int_equal(rt_rays_alloc(&r, 200000), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 90);
  uint64_t seed = 9;
  for (size_t i = 0; i < r.n; i++) /* 3 in 4 in one tight cluster */
    for (size_t k = 0; k < 3 && i % 4; k++) {
      r.origins[3 * i + k] = 0.3f + 0.02f * rt_rng_float(&seed);
      r.directions[3 * i + k] =
          (k == 2 ? 1.0f : 0.2f) + 1e-3f * rt_rng_float(&seed);
    }
  for (size_t c = 0; c < sizeof(caps) / sizeof(*caps); c++) {
    engine->rec_cap_most = caps[c];
    rt_options_t opt;
    rt_options_default(&opt);
    expect_same_order(&r, &opt, "a long cluster, walked");
  }
  engine->rec_cap_most = 0;
  rt_rays_free(&r);
}

/* A root whose two-level ("wide") step in the index walk would leave the
 * walk's stack too little room below it (kernels/subtree.cl): 640 of its
 * 1024 cells two levels down hold 24 rays each, leaves hold 4, so the
 * step would push 640 nodes that split again; it must narrow. 24 rays a
 * cell fill the buckets enough for a wide step, so only the stack check
 * stops it. */
static void test_wide_step_stack(void **state) {
  (void)state;
  const uint32_t cells = 640, per = 24;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 2 + (size_t)cells * per), 0);
  /* Two rays pin the +X root's bounds to [0, 1] in the origins and
   * [-0.5, 0.5] in u and v. */
  set_ray(&r, 0, 0, 0, 0, 1, -0.5f, -0.5f);
  set_ray(&r, 1, 1, 1, 1, 1, 0.5f, 0.5f);
  uint64_t s = 17;
  for (uint32_t c = 0, i = 2; c < cells; c++) {
    /* Cell c of the 1024: two bits a dimension, 1024 / 640 apart. */
    uint32_t cell = (uint32_t)((uint64_t)c * 1024 / cells), q[RT_DIMS];
    for (int k = 0; k < RT_DIMS; k++)
      q[k] = (cell >> (2 * (RT_DIMS - 1 - k))) & 3;
    for (uint32_t j = 0; j < per; j++, i++) {
      float x[RT_DIMS];
      for (int k = 0; k < RT_DIMS; k++) /* inside the cell, off its edges */
        x[k] = (q[k] + 0.1f + 0.8f * rt_rng_float(&s)) / 4;
      set_ray(&r, i, x[0], x[1], x[2], 1, x[3] - 0.5f, x[4] - 0.5f);
    }
  }
  rt_options_t opt;
  rt_options_default(&opt);
  opt.leaf_size = 4;
  opt.leaf_order = RT_LEAF_ORDER_INDEX;
  expect_same_order(&r, &opt, "a wide step with no room on the stack");
  opt.want |= RT_WANT_NODE_BOUNDS;
  opt.max_depth = 6;
  expect_same_order(&r, &opt, "a wide step with no room on the stack");
  rt_rays_free(&r);
}

/* Stage 2 as a launch of its own, as on a GPU (kernels/classify.cl): the
 * same trees, counts and invalid-ray errors. */
static void test_reduce_apart(void **state) {
  (void)state;
  engine->reduce_apart = 1;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 70000), 0);
  for (int d = 0; d < RT_DIST_COUNT; d++) {
    rt_rays_generate(&r, (rt_dist_t)d, 40 + d);
    r.directions[3 * 777 + 1] = NAN;
    rt_options_t opt;
    rt_options_default(&opt);
    expect_same_opt(&r, &opt, "reduced apart, reject");
    opt.invalid = RT_INVALID_SEPARATE;
    opt.uv_bounds = RT_UV_FULL;
    expect_same_opt(&r, &opt, "reduced apart, separate");
  }
  rt_rays_free(&r);
  engine->reduce_apart = 0;
}

/* Levels numbered by two threads (split_level, every level with at least
 * one child here) give the reference's trees: parents whose children come
 * from subtree records, from the device (regions too small, long nodes),
 * and both in one level, under both orders; a level whose second half is
 * empty (one parent). */
static void test_numbered_apart(void **state) {
  (void)state;
  const uint32_t was = engine->number_apart;
  engine->number_apart = 1;
  const uint64_t levels = engine->levels_apart;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 60000), 0);
  /* Regions without limit, regions too small (device parents only), and
   * a local sort's limit so low that short nodes get records while long
   * ones stay on the device: levels of both kinds of parent. */
  const struct {
    uint32_t rec_cap, local_max;
  } cases[] = {{0, RT_LOCAL_MAX}, {40, RT_LOCAL_MAX}, {0, 2000}};
  for (int d = 0; d < RT_DIST_COUNT; d++) {
    rt_rays_generate(&r, (rt_dist_t)d, 120 + d);
    for (size_t c = 0; c < sizeof(cases) / sizeof(*cases); c++) {
      engine->rec_cap_most = cases[c].rec_cap;
      engine->local_max = cases[c].local_max;
      char what[128];
      snprintf(what, sizeof(what),
               "%s, two threads a level, regions of %u, local sorts to %u",
               rt_dist_name((rt_dist_t)d), cases[c].rec_cap,
               cases[c].local_max);
      rt_options_t opt;
      rt_options_default(&opt);
      opt.invalid = RT_INVALID_SEPARATE;
      expect_same_opt(&r, &opt, what);
      opt.leaf_size = 7;
      expect_same_opt(&r, &opt, what);
    }
  }
  engine->rec_cap_most = 0;
  engine->local_max = RT_LOCAL_MAX;
  engine->number_apart = was;
  rt_rays_free(&r);
  if (engine->levels_apart == levels)
    fail_msg("no level was numbered by two threads");
}

/* The reference's trees with the first sort counted by the keys stage and
 * by its own passes, under both orders, invalid rays listed apart: the
 * batch r with `what` in the messages. */
static void expect_same_first_sorts(const rt_rays_t *r, const char *what) {
  rt_options_t opt;
  rt_options_default(&opt);
  opt.invalid = RT_INVALID_SEPARATE;
  for (int counted = 1; counted >= 0; counted--) {
    char msg[128];
    snprintf(msg, sizeof(msg), "%s, first sort %s", what,
             counted ? "counted by the keys" : "by its own passes");
    engine->hist_in_keys = counted;
    expect_same_opt(r, &opt, msg);
  }
}

/* The first sort from the histogram the keys stage counts (a CPU device:
 * face and first levels in one digit, rt_plan_first_sort) and from its own
 * passes by face group give the reference's trees, invalid rays among
 * them (a camera's first sort covers two levels, whose nodes the counted
 * one splits from its digit starts); the counted one launches no
 * histogram pass for the first sort, and no search for the roots'
 * children. */
static void test_first_sort_counted(void **state) {
  (void)state;
  const struct {
    rt_dist_t d;
    size_t n;
  } cases[] = {{RT_DIST_UNIFORM, 200000},   {RT_DIST_PIXELS, 300000},
               {RT_DIST_CAMERA, 150000},    {RT_DIST_DIRECTIONAL, 200000},
               {RT_DIST_CLUSTERED, 100000}, {RT_DIST_HEMISPHERE, 40000}};
  const int was = engine->hist_in_keys;
  for (size_t c = 0; c < sizeof(cases) / sizeof(*cases); c++) {
    rt_rays_t r;
    assert_int_equal(rt_rays_alloc(&r, cases[c].n), 0);
    rt_rays_generate(&r, cases[c].d, 60 + c);
    for (size_t i = 11; i < r.n; i += 1001)
      r.origins[3 * i + i % 3] = INFINITY;
    char what[64];
    snprintf(what, sizeof(what), "%s n=%zu", rt_dist_name(cases[c].d), r.n);
    expect_same_first_sorts(&r, what);
    /* The camera's first sort covers two levels (150K rays, 2-bit
     * levels), and a counted build splits both from its digit starts. */
    if (cases[c].d == RT_DIST_CAMERA && engine->dev.counted_bits > 0) {
      engine->hist_in_keys = 1;
      const uint64_t from_starts = engine->levels_from_starts;
      rt_batch_t b = rt_rays_batch(&r);
      rt_options_t opt;
      rt_options_default(&opt);
      opt.invalid = RT_INVALID_SEPARATE; /* the rays above with INFINITY */
      rt_tree_t t;
      rt_error_t err;
      assert_int_equal(rt_engine_build(engine, &b, &opt, &t, &err), RT_EOK);
      rt_tree_free(&t);
      if (engine->levels_from_starts - from_starts != 2)
        fail_msg(
            "%s: %llu levels split from the first sort's starts", what,
            (unsigned long long)(engine->levels_from_starts - from_starts));
    }
    rt_rays_free(&r);
  }
  /* 200K even rays: the first sort is the only one that would count (on
   * a device that counts: a CPU). */
  if (engine->dev.counted_bits == 0) {
    engine->hist_in_keys = was;
    return;
  }
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 200000), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 5);
  rt_batch_t b = rt_rays_batch(&r);
  rt_options_t opt;
  rt_options_default(&opt);
  for (int counted = 1; counted >= 0; counted--) {
    engine->hist_in_keys = counted;
    engine->profile = 1; /* counts launches */
    memset(engine->kernel_calls, 0, sizeof(engine->kernel_calls));
    rt_tree_t t;
    rt_error_t err;
    assert_int_equal(rt_engine_build(engine, &b, &opt, &t, &err), RT_EOK);
    engine->profile = 0;
    rt_tree_free(&t);
    unsigned hist = engine->kernel_calls[RT_K_rt_sort_histogram];
    if (counted ? hist != 0 : hist == 0)
      fail_msg("first sort %s: %u histogram launches",
               counted ? "counted" : "by passes", hist);
    /* The roots' children come from the counted sort's digit starts (the
     * level-1 nodes then take subtrees), else from the device. */
    unsigned children = engine->kernel_calls[RT_K_rt_tree_children];
    if (counted ? children != 0 : children == 0)
      fail_msg("first sort %s: %u tree_children launches",
               counted ? "counted" : "by passes", children);
  }
  rt_rays_free(&r);
  engine->hist_in_keys = was;
}

/* Every global pass streamed (kernels/sort.cl, scatter_lines: each
 * digit's pairs go out by whole lines, and the first and last lines of a
 * block's digit pair by pair), however short: the reference's trees, the
 * first sort counted by the keys and by its own passes, under both
 * orders, with invalid rays listed apart. */
static void test_streamed_scatter(void **state) {
  (void)state;
  if (!engine->dev.stream_stores)
    skip();
  const uint32_t was = engine->stream_min_pairs;
  const int counted_was = engine->hist_in_keys;
  const uint64_t passes = engine->passes_streamed;
  engine->stream_min_pairs = 1;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 90000), 0);
  for (int d = 0; d < RT_DIST_COUNT; d++) {
    rt_rays_generate(&r, (rt_dist_t)d, 150 + d);
    for (size_t i = 5; i < r.n; i += 3001)
      r.directions[3 * i + i % 3] = NAN;
    char what[64];
    snprintf(what, sizeof(what), "%s, streamed passes",
             rt_dist_name((rt_dist_t)d));
    expect_same_first_sorts(&r, what);
  }
  rt_rays_free(&r);
  engine->hist_in_keys = counted_was;
  engine->stream_min_pairs = was;
  if (engine->passes_streamed == passes)
    fail_msg("no pass was streamed");
}

/* What test_build_into's rt_perm_place_fn saw and gives. */
typedef struct {
  uint32_t *perm; /* the caller's memory */
  size_t cap;     /* uint32s there */
  int calls;
  int complete; /* the tree had every array but perm when asked */
} place_t;

static uint32_t *place_in(void *ctx, const rt_tree_t *t) {
  place_t *p = ctx;
  p->calls++;
  p->complete = t->perm == NULL && t->first != NULL && t->leaves != NULL;
  return t->n_valid <= p->cap ? p->perm : NULL;
}

/* rt_engine_build_into asks where perm goes once the tree is complete but
 * for it (device and host path), writes it there when given room, gives
 * the same tree as rt_engine_build, uses memory of its own when refused
 * room, and neither writes nor frees the caller's memory when the build
 * fails. */
static void test_build_into(void **state) {
  (void)state;
  const size_t sizes[] = {300, 70000};
  for (size_t s = 0; s < sizeof(sizes) / sizeof(*sizes); s++) {
    rt_rays_t r;
    assert_int_equal(rt_rays_alloc(&r, sizes[s]), 0);
    rt_rays_generate(&r, RT_DIST_HEMISPHERE, 90 + s);
    rt_batch_t b = rt_rays_batch(&r);
    rt_options_t opt;
    rt_options_default(&opt);
    rt_tree_t want, got;
    rt_error_t err;
    assert_int_equal(rt_engine_build(engine, &b, &opt, &want, &err), RT_EOK);
    /* In the middle of a block: a free of it would be caught (ASan). */
    uint32_t *block = malloc(4 * (r.n + 8));
    place_t p = {block + 4, r.n, 0, 0};
    for (int room = 1; room >= 0; room--, p.cap = r.n - 1) {
      memset(block, 0xab, 4 * (r.n + 8));
      p.calls = 0;
      assert_int_equal(
          rt_engine_build_into(engine, &b, &opt, place_in, &p, &got, &err),
          RT_EOK);
      if (p.calls != 1 || !p.complete)
        fail_msg("n=%zu: asked %d times, the tree %s", r.n, p.calls,
                 p.complete ? "complete" : "not complete but for perm");
      if ((got.perm == p.perm) != room)
        fail_msg("n=%zu room=%d: perm %s the caller's", r.n, room,
                 got.perm == p.perm ? "in" : "not in");
      if (!room && block[4] != 0xabababab)
        fail_msg("n=%zu: refused room, but the caller's memory was written",
                 r.n);
      char msg[256];
      if (rt_tree_diff(&got, &want, msg, sizeof(msg)))
        fail_msg("n=%zu room=%d: %s", r.n, room, msg);
      if (got.perm == p.perm)
        got.perm = NULL;
      rt_tree_free(&got);
    }
    /* A failed build (a rejected invalid ray) leaves the memory alone. */
    p.cap = r.n, p.calls = 0;
    memset(block, 0xab, 4 * (r.n + 8));
    r.directions[3 * (r.n / 2)] = NAN;
    assert_int_equal(
        rt_engine_build_into(engine, &b, &opt, place_in, &p, &got, &err),
        RT_EINVALID_RAY);
    assert_null(got.perm);
    assert_int_equal(p.calls, 0);
    assert_int_equal(block[4], 0xabababab);
    free(block);
    rt_tree_free(&want);
    rt_rays_free(&r);
  }
}

/* The tree's own invariants, checked on a device build: perm is a
 * permutation, children tile their parent in order, leaves tile perm. */
static void test_tree_invariants(void **state) {
  (void)state;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 100000), 0);
  rt_rays_generate(&r, RT_DIST_HEMISPHERE, 4);
  rt_batch_t b = rt_rays_batch(&r);
  rt_options_t opt;
  rt_options_default(&opt);
  rt_tree_t t;
  rt_error_t err;
  assert_int_equal(rt_engine_build(engine, &b, &opt, &t, &err), RT_EOK);
  uint8_t *seen = calloc(r.n, 1);
  for (uint32_t i = 0; i < t.n_valid; i++) {
    assert_true(t.perm[i] < r.n && !seen[t.perm[i]]);
    seen[t.perm[i]] = 1;
  }
  for (uint32_t i = 0; i < t.n_nodes; i++) {
    if (t.child_count[i] == 0)
      continue;
    assert_true(t.count[i] > opt.leaf_size);
    uint32_t at = t.first[i];
    for (uint32_t c = t.child_first[i]; c < t.child_first[i] + t.child_count[i];
         c++) {
      assert_int_equal(t.first[c], at);
      assert_int_equal(t.level[c], t.level[i] + 1);
      assert_int_equal(t.cell[c] >> 5, t.cell[i]);
      at += t.count[c];
    }
    assert_int_equal(at, t.first[i] + t.count[i]);
  }
  uint32_t at = 0;
  for (uint32_t l = 0; l < t.n_leaves; l++) {
    assert_int_equal(t.first[t.leaves[l]], at);
    at += t.count[t.leaves[l]];
  }
  assert_int_equal(at, t.n_valid);
  free(seen);
  rt_tree_free(&t);
  rt_rays_free(&r);
}

/* Device builds under both leaf orders: the index tree is the key tree
 * with each leaf's range sorted by index (SPEC section 5). */
static void expect_orders_agree(const rt_rays_t *r, const rt_options_t *opt,
                                const char *what) {
  rt_batch_t b = rt_rays_batch(r);
  rt_options_t o = *opt;
  rt_tree_t key, index;
  rt_error_t err;
  o.want |= RT_WANT_NODES;
  o.leaf_order = RT_LEAF_ORDER_KEY;
  assert_int_equal(rt_engine_build(engine, &b, &o, &key, &err), RT_EOK);
  o.leaf_order = RT_LEAF_ORDER_INDEX;
  assert_int_equal(rt_engine_build(engine, &b, &o, &index, &err), RT_EOK);
  char msg[256];
  if (rt_leaf_orders_diff(&key, &index, msg, sizeof(msg)))
    fail_msg("%s (n=%zu leaf %u depth %u): %s", what, r->n, o.leaf_size,
             o.max_depth, msg);
  rt_tree_free(&key);
  rt_tree_free(&index);
}

/* leaf_order = index on the device, where each of its paths is taken:
 * segments sorted in cache only as deep as their subtrees split; leaves a
 * wider sort took below their level (a small root after the first sort,
 * the children of a long node), short and longer than a local sort takes;
 * max_depth reached with many rays in a leaf. */
static void test_leaf_order_index(void **state) {
  (void)state;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 400000), 0);
  const rt_dist_t dists[] = {RT_DIST_UNIFORM, RT_DIST_CAMERA,
                             RT_DIST_CLUSTERED};
  const uint32_t leaves[] = {1, 16, 64, 5000};
  r.n = 100000;
  for (size_t d = 0; d < sizeof(dists) / sizeof(*dists); d++) {
    rt_rays_generate(&r, dists[d], 60 + d);
    for (size_t l = 0; l < sizeof(leaves) / sizeof(*leaves); l++) {
      rt_options_t opt;
      rt_options_default(&opt);
      opt.leaf_size = leaves[l];
      opt.want |= RT_WANT_NODE_BOUNDS;
      expect_orders_agree(&r, &opt, rt_dist_name(dists[d]));
      opt.max_depth = 2;
      expect_orders_agree(&r, &opt, rt_dist_name(dists[d]));
    }
  }
  /* 300000 rays on +X and about 100000 on -Y: with leaf_size 150000 the
   * first sort covers level 1 for +X, and the -Y root, a leaf of 100000
   * rays (more than a local sort takes), is sorted below its level. A
   * 40-ray -Z root and a 64-ray +Y root are short leaves sorted below their
   * level (rt_index_sort), a 65-ray +Z root one just past what it takes. */
  const struct {
    uint32_t rays;
    int axis;
    float dir;
  } roots[] = {{300000, 0, 4.0f},
               {99831, 1, -4.0f},
               {40, 2, -4.0f},
               {64, 1, 4.0f},
               {65, 2, 4.0f}};
  r.n = 400000;
  rt_rays_generate(&r, RT_DIST_UNIFORM, 3);
  for (size_t i = 0, g = 0, end = roots[0].rays; i < r.n; i++) {
    if (i == end)
      end += roots[++g].rays;
    float *dir = r.directions + 3 * i;
    int a = roots[g].axis;
    dir[a] = roots[g].dir;
    dir[(a + 1) % 3] *= 0.5f, dir[(a + 2) % 3] *= 0.5f;
  }
  rt_options_t opt;
  rt_options_default(&opt);
  opt.leaf_size = 150000;
  expect_same_opt(&r, &opt, "a long root leaf");
  expect_orders_agree(&r, &opt, "a long root leaf");
  rt_rays_free(&r);
}

/* rt_engine_build takes the host path for batches up to the host limit on
 * a CPU device, and the device past it: the same bytes either way, and
 * 0 turns the host path off. */
static void test_host_path(void **state) {
  (void)state;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, RT_HOST_MAX + 1), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 31);
  assert_int_equal(rt_engine_set_host_max(engine, RT_HOST_MAX), 0);
  const int on_host = !rt_engine_device_is_gpu(engine);
  const size_t sizes[] = {1, 64, RT_HOST_MAX, RT_HOST_MAX + 1};
  for (size_t s = 0; s < sizeof(sizes) / sizeof(*sizes); s++) {
    r.n = sizes[s];
    rt_options_t opt;
    rt_options_default(&opt);
    opt.want |= RT_WANT_NODE_BOUNDS;
    uint64_t before = engine->host_builds;
    expect_builder(device_build, "rt_engine_build", &r, &opt, "host limit");
    opt.leaf_order = RT_LEAF_ORDER_INDEX;
    opt.leaf_size = 3;
    expect_builder(device_build, "rt_engine_build", &r, &opt, "host limit");
    uint64_t expect = on_host && sizes[s] <= RT_HOST_MAX ? 2 : 0;
    if (engine->host_builds - before != expect)
      fail_msg("%zu rays: %llu of 2 builds on the host, expected %llu",
               sizes[s], (unsigned long long)(engine->host_builds - before),
               (unsigned long long)expect);
  }
  /* Invalid rays, rejected and listed, by the host path as by the device. */
  r.n = 100;
  r.directions[3 * 40] = r.directions[3 * 40 + 1] = r.directions[3 * 40 + 2] =
      0.0f;
  rt_options_t opt;
  rt_options_default(&opt);
  expect_builder(device_build, "rt_engine_build", &r, &opt, "invalid rays");
  opt.invalid = RT_INVALID_SEPARATE;
  expect_builder(device_build, "rt_engine_build", &r, &opt, "invalid rays");
  assert_int_equal(rt_engine_set_host_max(engine, 0),
                   on_host ? RT_HOST_MAX : 0);
  /* Off means off, for an empty batch too. */
  uint64_t before = engine->host_builds;
  r.n = 0;
  expect_builder(device_build, "rt_engine_build", &r, &opt, "no rays");
  assert_int_equal(engine->host_builds, before);
  r.n = RT_HOST_MAX + 1;
  rt_rays_free(&r);
}

/* The argument binder numbers the arguments itself and refuses a launch
 * with one missing, or with a failed one, naming the kernel and index. */
static void test_argument_binder(void **state) {
  (void)state;
  rt_error_t err = {0};
  rt_args_t a = rt_args(engine, RT_K_rt_widen_bounds);
  rt_arg_buf(&a, RT_BUF_node_count);
  rt_arg_u32(&a, 0);
  rt_arg_u32(&a, 1);
  assert_int_equal(rt_args_done(&a, &err), RT_EDEVICE_ERROR);
  assert_non_null(strstr(
      err.msg, "rt_widen_bounds takes 4 arguments but the host bound 3"));
  rt_arg_buf(&a, RT_BUF_box);
  assert_int_equal(rt_args_done(&a, &err), RT_EOK);
  /* A buffer argument given 4 bytes of value: clSetKernelArg fails. */
  a = rt_args(engine, RT_K_rt_widen_bounds);
  rt_arg_u32(&a, 7);
  rt_arg_u32(&a, 0);
  rt_arg_u32(&a, 1);
  rt_arg_buf(&a, RT_BUF_box);
  assert_int_equal(rt_args_done(&a, &err), RT_EDEVICE_ERROR);
  assert_non_null(strstr(err.msg, "clSetKernelArg (rt_widen_bounds, "
                                  "argument 0) failed"));
}

/* A device spec that names nothing, or is malformed, fails at open with a
 * message that says what to give. */
static void test_bad_device_spec(void **state) {
  (void)state;
  rt_error_t err;
  rt_engine_config_t cfg = {"9:9", NULL, 0};
  assert_null(rt_engine_open(&cfg, &err));
  assert_int_equal(err.code, RT_ENO_DEVICE);
  assert_non_null(strstr(err.msg, "no OpenCL device matches '9:9'"));
  cfg.device = "fastest";
  assert_null(rt_engine_open(&cfg, &err));
  assert_int_equal(err.code, RT_EINVALID_ARGUMENT);
  assert_non_null(strstr(err.msg, "cpu, gpu or PLATFORM:DEVICE"));
  cfg.device = NULL;
  cfg.kernel_dir = "/nonexistent";
  assert_null(rt_engine_open(&cfg, &err));
  assert_int_equal(err.code, RT_EIO);
  assert_non_null(strstr(err.msg, "/nonexistent/common.cl"));
}

/* rt_engine_warm reaches every kernel, so none compiles at a real
 * batch's first build, at the least warm-up and at raytreed's default
 * hint (1M rays: the made-up batch's nodes change with its size); and
 * the engine builds as before after it. */
static void test_warm_reaches_every_kernel(void **state) {
  (void)state;
  setenv("RAYTREE_PROFILE", "1", 1); /* counts launches per kernel */
  rt_engine_t *e = rt_test_engine_open();
  unsetenv("RAYTREE_PROFILE");
  assert_non_null(e);
  rt_error_t err;
  const size_t hints[] = {1000, 1u << 20};
  for (size_t h = 0; h < sizeof(hints) / sizeof(hints[0]); h++) {
    memset(e->kernel_calls, 0, sizeof(e->kernel_calls));
    assert_int_equal(rt_engine_warm(e, hints[h], &err), RT_EOK);
    for (int k = 0; k < RT_K_COUNT; k++)
      if (e->kernel_calls[k] == 0)
        fail_msg("rt_engine_warm(%zu rays) never launched %s", hints[h],
                 rt_kernel_name((rt_kernel_id_t)k));
  }
  e->profile = 0; /* no profile report at close */
  rt_engine_close(e);
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 5000), 0);
  rt_rays_generate(&r, RT_DIST_CLUSTERED, 3);
  expect_same(&r, "clustered, after another engine's warm-up");
  rt_rays_free(&r);
}

/* The address-space limit of the out-of-memory test, and a batch that
 * needs more: 4M rays at leaf size 1 with node bounds took the daemon down
 * with an assertion inside PoCL under `prlimit --as=1500000000`. */
#define OOM_LIMIT 1500000000
#define OOM_RAYS (4u << 20)

/* The child of test_out_of_memory, in a fresh process (PoCL's threads do
 * not survive a fork): under the limit, the build must answer with an
 * error code, and a small batch must build after it. Exits 0 for
 * RT_EOUT_OF_MEMORY or RT_EDEVICE_ERROR, 2 when the build succeeded, 3 when
 * setup failed, 4 when the small batch failed; an abort is a signal. */
static int oom_child(void) {
  struct rlimit lim = {OOM_LIMIT, OOM_LIMIT};
  if (setrlimit(RLIMIT_AS, &lim) != 0)
    return 3;
  rt_engine_t *e = rt_test_engine_open();
  rt_rays_t r;
  if (e == NULL || rt_rays_alloc(&r, OOM_RAYS) != 0)
    return 3;
  rt_rays_generate(&r, RT_DIST_UNIFORM, 17);
  rt_batch_t b = rt_rays_batch(&r);
  rt_options_t opt;
  rt_options_default(&opt);
  opt.leaf_size = 1;
  opt.want |= RT_WANT_NODE_BOUNDS;
  rt_tree_t tree;
  rt_error_t err;
  rt_code_t rc = rt_engine_build(e, &b, &opt, &tree, &err);
  fprintf(stderr, "oom child: %s: %s\n", rt_code_name(rc),
          rc == RT_EOK ? "built" : err.msg);
  if (rc == RT_EOK)
    rt_tree_free(&tree);
  /* The engine stays usable: a small batch builds after the failure. */
  b.n = 1000;
  rt_code_t after = rt_engine_build(e, &b, &opt, &tree, &err);
  if (after == RT_EOK)
    rt_tree_free(&tree);
  rt_rays_free(&r);
  rt_engine_close(e);
  if (rc == RT_EOK)
    return 2;
  if (after != RT_EOK)
    return 4;
  return rc == RT_EOUT_OF_MEMORY || rc == RT_EDEVICE_ERROR ? 0 : 3;
}

/* A batch too big for the process's memory gets an error code, not an
 * abort: PoCL allocates buffers lazily, so the engine
 * commits their memory itself when it reserves them. */
static void test_out_of_memory(void **state) {
  (void)state;
#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
  skip(); /* ASan's and TSan's shadow memory needs more address space than
           * the limit */
#else
  pid_t pid = fork();
  assert_true(pid >= 0);
  if (pid == 0) {
    execl("/proc/self/exe", "test_engine", "--oom-child", (char *)NULL);
    _exit(5); /* exec failed */
  }
  int status = 0;
  assert_int_equal(waitpid(pid, &status, 0), pid);
  assert_true(WIFEXITED(status)); /* not killed by SIGABRT */
  assert_int_equal(WEXITSTATUS(status), 0);
#endif
}

int main(int argc, char **argv) {
  if (argc > 1 && !strcmp(argv[1], "--oom-child"))
    return oom_child();
  const struct CMUnitTest tests[] = {
      cmocka_unit_test_teardown(test_points_on_boundaries, restore_engine),
      cmocka_unit_test_teardown(test_uv_on_boundaries, restore_engine),
      cmocka_unit_test_teardown(test_extreme_values, restore_engine),
      cmocka_unit_test_teardown(test_ties_and_signed_zeros, restore_engine),
      cmocka_unit_test_teardown(test_varying_dims, restore_engine),
      cmocka_unit_test_teardown(test_degenerate_batches, restore_engine),
      cmocka_unit_test_teardown(test_option_edges, restore_engine),
      cmocka_unit_test_teardown(test_invalid_rays, restore_engine),
      cmocka_unit_test_teardown(test_random_batches, restore_engine),
      cmocka_unit_test_teardown(test_long_cluster, restore_engine),
      cmocka_unit_test_teardown(test_index_long_nodes, restore_engine),
      cmocka_unit_test_teardown(test_coherent_key_walk, restore_engine),
      cmocka_unit_test_teardown(test_subtree_overflow, restore_engine),
      cmocka_unit_test_teardown(test_wide_step_stack, restore_engine),
      cmocka_unit_test_teardown(test_reduce_apart, restore_engine),
      cmocka_unit_test_teardown(test_first_sort_counted, restore_engine),
      cmocka_unit_test_teardown(test_numbered_apart, restore_engine),
      cmocka_unit_test_teardown(test_streamed_scatter, restore_engine),
      cmocka_unit_test_teardown(test_build_into, restore_engine),
      cmocka_unit_test_teardown(test_tree_invariants, restore_engine),
      cmocka_unit_test_teardown(test_leaf_order_index, restore_engine),
      cmocka_unit_test_teardown(test_host_path, restore_engine),
      cmocka_unit_test_teardown(test_argument_binder, restore_engine),
      cmocka_unit_test_teardown(test_bad_device_spec, restore_engine),
      cmocka_unit_test_teardown(test_warm_reaches_every_kernel, restore_engine),
      cmocka_unit_test_teardown(test_out_of_memory, restore_engine),
  };
  return cmocka_run_group_tests(tests, open_engine, close_engine);
}
