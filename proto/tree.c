/* The options and the tree's lifetime (docs/TREE.md sections 1 and 8),
 * shared by the engine, the codec and the client library. */
#include "raytree/tree.h"

#include <stdlib.h>
#include <string.h>

void rt_options_default(rt_options_t *opt) {
  opt->leaf_size = 64;
  opt->max_depth = RT_MAX_DEPTH;
  opt->uv_bounds = RT_UV_TIGHT;
  opt->invalid = RT_INVALID_REJECT;
  opt->want = RT_WANT_NODES | RT_WANT_LEAVES;
  opt->leaf_order = RT_LEAF_ORDER_KEY;
}

rt_code_t rt_options_check(const rt_options_t *opt, rt_error_t *err) {
  if (opt == NULL) /* the defaults, which are in range */
    return RT_EOK;
  if (opt->leaf_size < 1 || opt->leaf_size > RT_MAX_LEAF_SIZE)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "leaf_size must be in 1 .. 2^31, got %u",
                        opt->leaf_size);
  if (opt->max_depth > RT_MAX_DEPTH)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "max_depth must be in 0 .. %d, got %u", RT_MAX_DEPTH,
                        opt->max_depth);
  if (opt->uv_bounds != RT_UV_TIGHT && opt->uv_bounds != RT_UV_FULL)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "uv_bounds must be tight or full, got %d",
                        (int)opt->uv_bounds);
  if (opt->invalid != RT_INVALID_REJECT && opt->invalid != RT_INVALID_SEPARATE)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "invalid must be reject or separate, got %d",
                        (int)opt->invalid);
  if (opt->want & ~(RT_WANT_NODES | RT_WANT_LEAVES | RT_WANT_NODE_BOUNDS))
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "want may hold only nodes, leaves and node_bounds "
                        "(bits 1, 2, 4), got 0x%x",
                        opt->want);
  if (opt->leaf_order != RT_LEAF_ORDER_KEY &&
      opt->leaf_order != RT_LEAF_ORDER_INDEX)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "leaf_order must be key or index, got %d",
                        (int)opt->leaf_order);
  return RT_EOK;
}

void rt_tree_free(rt_tree_t *t) {
  if (t == NULL)
    return;
    /* A view's arrays lie in a region the tree does not own. */
#define XX(name, type, dtype, n, per, want)                                    \
  if (!t->view)                                                                \
    free(t->name);
  RT_TREE_ARRAY_MAP(XX)
#undef XX
  memset(t, 0, sizeof(*t));
}

void rt_tree_keep_wanted(rt_tree_t *t, unsigned want) {
#define XX(name, type, dtype, n, per, bit)                                     \
  if ((bit) != 0 && !(want & (bit))) {                                         \
    if (!t->view)                                                              \
      free(t->name);                                                           \
    t->name = NULL;                                                            \
  }
  RT_TREE_ARRAY_MAP(XX)
#undef XX
  if (!(want & RT_WANT_LEAVES))
    t->n_leaves = 0;
  if (!(want & (RT_WANT_NODES | RT_WANT_NODE_BOUNDS)))
    t->n_nodes = 0;
}

/* The proof of rt_tree_max_nodes (docs/TREE.md section 6): an output
 * area sized by it must hold every tree's answer in place
 * (docs/PROTOCOL.md section 12.3), so this must hold for every batch.
 * Let q = n / (leaf_size + 1), rounded down, and D = max_depth. Level 0
 * is the 6 roots. A node of level l >= 1 is a non-empty child of a split
 * node of level l - 1,
 * and the nodes of one level hold disjoint rays, so there are N_l <= n of
 * them. A split node holds more than leaf_size rays, so a level has S_l
 * <= min(N_l, q) split nodes (S_0 <= min(6, q)), and none at level D;
 * each has at most 32 children, so N_{l+1} <= min(32 S_l, n). Walking the
 * levels with these gives (a) N <= 6 + sum of the N_l. Also every node
 * past the roots is a leaf or a split node: the leaves past the roots are
 * non-empty and disjoint, at most n of them, so (b) N <= 6 + n + the sum
 * of S_l over levels 1 .. D - 1. N is at most the smaller. (b) is nearly
 * reached: pairs of equal rays at leaf_size 1 chain down to level D (11
 * nodes a pair: 2^20 such rays answer 102 MB, the bound 117 MB), and at
 * leaf_size 64 split nodes that each shed 31 one-ray leaves down a chain
 * would make about n nodes: no bound from n and opt alone can be much
 * smaller. */
uint64_t rt_tree_max_nodes(uint64_t n, const rt_options_t *opt) {
  rt_options_t def;
  if (opt == NULL) {
    rt_options_default(&def);
    opt = &def;
  }
  const uint64_t q = n / ((uint64_t)opt->leaf_size + 1);
  uint64_t s = q < RT_ROOTS ? q : RT_ROOTS; /* S_l, from level 0 */
  uint64_t sum_n = 0, sum_s = 0;            /* over levels 1 .. D */
  for (uint32_t l = 1; l <= opt->max_depth && s > 0; l++) {
    uint64_t nodes = 32 * s < n ? 32 * s : n;
    sum_n += nodes;
    s = l == opt->max_depth ? 0 : nodes < q ? nodes : q;
    sum_s += s;
  }
  uint64_t b = n + sum_s;
  return RT_ROOTS + (sum_n < b ? sum_n : b);
}

/* The structural check of rt_tree_check, in four passes: which arrays came,
 * the rays (perm with invalid), the nodes, the leaves. Each refuses with
 * the first fault it meets; none reads an index it has not bounded. */

/* clang-format off */
#define NODE_ARRAYS(XX) XX(first) XX(count) XX(child_first) XX(child_count) \
  XX(level) XX(cell)
/* clang-format on */

/* Every array the counts call for is there, the node arrays all or none. */
static rt_code_t check_arrays(const rt_tree_t *t, rt_error_t *err) {
  if ((uint64_t)t->n_valid + t->n_invalid != t->n_rays)
    return rt_set_error(err, RT_EPROTOCOL,
                        "n_valid %u + n_invalid %u is not n_rays %u",
                        t->n_valid, t->n_invalid, t->n_rays);
  const char *lacks = t->n_valid && !t->perm        ? "perm"
                      : t->n_invalid && !t->invalid ? "invalid"
                      : t->n_leaves && !t->leaves   ? "leaves"
                                                    : NULL;
  int some = 0, all = 1;
#define XX(name) some |= t->name != NULL, all &= t->name != NULL;
  NODE_ARRAYS(XX)
#undef XX
  if (lacks == NULL && some && !all)
    lacks = "some node arrays (first, count, child_first, child_count, "
            "level, cell come together)";
  if (lacks == NULL && t->n_nodes && !all && !t->node_bounds)
    lacks = "node arrays or node_bounds for its n_nodes";
  if (lacks)
    return rt_set_error(err, RT_EPROTOCOL, "the tree lacks %s", lacks);
  if (t->n_nodes != 0 && t->n_nodes < RT_ROOTS)
    return rt_set_error(err, RT_EPROTOCOL,
                        "n_nodes %u: the six roots are always nodes 0..5",
                        t->n_nodes);
  if (t->depth > RT_MAX_DEPTH || t->n_leaves > t->n_valid)
    return rt_set_error(err, RT_EPROTOCOL,
                        "depth %u (at most %d) or n_leaves %u (at most "
                        "n_valid %u) out of range",
                        t->depth, RT_MAX_DEPTH, t->n_leaves, t->n_valid);
  return RT_EOK;
}

/* The first fault of perm and invalid, for the message: the slow path of
 * check_rays, taken only when the fast one found there is one. */
static rt_code_t ray_fault(const rt_tree_t *t, uint64_t *seen,
                           rt_error_t *err) {
  const uint32_t n = t->n_rays;
  memset(seen, 0, ((size_t)n / 64 + 1) * sizeof(*seen));
  for (uint32_t i = 0; i < t->n_valid; i++) {
    uint32_t r = t->perm[i];
    if (r >= n || (seen[r / 64] & 1ull << (r % 64)))
      return rt_set_error(err, RT_EPROTOCOL,
                          r >= n ? "perm[%u] = %u is not a ray of the %u sent"
                                 : "perm[%u] = %u repeats a ray (of %u)",
                          i, r, n);
    seen[r / 64] |= 1ull << (r % 64);
  }
  for (uint32_t i = 0; i < t->n_invalid; i++) {
    uint32_t r = t->invalid[i];
    if (r >= n || (i > 0 && r <= t->invalid[i - 1]) ||
        (seen[r / 64] & 1ull << (r % 64)))
      return rt_set_error(err, RT_EPROTOCOL,
                          "invalid[%u] = %u is out of range (%u rays), not "
                          "ascending or also in perm",
                          i, r, n);
    seen[r / 64] |= 1ull << (r % 64);
  }
  return rt_set_error(err, RT_EPROTOCOL,
                      "perm and invalid are no "
                      "permutation of the rays");
}

/* perm and invalid name every ray once, invalid ascending: a bit a ray.
 * Without a branch a ray: every index below n_rays, and as many bits set
 * as indices listed (n_valid + n_invalid = n_rays, check_arrays) means
 * none repeats, so the two are a permutation of the rays. */
static rt_code_t check_rays(const rt_tree_t *t, rt_error_t *err) {
  const uint32_t n = t->n_rays;
  size_t words = (size_t)n / 64 + 1;
  uint64_t *seen = calloc(words, sizeof(uint64_t));
  if (seen == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY,
                        "out of memory checking a tree of %u rays", n);
  uint32_t high = 0, down = 0; /* the largest index; invalid's descents */
  const uint32_t *perm = t->perm, m = t->n_valid;
  /* Two a step: the random read-modify-writes of the bits overlap. */
  for (uint32_t i = 0; i < m / 2 * 2; i += 2) {
    uint32_t r = perm[i], q = perm[i + 1];
    high = r > high ? r : high;
    high = q > high ? q : high;
    r = r < n ? r : 0; /* high tells; the stores stay in bounds */
    q = q < n ? q : 0;
    seen[r / 64] |= 1ull << (r % 64);
    seen[q / 64] |= 1ull << (q % 64);
  }
  for (uint32_t i = m / 2 * 2; i < m; i++) {
    uint32_t r = perm[i];
    high = r > high ? r : high;
    r = r < n ? r : 0;
    seen[r / 64] |= 1ull << (r % 64);
  }
  for (uint32_t i = 0; i < t->n_invalid; i++) {
    uint32_t r = t->invalid[i];
    high = r > high ? r : high;
    down += i > 0 && r <= t->invalid[i - 1];
    r = r < n ? r : 0;
    seen[r / 64] |= 1ull << (r % 64);
  }
  uint64_t bits = 0;
  for (size_t w = 0; w < words; w++)
    bits += (uint64_t)__builtin_popcountll(seen[w]);
  rt_code_t rc = RT_EOK;
  if ((n > 0 && high >= n) || down || bits != n)
    rc = ray_fault(t, seen, err);
  free(seen);
  return rc;
}

/* Node p's children c .. c + k - 1 tile p's range in order, one level
 * down (at most depth), each non-empty, their cells p's cell and then
 * ascending digits. So each lies in perm when p does. */
static rt_code_t check_children(const rt_tree_t *t, uint32_t p,
                                rt_error_t *err) {
  const uint32_t *first = t->first, *count = t->count;
  const uint64_t *cell = t->cell;
  const uint32_t c = t->child_first[p], k = t->child_count[p];
  const unsigned level = t->level[p] + 1u;
  uint64_t at = first[p], prev = cell[p] << 5;
  for (uint32_t j = c; j < c + k; j++) {
    uint64_t digit = cell[j] - (cell[p] << 5);
    if (count[j] == 0 || count[j] > count[p] || first[j] != at ||
        t->level[j] != level || level > t->depth || digit > 31 ||
        (j > c && cell[j] <= prev))
      return rt_set_error(err, RT_EPROTOCOL,
                          "node %u (child %u of node %u): first %u, count "
                          "%u, level %u, cell 0x%llx do not continue its "
                          "parent's range at %llu, level %u (depth %u), "
                          "cell 0x%llx",
                          j, j - c, p, first[j], count[j], t->level[j],
                          (unsigned long long)cell[j], (unsigned long long)at,
                          level - 1, t->depth, (unsigned long long)cell[p]);
    at += count[j];
    prev = cell[j];
  }
  if (at != (uint64_t)first[p] + count[p])
    return rt_set_error(err, RT_EPROTOCOL,
                        "the children of node %u hold %llu of its %u rays", p,
                        (unsigned long long)(at - first[p]), count[p]);
  return RT_EOK;
}

/* The roots are nodes 0..5, level 0, cell = face, and tile perm. */
static rt_code_t check_roots(const rt_tree_t *t, rt_error_t *err) {
  uint64_t at = 0;
  for (uint32_t f = 0; f < RT_ROOTS; f++) {
    if (t->level[f] != 0 || t->cell[f] != f || t->first[f] > t->n_valid ||
        (t->count[f] && t->first[f] != at))
      return rt_set_error(err, RT_EPROTOCOL,
                          "root %u: level %u, cell 0x%llx, first %u is not "
                          "level 0, cell %u, perm offset %llu",
                          f, t->level[f], (unsigned long long)t->cell[f],
                          t->first[f], f, (unsigned long long)at);
    at += t->count[f];
  }
  if (at != t->n_valid)
    return rt_set_error(err, RT_EPROTOCOL, "the roots hold %llu rays, perm %u",
                        (unsigned long long)at, t->n_valid);
  return RT_EOK;
}

/* The roots tile perm; the children of the split nodes, in node order,
 * are nodes 6 .. n_nodes - 1 once each, always after their parent
 * (breadth-first), so the tree is a tree, and each child's range lies in
 * its parent's (check_children), so every node's lies in perm. */
static rt_code_t check_nodes(const rt_tree_t *t, rt_error_t *err) {
  if (t->first == NULL)
    return RT_EOK;
  rt_code_t rc = check_roots(t, err);
  uint64_t next = RT_ROOTS;
  for (uint32_t i = 0; rc == RT_EOK && i < t->n_nodes; i++) {
    uint32_t cf = t->child_first[i], k = t->child_count[i];
    if (k == 0
            ? cf != 0
            : k > 32 || cf != next || cf <= i || (uint64_t)cf + k > t->n_nodes)
      return rt_set_error(err, RT_EPROTOCOL,
                          "node %u: its %u children from node %u are not "
                          "the next nodes after it, breadth-first (of %u)",
                          i, k, cf, t->n_nodes);
    next += k;
    if (k)
      rc = check_children(t, i, err);
  }
  if (rc == RT_EOK && next != t->n_nodes)
    return rt_set_error(err, RT_EPROTOCOL,
                        "nodes %llu .. %u are no node's children",
                        (unsigned long long)next, t->n_nodes - 1);
  return rc;
}

/* The leaves are childless nodes whose ranges tile perm in order. */
static rt_code_t check_leaves(const rt_tree_t *t, rt_error_t *err) {
  uint64_t at = 0;
  for (uint32_t l = 0; t->leaves && l < t->n_leaves; l++) {
    uint32_t node = t->leaves[l];
    /* Without node arrays there are no ranges to tile, only the index to
     * bound (by node_bounds' n_nodes, when they came). */
    if (t->first == NULL && (t->n_nodes == 0 || node < t->n_nodes))
      continue;
    if (node >= t->n_nodes || t->first == NULL || t->child_count[node] != 0 ||
        t->count[node] == 0 || t->first[node] != at)
      return rt_set_error(err, RT_EPROTOCOL,
                          "leaf %u names node %u (of %u), which is no "
                          "non-empty leaf continuing the tiling of perm at "
                          "%llu",
                          l, node, t->n_nodes, (unsigned long long)at);
    at += t->count[node];
  }
  if (t->leaves && t->first && at != t->n_valid)
    return rt_set_error(err, RT_EPROTOCOL,
                        "the leaves cover %llu of the %u rays of perm",
                        (unsigned long long)at, t->n_valid);
  return RT_EOK;
}

rt_code_t rt_tree_check(const rt_tree_t *t, rt_error_t *err) {
  rt_code_t rc = check_arrays(t, err);
  if (rc == RT_EOK)
    rc = check_rays(t, err);
  if (rc == RT_EOK)
    rc = check_nodes(t, err);
  if (rc == RT_EOK)
    rc = check_leaves(t, err);
  return rc;
}
