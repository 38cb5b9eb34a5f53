/* The scene's BVH as traversal reads it: 8-wide nodes with their children's
 * boxes in SoA (one AVX2 register a plane), leaves of up to 8 triangles in
 * SoA (one triangle a lane). Private to client/trace. */
#ifndef RT_TRACE_BVH_H
#define RT_TRACE_BVH_H

#include <stddef.h>
#include <stdint.h>

#include "raytree/trace.h"

#define TR_W 8 /* children a node, triangles a leaf */

/* A child reference: >= 0 an inner node, < 0 the leaf ~ref. Empty slots
 * hold TR_EMPTY and an inverted box (lo +inf, hi -inf) no ray can hit. */
#define TR_EMPTY INT32_MIN
#define TR_IS_LEAF(ref) ((ref) < 0)
#define TR_LEAF(ref) (~(ref))
#define TR_LEAF_AT(sc, ref)                                                    \
  ((const tr_leaf_t *)((sc)->leafdata + 4 * (size_t)TR_LEAF(ref)))

/* 256 bytes, four cache lines: the boxes, the children, which slots are
 * used, and the children's order along each of the six axis directions
 * (-x, +x, -y, +y, -z, +z; 3 bits a slot, nearest first, used slots only). */
typedef struct {
  float lo[3][TR_W], hi[3][TR_W]; /* [axis][child] */
  int32_t child[TR_W];
  uint32_t live; /* bit j: slot j holds a child */
  uint32_t n;    /* children */
  uint32_t axis_order[6];
} __attribute__((aligned(64))) tr_node_t;

/* A leaf, packed to what it holds: n, its n triangle indices, then the
 * nine coordinate arrays of n floats (v0x v0y v0z v1x ... v2z), on a
 * 16-byte boundary. An 8-lane load of a coordinate array runs on past n
 * (into the next array or leaf: lanes masked out by n); the storage ends
 * with TR_W words of slack. 40 n + 4 bytes, where a fixed 8-lane leaf
 * took 352 (the 731K terrain's leaves average 3.3 triangles). */
typedef struct {
  uint32_t n;
  uint32_t prim[];
} tr_leaf_t;

static inline const float *tr_leaf_coord(const tr_leaf_t *lf, int v, int a) {
  return (const float *)(lf->prim + lf->n) + (size_t)(3 * v + a) * lf->n;
}

/* A leaf's size in 16-byte units. */
static inline size_t tr_leaf_units(uint32_t n) {
  return (1 + 10 * (size_t)n + 3) / 4;
}

struct rt_trace_scene {
  tr_node_t *nodes;
  size_t n_nodes;
  uint32_t *leafdata; /* the packed leaves; a leaf reference is ~(its
                         offset in 16-byte units) */
  size_t n_leaves, leaf_units, leaf_triangles;
  int32_t root; /* a child reference */
  float *vertices;
  uint32_t *indices;
  size_t n_vertices, n_triangles;
  float lo[3], hi[3];                   /* the scene's box */
  size_t nodes_mapped, leafdata_mapped; /* their mappings' sizes, or 0:
                                           from the heap (bvh.c) */
};

#endif
