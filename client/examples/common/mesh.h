/* The triangle mesh both Embree demos trace (raytree-ao, raytree-pt), its
 * two sources, the terrain-and-boxes scene and a Wavefront OBJ, and its
 * Embree 3 BVH: written once, so that the two demos trace the same
 * triangles at the same --size or --obj. */
#ifndef DEMO_MESH_H
#define DEMO_MESH_H

#include <stddef.h>
#include <stdint.h>

#include <embree3/rtcore.h>

#include "client/examples/common/sample.h"

typedef struct {
  float *v;      /* vertices, 3 floats each */
  unsigned *tri; /* triangles, 3 vertex indices each */
  uint8_t *tag;  /* the caller's tag a triangle (raytree-pt: a material) */
  size_t nv, nt; /* vertices, triangles */
  size_t cap_v, cap_t;
  float lo[3], hi[3]; /* bounds of the vertices, by demo_mesh_bounds */
} demo_mesh_t;

/* Appends a vertex; returns its index. Exits when memory runs out. */
unsigned demo_mesh_vertex(demo_mesh_t *m, float x, float y, float z);

/* Appends the triangle (a, b, c) with tag. Exits when memory runs out. */
void demo_mesh_triangle(demo_mesh_t *m, unsigned a, unsigned b, unsigned c,
                        uint8_t tag);

/* Sets lo and hi from the vertices. */
void demo_mesh_bounds(demo_mesh_t *m);

/* A G x G displaced terrain over [-1, 1]^2 (2 G^2 triangles, tag ground)
 * with G^2 / 400 + 8 boxes on it (tag box), placed by numbers of rng. */
void demo_terrain(demo_mesh_t *m, int g, demo_rng_t *rng, uint8_t ground,
                  uint8_t box);

/* Appends the triangles of the Wavefront OBJ at path, tag tag: v and f
 * lines, polygons fanned, negative indices from the end. Returns 0, or -1
 * when the file cannot be read, holds no triangle, or a face names a
 * vertex not (yet) defined. */
int demo_load_obj(demo_mesh_t *m, const char *path, uint8_t tag);

/* The BVH of m on dev. Release with rtcReleaseScene. */
RTCScene demo_mesh_bvh(RTCDevice dev, const demo_mesh_t *m);

/* Embree's closest hit on scene of the ray o + t d, tnear < t < tfar:
 * 1 with *prim, *t, *u, *v, or 0 for a miss. One ray, for checks. */
int demo_closest_hit(RTCScene scene, const float o[3], const float d[3],
                     float tnear, float tfar, unsigned *prim, float *t,
                     float *u, float *v);

/* Frees the arrays of m. */
void demo_mesh_free(demo_mesh_t *m);

#endif
