/* The stream orders' tracing and checking (streamtrace.h). */
#include "client/examples/pt/streamtrace.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "proto/util.h"

/* t within 1e-4 of the hit's distance plus the origin's size; edges within
 * 1e-5 of the coordinates' size (docs/TRACE.md). */
#define PT_REL_TOL 1e-4
#define PT_EDGE_TOL 1e-5

static void *grow(void *p, size_t *cap, size_t n, size_t elem) {
  if (n <= *cap)
    return p;
  free(p);
  p = malloc(elem * (n ? n : 1));
  if (p == NULL) {
    fprintf(stderr, "raytree-pt: out of memory for %zu hits\n", n);
    exit(1);
  }
  *cap = n;
  return p;
}

void pt_tracer_init(pt_tracer_t *t, const demo_mesh_t *m, int threads) {
  memset(t, 0, sizeof(*t));
  rt_error_t err;
  double t0 = rt_now_s();
  if (rt_trace_scene_new(m->v, m->nv, m->tri, m->nt, &t->scene, &err) !=
      RT_EOK) {
    fprintf(stderr, "raytree-pt: the stream tracer's scene: %s\n", err.msg);
    exit(1);
  }
  t->build_s = rt_now_s() - t0;
  rt_trace_options_default(&t->opt);
  t->opt.threads = threads;
}

void pt_tracer_free(pt_tracer_t *t) {
  rt_trace_scene_free(t->scene);
  free(t->thit);
  free(t->local);
  memset(t, 0, sizeof(*t));
}

void pt_stream_trace(pt_tracer_t *t, const pt_stream_t *s, size_t base,
                     size_t n, const uint32_t *order, pt_hit_t *hit) {
  size_t cap = t->cap;
  t->thit = grow(t->thit, &cap, n, sizeof(rt_trace_hit_t));
  t->cap = cap;
  rt_trace_rays_t rays = {s->o + 3 * base, s->d + 3 * base, NULL, NULL, n};
  rt_trace_options_t opt = t->opt;
  rt_trace_stats_t st;
  opt.order = order;
  opt.stats = getenv("PT_STREAM_STATS") ? &st : NULL;
  rt_error_t err;
  if (rt_trace_intersect(t->scene, &rays, &opt, t->thit, &err) != RT_EOK) {
    fprintf(stderr, "raytree-pt: the stream tracer: %s\n", err.msg);
    exit(1);
  }
  if (opt.stats) /* for tuning: what a ray costs in boxes and triangles */
    fprintf(stderr,
            "stream %s n %zu: box tests/ray %.2f (rays/visit %.1f) "
            "leaf tests/ray %.2f (rays/leaf %.1f) single rays/ray %.2f "
            "beam culls/visit %.2f\n",
            order ? "tree" : "natural", n, (double)st.box_tests / n,
            (double)st.box_tests / st.node_visits, (double)st.triangle_rays / n,
            (double)st.triangle_rays / st.leaf_visits,
            (double)st.single_rays / n, (double)st.beam_culls / st.node_visits);
  for (size_t i = 0; i < n; i++)
    hit[base + i] = (pt_hit_t){t->thit[i].prim, t->thit[i].t};
}

const uint32_t *pt_stream_local(pt_tracer_t *t, const uint32_t *order,
                                size_t base, size_t n) {
  t->local = grow(t->local, &t->lcap, n, sizeof(uint32_t));
  for (size_t i = 0; i < n; i++)
    t->local[i] = order[i] - (uint32_t)base;
  return t->local;
}

/* PT_STREAM_DEBUG=1: each unexplained ray, exactly, to stderr. */
static void print_unexplained(const pt_tracer_t *t, const pt_stream_t *s,
                              const rt_trace_hit_t *a,
                              const rt_trace_hit_t *b) {
  for (size_t i = 0; i < s->n; i++) {
    rt_trace_rays_t one = {s->o + 3 * i, s->d + 3 * i, NULL, NULL, 1};
    rt_trace_agreement_t g;
    rt_trace_agreement(t->scene, &one, a + i, b + i, PT_REL_TOL, PT_EDGE_TOL,
                       &g);
    const float *o = s->o + 3 * i, *d = s->d + 3 * i;
    if (g.unexplained)
      fprintf(stderr,
              "ray %zu o %a %a %a d %a %a %a: stream %u %a, Embree "
              "%u %a\n",
              i, o[0], o[1], o[2], d[0], d[1], d[2], a[i].prim, a[i].t,
              b[i].prim, b[i].t);
  }
}

void pt_stream_agree(pt_tracer_t *t, const pt_stream_t *s, const pt_hit_t *ref,
                     const pt_hit_t *hit) {
  rt_trace_hit_t *a = malloc(sizeof(*a) * (s->n + 1));
  rt_trace_hit_t *b = malloc(sizeof(*b) * (s->n + 1));
  if (a == NULL || b == NULL) {
    fprintf(stderr, "raytree-pt: out of memory checking %zu hits\n", s->n);
    exit(1);
  }
  for (size_t i = 0; i < s->n; i++) {
    a[i] = (rt_trace_hit_t){hit[i].prim, hit[i].t, 0, 0};
    b[i] = (rt_trace_hit_t){ref[i].prim, ref[i].t, 0, 0};
  }
  rt_trace_rays_t rays = {s->o, s->d, NULL, NULL, s->n};
  rt_trace_agreement_t ag;
  rt_trace_agreement(t->scene, &rays, a, b, PT_REL_TOL, PT_EDGE_TOL, &ag);
  t->agree.rays += ag.rays, t->agree.same_primitive += ag.same_primitive;
  t->agree.near_ties += ag.near_ties, t->agree.shared_edges += ag.shared_edges;
  t->agree.unexplained += ag.unexplained;
  if (ag.unexplained && getenv("PT_STREAM_DEBUG"))
    print_unexplained(t, s, a, b);
  if (ag.max_rel_t > t->agree.max_rel_t)
    t->agree.max_rel_t = ag.max_rel_t;
  free(a);
  free(b);
}
