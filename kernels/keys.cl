/* Stage 3: exact cell indices and keys (SPEC section 4), written grouped
 * by face and then the invalid rays, each group in index order, at the
 * offsets stage 2 made from stage 1's counts: the sorts that follow then
 * never sort by face (docs/ALGORITHM.md, section 3). Or, on a CPU where a
 * first sort follows, in index order with that sort's histogram.
 *
 * The binary64 estimate e = (x - lo) * (2^depth / (hi - lo)) is within
 * 2^-40 of the exact quotient (docs/ALGORITHM.md, "Exactness"). Where e is
 * farther than 2^-30 from every interior integer, floor(e) clamped to the
 * cells is the exact q(x); eight rays at a time take that path in explicit
 * vectors. A group with a lane closer than that (a point on or next to a
 * boundary), and the tail of a chunk, take the scalar path: floor(e) is
 * then the exact q(x) or one off, and the exact predicate "q(x) >= j",
 * that is 2^depth * x >= (2^depth - j) * lo + j * hi, evaluated without
 * rounding error as a Shewchuk expansion in binary64, settles it. The
 * bounds come straight from stage 2 (bounds[face][lo, hi][dim]); hi == lo
 * gives scale 0 and q = 0. Only the `dims` that vary somewhere in the batch
 * (dbits of them) take bits in the key: the others are 0 in every ray, so
 * leaving them out keeps the order and every level's digit takes dbits. */

#define RT_NEAR_INTEGER 0x1p-30

/* Moves bit b of an 11-bit q to bit 5b (4 shift-or-mask steps), for a
 * ulong or a ulong8. Each step masks the bits that stay and the bits that
 * move apart: written as (x | x << c) & m, LLVM proves the two disjoint,
 * turns the step into a multiply by 2^c + 1, and a vector multiply of
 * 64-bit lanes is slow (several uops on AVX-512). */
#define SPREAD5(x)                                                             \
  do {                                                                         \
    x = (x & 0xffUL) | ((x << 32) & 0x70000000000UL);                          \
    x = (x & 0x7000000000fUL) | ((x << 16) & 0xf00000UL);                      \
    x = (x & 0x30000300003UL) | ((x << 8) & 0x40000c0000c00UL);                \
    x = (x & 0x4010040100401UL) | ((x << 4) & 0x200802008020UL);               \
  } while (0)
inline ulong spread5(ulong x) {
  SPREAD5(x);
  return x;
}
inline ulong8 spread5_8(ulong8 x) {
  SPREAD5(x);
  return x;
}

/* Moves bit b of an 11-bit q to bit n * b, for the n < 5 dimensions a
 * batch varies in (docs/ALGORITHM.md, section 3), by steps like SPREAD5;
 * for a ulong or a ulong8. */
#define SPREAD2(x)                                                             \
  do {                                                                         \
    x = (x & 0xffUL) | ((x << 8) & 0x70000UL);                                 \
    x = (x & 0xf000fUL) | ((x << 4) & 0xf000f00UL);                            \
    x = (x & 0x3030303UL) | ((x << 2) & 0x30303030UL);                         \
    x = (x & 0x11111111UL) | ((x << 1) & 0x44444444UL);                        \
  } while (0)
#define SPREAD3(x)                                                             \
  do {                                                                         \
    x = (x & 0xffUL) | ((x << 16) & 0x7000000UL);                              \
    x = (x & 0xf00000fUL) | ((x << 8) & 0xf00000f000UL);                       \
    x = (x & 0x3003003003UL) | ((x << 4) & 0xc00c00c0UL);                      \
    x = (x & 0x1041041041UL) | ((x << 2) & 0x208208208UL);                     \
  } while (0)
#define SPREAD4(x)                                                             \
  do {                                                                         \
    x = (x & 0xffUL) | ((x << 24) & 0x700000000UL);                            \
    x = (x & 0xf0000000fUL) | ((x << 12) & 0xf0000000f0000UL);                 \
    x = (x & 0x3000300030003UL) | ((x << 6) & 0x300030003000300UL);            \
    x = (x & 0x101010101010101UL) | ((x << 3) & 0x1010101010101010UL);         \
  } while (0)
#define SPREAD_N(x, n)                                                         \
  do {                                                                         \
    switch (n) {                                                               \
    case 2:                                                                    \
      SPREAD2(x);                                                              \
      break;                                                                   \
    case 3:                                                                    \
      SPREAD3(x);                                                              \
      break;                                                                   \
    case 4:                                                                    \
      SPREAD4(x);                                                              \
      break;                                                                   \
    case 5:                                                                    \
      SPREAD5(x);                                                              \
      break;                                                                   \
    }                                                                          \
  } while (0)
inline ulong spread_n(ulong x, uint n) {
  SPREAD_N(x, n);
  return x;
}
inline ulong8 spread_n8(ulong8 x, uint n) {
  SPREAD_N(x, n);
  return x;
}

inline void two_sum(double a, double b, double *s, double *e) {
  double x = a + b, bv = x - a, av = x - bv;
  *s = x;
  *e = (a - av) + (b - bv);
}

/* Exactly whether q(x) >= j for 1 <= j < 2^depth: the sign of
 * 2^depth * x - (2^depth - j) * lo - j * hi, whose three products are exact
 * in binary64 (the host's side_of_boundary, server/engine/contract.c). */
inline int at_least(double x, double lo, double hi, double cells, double j) {
  double s, e, q, h0, h1;
  two_sum(x * cells, -(cells - j) * lo, &s, &e);
  two_sum(-j * hi, e, &q, &h0);
  two_sum(q, s, &q, &h1);
  double top = q != 0 ? q : (h1 != 0 ? h1 : h0);
  return top >= 0;
}

/* The exact key of ray i, one ray at a time. */
inline ulong exact_key(global const float *restrict pts, uint stride, uint f,
                       size_t i, global const float *restrict bounds,
                       const double *lo_f, const double *sc_f, uint depth,
                       uint dims, uint dbits) {
  if (f >= RT_ROOTS)
    return RT_KEY_INVALID;
  const uint cells = 1u << depth;
  const double top = (double)(cells - 1), dcells = (double)cells;
  ulong bits = 0;
  for (uint k = 0, rank = 0; k < RT_DIMS; k++) {
    if (!((dims >> k) & 1))
      continue;
    float x = pts[k * (size_t)stride + i];
    uint fk = f * RT_DIMS + k;
    double e = ((double)x - lo_f[fk]) * sc_f[fk];
    uint q = (uint)(e > 0.0 ? (e < top ? e : top) : 0.0);
    if (sc_f[fk] != 0.0) {
      double lo = bounds[f * RT_BOX_FLOATS + k];
      double hi = bounds[f * RT_BOX_FLOATS + RT_DIMS + k];
      if (q > 0 && !at_least(x, lo, hi, dcells, (double)q))
        q--;
      else if (q < cells - 1 && at_least(x, lo, hi, dcells, (double)(q + 1)))
        q++;
    }
    bits |= spread_n(q, dbits) << (dbits - 1 - rank++);
  }
  return ((ulong)f << (dbits * depth)) | bits;
}

/* The dimensions that vary in the batch, as the host's varying_dims
 * (server/engine/classify.c) finds them from the same bounds and totals:
 * hi > lo in some root that holds rays; one at least. The keys take them
 * here, so that this launch may follow classify's with no wait for the
 * host (small batches, server/engine/pipeline.c). */
inline uint varying_dims(global const float *restrict bounds,
                         global const uint *restrict totals) {
  uint dims = 0;
  for (int f = 0; f < RT_ROOTS; f++)
    for (int k = 0; k < RT_DIMS && totals[f] > 0; k++)
      if (bounds[f * RT_BOX_FLOATS + RT_DIMS + k] > bounds[f * RT_BOX_FLOATS + k])
        dims |= 1u << k;
  return dims ? dims : 1u;
}

/* The keys of rays [begin, end) eight at a time, as rt_keys describes;
 * returns the first ray left for the one-by-one tail. rt_keys inlines a
 * copy with `dims` and `dbits` constant for the sets of varying
 * dimensions renderers send most (all five: secondary and AO rays; the
 * origin alone: a directional light; u and v alone: a pinhole camera; all
 * but oy: a ceiling light or a floor's AO rays): no branch a dimension,
 * the spread of each fixed, the dimensions' arithmetic free to
 * interleave. 1M rays' keys (bench_ab, 21 pairs): uniform 0.87x, AO
 * 0.84x, directional 0.90x, camera and pixel-order 0.97x; a ceiling
 * light's 0.90-0.94x at 1M and 4M (6 alternating bench_ratio runs). */
__attribute__((always_inline)) inline uint
keys_by_eight(global const float *restrict pts, uint stride,
              global const uchar *restrict face, uint begin, uint end,
              global const float *restrict bounds, uint depth,
              const double *lo_f, const double *sc_f, uint dims, uint dbits,
              uint flat, uint hist_shift, uint hmask, uint *cnt, uint *at,
              global ulong *restrict keys, global uint *restrict idx) {
  const double top = (double)((1u << depth) - 1);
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
    uint rank = 0;
#pragma unroll
    for (int k = 0; k < RT_DIMS; k++) {
      if (!((dims >> k) & 1))
        continue;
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
      bits |= spread_n8(as_ulong8(min(t, ltop)), dbits)
              << (ulong)(dbits - 1 - rank++);
    }
    ulong8 key = (convert_ulong8(f) << (ulong)(dbits * depth)) | bits;
    key = select(key, (ulong8)RT_KEY_INVALID, valid == 0);
    if (any_set8(near & valid))
      for (int l = 0; l < 8; l++)
        key[l] = exact_key(pts, stride, (uint)f[l], i + l, bounds, lo_f, sc_f,
                           depth, dims, dbits);
    if (flat) {
      vstore8(key, 0, keys + i);
#pragma unroll
      for (int l = 0; l < 8; l++)
        cnt[(uint)(key[l] >> hist_shift) & hmask]++;
      continue;
    }
    long8 group = select(f, (long8)RT_GROUP_INVALID, valid == 0);
    if (all_set8(group == (long8)group.s0)) { /* eight of one group */
      uint *g = &at[group.s0];
      vstore8(key, 0, keys + *g);
      vstore8(lane + i, 0, idx + *g);
      *g += 8;
    } else {
#pragma unroll
      for (int l = 0; l < 8; l++) {
        uint fl = face[i + l];
        uint pos = at[fl < RT_ROOTS ? fl : RT_GROUP_INVALID]++;
        keys[pos] = key[l];
        idx[pos] = i + l;
      }
    }
  }
  return i;
}

/* keys_by_eight for any other set of dimensions, compiled on its own:
 * inlined next to the constant copies it came out slower (area-light
 * rays' keys 1.3-1.7x). */
__attribute__((noinline)) uint
keys_by_eight_any(global const float *restrict pts, uint stride,
                  global const uchar *restrict face, uint begin, uint end,
                  global const float *restrict bounds, uint depth,
                  const double *lo_f, const double *sc_f, uint dims,
                  uint dbits, uint flat, uint hist_shift, uint hmask,
                  uint *cnt, uint *at, global ulong *restrict keys,
                  global uint *restrict idx) {
  return keys_by_eight(pts, stride, face, begin, end, bounds, depth, lo_f,
                       sc_f, dims, dbits, flat, hist_shift, hmask, cnt, at,
                       keys, idx);
}

/* With hist_bits > 0 (a CPU device, docs/ALGORITHM.md section 3) the keys
 * go to keys[i] in index order, no index is written (the first sort's
 * scatter knows it), and each work-item counts the digits of key bits
 * [hist_shift, hist_shift + hist_bits) of its chunk into its row of hist:
 * the face and the levels of the first sort, whose histogram pass is then
 * not needed. Else the pairs go grouped by face, each group in index
 * order, at the offsets stage 2 made. */
kernel void rt_keys(global const float *restrict pts, uint stride,
                    global const uchar *restrict face, uint n, uint chunk,
                    global const float *restrict bounds,
                    global const uint *restrict totals, uint depth,
                    global const uint *restrict offsets,
                    global ulong *restrict keys, global uint *restrict idx,
                    uint hist_shift, uint hist_bits,
                    global uint *restrict hist) {
  uint gid = get_global_id(0);
  const uint dims = varying_dims(bounds, totals), dbits = popcount(dims);
  uint begin = chunk_begin(gid, chunk, n), end = chunk_end(gid, chunk, n);
  const uint flat = hist_bits > 0, hmask = (1u << hist_bits) - 1;
  uint cnt[1 << RT_COUNTED_BITS];
  for (uint d = 0; flat && d <= hmask; d++)
    cnt[d] = 0;
  /* Where this work-item's next pair of each group goes (stage 2). */
  uint at[RT_GROUPS];
  for (int g = 0; g < RT_GROUPS; g++)
    at[g] = offsets[(size_t)gid * RT_GROUPS + g];
  /* The estimate's parameters of each face and dimension. */
  double lo_f[RT_ROOTS * RT_DIMS], sc_f[RT_ROOTS * RT_DIMS];
  for (int j = 0; j < RT_ROOTS * RT_DIMS; j++) {
    int f = j / RT_DIMS, k = j % RT_DIMS;
    double lo = bounds[f * RT_BOX_FLOATS + k];
    double hi = bounds[f * RT_BOX_FLOATS + RT_DIMS + k];
    lo_f[j] = lo;
    sc_f[j] = hi > lo ? (double)(1u << depth) / (hi - lo) : 0.0;
  }
  /* Constant copies of keys_by_eight, else the copy compiled alone. */
  uint i;
  if (dims == 0x1fu)
    i = keys_by_eight(pts, stride, face, begin, end, bounds, depth, lo_f, sc_f,
                      0x1fu, 5, flat, hist_shift, hmask, cnt, at, keys, idx);
  else if (dims == 0x07u)
    i = keys_by_eight(pts, stride, face, begin, end, bounds, depth, lo_f, sc_f,
                      0x07u, 3, flat, hist_shift, hmask, cnt, at, keys, idx);
  else if (dims == 0x18u)
    i = keys_by_eight(pts, stride, face, begin, end, bounds, depth, lo_f, sc_f,
                      0x18u, 2, flat, hist_shift, hmask, cnt, at, keys, idx);
  else if (dims == 0x1du)
    i = keys_by_eight(pts, stride, face, begin, end, bounds, depth, lo_f, sc_f,
                      0x1du, 4, flat, hist_shift, hmask, cnt, at, keys, idx);
  else
    i = keys_by_eight_any(pts, stride, face, begin, end, bounds, depth, lo_f,
                          sc_f, dims, dbits, flat, hist_shift, hmask, cnt, at,
                          keys, idx);
  for (; i < end; i++) {
    uint f = face[i];
    ulong key =
        exact_key(pts, stride, f, i, bounds, lo_f, sc_f, depth, dims, dbits);
    if (flat) {
      keys[i] = key;
      cnt[(uint)(key >> hist_shift) & hmask]++;
      continue;
    }
    uint pos = at[f < RT_ROOTS ? f : RT_GROUP_INVALID]++;
    keys[pos] = key;
    idx[pos] = i;
  }
  global uint *h = hist + ((size_t)gid << hist_bits);
  for (uint d = 0; flat && d <= hmask; d++)
    h[d] = cnt[d];
}
