/* The orders of order.h. */
#include "order.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static void *xmalloc(size_t n) {
  void *p = malloc(n ? n : 1);
  if (p == NULL) {
    fprintf(stderr, "raytree-pt: out of memory (%zu bytes)\n", n);
    exit(1);
  }
  return p;
}

/* Spreads the low 21 bits of x three ways, or the low 32 bits two ways,
 * for a Morton code. */
static uint64_t part1by2(uint64_t x) {
  x &= 0x1fffff;
  x = (x | x << 32) & 0x1f00000000ffffull;
  x = (x | x << 16) & 0x1f0000ff0000ffull;
  x = (x | x << 8) & 0x100f00f00f00f00full;
  x = (x | x << 4) & 0x10c30c30c30c30c3ull;
  x = (x | x << 2) & 0x1249249249249249ull;
  return x;
}
static uint64_t part1by1(uint64_t x) {
  x &= 0xffffffff;
  x = (x | x << 16) & 0x0000ffff0000ffffull;
  x = (x | x << 8) & 0x00ff00ff00ff00ffull;
  x = (x | x << 4) & 0x0f0f0f0f0f0f0f0full;
  x = (x | x << 2) & 0x3333333333333333ull;
  x = (x | x << 1) & 0x5555555555555555ull;
  return x;
}

/* The Morton code of point p quantized to `bits` bits an axis in
 * [lo, hi]. */
static uint64_t origin_code(const float *p, const float lo[3],
                            const float hi[3], int bits) {
  float cells = (float)(1u << bits);
  uint64_t q[3];
  for (int k = 0; k < 3; k++) {
    float u = (p[k] - lo[k]) / (hi[k] - lo[k] + 1e-30f);
    q[k] = (uint64_t)fminf(cells - 1, fmaxf(0.0f, u * cells));
  }
  return part1by2(q[0]) | part1by2(q[1]) << 1 | part1by2(q[2]) << 2;
}

/* Sorts (key[i], val[i]) by key, stably: LSD radix with 11-bit digits,
 * skipping a digit every key shares. The result may end in the scratch
 * arrays; the returned pointer says where the values are. */
static uint32_t *radix_sort(uint64_t *key, uint32_t *val, uint64_t *key2,
                            uint32_t *val2, size_t n) {
  for (int shift = 0; shift < 64; shift += 11) {
    size_t cnt[2049] = {0}; /* on the stack: sorts run on several threads */
    for (size_t i = 0; i < n; i++)
      cnt[((key[i] >> shift) & 2047) + 1]++;
    if (n == 0 || cnt[((key[0] >> shift) & 2047) + 1] == n)
      continue; /* one digit for all: nothing moves */
    for (int b = 0; b < 2048; b++)
      cnt[b + 1] += cnt[b];
    for (size_t i = 0; i < n; i++) {
      size_t at = cnt[(key[i] >> shift) & 2047]++;
      key2[at] = key[i];
      val2[at] = val[i];
    }
    uint64_t *tk = key;
    key = key2, key2 = tk;
    uint32_t *tv = val;
    val = val2, val2 = tv;
  }
  return val;
}

void pt_morton_order(const pt_stream_t *s, size_t base, size_t n,
                     const float lo[3], const float hi[3], uint32_t *order) {
  uint64_t *key = xmalloc(8 * n), *key2 = xmalloc(8 * n);
  uint32_t *val2 = xmalloc(4 * n);
  for (size_t j = 0; j < n; j++) {
    size_t i = base + j;
    const float *d = s->d + 3 * i;
    float l1 = fabsf(d[0]) + fabsf(d[1]) + fabsf(d[2]);
    float ox = d[0] / l1, oy = d[1] / l1;
    if (d[2] < 0) { /* fold the lower half of the octahedron */
      float tx = (1 - fabsf(oy)) * (ox >= 0 ? 1.0f : -1.0f);
      oy = (1 - fabsf(ox)) * (oy >= 0 ? 1.0f : -1.0f);
      ox = tx;
    }
    uint64_t du = (uint64_t)fminf(65535.0f, (ox * 0.5f + 0.5f) * 65536.0f);
    uint64_t dv = (uint64_t)fminf(65535.0f, (oy * 0.5f + 0.5f) * 65536.0f);
    key[j] = origin_code(s->o + 3 * i, lo, hi, 10) << 32 |
             (part1by1(du) | part1by1(dv) << 1);
    order[j] = (uint32_t)i;
  }
  uint32_t *sorted = radix_sort(key, order, key2, val2, n);
  if (sorted != order)
    memcpy(order, sorted, 4 * n);
  free(key), free(key2), free(val2);
}

size_t pt_leaf_groups(const pt_stream_t *s, size_t base, const rt_tree_t *t,
                      const float lo[3], const float hi[3], uint32_t *order,
                      uint32_t *start, uint32_t *count) {
  size_t n = t->n_leaves;
  uint64_t *key = xmalloc(8 * n), *key2 = xmalloc(8 * n);
  uint32_t *leaf = xmalloc(4 * n), *leaf2 = xmalloc(4 * n);
  for (size_t l = 0; l < n; l++) {
    uint32_t first_ray = t->perm[t->first[t->leaves[l]]];
    key[l] = origin_code(s->o + 3 * (base + first_ray), lo, hi, 21);
    leaf[l] = (uint32_t)l;
  }
  const uint32_t *sorted = radix_sort(key, leaf, key2, leaf2, n);
  for (size_t l = 0; l < n; l++) {
    uint32_t node = t->leaves[sorted[l]];
    start[l] = (uint32_t)base + t->first[node];
    count[l] = t->count[node];
  }
  for (uint32_t j = 0; j < t->n_valid; j++)
    order[base + j] = (uint32_t)base + t->perm[j];
  free(key), free(key2), free(leaf), free(leaf2);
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
      key[i] = origin_code(s->o + 3 * (size_t)r[i], lo, hi, 21);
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
