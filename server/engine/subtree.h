/* subtree.c: the in-cache sort that also emits the subtree below each
 * segment, and the subtree records it fills. */
#ifndef RT_SUBTREE_H
#define RT_SUBTREE_H

#include "server/engine/state.h"

void rt_subtrees_free(subtrees_t *s);
/* Makes room for `more` records past s->n, and touches it. */
rt_code_t rt_subtrees_reserve(subtrees_t *s, size_t more, rt_error_t *err);
/* Sorts the n_segs segments (split nodes at `level`, each of at most
 * e->local_max pairs) in cache, and emits the subtree below each
 * (kernels/subtree.cl) into b->sub; sets rec[s] to the record of segment
 * s, or RT_REC_DEVICE where its region ran out. Under leaf_order = key the
 * segments end in full key order, with key bits [lo, hi) taken first;
 * under index, sorted as their subtrees split; under either, with
 * `sorted`, they are in full key order already and only walked. */
rt_code_t rt_sort_subtree(rt_engine_t *e, rt_build_t *b, const uint32_t *begin,
                          const uint32_t *count, uint32_t n_segs,
                          unsigned level, unsigned lo, unsigned hi, int sorted,
                          uint32_t *rec, rt_error_t *err);

#endif
