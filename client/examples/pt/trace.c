/* Tracing a stream (trace.h). Threads take contiguous slices of the work,
 * so a thread's rays keep the coherence the order gave them. */
#include "client/examples/pt/trace.h"

#include <math.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

void pt_stream_reserve(pt_stream_t *s, size_t n) {
  if (n <= s->cap)
    return;
  s->o = realloc(s->o, 12 * n);
  s->d = realloc(s->d, 12 * n);
  s->path = realloc(s->path, 4 * n);
  if (s->o == NULL || s->d == NULL || s->path == NULL) {
    fprintf(stderr, "raytree-pt: out of memory for %zu rays\n", n);
    exit(1);
  }
  s->cap = n;
}

void pt_stream_free(pt_stream_t *s) {
  free(s->o);
  free(s->d);
  free(s->path);
  memset(s, 0, sizeof(*s));
}

/* One thread's share of a trace call. */
typedef struct {
  RTCScene scene;
  const pt_stream_t *s;
  const uint32_t *order, *start, *count; /* start, count: groups only */
  size_t begin, end;                     /* rays or groups */
  pt_hit_t *hit;
} slice_t;

static void *single_slice(void *arg) {
  const slice_t *w = arg;
  struct RTCIntersectContext ctx;
  rtcInitIntersectContext(&ctx);
  for (size_t k = w->begin; k < w->end; k++) {
    size_t i = w->order ? w->order[k] : k;
    const float *o = w->s->o + 3 * i, *d = w->s->d + 3 * i;
    struct RTCRayHit rh;
    rh.ray.org_x = o[0], rh.ray.org_y = o[1], rh.ray.org_z = o[2];
    rh.ray.dir_x = d[0], rh.ray.dir_y = d[1], rh.ray.dir_z = d[2];
    rh.ray.tnear = 0, rh.ray.tfar = INFINITY, rh.ray.time = 0;
    rh.ray.mask = 0xffffffff, rh.ray.id = 0, rh.ray.flags = 0;
    rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
    rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
    rtcIntersect1(w->scene, &ctx, &rh);
    w->hit[i].prim =
        rh.hit.geomID == RTC_INVALID_GEOMETRY_ID ? PT_MISS : rh.hit.primID;
    w->hit[i].t = rh.ray.tfar;
  }
  return NULL;
}

static void *groups_slice(void *arg) {
  const slice_t *w = arg;
  struct RTCIntersectContext ctx;
  rtcInitIntersectContext(&ctx);
  struct RTCRayHit16 p;
  int valid[16];
  uint32_t idx[16];
  for (size_t g = w->begin; g < w->end; g++)
    for (uint32_t at = 0; at < w->count[g]; at += 16) {
      uint32_t lanes = w->count[g] - at < 16 ? w->count[g] - at : 16;
      for (uint32_t l = 0; l < 16; l++) {
        /* masked lanes repeat the first ray, so every lane is finite */
        size_t k = (size_t)w->start[g] + at + (l < lanes ? l : 0);
        uint32_t i = w->order ? w->order[k] : (uint32_t)k;
        const float *o = w->s->o + 3 * (size_t)i, *d = w->s->d + 3 * (size_t)i;
        idx[l] = i;
        valid[l] = l < lanes ? -1 : 0;
        p.ray.org_x[l] = o[0], p.ray.org_y[l] = o[1], p.ray.org_z[l] = o[2];
        p.ray.dir_x[l] = d[0], p.ray.dir_y[l] = d[1], p.ray.dir_z[l] = d[2];
        p.ray.tnear[l] = 0, p.ray.tfar[l] = INFINITY, p.ray.time[l] = 0;
        p.ray.mask[l] = 0xffffffff, p.ray.id[l] = 0, p.ray.flags[l] = 0;
        p.hit.geomID[l] = RTC_INVALID_GEOMETRY_ID;
        p.hit.instID[0][l] = RTC_INVALID_GEOMETRY_ID;
      }
      rtcIntersect16(valid, w->scene, &ctx, &p);
      for (uint32_t l = 0; l < lanes; l++) {
        w->hit[idx[l]].prim = p.hit.geomID[l] == RTC_INVALID_GEOMETRY_ID
                                  ? PT_MISS
                                  : p.hit.primID[l];
        w->hit[idx[l]].t = p.ray.tfar[l];
      }
    }
  return NULL;
}

/* Each group through rtcIntersect1M as one coherent stream: Embree 3
 * repacks the stream into packets by direction octant itself. */
static void *stream_slice(void *arg) {
  const slice_t *w = arg;
  struct RTCIntersectContext ctx;
  rtcInitIntersectContext(&ctx);
  ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_COHERENT;
  size_t cap = 0;
  struct RTCRayHit *rh = NULL;
  for (size_t g = w->begin; g < w->end; g++) {
    uint32_t c = w->count[g];
    if (c > cap) {
      free(rh);
      cap = c;
      rh = aligned_alloc(64, (sizeof(*rh) * cap + 63) / 64 * 64);
      if (rh == NULL) {
        fprintf(stderr, "raytree-pt: out of memory for a stream\n");
        exit(1);
      }
    }
    for (uint32_t r = 0; r < c; r++) {
      size_t k = (size_t)w->start[g] + r;
      size_t i = w->order ? w->order[k] : k;
      const float *o = w->s->o + 3 * i, *d = w->s->d + 3 * i;
      rh[r].ray.org_x = o[0], rh[r].ray.org_y = o[1], rh[r].ray.org_z = o[2];
      rh[r].ray.dir_x = d[0], rh[r].ray.dir_y = d[1], rh[r].ray.dir_z = d[2];
      rh[r].ray.tnear = 0, rh[r].ray.tfar = INFINITY, rh[r].ray.time = 0;
      rh[r].ray.mask = 0xffffffff, rh[r].ray.id = r, rh[r].ray.flags = 0;
      rh[r].hit.geomID = RTC_INVALID_GEOMETRY_ID;
      rh[r].hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
    }
    rtcIntersect1M(w->scene, &ctx, rh, c, sizeof(*rh));
    for (uint32_t r = 0; r < c; r++) {
      size_t k = (size_t)w->start[g] + r;
      size_t i = w->order ? w->order[k] : k;
      w->hit[i].prim = rh[r].hit.geomID == RTC_INVALID_GEOMETRY_ID
                           ? PT_MISS
                           : rh[r].hit.primID;
      w->hit[i].t = rh[r].ray.tfar;
    }
  }
  free(rh);
  return NULL;
}

/* Runs fn over [0, n) cut into `threads` slices; the calling thread takes
 * the first. */
static void run_slices(void *(*fn)(void *), slice_t proto, size_t n,
                       int threads) {
  if (threads < 1)
    threads = 1;
  slice_t w[64];
  pthread_t tid[64];
  int joined[64] = {0}; /* 1: a thread of its own ran slice j */
  if (threads > 64)
    threads = 64;
  for (int j = 0; j < threads; j++) {
    w[j] = proto;
    w[j].begin = n * (size_t)j / (size_t)threads;
    w[j].end = n * (size_t)(j + 1) / (size_t)threads;
  }
  for (int j = 1; j < threads; j++)
    joined[j] = pthread_create(&tid[j], NULL, fn, &w[j]) == 0;
  fn(&w[0]);
  for (int j = 1; j < threads; j++)
    if (joined[j])
      pthread_join(tid[j], NULL);
    else
      fn(&w[j]); /* no thread could start: do its share here */
}

void pt_trace_single(RTCScene scene, const pt_stream_t *s,
                     const uint32_t *order, size_t n, pt_hit_t *hit,
                     int threads) {
  slice_t w = {scene, s, order, NULL, NULL, 0, 0, hit};
  run_slices(single_slice, w, n, threads);
}

void pt_trace_groups(RTCScene scene, const pt_stream_t *s,
                     const uint32_t *order, const uint32_t *start,
                     const uint32_t *count, size_t n_groups, pt_hit_t *hit,
                     int threads) {
  slice_t w = {scene, s, order, start, count, 0, 0, hit};
  run_slices(groups_slice, w, n_groups, threads);
}

void pt_trace_streams(RTCScene scene, const pt_stream_t *s,
                      const uint32_t *order, const uint32_t *start,
                      const uint32_t *count, size_t n_groups, pt_hit_t *hit,
                      int threads) {
  slice_t w = {scene, s, order, start, count, 0, 0, hit};
  run_slices(stream_slice, w, n_groups, threads);
}
