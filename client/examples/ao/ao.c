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

#include "../common/mesh.h"
#include "../common/morton.h"
#include "../common/png.h"
#include "../common/sample.h"
#include "raytree/client.h"
#include "raytree/version.h"
#include "util.h"

/* One sequence for the terrain's boxes, the AO rays and the shuffle, in
 * that order; raytree-pt's terrain starts it afresh the same way. */
static demo_rng_t rng = {DEMO_RNG_SEED};

/* ---- rays ---------------------------------------------------------- */

typedef struct {
  float *o, *d; /* n x 3 each */
  size_t n;
  float tfar;         /* AO radius */
  uint32_t *pixel_of; /* the pixel each AO ray shades */
} rays_t;

/* Primary rays of a W x H camera looking at the scene; for each hit, spp
 * cosine-weighted AO rays about the surface normal. */
static void make_rays(RTCScene scene, const demo_mesh_t *m, int w, int h,
                      int spp, rays_t *r, uint32_t *n_hits) {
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
  float right[3] = {fwd[2], 0, -fwd[0]},
        rl = sqrtf(fwd[2] * fwd[2] + fwd[0] * fwd[0]);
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
      for (int s = 0; s < spp; s++) {
        float u1 = demo_rnd(&rng), u2 = demo_rnd(&rng);
        float *o = r->o + 3 * r->n, *d = r->d + 3 * r->n;
        demo_cosine_dir(n, u1, u2, d);
        for (int k = 0; k < 3; k++)
          o[k] = p[k] + 1e-4f * ext * n[k];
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

static void usage(FILE *f) {
  fprintf(f,
          "usage: raytree-ao [--socket PATH] [--size G | --obj FILE] "
          "[--width W] [--height H]\n"
          "                  [--spp S] [--png OUT.png] [--reps N] "
          "[--timeout SECONDS] [--json]\n"
          "                  [--leaf-order key|index] [--shm]\n"
          "  --socket PATH       the daemon's Unix socket (default %s)\n"
          "  --size G            terrain of G x G cells (default 300)\n"
          "  --obj FILE          triangles of a Wavefront .obj instead\n"
          "  --width W, --height H  the image (default 320 x 240)\n"
          "  --spp S             AO rays a pixel (default 8)\n"
          "  --png OUT.png       write the AO image\n"
          "  --reps N            timed repetitions, 1 .. 31 (default 3)\n"
          "  --leaf-order key|index  rays inside a leaf by key (default) or "
          "by index\n"
          "  --shm               rays and answer through a shared-memory "
          "region\n"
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
  int g = 300, w = 320, h = 240, spp = 8, reps = 3, json = 0, shm = 0;
  rt_leaf_order_t leaf_order = RT_LEAF_ORDER_KEY;
  int timeout_ms = RT_CLIENT_TIMEOUT_MS;
  static const char *const valued[] = {
      "--socket", "--obj",  "--png",     "--size",      "--width",
      "--height", "--spp",  "--reps",    "--timeout",   "--leaf-order"};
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
    if (!strcmp(a, "--shm")) {
      shm = 1;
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
    else if (!strcmp(a, "--leaf-order")) {
      if (strcmp(v, "key") && strcmp(v, "index")) {
        fprintf(stderr, "raytree-ao: --leaf-order takes key or index, got "
                        "'%s'\n", v);
        return 2;
      }
      leaf_order = strcmp(v, "key") ? RT_LEAF_ORDER_INDEX : RT_LEAF_ORDER_KEY;
    }
    else
      timeout_ms = 1000 * number(a, v, 1, 86400);
  }
  demo_mesh_t m = {0};
  if (obj ? demo_load_obj(&m, obj, 0) : (demo_terrain(&m, g, &rng, 0, 0), 0)) {
    fprintf(stderr, "raytree-ao: cannot read triangles from %s\n", obj);
    return 2;
  }
  demo_mesh_bounds(&m);
  RTCDevice dev = rtcNewDevice("threads=1");
  RTCScene scene = demo_mesh_bvh(dev, &m);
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
  opt.leaf_order = leaf_order;
  /* --shm: the rays go into a region once, before the timing, as a
   * renderer would make them there; each build then sends only its
   * request, and its answer is a view of the region (never freed). */
  rt_region_t *region = NULL;
  rt_shm_batch_t sb = {0};
  if (shm) {
    /* Origins, directions and the answer each on a 64-byte boundary,
     * which a CPU device reads best (client.h). */
    uint64_t half = (12 * (uint64_t)r.n + 63) / 64 * 64;
    uint64_t out = rt_shm_out_bytes(r.n, &opt);
    if ((region = rt_client_region_new(c, 2 * half + out, &err)) == NULL) {
      fprintf(stderr, "raytree-ao: %s: %s\n", rt_code_name(err.code), err.msg);
      return 1;
    }
    char *at = rt_region_data(region);
    memcpy(at, r.o, 12 * r.n);
    memcpy(at + half, r.d, 12 * r.n);
    sb = (rt_shm_batch_t){r.n, 0, half, 2 * half, out};
  }
  rt_tree_t t;
  double classify[31], trace[4][31], morton_sort[31];
  for (int k = 0; k < reps; k++) {
    double t0 = rt_now_s();
    rt_code_t rc = shm ? rt_client_build_shm(c, region, &sb, &opt, &t, &err)
                       : rt_client_build(c, &batch, &opt, &t, &err);
    if (rc != RT_EOK) {
      fprintf(stderr, "raytree-ao: %s: %s\n", rt_code_name(err.code), err.msg);
      return 1;
    }
    classify[k] = rt_now_s() - t0;
    if (k + 1 < reps && !shm)
      rt_tree_free(&t);
  }
  uint32_t *lstart = malloc(4 * (t.n_leaves + 1)),
           *lcount = malloc(4 * (t.n_leaves + 1));
  /* Leaves whose rays come in index order: all of them under
   * leaf_order = index (SPEC section 5), which shows the order reached the
   * daemon. */
  uint32_t index_leaves = 0;
  for (uint32_t l = 0; l < t.n_leaves; l++) {
    lstart[l] = t.first[t.leaves[l]];
    lcount[l] = t.count[t.leaves[l]];
    uint32_t up = 1;
    for (uint32_t k = 1; k < lcount[l] && up; k++)
      up = t.perm[lstart[l] + k - 1] < t.perm[lstart[l] + k];
    index_leaves += up;
  }
  uint32_t *morton = malloc(4 * r.n + 4), *shuffled = malloc(4 * r.n + 4);
  for (size_t i = 0; i < r.n; i++)
    shuffled[i] = (uint32_t)i;
  for (size_t i = r.n; i > 1; i--) { /* Fisher-Yates */
    size_t j = (size_t)(demo_rnd(&rng) * (float)i) % i;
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
    trace[2][k] =
        trace_packets(scene, &r, t.perm, lstart, lcount, t.n_leaves, hit[2]);
    double t0 = rt_now_s();
    demo_morton_order(r.o, r.d, 0, r.n, m.lo, m.hi, morton);
    morton_sort[k] = rt_now_s() - t0;
    trace[3][k] = trace_single(scene, &r, morton, hit[3]);
    shuffled_s[k] = trace_single(scene, &r, shuffled, hit[4]);
    /* (c'): the leaves by their first ray's origin, 10 bits an axis */
    t0 = rt_now_s();
    demo_leaf_groups(r.o, 0, &t, m.lo, m.hi, 10, sstart, scount);
    leaf_sort_s[k] = rt_now_s() - t0;
    spatial_s[k] =
        trace_packets(scene, &r, t.perm, sstart, scount, t.n_leaves, hit[5]);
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
    uint32_t *open_rays = calloc((size_t)w * h, 4),
             *all = calloc((size_t)w * h, 4);
    for (size_t i = 0; i < r.n; i++) {
      all[r.pixel_of[i]]++;
      open_rays[r.pixel_of[i]] += !hit[2][i];
    }
    for (int p = 0; p < w * h; p++)
      img[p] = all[p] ? (uint8_t)(255.0 * open_rays[p] / all[p] + 0.5) : 40;
    demo_write_png(png, img, w, h, 1);
    free(img), free(open_rays), free(all);
  }
  double cl = rt_median(classify, (size_t)(reps)),
         ms = rt_median(morton_sort, (size_t)(reps));
  double ta = rt_median(trace[0], (size_t)(reps)),
         tb = rt_median(trace[1], (size_t)(reps)),
         tc = rt_median(trace[2], (size_t)(reps)),
         td = rt_median(trace[3], (size_t)(reps)),
         tsh = rt_median(shuffled_s, (size_t)(reps)),
         tsp = rt_median(spatial_s, (size_t)(reps)),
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
           "\"leaf_packets_spatial\": %.4f}, \"shm\": %s, "
           "\"leaf_order\": \"%s\", \"leaves_in_index_order\": %u}\n",
           m.nt, r.n, hits, occluded, differ, t.n_leaves, cl, t.timings.total,
           ms, ta, tb, tc, td, tsh, tsp, lsort, ta / (tb + cl), ta / (tc + cl),
           ta / (td + ms), ta / (tsp + cl + lsort), tsh / (tb + cl),
           tsh / (tc + cl), tsh / (td + ms), tsh / (tsp + cl + lsort),
           shm ? "true" : "false",
           leaf_order == RT_LEAF_ORDER_INDEX ? "index" : "key", index_leaves);
  else {
    printf("scene         %zu triangles%s%s\n", m.nt, obj ? " from " : "",
           obj ? obj : " (terrain and boxes)");
    printf("rays          %zu AO rays from %u hits (%dx%d, %d each), %.1f%% "
           "occluded\n",
           r.n, hits, w, h, spp, 100.0 * occluded / (r.n ? r.n : 1));
    printf("classify      raytreed round trip %.2f ms (engine %.2f ms; %s, "
           "leaf_order %s), %u leaves; Morton sort %.2f ms\n",
           cl * 1e3, t.timings.total * 1e3, shm ? "shared memory" : "inline",
           leaf_order == RT_LEAF_ORDER_INDEX ? "index" : "key", t.n_leaves,
           ms * 1e3);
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
    printf("check         %s\n", differ ? "ORDERS DISAGREE"
                                        : "every order gives the same "
                                          "occlusion for every ray");
  }
  if (shm) /* t is a view of the region */
    rt_client_region_free(c, region, &err);
  else
    rt_tree_free(&t);
  rt_client_close(c);
  rtcReleaseScene(scene);
  rtcReleaseDevice(dev);
  demo_mesh_free(&m);
  return differ ? 1 : 0;
}
