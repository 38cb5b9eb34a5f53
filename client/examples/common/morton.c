/* The orders of morton.h. */
#include "client/examples/common/morton.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static void *xmalloc(size_t n) {
  void *p = malloc(n ? n : 1);
  if (p == NULL) {
    fprintf(stderr, "%s: out of memory (%zu bytes)\n",
            program_invocation_short_name, n);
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

uint64_t demo_origin_code(const float *p, const float lo[3], const float hi[3],
                          int bits) {
  float cells = (float)(1u << bits);
  uint64_t q[3];
  for (int k = 0; k < 3; k++) {
    float u = (p[k] - lo[k]) / (hi[k] - lo[k] + 1e-30f);
    q[k] = (uint64_t)fminf(cells - 1, fmaxf(0.0f, u * cells));
  }
  return part1by2(q[0]) | part1by2(q[1]) << 1 | part1by2(q[2]) << 2;
}

uint32_t *demo_radix_sort(uint64_t *key, uint32_t *val, uint64_t *key2,
                          uint32_t *val2, size_t n) {
  for (int shift = 0; shift < 64; shift += 11) { /* 11-bit digits */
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

void demo_morton_order(const float *o, const float *d, size_t base, size_t n,
                       const float lo[3], const float hi[3], uint32_t *order) {
  uint64_t *key = xmalloc(8 * n), *key2 = xmalloc(8 * n);
  uint32_t *val2 = xmalloc(4 * n);
  for (size_t j = 0; j < n; j++) {
    size_t i = base + j;
    const float *di = d + 3 * i;
    float l1 = fabsf(di[0]) + fabsf(di[1]) + fabsf(di[2]);
    float ox = di[0] / l1, oy = di[1] / l1;
    if (di[2] < 0) { /* fold the lower half of the octahedron */
      float tx = (1 - fabsf(oy)) * (ox >= 0 ? 1.0f : -1.0f);
      oy = (1 - fabsf(ox)) * (oy >= 0 ? 1.0f : -1.0f);
      ox = tx;
    }
    uint64_t du = (uint64_t)fminf(65535.0f, (ox * 0.5f + 0.5f) * 65536.0f);
    uint64_t dv = (uint64_t)fminf(65535.0f, (oy * 0.5f + 0.5f) * 65536.0f);
    key[j] = demo_origin_code(o + 3 * i, lo, hi, 10) << 32 |
             (part1by1(du) | part1by1(dv) << 1);
    order[j] = (uint32_t)i;
  }
  uint32_t *sorted = demo_radix_sort(key, order, key2, val2, n);
  if (sorted != order)
    memcpy(order, sorted, 4 * n);
  free(key), free(key2), free(val2);
}

size_t demo_leaf_groups(const float *o, size_t base, const rt_tree_t *t,
                        const float lo[3], const float hi[3], int bits,
                        uint32_t *start, uint32_t *count) {
  size_t n = t->n_leaves;
  uint64_t *key = xmalloc(8 * n), *key2 = xmalloc(8 * n);
  uint32_t *leaf = xmalloc(4 * n), *leaf2 = xmalloc(4 * n);
  for (size_t l = 0; l < n; l++) {
    uint32_t first_ray = t->perm[t->first[t->leaves[l]]];
    key[l] = demo_origin_code(o + 3 * (base + first_ray), lo, hi, bits);
    leaf[l] = (uint32_t)l;
  }
  const uint32_t *sorted = demo_radix_sort(key, leaf, key2, leaf2, n);
  for (size_t l = 0; l < n; l++) {
    uint32_t node = t->leaves[sorted[l]];
    start[l] = (uint32_t)base + t->first[node];
    count[l] = t->count[node];
  }
  free(key), free(key2), free(leaf), free(leaf2);
  return n;
}
