#include "client/tools/check.h"

#include <stdio.h>
#include <stdlib.h>

/* SPEC section 11's check: perm is a permutation of the valid rays and the
 * leaves tile it in order. Returns 0, or 1 with why in msg. */
int rt_check_answer(const rt_tree_t *t, size_t n, char *msg, size_t len) {
  if (t->n_rays != n || t->n_valid != n) {
    snprintf(msg, len, "n_rays %u, n_valid %u for %zu valid rays", t->n_rays,
             t->n_valid, n);
    return 1;
  }
  /* A bit a ray: 32 KiB for 256K rays stays in the first-level cache,
   * where perm's scattered indices land (the harness checks every
   * answer on the cores the engine builds on). */
  uint64_t *seen = calloc(n / 64 + 1, sizeof(uint64_t));
  int bad = 0;
  for (uint32_t i = 0; i < t->n_valid && !bad; i++) {
    uint32_t r = t->perm[i];
    uint64_t bit = 1ull << (r % 64);
    if (r >= n || (seen[r / 64] & bit)) {
      snprintf(msg, len, "perm[%u] = %u is out of range or repeated", i, r);
      bad = 1;
    } else
      seen[r / 64] |= bit;
  }
  free(seen);
  if (bad)
    return 1;
  if (t->first == NULL || t->leaves == NULL) {
    snprintf(msg, len, "the answer has no nodes or leaves");
    return 1;
  }
  uint64_t at = 0;
  for (uint32_t l = 0; l < t->n_leaves; l++) {
    uint32_t node = t->leaves[l];
    if (node >= t->n_nodes || t->first[node] != at || t->count[node] == 0 ||
        t->child_count[node] != 0) {
      snprintf(msg, len,
               "leaf %u (node %u) does not continue the tiling at %llu", l,
               node, (unsigned long long)at);
      return 1;
    }
    at += t->count[node];
  }
  if (at != t->n_valid) {
    snprintf(msg, len, "the leaves cover %llu of %u rays",
             (unsigned long long)at, t->n_valid);
    return 1;
  }
  return 0;
}

int rt_check_index_order(const rt_tree_t *t, char *msg, size_t len) {
  for (uint32_t l = 0; l < t->n_leaves; l++) {
    uint32_t node = t->leaves[l], f = t->first[node];
    for (uint32_t i = f + 1; i < f + t->count[node]; i++)
      if (t->perm[i - 1] >= t->perm[i]) {
        snprintf(msg, len,
                 "leaf %u is not in index order under leaf_order=index: "
                 "perm[%u] = %u before perm[%u] = %u (a daemon without "
                 "leaf_order?)",
                 l, i - 1, t->perm[i - 1], i, t->perm[i]);
        return 1;
      }
  }
  return 0;
}
