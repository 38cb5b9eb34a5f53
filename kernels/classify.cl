/* Stage 1: classification (SPEC section 2). Each work-item takes a
 * contiguous chunk of rays, writes their 5D points (structure of arrays,
 * `stride` floats apart) and face bytes, and keeps private per-root minima,
 * maxima and counts that stage 2 reduces. */

inline float positive_zero(float x) { return x == 0.0f ? 0.0f : x; }

kernel void rt_classify(global const float *restrict origins,
                        global const float *restrict directions, uint n,
                        uint chunk, global float *restrict pts, uint stride,
                        global uchar *restrict face,
                        global float *restrict partial,
                        global uint *restrict counters) {
  uint gid = get_global_id(0);
  uint begin = chunk_begin(gid, chunk, n), end = chunk_end(gid, chunk, n);
  float lo[RT_ROOTS * RT_DIMS], hi[RT_ROOTS * RT_DIMS];
  uint cnt[RT_ROOTS];
  for (int i = 0; i < RT_ROOTS * RT_DIMS; i++) {
    lo[i] = INFINITY;
    hi[i] = -INFINITY;
  }
  for (int f = 0; f < RT_ROOTS; f++)
    cnt[f] = 0;
  uint n_invalid = 0, first_invalid = 0, why = 0;

  for (uint i = begin; i < end; i++) {
    float ox = origins[3 * (size_t)i], oy = origins[3 * (size_t)i + 1],
          oz = origins[3 * (size_t)i + 2];
    float dx = directions[3 * (size_t)i], dy = directions[3 * (size_t)i + 1],
          dz = directions[3 * (size_t)i + 2];
    float ax = fabs(dx), ay = fabs(dy), az = fabs(dz);
    uint status = 0;
    if (!(isfinite(ox) && isfinite(oy) && isfinite(oz)))
      status = 1;
    else if (!(isfinite(dx) && isfinite(dy) && isfinite(dz)))
      status = 2;
    else if (ax == 0.0f && ay == 0.0f && az == 0.0f)
      status = 3;
    if (status != 0) {
      if (n_invalid == 0) {
        first_invalid = i;
        why = status;
      }
      n_invalid++;
      face[i] = (uchar)(RT_FACE_INVALID | status);
      continue;
    }
    /* Major axis, ties to the lowest index; then u, v over the others. */
    uint a = 0;
    float am = ax, db = dy, dc = dz, da = dx;
    if (ay > am) {
      a = 1;
      am = ay;
      da = dy;
      db = dz;
      dc = dx;
    }
    if (az > am) {
      a = 2;
      am = az;
      da = dz;
      db = dx;
      dc = dy;
    }
    float u = positive_zero((float)((double)db / (double)am));
    float v = positive_zero((float)((double)dc / (double)am));
    uint f = 2 * a + (da > 0.0f ? 1 : 0);
    float p[RT_DIMS] = {positive_zero(ox), positive_zero(oy), positive_zero(oz),
                        u, v};
    for (int k = 0; k < RT_DIMS; k++) {
      pts[(size_t)k * stride + i] = p[k];
      lo[f * RT_DIMS + k] = fmin(lo[f * RT_DIMS + k], p[k]);
      hi[f * RT_DIMS + k] = fmax(hi[f * RT_DIMS + k], p[k]);
    }
    face[i] = (uchar)f;
    cnt[f]++;
  }

  global float *out = partial + (size_t)gid * RT_PARTIAL_FLOATS;
  for (int i = 0; i < RT_ROOTS * RT_DIMS; i++) {
    out[i] = lo[i];
    out[RT_ROOTS * RT_DIMS + i] = hi[i];
  }
  global uint *c = counters + (size_t)gid * RT_COUNTERS;
  for (int f = 0; f < RT_ROOTS; f++)
    c[f] = cnt[f];
  c[6] = n_invalid;
  c[7] = first_invalid;
  c[8] = why;
}
