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
 * one work-item each (and rt_subtree, kernels/subtree.cl, sorts them and
 * emits the subtree below them). */

/* Scatters shorter than this take the plain loop: the sample would cost
 * more than the runs save. */
#define RT_RUNS_MIN 1024

/* Whether the digits (mask) at `shift` of n > 0 keys come in runs: in
 * four samples of up to 32 consecutive keys, at most one in four differs
 * from the one before. */
inline int digits_run(global const ulong *restrict sk, uint n, uint shift,
                      uint mask) {
  uint changes = 0, seen = 0;
  for (uint q = 0; q < 4; q++) {
    uint b = (uint)((ulong)n * q / 4), e = min(b + 32, n);
    uint prev = (uint)(sk[b] >> shift) & mask;
    for (uint i = b + 1; i < e; i++) {
      uint d = (uint)(sk[i] >> shift) & mask;
      changes += d != prev;
      prev = d;
    }
    seen += e - b - 1;
  }
  return 4 * changes <= seen;
}

/* Adds the digits (mask) at `shift` of n > 0 keys to cnt a run at a time:
 * for keys whose digits come in runs (sorted ones, or a sample says so,
 * digits_run). Incrementing cnt[d] in memory for each key makes every key
 * wait for the previous one's store when the digit repeats. */
inline void count_runs(global const ulong *restrict sk, uint n, uint shift,
                       uint mask, uint *cnt) {
  uint d_run = (uint)(sk[0] >> shift) & mask, run = 0;
  for (uint i = 0; i < n; i++) {
    uint d = (uint)(sk[i] >> shift) & mask;
    if (d != d_run) {
      cnt[d_run] += run;
      d_run = d;
      run = 0;
    }
    run++;
  }
  cnt[d_run] += run;
}

/* Adds the digits of n keys to cnt, by runs where a sample shows them. */
inline void count_digits(global const ulong *restrict sk, uint n, uint shift,
                         uint mask, uint *cnt) {
  if (n >= RT_RUNS_MIN && digits_run(sk, n, shift, mask)) {
    count_runs(sk, n, shift, mask, cnt);
    return;
  }
  for (uint i = 0; i < n; i++)
    cnt[(uint)(sk[i] >> shift) & mask]++;
}

/* Moves n > 0 pairs from (sk, sv) to (dk, dv) stably by the digit
 * (mask) at `shift` (with index_vals the values are base + i, and sv is
 * not read): off[d] is where digit d's next pair goes, and is left past
 * its last. Where the digits come in runs (digits_run), the
 * current run's slot stays in a register: coherent rays (a camera's
 * neighbouring pixels) share their digits for long runs, and incrementing
 * off[d] in memory for each made every pair wait for the previous one's
 * store. Random digits scatter faster the plain way. */
__attribute__((always_inline)) inline void
scatter_runs_vals(global const ulong *restrict sk,
                  global const uint *restrict sv, global ulong *restrict dk,
                  global uint *restrict dv, uint n, uint shift, uint mask,
                  uint *off, int index_vals, uint base) {
  if (n < RT_RUNS_MIN || !digits_run(sk, n, shift, mask)) {
    for (uint i = 0; i < n; i++) {
      ulong k = sk[i];
      uint pos = off[(uint)(k >> shift) & mask]++;
      dk[pos] = k;
      dv[pos] = index_vals ? base + i : sv[i];
    }
    return;
  }
  uint d_run = (uint)(sk[0] >> shift) & mask, pos = off[d_run];
  for (uint i = 0; i < n; i++) {
    ulong k = sk[i];
    uint d = (uint)(k >> shift) & mask;
    if (d != d_run) {
      off[d_run] = pos;
      d_run = d;
      pos = off[d];
    }
    dk[pos] = k;
    dv[pos] = index_vals ? base + i : sv[i];
    pos++;
  }
  off[d_run] = pos;
}
/* The same with the values read from sv. */
#define scatter_runs(sk, sv, dk, dv, n, shift, mask, off)                      \
  scatter_runs_vals(sk, sv, dk, dv, n, shift, mask, off, 0, 0)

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
  uint i = block_begin[b], e = block_end[b];
  count_digits(keys + i, e - i, shift, mask, cnt);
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

/* RT_STREAM_STORES (set by the host on a CPU device, server/engine/
 * device.c): the global scatter gathers each digit's pairs into a line of
 * RT_LINE_PAIRS in local memory and writes every whole line with
 * non-temporal stores, which write memory without first reading the line
 * into the cache (a plain store's read for ownership); pairs scattered
 * over hundreds of digits are what a global pass writes, so that read is
 * a third of its traffic. A GPU writes whole lines by itself and needs
 * none of this. */
#ifndef RT_STREAM_STORES
#define RT_STREAM_STORES 0
#endif
#if RT_STREAM_STORES && !defined(__clang__)
/* The host builds again without (device.c), and streams nothing. */
#error "RT_STREAM_STORES needs clang's __builtin_nontemporal_store"
#endif
#if RT_STREAM_STORES
#define RT_SCATTER_DIGITS                                                      \
  (1 << (RT_COUNTED_BITS > RT_MAX_RADIX_BITS ? RT_COUNTED_BITS                \
                                             : RT_MAX_RADIX_BITS))

/* The pairs [from, to) of digit d's line, one by one, from its buffer. */
inline void write_pairs(global ulong *restrict dk, global uint *restrict dv,
                        local const ulong *restrict lk,
                        local const uint *restrict lv, uint from, uint to) {
  for (uint p = from; p < to; p++) {
    dk[p] = lk[p % RT_LINE_PAIRS];
    dv[p] = lv[p % RT_LINE_PAIRS];
  }
}

/* As scatter_runs_vals, same order and bytes, by lines: pair p of digit d
 * waits at slot p % RT_LINE_PAIRS of d's buffer (lk, lv) until its line
 * is full. A line the block's pairs fill whole goes out in three stores
 * (the arrays are aligned to far more than a line, device.c). A digit's
 * first line may begin below the block's first pair of it, and its last
 * end past its last pair: the neighbouring blocks' work-items own the
 * rest of those, so only this block's pairs of them are written, one by
 * one. `start` is scratch for the first offsets. */
inline void scatter_lines(global const ulong *restrict sk,
                          global const uint *restrict sv,
                          global ulong *restrict dk, global uint *restrict dv,
                          uint n, uint shift, uint mask, uint *off,
                          int index_vals, uint base, local ulong *restrict lk,
                          local uint *restrict lv, uint *start) {
  for (uint d = 0; d <= mask; d++)
    start[d] = off[d];
  for (uint i = 0; i < n; i++) {
    ulong k = sk[i];
    uint d = (uint)(k >> shift) & mask;
    uint pos = off[d]++, slot = pos % RT_LINE_PAIRS;
    local ulong *bk = lk + d * RT_LINE_PAIRS;
    local uint *bv = lv + d * RT_LINE_PAIRS;
    bk[slot] = k;
    bv[slot] = index_vals ? base + i : sv[i];
    if (slot != RT_LINE_PAIRS - 1)
      continue;
    uint line = pos + 1 - RT_LINE_PAIRS;
    if (line >= start[d]) {
      __builtin_nontemporal_store(vload16(0, bk),
                                  (global ulong16 *)(dk + line));
      __builtin_nontemporal_store(vload16(0, bv),
                                  (global uint16 *)(dv + line));
    } else {
      write_pairs(dk, dv, bk, bv, start[d], pos + 1);
    }
  }
  for (uint d = 0; d <= mask; d++) {
    uint end = off[d], tail = end - end % RT_LINE_PAIRS;
    if (end != tail)
      write_pairs(dk, dv, lk + d * RT_LINE_PAIRS, lv + d * RT_LINE_PAIRS,
                  max(start[d], tail), end);
  }
  /* Non-temporal stores are ordered by no later store or lock, only by a
   * fence: the next launch reads them on another thread. */
#if defined(__x86_64__) || defined(__i386__)
  __builtin_ia32_sfence();
#else
  mem_fence(CLK_GLOBAL_MEM_FENCE);
#endif
}
#endif

/* With index_vals the values are not read: each pair's is its position
 * (the keys stage's pairs in index order, rt_keys). With stream (the
 * host's choice for a pass too long to stay in cache, server/engine/
 * sort.c) a block of random digits goes out by whole lines. */
kernel void rt_sort_scatter(global const ulong *restrict keys_in,
                            global const uint *restrict vals_in,
                            global ulong *restrict keys_out,
                            global uint *restrict vals_out,
                            global const uint *restrict block_begin,
                            global const uint *restrict block_end,
                            uint n_blocks, uint shift, uint bits,
                            global const uint *restrict offsets,
                            uint index_vals, uint stream) {
#if RT_STREAM_STORES
  /* One work-item a group on a CPU (device.c), so these are its own. */
  local ulong line_keys[RT_SCATTER_DIGITS * RT_LINE_PAIRS];
  local uint line_vals[RT_SCATTER_DIGITS * RT_LINE_PAIRS];
#endif
  uint b = get_global_id(0);
  if (b >= n_blocks)
    return;
  uint off[1 << (RT_COUNTED_BITS > RT_MAX_RADIX_BITS ? RT_COUNTED_BITS
                                                    : RT_MAX_RADIX_BITS)];
  const uint radix = 1u << bits, mask = radix - 1;
  global const uint *o = offsets + (size_t)b * radix;
  for (uint d = 0; d < radix; d++)
    off[d] = o[d];
  uint i = block_begin[b], e = block_end[b];
  if (i >= e)
    return;
#if RT_STREAM_STORES
  /* Digits in runs write whole lines already (scatter_runs_vals). */
  if (stream && e - i >= RT_RUNS_MIN &&
      !digits_run(keys_in + i, e - i, shift, mask)) {
    uint start[RT_SCATTER_DIGITS];
    scatter_lines(keys_in + i, index_vals ? vals_in : vals_in + i, keys_out,
                  vals_out, e - i, shift, mask, off, index_vals, i, line_keys,
                  line_vals, start);
    return;
  }
#endif
  if (index_vals)
    scatter_runs_vals(keys_in + i, vals_in, keys_out, vals_out, e - i, shift,
                      mask, off, 1, i);
  else
    scatter_runs(keys_in + i, vals_in + i, keys_out, vals_out, e - i, shift,
                 mask, off);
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

/* rt_key_spread: for each block, the OR and the AND of its keys; where
 * they differ, a key bit varies in the block. */
kernel void rt_key_spread(global const ulong *restrict keys,
                          global const uint *restrict block_begin,
                          global const uint *restrict block_end,
                          uint n_blocks, global ulong *restrict out) {
  uint b = get_global_id(0);
  if (b >= n_blocks)
    return;
  ulong any = 0, all = ~0UL;
  for (uint i = block_begin[b], e = block_end[b]; i < e; i++) {
    any |= keys[i];
    all &= keys[i];
  }
  out[2 * b] = any;
  out[2 * b + 1] = all;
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
  count_digits(sk, n, shift, (uint)mask, cnt);
  uint run = 0;
  for (uint d = 0; d < radix; d++) {
    uint c = cnt[d];
    cnt[d] = run;
    run += c;
  }
  if (n > 0)
    scatter_runs(sk, sv, dk, dv, n, shift, (uint)mask, cnt);
}

/* A stable LSD radix sort of n pairs (keys, vals) by key bits [lo, hi),
 * through n scratch pairs (tkeys, tvals); the result ends in (keys, vals).
 * Bits that are the same in every pair of the range are skipped at either
 * end (clustered rays share long prefixes).
 * Digits are as wide as RT_MAX_RADIX_BITS: the ranges sorted here are
 * short, so a wide histogram costs little and saves passes. Returns the
 * key bits, all 64, that vary in the range (all ones when hi <= lo: not
 * looked at). */
__attribute__((always_inline)) inline ulong
radix_range(global ulong *keys, global uint *vals, global ulong *tkeys,
            global uint *tvals, uint n, uint lo, uint hi) {
  if (n < 2)
    return 0;
  if (hi <= lo)
    return ~0UL;
  /* Only the bits that vary in the range need passes: OR != AND there. */
  ulong any = 0, all = ~0UL;
  for (uint i = 0; i < n; i++) {
    any |= keys[i];
    all &= keys[i];
  }
  const ulong vary_all = any ^ all;
  ulong vary = vary_all & (hi < 64 ? (1UL << hi) - 1 : ~0UL) &
               ~((1UL << lo) - 1);
  if (vary == 0)
    return vary_all;
  lo = 63 - (uint)clz(vary & (~vary + 1)); /* the lowest set bit */
  hi = 64 - (uint)clz(vary);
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
  return vary_all;
}

/* After a tie, the runs' scan of sort_segment finds this many pairs' runs
 * one by one before it tests eight pairs at once again. */
#define RT_RUN_RETEST 64

/* Sorts pairs [b, e) of (keys, vals), in index order for equal keys, into
 * full (key, index) order through the scratch pairs (tk, tv): first by key
 * bits [lo, hi) (the levels the tree is expected to need below them), then
 * each run of equal bits above `lo` by the bits below it, with an insertion
 * sort when the run is short. */
inline void sort_segment(global ulong *keys, global uint *vals,
                         global ulong *tk, global uint *tv, uint b, uint e,
                         uint lo, uint hi) {
  ulong vary = radix_range(keys + b, vals + b, tk, tv, e - b, lo, hi);
  /* No bit below lo varies (lo is 0 where the tree takes every level: a
   * camera's keys): equal keys are in index order already, and the runs'
   * scan would find nothing to sort. */
  if ((vary & ((1UL << lo) - 1)) == 0)
    return;
  /* Where the pairs are few against the cells their varying bits above
   * lo make (uniform rays: passes two levels below the leaves), most runs
   * are single pairs: eight at a time are skipped while none shares its
   * prefix with the next. After a test finds a tie, the next
   * RT_RUN_RETEST pairs' runs are found one by one, so ranges full of ties
   * (AO rays at 4M) pay one test for that many pairs; where the pairs are
   * an eighth of the cells or more (a camera's 16K-ray segments over
   * 4096 cells), no test is made. */
  const uint cell_bits = popcount(vary >> lo);
  const int sparse =
      cell_bits >= 32 || ((ulong)(e - b) << 3) < (1UL << cell_bits);
  for (uint r = b; r < e;) {
    if (sparse && r + 8 < e &&
        !any_set8((vload8(0, keys + r) >> (ulong)lo) ==
                  (vload8(0, keys + r + 1) >> (ulong)lo))) {
      r += 8;
      continue;
    }
    for (const uint stop = min(r + RT_RUN_RETEST, e); r < stop;) {
      ulong prefix = keys[r] >> lo;
      uint re = r + 1;
      while (re < e && keys[re] >> lo == prefix)
        re++;
      if (re - r > RT_SMALL_RUN)
        radix_range(keys + r, vals + r, tk, tv, re - r, 0, lo);
      else if (re - r > 1)
        insertion_sort(keys, vals, r, re);
      r = re;
    }
  }
}

/* Sorts whole segments, each by one work-item while it sits in cache, into
 * full (key, index) order (sort_segment). Within each segment the pairs
 * come in index order for equal keys above `hi`, so the result is the
 * order of SPEC section 5. */
kernel void rt_sort_local(global ulong *keys, global uint *vals,
                          global ulong *tkeys, global uint *tvals,
                          global const uint *restrict seg_begin,
                          global const uint *restrict seg_count, uint n_segs,
                          uint chunk, uint lo, uint hi, uint scratch_stride) {
  uint gid = get_global_id(0), s_end = chunk_end(gid, chunk, n_segs);
  for (uint s = chunk_begin(gid, chunk, n_segs); s < s_end; s++) {
    uint b = seg_begin[s];
    /* Scratch: on a CPU each work-item's own region, reused segment after
     * segment so it stays in cache; elsewhere the segment's own offsets. */
    size_t t = scratch_stride ? (size_t)gid * scratch_stride : b;
    sort_segment(keys, vals, tkeys + t, tvals + t, b, b + seg_count[s], lo,
                 hi);
  }
}

/* The digit (mask) of key k at `shift`: one tree level's. */
#define RT_DIGIT(k, shift, mask) ((uint)((k) >> (shift)) & (mask))

/* leaf_order = index (docs/ALGORITHM.md, section 3): counts n pairs by
 * the digit (mask) at `shift` into cnt, and returns the key bits that vary
 * among them. */
inline ulong digit_count(global const ulong *restrict sk, uint n, uint shift,
                         uint mask, uint *cnt) {
  ulong any = 0, all = ~0UL;
  for (uint d = 0; d <= mask; d++)
    cnt[d] = 0;
  for (uint i = 0; i < n; i++) {
    ulong k = sk[i];
    cnt[RT_DIGIT(k, shift, mask)]++;
    any |= k;
    all &= k;
  }
  return any ^ all;
}

/* Moves n pairs from (sk, sv) to (dk, dv), stably by the digit (mask) at
 * `shift` whose counts are cnt, and turns cnt into each digit's offset. */
inline void digit_scatter(global const ulong *restrict sk,
                          global const uint *restrict sv,
                          global ulong *restrict dk, global uint *restrict dv,
                          uint n, uint shift, uint mask, uint *cnt) {
  uint run = 0;
  for (uint d = 0; d <= mask; d++) {
    uint c = cnt[d];
    cnt[d] = run;
    run += c;
  }
  if (n > 0)
    scatter_runs(sk, sv, dk, dv, n, shift, mask, cnt);
}

/* The widest digit a step of the subtree walk scatters by: up to this many
 * bits' worth of whole levels at once (10 made full 5-bit levels slower:
 * a 1024-bucket scatter of a few thousand pairs), and up to
 * RT_TREE_WIDE_BITS for a node of RT_TREE_WIDE_MIN pairs or more, whose
 * buckets are full enough (two 5-bit levels in one pass: a tight cluster
 * splits a little at every level, so its nodes stay long all the way
 * down). */
#define RT_TREE_STEP_BITS 8
#define RT_TREE_WIDE_BITS 10
#define RT_TREE_WIDE_MIN 2048
/* ... and only when its pairs fill the buckets they use this many deep on
 * average (a tight cluster's few buckets, not an even spread's many). */
#define RT_TREE_WIDE_FILL 16

/* Sums the counts of the g-level digits of w bits in cnt into those of
 * their first g2 levels. */
inline void coarsen(uint *cnt, uint g, uint g2, uint w) {
  uint group = 1u << ((g - g2) * w);
  for (uint d = 0; d < (1u << (g2 * w)); d++) {
    uint sum = 0;
    for (uint x = 0; x < group; x++)
      sum += cnt[d * group + x];
    cnt[d] = sum;
  }
}

/* How many of the g levels below a node, whose pairs cnt counts by the
 * digits of those g levels (w bits each), one scatter may take at once:
 * the most g2 such that every non-empty node of the levels between splits
 * (more than leaf_size pairs), so that no leaf is sorted below its level.
 * Leaves the counts of the g2-level digit in cnt. */
inline uint tree_step(uint *cnt, uint g, uint w, uint leaf_size) {
  uint g2 = g;
  for (; g2 > 1; g2--) {
    int ok = 1;
    for (uint j = 1; j < g2 && ok; j++) { /* the nodes j levels down */
      uint group = 1u << ((g - j) * w), sum = 0;
      for (uint d = 0; d < (1u << (g * w)) && ok; d++) {
        sum += cnt[d];
        if ((d + 1) % group == 0) {
          ok = sum == 0 || sum > leaf_size;
          sum = 0;
        }
      }
    }
    if (ok)
      break;
  }
  coarsen(cnt, g, g2, w);
  return g2;
}

/* The levels (of w bits) a step of the walk counts a node of n pairs by:
 * as many as n / leaf_size needs, at least 1, at most `most` and `left`.
 * A wider histogram than the node needs costs more than its pairs. */
inline uint step_levels(uint n, uint leaf_size, uint w, uint most,
                        uint left) {
  uint bits = 0;
  while (bits < 31 && ((ulong)leaf_size << bits) < n)
    bits++;
  uint g = max(1u, (bits + w - 1) / w);
  return min(g, min(most, left));
}

/* Pending nodes of one segment's subtree, depth first: a step of at most
 * RT_TREE_STEP_BITS replaces the node it splits by at most
 * RT_TREE_GROWTH more, and there are at most RT_MAX_DEPTH steps down any
 * path, so the stack holds the segment's and that growth at each level. A
 * wider step is taken only where the stack keeps that room for every
 * level below it (walk_index). */
#define RT_TREE_GROWTH ((1 << RT_TREE_STEP_BITS) - 1)
#define RT_TREE_STACK (1 + RT_TREE_GROWTH * RT_MAX_DEPTH)

/* leaf_order = index, for the leaves a sort took below their own level:
 * the key of each pair becomes its ray index, so sorting the range by key
 * puts it back in index order. The tree is built, so no key is read
 * again. */
kernel void rt_index_keys(global ulong *restrict keys,
                          global const uint *restrict vals,
                          global const uint *restrict seg_begin,
                          global const uint *restrict seg_count, uint n_segs,
                          uint chunk) {
  uint gid = get_global_id(0), s_end = chunk_end(gid, chunk, n_segs);
  for (uint s = chunk_begin(gid, chunk, n_segs); s < s_end; s++)
    for (uint i = seg_begin[s], e = i + seg_count[s]; i < e; i++)
      keys[i] = vals[i];
}

/* leaf_order = index, for the short leaves a sort took below their own
 * level (up to RT_INDEX_SORT_MAX rays): sorts each range's ray indices, by
 * rank (how many of the range are smaller: they are distinct). Padded to
 * whole vectors with indices past any ray, the count of each is a loop of
 * vector compares with no branch, where an insertion sort of a few dozen
 * random indices mispredicts at every step. Only the values move: the
 * tree is built, so no key is read again. The host passes no longer range
 * (leaves.c); the clamp only keeps v in bounds. */
kernel void rt_index_sort(global uint *restrict vals,
                          global const uint *restrict seg_begin,
                          global const uint *restrict seg_count, uint n_segs,
                          uint chunk) {
  uint gid = get_global_id(0), s_end = chunk_end(gid, chunk, n_segs);
  uint v[RT_INDEX_SORT_MAX];
  for (uint s = chunk_begin(gid, chunk, n_segs); s < s_end; s++) {
    global uint *x = vals + seg_begin[s];
    uint n = min(seg_count[s], (uint)RT_INDEX_SORT_MAX);
    uint padded = min((n + 15) & ~15u, (uint)RT_INDEX_SORT_MAX);
    for (uint i = 0; i < n; i++)
      v[i] = x[i];
    for (uint i = n; i < padded; i++)
      v[i] = UINT_MAX;
    for (uint i = 0; i < n; i++) {
      uint vi = v[i], rank = 0;
      for (uint j = 0; j < padded; j++)
        rank += v[j] < vi;
      x[rank] = vi;
    }
  }
}
