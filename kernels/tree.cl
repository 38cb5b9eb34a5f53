/* Stage 5: one level of the breadth-first tree (SPEC section 6). Each
 * work-item takes one split parent, whose pairs are sorted by their key
 * prefix one level below it, and finds its children as the runs of equal
 * prefix (key >> shift), by galloping then binary search, so a parent costs
 * O(children * log(rays)) rather than a scan of its rays. Children land in
 * the parent's 32 slots by digit; empty slots get count 0. The host numbers
 * them breadth-first. */
kernel void rt_tree_children(global const ulong *restrict keys,
                             global const uint *restrict par_first,
                             global const uint *restrict par_count,
                             uint n_par, uint shift,
                             global uint *restrict slot_first,
                             global uint *restrict slot_count) {
  uint p = get_global_id(0);
  if (p >= n_par)
    return;
  global uint *sf = slot_first + (size_t)p * 32;
  global uint *sc = slot_count + (size_t)p * 32;
  for (int d = 0; d < 32; d++)
    sc[d] = 0;
  uint pos = par_first[p], end = pos + par_count[p];
  while (pos < end) {
    ulong cell = keys[pos] >> shift;
    /* Find the first index in (pos, end] whose prefix differs. */
    uint lo = pos, step = 1, hi;
    for (;;) {
      uint probe = lo + step;
      if (probe >= end || (keys[probe] >> shift) != cell) {
        hi = probe < end ? probe : end;
        break;
      }
      lo = probe;
      step *= 2;
    }
    /* keys[lo] has the prefix, hi is past it or differs. */
    while (hi - lo > 1) {
      uint mid = lo + (hi - lo) / 2;
      if ((keys[mid] >> shift) == cell)
        lo = mid;
      else
        hi = mid;
    }
    uint d = (uint)cell & 31u;
    sf[d] = pos;
    sc[d] = hi - pos;
    pos = hi;
  }
}
