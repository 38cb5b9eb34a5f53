/* Stage 3: exact cell indices and keys (SPEC section 4).
 *
 * The binary64 estimate e = (x - lo) * (2^depth / (hi - lo)) is within
 * 2^-39 of the exact quotient (docs/ALGORITHM.md, "Exactness"). Where e is
 * farther than 2^-30 from every interior integer, floor(e) clamped to the
 * cells is the exact q(x); eight rays at a time take that path in explicit
 * vectors. A group with a lane closer than that (a point on or next to a
 * boundary), and the tail of a chunk, take the scalar path: floor(e) is
 * then the exact q(x) or one off, and one comparison each way against the
 * host's table of boundaries rounded up to binary32, b[j] = RU(B_j),
 * settles it (x >= b[j] exactly when the exact q(x) >= j). The table is
 * [face][dim][2^depth + 1] with sentinels b[0] = -inf, b[2^depth] = +inf.
 * hi == lo has scale 0 and every boundary +inf: q = 0. */

#define RT_NEAR_INTEGER 0x1p-30

/* Moves bit b of an 11-bit q to bit 5b (4 shift-or-mask steps), for a
 * ulong or a ulong8. */
#define SPREAD5(x)                                                             \
  do {                                                                         \
    x = (x | (x << 32)) & 0x700000000ffUL;                                     \
    x = (x | (x << 16)) & 0x70000f0000fUL;                                     \
    x = (x | (x << 8)) & 0x40300c0300c03UL;                                    \
    x = (x | (x << 4)) & 0x4210842108421UL;                                    \
  } while (0)
inline ulong spread5(ulong x) {
  SPREAD5(x);
  return x;
}
inline ulong8 spread5_8(ulong8 x) {
  SPREAD5(x);
  return x;
}

/* The exact key of ray i, one ray at a time, with the table. */
inline ulong exact_key(global const float *restrict pts, uint stride,
                       uint f, size_t i, global const float *restrict bnd,
                       global const double *restrict est_lo,
                       global const double *restrict est_scale, uint depth) {
  if (f >= RT_ROOTS)
    return RT_KEY_INVALID;
  const uint cells = 1u << depth, row = cells + 1;
  const double top = (double)(cells - 1);
  ulong bits = 0;
  for (int k = 0; k < RT_DIMS; k++) {
    float x = pts[k * (size_t)stride + i];
    uint fk = f * RT_DIMS + k;
    double e = ((double)x - est_lo[fk]) * est_scale[fk];
    uint q = (uint)(e > 0.0 ? (e < top ? e : top) : 0.0);
    global const float *b = bnd + (size_t)fk * row;
    q = q - (x < b[q] ? 1u : 0u) + (x >= b[q + 1] ? 1u : 0u);
    bits |= spread5(q) << (4 - k);
  }
  return ((ulong)f << (5 * depth)) | bits;
}

kernel void rt_keys(global const float *restrict pts, uint stride,
                    global const uchar *restrict face, uint n, uint chunk,
                    global const float *restrict bnd,
                    global const double *restrict est_lo,
                    global const double *restrict est_scale, uint depth,
                    global ulong *restrict keys, global uint *restrict idx) {
  uint gid = get_global_id(0);
  uint begin = chunk_begin(gid, chunk, n), end = chunk_end(gid, chunk, n);
  const double top = (double)((1u << depth) - 1);
  /* The estimate's parameters of each face, for a select by face. */
  double lo_f[RT_ROOTS * RT_DIMS], sc_f[RT_ROOTS * RT_DIMS];
  for (int j = 0; j < RT_ROOTS * RT_DIMS; j++) {
    lo_f[j] = est_lo[j];
    sc_f[j] = est_scale[j];
  }
  const uint8 lane = (uint8)(0, 1, 2, 3, 4, 5, 6, 7);
  const long ltop = (long)top;
  uint i = begin;
  for (; i + 8 <= end; i += 8) {
    long8 f = convert_long8(vload8(0, face + i));
    long8 valid = f < RT_ROOTS;
    long8 near = (long8)0;
    ulong8 bits = (ulong8)0;
    long8 is_face[RT_ROOTS];
#pragma unroll
    for (int r = 1; r < RT_ROOTS; r++)
      is_face[r] = f == r;
#pragma unroll
    for (int k = 0; k < RT_DIMS; k++) {
      double8 x = convert_double8(vload8(0, pts + k * (size_t)stride + i));
      double8 lo = (double8)lo_f[k], sc = (double8)sc_f[k];
#pragma unroll
      for (int r = 1; r < RT_ROOTS; r++) {
        lo = select(lo, (double8)lo_f[r * RT_DIMS + k], is_face[r]);
        sc = select(sc, (double8)sc_f[r * RT_DIMS + k], is_face[r]);
      }
      /* e >= 0 up to rounding: clamp, truncate (that is floor), and flag
       * lanes within RT_NEAR_INTEGER of an interior boundary 1 .. top. */
      double8 e = fmax((x - lo) * sc, 0.0);
      long8 t = convert_long8(e);
      double8 frac = e - convert_double8(t);
      near |= (frac < RT_NEAR_INTEGER & t >= 1 & t <= ltop) |
              (frac > 1.0 - RT_NEAR_INTEGER & t < ltop);
      bits |= spread5_8(as_ulong8(min(t, ltop))) << (ulong)(4 - k);
    }
    ulong8 key = (convert_ulong8(f) << (ulong)(5 * depth)) | bits;
    key = select(key, (ulong8)RT_KEY_INVALID, valid == 0);
    if (any(near & valid))
      for (int l = 0; l < 8; l++)
        key[l] = exact_key(pts, stride, (uint)f[l], i + l, bnd, est_lo,
                           est_scale, depth);
    vstore8(key, 0, keys + i);
    vstore8(lane + i, 0, idx + i);
  }
  for (; i < end; i++) {
    keys[i] = exact_key(pts, stride, face[i], i, bnd, est_lo, est_scale, depth);
    idx[i] = i;
  }
}
