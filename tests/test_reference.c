/* The reference builder against small trees worked out by hand (SPEC
 * sections 2-8). Each case says in its comment how its numbers follow. */
#include <float.h>
#include <math.h>
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include <cmocka.h>

#include "client/rays/rays.h"
#include "server/engine/contract.h"

static rt_tree_t build(const float *o, const float *d, size_t n,
                       const rt_options_t *opt) {
  rt_batch_t b = {o, d, n};
  rt_tree_t t;
  rt_error_t err;
  if (rt_reference_build(&b, opt, &t, &err) != RT_EOK)
    fail_msg("reference build failed: %s", err.msg);
  return t;
}

/* Two +X rays at (0,0,0) and (1,1,1), depth 1, leaf_size 1. The root
 * (node 1) has ox, oy, oz in [0, 1] and u = v = 0 (one value: cell 0).
 * q(0) = 0, q(1) = min(1, floor(2 * 1 / 1)) = 1, so the second ray's digit
 * is x y z u v = 1 1 1 0 0 = 28: keys 1<<5 | 0 = 32 and 32 | 28 = 60. The
 * root splits into nodes 6 (cell 32) and 7 (cell 60). */
static void test_two_rays_one_split(void **state) {
  (void)state;
  float o[6] = {0, 0, 0, 1, 1, 1}, d[6] = {1, 0, 0, 2, 0, 0};
  rt_options_t opt;
  rt_options_default(&opt);
  opt.leaf_size = 1;
  opt.max_depth = 1;
  opt.want |= RT_WANT_NODE_BOUNDS;
  rt_tree_t t = build(o, d, 2, &opt);
  assert_int_equal(t.n_nodes, 8);
  assert_int_equal(t.child_first[1], 6);
  assert_int_equal(t.child_count[1], 2);
  assert_int_equal(t.cell[6], 32);
  assert_int_equal(t.cell[7], 60);
  assert_int_equal(t.level[7], 1);
  assert_int_equal(t.first[7], 1);
  assert_int_equal(t.count[7], 1);
  assert_int_equal(t.n_leaves, 2);
  assert_int_equal(t.leaves[0], 6);
  assert_int_equal(t.leaves[1], 7);
  assert_int_equal(t.perm[0], 0);
  assert_int_equal(t.perm[1], 1);
  assert_int_equal(t.depth, 1);
  for (int r = 0; r < 6; r++)
    if (r != 1)
      assert_int_equal(t.count[r], 0);
  /* Root bounds, and node bounds widened by one step in u, v. */
  assert_true(t.root_bounds[1][0][0] == 0 && t.root_bounds[1][1][2] == 1);
  assert_true(t.root_bounds[1][0][3] == 0 && t.root_bounds[1][1][3] == 0);
  const float *nb1 = t.node_bounds + 1 * 10;
  assert_true(nb1[0] == 0 && nb1[5] == 1);
  assert_true(nb1[3] == -0x1p-149f && nb1[8] == 0x1p-149f);
  const float *nb0 = t.node_bounds;
  for (int k = 0; k < 10; k++)
    assert_true(nb0[k] == 0); /* an empty root is all zeros */
  rt_tree_free(&t);

  /* The same rays in the other order: perm follows the keys. */
  float o2[6] = {1, 1, 1, 0, 0, 0};
  t = build(o2, d, 2, &opt);
  assert_int_equal(t.perm[0], 1);
  assert_int_equal(t.perm[1], 0);
  assert_int_equal(t.first[6], 0);
  rt_tree_free(&t);
}

/* Three rays on faces 0, 5 and 2. (0, -2, 1): |y| is largest and negative,
 * so face 2; u = z / |y| = 0.5, v = x / |y| = 0. The roots are leaves
 * (leaf_size 64); perm goes by face: rays 0, 2, 1. */
static void test_three_faces(void **state) {
  (void)state;
  float o[9] = {0, 0, 0, 5, 6, 7, -1, -2, -3};
  float d[9] = {-1, 0, 0, 0, 0, 1, 0, -2, 1};
  rt_options_t opt;
  rt_options_default(&opt);
  rt_tree_t t = build(o, d, 3, &opt);
  assert_int_equal(t.n_nodes, 6);
  assert_int_equal(t.perm[0], 0);
  assert_int_equal(t.perm[1], 2);
  assert_int_equal(t.perm[2], 1);
  assert_int_equal(t.n_leaves, 3);
  assert_int_equal(t.leaves[0], 0);
  assert_int_equal(t.leaves[1], 2);
  assert_int_equal(t.leaves[2], 5);
  assert_int_equal(t.first[2], 1);
  assert_int_equal(t.first[5], 2);
  assert_true(t.root_bounds[2][0][3] == 0.5f && t.root_bounds[2][1][4] == 0);
  assert_true(t.root_bounds[5][0][0] == 5 && t.root_bounds[5][1][2] == 7);
  assert_int_equal(t.depth, 0);
  rt_tree_free(&t);
}

/* A root that is a leaf still orders its rays by full key: +X rays at
 * ox = 1, 0, 0.5 with bounds [0, 1] at depth 2 have q = 3, 0, 2, so perm
 * is 1, 2, 0. With equal keys the index decides. */
static void test_leaf_orders_by_key(void **state) {
  (void)state;
  float o[12] = {1, 0, 0, 0, 0, 0, 0.5f, 0, 0, 0, 0, 0};
  float d[12] = {1, 0, 0, 1, 0, 0, 1, 0, 0, 1, 0, 0};
  rt_options_t opt;
  rt_options_default(&opt);
  opt.max_depth = 2;
  rt_tree_t t = build(o, d, 4, &opt);
  uint32_t want[4] = {1, 3, 2, 0};
  assert_memory_equal(t.perm, want, sizeof(want));
  rt_tree_free(&t);
}

/* leaf_order = index: the same four rays, one leaf (the root), now in
 * index order; with leaf_size 1 and depth 2 the three distinct keys are
 * leaves of their own and rays 1 and 3 (equal keys) share one, so the
 * order is that of the keys again. */
static void test_leaf_order_index(void **state) {
  (void)state;
  float o[12] = {1, 0, 0, 0, 0, 0, 0.5f, 0, 0, 0, 0, 0};
  float d[12] = {1, 0, 0, 1, 0, 0, 1, 0, 0, 1, 0, 0};
  rt_options_t opt;
  rt_options_default(&opt);
  opt.max_depth = 2;
  opt.leaf_order = RT_LEAF_ORDER_INDEX;
  rt_tree_t t = build(o, d, 4, &opt);
  uint32_t want[4] = {0, 1, 2, 3};
  assert_memory_equal(t.perm, want, sizeof(want));
  assert_int_equal(t.n_nodes, 6);
  rt_tree_free(&t);
  opt.leaf_size = 1;
  t = build(o, d, 4, &opt);
  uint32_t split[4] = {1, 3, 2, 0};
  assert_memory_equal(t.perm, split, sizeof(split));
  rt_tree_free(&t);
}

/* Under leaf_order = index the reference's perm is its key-order perm with
 * each leaf's range sorted by index, and everything else is the same. */
static void test_leaf_orders_agree(void **state) {
  (void)state;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 30000), 0);
  for (int dist = 0; dist < RT_DIST_COUNT; dist++) {
    rt_rays_generate(&r, (rt_dist_t)dist, 40 + dist);
    rt_options_t opt;
    rt_options_default(&opt);
    opt.want |= RT_WANT_NODE_BOUNDS;
    opt.leaf_size = dist % 2 ? 16 : 200;
    opt.max_depth = dist == 1 ? 2 : 11;
    rt_tree_t key = build(r.origins, r.directions, r.n, &opt);
    opt.leaf_order = RT_LEAF_ORDER_INDEX;
    rt_tree_t index = build(r.origins, r.directions, r.n, &opt);
    char msg[256];
    if (rt_leaf_orders_diff(&key, &index, msg, sizeof(msg)))
      fail_msg("%s: %s", rt_dist_name(dist), msg);
    rt_tree_free(&key);
    rt_tree_free(&index);
  }
  rt_rays_free(&r);
}

/* uv_bounds = full: u in [-1, 1], so u = 0 lies on the middle boundary and
 * takes the upper half: q(0) = floor(2 * 1 / 2) = 1 at depth 1. */
static void test_full_uv_bounds(void **state) {
  (void)state;
  float o[6] = {0, 0, 0, 0, 0, 0}, d[6] = {1, 0, 0, 1, -0.5f, 0};
  rt_options_t opt;
  rt_options_default(&opt);
  opt.max_depth = 1;
  opt.leaf_size = 1;
  opt.uv_bounds = RT_UV_FULL;
  rt_tree_t t = build(o, d, 2, &opt);
  assert_true(t.root_bounds[1][0][3] == -1 && t.root_bounds[1][1][4] == 1);
  /* ray 0: u = 0 -> 1, v = 0 -> 1: digit 0b00011 = 3; ray 1: u = -0.5 ->
   * floor(2 * 0.5 / 2) = 0, v -> 1: digit 1. */
  assert_int_equal(t.n_nodes, 8);
  assert_int_equal(t.cell[6], (1 << 5) | 1);
  assert_int_equal(t.cell[7], (1 << 5) | 3);
  assert_int_equal(t.perm[0], 1);
  rt_tree_free(&t);
  opt.uv_bounds = RT_UV_TIGHT; /* u in [-0.5, 0]: 0 -> 1, -0.5 -> 0 */
  t = build(o, d, 2, &opt);
  assert_true(t.root_bounds[1][0][3] == -0.5f && t.root_bounds[1][1][3] == 0);
  assert_int_equal(t.cell[6], (1 << 5) | 0);
  assert_int_equal(t.cell[7], (1 << 5) | 2);
  rt_tree_free(&t);
}

/* max_depth 0: no splits, whatever the leaf size; keys are faces. */
static void test_depth_zero(void **state) {
  (void)state;
  float o[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
  float d[9] = {0, 0, 1, 1, 0, 0, 0, 0, 1};
  rt_options_t opt;
  rt_options_default(&opt);
  opt.max_depth = 0;
  opt.leaf_size = 1;
  rt_tree_t t = build(o, d, 3, &opt);
  assert_int_equal(t.n_nodes, 6);
  uint32_t want[3] = {1, 0, 2};
  assert_memory_equal(t.perm, want, sizeof(want));
  assert_int_equal(t.count[5], 2);
  rt_tree_free(&t);
}

/* Identical rays split down to max_depth and stop there, one chain. */
static void test_identical_rays_reach_max_depth(void **state) {
  (void)state;
  float o[30], d[30];
  for (int i = 0; i < 10; i++) {
    o[3 * i] = 1, o[3 * i + 1] = 2, o[3 * i + 2] = 3;
    d[3 * i] = 0, d[3 * i + 1] = 1, d[3 * i + 2] = 0;
  }
  rt_options_t opt;
  rt_options_default(&opt);
  opt.leaf_size = 4;
  opt.max_depth = 3;
  rt_tree_t t = build(o, d, 10, &opt);
  assert_int_equal(t.n_nodes, 9); /* 6 roots, one child a level */
  assert_int_equal(t.depth, 3);
  assert_int_equal(t.count[8], 10);
  assert_int_equal(t.cell[8], 3u << 15); /* all cells 0 below face 3 */
  assert_int_equal(t.n_leaves, 1);
  for (uint32_t i = 0; i < 10; i++)
    assert_int_equal(t.perm[i], i);
  rt_tree_free(&t);
}

/* Invalid rays: reject names how many, the first and why; separate lists
 * them and leaves them out of the tree. */
static void test_invalid_policies(void **state) {
  (void)state;
  float o[12] = {0, 0, 0, NAN, 0, 0, 0, 0, 0, 0, 0, 0};
  float d[12] = {1, 0, 0, 1, 0, 0, 0, 0, 0, 0, 1, 0};
  rt_options_t opt;
  rt_options_default(&opt);
  rt_batch_t b = {o, d, 4};
  rt_tree_t t;
  rt_error_t err;
  assert_int_equal(rt_reference_build(&b, &opt, &t, &err), RT_EINVALID_RAY);
  assert_non_null(strstr(err.msg, "2 rays are invalid; the first is ray 1: "
                                  "an origin component is NaN"));
  assert_null(t.perm);
  opt.invalid = RT_INVALID_SEPARATE;
  assert_int_equal(rt_reference_build(&b, &opt, &t, &err), RT_EOK);
  assert_int_equal(t.n_valid, 2);
  assert_int_equal(t.n_invalid, 2);
  assert_int_equal(t.invalid[0], 1);
  assert_int_equal(t.invalid[1], 2);
  assert_int_equal(t.perm[0], 0); /* face 1 before face 3 */
  assert_int_equal(t.perm[1], 3);
  rt_tree_free(&t);
}

/* Zero rays: six empty roots and nothing else. */
static void test_empty_batch(void **state) {
  (void)state;
  rt_options_t opt;
  rt_options_default(&opt);
  rt_tree_t t = build(NULL, NULL, 0, &opt);
  assert_int_equal(t.n_nodes, 6);
  assert_int_equal(t.n_leaves, 0);
  assert_int_equal(t.n_valid, 0);
  for (int r = 0; r < 6; r++)
    assert_int_equal(t.count[r], 0);
  rt_tree_free(&t);
}

/* want: only what was asked for comes back. */
static void test_want(void **state) {
  (void)state;
  float o[3] = {0, 0, 0}, d[3] = {1, 0, 0};
  rt_options_t opt;
  rt_options_default(&opt);
  opt.want = 0;
  rt_tree_t t = build(o, d, 1, &opt);
  assert_non_null(t.perm);
  assert_null(t.first);
  assert_null(t.leaves);
  assert_null(t.node_bounds);
  assert_int_equal(t.n_nodes, 0);
  rt_tree_free(&t);
  opt.want = RT_WANT_LEAVES;
  t = build(o, d, 1, &opt);
  assert_null(t.first);
  assert_int_equal(t.n_leaves, 1);
  assert_int_equal(t.leaves[0], 1);
  rt_tree_free(&t);
}

int main(void) {
  const struct CMUnitTest tests[] = {
      cmocka_unit_test(test_two_rays_one_split),
      cmocka_unit_test(test_three_faces),
      cmocka_unit_test(test_leaf_orders_by_key),
      cmocka_unit_test(test_leaf_order_index),
      cmocka_unit_test(test_leaf_orders_agree),
      cmocka_unit_test(test_full_uv_bounds),
      cmocka_unit_test(test_depth_zero),
      cmocka_unit_test(test_identical_rays_reach_max_depth),
      cmocka_unit_test(test_invalid_policies),
      cmocka_unit_test(test_empty_batch),
      cmocka_unit_test(test_want),
  };
  return cmocka_run_group_tests(tests, NULL, NULL);
}
