/* The inner loops of stream traversal, one implementation an ISA: test a
 * node's 8 child boxes against a list of active rays and compact the
 * survivors per child; test a leaf's triangles against a list of rays and
 * keep each ray's closest (or any) hit; gather a group's rays; take a few
 * rays on alone. Private to client/trace. */
#ifndef RT_TRACE_KERNELS_H
#define RT_TRACE_KERNELS_H

#include <stdint.h>

#include "client/trace/bvh.h"

/* What a box test reads of a ray, in one 32-byte line: inverse direction,
 * origin times it, and the ray's interval. tf shrinks as hits are found;
 * -inf marks a ray that is done (any hit found, or invalid). */
typedef struct {
  float ix, iy, iz, tn;
  float oix, oiy, oiz, tf;
} __attribute__((aligned(32))) tr_nray_t;

/* What a triangle test reads: the origin and Woop's shear for the ray's
 * axes k = (kx, ky, kz), kz its dominant one. */
typedef struct {
  float o[3];
  float sx, sy, sz;
  uint8_t k[4];
  float pad;
} __attribute__((aligned(32))) tr_lray_t;

/* Box slack: tmax is widened by |tmax| 2^-20 so rounding never loses a box
 * a ray touches (Ize 2013 needs 1 + 2 gamma(3) relative; this is wider),
 * by its magnitude so that it widens for a negative tmax too (a tnear < 0
 * puts whole boxes behind the origin). */
#define TR_BOX_EPS 0x1p-20f

typedef struct {
  /* For each act[0 .. m), appends it to out + j * stride for every child
   * j in live (a bit mask) whose box it enters within [tn, tf]; cnt[j] =
   * the lengths. masks: m + 8 bytes of room. act must be readable to
   * m + 7, and each list writable to cnt[j] + 7 (the stride's slack). */
  void (*node)(const tr_node_t *nd, const tr_nray_t *r, const uint16_t *act,
               uint32_t m, unsigned live, uint8_t *masks, uint16_t *out,
               uint32_t stride, uint32_t cnt[TR_W]);
  /* Tests every ray of act[0 .. m) against the leaf: a closer hit goes to
   * hit[a] and shrinks r[a].tf; with any, the first hit ends the ray. */
  void (*leaf)(const tr_leaf_t *lf, tr_nray_t *r, const tr_lray_t *l,
               const uint16_t *act, uint32_t m, rt_trace_hit_t *hit, int any);
  /* Rays order[begin + k] (NULL order: begin + k) into slots k of nr, lr,
   * hit and id, 8 at a time, exactly as stream.c's gather_ray does one,
   * adding to sum in the same order: returns how many it did (a multiple
   * of 8; the rest are gather_ray's). NULL: gather_ray does them all. */
  uint32_t (*gather8)(const rt_trace_rays_t *rays, const uint32_t *order,
                      size_t begin, uint32_t n, tr_nray_t *nr, tr_lray_t *lr,
                      rt_trace_hit_t *hit, uint32_t *id, float sum[3]);
  /* Each ray of act[0 .. m) on its own through the subtree at ref
   * (nearest child first by its own distance). */
  void (*single)(const rt_trace_scene_t *sc, int32_t ref, tr_nray_t *r,
                 const tr_lray_t *l, const uint16_t *act, uint32_t m,
                 rt_trace_hit_t *hit, int any);
} tr_kernels_t;

#define TR_STACK 512 /* a single ray's stack: depth 48 x 7 pushes, and more */

extern const tr_kernels_t tr_kernels_scalar;
extern const tr_kernels_t tr_kernels_avx2;
void tr_kernels_avx2_init(void); /* its tables, once, before any use */

#define TR_SLACK 8 /* list slack for the 8-wide stores and loads */

/* Woop's edge functions of one lane again in double, where the float ones
 * came out zero (an edge or vertex through the ray, or underflow). */
static inline void tr_edges_double(float ax, float ay, float bx, float by,
                                   float cx, float cy, float *u, float *v,
                                   float *w) {
  *u = (float)((double)cx * by - (double)cy * bx);
  *v = (float)((double)ax * cy - (double)ay * cx);
  *w = (float)((double)bx * ay - (double)by * ax);
}

#endif
