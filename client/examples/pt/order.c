/* The orders of order.h. */
#include "client/examples/pt/order.h"

#include <stdlib.h>

#include "client/examples/common/morton.h"

size_t pt_leaf_groups(const pt_stream_t *s, size_t base, const rt_tree_t *t,
                      const float lo[3], const float hi[3], uint32_t *order,
                      uint32_t *start, uint32_t *count) {
  size_t n = demo_leaf_groups(s->o, base, t, lo, hi, 21, start, count);
  for (uint32_t j = 0; j < t->n_valid; j++)
    order[base + j] = (uint32_t)base + t->perm[j];
  return n;
}

static int by_value(const void *a, const void *b) {
  uint32_t x = *(const uint32_t *)a, y = *(const uint32_t *)b;
  return (x > y) - (x < y);
}

void pt_leaf_order_index(rt_tree_t *t) {
  for (uint32_t l = 0; l < t->n_leaves; l++) {
    uint32_t *r = t->perm + t->first[t->leaves[l]];
    uint32_t c = t->count[t->leaves[l]];
    if (c > 128) { /* only leaves at max_depth grow this big */
      qsort(r, c, 4, by_value);
      continue;
    }
    for (uint32_t i = 1; i < c; i++) { /* insertion sort: leaves are small */
      uint32_t x = r[i], j = i;
      for (; j > 0 && r[j - 1] > x; j--)
        r[j] = r[j - 1];
      r[j] = x;
    }
  }
}

void pt_shuffle(uint32_t *order, size_t n, uint64_t seed) {
  uint64_t x = seed | 1;
  for (size_t i = 0; i < n; i++)
    order[i] = (uint32_t)i;
  for (size_t i = n; i > 1; i--) {
    x ^= x << 13, x ^= x >> 7, x ^= x << 17;
    size_t j = (size_t)(x % i);
    uint32_t v = order[i - 1];
    order[i - 1] = order[j];
    order[j] = v;
  }
}

void pt_sort_by_origin(const pt_stream_t *s, uint32_t *idx, size_t n,
                       const float lo[3], const float hi[3]) {
  uint64_t key[256];
  for (size_t at = 0; at < n; at += 256) { /* big leaves: in runs of 256 */
    size_t m = n - at < 256 ? n - at : 256;
    uint32_t *r = idx + at;
    for (size_t i = 0; i < m; i++)
      key[i] = demo_origin_code(s->o + 3 * (size_t)r[i], lo, hi, 21);
    for (size_t i = 1; i < m; i++) {
      uint64_t k = key[i];
      uint32_t v = r[i];
      size_t j = i;
      for (; j > 0 && key[j - 1] > k; j--)
        key[j] = key[j - 1], r[j] = r[j - 1];
      key[j] = k, r[j] = v;
    }
  }
}
