/* Beam culling (stream.h): a group whose rays share a dominant axis k is a
 * beam; a child box is ruled out for the whole group when, over the s
 * range in which any ray of the beam can be inside the box's slab along k,
 * the beam's footprint on another axis misses the box. Interval
 * arithmetic, widened by eps, so a box any ray enters is never lost. */
#include "client/trace/stream.h"

#include <math.h>

/* mn / mx are calls at -O2 (NaN rules); these are not, and the
 * beam's numbers are finite where it is on. */
static inline float mn(float a, float b) {
  return a < b ? a : b;
}
static inline float mx(float a, float b) {
  return a > b ? a : b;
}

static int dominant(const float *d) {
  float x = fabsf(d[0]), y = fabsf(d[1]), z = fabsf(d[2]);
  return x >= y ? (x >= z ? 0 : 2) : (y >= z ? 1 : 2);
}

/* Adds ray i to the beam; 0 when it breaks the shared axis. */
static int beam_add(tr_beam_t *b, const rt_trace_rays_t *rays, uint32_t i,
                    int first) {
  const float *o = rays->origins + 3 * (size_t)i;
  const float *d = rays->directions + 3 * (size_t)i;
  int k = dominant(d);
  float sign = d[k] < 0 ? -1.0f : 1.0f;
  if (d[k] == 0.0f || (!first && (k != b->k || sign != b->sign)))
    return 0;
  float tn = rays->tnear ? rays->tnear[i] : 0.0f;
  float tf = rays->tfar ? rays->tfar[i] : INFINITY;
  float len = fabsf(d[k]);
  if (first) {
    b->k = k, b->sign = sign;
    b->s_lo = INFINITY, b->s_hi = -INFINITY;
    for (int a = 0; a < 3; a++)
      b->olo[a] = b->alo[a] = INFINITY, b->ohi[a] = b->ahi[a] = -INFINITY;
  }
  for (int a = 0; a < 3; a++) {
    b->olo[a] = mn(b->olo[a], o[a]), b->ohi[a] = mx(b->ohi[a], o[a]);
    float s = d[a] / len;
    b->alo[a] = mn(b->alo[a], s), b->ahi[a] = mx(b->ahi[a], s);
  }
  b->s_lo = mn(b->s_lo, tn * len), b->s_hi = mx(b->s_hi, tf * len);
  return 1;
}

void tr_beam_make(tr_beam_t *b, const rt_trace_rays_t *rays,
                  const uint32_t *order, size_t begin, uint32_t n,
                  const rt_trace_scene_t *scene) {
  b->on = 0;
  for (uint32_t k = 0; k < n; k++) {
    uint32_t i = order ? order[begin + k] : (uint32_t)(begin + k);
    if (!beam_add(b, rays, i, k == 0))
      return;
  }
  float ext = 0;
  for (int a = 0; a < 3; a++) {
    ext = mx(ext, fabsf(scene->lo[a]));
    ext = mx(ext, fabsf(scene->hi[a]));
    ext = mx(ext, mx(fabsf(b->olo[a]), fabsf(b->ohi[a])));
  }
  b->eps = ext * 0x1p-16f; /* far wider than any rounding below */
  b->on = n > 0 && isfinite(b->s_lo) && !(b->s_lo != b->s_lo);
  for (int a = 0; a < 3; a++)
    b->on = b->on && isfinite(b->olo[a]) && isfinite(b->ohi[a]) &&
            isfinite(b->alo[a]) && isfinite(b->ahi[a]);
}

/* [lo, hi] * [alo, ahi], the hull of the four products. */
static void interval_mul(float lo, float hi, float alo, float ahi, float *rlo,
                         float *rhi) {
  float p0 = lo * alo, p1 = lo * ahi, p2 = hi * alo, p3 = hi * ahi;
  *rlo = mn(mn(p0, p1), mn(p2, p3));
  *rhi = mx(mx(p0, p1), mx(p2, p3));
}

static int beam_enters(const tr_beam_t *b, const float lo[3],
                       const float hi[3]) {
  int k = b->k;
  float s0, s1; /* s where some ray's k coordinate lies in [lo_k, hi_k] */
  if (b->sign > 0)
    s0 = lo[k] - b->ohi[k], s1 = hi[k] - b->olo[k];
  else
    s0 = b->olo[k] - hi[k], s1 = b->ohi[k] - lo[k];
  s0 = mx(s0 - b->eps, b->s_lo), s1 = mn(s1 + b->eps, b->s_hi);
  if (s0 > s1)
    return 0;
  for (int a = 0; a < 3; a++) {
    if (a == k)
      continue;
    float plo, phi;
    interval_mul(s0, s1, b->alo[a], b->ahi[a], &plo, &phi);
    if (b->olo[a] + plo > hi[a] + b->eps || b->ohi[a] + phi < lo[a] - b->eps)
      return 0;
  }
  return 1;
}

unsigned tr_beam_cull(const tr_beam_t *b, const tr_node_t *nd) {
  unsigned keep = 0;
  for (int j = 0; j < TR_W; j++) {
    if (nd->child[j] == TR_EMPTY)
      continue;
    float lo[3] = {nd->lo[0][j], nd->lo[1][j], nd->lo[2][j]};
    float hi[3] = {nd->hi[0][j], nd->hi[1][j], nd->hi[2][j]};
    keep |= (unsigned)beam_enters(b, lo, hi) << j;
  }
  return keep;
}
