/* sort.c: the device sorts of (key, ray index) pairs in the resident keys
 * and vals: the segmented radix sort by blocks, the in-cache local sort
 * of short segments, and the first, global sort of a build. */
#ifndef RT_SORT_H
#define RT_SORT_H

#include "server/engine/launch.h"
#include "server/engine/state.h"

/* The fewest levels below a node of `count` rays that could bring every
 * part of it to leaf size, were its rays spread evenly over the 2^dbits
 * children a level (at most `most`). */
unsigned rt_levels_needed(uint64_t count, uint32_t leaf_size, unsigned most,
                          unsigned dbits);
/* Reserves the keys, vals and their ping-pong partners for n pairs. */
rt_code_t rt_reserve_pairs(rt_engine_t *e, size_t n, rt_error_t *err);
/* Sorts each segment [begin[s], begin[s] + count[s]) of the device's
 * (keys, vals) stably by key bits [lo_bit, hi_bit); `whole`: the segments
 * cover the array, so the ping-pong buffers may swap. Takes scratch. */
rt_code_t rt_sort_segments(rt_engine_t *e, const uint32_t *begin,
                           const uint32_t *count, uint32_t n_segs,
                           unsigned lo_bit, unsigned hi_bit, int whole,
                           rt_error_t *err);
/* Sets *vary to the key bits that differ between two pairs of one segment,
 * for any of the segments (0: every segment holds one key). Takes scratch. */
rt_code_t rt_varying_bits(rt_engine_t *e, const uint32_t *begin,
                          const uint32_t *count, uint32_t n_segs,
                          uint64_t *vary, rt_error_t *err);
/* Sorts segments of at most e->local_max pairs into full (key, index)
 * order, first by key bits [lo, hi) (kernels/sort.cl, rt_sort_local). */
rt_code_t rt_sort_local(rt_engine_t *e, const uint32_t *begin,
                        const uint32_t *count, uint32_t n_segs, unsigned lo,
                        unsigned hi, rt_error_t *err);
/* What the local sorts need: the segments on the device, and on a CPU
 * one scratch region a work-item as long as the longest segment (reused,
 * so it stays in cache; elsewhere segments use their own offsets). Sets
 * *items, *chunk and *stride (0: no per-item regions). */
rt_code_t rt_local_setup(rt_engine_t *e, const uint32_t *begin,
                         const uint32_t *count, uint32_t n_segs,
                         uint32_t *items, cl_uint *chunk, cl_uint *stride,
                         rt_error_t *err);
/* Binds the arguments every local sort starts with. */
rt_args_t rt_local_args(rt_engine_t *e, rt_kernel_id_t k, uint32_t n_segs,
                        cl_uint chunk);

/* How deep the first sort goes (b->first_levels, from b->totals and
 * b->dbits), and whether the keys stage counts its digits (b->hist_bits):
 * may_count (the keys are still to launch), e->hist_in_keys, a first sort
 * to do, and a digit of at most e->dev.counted_bits bits (a CPU device).
 * Before rt_stage_first_sort. */
void rt_plan_first_sort(rt_engine_t *e, rt_build_t *b, int may_count);
/* The first, global sort: by face and the levels every root needs. */
rt_code_t rt_stage_first_sort(rt_engine_t *e, rt_build_t *b, rt_error_t *err);

#endif
