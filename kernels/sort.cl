/* Stage 4: a stable, segmented LSD radix sort of (key, index) pairs.
 *
 * The pairs to sort lie in segments (disjoint ranges, sorted independently);
 * each segment is cut into blocks, one work-item a block, and no block
 * straddles two segments. One pass sorts by the `bits` bits of the key at
 * `shift`: rt_sort_histogram counts digits per block, rt_sort_scan turns the
 * counts of each segment into scatter offsets (digit-major, then block
 * order: that is what keeps the sort stable), rt_sort_scatter moves each
 * block's pairs in order. rt_sort_copy copies sorted segments back when only
 * part of the array was sorted; rt_sort_small sorts short segments by
 * (key, index) with an insertion sort in one work-item. */

kernel void rt_sort_histogram(global const ulong *restrict keys,
                              global const uint *restrict block_begin,
                              global const uint *restrict block_end,
                              uint n_blocks, uint shift, uint bits,
                              global uint *restrict hist) {
  uint b = get_global_id(0);
  if (b >= n_blocks)
    return;
  uint cnt[1 << RT_MAX_RADIX_BITS];
  const uint radix = 1u << bits, mask = radix - 1;
  for (uint d = 0; d < radix; d++)
    cnt[d] = 0;
  for (uint i = block_begin[b], e = block_end[b]; i < e; i++)
    cnt[(uint)(keys[i] >> shift) & mask]++;
  global uint *h = hist + (size_t)b * radix;
  for (uint d = 0; d < radix; d++)
    h[d] = cnt[d];
}

kernel void rt_sort_scan(global uint *restrict hist,
                         global const uint *restrict seg_begin,
                         global const uint *restrict seg_block_first,
                         global const uint *restrict seg_block_count,
                         uint n_segs, uint bits) {
  uint s = get_global_id(0);
  if (s >= n_segs)
    return;
  const uint radix = 1u << bits;
  uint run = seg_begin[s];
  uint b0 = seg_block_first[s], nb = seg_block_count[s];
  for (uint d = 0; d < radix; d++)
    for (uint b = b0; b < b0 + nb; b++) {
      global uint *h = hist + (size_t)b * radix + d;
      uint c = *h;
      *h = run;
      run += c;
    }
}

kernel void rt_sort_scatter(global const ulong *restrict keys_in,
                            global const uint *restrict vals_in,
                            global ulong *restrict keys_out,
                            global uint *restrict vals_out,
                            global const uint *restrict block_begin,
                            global const uint *restrict block_end,
                            uint n_blocks, uint shift, uint bits,
                            global const uint *restrict offsets) {
  uint b = get_global_id(0);
  if (b >= n_blocks)
    return;
  uint off[1 << RT_MAX_RADIX_BITS];
  const uint radix = 1u << bits, mask = radix - 1;
  global const uint *o = offsets + (size_t)b * radix;
  for (uint d = 0; d < radix; d++)
    off[d] = o[d];
  for (uint i = block_begin[b], e = block_end[b]; i < e; i++) {
    ulong k = keys_in[i];
    uint pos = off[(uint)(k >> shift) & mask]++;
    keys_out[pos] = k;
    vals_out[pos] = vals_in[i];
  }
}

kernel void rt_sort_copy(global const ulong *restrict keys_in,
                         global const uint *restrict vals_in,
                         global ulong *restrict keys_out,
                         global uint *restrict vals_out,
                         global const uint *restrict block_begin,
                         global const uint *restrict block_end,
                         uint n_blocks) {
  uint b = get_global_id(0);
  if (b >= n_blocks)
    return;
  for (uint i = block_begin[b], e = block_end[b]; i < e; i++) {
    keys_out[i] = keys_in[i];
    vals_out[i] = vals_in[i];
  }
}

/* Sorts pairs [b, e) by (key, index); short ranges only. */
inline void insertion_sort(global ulong *restrict keys,
                           global uint *restrict vals, uint b, uint e) {
  for (uint i = b + 1; i < e; i++) {
    ulong k = keys[i];
    uint v = vals[i];
    uint j = i;
    while (j > b && (keys[j - 1] > k || (keys[j - 1] == k && vals[j - 1] > v))) {
      keys[j] = keys[j - 1];
      vals[j] = vals[j - 1];
      j--;
    }
    keys[j] = k;
    vals[j] = v;
  }
}

kernel void rt_sort_small(global ulong *restrict keys, global uint *restrict vals,
                          global const uint *restrict seg_begin,
                          global const uint *restrict seg_count, uint n_segs,
                          uint chunk) {
  uint gid = get_global_id(0);
  for (uint s = chunk_begin(gid, chunk, n_segs),
            s_end = chunk_end(gid, chunk, n_segs);
       s < s_end; s++)
    insertion_sort(keys, vals, seg_begin[s], seg_begin[s] + seg_count[s]);
}
