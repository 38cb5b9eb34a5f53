/* Agreement of two tracers' hits (trace.h: rt_trace_agreement). Every
 * disagreement is re-examined in double precision against the triangles:
 * where the reported hits lie (how far from an edge, relative to the
 * coordinates' size, the scale float rounding works at) and how far apart. */
#include "client/trace/bvh.h"

#include <math.h>
#include <string.h>

typedef struct {
  double t;    /* where the ray meets the triangle's plane */
  double edge; /* how far that is from the nearest edge, over the scale */
  double out;  /* how far outside the triangle, over the scale; 0 inside */
} probe_t;

/* Ray i against triangle p in double (no bounds): t and where it crosses. */
static probe_t probe(const rt_trace_scene_t *s, const float *o, const float *d,
                     uint32_t p) {
  const uint32_t *tri = s->indices + 3 * (size_t)p;
  double v[3][3];
  for (int k = 0; k < 3; k++)
    for (int a = 0; a < 3; a++)
      v[k][a] = s->vertices[3 * (size_t)tri[k] + a];
  double e1[3], e2[3], q[3], tv[3], pv[3];
  for (int a = 0; a < 3; a++)
    e1[a] = v[1][a] - v[0][a], e2[a] = v[2][a] - v[0][a],
    tv[a] = o[a] - v[0][a];
  pv[0] = d[1] * e2[2] - d[2] * e2[1], pv[1] = d[2] * e2[0] - d[0] * e2[2];
  pv[2] = d[0] * e2[1] - d[1] * e2[0];
  double det = e1[0] * pv[0] + e1[1] * pv[1] + e1[2] * pv[2];
  probe_t r = {INFINITY, INFINITY, INFINITY};
  if (det == 0)
    return r;
  q[0] = tv[1] * e1[2] - tv[2] * e1[1], q[1] = tv[2] * e1[0] - tv[0] * e1[2];
  q[2] = tv[0] * e1[1] - tv[1] * e1[0];
  double u = (tv[0] * pv[0] + tv[1] * pv[1] + tv[2] * pv[2]) / det;
  double w = (d[0] * q[0] + d[1] * q[1] + d[2] * q[2]) / det;
  r.t = (e2[0] * q[0] + e2[1] * q[1] + e2[2] * q[2]) / det;
  double b[3] = {1 - u - w, u, w}, scale = 0;
  double len[3]; /* the edge opposite each vertex */
  for (int k = 0; k < 3; k++) {
    double l2 = 0;
    for (int a = 0; a < 3; a++) {
      double x = v[(k + 2) % 3][a] - v[(k + 1) % 3][a];
      l2 += x * x;
      scale = fmax(scale, fabs(v[k][a]));
    }
    len[k] = sqrt(l2);
  }
  double cr[3] = {e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2],
                  e1[0] * e2[1] - e1[1] * e2[0]};
  double area2 = sqrt(cr[0] * cr[0] + cr[1] * cr[1] + cr[2] * cr[2]);
  for (int a = 0; a < 3; a++)
    scale = fmax(scale, fabs((double)o[a]));
  /* b_k times the altitude onto edge k: the signed distance to it */
  double out = 0;
  for (int k = 0; k < 3; k++)
    if (len[k] > 0) {
      double dk = b[k] * area2 / len[k] / fmax(scale, 1e-30);
      r.edge = fmin(r.edge, fabs(dk));
      out = fmax(out, -dk);
    }
  r.out = out;
  return r;
}

/* |ta - tb| small against the hit's distance plus the origin's size. */
static int close_t(const float *o, const float *d, double ta, double tb,
                   double tol, double *rel) {
  double dl =
      sqrt((double)d[0] * d[0] + (double)d[1] * d[1] + (double)d[2] * d[2]);
  double om =
      fmax(fabs((double)o[0]), fmax(fabs((double)o[1]), fabs((double)o[2])));
  double r = fabs(ta - tb) * dl / (fmax(fabs(ta), fabs(tb)) * dl + om + 1e-30);
  if (rel)
    *rel = r;
  return r <= tol;
}

typedef enum { SAME, TIE, EDGE, UNEXPLAINED } verdict_t;

static verdict_t classify(const rt_trace_scene_t *s, const float *o,
                          const float *d, const rt_trace_hit_t *a,
                          const rt_trace_hit_t *b, double tol, double etol,
                          double *max_rel) {
  if (a->prim == b->prim) {
    double rel = 0;
    if (a->prim == RT_TRACE_MISS)
      return SAME;
    int ok = close_t(o, d, a->t, b->t, tol, &rel);
    *max_rel = fmax(*max_rel, rel);
    return ok ? SAME : UNEXPLAINED;
  }
  probe_t pa = {INFINITY, INFINITY, INFINITY}, pb = pa;
  if (a->prim != RT_TRACE_MISS)
    pa = probe(s, o, d, a->prim);
  if (b->prim != RT_TRACE_MISS)
    pb = probe(s, o, d, b->prim);
  /* a reported hit must lie on its triangle, at its t */
  if (a->prim != RT_TRACE_MISS &&
      (pa.out > etol || !close_t(o, d, a->t, pa.t, tol, NULL)))
    return UNEXPLAINED;
  if (b->prim != RT_TRACE_MISS &&
      (pb.out > etol || !close_t(o, d, b->t, pb.t, tol, NULL)))
    return UNEXPLAINED;
  int both = a->prim != RT_TRACE_MISS && b->prim != RT_TRACE_MISS;
  /* the nearer hit, which the other tracer passed by */
  const probe_t *near = !both ? (a->prim != RT_TRACE_MISS ? &pa : &pb)
                              : (a->t <= b->t ? &pa : &pb);
  if (near->edge <= etol)
    return EDGE;
  if (both && close_t(o, d, a->t, b->t, tol, NULL))
    return TIE;
  return UNEXPLAINED;
}

void rt_trace_agreement(const rt_trace_scene_t *s, const rt_trace_rays_t *rays,
                        const rt_trace_hit_t *a, const rt_trace_hit_t *b,
                        double rel_tol, double edge_tol,
                        rt_trace_agreement_t *out) {
  memset(out, 0, sizeof(*out));
  out->rays = rays->n;
  for (size_t i = 0; i < rays->n; i++) {
    const float *o = rays->origins + 3 * i, *d = rays->directions + 3 * i;
    switch (
        classify(s, o, d, &a[i], &b[i], rel_tol, edge_tol, &out->max_rel_t)) {
    case SAME:
      out->same_primitive++;
      break;
    case TIE:
      out->near_ties++;
      break;
    case EDGE:
      out->shared_edges++;
      break;
    default:
      out->unexplained++;
    }
  }
}
