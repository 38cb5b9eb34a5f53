/* The scenes of raytree-pt (scene.h). The terrain is raytree-ao's, made
 * with the same random sequence, so the two demos trace the same
 * triangles at the same --size. */
#include "client/examples/pt/scene.h"

#include <math.h>
#include <string.h>

const pt_material_desc_t pt_materials[PT_MAT_COUNT] = {
#define XX(name, ar, ag, ab, er, eg, eb) {{ar, ag, ab}, {er, eg, eb}},
    PT_MATERIAL_MAP(XX)
#undef XX
};

static unsigned vertex(pt_scene_t *s, float x, float y, float z) {
  return demo_mesh_vertex(&s->m, x, y, z);
}

static void triangle(pt_scene_t *s, unsigned a, unsigned b, unsigned c,
                     pt_material_t m) {
  demo_mesh_triangle(&s->m, a, b, c, (uint8_t)m);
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

void pt_scene_terrain(pt_scene_t *s, int g) {
  memset(s, 0, sizeof(*s));
  demo_rng_t rng = {DEMO_RNG_SEED}; /* raytree-ao's: its boxes stand here */
  demo_terrain(&s->m, g, &rng, PT_MAT_ground, PT_MAT_box);
  demo_mesh_bounds(&s->m);
  s->sky = 1;
  /* From above one corner, towards the middle, steeper than raytree-ao's
   * view so that the terrain fills the frame and few camera rays miss. */
  float c[3], ext = 0;
  for (int k = 0; k < 3; k++) {
    c[k] = 0.5f * (s->m.lo[k] + s->m.hi[k]);
    ext = fmaxf(ext, s->m.hi[k] - s->m.lo[k]);
  }
  float eye[3] = {c[0] + 0.32f * ext, c[1] + 0.42f * ext, c[2] + 0.40f * ext};
  look_at(s, eye, c, 0.45f);
}

/* One wall of the room: an n x n grid of quads from corner o along the
 * edges a and b; with light set, its middle cells are the light. */
static void wall(pt_scene_t *s, const float o[3], const float a[3],
                 const float b[3], int n, pt_material_t m, int light) {
  unsigned base = (unsigned)s->m.nv;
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

int pt_scene_room(pt_scene_t *s, const char *obj_path) {
  memset(s, 0, sizeof(*s));
  if (demo_load_obj(&s->m, obj_path, PT_MAT_bunny) != 0)
    return -1;
  /* Scale the mesh to 1.1 across and stand it on the floor y = -1. */
  demo_mesh_bounds(&s->m);
  float ext = 0, c[3];
  for (int k = 0; k < 3; k++) {
    ext = fmaxf(ext, s->m.hi[k] - s->m.lo[k]);
    c[k] = 0.5f * (s->m.lo[k] + s->m.hi[k]);
  }
  float scale = 1.1f / ext;
  for (size_t i = 0; i < s->m.nv; i++) {
    float *p = s->m.v + 3 * i;
    p[0] = (p[0] - c[0]) * scale;
    p[1] = (p[1] - s->m.lo[1]) * scale - 1.0f;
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
  demo_mesh_bounds(&s->m);
  s->sky = 0;
  look_at(s, (float[3]){0, 0, 0.97f}, (float[3]){0, -0.2f, -1}, 0.75f);
  return 0;
}

RTCScene pt_scene_bvh(RTCDevice dev, const pt_scene_t *s) {
  return demo_mesh_bvh(dev, &s->m);
}

void pt_scene_normal(const pt_scene_t *s, unsigned prim, float n[3]) {
  const unsigned *t = s->m.tri + 3 * (size_t)prim;
  const float *a = s->m.v + 3 * (size_t)t[0], *b = s->m.v + 3 * (size_t)t[1],
              *c = s->m.v + 3 * (size_t)t[2];
  float e1[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
  float e2[3] = {c[0] - a[0], c[1] - a[1], c[2] - a[2]};
  cross(e1, e2, n);
  normalize(n);
}

void pt_scene_free(pt_scene_t *s) {
  demo_mesh_free(&s->m);
  memset(s, 0, sizeof(*s));
}
