/* The device sorts (kernels/sort.cl; docs/ALGORITHM.md, section 3): a
 * stable, segmented LSD radix sort by blocks over the whole device, and a
 * local sort that takes short segments whole, one work-item each, in
 * cache. Pairs are (key, ray index) in the resident keys and vals. */
#include <stdlib.h>
#include <string.h>

#include "server/engine/launch.h"
#include "server/engine/sort.h"
#include "server/engine/state.h"
#include "server/engine/tuning.h"

unsigned rt_levels_needed(uint64_t count, uint32_t leaf_size, unsigned most,
                          unsigned dbits) {
  unsigned l = 0;
  uint64_t cap = leaf_size;
  while (count > cap && l < most) {
    l++;
    cap = cap > UINT64_MAX >> dbits ? UINT64_MAX : cap << dbits;
  }
  return l;
}

rt_code_t rt_reserve_pairs(rt_engine_t *e, size_t n, rt_error_t *err) {
  rt_code_t rc;
  if ((rc = rt_device_reserve(&e->dev, RT_BUF_keys, 8 * n, err)) ||
      (rc = rt_device_reserve(&e->dev, RT_BUF_keys_alt, 8 * n, err)) ||
      (rc = rt_device_reserve(&e->dev, RT_BUF_vals, 4 * n, err)) ||
      (rc = rt_device_reserve(&e->dev, RT_BUF_vals_alt, 4 * n, err)))
    return rc;
  return RT_EOK;
}

/* Cuts the segments into blocks, one work-item each, none straddling two
 * segments, and uploads the block and segment descriptors. Sets
 * *n_blocks. */
static rt_code_t upload_blocks(rt_engine_t *e, const uint32_t *begin,
                               const uint32_t *count, uint32_t n_segs,
                               uint32_t *n_blocks, rt_error_t *err) {
  uint64_t total = 0;
  for (uint32_t s = 0; s < n_segs; s++)
    total += count[s];
  /* A block per work-item: big enough to amortize a histogram, small
   * enough to keep every compute unit busy. */
  uint64_t bs = e->dev.is_gpu ? 1024 : total / (8 * e->dev.compute_units) + 1;
  if (bs < 4096)
    bs = 4096;
  uint32_t nb = 0;
  for (uint32_t s = 0; s < n_segs; s++)
    nb += (uint32_t)((count[s] + bs - 1) / bs);
  uint32_t *sc = rt_scratch(e, 2 * (size_t)nb + 2 * (size_t)n_segs, err);
  if (sc == NULL)
    return RT_EOUT_OF_MEMORY;
  uint32_t *bb = sc, *be = sc + nb, *sbf = be + nb, *sbc = sbf + n_segs;
  uint32_t j = 0;
  for (uint32_t s = 0; s < n_segs; s++) {
    sbf[s] = j;
    for (uint64_t off = 0; off < count[s]; off += bs, j++) {
      bb[j] = begin[s] + (uint32_t)off;
      be[j] = begin[s] + (uint32_t)(off + bs < count[s] ? off + bs : count[s]);
    }
    sbc[s] = j - sbf[s];
  }
  *n_blocks = nb;
  rt_code_t rc;
  if ((rc = rt_upload(e, RT_BUF_block_begin, bb, 4 * (size_t)nb, err)) ||
      (rc = rt_upload(e, RT_BUF_block_end, be, 4 * (size_t)nb, err)) ||
      (rc = rt_upload(e, RT_BUF_seg_begin, begin, 4 * (size_t)n_segs, err)) ||
      (rc = rt_upload(e, RT_BUF_seg_block_first, sbf, 4 * (size_t)n_segs,
                      err)) ||
      (rc = rt_upload(e, RT_BUF_seg_block_count, sbc, 4 * (size_t)n_segs, err)))
    return rc;
  return RT_EOK;
}

/* Whether a pass over `pairs` pairs writes whole lines past the caches
 * (kernels/sort.cl, RT_STREAM_STORES): only where the device can and the
 * pairs would not stay in cache for the next pass or stage anyway. */
static cl_uint stream_pass(rt_engine_t *e, uint64_t pairs) {
  int stream = e->dev.stream_stores && pairs >= e->stream_min_pairs;
  e->passes_streamed += stream;
  return (cl_uint)stream;
}

/* The scan of the blocks' histograms (RT_BUF_hist) into offsets, and the
 * scatter of the blocks by the `bits` key bits at `shift` from (keys,
 * vals) of side `from` into the other side (0: keys and vals, 1: their
 * ping-pong partners); with index_vals the values written are the pairs'
 * positions, and the side's vals are not read; with stream, by whole
 * lines (stream_pass). */
static rt_code_t scan_scatter(rt_engine_t *e, uint32_t n_blocks,
                              uint32_t n_segs, cl_uint shift, cl_uint bits,
                              int from, int index_vals, cl_uint stream,
                              rt_error_t *err) {
  const rt_buffer_id_t keys[2] = {RT_BUF_keys, RT_BUF_keys_alt};
  const rt_buffer_id_t vals[2] = {RT_BUF_vals, RT_BUF_vals_alt};
  rt_code_t rc;
  rt_args_t s = rt_args(e, RT_K_rt_sort_scan);
  rt_arg_buf(&s, RT_BUF_hist);
  rt_arg_buf(&s, RT_BUF_seg_begin);
  rt_arg_buf(&s, RT_BUF_seg_block_first);
  rt_arg_buf(&s, RT_BUF_seg_block_count);
  rt_arg_u32(&s, n_segs);
  rt_arg_u32(&s, bits);
  rt_args_t x = rt_args(e, RT_K_rt_sort_scatter);
  rt_arg_buf(&x, keys[from]);
  rt_arg_buf(&x, vals[from]);
  rt_arg_buf(&x, keys[!from]);
  rt_arg_buf(&x, vals[!from]);
  rt_arg_buf(&x, RT_BUF_block_begin);
  rt_arg_buf(&x, RT_BUF_block_end);
  rt_arg_u32(&x, n_blocks);
  rt_arg_u32(&x, shift);
  rt_arg_u32(&x, bits);
  rt_arg_buf(&x, RT_BUF_hist);
  rt_arg_u32(&x, (cl_uint)index_vals);
  rt_arg_u32(&x, stream);
  if ((rc = rt_args_done(&s, err)) || (rc = rt_args_done(&x, err)) ||
      (rc = rt_launch(e, RT_K_rt_sort_scan, n_segs, err)))
    return rc;
  return rt_launch(e, RT_K_rt_sort_scatter, n_blocks, err);
}

/* One radix pass by the `bits` key bits at `shift`: histogram, scan, and a
 * scatter of the blocks from (keys, vals) of side `from` into the other
 * side (0: keys and vals, 1: their ping-pong partners). */
static rt_code_t sort_pass(rt_engine_t *e, uint32_t n_blocks, uint32_t n_segs,
                           cl_uint shift, cl_uint bits, int from,
                           cl_uint stream, rt_error_t *err) {
  const rt_buffer_id_t keys[2] = {RT_BUF_keys, RT_BUF_keys_alt};
  rt_code_t rc;
  rt_args_t h = rt_args(e, RT_K_rt_sort_histogram);
  rt_arg_buf(&h, keys[from]);
  rt_arg_buf(&h, RT_BUF_block_begin);
  rt_arg_buf(&h, RT_BUF_block_end);
  rt_arg_u32(&h, n_blocks);
  rt_arg_u32(&h, shift);
  rt_arg_u32(&h, bits);
  rt_arg_buf(&h, RT_BUF_hist);
  if ((rc = rt_args_done(&h, err)) ||
      (rc = rt_launch(e, RT_K_rt_sort_histogram, n_blocks, err)))
    return rc;
  return scan_scatter(e, n_blocks, n_segs, shift, bits, from, 0, stream, err);
}

/* Copies the blocks' pairs from the ping-pong partners back into keys and
 * vals. */
static rt_code_t copy_back(rt_engine_t *e, uint32_t n_blocks, rt_error_t *err) {
  rt_code_t rc;
  rt_args_t c = rt_args(e, RT_K_rt_sort_copy);
  rt_arg_buf(&c, RT_BUF_keys_alt);
  rt_arg_buf(&c, RT_BUF_vals_alt);
  rt_arg_buf(&c, RT_BUF_keys);
  rt_arg_buf(&c, RT_BUF_vals);
  rt_arg_buf(&c, RT_BUF_block_begin);
  rt_arg_buf(&c, RT_BUF_block_end);
  rt_arg_u32(&c, n_blocks);
  if ((rc = rt_args_done(&c, err)))
    return rc;
  return rt_launch(e, RT_K_rt_sort_copy, n_blocks, err);
}

/* The passes go back and forth between the pairs and their partners; at
 * the end, the result is swapped in (whole) or, after an odd number of
 * passes, its blocks copied back. Every pass scatters exactly the
 * segments' pairs, so the side a pass reads holds them all. */
rt_code_t rt_sort_segments(rt_engine_t *e, const uint32_t *begin,
                           const uint32_t *count, uint32_t n_segs,
                           unsigned lo_bit, unsigned hi_bit, int whole,
                           rt_error_t *err) {
  if (hi_bit <= lo_bit || n_segs == 0)
    return RT_EOK;
  uint32_t n_blocks;
  rt_code_t rc = upload_blocks(e, begin, count, n_segs, &n_blocks, err);
  if (rc != RT_EOK)
    return rc;
  unsigned bits_total = hi_bit - lo_bit;
  unsigned passes = (bits_total + RT_SORT_PASS_BITS - 1) / RT_SORT_PASS_BITS;
  unsigned per_pass = (bits_total + passes - 1) / passes;
  rc = rt_device_reserve(&e->dev, RT_BUF_hist,
                         sizeof(uint32_t) * (size_t)n_blocks << per_pass, err);
  uint64_t pairs = 0;
  for (uint32_t i = 0; i < n_segs; i++)
    pairs += count[i];
  int side = 0;
  for (unsigned shift = lo_bit; rc == RT_EOK && shift < hi_bit;
       shift += per_pass, side = !side) {
    unsigned bits = hi_bit - shift < per_pass ? hi_bit - shift : per_pass;
    rc = sort_pass(e, n_blocks, n_segs, shift, bits, side,
                   stream_pass(e, pairs), err);
  }
  if (rc != RT_EOK || side == 0)
    return rc;
  if (!whole)
    return copy_back(e, n_blocks, err);
  rt_swap_buffers(e, RT_BUF_keys, RT_BUF_keys_alt);
  rt_swap_buffers(e, RT_BUF_vals, RT_BUF_vals_alt);
  return RT_EOK;
}

rt_code_t rt_varying_bits(rt_engine_t *e, const uint32_t *begin,
                          const uint32_t *count, uint32_t n_segs,
                          uint64_t *vary, rt_error_t *err) {
  uint32_t nb;
  rt_code_t rc = upload_blocks(e, begin, count, n_segs, &nb, err);
  if (rc != RT_EOK)
    return rc;
  /* upload_blocks left the blocks of each segment in scratch. */
  const uint32_t *sbf = e->scratch + 2 * (size_t)nb, *sbc = sbf + n_segs;
  uint64_t *spread = malloc(16 * (size_t)nb);
  if (spread == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory");
  rt_args_t a = rt_args(e, RT_K_rt_key_spread);
  if ((rc = rt_device_reserve(&e->dev, RT_BUF_spread, 16 * (size_t)nb, err)) ==
      RT_EOK) {
    rt_arg_buf(&a, RT_BUF_keys);
    rt_arg_buf(&a, RT_BUF_block_begin);
    rt_arg_buf(&a, RT_BUF_block_end);
    rt_arg_u32(&a, nb);
    rt_arg_buf(&a, RT_BUF_spread);
  }
  if (rc == RT_EOK && (rc = rt_args_done(&a, err)) == RT_EOK &&
      (rc = rt_launch(e, RT_K_rt_key_spread, nb, err)) == RT_EOK)
    rc = rt_download(e, RT_BUF_spread, 0, spread, 16 * (size_t)nb, err);
  *vary = 0;
  for (uint32_t s = 0; rc == RT_EOK && s < n_segs; s++) {
    uint64_t any = 0, all = ~0ULL;
    for (uint32_t j = sbf[s]; j < sbf[s] + sbc[s]; j++)
      any |= spread[2 * j], all &= spread[2 * j + 1];
    *vary |= any ^ all;
  }
  free(spread);
  return rc;
}

rt_code_t rt_local_setup(rt_engine_t *e, const uint32_t *begin,
                         const uint32_t *count, uint32_t n_segs,
                         uint32_t *items, cl_uint *chunk, cl_uint *stride,
                         rt_error_t *err) {
  rt_code_t rc;
  *stride = 0;
  for (uint32_t i = 0; i < n_segs && !e->dev.is_gpu; i++)
    if (count[i] > *stride)
      *stride = count[i];
  /* A segment past RT_LOCAL_REGION pairs does not stay in cache anyway:
   * then every segment uses its own offsets, and the scratch stays n. */
  if (*stride > RT_LOCAL_REGION)
    *stride = 0;
  *items = rt_task_items(e, n_segs, chunk);
  size_t pairs = (size_t)*items * *stride;
  if (*stride &&
      ((rc = rt_device_reserve(&e->dev, RT_BUF_keys_alt, 8 * pairs, err)) ||
       (rc = rt_device_reserve(&e->dev, RT_BUF_vals_alt, 4 * pairs, err))))
    return rc;
  if ((rc = rt_upload(e, RT_BUF_seg_begin, begin, 4 * (size_t)n_segs, err)) ||
      (rc = rt_upload(e, RT_BUF_seg_count, count, 4 * (size_t)n_segs, err)))
    return rc;
  return RT_EOK;
}

rt_args_t rt_local_args(rt_engine_t *e, rt_kernel_id_t k, uint32_t n_segs,
                        cl_uint chunk) {
  rt_args_t a = rt_args(e, k);
  rt_arg_buf(&a, RT_BUF_keys);
  rt_arg_buf(&a, RT_BUF_vals);
  rt_arg_buf(&a, RT_BUF_keys_alt);
  rt_arg_buf(&a, RT_BUF_vals_alt);
  rt_arg_buf(&a, RT_BUF_seg_begin);
  rt_arg_buf(&a, RT_BUF_seg_count);
  rt_arg_u32(&a, n_segs);
  rt_arg_u32(&a, chunk);
  return a;
}

rt_code_t rt_sort_local(rt_engine_t *e, const uint32_t *begin,
                        const uint32_t *count, uint32_t n_segs, unsigned lo,
                        unsigned hi, rt_error_t *err) {
  uint32_t items;
  cl_uint chunk, stride;
  rt_code_t rc =
      rt_local_setup(e, begin, count, n_segs, &items, &chunk, &stride, err);
  if (rc != RT_EOK)
    return rc;
  rt_args_t a = rt_local_args(e, RT_K_rt_sort_local, n_segs, chunk);
  rt_arg_u32(&a, lo);
  rt_arg_u32(&a, hi);
  rt_arg_u32(&a, stride);
  if ((rc = rt_args_done(&a, err)))
    return rc;
  return rt_launch(e, RT_K_rt_sort_local, items, err);
}

/* Each face by the levels every root needs at least, but only as deep as
 * it takes to cut an even batch into segments that the local sort takes
 * in cache. */
void rt_plan_first_sort(rt_engine_t *e, rt_build_t *b, int may_count) {
  unsigned l0 = 0;
  for (int f = 0; f < RT_ROOTS; f++) {
    unsigned l =
        rt_levels_needed(b->totals[f], b->opt->leaf_size, b->depth, b->dbits);
    unsigned local =
        rt_levels_needed(b->totals[f], RT_LOCAL_TARGET, b->depth, b->dbits);
    if (l > local)
      l = local;
    if (l > l0)
      l0 = l;
  }
  b->first_levels = l0;
  /* The face's 3 bits sit right above the levels (an invalid ray's key is
   * all ones: it sorts last), so one digit takes both. */
  unsigned bits = 3 + b->dbits * l0;
  b->hist_bits = 0;
  if (may_count && e->hist_in_keys && l0 > 0 && bits <= e->dev.counted_bits) {
    b->hist_bits = bits;
    b->hist_shift = b->dbits * (b->depth - l0);
  }
}

/* The first sort from the keys stage's histogram (b->hist_bits): one pass
 * over the whole array by face and levels, the keys' work-items as its
 * blocks, the ray indices made by the scatter. */
static rt_code_t first_sort_counted(rt_engine_t *e, rt_build_t *b,
                                    rt_error_t *err) {
  uint32_t nb = b->items;
  uint32_t *sc = rt_scratch(e, 2 * (size_t)nb + 3, err);
  if (sc == NULL)
    return RT_EOUT_OF_MEMORY;
  uint32_t *bb = sc, *be = sc + nb, *seg = be + nb;
  for (uint32_t w = 0; w < nb; w++) {
    uint64_t lo = (uint64_t)w * b->chunk, hi = lo + b->chunk;
    bb[w] = (uint32_t)(lo < b->n ? lo : b->n);
    be[w] = (uint32_t)(hi < b->n ? hi : b->n);
  }
  seg[0] = 0, seg[1] = 0, seg[2] = nb; /* begin, first block, blocks */
  rt_code_t rc;
  if ((rc = rt_upload(e, RT_BUF_block_begin, bb, 4 * (size_t)nb, err)) ||
      (rc = rt_upload(e, RT_BUF_block_end, be, 4 * (size_t)nb, err)) ||
      (rc = rt_upload(e, RT_BUF_seg_begin, &seg[0], 4, err)) ||
      (rc = rt_upload(e, RT_BUF_seg_block_first, &seg[1], 4, err)) ||
      (rc = rt_upload(e, RT_BUF_seg_block_count, &seg[2], 4, err)))
    return rc;
  if ((rc = scan_scatter(e, nb, 1, b->hist_shift, b->hist_bits, 0, 1,
                         stream_pass(e, b->n), err)))
    return rc;
  rt_swap_buffers(e, RT_BUF_keys, RT_BUF_keys_alt);
  rt_swap_buffers(e, RT_BUF_vals, RT_BUF_vals_alt);
  if ((rc = rt_finish(e, err)))
    return rc;
  /* The first block's offsets are where each digit begins: the tree stage
   * splits the levels this sort covers from them, with no launch a level
   * (tree.c). A CPU device's buffers are host memory: no copy is queued. */
  const size_t digits = (size_t)1 << b->hist_bits;
  void *copy;
  const uint32_t *starts = rt_view(e, RT_BUF_hist, 4 * digits, &copy, err);
  if (starts == NULL)
    return err->code;
  memcpy(e->first_starts, starts, 4 * digits);
  e->first_starts[digits] = b->n;
  free(copy);
  b->starts_bits = b->hist_bits;
  return RT_EOK;
}

/* The keys stage wrote the pairs grouped by face (or counted the digits,
 * first_sort_counted), so no pass sorts by face, and none is needed when
 * no level is. */
rt_code_t rt_stage_first_sort(rt_engine_t *e, rt_build_t *b, rt_error_t *err) {
  if (b->hist_bits > 0)
    return first_sort_counted(e, b, err);
  unsigned l0 = b->first_levels;
  if (l0 == 0)
    return RT_EOK;
  /* The groups as segments, the invalid rays' too (their keys are all the
   * same), so that they cover the array and the buffers may swap. */
  uint32_t begin[RT_GROUPS], count[RT_GROUPS], n_segs = 0, at = 0;
  for (int g = 0; g < RT_GROUPS; g++) {
    uint32_t c = b->totals[g < RT_ROOTS ? g : RT_CNT_INVALID];
    if (c > 0) {
      begin[n_segs] = at;
      count[n_segs++] = c;
    }
    at += c;
  }
  rt_code_t rc =
      rt_sort_segments(e, begin, count, n_segs, b->dbits * (b->depth - l0),
                       b->dbits * b->depth, 1, err);
  return rc != RT_EOK ? rc : rt_finish(e, err);
}

rt_code_t rt_engine_sort_pairs(rt_engine_t *e, uint64_t *keys, uint32_t *vals,
                               size_t n, unsigned lo_bit, unsigned hi_bit,
                               rt_error_t *err) {
  rt_code_t rc;
  if (n > RT_ENGINE_MAX_RAYS || hi_bit > 64 || lo_bit > hi_bit)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "sort_pairs needs n < 2^31 and 0 <= lo_bit <= hi_bit "
                        "<= 64");
  uint32_t begin = 0, count = (uint32_t)n;
  if ((rc = rt_reserve_pairs(e, n, err)) ||
      (rc = rt_upload(e, RT_BUF_keys, keys, 8 * n, err)) ||
      (rc = rt_upload(e, RT_BUF_vals, vals, 4 * n, err)) ||
      (rc = rt_sort_segments(e, &begin, &count, 1, lo_bit, hi_bit, 1, err)) ||
      (rc = rt_download(e, RT_BUF_keys, 0, keys, 8 * n, err)) ||
      (rc = rt_download(e, RT_BUF_vals, 0, vals, 4 * n, err)))
    return rc;
  return RT_EOK;
}
