/* raytree-ao: does the ray tree help a real tracer? Ambient occlusion
 * through Embree 3, traced in four orders (docs/bench/ao.md):
 *   (a) the order the rays were made in;
 *   (b) the order of raytreed's perm;
 *   (c) leaf by leaf, each leaf's rays in Embree packets of 16;
 *   (d) a flat sort by a 64-bit Morton key of quantized origin and
 *       direction, the origin-direction key Meister et al. (I3D 2020)
 *       compared, as the competing technique;
 * and, for scale, (s) the rays shuffled: a renderer's AO rays come out of
 * pixel order, each pixel's rays sharing an origin, which is coherent
 * already; a shuffled batch is the truly incoherent case.
 * Every order must give the same occlusion for every ray (it checks), and
 * so the same image, written as a PNG.
 *
 * usage: raytree-ao --socket PATH [--size G | --obj FILE] [--width W]
 *          [--height H] [--spp S] [--png OUT.png] [--reps N] [--json]
 * --size G: a G x G displaced terrain (2 G^2 triangles) with boxes on it. */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include <embree3/rtcore.h>
#include <zlib.h>

#include "raytree/client.h"
#include "raytree/version.h"
#include "util.h"

static uint64_t rng_state = 88172645463325252ull;
static float rnd(void) {
  rng_state ^= rng_state << 13;
  rng_state ^= rng_state >> 7;
  rng_state ^= rng_state << 17;
  return (float)(rng_state >> 40) / 16777216.0f;
}

/* ---- scene -------------------------------------------------------- */

typedef struct {
  float *v;       /* vertices, 3 floats each */
  unsigned *tri;  /* triangles, 3 indices each */
  size_t nv, nt, cap_v, cap_t;
  float lo[3], hi[3];
} mesh_t;

static void mesh_vertex(mesh_t *m, float x, float y, float z) {
  if (m->nv == m->cap_v) {
    m->cap_v = m->cap_v ? 2 * m->cap_v : 4096;
    m->v = realloc(m->v, 12 * m->cap_v);
  }
  float *p = m->v + 3 * m->nv++;
  p[0] = x, p[1] = y, p[2] = z;
}

static void mesh_tri(mesh_t *m, unsigned a, unsigned b, unsigned c) {
  if (m->nt == m->cap_t) {
    m->cap_t = m->cap_t ? 2 * m->cap_t : 4096;
    m->tri = realloc(m->tri, 12 * m->cap_t);
  }
  unsigned *t = m->tri + 3 * m->nt++;
  t[0] = a, t[1] = b, t[2] = c;
}

static float terrain_height(float x, float z) {
  return 0.08f * sinf(3.1f * x) * cosf(2.3f * z) +
         0.04f * sinf(11.0f * x + 1.3f) * sinf(9.0f * z) +
         0.015f * cosf(37.0f * x) * sinf(41.0f * z + 0.7f);
}

/* A G x G terrain over [-1, 1]^2 and G^2 / 400 boxes standing on it. */
static void make_terrain(mesh_t *m, int g) {
  for (int j = 0; j <= g; j++)
    for (int i = 0; i <= g; i++) {
      float x = -1 + 2.0f * i / g, z = -1 + 2.0f * j / g;
      mesh_vertex(m, x, terrain_height(x, z), z);
    }
  for (int j = 0; j < g; j++)
    for (int i = 0; i < g; i++) {
      unsigned a = (unsigned)(j * (g + 1) + i), b = a + 1,
               c = a + (unsigned)(g + 1), d = c + 1;
      mesh_tri(m, a, c, b);
      mesh_tri(m, b, c, d);
    }
  int boxes = g * g / 400 + 8;
  for (int k = 0; k < boxes; k++) {
    float cx = 1.8f * rnd() - 0.9f, cz = 1.8f * rnd() - 0.9f;
    float s = 0.01f + 0.04f * rnd(), h = 0.02f + 0.15f * rnd();
    float y0 = terrain_height(cx, cz) - 0.02f;
    unsigned base = (unsigned)m->nv;
    for (int c = 0; c < 8; c++)
      mesh_vertex(m, cx + (c & 1 ? s : -s), y0 + (c & 2 ? h : 0),
                  cz + (c & 4 ? s : -s));
    static const unsigned f[12][3] = {{0, 1, 3}, {0, 3, 2}, {4, 6, 7},
                                      {4, 7, 5}, {0, 4, 5}, {0, 5, 1},
                                      {2, 3, 7}, {2, 7, 6}, {0, 2, 6},
                                      {0, 6, 4}, {1, 5, 7}, {1, 7, 3}};
    for (int t = 0; t < 12; t++)
      mesh_tri(m, base + f[t][0], base + f[t][1], base + f[t][2]);
  }
}

/* A Wavefront OBJ: v and f lines, polygons fanned into triangles. */
static int load_obj(mesh_t *m, const char *path) {
  FILE *f = fopen(path, "r");
  if (f == NULL)
    return -1;
  char line[4096];
  while (fgets(line, sizeof(line), f)) {
    if (line[0] == 'v' && line[1] == ' ') {
      float x, y, z;
      if (sscanf(line + 2, "%f %f %f", &x, &y, &z) == 3)
        mesh_vertex(m, x, y, z);
    } else if (line[0] == 'f' && line[1] == ' ') {
      long idx[64];
      int n = 0;
      for (char *tok = strtok(line + 2, " \t\r\n"); tok && n < 64;
           tok = strtok(NULL, " \t\r\n")) {
        long i = strtol(tok, NULL, 10);
        idx[n++] = i < 0 ? (long)m->nv + i : i - 1;
      }
      for (int k = 2; k < n; k++)
        mesh_tri(m, (unsigned)idx[0], (unsigned)idx[k - 1], (unsigned)idx[k]);
    }
  }
  fclose(f);
  return m->nt > 0 ? 0 : -1;
}

static void mesh_bounds(mesh_t *m) {
  for (int k = 0; k < 3; k++)
    m->lo[k] = INFINITY, m->hi[k] = -INFINITY;
  for (size_t i = 0; i < m->nv; i++)
    for (int k = 0; k < 3; k++) {
      m->lo[k] = fminf(m->lo[k], m->v[3 * i + k]);
      m->hi[k] = fmaxf(m->hi[k], m->v[3 * i + k]);
    }
}

static RTCScene build_bvh(RTCDevice dev, const mesh_t *m) {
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

/* ---- rays ---------------------------------------------------------- */

typedef struct {
  float *o, *d;   /* n x 3 each */
  size_t n;
  float tfar;     /* AO radius */
  uint32_t *pixel_of; /* the pixel each AO ray shades */
} rays_t;

/* Primary rays of a W x H camera looking at the scene; for each hit, spp
 * cosine-weighted AO rays about the surface normal. */
static void make_rays(RTCScene scene, const mesh_t *m, int w, int h, int spp,
                      rays_t *r, uint32_t *n_hits) {
  float c[3], ext = 0;
  for (int k = 0; k < 3; k++) {
    c[k] = 0.5f * (m->lo[k] + m->hi[k]);
    ext = fmaxf(ext, m->hi[k] - m->lo[k]);
  }
  float eye[3] = {c[0] + 0.45f * ext, c[1] + 0.35f * ext, c[2] + 0.55f * ext};
  float fwd[3] = {c[0] - eye[0], c[1] - eye[1], c[2] - eye[2]};
  float fl = sqrtf(fwd[0] * fwd[0] + fwd[1] * fwd[1] + fwd[2] * fwd[2]);
  for (int k = 0; k < 3; k++)
    fwd[k] /= fl;
  float right[3] = {fwd[2], 0, -fwd[0]}, rl = sqrtf(fwd[2] * fwd[2] +
                                                     fwd[0] * fwd[0]);
  right[0] /= rl, right[2] /= rl;
  float up[3] = {fwd[1] * right[2] - fwd[2] * right[1],
                 fwd[2] * right[0] - fwd[0] * right[2],
                 fwd[0] * right[1] - fwd[1] * right[0]};
  size_t cap = (size_t)w * h * spp;
  r->o = malloc(12 * cap + 12);
  r->d = malloc(12 * cap + 12);
  r->pixel_of = malloc(4 * cap + 4);
  r->n = 0;
  r->tfar = 0.15f * ext;
  *n_hits = 0;
  struct RTCIntersectContext ctx;
  rtcInitIntersectContext(&ctx);
  for (int y = 0; y < h; y++)
    for (int x = 0; x < w; x++) {
      float sx = (2.0f * (x + 0.5f) / w - 1) * 0.6f * w / h;
      float sy = (1 - 2.0f * (y + 0.5f) / h) * 0.6f;
      struct RTCRayHit rh;
      memset(&rh, 0, sizeof(rh));
      rh.ray.org_x = eye[0], rh.ray.org_y = eye[1], rh.ray.org_z = eye[2];
      rh.ray.dir_x = fwd[0] + sx * right[0] + sy * up[0];
      rh.ray.dir_y = fwd[1] + sx * right[1] + sy * up[1];
      rh.ray.dir_z = fwd[2] + sx * right[2] + sy * up[2];
      rh.ray.tnear = 0, rh.ray.tfar = INFINITY, rh.ray.mask = 0xffffffff;
      rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
      rtcIntersect1(scene, &ctx, &rh);
      if (rh.hit.geomID == RTC_INVALID_GEOMETRY_ID)
        continue;
      (*n_hits)++;
      float p[3] = {rh.ray.org_x + rh.ray.tfar * rh.ray.dir_x,
                    rh.ray.org_y + rh.ray.tfar * rh.ray.dir_y,
                    rh.ray.org_z + rh.ray.tfar * rh.ray.dir_z};
      float n[3] = {rh.hit.Ng_x, rh.hit.Ng_y, rh.hit.Ng_z};
      float nl = sqrtf(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
      if (n[0] * rh.ray.dir_x + n[1] * rh.ray.dir_y + n[2] * rh.ray.dir_z > 0)
        nl = -nl; /* face the camera */
      for (int k = 0; k < 3; k++)
        n[k] /= nl;
      /* A basis about n, then cosine-weighted directions. */
      float t[3] = {fabsf(n[0]) > 0.9f ? 0.0f : 1.0f,
                    fabsf(n[0]) > 0.9f ? 1.0f : 0.0f, 0};
      float b1[3] = {n[1] * t[2] - n[2] * t[1], n[2] * t[0] - n[0] * t[2],
                     n[0] * t[1] - n[1] * t[0]};
      float bl = sqrtf(b1[0] * b1[0] + b1[1] * b1[1] + b1[2] * b1[2]);
      for (int k = 0; k < 3; k++)
        b1[k] /= bl;
      float b2[3] = {n[1] * b1[2] - n[2] * b1[1], n[2] * b1[0] - n[0] * b1[2],
                     n[0] * b1[1] - n[1] * b1[0]};
      for (int s = 0; s < spp; s++) {
        float u1 = rnd(), u2 = rnd(), rr = sqrtf(u1), phi = 6.2831853f * u2;
        float a = rr * cosf(phi), bb = rr * sinf(phi), cz = sqrtf(1 - u1);
        float *o = r->o + 3 * r->n, *d = r->d + 3 * r->n;
        for (int k = 0; k < 3; k++) {
          o[k] = p[k] + 1e-4f * ext * n[k];
          d[k] = a * b1[k] + bb * b2[k] + cz * n[k];
        }
        r->pixel_of[r->n++] = (uint32_t)(y * w + x);
      }
    }
}

/* ---- the four orders ------------------------------------------------ */

/* Traces rays order[0 .. n) one at a time; hit[i] = occluded. */
static double trace_single(RTCScene scene, const rays_t *r,
                           const uint32_t *order, uint8_t *hit) {
  struct RTCIntersectContext ctx;
  rtcInitIntersectContext(&ctx);
  double t0 = rt_now_s();
  for (size_t k = 0; k < r->n; k++) {
    size_t i = order ? order[k] : k;
    struct RTCRay ray;
    ray.org_x = r->o[3 * i], ray.org_y = r->o[3 * i + 1],
    ray.org_z = r->o[3 * i + 2];
    ray.dir_x = r->d[3 * i], ray.dir_y = r->d[3 * i + 1],
    ray.dir_z = r->d[3 * i + 2];
    ray.tnear = 0, ray.tfar = r->tfar, ray.time = 0, ray.mask = 0xffffffff;
    ray.id = 0, ray.flags = 0;
    rtcOccluded1(scene, &ctx, &ray);
    hit[i] = ray.tfar < 0;
  }
  return rt_now_s() - t0;
}

/* Traces each group [starts[g], starts[g] + counts[g]) of order in
 * packets of 16 (the last one masked). */
static double trace_packets(RTCScene scene, const rays_t *r,
                            const uint32_t *order, const uint32_t *starts,
                            const uint32_t *counts, uint32_t n_groups,
                            uint8_t *hit) {
  struct RTCIntersectContext ctx;
  rtcInitIntersectContext(&ctx);
  struct RTCRay16 p;
  int valid[16];
  double t0 = rt_now_s();
  for (uint32_t g = 0; g < n_groups; g++)
    for (uint32_t at = 0; at < counts[g]; at += 16) {
      uint32_t lanes = counts[g] - at < 16 ? counts[g] - at : 16;
      for (int l = 0; l < 16; l++) {
        uint32_t i = order[starts[g] + at + (l < (int)lanes ? (uint32_t)l : 0)];
        valid[l] = l < (int)lanes ? -1 : 0;
        p.org_x[l] = r->o[3 * i], p.org_y[l] = r->o[3 * i + 1],
        p.org_z[l] = r->o[3 * i + 2];
        p.dir_x[l] = r->d[3 * i], p.dir_y[l] = r->d[3 * i + 1],
        p.dir_z[l] = r->d[3 * i + 2];
        p.tnear[l] = 0, p.tfar[l] = r->tfar, p.time[l] = 0;
        p.mask[l] = 0xffffffff, p.id[l] = 0, p.flags[l] = 0;
      }
      rtcOccluded16(valid, scene, &ctx, &p);
      for (uint32_t l = 0; l < lanes; l++)
        hit[order[starts[g] + at + l]] = p.tfar[l] < 0;
    }
  return rt_now_s() - t0;
}

/* Spreads the low 10 or 16 bits of x for a Morton code. */
static uint64_t part1by2(uint64_t x) { /* 3 ways, 21 bits */
  x &= 0x1fffff;
  x = (x | x << 32) & 0x1f00000000ffffull;
  x = (x | x << 16) & 0x1f0000ff0000ffull;
  x = (x | x << 8) & 0x100f00f00f00f00full;
  x = (x | x << 4) & 0x10c30c30c30c30c3ull;
  x = (x | x << 2) & 0x1249249249249249ull;
  return x;
}
static uint64_t part1by1(uint64_t x) { /* 2 ways, 32 bits */
  x &= 0xffffffff;
  x = (x | x << 16) & 0x0000ffff0000ffffull;
  x = (x | x << 8) & 0x00ff00ff00ff00ffull;
  x = (x | x << 4) & 0x0f0f0f0f0f0f0f0full;
  x = (x | x << 2) & 0x3333333333333333ull;
  x = (x | x << 1) & 0x5555555555555555ull;
  return x;
}

/* The competing order: a 64-bit key, the Morton code of the origin
 * quantized to 10 bits an axis (30 bits) above the Morton code of the
 * direction's octahedral map quantized to 16 bits a coordinate (32 bits);
 * sorted by an LSD radix sort of (key, index). */
static double morton_order(const rays_t *r, const mesh_t *m, uint32_t *order) {
  double t0 = rt_now_s();
  uint64_t *key = malloc(8 * r->n), *k2 = malloc(8 * r->n);
  uint32_t *v2 = malloc(4 * r->n);
  for (size_t i = 0; i < r->n; i++) {
    uint64_t q[3];
    for (int k = 0; k < 3; k++) {
      float t = (r->o[3 * i + k] - m->lo[k]) / (m->hi[k] - m->lo[k] + 1e-30f);
      q[k] = (uint64_t)fminf(1023.0f, fmaxf(0.0f, t * 1024.0f));
    }
    const float *d = r->d + 3 * i;
    float s = fabsf(d[0]) + fabsf(d[1]) + fabsf(d[2]);
    float ox = d[0] / s, oy = d[1] / s;
    if (d[2] < 0) { /* fold the lower half of the octahedron */
      float tx = (1 - fabsf(oy)) * (ox >= 0 ? 1.0f : -1.0f);
      oy = (1 - fabsf(ox)) * (oy >= 0 ? 1.0f : -1.0f);
      ox = tx;
    }
    uint64_t du = (uint64_t)fminf(65535.0f, (ox * 0.5f + 0.5f) * 65536.0f);
    uint64_t dv = (uint64_t)fminf(65535.0f, (oy * 0.5f + 0.5f) * 65536.0f);
    key[i] = (part1by2(q[0]) | part1by2(q[1]) << 1 | part1by2(q[2]) << 2) << 32 |
             (part1by1(du) | part1by1(dv) << 1);
    order[i] = (uint32_t)i;
  }
  for (int shift = 0; shift < 64; shift += 8) {
    size_t cnt[257] = {0};
    for (size_t i = 0; i < r->n; i++)
      cnt[((key[i] >> shift) & 255) + 1]++;
    for (int b = 0; b < 256; b++)
      cnt[b + 1] += cnt[b];
    for (size_t i = 0; i < r->n; i++) {
      size_t at = cnt[(key[i] >> shift) & 255]++;
      k2[at] = key[i];
      v2[at] = order[i];
    }
    memcpy(key, k2, 8 * r->n);
    memcpy(order, v2, 4 * r->n);
  }
  free(key), free(k2), free(v2);
  return rt_now_s() - t0;
}

/* Orders the leaves by the Morton code of their first ray's origin
 * (10 bits an axis), so consecutive leaves are neighbours in space too;
 * fills starts/counts in that order. Returns the seconds it took. */
static double order_leaves(const rays_t *r, const mesh_t *m,
                           const rt_tree_t *t, uint32_t *starts,
                           uint32_t *counts) {
  double t0 = rt_now_s();
  uint32_t n = t->n_leaves;
  uint64_t *key = malloc(8 * (size_t)n + 8), *k2 = malloc(8 * (size_t)n + 8);
  for (uint32_t l = 0; l < n; l++) {
    uint32_t i = t->perm[t->first[t->leaves[l]]];
    uint64_t q[3];
    for (int k = 0; k < 3; k++) {
      float u = (r->o[3 * i + k] - m->lo[k]) / (m->hi[k] - m->lo[k] + 1e-30f);
      q[k] = (uint64_t)fminf(1023.0f, fmaxf(0.0f, u * 1024.0f));
    }
    /* key: Morton code above, leaf number below */
    key[l] = (part1by2(q[0]) | part1by2(q[1]) << 1 | part1by2(q[2]) << 2)
                 << 32 |
             l;
  }
  for (int shift = 0; shift < 64; shift += 16) {
    static uint32_t cnt[65537];
    memset(cnt, 0, sizeof(cnt));
    for (uint32_t l = 0; l < n; l++)
      cnt[((key[l] >> shift) & 0xffff) + 1]++;
    for (int b = 0; b < 65536; b++)
      cnt[b + 1] += cnt[b];
    for (uint32_t l = 0; l < n; l++)
      k2[cnt[(key[l] >> shift) & 0xffff]++] = key[l];
    memcpy(key, k2, 8 * (size_t)n);
  }
  for (uint32_t l = 0; l < n; l++) {
    uint32_t leaf = t->leaves[(uint32_t)key[l]];
    starts[l] = t->first[leaf];
    counts[l] = t->count[leaf];
  }
  free(key), free(k2);
  return rt_now_s() - t0;
}

/* ---- output -------------------------------------------------------- */

static void put32(uint8_t *p, uint32_t v) {
  p[0] = (uint8_t)(v >> 24), p[1] = (uint8_t)(v >> 16), p[2] = (uint8_t)(v >> 8);
  p[3] = (uint8_t)v;
}

static void png_chunk(FILE *f, const char *type, const uint8_t *data,
                      uint32_t len) {
  uint8_t b[8];
  put32(b, len);
  memcpy(b + 4, type, 4);
  fwrite(b, 1, 8, f);
  if (len)
    fwrite(data, 1, len, f);
  uint32_t crc = (uint32_t)crc32(0, (const Bytef *)type, 4);
  crc = (uint32_t)crc32(crc, data, len);
  put32(b, crc);
  fwrite(b, 1, 4, f);
}

/* A grey PNG of w x h bytes. */
static int write_png(const char *path, const uint8_t *grey, int w, int h) {
  FILE *f = fopen(path, "wb");
  if (f == NULL)
    return -1;
  size_t raw_len = (size_t)(w + 1) * h;
  uint8_t *raw = malloc(raw_len);
  for (int y = 0; y < h; y++) {
    raw[(size_t)y * (w + 1)] = 0; /* no filter */
    memcpy(raw + (size_t)y * (w + 1) + 1, grey + (size_t)y * w, (size_t)w);
  }
  uLongf zlen = compressBound(raw_len);
  uint8_t *z = malloc(zlen);
  compress2(z, &zlen, raw, raw_len, 6);
  uint8_t ihdr[13];
  put32(ihdr, (uint32_t)w);
  put32(ihdr + 4, (uint32_t)h);
  ihdr[8] = 8, ihdr[9] = 0, ihdr[10] = ihdr[11] = ihdr[12] = 0;
  fwrite("\x89PNG\r\n\x1a\n", 1, 8, f);
  png_chunk(f, "IHDR", ihdr, 13);
  png_chunk(f, "IDAT", z, (uint32_t)zlen);
  png_chunk(f, "IEND", NULL, 0);
  free(raw), free(z);
  return fclose(f);
}

static void usage(FILE *f) {
  fprintf(f,
          "usage: raytree-ao [--socket PATH] [--size G | --obj FILE] "
          "[--width W] [--height H]\n"
          "                  [--spp S] [--png OUT.png] [--reps N] "
          "[--timeout SECONDS] [--json]\n"
          "  --socket PATH       the daemon's Unix socket (default %s)\n"
          "  --size G            terrain of G x G cells (default 300)\n"
          "  --obj FILE          triangles of a Wavefront .obj instead\n"
          "  --width W, --height H  the image (default 320 x 240)\n"
          "  --spp S             AO rays a pixel (default 8)\n"
          "  --png OUT.png       write the AO image\n"
          "  --reps N            timed repetitions, 1 .. 31 (default 3)\n"
          "  --timeout SECONDS   give up on the daemon after this long "
          "(default %d)\n"
          "  --json              one JSON object instead of text\n"
          "  --help, --version\n",
          RT_DEFAULT_SOCKET, RT_CLIENT_TIMEOUT_MS / 1000);
}

/* A whole number in lo .. hi from flag's value v, or exit 2 saying so. */
static int number(const char *flag, const char *v, long lo, long hi) {
  char *end;
  long x = strtol(v, &end, 10);
  if (*end || end == v || x < lo || x > hi) {
    fprintf(stderr, "raytree-ao: %s takes a number in %ld .. %ld, got '%s'\n",
            flag, lo, hi, v);
    exit(2);
  }
  return (int)x;
}

int main(int argc, char **argv) {
  const char *socket_path = RT_DEFAULT_SOCKET, *obj = NULL, *png = NULL;
  int g = 300, w = 320, h = 240, spp = 8, reps = 3, json = 0;
  int timeout_ms = RT_CLIENT_TIMEOUT_MS;
  static const char *const valued[] = {"--socket", "--obj",  "--png",
                                       "--size",   "--width", "--height",
                                       "--spp",    "--reps", "--timeout"};
  for (int i = 1; i < argc; i++) {
    const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
    if (!strcmp(a, "--help") || !strcmp(a, "-h")) {
      usage(stdout);
      return 0;
    }
    if (!strcmp(a, "--version")) {
      printf("raytree-ao %s\n", RT_VERSION);
      return 0;
    }
    if (!strcmp(a, "--json")) {
      json = 1;
      continue;
    }
    int known = 0;
    for (size_t k = 0; k < sizeof(valued) / sizeof(*valued); k++)
      known |= !strcmp(a, valued[k]);
    if (!known) {
      fprintf(stderr, "raytree-ao: unknown option '%s' (see --help)\n", a);
      return 2;
    }
    if (v == NULL) {
      fprintf(stderr, "raytree-ao: %s needs a value\n", a);
      return 2;
    }
    i++;
    if (!strcmp(a, "--socket"))
      socket_path = v;
    else if (!strcmp(a, "--obj"))
      obj = v;
    else if (!strcmp(a, "--png"))
      png = v;
    else if (!strcmp(a, "--size"))
      g = number(a, v, 2, 4096);
    else if (!strcmp(a, "--width"))
      w = number(a, v, 1, 16384);
    else if (!strcmp(a, "--height"))
      h = number(a, v, 1, 16384);
    else if (!strcmp(a, "--spp"))
      spp = number(a, v, 1, 4096);
    else if (!strcmp(a, "--reps"))
      reps = number(a, v, 1, 31);
    else
      timeout_ms = 1000 * number(a, v, 1, 86400);
  }
  mesh_t m = {0};
  if (obj ? load_obj(&m, obj) : (make_terrain(&m, g), 0)) {
    fprintf(stderr, "raytree-ao: cannot read triangles from %s\n", obj);
    return 2;
  }
  mesh_bounds(&m);
  RTCDevice dev = rtcNewDevice("threads=1");
  RTCScene scene = build_bvh(dev, &m);
  rays_t r;
  uint32_t hits;
  make_rays(scene, &m, w, h, spp, &r, &hits);

  /* Classify with the daemon: the round trip is the cost of (b), (c). */
  rt_error_t err;
  rt_client_t *c = rt_client_connect_timeout(socket_path, timeout_ms, &err);
  if (c == NULL) {
    fprintf(stderr, "raytree-ao: %s: %s\n", rt_code_name(err.code), err.msg);
    return 1;
  }
  rt_batch_t batch = {r.o, r.d, r.n};
  rt_options_t opt;
  rt_options_default(&opt);
  rt_tree_t t;
  double classify[31], trace[4][31], morton_sort[31];
  for (int k = 0; k < reps; k++) {
    double t0 = rt_now_s();
    if (rt_client_build(c, &batch, &opt, &t, &err) != RT_EOK) {
      fprintf(stderr, "raytree-ao: %s: %s\n", rt_code_name(err.code), err.msg);
      return 1;
    }
    classify[k] = rt_now_s() - t0;
    if (k + 1 < reps)
      rt_tree_free(&t);
  }
  rt_client_close(c);
  uint32_t *lstart = malloc(4 * (t.n_leaves + 1)),
           *lcount = malloc(4 * (t.n_leaves + 1));
  for (uint32_t l = 0; l < t.n_leaves; l++) {
    lstart[l] = t.first[t.leaves[l]];
    lcount[l] = t.count[t.leaves[l]];
  }
  uint32_t *morton = malloc(4 * r.n + 4), *shuffled = malloc(4 * r.n + 4);
  for (size_t i = 0; i < r.n; i++)
    shuffled[i] = (uint32_t)i;
  for (size_t i = r.n; i > 1; i--) { /* Fisher-Yates */
    size_t j = (size_t)(rnd() * (float)i) % i;
    uint32_t x = shuffled[i - 1];
    shuffled[i - 1] = shuffled[j];
    shuffled[j] = x;
  }
  uint8_t *hit[6];
  for (int o = 0; o < 6; o++)
    hit[o] = calloc(r.n + 1, 1);
  double shuffled_s[31], spatial_s[31], leaf_sort_s[31];
  uint32_t *sstart = malloc(4 * (t.n_leaves + 1)),
           *scount = malloc(4 * (t.n_leaves + 1));
  for (int k = 0; k < reps; k++) {
    trace[0][k] = trace_single(scene, &r, NULL, hit[0]);
    trace[1][k] = trace_single(scene, &r, t.perm, hit[1]);
    trace[2][k] = trace_packets(scene, &r, t.perm, lstart, lcount, t.n_leaves,
                                hit[2]);
    morton_sort[k] = morton_order(&r, &m, morton);
    trace[3][k] = trace_single(scene, &r, morton, hit[3]);
    shuffled_s[k] = trace_single(scene, &r, shuffled, hit[4]);
    leaf_sort_s[k] = order_leaves(&r, &m, &t, sstart, scount);
    spatial_s[k] = trace_packets(scene, &r, t.perm, sstart, scount,
                                 t.n_leaves, hit[5]);
  }
  /* Every order must agree on every ray. */
  size_t differ = 0, occluded = 0;
  for (size_t i = 0; i < r.n; i++) {
    occluded += hit[0][i];
    for (int o = 1; o < 6; o++)
      differ += hit[o][i] != hit[0][i];
  }
  if (png) {
    uint8_t *img = malloc((size_t)w * h);
    uint32_t *open_rays = calloc((size_t)w * h, 4), *all = calloc((size_t)w * h, 4);
    for (size_t i = 0; i < r.n; i++) {
      all[r.pixel_of[i]]++;
      open_rays[r.pixel_of[i]] += !hit[2][i];
    }
    for (int p = 0; p < w * h; p++)
      img[p] = all[p] ? (uint8_t)(255.0 * open_rays[p] / all[p] + 0.5) : 40;
    write_png(png, img, w, h);
    free(img), free(open_rays), free(all);
  }
  double cl = rt_median(classify, (size_t)(reps)), ms = rt_median(morton_sort, (size_t)(reps));
  double ta = rt_median(trace[0], (size_t)(reps)), tb = rt_median(trace[1], (size_t)(reps)),
         tc = rt_median(trace[2], (size_t)(reps)), td = rt_median(trace[3], (size_t)(reps)),
         tsh = rt_median(shuffled_s, (size_t)(reps)), tsp = rt_median(spatial_s, (size_t)(reps)),
         lsort = rt_median(leaf_sort_s, (size_t)(reps));
  if (json)
    printf("{\"triangles\": %zu, \"rays\": %zu, \"hits\": %u, \"occluded\": "
           "%zu, \"differ\": %zu, \"leaves\": %u, \"classify_s\": %.6f, "
           "\"engine_s\": %.6f, \"morton_sort_s\": %.6f, \"trace_s\": "
           "{\"original\": %.6f, \"perm\": %.6f, \"leaf_packets\": %.6f, "
           "\"morton\": %.6f, \"shuffled\": %.6f, "
           "\"leaf_packets_spatial\": %.6f}, \"leaf_sort_s\": %.6f, "
           "\"net_speedup\": {\"perm\": %.4f, \"leaf_packets\": %.4f, "
           "\"morton\": %.4f, \"leaf_packets_spatial\": %.4f}, "
           "\"net_speedup_vs_shuffled\": {\"perm\": %.4f, "
           "\"leaf_packets\": %.4f, \"morton\": %.4f, "
           "\"leaf_packets_spatial\": %.4f}}\n",
           m.nt, r.n, hits, occluded, differ, t.n_leaves, cl,
           t.timings.total, ms, ta, tb, tc, td, tsh, tsp, lsort,
           ta / (tb + cl), ta / (tc + cl), ta / (td + ms),
           ta / (tsp + cl + lsort), tsh / (tb + cl), tsh / (tc + cl),
           tsh / (td + ms), tsh / (tsp + cl + lsort));
  else {
    printf("scene         %zu triangles%s%s\n", m.nt, obj ? " from " : "",
           obj ? obj : " (terrain and boxes)");
    printf("rays          %zu AO rays from %u hits (%dx%d, %d each), %.1f%% "
           "occluded\n",
           r.n, hits, w, h, spp, 100.0 * occluded / (r.n ? r.n : 1));
    printf("classify      raytreed round trip %.2f ms (engine %.2f ms), %u "
           "leaves; Morton sort %.2f ms\n",
           cl * 1e3, t.timings.total * 1e3, t.n_leaves, ms * 1e3);
    printf("trace ms      (a) original %.2f  (b) perm %.2f  (c) leaf packets "
           "%.2f  (d) Morton %.2f\n",
           ta * 1e3, tb * 1e3, tc * 1e3, td * 1e3);
    printf("              (s) shuffled %.2f  (c') leaves by origin %.2f "
           "(+%.2f ms leaf sort)\n",
           tsh * 1e3, tsp * 1e3, lsort * 1e3);
    printf("net speedup   (c') %.2fx over (a), %.2fx over (s)\n",
           ta / (tsp + cl + lsort), tsh / (tsp + cl + lsort));
    printf("net speedup   (b) %.2fx  (c) %.2fx  (d) %.2fx over (a), "
           "classification counted\n",
           ta / (tb + cl), ta / (tc + cl), ta / (td + ms));
    printf("              (b) %.2fx  (c) %.2fx  (d) %.2fx over (s)\n",
           tsh / (tb + cl), tsh / (tc + cl), tsh / (td + ms));
    printf("check         %s\n", differ ? "ORDERS DISAGREE" :
                                          "every order gives the same "
                                          "occlusion for every ray");
  }
  rt_tree_free(&t);
  rtcReleaseScene(scene);
  rtcReleaseDevice(dev);
  return differ ? 1 : 0;
}
