/* The load harness's check of an answer (SPEC section 11), apart so the
 * tests can show it catches wrong trees. */
#ifndef RT_CHECK_H
#define RT_CHECK_H

#include <stddef.h>

#include "raytree/tree.h"

/* 0 when t answers a build of n valid rays with a valid permutation and a
 * leaf list that tiles it in order; else 1 with the reason in msg. */
int rt_check_answer(const rt_tree_t *t, size_t n, char *msg, size_t len);

/* Under leaf_order=index (SPEC section 5) the rays of every leaf are in
 * ascending index order. Call after rt_check_answer passed. Returns 0, or
 * 1 with the first violation in msg. */
int rt_check_index_order(const rt_tree_t *t, char *msg, size_t len);

#endif
