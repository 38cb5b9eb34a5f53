/* The orders raytree-pt traces a bounce's batch in, besides the one the
 * wavefront made and the Morton origin-direction sort (common/morton.h):
 * raytreed's leaves in spatial order (raytree-ao's (c')), the leaf_order =
 * index variant of a tree, a finer origin order inside leaves, and a
 * shuffle. */
#ifndef PT_ORDER_H
#define PT_ORDER_H

#include <stddef.h>
#include <stdint.h>

#include "client/examples/pt/trace.h"
#include "raytree/client.h"

/* The groups of one tree over the rays base .. of s: its leaves ordered by
 * the Morton code of their first ray's origin (21 bits an axis within
 * [lo, hi]), ties by leaf, so that consecutive leaves are neighbours in
 * space as well. Writes order[base + j] = base + t->perm[j] and, for each
 * leaf in that order, start[] (an offset into order) and count[]. Returns
 * the number of groups (t->n_leaves). */
size_t pt_leaf_groups(const pt_stream_t *s, size_t base, const rt_tree_t *t,
                      const float lo[3], const float hi[3], uint32_t *order,
                      uint32_t *start, uint32_t *count);

/* SPEC section 5's leaf_order = index, made from a key-ordered tree on the
 * client: each leaf's range of perm sorted by ray index. The stand-in
 * while the daemon and the C client lack the option (pt.c's
 * request_leaf_order). */
void pt_leaf_order_index(rt_tree_t *t);

/* Sorts the stream indices idx[0 .. n) by the Morton code of their
 * rays' origins (21 bits an axis within [lo, hi]), in runs of 256. */
void pt_sort_by_origin(const pt_stream_t *s, uint32_t *idx, size_t n,
                       const float lo[3], const float hi[3]);

/* order[0 .. n) = a Fisher-Yates shuffle of 0 .. n-1, from seed. */
void pt_shuffle(uint32_t *order, size_t n, uint64_t seed);

#endif
