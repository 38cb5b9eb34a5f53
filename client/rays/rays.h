/* The ray distributions (libraytree_rays.a): seeded batches for the tools,
 * the tests and the benchmarks alike, and a byte-wise comparison of two
 * trees. Knows nothing of the engine or the daemon. */
#ifndef RT_TEST_RAYS_H
#define RT_TEST_RAYS_H

#include <stddef.h>
#include <stdint.h>

#include "raytree/tree.h"

typedef enum {
  RT_DIST_UNIFORM,     /* origins in a box, directions on the sphere */
  RT_DIST_CAMERA,      /* a pinhole camera: one origin, a frustum */
  RT_DIST_HEMISPHERE,  /* AO rays: points on surfaces, cosine hemisphere */
  RT_DIST_DIRECTIONAL, /* a directional light: one direction */
  RT_DIST_CLUSTERED,   /* a few tight clusters of origins and directions */
  RT_DIST_PIXELS,      /* the camera's rays in pixel order, as renderers send */
  RT_DIST_COUNT
} rt_dist_t;

/* "uniform", ...; a static string. */
const char *rt_dist_name(rt_dist_t d);

/* The distribution named s, or -1. */
int rt_dist_parse(const char *s);

/* An owned batch: origins and directions, n x 3 floats each. */
typedef struct {
  float *origins;
  float *directions;
  size_t n;
} rt_rays_t;

/* Allocates n rays (zeroed); returns 0 or -1 when out of memory. */
int rt_rays_alloc(rt_rays_t *r, size_t n);
void rt_rays_free(rt_rays_t *r);

/* Fills r (already allocated) with distribution d from seed. */
void rt_rays_generate(rt_rays_t *r, rt_dist_t d, uint64_t seed);

/* The borrowed view the engine takes. */
rt_batch_t rt_rays_batch(const rt_rays_t *r);

/* A seeded generator: splitmix64. */
uint64_t rt_rng_next(uint64_t *state);
/* A float in [0, 1). */
float rt_rng_float(uint64_t *state);

/* 0 when a and b are the same tree byte for byte (timings aside); else
 * non-zero with a description of the first difference in msg. */
int rt_tree_diff(const rt_tree_t *a, const rt_tree_t *b, char *msg, size_t len);

/* 0 when `index`, built with leaf_order = index, is `key` (the same batch
 * and options with leaf_order = key) with each leaf's range of perm sorted
 * by ray index and every other byte the same (docs/TREE.md section 5); else
 * non-zero with the first difference in msg. Both need their nodes. */
int rt_leaf_orders_diff(const rt_tree_t *key, const rt_tree_t *index, char *msg,
                        size_t len);

#endif
