/* The mesh of mesh.h. */
#include "client/examples/common/mesh.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* Grows *p to hold need elements of elem bytes, doubling from 4096. */
static void grow(void **p, size_t *cap, size_t need, size_t elem) {
  if (need <= *cap)
    return;
  size_t c = *cap ? *cap : 4096;
  while (c < need)
    c *= 2;
  void *q = realloc(*p, c * elem);
  if (q == NULL) {
    fprintf(stderr, "%s: out of memory for %zu scene elements\n",
            program_invocation_short_name, c);
    exit(1);
  }
  *p = q;
  *cap = c;
}

unsigned demo_mesh_vertex(demo_mesh_t *m, float x, float y, float z) {
  grow((void **)&m->v, &m->cap_v, m->nv + 1, 12);
  float *p = m->v + 3 * m->nv;
  p[0] = x, p[1] = y, p[2] = z;
  return (unsigned)m->nv++;
}

void demo_mesh_triangle(demo_mesh_t *m, unsigned a, unsigned b, unsigned c,
                        uint8_t tag) {
  size_t cap = m->cap_t;
  grow((void **)&m->tri, &m->cap_t, m->nt + 1, 12);
  if (m->cap_t != cap) { /* the tags grow with the triangles */
    uint8_t *q = realloc(m->tag, m->cap_t);
    if (q == NULL) {
      fprintf(stderr, "%s: out of memory for triangle tags\n",
              program_invocation_short_name);
      exit(1);
    }
    m->tag = q;
  }
  unsigned *t = m->tri + 3 * m->nt;
  t[0] = a, t[1] = b, t[2] = c;
  m->tag[m->nt++] = tag;
}

void demo_mesh_bounds(demo_mesh_t *m) {
  for (int k = 0; k < 3; k++)
    m->lo[k] = INFINITY, m->hi[k] = -INFINITY;
  for (size_t i = 0; i < m->nv; i++)
    for (int k = 0; k < 3; k++) {
      m->lo[k] = fminf(m->lo[k], m->v[3 * i + k]);
      m->hi[k] = fmaxf(m->hi[k], m->v[3 * i + k]);
    }
}

static float terrain_height(float x, float z) {
  return 0.08f * sinf(3.1f * x) * cosf(2.3f * z) +
         0.04f * sinf(11.0f * x + 1.3f) * sinf(9.0f * z) +
         0.015f * cosf(37.0f * x) * sinf(41.0f * z + 0.7f);
}

void demo_terrain(demo_mesh_t *m, int g, demo_rng_t *rng, uint8_t ground,
                  uint8_t box) {
  for (int j = 0; j <= g; j++)
    for (int i = 0; i <= g; i++) {
      float x = -1 + 2.0f * i / g, z = -1 + 2.0f * j / g;
      demo_mesh_vertex(m, x, terrain_height(x, z), z);
    }
  for (int j = 0; j < g; j++)
    for (int i = 0; i < g; i++) {
      unsigned a = (unsigned)(j * (g + 1) + i), b = a + 1,
               c = a + (unsigned)(g + 1), d = c + 1;
      demo_mesh_triangle(m, a, c, b, ground);
      demo_mesh_triangle(m, b, c, d, ground);
    }
  /* The six faces of a box from its 8 corners (corner c has x high when
   * c & 1, y when c & 2, z when c & 4). */
  static const unsigned f[12][3] = {{0, 1, 3}, {0, 3, 2}, {4, 6, 7}, {4, 7, 5},
                                    {0, 4, 5}, {0, 5, 1}, {2, 3, 7}, {2, 7, 6},
                                    {0, 2, 6}, {0, 6, 4}, {1, 5, 7}, {1, 7, 3}};
  int boxes = g * g / 400 + 8;
  for (int k = 0; k < boxes; k++) {
    float cx = 1.8f * demo_rnd(rng) - 0.9f, cz = 1.8f * demo_rnd(rng) - 0.9f;
    float s = 0.01f + 0.04f * demo_rnd(rng), h = 0.02f + 0.15f * demo_rnd(rng);
    float y0 = terrain_height(cx, cz) - 0.02f;
    unsigned base = (unsigned)m->nv;
    for (int c = 0; c < 8; c++)
      demo_mesh_vertex(m, cx + (c & 1 ? s : -s), y0 + (c & 2 ? h : 0),
                       cz + (c & 4 ? s : -s));
    for (int t = 0; t < 12; t++)
      demo_mesh_triangle(m, base + f[t][0], base + f[t][1], base + f[t][2],
                         box);
  }
}

int demo_load_obj(demo_mesh_t *m, const char *path, uint8_t tag) {
  FILE *f = fopen(path, "r");
  if (f == NULL)
    return -1;
  char line[4096];
  size_t first_v = m->nv;
  while (fgets(line, sizeof(line), f)) {
    if (line[0] == 'v' && line[1] == ' ') {
      float x, y, z;
      if (sscanf(line + 2, "%f %f %f", &x, &y, &z) == 3)
        demo_mesh_vertex(m, x, y, z);
    } else if (line[0] == 'f' && line[1] == ' ') {
      long idx[64];
      int n = 0;
      char *save = NULL;
      for (char *tok = strtok_r(line + 2, " \t\r\n", &save); tok && n < 64;
           tok = strtok_r(NULL, " \t\r\n", &save)) {
        long i = strtol(tok, NULL, 10);
        idx[n++] = i < 0 ? (long)(m->nv - first_v) + i : i - 1;
      }
      for (int k = 0; k < n; k++)
        if (idx[k] < 0 || idx[k] >= (long)(m->nv - first_v)) {
          fclose(f);
          return -1; /* a face naming a vertex not (yet) defined */
        }
      for (int k = 2; k < n; k++)
        demo_mesh_triangle(m, (unsigned)(first_v + idx[0]),
                           (unsigned)(first_v + idx[k - 1]),
                           (unsigned)(first_v + idx[k]), tag);
    }
  }
  fclose(f);
  return m->nt > 0 ? 0 : -1;
}

RTCScene demo_mesh_bvh(RTCDevice dev, const demo_mesh_t *m) {
  RTCScene scene = rtcNewScene(dev);
  RTCGeometry geom = rtcNewGeometry(dev, RTC_GEOMETRY_TYPE_TRIANGLE);
  float *v = rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_VERTEX, 0,
                                     RTC_FORMAT_FLOAT3, 12, m->nv);
  unsigned *t = rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_INDEX, 0,
                                        RTC_FORMAT_UINT3, 12, m->nt);
  memcpy(v, m->v, 12 * m->nv);
  memcpy(t, m->tri, 12 * m->nt);
  rtcCommitGeometry(geom);
  rtcAttachGeometry(scene, geom);
  rtcReleaseGeometry(geom);
  rtcCommitScene(scene);
  return scene;
}

void demo_mesh_free(demo_mesh_t *m) {
  free(m->v);
  free(m->tri);
  free(m->tag);
  memset(m, 0, sizeof(*m));
}

int demo_closest_hit(RTCScene scene, const float o[3], const float d[3],
                     float tnear, float tfar, unsigned *prim, float *t,
                     float *u, float *v) {
  struct RTCIntersectContext ctx;
  rtcInitIntersectContext(&ctx);
  struct RTCRayHit rh;
  memset(&rh, 0, sizeof(rh));
  rh.ray.org_x = o[0], rh.ray.org_y = o[1], rh.ray.org_z = o[2];
  rh.ray.dir_x = d[0], rh.ray.dir_y = d[1], rh.ray.dir_z = d[2];
  rh.ray.tnear = tnear, rh.ray.tfar = tfar, rh.ray.mask = 0xffffffff;
  rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
  rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
  rtcIntersect1(scene, &ctx, &rh);
  if (rh.hit.geomID == RTC_INVALID_GEOMETRY_ID)
    return 0;
  *prim = rh.hit.primID, *t = rh.ray.tfar, *u = rh.hit.u, *v = rh.hit.v;
  return 1;
}
