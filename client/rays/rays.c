#include "client/rays/rays.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static const char *const dist_names[RT_DIST_COUNT] = {
    "uniform", "camera", "hemisphere", "directional", "clustered", "pixels"};

const char *rt_dist_name(rt_dist_t d) {
  return (unsigned)d < RT_DIST_COUNT ? dist_names[d] : "?";
}

int rt_dist_parse(const char *s) {
  for (int d = 0; d < RT_DIST_COUNT; d++)
    if (!strcmp(s, dist_names[d]))
      return d;
  return -1;
}

int rt_rays_alloc(rt_rays_t *r, size_t n) {
  r->n = n;
  r->origins = calloc(3 * n + 3, sizeof(float));
  r->directions = calloc(3 * n + 3, sizeof(float));
  if (!r->origins || !r->directions) {
    rt_rays_free(r);
    return -1;
  }
  return 0;
}

void rt_rays_free(rt_rays_t *r) {
  free(r->origins);
  free(r->directions);
  memset(r, 0, sizeof(*r));
}

rt_batch_t rt_rays_batch(const rt_rays_t *r) {
  rt_batch_t b = {r->origins, r->directions, r->n};
  return b;
}

uint64_t rt_rng_next(uint64_t *s) {
  uint64_t z = (*s += 0x9e3779b97f4a7c15ull);
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
  return z ^ (z >> 31);
}

float rt_rng_float(uint64_t *s) {
  return (float)(rt_rng_next(s) >> 40) * (1.0f / 16777216.0f);
}

/* cos and sin are taken in double and rounded once to float, as the
 * Python package's generator does (raytree/cli.py): the two make the same
 * rays, bit for bit, under the same names. */

/* A direction uniform on the unit sphere. */
static void sphere(uint64_t *s, float d[3]) {
  float z = 2.0f * rt_rng_float(s) - 1.0f;
  float phi = 6.2831853f * rt_rng_float(s);
  float r = sqrtf(fmaxf(0.0f, 1.0f - z * z));
  d[0] = r * (float)cos((double)phi);
  d[1] = r * (float)sin((double)phi);
  d[2] = z;
}

void rt_rays_generate(rt_rays_t *r, rt_dist_t d, uint64_t seed) {
  uint64_t s = seed * 0x2545f4914f6cdd1dull + 1;
  float cluster_o[8][3], cluster_d[8][3];
  for (int c = 0; c < 8; c++) {
    for (int k = 0; k < 3; k++)
      cluster_o[c][k] = 20.0f * rt_rng_float(&s) - 10.0f;
    sphere(&s, cluster_d[c]);
  }
  float light[3];
  sphere(&s, light);
  size_t w = 1; /* RT_DIST_PIXELS: the image, w x h pixels */
  while (w * w < r->n)
    w++;
  size_t h = (r->n + w - 1) / w;
  for (size_t i = 0; i < r->n; i++) {
    float *o = r->origins + 3 * i, *dir = r->directions + 3 * i;
    switch (d) {
    case RT_DIST_UNIFORM:
    default:
      for (int k = 0; k < 3; k++)
        o[k] = 2.0f * rt_rng_float(&s) - 1.0f;
      sphere(&s, dir);
      break;
    case RT_DIST_CAMERA: {
      o[0] = 0.5f, o[1] = 1.5f, o[2] = -4.0f;
      float x = 2.0f * rt_rng_float(&s) - 1.0f;
      float y = 2.0f * rt_rng_float(&s) - 1.0f;
      dir[0] = 0.6f * x, dir[1] = 0.45f * y, dir[2] = 1.0f;
      break;
    }
    case RT_DIST_PIXELS: {
      /* The camera's frustum, one ray a pixel of a square image, row by
       * row, at a random point in the pixel: a renderer's primary rays,
       * where neighbours share their cells for long runs. */
      o[0] = 0.5f, o[1] = 1.5f, o[2] = -4.0f;
      float x = 2.0f * ((float)(i % w) + rt_rng_float(&s)) / (float)w - 1.0f;
      float y = 2.0f * ((float)(i / w) + rt_rng_float(&s)) / (float)h - 1.0f;
      dir[0] = 0.6f * x, dir[1] = 0.45f * y, dir[2] = 1.0f;
      break;
    }
    case RT_DIST_HEMISPHERE: {
      /* Points on the six faces of a unit box, rays about the normal. */
      unsigned f = (unsigned)(rt_rng_next(&s) % 6);
      int axis = (int)(f / 2);
      float sign = f & 1 ? 1.0f : -1.0f;
      for (int k = 0; k < 3; k++)
        o[k] = 2.0f * rt_rng_float(&s) - 1.0f;
      o[axis] = sign;
      float u1 = rt_rng_float(&s), u2 = rt_rng_float(&s);
      float rr = sqrtf(u1), phi = 6.2831853f * u2;
      float t1 = rr * (float)cos((double)phi);
      float t2 = rr * (float)sin((double)phi);
      float nz = sqrtf(fmaxf(0.0f, 1.0f - u1));
      dir[axis] = sign * nz;
      dir[(axis + 1) % 3] = t1;
      dir[(axis + 2) % 3] = t2;
      break;
    }
    case RT_DIST_DIRECTIONAL:
      for (int k = 0; k < 3; k++) {
        o[k] = 10.0f * rt_rng_float(&s) - 5.0f;
        dir[k] = light[k];
      }
      break;
    case RT_DIST_CLUSTERED: {
      unsigned c = (unsigned)(rt_rng_next(&s) % 8);
      for (int k = 0; k < 3; k++) {
        o[k] = cluster_o[c][k] + 0.01f * (rt_rng_float(&s) - 0.5f);
        dir[k] = cluster_d[c][k] + 0.02f * (rt_rng_float(&s) - 0.5f);
      }
      break;
    }
    }
  }
}

#define DIFF_ARRAY(field, n)                                                   \
  do {                                                                         \
    if ((a->field == NULL) != (b->field == NULL)) {                            \
      snprintf(msg, len, #field ": present in one tree only");                 \
      return 1;                                                                \
    }                                                                          \
    if (a->field != NULL)                                                      \
      for (size_t i_ = 0; i_ < (size_t)(n); i_++)                              \
        if (memcmp(&a->field[i_], &b->field[i_], sizeof(*a->field))) {         \
          snprintf(msg, len, #field "[%zu] differs: %.17g vs %.17g", i_,       \
                   (double)a->field[i_], (double)b->field[i_]);                \
          return 1;                                                            \
        }                                                                      \
  } while (0)

int rt_tree_diff(const rt_tree_t *a, const rt_tree_t *b, char *msg,
                 size_t len) {
#define DIFF_COUNT(field)                                                      \
  if (a->field != b->field) {                                                  \
    snprintf(msg, len, #field " differs: %u vs %u", (unsigned)a->field,        \
             (unsigned)b->field);                                              \
    return 1;                                                                  \
  }
  DIFF_COUNT(n_rays)
  DIFF_COUNT(n_valid)
  DIFF_COUNT(n_nodes)
  DIFF_COUNT(n_leaves)
  DIFF_COUNT(n_invalid)
  DIFF_COUNT(depth)
#undef DIFF_COUNT
  if (memcmp(a->root_bounds, b->root_bounds, sizeof(a->root_bounds))) {
    const float *x = &a->root_bounds[0][0][0], *y = &b->root_bounds[0][0][0];
    for (int i = 0; i < RT_ROOTS * 2 * RT_DIMS; i++)
      if (memcmp(&x[i], &y[i], sizeof(float))) {
        snprintf(msg, len, "root_bounds[%d][%d][%d] differs: %a vs %a", i / 10,
                 i / 5 % 2, i % 5, x[i], y[i]);
        return 1;
      }
  }
#define XX(name, type, dtype, n, per, want)                                    \
  DIFF_ARRAY(name, (size_t)(per)*a->n);
  RT_TREE_ARRAY_MAP(XX)
#undef XX
  msg[0] = '\0';
  return 0;
}

static int compare_index(const void *a, const void *b) {
  uint32_t x = *(const uint32_t *)a, y = *(const uint32_t *)b;
  return x < y ? -1 : x > y;
}

int rt_leaf_orders_diff(const rt_tree_t *key, const rt_tree_t *index, char *msg,
                        size_t len) {
  if (key->first == NULL || key->child_count == NULL) {
    snprintf(msg, len, "the key-order tree has no nodes to find leaves by");
    return 1;
  }
  uint32_t *want = malloc(4 * (size_t)(key->n_valid ? key->n_valid : 1));
  if (want == NULL) {
    snprintf(msg, len, "out of memory");
    return 1;
  }
  memcpy(want, key->perm, 4 * (size_t)key->n_valid);
  for (uint32_t i = 0; i < key->n_nodes; i++)
    if (key->child_count[i] == 0)
      qsort(want + key->first[i], key->count[i], 4, compare_index);
  rt_tree_t expect = *key;
  expect.perm = want;
  int rc = rt_tree_diff(&expect, index, msg, len);
  free(want);
  return rc;
}
