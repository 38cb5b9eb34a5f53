/* classify.c: stages 1 to 3 of the device path. The keys read the root
 * bounds on the device, so they may follow classify with no wait
 * (pipeline.c), and rt_stage_root_bounds brings the bounds back after
 * both. */
#ifndef RT_CLASSIFY_H
#define RT_CLASSIFY_H

#include "server/engine/state.h"

/* Launches classify and the reduction of root bounds and totals. */
rt_code_t rt_stage_classify(rt_engine_t *e, rt_build_t *b, rt_error_t *err);
/* Launches the exact keys. */
rt_code_t rt_stage_keys(rt_engine_t *e, rt_build_t *b, rt_error_t *err);
/* Waits for both, and reads the root bounds into `bounds` and the totals
 * into b->totals; RT_EINVALID_RAY when the batch holds invalid rays and
 * opt rejects them; else which dimensions vary (b->dims, b->dbits,
 * b->full_digit). */
rt_code_t rt_stage_root_bounds(rt_engine_t *e, rt_build_t *b,
                               float bounds[RT_ROOTS][2][RT_DIMS],
                               rt_error_t *err);

#endif
