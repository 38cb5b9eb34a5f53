/* raytree-pt's stream orders (stream_natural, stream_tree) through
 * libraytree_trace (include/raytree/trace.h), and the agreement of their
 * hits with Embree's rtcIntersect1 in natural order, summed over every
 * ray of every bounce and every stream tracer. */
#ifndef PT_STREAMTRACE_H
#define PT_STREAMTRACE_H

#include <stddef.h>
#include <stdint.h>

#include "client/examples/common/mesh.h"
#include "client/examples/pt/trace.h"
#include "raytree/trace.h"

typedef struct {
  rt_trace_scene_t *scene;
  rt_trace_options_t opt; /* group size, beam, child order, threads */
  rt_trace_hit_t *thit;   /* a call's hits, before they become pt_hit_t */
  uint32_t *local;        /* a chunk's order, 0-based */
  size_t cap, lcap;
  rt_trace_agreement_t agree; /* totals over every call of pt_stream_agree */
  double build_s;             /* the scene's BVH */
} pt_tracer_t;

/* The tracer's scene from m's triangles; exits with a message on failure. */
void pt_tracer_init(pt_tracer_t *t, const demo_mesh_t *m, int threads);
void pt_tracer_free(pt_tracer_t *t);

/* Traces rays base .. base + n of s in groups of G: in stream order when
 * order is NULL, else in order[0 .. n), indices from base. Writes
 * hit[base + i]. */
void pt_stream_trace(pt_tracer_t *t, const pt_stream_t *s, size_t base,
                     size_t n, const uint32_t *order, pt_hit_t *hit);

/* order[0 .. n) - base into t->local, for pt_stream_trace. */
const uint32_t *pt_stream_local(pt_tracer_t *t, const uint32_t *order,
                                size_t base, size_t n);

/* Adds the agreement of hit with ref (Embree, the same rays) to t->agree. */
void pt_stream_agree(pt_tracer_t *t, const pt_stream_t *s, const pt_hit_t *ref,
                     const pt_hit_t *hit);

#endif
