/* tree.c: stage 5 of the device path, the tree below the roots level by
 * level, and the host's node arrays it grows. (Not the public
 * include/raytree/tree.h, the tree a build returns.) */
#ifndef RT_TREE_STAGE_H
#define RT_TREE_STAGE_H

#include "server/engine/state.h"

/* Makes room for `more` nodes past l->n. */
rt_code_t rt_nodes_reserve(nodes_t *l, uint32_t more, rt_error_t *err);
rt_code_t rt_nodes_push(nodes_t *l, uint32_t first, uint32_t count,
                        uint8_t level, uint64_t cell, uint8_t sorted_to,
                        rt_error_t *err);
void rt_nodes_free(nodes_t *l);
/* The roots and every level below them; sorting time into b->refine_s. */
rt_code_t rt_stage_tree(rt_engine_t *e, rt_build_t *b, rt_error_t *err);

#endif
