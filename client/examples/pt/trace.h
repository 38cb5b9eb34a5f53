/* A wavefront's ray stream and the two ways raytree-pt traces it through
 * Embree 3: one ray at a time, or in groups of rays cut into packets of
 * 16. Both write each ray's closest hit by its index in the stream, so the
 * order of tracing can change the time but never the answer. */
#ifndef PT_TRACE_H
#define PT_TRACE_H

#include <stddef.h>
#include <stdint.h>

#include <embree3/rtcore.h>

/* The rays of one bounce, in the order the wavefront made them. */
typedef struct {
  size_t n, cap;  /* rays, room for */
  float *o, *d;   /* origins, directions: n x 3 floats each */
  uint32_t *path; /* the path each ray extends: pixel * spp + sample */
} pt_stream_t;

#define PT_MISS 0xffffffffu

/* The closest hit of one ray. */
typedef struct {
  uint32_t prim; /* triangle index, PT_MISS when the ray hit nothing */
  float t;       /* distance along d, in units of |d| */
} pt_hit_t;

/* Makes room for n rays; exits with a message when memory runs out. */
void pt_stream_reserve(pt_stream_t *s, size_t n);
void pt_stream_free(pt_stream_t *s);

/* Traces rays order[0 .. n) (the rays 0 .. n-1 when order is NULL) one at
 * a time with rtcIntersect1, split over `threads` threads, into hit[]. */
void pt_trace_single(RTCScene scene, const pt_stream_t *s,
                     const uint32_t *order, size_t n, pt_hit_t *hit,
                     int threads);

/* Traces each group g in [0, n_groups), the rays order[start[g] ..
 * start[g] + count[g]), in rtcIntersect16 packets (the last one masked),
 * groups split over `threads` threads, into hit[]. */
void pt_trace_groups(RTCScene scene, const pt_stream_t *s,
                     const uint32_t *order, const uint32_t *start,
                     const uint32_t *count, size_t n_groups, pt_hit_t *hit,
                     int threads);

/* The same groups, each one rtcIntersect1M call flagged coherent. */
void pt_trace_streams(RTCScene scene, const pt_stream_t *s,
                      const uint32_t *order, const uint32_t *start,
                      const uint32_t *count, size_t n_groups, pt_hit_t *hit,
                      int threads);

#endif
