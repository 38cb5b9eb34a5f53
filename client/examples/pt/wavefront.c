/* The wavefront's shading (wavefront.h). */
#include "client/examples/pt/wavefront.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "client/examples/common/sample.h"

/* A uniform number in [0, 1) from (path, bounce, dimension): the
 * splitmix64 finalizer over the three packed into one word. */
static float rng(uint32_t path, int bounce, int dim) {
  uint64_t x = ((uint64_t)path << 32 | (uint64_t)bounce << 8 | (uint64_t)dim) +
               0x9e3779b97f4a7c15ull;
  x = (x ^ (x >> 30)) * 0xbf58476d1ce4e5b9ull;
  x = (x ^ (x >> 27)) * 0x94d049bb133111ebull;
  x ^= x >> 31;
  return (float)(x >> 40) * (1.0f / 16777216.0f);
}

void pt_paths_init(pt_paths_t *p, int w, int h, int spp) {
  p->n_paths = (size_t)w * (size_t)h * (size_t)spp;
  p->throughput = malloc(12 * p->n_paths + 12);
  p->radiance = calloc(3 * p->n_paths + 3, sizeof(float));
  if (p->throughput == NULL || p->radiance == NULL) {
    fprintf(stderr, "raytree-pt: out of memory for %zu paths\n", p->n_paths);
    exit(1);
  }
}

void pt_paths_free(pt_paths_t *p) {
  free(p->throughput);
  free(p->radiance);
  memset(p, 0, sizeof(*p));
}

void pt_camera_rays(const pt_scene_t *sc, int w, int h, int spp, pt_paths_t *p,
                    pt_stream_t *out) {
  pt_stream_reserve(out, p->n_paths);
  out->n = 0;
  float aspect = (float)w / (float)h;
  for (int y = 0; y < h; y++)
    for (int x = 0; x < w; x++)
      for (int s = 0; s < spp; s++) {
        uint32_t path = (uint32_t)(((size_t)y * w + x) * spp + s);
        float sx = (2 * (x + rng(path, 0, 0)) / w - 1) * sc->fov * aspect;
        float sy = (1 - 2 * (y + rng(path, 0, 1)) / h) * sc->fov;
        float *o = out->o + 3 * out->n, *d = out->d + 3 * out->n;
        for (int k = 0; k < 3; k++) {
          o[k] = sc->eye[k];
          d[k] = sc->fwd[k] + sx * sc->right[k] + sy * sc->up[k];
          p->throughput[3 * (size_t)path + k] = 1;
        }
        out->path[out->n++] = path;
      }
}

/* A photon's start: a point of the room's ceiling light (a light
 * triangle by the path's numbers, uniform on it), or of an area light
 * hovering over the middle half of the terrain, facing down. */
static void light_point(const pt_scene_t *sc, const uint32_t *lights,
                        size_t n_lights, uint32_t path, float o[3],
                        float n[3]) {
  float ext = 0, u1 = rng(path, 0, 0), u2 = rng(path, 0, 1);
  for (int k = 0; k < 3; k++)
    ext = fmaxf(ext, sc->m.hi[k] - sc->m.lo[k]);
  if (n_lights == 0) { /* the terrain's area light */
    for (int k = 0; k < 3; k++)
      n[k] = k == 1 ? -1.0f : 0.0f;
    o[0] = sc->m.lo[0] + (0.25f + 0.5f * u1) * (sc->m.hi[0] - sc->m.lo[0]);
    o[2] = sc->m.lo[2] + (0.25f + 0.5f * u2) * (sc->m.hi[2] - sc->m.lo[2]);
    o[1] = sc->m.hi[1] + 0.1f * ext;
    return;
  }
  uint32_t prim =
      lights[(size_t)(rng(path, 0, 2) * (float)n_lights) % n_lights];
  const unsigned *t = sc->m.tri + 3 * (size_t)prim;
  float su = sqrtf(u1), b1 = 1 - su, b2 = u2 * su; /* uniform barycentrics */
  pt_scene_normal(sc, prim, n);
  if (n[1] > 0) /* the ceiling's light shines down */
    for (int k = 0; k < 3; k++)
      n[k] = -n[k];
  for (int k = 0; k < 3; k++)
    o[k] = (1 - b1 - b2) * sc->m.v[3 * t[0] + k] + b1 * sc->m.v[3 * t[1] + k] +
           b2 * sc->m.v[3 * t[2] + k] + 1e-4f * ext * n[k];
}

void pt_light_rays(const pt_scene_t *sc, pt_paths_t *p, pt_stream_t *out) {
  uint32_t *lights = malloc(4 * sc->m.nt + 4);
  size_t n_lights = 0;
  if (lights == NULL) {
    fprintf(stderr, "raytree-pt: out of memory for the lights\n");
    exit(1);
  }
  for (size_t t = 0; !sc->sky && t < sc->m.nt; t++)
    if (sc->m.tag[t] == PT_MAT_light)
      lights[n_lights++] = (uint32_t)t;
  pt_stream_reserve(out, p->n_paths);
  out->n = 0;
  for (size_t path = 0; path < p->n_paths; path++) {
    float *o = out->o + 3 * out->n, *d = out->d + 3 * out->n, n[3];
    light_point(sc, lights, n_lights, (uint32_t)path, o, n);
    demo_cosine_dir(n, rng((uint32_t)path, 0, 3), rng((uint32_t)path, 0, 4), d);
    for (int k = 0; k < 3; k++)
      p->throughput[3 * path + k] = 1;
    out->path[out->n++] = (uint32_t)path;
  }
  free(lights);
}

/* The sky: a gradient from a pale horizon to a blue zenith, a broad sun,
 * dark below the horizon. */
static void sky(const float d[3], float c[3]) {
  static const float sun[3] = {0.42f, 0.80f, 0.43f};
  float l = sqrtf(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
  float y = d[1] / l, s = (d[0] * sun[0] + d[1] * sun[1] + d[2] * sun[2]) / l;
  float t = fmaxf(0.0f, y), glow = s > 0 ? 3.0f * powf(s, 16.0f) : 0.0f;
  static const float horizon[3] = {0.85f, 0.85f, 0.90f},
                     zenith[3] = {0.30f, 0.50f, 0.95f};
  for (int k = 0; k < 3; k++)
    c[k] = y < 0 ? 0.15f : horizon[k] + (zenith[k] - horizon[k]) * t + glow;
}

void pt_shade(const pt_scene_t *sc, const pt_stream_t *in, const pt_hit_t *hit,
              int bounce, int bounces, pt_paths_t *p, pt_stream_t *out) {
  float ext = 0;
  for (int k = 0; k < 3; k++)
    ext = fmaxf(ext, sc->m.hi[k] - sc->m.lo[k]);
  size_t n_in = in->n; /* in may be out: compaction in place */
  pt_stream_reserve(out, n_in);
  out->n = 0;
  for (size_t j = 0; j < n_in; j++) {
    uint32_t path = in->path[j];
    float *thr = p->throughput + 3 * (size_t)path,
          *rad = p->radiance + 3 * (size_t)path;
    float o[3], d[3];
    memcpy(o, in->o + 3 * j, 12);
    memcpy(d, in->d + 3 * j, 12);
    if (hit[j].prim == PT_MISS) {
      float c[3] = {0, 0, 0};
      if (sc->sky)
        sky(d, c);
      for (int k = 0; k < 3; k++)
        rad[k] += thr[k] * c[k];
      continue;
    }
    const pt_material_desc_t *m = &pt_materials[sc->m.tag[hit[j].prim]];
    for (int k = 0; k < 3; k++) {
      rad[k] += thr[k] * m->emission[k];
      thr[k] *= m->albedo[k];
    }
    int next = bounce + 1;
    float live = fmaxf(thr[0], fmaxf(thr[1], thr[2]));
    if (next > bounces || live <= 0)
      continue;
    if (next >= 2) { /* Russian roulette */
      float keep = fminf(0.95f, live);
      if (rng(path, next, 2) >= keep)
        continue;
      for (int k = 0; k < 3; k++)
        thr[k] /= keep;
    }
    float n[3];
    pt_scene_normal(sc, hit[j].prim, n);
    if (!(n[0] == n[0])) /* a degenerate triangle: turn back */
      for (int k = 0; k < 3; k++)
        n[k] = -d[k];
    if (n[0] * d[0] + n[1] * d[1] + n[2] * d[2] > 0)
      for (int k = 0; k < 3; k++)
        n[k] = -n[k]; /* face the side the ray came from */
    float *no = out->o + 3 * out->n, *nd = out->d + 3 * out->n;
    for (int k = 0; k < 3; k++)
      no[k] = o[k] + hit[j].t * d[k] + 1e-4f * ext * n[k];
    demo_cosine_dir(n, rng(path, next, 0), rng(path, next, 1), nd);
    out->path[out->n++] = path;
  }
}

static uint8_t tone(float x) {
  x = x / (1 + x); /* Reinhard */
  return (uint8_t)(255.0f * powf(fminf(1.0f, fmaxf(0.0f, x)), 1 / 2.2f) + 0.5f);
}

void pt_image(const pt_paths_t *p, int w, int h, int spp, uint8_t *rgb) {
  for (size_t px = 0; px < (size_t)w * (size_t)h; px++)
    for (int k = 0; k < 3; k++) {
      float sum = 0;
      for (int s = 0; s < spp; s++)
        sum += p->radiance[3 * (px * (size_t)spp + (size_t)s) + k];
      rgb[3 * px + k] = tone(1.6f * sum / (float)spp);
    }
}
