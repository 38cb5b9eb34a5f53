/* Stage 4: a stable, segmented LSD radix sort of (key, index) pairs.
 *
 * The pairs to sort lie in segments (disjoint ranges, sorted independently);
 * each segment is cut into blocks, one work-item a block, and no block
 * straddles two segments. One pass sorts by the `bits` bits of the key at
 * `shift`: rt_sort_histogram counts digits per block, rt_sort_scan turns the
 * counts of each segment into scatter offsets (digit-major, then block
 * order: that is what keeps the sort stable), rt_sort_scatter moves each
 * block's pairs in order. rt_sort_copy copies sorted segments back when only
 * part of the array was sorted. rt_sort_local sorts short segments whole,
 * one work-item each. */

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


/* One stable counting-sort pass of n pairs by the `bits` key bits at
 * `shift`, from (sk, sv) into (dk, dv). */
__attribute__((always_inline)) inline void
radix_pass(global const ulong *sk, global const uint *sv, global ulong *dk,
           global uint *dv, uint n, uint shift, uint bits) {
  uint cnt[1 << RT_MAX_RADIX_BITS];
  const uint radix = 1u << bits;
  const ulong mask = radix - 1;
  for (uint d = 0; d < radix; d++)
    cnt[d] = 0;
  for (uint i = 0; i < n; i++)
    cnt[(uint)((sk[i] >> shift) & mask)]++;
  uint run = 0;
  for (uint d = 0; d < radix; d++) {
    uint c = cnt[d];
    cnt[d] = run;
    run += c;
  }
  for (uint i = 0; i < n; i++) {
    ulong k = sk[i];
    uint pos = cnt[(uint)((k >> shift) & mask)]++;
    dk[pos] = k;
    dv[pos] = sv[i];
  }
}

/* A stable LSD radix sort of n pairs (keys, vals) by key bits [lo, hi),
 * through n scratch pairs (tkeys, tvals); the result ends in (keys, vals).
 * Digits are as wide as RT_MAX_RADIX_BITS: the ranges sorted here are
 * short, so a wide histogram costs little and saves passes. */
__attribute__((always_inline)) inline void
radix_range(global ulong *keys, global uint *vals, global ulong *tkeys,
            global uint *tvals, uint n, uint lo, uint hi) {
  if (hi <= lo || n < 2)
    return;
  uint passes = (hi - lo + RT_MAX_RADIX_BITS - 1) / RT_MAX_RADIX_BITS;
  uint per = (hi - lo + passes - 1) / passes, pass = 0;
  for (uint shift = lo; shift < hi; shift += per, pass++) {
    uint bits = hi - shift < per ? hi - shift : per;
    if (pass % 2 == 0)
      radix_pass(keys, vals, tkeys, tvals, n, shift, bits);
    else
      radix_pass(tkeys, tvals, keys, vals, n, shift, bits);
  }
  if (pass % 2 == 1)
    for (uint i = 0; i < n; i++) {
      keys[i] = tkeys[i];
      vals[i] = tvals[i];
    }
}

/* Sorts whole segments, each by one work-item while it sits in cache, into
 * full (key, index) order: first by key bits [lo, hi) (the levels the tree
 * is expected to need below the segment), then each run of equal bits
 * above `lo` by the bits below it, with an insertion sort when the run is
 * short. Within each segment the pairs come in index order for equal keys
 * above `hi`, so the result is the order of SPEC section 5. */
kernel void rt_sort_local(global ulong *keys, global uint *vals,
                          global ulong *tkeys, global uint *tvals,
                          global const uint *restrict seg_begin,
                          global const uint *restrict seg_count, uint n_segs,
                          uint chunk, uint lo, uint hi, uint scratch_stride) {
  uint gid = get_global_id(0), s_end = chunk_end(gid, chunk, n_segs);
  for (uint s = chunk_begin(gid, chunk, n_segs); s < s_end; s++) {
    uint b = seg_begin[s], e = b + seg_count[s];
    /* Scratch: on a CPU each work-item's own region, reused segment after
     * segment so it stays in cache; elsewhere the segment's own offsets. */
    size_t t = scratch_stride ? (size_t)gid * scratch_stride : b;
    radix_range(keys + b, vals + b, tkeys + t, tvals + t, e - b, lo, hi);
    for (uint r = b; r < e;) {
      ulong prefix = keys[r] >> lo;
      uint re = r + 1;
      while (re < e && keys[re] >> lo == prefix)
        re++;
      if (re - r <= RT_SMALL_RUN)
        insertion_sort(keys, vals, r, re);
      else
        radix_range(keys + r, vals + r, tkeys + t, tvals + t, re - r, 0, lo);
      r = re;
    }
  }
}
