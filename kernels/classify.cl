/* Stage 1: classification (SPEC section 2), and stage 2 (bounds.cl) by
 * the last work-item to finish. Each work-item takes a
 * contiguous chunk of rays (a multiple of 8), thirty-two at a time as four
 * groups of eight in explicit vectors, since PoCL does not vectorize this
 * loop itself (POCL_NOTES, pitfall 1). It writes the 5D points (structure of arrays, `stride` floats
 * apart) and face bytes, and keeps per-root minima, maxima and counts in
 * registers, selected by face, for stage 2 to reduce. When node bounds are
 * asked for it also writes each point as one 32-byte record: stage 6 reads
 * the points in tree order, one cache line a ray instead of five. */

/* Face, or RT_FACE_INVALID | reason, and the 5D point of eight rays. */
inline int8 classify8(float8 ox, float8 oy, float8 oz, float8 dx, float8 dy,
                      float8 dz, float8 *p) {
  int8 ofin = isfinite(ox) & isfinite(oy) & isfinite(oz);
  int8 dfin = isfinite(dx) & isfinite(dy) & isfinite(dz);
  float8 ax = fabs(dx), ay = fabs(dy), az = fabs(dz);
  int8 zero = (ax == 0.0f) & (ay == 0.0f) & (az == 0.0f);
  int8 status = select(select(select((int8)0, (int8)3, zero), (int8)2, ~dfin),
                       (int8)1, ~ofin);
  /* Major axis, ties to the lowest index: only a strictly larger value
   * moves it. b, c are the next axes in cyclic order. */
  int8 ygt = ay > ax;
  float8 am = select(ax, ay, ygt);
  int8 zgt = az > am;
  am = select(am, az, zgt);
  int8 axis = select(select((int8)0, (int8)1, ygt), (int8)2, zgt);
  float8 da = select(select(dx, dy, ygt), dz, zgt);
  float8 db = select(select(dy, dz, ygt), dx, zgt);
  float8 dc = select(select(dz, dx, ygt), dy, zgt);
  /* A binary64 quotient rounded once more to binary32 is the correctly
   * rounded binary32 quotient (docs/ALGORITHM.md, Exactness). */
  double8 amd = convert_double8(am);
  float8 u = convert_float8(convert_double8(db) / amd);
  float8 v = convert_float8(convert_double8(dc) / amd);
  p[0] = select(ox, (float8)0.0f, ox == 0.0f); /* -0.0 becomes +0.0 */
  p[1] = select(oy, (float8)0.0f, oy == 0.0f);
  p[2] = select(oz, (float8)0.0f, oz == 0.0f);
  p[3] = select(u, (float8)0.0f, u == 0.0f);
  p[4] = select(v, (float8)0.0f, v == 0.0f);
  int8 face = 2 * axis - (da > 0.0f);
  return select(face, RT_FACE_INVALID | status, status != 0);
}

/* Loads rays [i, i + 8) from an array of xyz triples; lanes at or past
 * `end` repeat ray end - 1, which leaves minima and maxima unchanged. */
inline void load8(global const float *restrict a, uint i, uint end,
                  float8 *x, float8 *y, float8 *z) {
  if (i + 8 <= end) {
    global const float *s = a + 3 * (size_t)i;
    float8 r0 = vload8(0, s), r1 = vload8(1, s), r2 = vload8(2, s);
    *x = (float8)(r0.s0, r0.s3, r0.s6, r1.s1, r1.s4, r1.s7, r2.s2, r2.s5);
    *y = (float8)(r0.s1, r0.s4, r0.s7, r1.s2, r1.s5, r2.s0, r2.s3, r2.s6);
    *z = (float8)(r0.s2, r0.s5, r1.s0, r1.s3, r1.s6, r2.s1, r2.s4, r2.s7);
    return;
  }
  float tx[8], ty[8], tz[8];
  for (uint l = 0; l < 8; l++) {
    size_t r = 3 * (size_t)(i + l < end ? i + l : end - 1);
    tx[l] = a[r], ty[l] = a[r + 1], tz[l] = a[r + 2];
  }
  *x = vload8(0, tx), *y = vload8(0, ty), *z = vload8(0, tz);
}

/* Writes the points and faces of rays [i, i + 8) below `end`, and with
 * want_records each point as one 32-byte record, for node bounds. */
inline void store8(global float *restrict pts, uint stride,
                   global uchar *restrict face,
                   global float8 *restrict records, uint want_records, uint i,
                   uint end, int8 f, const float8 *p) {
  if (want_records)
    for (uint l = 0; l < 8 && i + l < end; l++)
      records[i + l] =
          (float8)(p[0][l], p[1][l], p[2][l], p[3][l], p[4][l], 0, 0, 0);
  if (i + 8 <= end) {
#pragma unroll
    for (int k = 0; k < RT_DIMS; k++)
      vstore8(p[k], 0, pts + (size_t)k * stride + i);
    vstore8(convert_uchar8(f), 0, face + i);
  } else {
    for (uint l = 0; i + l < end; l++) {
      for (int k = 0; k < RT_DIMS; k++)
        pts[(size_t)k * stride + i + l] = p[k][l];
      face[i + l] = (uchar)f[l];
    }
  }
}

kernel void rt_classify(global const float *restrict origins,
                        global const float *restrict directions, uint n,
                        uint chunk, global float *restrict pts, uint stride,
                        global uchar *restrict face,
                        global float *partial, global uint *counters,
                        global float8 *restrict records, uint want_records,
                        uint uv_full, global float *restrict bounds,
                        global uint *restrict totals,
                        global uint *restrict offsets,
                        volatile global uint *done, uint reduce_here) {
  uint gid = get_global_id(0);
  uint begin = chunk_begin(gid, chunk, n), end = chunk_end(gid, chunk, n);
  float16 lo[RT_ROOTS * RT_DIMS], hi[RT_ROOTS * RT_DIMS];
  int16 cnt[RT_ROOTS];
#pragma unroll
  for (int i = 0; i < RT_ROOTS * RT_DIMS; i++) {
    lo[i] = (float16)INFINITY;
    hi[i] = (float16)-INFINITY;
  }
#pragma unroll
  for (int f = 0; f < RT_ROOTS; f++)
    cnt[f] = (int16)0;
  uint n_invalid = 0, first_invalid = 0, why = 0;
  const int16 lane =
      (int16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);

  /* Thirty-two rays a step, as two halves of sixteen: the per-root
   * extremes are kept sixteen lanes wide, and since the 60 of them do not
   * all fit in registers, each is loaded and stored once for both halves
   * (mixed batches' classify 0.93-0.95x against sixteen rays a step). */
  for (uint i = begin; i < end; i += 32) {
    int16 f[2], live[2];
    float16 p[2][RT_DIMS];
    for (int h = 0; h < 2; h++) {
      uint at = i + 16 * h;
      if (h == 1 && at >= end) { /* nothing left: repeat the first half */
        f[1] = f[0];
        live[1] = (int16)0;
        for (int k = 0; k < RT_DIMS; k++)
          p[1][k] = p[0][k];
        break;
      }
      float8 ox, oy, oz, dx, dy, dz, p0[RT_DIMS], p1[RT_DIMS];
      load8(origins, at, end, &ox, &oy, &oz);
      load8(directions, at, end, &dx, &dy, &dz);
      int8 f0 = classify8(ox, oy, oz, dx, dy, dz, p0);
      store8(pts, stride, face, records, want_records, at, end, f0, p0);
      /* A second group wholly past `end` repeats ray end - 1 (load8). */
      load8(origins, at + 8, end, &ox, &oy, &oz);
      load8(directions, at + 8, end, &dx, &dy, &dz);
      int8 f1 = classify8(ox, oy, oz, dx, dy, dz, p1);
      if (at + 8 < end)
        store8(pts, stride, face, records, want_records, at + 8, end, f1, p1);
      f[h] = (int16)(f0, f1);
      for (int k = 0; k < RT_DIMS; k++)
        p[h][k] = (float16)(p0[k], p1[k]);
      live[h] = lane < (int16)(int)(end - at);
    }
    if (all_set16((f[0] == (int16)f[0].s0) & (f[1] == (int16)f[0].s0)) &&
        f[0].s0 < RT_ROOTS) {
      /* Rays of one root, the common case in a coherent batch: only that
       * root's extremes move. Lanes past `end` repeat the last ray, so
       * they move nothing. */
      switch (f[0].s0) {
#define RT_ONE_ROOT(r)                                                         \
  case r:                                                                      \
    cnt[r] -= live[0] + live[1];                                               \
    for (int k = 0; k < RT_DIMS; k++) {                                        \
      lo[r * RT_DIMS + k] =                                                    \
          fmin(lo[r * RT_DIMS + k], fmin(p[0][k], p[1][k]));                   \
      hi[r * RT_DIMS + k] =                                                    \
          fmax(hi[r * RT_DIMS + k], fmax(p[0][k], p[1][k]));                   \
    }                                                                          \
    break;
        RT_ONE_ROOT(0)
        RT_ONE_ROOT(1)
        RT_ONE_ROOT(2)
        RT_ONE_ROOT(3)
        RT_ONE_ROOT(4)
        RT_ONE_ROOT(5)
#undef RT_ONE_ROOT
      }
    } else {
#pragma unroll
      for (int r = 0; r < RT_ROOTS; r++) {
        int16 m0 = f[0] == r, m1 = f[1] == r;
        cnt[r] -= (m0 & live[0]) + (m1 & live[1]);
#pragma unroll
        for (int k = 0; k < RT_DIMS; k++) {
          float16 l = lo[r * RT_DIMS + k], u = hi[r * RT_DIMS + k];
          l = select(l, p[0][k], m0 & (p[0][k] < l));
          u = select(u, p[0][k], m0 & (p[0][k] > u));
          l = select(l, p[1][k], m1 & (p[1][k] < l));
          u = select(u, p[1][k], m1 & (p[1][k] > u));
          lo[r * RT_DIMS + k] = l, hi[r * RT_DIMS + k] = u;
        }
      }
    }
    for (int h = 0; h < 2; h++) {
      int16 bad = (f[h] >= RT_ROOTS) & live[h];
      if (any_set16(bad)) {
        for (uint l = 0; l < 16; l++)
          if (bad[l]) {
            if (n_invalid == 0) {
              first_invalid = i + 16 * h + l;
              why = (uint)f[h][l] & 3u;
            }
            n_invalid++;
          }
      }
    }
  }

  global float *out = partial + (size_t)gid * RT_PARTIAL_FLOATS;
  for (int i = 0; i < RT_ROOTS * RT_DIMS; i++) {
    float8 a = fmin(lo[i].lo, lo[i].hi), b = fmax(hi[i].lo, hi[i].hi);
    float4 a4 = fmin(a.lo, a.hi), b4 = fmax(b.lo, b.hi);
    float2 a2 = fmin(a4.lo, a4.hi), b2 = fmax(b4.lo, b4.hi);
    out[i] = fmin(a2.x, a2.y);
    out[RT_ROOTS * RT_DIMS + i] = fmax(b2.x, b2.y);
  }
  global uint *c = counters + (size_t)gid * RT_COUNTERS;
  for (int r = 0; r < RT_ROOTS; r++) {
    int8 v = cnt[r].lo + cnt[r].hi;
    int4 v4 = v.lo + v.hi;
    c[r] = (uint)(v4.x + v4.y + v4.z + v4.w);
  }
  c[RT_CNT_INVALID] = n_invalid;
  c[RT_CNT_FIRST_INVALID] = first_invalid;
  c[RT_CNT_WHY] = why;
  /* With reduce_here, the last work-item to finish reduces them all
   * (stage 2): a launch and a wait of the host fewer. Each writes its
   * partials before it counts itself done, and the last reads them after.
   * OpenCL 1.2 promises no order of memory between work-groups inside a
   * launch, so only devices whose memory is the host's (a CPU) do this;
   * others launch rt_reduce_bounds. */
  if (!reduce_here)
    return;
  mem_fence(CLK_GLOBAL_MEM_FENCE);
  uint n_wi = (uint)get_global_size(0);
  if (atomic_inc(done) == n_wi - 1) {
    mem_fence(CLK_GLOBAL_MEM_FENCE);
    reduce_bounds(partial, counters, n_wi, uv_full, bounds, totals, offsets);
  }
}
