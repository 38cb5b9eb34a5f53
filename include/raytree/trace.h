/* libraytree_trace: a ray-stream tracer for triangle scenes (docs/TRACE.md).
 * A group is G consecutive rays of an order (the tree's perm, leaves in
 * order, or the renderer's own); each group is gathered into a contiguous
 * SoA stream and traced as one: every BVH node is tested once for all the
 * group's active rays, survivors are compacted per child, children are
 * visited front to back in one order for the whole group. Embree 3 builds
 * the BVH; traversal and intersection (watertight, Woop et al. 2013) are
 * ours. Link with -lraytree_trace -lembree3 -lpthread -lm
 * (pkg-config raytree-trace). */
#ifndef RAYTREE_TRACE_H
#define RAYTREE_TRACE_H

#include <stddef.h>
#include <stdint.h>

#include "error.h"

#ifdef __cplusplus
extern "C" {
#endif

#define RT_TRACE_MISS 0xffffffffu

/* A scene: its BVH (8-wide nodes, leaves of up to 8 triangles in SoA) and
 * a copy of the triangles. Immutable once made: any number of threads may
 * trace it at once. */
typedef struct rt_trace_scene rt_trace_scene_t;

/* Builds a scene from n_vertices x 3 floats and n_triangles x 3 indices
 * (both copied; the caller keeps its arrays). Fills *out, freed with
 * rt_trace_scene_free, and returns RT_EOK; or RT_EINVALID_ARGUMENT (an
 * index out of range, no triangles, more than 2^31) or RT_EOUT_OF_MEMORY
 * with *out NULL. Degenerate triangles are kept and never hit. */
rt_code_t rt_trace_scene_new(const float *vertices, size_t n_vertices,
                             const uint32_t *indices, size_t n_triangles,
                             rt_trace_scene_t **out, rt_error_t *err);
void rt_trace_scene_free(rt_trace_scene_t *scene); /* NULL is fine */

/* What a scene's BVH holds, for reports. */
typedef struct {
  size_t nodes, leaves, triangles;
  double mean_leaf_triangles, mean_node_children;
  size_t bytes; /* nodes + leaves */
} rt_trace_scene_info_t;
void rt_trace_scene_info(const rt_trace_scene_t *scene,
                         rt_trace_scene_info_t *info);

/* A batch borrowed from the caller. A hit counts at tnear < t < tfar
 * along d, in units of |d| (d need not be unit length); the open end at
 * tnear keeps a ray that starts on a surface off it, as Embree does. */
typedef struct {
  const float *origins;    /* n x 3 */
  const float *directions; /* n x 3, not all zero */
  const float *tnear;      /* n, or NULL for 0 */
  const float *tfar;       /* n, or NULL for +infinity */
  size_t n;
} rt_trace_rays_t;

/* The closest hit of a ray: prim is the triangle index (RT_TRACE_MISS when
 * none), t its distance, (u, v) the barycentrics of vertices 1 and 2. */
typedef struct {
  uint32_t prim;
  float t, u, v;
} rt_trace_hit_t;

typedef enum {
  RT_TRACE_ISA_AUTO = 0, /* the widest this CPU runs */
  RT_TRACE_ISA_SCALAR,   /* plain C, any CPU */
  RT_TRACE_ISA_AVX2      /* 8 lanes; RT_EINVALID_ARGUMENT where absent */
} rt_trace_isa_t;

/* The order children are visited in, for a whole group. */
typedef enum {
  RT_TRACE_CHILDREN_DIRECTION = 0, /* by the group's mean direction */
  RT_TRACE_CHILDREN_AXIS,          /* by its dominant axis and sign (the
                                      tree's root of the group) */
  RT_TRACE_CHILDREN_STORED         /* as the BVH stores them */
} rt_trace_child_order_t;

/* Counters of one call, summed over its threads (for tuning). */
typedef struct {
  uint64_t groups, node_visits, box_tests, leaf_visits, triangle_rays;
  uint64_t beam_culls;  /* child boxes a group's beam ruled out */
  uint64_t single_rays; /* rays sent on alone from a node (single_max) */
} rt_trace_stats_t;

typedef struct {
  const uint32_t *order; /* n ray indices, a permutation; NULL: 0 .. n-1 */
  uint32_t group_size;   /* G: rays a stream, 1 .. 65536 */
  int threads;           /* >= 1; groups are shared out dynamically */
  int beam;              /* 1: cull nodes for a group by its beam */
  rt_trace_child_order_t child_order;
  rt_trace_isa_t isa;
  uint32_t single_max;     /* a node's list of at most this many rays goes
                              on one ray at a time (0: never) */
  rt_trace_stats_t *stats; /* NULL, or filled (zeroed first) by the call */
} rt_trace_options_t;

/* G = 4096, 1 thread, beam off (on, it costs more than it culls on the
 * scenes measured: docs/TRACE.md), direction child order, ISA auto,
 * single_max 4, no stats. */
void rt_trace_options_default(rt_trace_options_t *opt);

/* 1 when this CPU and build can run isa (AUTO and SCALAR: always). */
int rt_trace_isa_supported(rt_trace_isa_t isa);
const char *rt_trace_isa_name(rt_trace_isa_t isa); /* a static string */

/* Closest hit of every ray into hit[0 .. n) (by ray index, whatever the
 * order). RT_EOK; RT_EINVALID_ARGUMENT for a bad option; RT_EOUT_OF_MEMORY.
 * hit is caller-owned. */
rt_code_t rt_trace_intersect(const rt_trace_scene_t *scene,
                             const rt_trace_rays_t *rays,
                             const rt_trace_options_t *opt, rt_trace_hit_t *hit,
                             rt_error_t *err);

/* Any hit (shadows, AO): occluded[i] = 1 when ray i hits anything in
 * [tnear, tfar], else 0. Same errors. occluded is caller-owned. */
rt_code_t rt_trace_occluded(const rt_trace_scene_t *scene,
                            const rt_trace_rays_t *rays,
                            const rt_trace_options_t *opt, uint8_t *occluded,
                            rt_error_t *err);

/* How two tracers' closest hits for the same rays agree (a: the one under
 * test, b: the reference), every disagreement classified against the
 * scene's triangles in double precision:
 *   same_primitive  the same triangle (or both miss), t within rel_tol;
 *   near_ties       two different triangles both hit within rel_tol of
 *                   each other (coplanar or touching surfaces);
 *   shared_edges    the ray crosses within edge_tol (barycentric) of an
 *                   edge or vertex of a reported triangle, where a
 *                   neighbour or nothing may be hit instead;
 *   unexplained     everything else, t off by more than rel_tol included. */
typedef struct {
  size_t rays, same_primitive, near_ties, shared_edges, unexplained;
  double max_rel_t; /* the largest relative t difference on one triangle */
} rt_trace_agreement_t;

void rt_trace_agreement(const rt_trace_scene_t *scene,
                        const rt_trace_rays_t *rays, const rt_trace_hit_t *a,
                        const rt_trace_hit_t *b, double rel_tol,
                        double edge_tol, rt_trace_agreement_t *out);

#ifdef __cplusplus
}
#endif

#endif
