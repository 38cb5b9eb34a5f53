/* Stage 5, in cache: rt_subtree sorts short segments whole, one work-item
 * each, and emits the subtree below each segment as it goes, so the host
 * numbers those nodes without a kernel launch a level (docs/ALGORITHM.md,
 * section 3). A segment is a split node at `level` whose pairs are in
 * index order for equal keys.
 *
 * Under leaf_order = key the segment is sorted into full (key, index)
 * order as rt_sort_local does, then walked: each split node's children are
 * the runs of its sorted pairs by the next level's digit (or, for coherent
 * rays whose leaves keep few bits below them, walked as under index and
 * then each leaf sorted: coherent_leaves). Under index the walk sorts as
 * it goes, as deep as the tree splits and no deeper: a split node is
 * scattered stably by its children's digit (several levels at once where
 * every node between splits), so each leaf's pairs stay in index order.
 *
 * Records (layout.h, RT_REC_*): segment s owns rec_begin[s] ..
 * rec_begin[s] + rec_cap[s]; its record 0 is the segment's own node, and a
 * split node's children are consecutive records, in digit order;
 * rec_used[s] says how many it wrote. A region that runs out stops
 * emitting (the sort still finishes) and reports 0 used: the host then
 * finds that subtree's children level by level, as for a long node. */

/* Pending nodes of the key-order walk, depth first: at most
 * RT_CHILD_SLOTS - 1 siblings wait at each level, plus the one being
 * split. */
#define RT_WALK_STACK (1 + (RT_CHILD_SLOTS - 1) * RT_MAX_DEPTH)

/* Appends a record to a region, or returns 0 and clears *ok when it is
 * full (record 0, the segment's own, is never a child). */
inline uint rec_emit(global uint *restrict rg, uint *used, uint cap, int *ok,
                     uint first, uint count, uint digit) {
  if (!*ok || *used >= cap) {
    *ok = 0;
    return 0;
  }
  uint r = (*used)++;
  global uint *x = rg + RT_REC_UINTS * (size_t)r;
  x[RT_REC_FIRST] = first;
  x[RT_REC_COUNT] = count;
  x[RT_REC_CHILD] = 0;
  x[RT_REC_META] = digit;
  return r;
}

/* Makes record c the next child of record p; children come in order. */
inline void rec_link(global uint *restrict rg, uint p, uint c) {
  global uint *x = rg + RT_REC_UINTS * (size_t)p;
  if ((x[RT_REC_META] >> RT_REC_COUNT_SHIFT) == 0)
    x[RT_REC_CHILD] = c;
  x[RT_REC_META] += 1u << RT_REC_COUNT_SHIFT;
}

/* The level just above the highest bit where keys a and b differ, that
 * is the deepest level whose digit they still share (depth - 1 when they
 * are equal: a chain then ends in a leaf at depth). */
inline uint shared_level(ulong vary, uint depth, uint w) {
  return vary ? depth - 1 - (63 - (uint)clz(vary)) / w : depth - 1;
}

/* A chain of single children from level l down to l2 (the pairs share
 * those digits); returns the record of the last, or 0 when full. */
inline uint emit_chain(global uint *restrict rg, uint *used, uint cap, int *ok,
                       uint r, uint first, uint n, ulong key, uint l, uint l2,
                       uint depth, uint w) {
  for (uint j = l + 1; j <= l2 && *ok; j++) {
    uint c = rec_emit(rg, used, cap, ok, first, n,
                      RT_DIGIT(key, w * (depth - j), (1u << w) - 1));
    if (c)
      rec_link(rg, r, c);
    r = c;
  }
  return r;
}

/* Nodes of up to this many pairs a child slot are counted by a scan; the
 * runs of longer ones are found by search (as kernels/tree.cl does). */
#define RT_WALK_SCAN_MAX 16

/* leaf_order = key: the walk of one sorted segment [0, n) of k at `level`,
 * its record 0 already written; `first` is its offset in the whole array. */
inline void walk_sorted(global const ulong *restrict k, uint n, uint first,
                        uint level, uint depth, uint w, uint leaf_size,
                        global uint *restrict rg, uint *used, uint cap,
                        int *ok) {
  uint so[RT_WALK_STACK], sn[RT_WALK_STACK], sr[RT_WALK_STACK];
  uchar sl[RT_WALK_STACK];
  uint top = 1, cnt[RT_CHILD_SLOTS];
  so[0] = 0, sn[0] = n, sl[0] = (uchar)level, sr[0] = 0;
  const uint mask = (1u << w) - 1;
  while (top > 0 && *ok) {
    top--;
    uint o = so[top], c = sn[top], l = sl[top], r = sr[top];
    uint l2 = shared_level(k[o] ^ k[o + c - 1], depth, w);
    if (l2 > l) {
      r = emit_chain(rg, used, cap, ok, r, first + o, c, k[o], l, l2, depth, w);
      l = l2;
    }
    const uint shift = w * (depth - l - 1);
    for (uint d = 0; d <= mask; d++)
      cnt[d] = 0;
    if (c <= RT_WALK_SCAN_MAX * (mask + 1)) {
      for (uint i = o; i < o + c; i++)
        cnt[RT_DIGIT(k[i], shift, mask)]++;
    } else { /* a few long runs: search for their ends */
      for (uint i = o; i < o + c;) {
        uint e = run_end(k, i, o + c, shift);
        cnt[RT_DIGIT(k[i], shift, mask)] = e - i;
        i = e;
      }
    }
    for (uint d = 0, at = o; d <= mask && *ok; at += cnt[d++]) {
      if (cnt[d] == 0)
        continue;
      uint x = rec_emit(rg, used, cap, ok, first + at, cnt[d], d);
      if (x == 0)
        break;
      rec_link(rg, r, x);
      if (cnt[d] > leaf_size && l + 1 < depth) {
        so[top] = at, sn[top] = cnt[d], sl[top] = (uchar)(l + 1);
        sr[top++] = x;
      }
    }
  }
}

/* Emits the g levels below record r after a scatter of its n pairs (from
 * offset o of the segment, `first` in the whole array) by their g*w-bit
 * digit, whose run ends are cnt: tree_step made every node between split,
 * so each is emitted with its children. Leaves the record of each
 * last-level digit in last[] (0 when empty, or when the region is full). */
inline void emit_step(global uint *restrict rg, uint *used, uint cap, int *ok,
                      uint r, uint first, const uint *cnt, uint g, uint w,
                      uint *last) {
  uint prev[1 << RT_TREE_WIDE_BITS];
  prev[0] = r;
  for (uint j = 1; j <= g; j++) {
    const uint sh = (g - j) * w, cells = 1u << (j * w);
    for (uint p = 0; p < cells; p++) {
      uint lo = p << sh, hi = ((p + 1) << sh) - 1;
      uint start = lo ? cnt[lo - 1] : 0, c = cnt[hi] - start, x = 0;
      if (c > 0 && *ok &&
          (x = rec_emit(rg, used, cap, ok, first + start, c,
                        p & ((1u << w) - 1))) != 0)
        rec_link(rg, prev[p >> w], x);
      last[p] = x;
    }
    for (uint p = 0; p < cells; p++)
      prev[p] = last[p];
  }
}

/* Leaves of up to this many pairs are sorted by insertion, longer ones by
 * radix passes (sort_leaf): the insertions of about 32 rays in pixel order,
 * a tile read row by row, made 2M such rays' sort 1.4x slower. */
#define RT_LEAF_INSERTION_MAX 8

/* Sorts a leaf's n pairs, in index order, into (key, index) order by
 * their key bits below the leaf's level (`bits`), through the scratch
 * pairs at the same offsets. */
inline void sort_leaf(global ulong *k, global uint *v, global ulong *tk,
                      global uint *tv, uint n, uint bits) {
  if (bits == 0 || n < 2)
    return;
  if (n <= RT_LEAF_INSERTION_MAX)
    insertion_sort(k, v, 0, n);
  else
    radix_range(k, v, tk, tv, n, 0, bits);
}

/* leaf_order = index: the walk of one segment of n pairs (k0, v0) in index
 * order, sorting as it goes through the scratch pairs (tk, tv): a node that
 * splits is scattered stably by its children's digit (by several levels'
 * digits at once where tree_step allows), levels where every pair shares
 * the digit are a chain with no pass, and every node made is emitted.
 * With leaf_keys (leaf_order = key, coherent rays: rt_subtree) each leaf
 * is then sorted by the key bits below it (sort_leaf). */
inline void walk_index(global ulong *k0, global uint *v0, global ulong *tk,
                       global uint *tv, uint n, uint first, uint level,
                       uint depth, uint w, uint leaf_size, int leaf_keys,
                       global uint *restrict rg, uint *used, uint cap,
                       int *ok) {
  uint sb[RT_TREE_STACK], sn[RT_TREE_STACK], sr[RT_TREE_STACK];
  uint cnt[1 << RT_TREE_WIDE_BITS], last[1 << RT_TREE_WIDE_BITS];
  uchar sl[RT_TREE_STACK], st[RT_TREE_STACK];
  const uint g_narrow = RT_TREE_STEP_BITS / w, g_wide = RT_TREE_WIDE_BITS / w;
  sb[0] = 0, sn[0] = n, sl[0] = (uchar)level, st[0] = 0, sr[0] = 0;
  uint top = 1;
  while (top > 0) {
    top--;
    uint o = sb[top], c = sn[top], l = sl[top], in_t = st[top], r = sr[top];
    global ulong *sk = in_t ? tk : k0, *dk = in_t ? k0 : tk;
    global uint *sv = in_t ? tv : v0, *dv = in_t ? v0 : tv;
    const uint g_most = c >= RT_TREE_WIDE_MIN ? g_wide : g_narrow;
    uint g = step_levels(c, leaf_size, w, g_most, depth - l);
    ulong vary = digit_count(sk + o, c, w * (depth - l - g),
                             (1u << (g * w)) - 1, cnt);
    /* Levels where every pair has the same digit: a chain of single
     * children of c pairs, with nothing to move. */
    uint l2 = shared_level(vary, depth, w);
    if (l2 > l) {
      r = emit_chain(rg, used, cap, ok, r, first + o, c, sk[o], l, l2, depth,
                     w);
      l = l2;
      g = step_levels(c, leaf_size, w, g_most, depth - l);
      digit_count(sk + o, c, w * (depth - l - g), (1u << (g * w)) - 1, cnt);
    }
    g = tree_step(cnt, g, w, leaf_size);
    if (g > g_narrow) {
      /* A wide step only where its buckets are full enough (a node spread
       * evenly over them scatters faster by the narrow digit, twice), and
       * where the stack keeps room for narrow steps at every level below
       * it (RT_TREE_STACK): its children that split. */
      uint pushed = 0, used = 0;
      for (uint d = 0; d < (1u << (g * w)); d++) {
        pushed += cnt[d] > leaf_size && l + g < depth;
        used += cnt[d] > 0;
      }
      if (c < RT_TREE_WIDE_FILL * used ||
          top + pushed + RT_TREE_GROWTH * (depth - l - g) > RT_TREE_STACK) {
        coarsen(cnt, g, g_narrow, w);
        g = g_narrow;
      }
    }
    uint shift = w * (depth - l - g), mask = (1u << (g * w)) - 1;
    digit_scatter(sk + o, sv + o, dk + o, dv + o, c, shift, mask, cnt);
    /* cnt[d] is now the end of digit d's run. */
    emit_step(rg, used, cap, ok, r, first + o, cnt, g, w, last);
    for (uint d = 0, c0 = 0; d <= mask; c0 = cnt[d++]) {
      uint cd = cnt[d] - c0;
      if (cd > leaf_size && l + g < depth) {
        sb[top] = o + c0, sn[top] = cd, sl[top] = (uchar)(l + g);
        sr[top] = last[d];
        st[top++] = (uchar)!in_t;
      } else {
        if (!in_t) /* a leaf, now in the scratch pairs */
          for (uint i = o + c0; i < o + c0 + cd; i++) {
            k0[i] = tk[i];
            v0[i] = tv[i];
          }
        if (leaf_keys)
          sort_leaf(k0 + o + c0, v0 + o + c0, tk + o + c0, tv + o + c0, cd,
                    w * (depth - l - g));
      }
    }
  }
}

/* The most key bits below a segment's expected leaves for which, under
 * leaf_order = key, coherent rays take the index walk and then sort each
 * leaf (coherent_leaves): one pass of 64 digits a leaf. */
#define RT_LEAF_PASS_BITS 6

/* Whether a segment of n pairs at `level` (in index order for equal keys)
 * is better sorted under key by the index walk and a sort of each leaf
 * than by radix passes over the whole of it: where its next level's
 * digits come in runs (a camera's rays in pixel order), which the walk's
 * scatters keep and the passes over the low bits would scatter at random,
 * and where its leaves, as deep as n / leaf_size needs, keep at most
 * RT_LEAF_PASS_BITS bits below them. 4M pixel-order rays, 6 bits below:
 * sort 0.62-1.06x, 0.75 the median of 6 bench_ab runs (11 pairs each;
 * the machine's state moves it); 2M, 6 bits: 0.96-1.00x; without the
 * bound, 1M and 256K, 8 and 10 bits below: 1.07-1.1x and 1.3-1.5x
 * slower. */
inline int coherent_leaves(global const ulong *restrict k, uint n, uint level,
                           uint depth, uint w, uint leaf_size) {
  if (n < RT_RUNS_MIN || level + 1 >= depth)
    return 0;
  uint need = 0;
  for (ulong cap = leaf_size; n > cap && level + need < depth; cap <<= w)
    need++;
  if (w * (depth - level - need) > RT_LEAF_PASS_BITS)
    return 0;
  return digits_run(k, n, w * (depth - level - 1), (1u << w) - 1);
}

/* mode: RT_SUBTREE_* (layout.h). lo, hi: under RT_SUBTREE_KEY, the key
 * bits the first radix pass takes (as rt_sort_local's). */
kernel void rt_subtree(global ulong *keys, global uint *vals,
                       global ulong *tkeys, global uint *tvals,
                       global const uint *restrict seg_begin,
                       global const uint *restrict seg_count, uint n_segs,
                       uint chunk, uint level, uint depth, uint w,
                       uint leaf_size, uint mode, uint lo, uint hi,
                       uint scratch_stride, global uint *restrict rec,
                       global const uint *restrict rec_begin,
                       global const uint *restrict rec_cap,
                       global uint *restrict rec_used) {
  uint gid = get_global_id(0), s_end = chunk_end(gid, chunk, n_segs);
  for (uint s = chunk_begin(gid, chunk, n_segs); s < s_end; s++) {
    uint b = seg_begin[s], n = seg_count[s];
    size_t t = scratch_stride ? (size_t)gid * scratch_stride : b;
    global uint *rg = rec + RT_REC_UINTS * (size_t)rec_begin[s];
    uint used = 1, cap = rec_cap[s];
    int ok = cap > 0;
    if (ok) {
      rg[RT_REC_FIRST] = b;
      rg[RT_REC_COUNT] = n;
      rg[RT_REC_CHILD] = 0;
      rg[RT_REC_META] = 0;
    }
    const int walk_keys =
        mode == RT_SUBTREE_KEY && coherent_leaves(keys + b, n, level, depth,
                                                  w, leaf_size);
    if (mode == RT_SUBTREE_INDEX || walk_keys) {
      walk_index(keys + b, vals + b, tkeys + t, tvals + t, n, b, level, depth,
                 w, leaf_size, walk_keys, rg, &used, cap, &ok);
    } else {
      if (mode == RT_SUBTREE_KEY)
        sort_segment(keys, vals, tkeys + t, tvals + t, b, b + n, lo, hi);
      walk_sorted(keys + b, n, b, level, depth, w, leaf_size, rg, &used, cap,
                  &ok);
    }
    rec_used[s] = ok ? used : 0;
  }
}
