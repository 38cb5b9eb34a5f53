/* The options and the tree's lifetime (SPEC sections 1 and 8), shared by the
 * engine, the codec and the client library. */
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
#define XX(name, type, dtype, n, per, want) free(t->name);
  RT_TREE_ARRAY_MAP(XX)
#undef XX
  memset(t, 0, sizeof(*t));
}

void rt_tree_keep_wanted(rt_tree_t *t, unsigned want) {
#define XX(name, type, dtype, n, per, bit)                                     \
  if ((bit) != 0 && !(want & (bit))) {                                         \
    free(t->name);                                                             \
    t->name = NULL;                                                            \
  }
  RT_TREE_ARRAY_MAP(XX)
#undef XX
  if (!(want & RT_WANT_LEAVES))
    t->n_leaves = 0;
  if (!(want & (RT_WANT_NODES | RT_WANT_NODE_BOUNDS)))
    t->n_nodes = 0;
}
