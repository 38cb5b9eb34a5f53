/* The device radix sort against a simple stable sort: random keys, many
 * equal keys, partial bit ranges (stable in the bits left out), edges. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <cmocka.h>

#include "client/rays/rays.h"
#include "server/engine/engine.h"
#include "server/engine/state.h"
#include "server/engine/tuning.h"
#include "tests/support/fixture.h"

static rt_engine_t *engine;

static int open_engine(void **state) {
  (void)state;
  return (engine = rt_test_engine_open()) != NULL ? 0 : -1;
}

/* After every test: the pass length that streams back at its default,
 * should test_streamed fail half way. */
static int restore_engine(void **state) {
  (void)state;
  engine->stream_min_pairs = RT_STREAM_MIN_PAIRS;
  return 0;
}

static int close_engine(void **state) {
  (void)state;
  rt_engine_close(engine);
  return 0;
}

/* A stable insertion-merge sort by the bits [lo, hi) of the key: the
 * obvious oracle. */
static void oracle_sort(uint64_t *k, uint32_t *v, size_t n, unsigned lo,
                        unsigned hi) {
  uint64_t mask = hi - lo >= 64 ? ~0ull : ((1ull << (hi - lo)) - 1) << lo;
  uint64_t *tk = malloc(8 * (n ? n : 1));
  uint32_t *tv = malloc(4 * (n ? n : 1));
  for (size_t w = 1; w < n; w *= 2)
    for (size_t a = 0; a < n; a += 2 * w) {
      size_t m = a + w < n ? a + w : n, e = a + 2 * w < n ? a + 2 * w : n;
      size_t i = a, j = m, o = a;
      while (i < m || j < e)
        if (j >= e || (i < m && (k[i] & mask) <= (k[j] & mask)))
          tk[o] = k[i], tv[o++] = v[i++];
        else
          tk[o] = k[j], tv[o++] = v[j++];
      memcpy(k + a, tk + a, 8 * (e - a));
      memcpy(v + a, tv + a, 4 * (e - a));
    }
  free(tk);
  free(tv);
}

/* Sorts the n keys k (values: their indices) on the device and with the
 * oracle, by bits [lo, hi), and requires the same pairs; frees k. */
static void check_sort_keys(uint64_t *k, size_t n, unsigned lo, unsigned hi,
                            const char *what) {
  uint64_t *k2 = malloc(8 * (n ? n : 1));
  uint32_t *v = malloc(4 * (n ? n : 1)), *v2 = malloc(4 * (n ? n : 1));
  for (size_t i = 0; i < n; i++)
    v[i] = (uint32_t)i;
  memcpy(k2, k, 8 * n);
  memcpy(v2, v, 4 * n);
  rt_error_t err;
  assert_int_equal(rt_engine_sort_pairs(engine, k, v, n, lo, hi, &err), RT_EOK);
  oracle_sort(k2, v2, n, lo, hi);
  for (size_t i = 0; i < n; i++)
    if (k[i] != k2[i] || v[i] != v2[i])
      fail_msg("%s, n=%zu bits [%u,%u): pair %zu is (%llx, %u), want (%llx, "
               "%u)",
               what, n, lo, hi, i, (unsigned long long)k[i], v[i],
               (unsigned long long)k2[i], v2[i]);
  free(k), free(k2), free(v), free(v2);
}

static void check_sort(size_t n, unsigned distinct_bits, unsigned lo,
                       unsigned hi, uint64_t seed) {
  uint64_t *k = malloc(8 * (n ? n : 1));
  uint64_t s = seed;
  for (size_t i = 0; i < n; i++) {
    uint64_t x = rt_rng_next(&s);
    k[i] = distinct_bits >= 64 ? x : x & ((1ull << distinct_bits) - 1);
  }
  check_sort_keys(k, n, lo, hi, "random keys");
}

/* Keys whose bits [20, 64) stay the same for runs of 1 to `most` pairs,
 * as a camera's neighbouring pixels share their top digits, over random
 * low bits; with `random_half`, the second half random throughout. The
 * scatters keep a run's slot in a register where a sample of the digits
 * shows runs (kernels/sort.cl, scatter_runs), and must give the same
 * order as where it does not. */
static void check_sort_runs(size_t n, unsigned most, int random_half,
                            unsigned lo, unsigned hi, uint64_t seed) {
  uint64_t *k = malloc(8 * (n ? n : 1));
  uint64_t s = seed, top = 0;
  size_t left = 0;
  for (size_t i = 0; i < n; i++) {
    if (left == 0) {
      top = rt_rng_next(&s) << 20;
      left = 1 + rt_rng_next(&s) % most;
    }
    left--;
    uint64_t low = rt_rng_next(&s) & ((1ull << 20) - 1);
    k[i] = random_half && i >= n / 2 ? rt_rng_next(&s) : top | low;
  }
  check_sort_keys(k, n, lo, hi, random_half ? "runs, then random" : "runs");
}

static void test_random_keys(void **state) {
  (void)state;
  check_sort(100000, 64, 0, 64, 1);
  check_sort(300001, 58, 0, 58, 2);
  check_sort(4097, 64, 0, 64, 3);
}

static void test_many_equal_keys(void **state) {
  (void)state;
  check_sort(200000, 2, 0, 64, 4); /* four distinct keys */
  check_sort(50000, 0, 0, 64, 5);  /* all keys equal */
  check_sort(100000, 12, 0, 12, 6);
}

static void test_partial_bit_ranges(void **state) {
  (void)state;
  check_sort(100000, 64, 40, 58, 7); /* the top levels only */
  check_sort(100000, 64, 13, 14, 8); /* one bit */
  check_sort(70000, 64, 5, 29, 9);
  check_sort(1000, 64, 20, 20, 10); /* no bits: unchanged */
}

static void test_runs(void **state) {
  (void)state;
  check_sort_runs(300000, 40, 0, 0, 64, 21);
  check_sort_runs(300000, 40, 0, 20, 64, 22); /* the run bits only */
  check_sort_runs(200000, 300, 1, 0, 64, 23);
  check_sort_runs(5000, 8, 0, 0, 64, 24);
}

/* Every pass streamed (kernels/sort.cl, scatter_lines), however short:
 * the digits' whole lines go out at once and the lines shared with the
 * neighbouring blocks pair by pair; the same pairs as the oracle's. */
static void test_streamed(void **state) {
  (void)state;
  if (!engine->dev.stream_stores)
    skip();
  const uint32_t was = engine->stream_min_pairs;
  const uint64_t passes = engine->passes_streamed;
  engine->stream_min_pairs = 1;
  check_sort(100000, 64, 0, 64, 31);
  check_sort(300001, 58, 0, 58, 32);
  check_sort(4097, 64, 0, 64, 33);
  check_sort(200000, 2, 0, 64, 34); /* four digits, long lines */
  check_sort(70000, 64, 5, 29, 35);
  check_sort(100000, 64, 13, 14, 36); /* one bit */
  check_sort_runs(200000, 300, 1, 0, 64, 37);
  engine->stream_min_pairs = was;
  if (engine->passes_streamed == passes)
    fail_msg("no pass was streamed");
}

static void test_edges(void **state) {
  (void)state;
  check_sort(0, 64, 0, 64, 11);
  check_sort(1, 64, 0, 64, 12);
  check_sort(2, 64, 0, 64, 13);
  rt_error_t err;
  uint64_t k = 0;
  uint32_t v = 0;
  assert_int_equal(rt_engine_sort_pairs(engine, &k, &v, 1, 10, 65, &err),
                   RT_EINVALID_ARGUMENT);
}

int main(void) {
  const struct CMUnitTest tests[] = {
      cmocka_unit_test(test_random_keys),
      cmocka_unit_test(test_many_equal_keys),
      cmocka_unit_test(test_partial_bit_ranges),
      cmocka_unit_test(test_runs),
      cmocka_unit_test_teardown(test_streamed, restore_engine),
      cmocka_unit_test(test_edges),
  };
  return cmocka_run_group_tests(tests, open_engine, close_engine);
}
