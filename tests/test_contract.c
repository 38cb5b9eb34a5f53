/* Unit tests of the exact arithmetic (SPEC sections 2-4): boundaries and
 * cell indices against an independent big-integer oracle, classification
 * on ties, signed zeros, denormal and huge directions, and option checks. */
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
#include "server/engine/engine.h"

/* A signed fixed-point integer: value * 2^149 in 10 little-endian 32-bit
 * limbs, two's complement. Every binary32 value times 2^149 is an integer
 * below 2^277, times 2^11 below 2^288 < 2^319: no overflow. */
typedef struct {
  uint32_t w[10];
} big_t;

static big_t big_from_float(float x) {
  big_t b = {{0}};
  if (x == 0)
    return b;
  int e;
  float m = frexpf(fabsf(x), &e);          /* |x| = m * 2^e, m in [0.5, 1) */
  uint64_t mant = (uint64_t)ldexpf(m, 24); /* 24-bit integer */
  int shift = e - 24 + 149;                /* |x| * 2^149 = mant << shift */
  while (shift < 0) {                      /* only for denormals: exact */
    mant >>= 1;
    shift++;
  }
  int limb = shift / 32, off = shift % 32;
  unsigned __int128 v = (unsigned __int128)mant << off;
  for (int i = 0; i < 4 && limb + i < 10; i++)
    b.w[limb + i] = (uint32_t)(v >> (32 * i));
  if (x < 0) { /* negate */
    uint64_t carry = 1;
    for (int i = 0; i < 10; i++) {
      uint64_t t = (uint64_t)(uint32_t)~b.w[i] + carry;
      b.w[i] = (uint32_t)t;
      carry = t >> 32;
    }
  }
  return b;
}

static big_t big_add(big_t a, big_t b) {
  big_t r;
  uint64_t carry = 0;
  for (int i = 0; i < 10; i++) {
    uint64_t t = (uint64_t)a.w[i] + b.w[i] + carry;
    r.w[i] = (uint32_t)t;
    carry = t >> 32;
  }
  return r;
}

static big_t big_neg(big_t a) {
  big_t zero = {{0}}, one = {{1}};
  for (int i = 0; i < 10; i++)
    a.w[i] = ~a.w[i];
  return big_add(big_add(a, one), zero);
}

/* a * k for 0 <= k < 2^31 (two's complement multiplies limb-wise). */
static big_t big_mul(big_t a, uint32_t k) {
  big_t r;
  uint64_t carry = 0;
  for (int i = 0; i < 10; i++) {
    uint64_t t = (uint64_t)a.w[i] * k + carry;
    r.w[i] = (uint32_t)t;
    carry = t >> 32;
  }
  return r;
}

static int big_sign(big_t a) {
  if (a.w[9] >> 31)
    return -1;
  for (int i = 0; i < 10; i++)
    if (a.w[i])
      return 1;
  return 0;
}

/* The exact predicate q(x) >= j: 2^D (x - lo) >= j (hi - lo). */
static int exact_at_least(float x, float lo, float hi, unsigned depth,
                          uint32_t j) {
  big_t left = big_mul(big_add(big_from_float(x), big_neg(big_from_float(lo))),
                       1u << depth);
  big_t right =
      big_mul(big_add(big_from_float(hi), big_neg(big_from_float(lo))), j);
  return big_sign(big_add(left, big_neg(right))) >= 0;
}

/* The exact q(x) of SPEC section 4, by counting. */
static uint32_t exact_q(float x, float lo, float hi, unsigned depth) {
  if (hi == lo)
    return 0;
  uint32_t q = 0;
  for (uint32_t j = 1; j < (1u << depth); j++)
    q += exact_at_least(x, lo, hi, depth, j);
  return q;
}

static void check_boundaries(float lo, float hi, unsigned depth) {
  float b[1u << RT_MAX_DEPTH];
  rt_fill_boundaries(lo, hi, depth, depth, b);
  for (uint32_t j = 1; j < (1u << depth); j++) {
    /* b_j is the smallest float meeting the predicate. */
    if (!exact_at_least(b[j], lo, hi, depth, j) ||
        exact_at_least(nextafterf(b[j], -INFINITY), lo, hi, depth, j))
      fail_msg("boundary %u of [%a, %a] at depth %u is %a, not RU(B_j)", j, lo,
               hi, depth, b[j]);
  }
  /* q by binary search equals the exact q at every boundary, one ulp
   * either side, and the ends. */
  uint64_t s = 7;
  for (int t = 0; t < 200; t++) {
    uint32_t j = 1 + (uint32_t)(rt_rng_next(&s) % ((1u << depth) - 1));
    float xs[3] = {b[j], nextafterf(b[j], -INFINITY),
                   nextafterf(b[j], INFINITY)};
    for (int i = 0; i < 3; i++) {
      float x = fminf(hi, fmaxf(lo, xs[i]));
      assert_int_equal(rt_cell_index(x, b, depth), exact_q(x, lo, hi, depth));
    }
  }
  assert_int_equal(rt_cell_index(lo, b, depth), 0);
  assert_int_equal(rt_cell_index(hi, b, depth), (1u << depth) - 1);
}

static void test_boundaries_exact(void **state) {
  (void)state;
  check_boundaries(0.0f, 1.0f, 11);
  check_boundaries(-1.0f, 1.0f, 11);
  check_boundaries(-FLT_MAX, FLT_MAX, 11); /* hi - lo overflows binary32 */
  check_boundaries(-FLT_MAX, -FLT_MAX / 2, 7);
  check_boundaries(1e30f, nextafterf(nextafterf(1e30f, INFINITY), INFINITY),
                   11); /* a huge offset, an extent of two ulps */
  check_boundaries(16777216.0f, 16777216.0f + 64.0f, 11);
  check_boundaries(-1e-40f, 1e-40f, 11); /* denormal bounds */
  check_boundaries(0.0f, 1e-45f, 5);     /* one denormal step */
  check_boundaries(-3.0f, 1e-38f, 9);
  check_boundaries(0.1f, 0.3f, 1);
  uint64_t s = 99;
  for (int t = 0; t < 20; t++) {
    uint32_t a = (uint32_t)rt_rng_next(&s), b = (uint32_t)rt_rng_next(&s);
    float x, y;
    memcpy(&x, &a, 4);
    memcpy(&y, &b, 4);
    if (!isfinite(x) || !isfinite(y) || x == y)
      continue;
    check_boundaries(fminf(x, y), fmaxf(x, y), 1 + t % 11);
  }
}

static void test_equal_bounds_give_cell_zero(void **state) {
  (void)state;
  float b[1u << 4];
  rt_fill_boundaries(2.5f, 2.5f, 4, 4, b);
  assert_int_equal(rt_cell_index(2.5f, b, 4), 0);
}

static void test_make_key_interleaves(void **state) {
  (void)state;
  /* depth 2: x = 0b10, y = 0b01, z = 0, u = 0b11, v = 0b10 gives digit_1 =
   * x1 y1 z1 u1 v1 = 1 0 0 1 1 and digit_2 = 0 1 0 1 0. */
  uint32_t q[5] = {2, 1, 0, 3, 2};
  assert_int_equal(rt_make_key(5, q, 2), (5u << 10) | (0x13u << 5) | 0x0au);
  assert_int_equal(rt_make_key(3, q, 0), 3);
}

/* Checks u is the binary32 value nearest db / da (ties to even): no
 * neighbour is closer, measured exactly in binary64 for these inputs. */
static void expect_rounded(float d0, float d1, float d2) {
  float d[3] = {d0, d1, d2}, o[3] = {0, 0, 0}, p[5];
  unsigned f;
  assert_int_equal(rt_classify_ray(o, d, p, &f), RT_RAY_VALID);
  int a = (int)f / 2;
  long double am = fabsl((long double)d[a]);
  for (int k = 0; k < 2; k++) {
    long double num = d[(a + 1 + k) % 3];
    float got = p[3 + k];
    long double err = fabsl(num / am - got);
    assert_true(err <= fabsl(num / am - nextafterf(got, INFINITY)));
    assert_true(err <= fabsl(num / am - nextafterf(got, -INFINITY)));
  }
}

static void test_classify_faces_and_ties(void **state) {
  (void)state;
  float o[3] = {0, 0, 0}, p[5];
  unsigned f;
  struct {
    float d[3];
    unsigned face;
    float u, v;
  } cases[] = {
      {{1, 0, 0}, 1, 0, 0},     {{-1, 0, 0}, 0, 0, 0},
      {{0, 2, 0}, 3, 0, 0},     {{0, -2, 1}, 2, 0.5f, 0},
      {{0, 0, 3}, 5, 0, 0},     {{1, 2, -4}, 4, 0.25f, 0.5f},
      {{1, 1, 0}, 1, 1, 0},     /* x-y edge: x wins */
      {{0, -1, 1}, 2, 1, 0},    /* y-z edge: y wins */
      {{-1, 1, -1}, 0, 1, -1},  /* corner: x wins */
      {{-0.0f, 0, 5}, 5, 0, 0}, /* signed zero becomes +0 */
  };
  for (size_t i = 0; i < sizeof(cases) / sizeof(*cases); i++) {
    assert_int_equal(rt_classify_ray(o, cases[i].d, p, &f), RT_RAY_VALID);
    assert_int_equal(f, cases[i].face);
    assert_true(p[3] == cases[i].u && p[4] == cases[i].v);
    assert_false(signbit(p[3]) && p[3] == 0);
    assert_false(signbit(p[4]) && p[4] == 0);
  }
  float mo[3] = {-0.0f, -0.0f, 1}, md[3] = {-0.0f, -1e-30f, 1};
  assert_int_equal(rt_classify_ray(mo, md, p, &f), RT_RAY_VALID);
  assert_false(signbit(p[0]) || signbit(p[1]));
  assert_true(signbit(p[4])); /* -1e-30 stays negative */
  /* v = RN(-0 / 1) = -0 turns +0 */
  assert_false(signbit(p[3]));
}

static void test_classify_rounding(void **state) {
  (void)state;
  expect_rounded(3, 1, 2);
  expect_rounded(3e-45f, 1e-45f, 2e-45f); /* denormal directions */
  expect_rounded(FLT_MAX, FLT_MAX / 3, -FLT_MAX / 7);
  expect_rounded(1e-40f, 3e-41f, 7e-44f);
  expect_rounded(1, 1e-40f, 0.3f); /* a denormal quotient */
  uint64_t s = 3;
  for (int t = 0; t < 2000; t++) {
    float d0 = rt_rng_float(&s) + 0.5f, d1 = rt_rng_float(&s),
          d2 = rt_rng_float(&s);
    expect_rounded(d0, d1 * 0.49f, -d2 * 0.49f);
  }
  /* Scale invariance: the same ray at every scale gives the same u, v. */
  float o[3] = {0, 0, 0}, p[5], q[5];
  unsigned f, g;
  float d[3] = {0.7f, 0.3f, -0.1f};
  assert_int_equal(rt_classify_ray(o, d, p, &f), RT_RAY_VALID);
  for (int e = -140; e <= 120; e += 20) {
    float ds[3] = {ldexpf(d[0], e), ldexpf(d[1], e), ldexpf(d[2], e)};
    if (ds[2] == 0)
      continue; /* the smallest component underflowed */
    assert_int_equal(rt_classify_ray(o, ds, q, &g), RT_RAY_VALID);
    assert_int_equal(f, g);
    if (fabsf(ds[2]) >= FLT_MIN)
      assert_memory_equal(p + 3, q + 3, 2 * sizeof(float));
  }
}

static void test_classify_invalid(void **state) {
  (void)state;
  float ok[3] = {1, 2, 3}, p[5];
  unsigned f;
  float nan_o[3] = {NAN, 0, 0}, inf_d[3] = {1, INFINITY, 0},
        zero_d[3] = {0, -0.0f, 0};
  assert_int_equal(rt_classify_ray(nan_o, ok, p, &f), RT_RAY_BAD_ORIGIN);
  assert_int_equal(rt_classify_ray(ok, inf_d, p, &f), RT_RAY_BAD_DIRECTION);
  assert_int_equal(rt_classify_ray(ok, zero_d, p, &f), RT_RAY_ZERO_DIRECTION);
  float big[3] = {FLT_MAX, -FLT_MAX, 1e-45f};
  assert_int_equal(rt_classify_ray(big, big, p, &f), RT_RAY_VALID);
  rt_error_t err;
  rt_invalid_error(&err, 3, 17, RT_RAY_ZERO_DIRECTION);
  assert_int_equal(err.code, RT_EINVALID_RAY);
  assert_non_null(strstr(err.msg, "3 rays are invalid"));
  assert_non_null(strstr(err.msg, "ray 17"));
  assert_non_null(strstr(err.msg, "(0, 0, 0)"));
  assert_non_null(strstr(err.msg, "invalid=separate"));
}

static void test_options_check(void **state) {
  (void)state;
  rt_options_t o;
  rt_error_t err;
  rt_options_default(&o);
  assert_int_equal(rt_options_check(&o, &err), RT_EOK);
  o.leaf_size = 0;
  assert_int_equal(rt_options_check(&o, &err), RT_EINVALID_ARGUMENT);
  assert_non_null(strstr(err.msg, "leaf_size must be in 1 .. 2^31, got 0"));
  rt_options_default(&o);
  o.leaf_size = RT_MAX_LEAF_SIZE;
  assert_int_equal(rt_options_check(&o, &err), RT_EOK);
  o.leaf_size = RT_MAX_LEAF_SIZE + 1;
  assert_int_equal(rt_options_check(&o, &err), RT_EINVALID_ARGUMENT);
  rt_options_default(&o);
  o.max_depth = 12;
  assert_int_equal(rt_options_check(&o, &err), RT_EINVALID_ARGUMENT);
  assert_non_null(strstr(err.msg, "max_depth must be in 0 .. 11, got 12"));
  rt_options_default(&o);
  o.want = 8;
  assert_int_equal(rt_options_check(&o, &err), RT_EINVALID_ARGUMENT);
  rt_options_default(&o);
  o.uv_bounds = (rt_uv_bounds_t)2;
  assert_int_equal(rt_options_check(&o, &err), RT_EINVALID_ARGUMENT);
  rt_options_default(&o);
  o.invalid = (rt_invalid_t)5;
  assert_int_equal(rt_options_check(&o, &err), RT_EINVALID_ARGUMENT);
  rt_options_default(&o);
  assert_int_equal(o.leaf_order, RT_LEAF_ORDER_KEY);
  o.leaf_order = RT_LEAF_ORDER_INDEX;
  assert_int_equal(rt_options_check(&o, &err), RT_EOK);
  o.leaf_order = (rt_leaf_order_t)2;
  assert_int_equal(rt_options_check(&o, &err), RT_EINVALID_ARGUMENT);
  assert_non_null(strstr(err.msg, "leaf_order must be key or index, got 2"));
}

static void test_widen_uv(void **state) {
  (void)state;
  float lo = 0.0f, hi = 0.0f;
  rt_widen_uv(&lo, &hi);
  assert_true(lo == -1e-45f && hi == 1e-45f);
  lo = -1.0f, hi = 1.0f;
  rt_widen_uv(&lo, &hi);
  assert_true(lo == -1.0f && hi == 1.0f);
  lo = 0.5f, hi = 0.5f;
  rt_widen_uv(&lo, &hi);
  assert_true(lo == nextafterf(0.5f, 0) && hi == nextafterf(0.5f, 1));
}

/* Both builders refuse before touching a ray: a batch over the engine's
 * limit (its arrays never read, so NULL here) and options out of range. */
static void test_build_check(void **state) {
  (void)state;
  rt_options_t opt;
  rt_options_default(&opt);
  rt_batch_t huge = {NULL, NULL, (size_t)RT_ENGINE_MAX_RAYS + 1};
  rt_error_t err;
  assert_int_equal(rt_build_check(&huge, &opt, &err), RT_ETOO_LARGE);
  assert_non_null(strstr(err.msg, "at most"));
  rt_tree_t t;
  assert_int_equal(rt_reference_build(&huge, &opt, &t, &err), RT_ETOO_LARGE);
  assert_null(t.perm);
  rt_batch_t none = {NULL, NULL, 0};
  assert_int_equal(rt_build_check(&none, &opt, &err), RT_EOK);
  opt.max_depth = RT_MAX_DEPTH + 1;
  assert_int_equal(rt_build_check(&none, &opt, &err), RT_EINVALID_ARGUMENT);
  assert_non_null(strstr(err.msg, "max_depth"));
}

int main(void) {
  const struct CMUnitTest tests[] = {
      cmocka_unit_test(test_boundaries_exact),
      cmocka_unit_test(test_equal_bounds_give_cell_zero),
      cmocka_unit_test(test_make_key_interleaves),
      cmocka_unit_test(test_classify_faces_and_ties),
      cmocka_unit_test(test_classify_rounding),
      cmocka_unit_test(test_classify_invalid),
      cmocka_unit_test(test_options_check),
      cmocka_unit_test(test_widen_uv),
      cmocka_unit_test(test_build_check),
  };
  return cmocka_run_group_tests(tests, NULL, NULL);
}
