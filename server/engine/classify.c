/* Stages 1-3 of the device path (docs/ALGORITHM.md, "The device path"):
 * classify the rays, reduce the root bounds and counts, and make the exact
 * keys (kernels/classify.cl, bounds.cl, keys.cl). */
#include "server/engine/classify.h"
#include "server/engine/contract.h"
#include "server/engine/launch.h"
#include "server/engine/sort.h"
#include "server/engine/state.h"

/* Every buffer classify writes, sized for this batch. Point records only
 * when node bounds will read them. */
static rt_code_t reserve_classify(rt_engine_t *e, const rt_build_t *b,
                                  int want_records, rt_error_t *err) {
  rt_device_t *d = &e->dev;
  size_t stride = b->stride, items = b->items;
  rt_code_t rc;
  if ((rc = rt_device_reserve(d, RT_BUF_pts, sizeof(float) * RT_DIMS * stride,
                              err)) ||
      (rc = rt_device_reserve(d, RT_BUF_face, b->n, err)) ||
      (rc =
           rt_device_reserve(d, RT_BUF_partial,
                             sizeof(float) * RT_PARTIAL_FLOATS * items, err)) ||
      (rc = rt_device_reserve(d, RT_BUF_counters,
                              sizeof(uint32_t) * RT_COUNTERS * items, err)) ||
      (rc = rt_device_reserve(d, RT_BUF_bounds,
                              sizeof(float) * RT_BOUNDS_FLOATS, err)) ||
      (rc = rt_device_reserve(d, RT_BUF_totals, sizeof(uint32_t) * RT_COUNTERS,
                              err)) ||
      (rc = rt_device_reserve(d, RT_BUF_offsets,
                              sizeof(uint32_t) * RT_GROUPS * items, err)) ||
      (rc = rt_upload(e, RT_BUF_done, &(uint32_t){0}, sizeof(uint32_t), err)) ||
      (rc = rt_device_reserve(d, RT_BUF_records,
                              want_records ? 8 * sizeof(float) * stride : 32,
                              err)))
    return rc;
  return rt_reserve_pairs(e, b->n, err);
}

/* Rays in; 5D points, faces and per-item partials out, and from the last
 * work-item to finish the root bounds, totals and the keys' offsets. */
rt_code_t rt_stage_classify(rt_engine_t *e, rt_build_t *b, rt_error_t *err) {
  rt_code_t rc;
  int want_records = (b->opt->want & RT_WANT_NODE_BOUNDS) != 0;
  if ((rc = rt_stage_input(e, RT_BUF_origins, b->batch->origins, b->n, err)) ||
      (rc = rt_stage_input(e, RT_BUF_directions, b->batch->directions, b->n,
                           err)) ||
      (rc = reserve_classify(e, b, want_records, err)))
    return rc;
  rt_args_t a = rt_args(e, RT_K_rt_classify);
  rt_arg_buf(&a, RT_BUF_origins);
  rt_arg_buf(&a, RT_BUF_directions);
  rt_arg_u32(&a, b->n);
  rt_arg_u32(&a, b->chunk);
  rt_arg_buf(&a, RT_BUF_pts);
  rt_arg_u32(&a, b->stride);
  rt_arg_buf(&a, RT_BUF_face);
  rt_arg_buf(&a, RT_BUF_partial);
  rt_arg_buf(&a, RT_BUF_counters);
  rt_arg_buf(&a, RT_BUF_records);
  rt_arg_u32(&a, want_records);
  rt_arg_u32(&a, b->opt->uv_bounds == RT_UV_FULL);
  rt_arg_buf(&a, RT_BUF_bounds);
  rt_arg_buf(&a, RT_BUF_totals);
  rt_arg_buf(&a, RT_BUF_offsets);
  rt_arg_buf(&a, RT_BUF_done);
  rt_arg_u32(&a, !e->reduce_apart);
  if ((rc = rt_args_done(&a, err)) ||
      (rc = rt_launch(e, RT_K_rt_classify, b->items, err)))
    return rc;
  if (!e->reduce_apart)
    return RT_EOK;
  /* Stage 2 as a launch of its own where classify's work-items cannot
   * reduce (kernels/classify.cl). */
  rt_args_t r = rt_args(e, RT_K_rt_reduce_bounds);
  rt_arg_buf(&r, RT_BUF_partial);
  rt_arg_buf(&r, RT_BUF_counters);
  rt_arg_u32(&r, b->items);
  rt_arg_u32(&r, b->opt->uv_bounds == RT_UV_FULL);
  rt_arg_buf(&r, RT_BUF_bounds);
  rt_arg_buf(&r, RT_BUF_totals);
  rt_arg_buf(&r, RT_BUF_offsets);
  if ((rc = rt_args_done(&r, err)))
    return rc;
  return rt_launch(e, RT_K_rt_reduce_bounds, 1, err);
}

_Static_assert(sizeof(((rt_tree_t *)0)->root_bounds) ==
                   sizeof(float) * RT_BOUNDS_FLOATS,
               "root bounds are laid out as layout.h says");

static void varying_dims(rt_build_t *b,
                         const float bounds[RT_ROOTS][2][RT_DIMS]);

rt_code_t rt_stage_root_bounds(rt_engine_t *e, rt_build_t *b,
                               float bounds[RT_ROOTS][2][RT_DIMS],
                               rt_error_t *err) {
  rt_code_t rc;
  /* The download waits for classify (or rt_reduce_bounds) and the keys. */
  if ((rc = rt_download(e, RT_BUF_bounds, 0, bounds,
                        sizeof(float) * RT_BOUNDS_FLOATS, err)) ||
      (rc =
           rt_download(e, RT_BUF_totals, 0, b->totals, sizeof(b->totals), err)))
    return rc;
  const uint32_t *t = b->totals;
  if (t[RT_CNT_INVALID] > 0 && b->opt->invalid == RT_INVALID_REJECT)
    return rt_invalid_error(err, t[RT_CNT_INVALID], t[RT_CNT_FIRST_INVALID],
                            (rt_ray_status_t)t[RT_CNT_WHY]);
  varying_dims(b, bounds);
  return RT_EOK;
}

/* A dimension with lo == hi in every root is 0 in every key; the key
 * leaves it out. One dimension always stays, so a level has a digit.
 * rt_keys finds the same dimensions on the device (kernels/keys.cl). */
static void varying_dims(rt_build_t *b,
                         const float bounds[RT_ROOTS][2][RT_DIMS]) {
  b->dims = 0;
  for (int f = 0; f < RT_ROOTS; f++)
    for (int k = 0; k < RT_DIMS; k++)
      if (b->totals[f] > 0 && bounds[f][1][k] > bounds[f][0][k])
        b->dims |= 1u << k;
  if (b->dims == 0)
    b->dims = 1;
  b->dbits = 0;
  for (int k = 0; k < RT_DIMS; k++)
    b->dbits += (b->dims >> k) & 1;
  /* Key digit bit dbits - 1 - r is the r-th varying dimension k, whose
   * bit in the contract's digit is 4 - k. */
  for (uint32_t d = 0; d < (1u << b->dbits); d++) {
    unsigned full = 0, r = 0;
    for (int k = 0; k < RT_DIMS; k++)
      if ((b->dims >> k) & 1)
        full |= ((d >> (b->dbits - 1 - r++)) & 1) << (RT_DIMS - 1 - k);
    b->full_digit[d] = (uint8_t)full;
  }
}

/* Exact keys, from the root bounds still on the device, with their ray
 * indices in vals: grouped by face, then the invalid rays; or with
 * b->hist_bits in index order, with the first sort's histogram. The
 * kernel reads the bounds and totals where stage 2 left them, so it may
 * follow classify with no wait (pipeline.c: batches up to
 * RT_OVERLAP_MAX). */
rt_code_t rt_stage_keys(rt_engine_t *e, rt_build_t *b, rt_error_t *err) {
  rt_code_t rc = rt_device_reserve(
      &e->dev, RT_BUF_hist,
      sizeof(uint32_t) * ((size_t)b->items << b->hist_bits), err);
  if (rc != RT_EOK)
    return rc;
  rt_args_t a = rt_args(e, RT_K_rt_keys);
  rt_arg_buf(&a, RT_BUF_pts);
  rt_arg_u32(&a, b->stride);
  rt_arg_buf(&a, RT_BUF_face);
  rt_arg_u32(&a, b->n);
  rt_arg_u32(&a, b->chunk);
  rt_arg_buf(&a, RT_BUF_bounds);
  rt_arg_buf(&a, RT_BUF_totals);
  rt_arg_u32(&a, b->depth);
  rt_arg_buf(&a, RT_BUF_offsets);
  rt_arg_buf(&a, RT_BUF_keys);
  rt_arg_buf(&a, RT_BUF_vals);
  rt_arg_u32(&a, b->hist_shift);
  rt_arg_u32(&a, b->hist_bits);
  rt_arg_buf(&a, RT_BUF_hist);
  if ((rc = rt_args_done(&a, err)))
    return rc;
  return rt_launch(e, RT_K_rt_keys, b->items, err);
}
