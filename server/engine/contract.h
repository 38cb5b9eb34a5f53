/* The exact arithmetic of the contract (SPEC sections 2-4), shared by the
 * reference builder and the host side of the device path. docs/ALGORITHM.md
 * section "Exactness" explains why each step is exact. */
#ifndef RT_CONTRACT_H
#define RT_CONTRACT_H

#include <stdint.h>

#include "server/engine/engine.h"

/* Why a ray is invalid (SPEC section 1); 0 means valid. */
typedef enum {
  RT_RAY_VALID = 0,
  RT_RAY_BAD_ORIGIN = 1,    /* an origin component is NaN or infinite */
  RT_RAY_BAD_DIRECTION = 2, /* a direction component is NaN or infinite */
  RT_RAY_ZERO_DIRECTION = 3 /* all three direction components are zero */
} rt_ray_status_t;

/* A sentence for a status ("direction is (0, 0, 0)"); a static string. */
const char *rt_ray_status_text(rt_ray_status_t s);

/* Classifies one ray: on RT_RAY_VALID fills p (ox, oy, oz, u, v, with -0.0
 * made +0.0) and *face; otherwise leaves them untouched. */
rt_ray_status_t rt_classify_ray(const float o[3], const float d[3],
                                float p[RT_DIMS], unsigned *face);

/* The boundary b_j = RU(lo + j * (hi - lo) / 2^depth): the smallest binary32
 * value >= the exact real boundary, for 1 <= j < 2^depth and lo < hi. Then
 * x >= b_j exactly when the exact q(x) >= j. */
float rt_boundary(float lo, float hi, unsigned depth, uint32_t j);

/* Fills b[j] for the boundaries of one dimension that level `level` needs
 * (j a multiple of 2^(depth - level)); b has 2^depth entries, b[0] unused.
 * With hi == lo every boundary is +inf, so every q is 0. */
void rt_fill_boundaries(float lo, float hi, unsigned depth, unsigned level,
                        float *b);

/* q(x) of SPEC section 4 by binary search in a full table b (every j). */
uint32_t rt_cell_index(float x, const float *b, unsigned depth);

/* q(x) of SPEC section 4 with no table: a binary64 estimate, settled by
 * the exact predicate (the same answer as rt_cell_index over the
 * boundaries of lo, hi; tests/test_engine.c proves it on the hard cases).
 * For batches too small to pay for 2^depth boundaries a face and
 * dimension. */
uint32_t rt_cell_direct(float x, float lo, float hi, unsigned depth);

/* The key of SPEC section 4 from a face and five cell indices. */
uint64_t rt_make_key(unsigned face, const uint32_t q[RT_DIMS], unsigned depth);

/* The reference builder with each cell index found by rt_cell_direct
 * instead of from boundary tables: byte for byte the same tree, without
 * the tables' fixed cost (6 faces x 5 dimensions x 2^depth boundaries).
 * The engine's host path for tiny batches on a CPU device (pipeline.c). */
rt_code_t rt_host_build(const rt_batch_t *batch, const rt_options_t *opt,
                        rt_tree_t *out, rt_error_t *err);

/* What both builders check before any work: the options in range and at
 * most RT_ENGINE_MAX_RAYS rays. RT_EOK, or the error with err filled. */
rt_code_t rt_build_check(const rt_batch_t *batch, const rt_options_t *opt,
                         rt_error_t *err);

/* Fills err with the INVALID_RAY message of SPEC section 1: how many, the
 * first index and why, and what to change. Returns RT_EINVALID_RAY. */
rt_code_t rt_invalid_error(rt_error_t *err, uint32_t n_invalid, uint32_t first,
                           rt_ray_status_t why);

/* The u, v widening of node bounds (SPEC section 7): one binary32 step out,
 * clamped to [-1, 1]. */
void rt_widen_uv(float *lo, float *hi);

/* Fills t->leaves (ascending first) by a depth-first walk of the nodes.
 * Returns RT_EOK or RT_EOUT_OF_MEMORY. */
rt_code_t rt_collect_leaves(rt_tree_t *t, rt_error_t *err);
/* The same in two steps: t->n_leaves and room for them, then the walk,
 * which needs the node arrays (a build overlaps it with perm's copy). */
rt_code_t rt_count_leaves(rt_tree_t *t, rt_error_t *err);
void rt_fill_leaves(rt_tree_t *t);

#endif
