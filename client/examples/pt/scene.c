/* The scenes of raytree-pt (scene.h). The terrain is raytree-ao's, made
 * with the same random sequence, so the two demos trace the same
 * triangles at the same --size. */
#include "scene.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

const pt_material_desc_t pt_materials[PT_MAT_COUNT] = {
#define XX(name, ar, ag, ab, er, eg, eb) {{ar, ag, ab}, {er, eg, eb}},
    PT_MATERIAL_MAP(XX)
#undef XX
};

/* raytree-ao's generator and seed: the boxes stand where its boxes do. */
static uint64_t rng_state = 88172645463325252ull;
static float rnd(void) {
  rng_state ^= rng_state << 13;
  rng_state ^= rng_state >> 7;
  rng_state ^= rng_state << 17;
  return (float)(rng_state >> 40) / 16777216.0f;
}

static void grow(void **p, size_t *cap, size_t need, size_t elem) {
  if (need <= *cap)
    return;
  size_t c = *cap ? *cap : 4096;
  while (c < need)
    c *= 2;
  void *q = realloc(*p, c * elem);
  if (q == NULL) {
    fprintf(stderr, "raytree-pt: out of memory for %zu scene elements\n", c);
    exit(1);
  }
  *p = q;
  *cap = c;
}

static unsigned vertex(pt_scene_t *s, float x, float y, float z) {
  grow((void **)&s->v, &s->cap_v, s->nv + 1, 12);
  float *p = s->v + 3 * s->nv;
  p[0] = x, p[1] = y, p[2] = z;
  return (unsigned)s->nv++;
}

static void triangle(pt_scene_t *s, unsigned a, unsigned b, unsigned c,
                     pt_material_t m) {
  size_t cap = s->cap_t;
  grow((void **)&s->tri, &s->cap_t, s->nt + 1, 12);
  if (s->cap_t != cap) {
    uint8_t *q = realloc(s->mat, s->cap_t);
    if (q == NULL) {
      fprintf(stderr, "raytree-pt: out of memory for materials\n");
      exit(1);
    }
    s->mat = q;
  }
  unsigned *t = s->tri + 3 * s->nt;
  t[0] = a, t[1] = b, t[2] = c;
  s->mat[s->nt++] = (uint8_t)m;
}

static void bounds(pt_scene_t *s) {
  for (int k = 0; k < 3; k++)
    s->lo[k] = INFINITY, s->hi[k] = -INFINITY;
  for (size_t i = 0; i < s->nv; i++)
    for (int k = 0; k < 3; k++) {
      s->lo[k] = fminf(s->lo[k], s->v[3 * i + k]);
      s->hi[k] = fmaxf(s->hi[k], s->v[3 * i + k]);
    }
}

static void normalize(float v[3]) {
  float l = sqrtf(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
  for (int k = 0; k < 3; k++)
    v[k] /= l;
}

static void cross(const float a[3], const float b[3], float c[3]) {
  c[0] = a[1] * b[2] - a[2] * b[1];
  c[1] = a[2] * b[0] - a[0] * b[2];
  c[2] = a[0] * b[1] - a[1] * b[0];
}

/* A camera at eye looking at target, y up. */
static void look_at(pt_scene_t *s, const float eye[3], const float target[3],
                    float fov) {
  static const float world_up[3] = {0, 1, 0};
  for (int k = 0; k < 3; k++)
    s->eye[k] = eye[k], s->fwd[k] = target[k] - eye[k];
  normalize(s->fwd);
  cross(s->fwd, world_up, s->right);
  normalize(s->right);
  cross(s->right, s->fwd, s->up);
  s->fov = fov;
}

static float terrain_height(float x, float z) {
  return 0.08f * sinf(3.1f * x) * cosf(2.3f * z) +
         0.04f * sinf(11.0f * x + 1.3f) * sinf(9.0f * z) +
         0.015f * cosf(37.0f * x) * sinf(41.0f * z + 0.7f);
}

/* The six faces of an axis-aligned box from its 8 corners (corner c has
 * x high when c & 1, y when c & 2, z when c & 4). */
static void box_faces(pt_scene_t *s, unsigned base, pt_material_t m) {
  static const unsigned f[12][3] = {{0, 1, 3}, {0, 3, 2}, {4, 6, 7}, {4, 7, 5},
                                    {0, 4, 5}, {0, 5, 1}, {2, 3, 7}, {2, 7, 6},
                                    {0, 2, 6}, {0, 6, 4}, {1, 5, 7}, {1, 7, 3}};
  for (int t = 0; t < 12; t++)
    triangle(s, base + f[t][0], base + f[t][1], base + f[t][2], m);
}

void pt_scene_terrain(pt_scene_t *s, int g) {
  memset(s, 0, sizeof(*s));
  rng_state = 88172645463325252ull;
  for (int j = 0; j <= g; j++)
    for (int i = 0; i <= g; i++) {
      float x = -1 + 2.0f * i / g, z = -1 + 2.0f * j / g;
      vertex(s, x, terrain_height(x, z), z);
    }
  for (int j = 0; j < g; j++)
    for (int i = 0; i < g; i++) {
      unsigned a = (unsigned)(j * (g + 1) + i), b = a + 1,
               c = a + (unsigned)(g + 1), d = c + 1;
      triangle(s, a, c, b, PT_MAT_ground);
      triangle(s, b, c, d, PT_MAT_ground);
    }
  int boxes = g * g / 400 + 8;
  for (int k = 0; k < boxes; k++) {
    float cx = 1.8f * rnd() - 0.9f, cz = 1.8f * rnd() - 0.9f;
    float w = 0.01f + 0.04f * rnd(), h = 0.02f + 0.15f * rnd();
    float y0 = terrain_height(cx, cz) - 0.02f;
    unsigned base = (unsigned)s->nv;
    for (int c = 0; c < 8; c++)
      vertex(s, cx + (c & 1 ? w : -w), y0 + (c & 2 ? h : 0),
             cz + (c & 4 ? w : -w));
    box_faces(s, base, PT_MAT_box);
  }
  bounds(s);
  s->sky = 1;
  /* From above one corner, towards the middle, steeper than raytree-ao's
   * view so that the terrain fills the frame and few camera rays miss. */
  float c[3], ext = 0;
  for (int k = 0; k < 3; k++) {
    c[k] = 0.5f * (s->lo[k] + s->hi[k]);
    ext = fmaxf(ext, s->hi[k] - s->lo[k]);
  }
  float eye[3] = {c[0] + 0.32f * ext, c[1] + 0.42f * ext, c[2] + 0.40f * ext};
  look_at(s, eye, c, 0.45f);
}

/* One wall of the room: an n x n grid of quads from corner o along the
 * edges a and b; with light set, its middle cells are the light. */
static void wall(pt_scene_t *s, const float o[3], const float a[3],
                 const float b[3], int n, pt_material_t m, int light) {
  unsigned base = (unsigned)s->nv;
  for (int j = 0; j <= n; j++)
    for (int i = 0; i <= n; i++)
      vertex(s, o[0] + a[0] * i / n + b[0] * j / n,
             o[1] + a[1] * i / n + b[1] * j / n,
             o[2] + a[2] * i / n + b[2] * j / n);
  for (int j = 0; j < n; j++)
    for (int i = 0; i < n; i++) {
      unsigned p = base + (unsigned)(j * (n + 1) + i), q = p + 1,
               r = p + (unsigned)(n + 1), t = r + 1;
      /* the middle cells of the ceiling glow */
      int lit =
          light && 4 * i >= n && 4 * i < 3 * n && 4 * j >= n && 4 * j < 3 * n;
      pt_material_t cm = lit ? PT_MAT_light : m;
      triangle(s, p, r, q, cm);
      triangle(s, q, r, t, cm);
    }
}

static int load_obj(pt_scene_t *s, const char *path) {
  FILE *f = fopen(path, "r");
  if (f == NULL)
    return -1;
  char line[4096];
  size_t first_v = s->nv;
  while (fgets(line, sizeof(line), f)) {
    if (line[0] == 'v' && line[1] == ' ') {
      float x, y, z;
      if (sscanf(line + 2, "%f %f %f", &x, &y, &z) == 3)
        vertex(s, x, y, z);
    } else if (line[0] == 'f' && line[1] == ' ') {
      long idx[64];
      int n = 0;
      char *save = NULL;
      for (char *tok = strtok_r(line + 2, " \t\r\n", &save); tok && n < 64;
           tok = strtok_r(NULL, " \t\r\n", &save)) {
        long i = strtol(tok, NULL, 10);
        idx[n++] = i < 0 ? (long)(s->nv - first_v) + i : i - 1;
      }
      for (int k = 0; k < n; k++)
        if (idx[k] < 0 || idx[k] >= (long)(s->nv - first_v)) {
          fclose(f);
          return -1; /* a face naming a vertex not (yet) defined */
        }
      for (int k = 2; k < n; k++)
        triangle(s, (unsigned)(first_v + idx[0]),
                 (unsigned)(first_v + idx[k - 1]), (unsigned)(first_v + idx[k]),
                 PT_MAT_bunny);
    }
  }
  fclose(f);
  return s->nt > 0 ? 0 : -1;
}

int pt_scene_room(pt_scene_t *s, const char *obj_path) {
  memset(s, 0, sizeof(*s));
  if (load_obj(s, obj_path) != 0)
    return -1;
  /* Scale the mesh to 1.1 across and stand it on the floor y = -1. */
  bounds(s);
  float ext = 0, c[3];
  for (int k = 0; k < 3; k++) {
    ext = fmaxf(ext, s->hi[k] - s->lo[k]);
    c[k] = 0.5f * (s->lo[k] + s->hi[k]);
  }
  float scale = 1.1f / ext;
  for (size_t i = 0; i < s->nv; i++) {
    float *p = s->v + 3 * i;
    p[0] = (p[0] - c[0]) * scale;
    p[1] = (p[1] - s->lo[1]) * scale - 1.0f;
    p[2] = (p[2] - c[2]) * scale - 0.2f;
  }
  /* The room: [-1, 1]^3, every wall an 8 x 8 grid. */
  const int n = 8;
  wall(s, (float[3]){-1, -1, -1}, (float[3]){2, 0, 0}, (float[3]){0, 0, 2}, n,
       PT_MAT_white, 0); /* floor */
  wall(s, (float[3]){-1, 1, -1}, (float[3]){2, 0, 0}, (float[3]){0, 0, 2}, n,
       PT_MAT_white, 1); /* ceiling with the light */
  wall(s, (float[3]){-1, -1, -1}, (float[3]){2, 0, 0}, (float[3]){0, 2, 0}, n,
       PT_MAT_white, 0); /* back */
  wall(s, (float[3]){-1, -1, 1}, (float[3]){2, 0, 0}, (float[3]){0, 2, 0}, n,
       PT_MAT_white, 0); /* front, behind the camera */
  wall(s, (float[3]){-1, -1, -1}, (float[3]){0, 2, 0}, (float[3]){0, 0, 2}, n,
       PT_MAT_red, 0); /* left */
  wall(s, (float[3]){1, -1, -1}, (float[3]){0, 2, 0}, (float[3]){0, 0, 2}, n,
       PT_MAT_green, 0); /* right */
  bounds(s);
  s->sky = 0;
  look_at(s, (float[3]){0, 0, 0.97f}, (float[3]){0, -0.2f, -1}, 0.75f);
  return 0;
}

RTCScene pt_scene_bvh(RTCDevice dev, const pt_scene_t *s) {
  RTCScene scene = rtcNewScene(dev);
  RTCGeometry geom = rtcNewGeometry(dev, RTC_GEOMETRY_TYPE_TRIANGLE);
  float *v = rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_VERTEX, 0,
                                     RTC_FORMAT_FLOAT3, 12, s->nv);
  unsigned *t = rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_INDEX, 0,
                                        RTC_FORMAT_UINT3, 12, s->nt);
  memcpy(v, s->v, 12 * s->nv);
  memcpy(t, s->tri, 12 * s->nt);
  rtcCommitGeometry(geom);
  rtcAttachGeometry(scene, geom);
  rtcReleaseGeometry(geom);
  rtcCommitScene(scene);
  return scene;
}

void pt_scene_normal(const pt_scene_t *s, unsigned prim, float n[3]) {
  const unsigned *t = s->tri + 3 * (size_t)prim;
  const float *a = s->v + 3 * (size_t)t[0], *b = s->v + 3 * (size_t)t[1],
              *c = s->v + 3 * (size_t)t[2];
  float e1[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
  float e2[3] = {c[0] - a[0], c[1] - a[1], c[2] - a[2]};
  cross(e1, e2, n);
  normalize(n);
}

void pt_scene_free(pt_scene_t *s) {
  free(s->v);
  free(s->tri);
  free(s->mat);
  memset(s, 0, sizeof(*s));
}
