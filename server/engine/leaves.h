/* leaves.c: the last sort of the device path, the order of the rays
 * inside each leaf. */
#ifndef RT_LEAVES_H
#define RT_LEAVES_H

#include "server/engine/state.h"

rt_code_t rt_stage_sort_leaves(rt_engine_t *e, rt_build_t *b, rt_error_t *err);

#endif
