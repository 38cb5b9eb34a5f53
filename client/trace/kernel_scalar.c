/* The plain C kernels (kernels.h): any CPU, and the AVX2 kernels' twin in
 * the tests. The box test rounds twice where AVX2 fuses; the slack covers
 * both. The triangle test is the same arithmetic, so the same hits. */
#include "client/trace/kernels.h"

#include <math.h>

/* Ray p against child j of nd: 1 when it enters within [tn, tf]; *d its
 * entry distance. */
static int box(const tr_node_t *nd, int j, const tr_nray_t *p, float *d) {
  float x0 = nd->lo[0][j] * p->ix - p->oix, x1 = nd->hi[0][j] * p->ix - p->oix;
  float y0 = nd->lo[1][j] * p->iy - p->oiy, y1 = nd->hi[1][j] * p->iy - p->oiy;
  float z0 = nd->lo[2][j] * p->iz - p->oiz, z1 = nd->hi[2][j] * p->iz - p->oiz;
  float lo =
      fmaxf(fmaxf(fminf(x0, x1), fminf(y0, y1)), fmaxf(fminf(z0, z1), p->tn));
  float hi =
      fminf(fminf(fmaxf(x0, x1), fmaxf(y0, y1)), fminf(fmaxf(z0, z1), p->tf));
  *d = lo;
  return lo <= hi + fabsf(hi) * TR_BOX_EPS;
}

static void node_scalar(const tr_node_t *nd, const tr_nray_t *r,
                        const uint16_t *act, uint32_t m, unsigned live,
                        uint8_t *masks, uint16_t *out, uint32_t cap,
                        uint32_t cnt[TR_W]) {
  (void)masks;
  for (int j = 0; j < TR_W; j++)
    cnt[j] = 0;
  for (uint32_t k = 0; k < m; k++)
    for (int j = 0; j < TR_W; j++) {
      float d;
      if (live >> j & 1 && box(nd, j, r + act[k], &d))
        out[j * cap + cnt[j]++] = act[k];
    }
}

/* One ray against one triangle, Woop et al. 2013. Returns t, or NAN. */
static float triangle(const tr_leaf_t *lf, int j, const tr_lray_t *q, float tn,
                      float tf, float *bu, float *bv) {
  int kx = q->k[0], ky = q->k[1], kz = q->k[2];
  float ax = tr_leaf_coord(lf, 0, kx)[j] - q->o[kx],
        ay = tr_leaf_coord(lf, 0, ky)[j] - q->o[ky];
  float az = tr_leaf_coord(lf, 0, kz)[j] - q->o[kz];
  float bx = tr_leaf_coord(lf, 1, kx)[j] - q->o[kx],
        by = tr_leaf_coord(lf, 1, ky)[j] - q->o[ky];
  float bz = tr_leaf_coord(lf, 1, kz)[j] - q->o[kz];
  float cx = tr_leaf_coord(lf, 2, kx)[j] - q->o[kx],
        cy = tr_leaf_coord(lf, 2, ky)[j] - q->o[ky];
  float cz = tr_leaf_coord(lf, 2, kz)[j] - q->o[kz];
  ax -= q->sx * az, ay -= q->sy * az;
  bx -= q->sx * bz, by -= q->sy * bz;
  cx -= q->sx * cz, cy -= q->sy * cz;
  float u = cx * by - cy * bx, v = ax * cy - ay * cx, w = bx * ay - by * ax;
  if (u == 0.0f || v == 0.0f || w == 0.0f)
    tr_edges_double(ax, ay, bx, by, cx, cy, &u, &v, &w);
  if ((u < 0 || v < 0 || w < 0) && (u > 0 || v > 0 || w > 0))
    return NAN;
  float det = u + v + w;
  if (det == 0.0f)
    return NAN;
  float t = (u * (q->sz * az) + v * (q->sz * bz) + w * (q->sz * cz)) / det;
  if (!(t > tn && t < tf))
    return NAN;
  *bu = v / det, *bv = w / det;
  return t;
}

static void leaf_scalar(const tr_leaf_t *lf, tr_nray_t *r, const tr_lray_t *l,
                        const uint16_t *act, uint32_t m, rt_trace_hit_t *hit,
                        int any) {
  for (uint32_t k = 0; k < m; k++) {
    uint32_t a = act[k];
    tr_nray_t *p = r + a;
    for (uint32_t j = 0; j < lf->n && p->tf >= p->tn; j++) {
      float u, v, t = triangle(lf, (int)j, l + a, p->tn, p->tf, &u, &v);
      if (t != t)
        continue;
      hit[a] = (rt_trace_hit_t){lf->prim[j], t, u, v};
      p->tf = any ? -INFINITY : t;
    }
  }
}

/* One ray through the subtree at ref, children nearest first by its own
 * entry distance (kernels.h). */
static void single_one(const rt_trace_scene_t *sc, int32_t ref, tr_nray_t *r,
                       const tr_lray_t *l, uint16_t a, rt_trace_hit_t *hit,
                       int any) {
  int32_t stack[TR_STACK];
  int depth = 0;
  tr_nray_t *p = r + a;
  stack[depth++] = ref;
  while (depth > 0 && p->tf >= p->tn) {
    ref = stack[--depth];
    if (TR_IS_LEAF(ref)) {
      leaf_scalar(TR_LEAF_AT(sc, ref), r, l, &a, 1, hit, any);
      continue;
    }
    const tr_node_t *nd = &sc->nodes[ref];
    float key[TR_W];
    int base = depth;
    for (int j = 0; j < TR_W; j++) {
      float d;
      if (!(nd->live >> j & 1) || !box(nd, j, p, &d))
        continue;
      int at = depth++ - base;
      while (at > 0 && key[at - 1] < d)
        key[at] = key[at - 1], stack[base + at] = stack[base + at - 1], at--;
      key[at] = d, stack[base + at] = nd->child[j];
    }
  }
}

static void single_scalar(const rt_trace_scene_t *sc, int32_t ref, tr_nray_t *r,
                          const tr_lray_t *l, const uint16_t *act, uint32_t m,
                          rt_trace_hit_t *hit, int any) {
  for (uint32_t k = 0; k < m; k++)
    single_one(sc, ref, r, l, act[k], hit, any);
}

const tr_kernels_t tr_kernels_scalar = {node_scalar, leaf_scalar, NULL,
                                        single_scalar};
