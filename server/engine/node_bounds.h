/* node_bounds.c: stage 6 of the device path, only when node bounds are
 * asked for. */
#ifndef RT_NODE_BOUNDS_H
#define RT_NODE_BOUNDS_H

#include "server/engine/state.h"

/* Fills out (n_nodes boxes). */
rt_code_t rt_stage_node_bounds(rt_engine_t *e, const rt_build_t *b, float *out,
                               rt_error_t *err);

#endif
