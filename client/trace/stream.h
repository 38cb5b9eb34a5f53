/* The state stream traversal keeps: a call's job, shared by its threads,
 * and each thread's workspace for one group; and the group's beam
 * (beam.c). Private to client/trace. */
#ifndef RT_TRACE_STREAM_H
#define RT_TRACE_STREAM_H

#include <pthread.h>
#include <stdatomic.h>
#include <stddef.h>
#include <stdint.h>

#include "client/trace/bvh.h"
#include "client/trace/kernels.h"

/* A group's beam: every ray is o + s (a_x, a_y, a_z), s >= s_lo, with
 * a_k = sign (its dominant axis k, shared by the group), o in [olo, ohi]
 * and the other a in [alo, ahi]. on = 0 when the group has no shared
 * dominant axis (then nothing is culled). */
typedef struct {
  int on, k;
  float sign;
  float olo[3], ohi[3], alo[3], ahi[3];
  float s_lo, s_hi; /* the rays' [tnear, tfar] times |d_k|, hull */
  float eps;        /* slack: boxes nearer than this are kept */
} tr_beam_t;

/* The beam of rays order[begin .. begin + n) (NULL order: begin ..). */
void tr_beam_make(tr_beam_t *b, const rt_trace_rays_t *rays,
                  const uint32_t *order, size_t begin, uint32_t n,
                  const rt_trace_scene_t *scene);

/* The children of nd the beam may enter, as a bit mask. */
unsigned tr_beam_cull(const tr_beam_t *b, const tr_node_t *nd);

typedef struct {
  int32_t ref;
  uint32_t off, cnt; /* the active list: idx[off .. off + cnt) */
  uint32_t level;    /* the list's level: its node's depth in the BVH */
} tr_entry_t;

typedef struct {
  uint32_t n; /* rays in the group */
  tr_nray_t *nr;
  tr_lray_t *lr;
  rt_trace_hit_t *hit;
  uint32_t *id;    /* slot -> ray index */
  uint32_t stride; /* G + TR_SLACK */
  uint8_t *masks;  /* a node's rays' child masks, G + TR_SLACK */
  /* The active lists, a region of TR_W lists of stride a BVH level: a
   * node of level L writes its children's lists into region L + 1, where
   * they stay until their subtrees are done (DFS: the next node of level
   * L + 1 to write there is a sibling's child, after them). No copies. */
  uint16_t *idx;
  size_t idx_levels; /* regions allocated */
  tr_entry_t *stk;
  size_t stk_cap;
  float dir[3]; /* the group's children order: nearest first along it */
  int axis;     /* or, >= 0, the nodes' stored order along this direction */
  tr_beam_t beam;
  rt_trace_stats_t stats;
} tr_ws_t;

typedef struct {
  const rt_trace_scene_t *scene;
  const rt_trace_rays_t *rays;
  const rt_trace_options_t *opt;
  const tr_kernels_t *k;
  rt_trace_hit_t *hit; /* closest hit, or */
  uint8_t *occluded;   /* any hit */
  int any;
  uint32_t single_max; /* lists this short go one ray at a time */
  atomic_size_t next;  /* the next group to take */
  atomic_int failed;
  pthread_mutex_t lock;
  rt_trace_stats_t stats;
} tr_job_t;

#endif
