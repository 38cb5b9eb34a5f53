/* Stage 3: exact cell indices and keys (SPEC section 4). For each dimension
 * a binary64 estimate of q(x) is corrected against the host's table of
 * boundaries rounded up to binary32, b[j] = RU(B_j): x >= b[j] exactly when
 * the exact q(x) >= j, so the result is exact whatever the estimate's error.
 * bnd is [face][dim][2^depth] (b[0] unused); est_lo and est_scale give the
 * estimate (x - lo) * 2^depth / (hi - lo), scale 0 when hi == lo. */
kernel void rt_keys(global const float *restrict pts, uint stride,
                    global const uchar *restrict face, uint n, uint chunk,
                    global const float *restrict bnd,
                    global const double *restrict est_lo,
                    global const double *restrict est_scale, uint depth,
                    global ulong *restrict keys, global uint *restrict idx) {
  uint gid = get_global_id(0);
  uint begin = chunk_begin(gid, chunk, n), end = chunk_end(gid, chunk, n);
  const uint cells = 1u << depth;
  for (uint i = begin; i < end; i++) {
    uint f = face[i];
    idx[i] = i;
    if (f >= RT_ROOTS) {
      keys[i] = RT_KEY_INVALID;
      continue;
    }
    uint q[RT_DIMS];
    for (int k = 0; k < RT_DIMS; k++) {
      float x = pts[(size_t)k * stride + i];
      int fk = f * RT_DIMS + k;
      double e = ((double)x - est_lo[fk]) * est_scale[fk];
      int qi = e <= 0.0 ? 0 : (e >= (double)(cells - 1) ? (int)(cells - 1)
                                                         : (int)e);
      global const float *b = bnd + (size_t)fk * cells;
      while (qi > 0 && x < b[qi])
        qi--;
      while (qi < (int)cells - 1 && x >= b[qi + 1])
        qi++;
      q[k] = (uint)qi;
    }
    ulong key = f;
    for (int bit = (int)depth - 1; bit >= 0; bit--)
      key = (key << 5) | (((q[0] >> bit) & 1u) << 4) |
            (((q[1] >> bit) & 1u) << 3) | (((q[2] >> bit) & 1u) << 2) |
            (((q[3] >> bit) & 1u) << 1) | ((q[4] >> bit) & 1u);
    keys[i] = key;
  }
}
