#include "server/engine/contract.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

const char *rt_ray_status_text(rt_ray_status_t s) {
  switch (s) {
  case RT_RAY_VALID:
    return "valid";
  case RT_RAY_BAD_ORIGIN:
    return "an origin component is NaN or infinite";
  case RT_RAY_BAD_DIRECTION:
    return "a direction component is NaN or infinite";
  case RT_RAY_ZERO_DIRECTION:
    return "the direction is (0, 0, 0)";
  }
  return "unknown";
}

/* Turns -0.0 into +0.0 and leaves every other value alone. */
static float positive_zero(float x) {
  return x == 0.0f ? 0.0f : x;
}

rt_ray_status_t rt_classify_ray(const float o[3], const float d[3],
                                float p[RT_DIMS], unsigned *face) {
  if (!isfinite(o[0]) || !isfinite(o[1]) || !isfinite(o[2]))
    return RT_RAY_BAD_ORIGIN;
  if (!isfinite(d[0]) || !isfinite(d[1]) || !isfinite(d[2]))
    return RT_RAY_BAD_DIRECTION;
  float ax = fabsf(d[0]), ay = fabsf(d[1]), az = fabsf(d[2]);
  if (ax == 0.0f && ay == 0.0f && az == 0.0f)
    return RT_RAY_ZERO_DIRECTION;
  /* Ties go to the lowest axis: only a strictly larger value moves it. */
  unsigned a = 0;
  float am = ax;
  if (ay > am) {
    a = 1;
    am = ay;
  }
  if (az > am) {
    a = 2;
    am = az;
  }
  unsigned b = (a + 1) % 3, c = (a + 2) % 3;
  /* A binary64 quotient of binary32 values rounded once more to binary32 is
   * the correctly rounded binary32 quotient (ALGORITHM.md, Exactness). */
  float u = (float)((double)d[b] / (double)am);
  float v = (float)((double)d[c] / (double)am);
  *face = 2 * a + (d[a] > 0.0f ? 1 : 0);
  p[0] = positive_zero(o[0]);
  p[1] = positive_zero(o[1]);
  p[2] = positive_zero(o[2]);
  p[3] = positive_zero(u);
  p[4] = positive_zero(v);
  return RT_RAY_VALID;
}

/* Knuth's TwoSum: s + e == a + b exactly, |e| <= ulp(s) / 2. */
static void two_sum(double a, double b, double *s, double *e) {
  double x = a + b;
  double bv = x - a;
  double av = x - bv;
  *s = x;
  *e = (a - av) + (b - bv);
}

/* The exact sign of 2^depth * c - (2^depth - j) * lo - j * hi, that is of
 * c - B_j scaled by 2^depth / (hi - lo) > 0. Each product is exact in
 * binary64 (at most 11 + 24 bits, and a power of two); the sum is a
 * Shewchuk expansion whose most significant non-zero component carries
 * the sign. `cells` is 2^depth as a double. */
static int side_of_boundary(float c, double lo, double hi, double cells,
                            double j) {
  double t0 = (double)c * cells;
  double t1 = -(cells - j) * lo;
  double t2 = -j * hi;
  double s, e, q, h0, h1;
  two_sum(t0, t1, &s, &e);
  two_sum(t2, e, &q, &h0);
  two_sum(q, s, &q, &h1);
  if (q != 0)
    return q > 0 ? 1 : -1;
  if (h1 != 0)
    return h1 > 0 ? 1 : -1;
  if (h0 != 0)
    return h0 > 0 ? 1 : -1;
  return 0;
}

/* The binary32 neighbours of a finite x, by its bits (+-0 step to the
 * smallest denormal of the other sign, as nextafterf does). */
static float float_up(float x) {
  uint32_t b;
  memcpy(&b, &x, 4);
  if ((b & 0x7fffffffu) == 0)
    b = 1;
  else
    b += (b >> 31) ? -1u : 1u;
  memcpy(&x, &b, 4);
  return x;
}

static float float_down(float x) {
  uint32_t b;
  memcpy(&b, &x, 4);
  if ((b & 0x7fffffffu) == 0)
    b = 0x80000001u;
  else
    b += (b >> 31) ? 1u : -1u;
  memcpy(&x, &b, 4);
  return x;
}

/* b_j for lo < hi, given 2^depth as cells and 2^-depth as step. */
static float boundary(float lo, float hi, double cells, double step,
                      uint32_t j) {
  /* A binary64 estimate, clamped into [lo, hi] so it converts to a finite
   * float, then stepped one float at a time to the exact answer. */
  double dlo = lo, dhi = hi, dj = j;
  double est = dlo + (dhi - dlo) * (dj * step);
  if (est < dlo)
    est = dlo;
  if (est > dhi)
    est = dhi;
  float c = (float)est;
  if (side_of_boundary(c, dlo, dhi, cells, dj) >= 0) {
    for (;;) {
      float below = float_down(c);
      if (below < lo || side_of_boundary(below, dlo, dhi, cells, dj) < 0)
        break;
      c = below;
    }
  } else {
    do
      c = float_up(c);
    while (side_of_boundary(c, dlo, dhi, cells, dj) < 0);
  }
  return positive_zero(c);
}

float rt_boundary(float lo, float hi, unsigned depth, uint32_t j) {
  double cells = (double)(1u << depth);
  return boundary(lo, hi, cells, 1.0 / cells, j);
}

void rt_fill_boundaries(float lo, float hi, unsigned depth, unsigned level,
                        float *b) {
  uint32_t cells = 1u << depth, step = 1u << (depth - level);
  double dcells = (double)cells;
  for (uint32_t j = step; j < cells; j += step)
    b[j] = hi == lo ? INFINITY : boundary(lo, hi, dcells, 1.0 / dcells, j);
}

uint32_t rt_cell_index(float x, const float *b, unsigned depth) {
  /* The count of boundaries <= x, found bit by bit from the top: the
   * paper's repeated bisection, one comparison a level. */
  uint32_t q = 0;
  for (unsigned bit = depth; bit-- > 0;)
    if (x >= b[q | (1u << bit)])
      q |= 1u << bit;
  return q;
}

uint32_t rt_cell_direct(float x, float lo, float hi, unsigned depth) {
  if (!(hi > lo))
    return 0;
  const uint32_t top = (1u << depth) - 1;
  const double cells = (double)(1u << depth), dlo = lo, dhi = hi;
  /* A binary64 estimate (within 2^-40 of the exact quotient, docs/
   * ALGORITHM.md, "Exactness"), then the exact predicate q(x) >= j, that is
   * x >= the real boundary j (side_of_boundary), settles the cell: x is a
   * binary32 value, so it is >= the real boundary exactly when it is >=
   * the smallest binary32 value above it, the table's b_j. */
  double e = ((double)x - dlo) * (cells / (dhi - dlo));
  uint32_t q = e > 0.0 ? (e < (double)top ? (uint32_t)e : top) : 0;
  while (q > 0 && side_of_boundary(x, dlo, dhi, cells, (double)q) < 0)
    q--;
  while (q < top && side_of_boundary(x, dlo, dhi, cells, (double)(q + 1)) >= 0)
    q++;
  return q;
}

uint64_t rt_make_key(unsigned face, const uint32_t q[RT_DIMS], unsigned depth) {
  uint64_t key = face;
  for (unsigned l = 1; l <= depth; l++) {
    unsigned bit = depth - l, digit = 0;
    for (unsigned k = 0; k < RT_DIMS; k++)
      digit = (digit << 1) | ((q[k] >> bit) & 1u);
    key = (key << 5) | digit;
  }
  return key;
}

rt_code_t rt_invalid_error(rt_error_t *err, uint32_t n_invalid, uint32_t first,
                           rt_ray_status_t why) {
  return rt_set_error(err, RT_EINVALID_RAY,
                      "%u ray%s invalid; the first is ray %u: %s. Fix or drop "
                      "them, or pass invalid=separate to have them listed",
                      n_invalid, n_invalid == 1 ? " is" : "s are", first,
                      rt_ray_status_text(why));
}

void rt_widen_uv(float *lo, float *hi) {
  *lo = fmaxf(-1.0f, nextafterf(*lo, -INFINITY));
  *hi = fminf(1.0f, nextafterf(*hi, INFINITY));
}

rt_code_t rt_count_leaves(rt_tree_t *t, rt_error_t *err) {
  uint32_t n_leaves = 0;
  for (uint32_t i = 0; i < t->n_nodes; i++)
    n_leaves += t->child_count[i] == 0 && t->count[i] > 0;
  t->n_leaves = n_leaves;
  t->leaves = malloc(sizeof(uint32_t) * (n_leaves ? n_leaves : 1));
  if (t->leaves == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of memory for leaves");
  return RT_EOK;
}

void rt_fill_leaves(rt_tree_t *t) {
  /* Depth of the walk is at most max_depth + 1 levels of 32 children. */
  uint32_t stack[(RT_MAX_DEPTH + 2) * 32];
  uint32_t top = 0, out = 0;
  for (uint32_t r = RT_ROOTS; r-- > 0;)
    stack[top++] = r;
  while (top > 0) {
    uint32_t i = stack[--top];
    if (t->child_count[i] == 0) {
      if (t->count[i] > 0)
        t->leaves[out++] = i;
      continue;
    }
    for (uint32_t c = t->child_count[i]; c-- > 0;)
      stack[top++] = t->child_first[i] + c;
  }
}

rt_code_t rt_collect_leaves(rt_tree_t *t, rt_error_t *err) {
  rt_code_t rc = rt_count_leaves(t, err);
  if (rc == RT_EOK)
    rt_fill_leaves(t);
  return rc;
}

rt_code_t rt_build_check(const rt_batch_t *batch, const rt_options_t *opt,
                         rt_error_t *err) {
  rt_code_t rc = rt_options_check(opt, err);
  if (rc != RT_EOK)
    return rc;
  if (batch->n > RT_ENGINE_MAX_RAYS)
    return rt_set_error(err, RT_ETOO_LARGE,
                        "a batch holds at most %u rays, got %zu",
                        RT_ENGINE_MAX_RAYS, batch->n);
  return RT_EOK;
}
