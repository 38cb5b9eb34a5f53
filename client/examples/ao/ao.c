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
 * usage: raytree-ao [--socket PATH | --tcp [HOST:]PORT] [--size G | --obj
 *          FILE] [--width W] [--height H] [--spp S] [--png OUT.png]
 *          [--reps N] [--leaf-order key|index] [--shm] [--timeout SECONDS]
 *          [--json]; raytree-ao --help lists them (the table in
 *          parse_args, client/tools/flags.h).
 * --size G: a G x G displaced terrain (2 G^2 triangles) with boxes on it. */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include <embree3/rtcore.h>

#include "client/examples/common/mesh.h"
#include "client/examples/common/morton.h"
#include "client/examples/common/png.h"
#include "client/examples/common/sample.h"
#include "client/tools/flags.h"
#include "proto/util.h"
#include "raytree/client.h"
#include "raytree/trace.h"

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

/* Any hit through libraytree_trace in groups of G rays of order (NULL: as
 * made); hit[i] = occluded. */
static double trace_stream(const rt_trace_scene_t *sc, const rays_t *r,
                           const float *tfar, const uint32_t *order,
                           uint8_t *hit) {
  rt_trace_rays_t rays = {r->o, r->d, NULL, tfar, r->n};
  rt_trace_options_t opt;
  rt_trace_options_default(&opt);
  opt.order = order;
  opt.beam = 0; /* measured: pays nothing here (docs/TRACE.md) */
  rt_error_t err;
  double t0 = rt_now_s();
  if (rt_trace_occluded(sc, &rays, &opt, hit, &err) != RT_EOK) {
    fprintf(stderr, "raytree-ao: the stream tracer: %s\n", err.msg);
    exit(1);
  }
  return rt_now_s() - t0;
}

/* The closest hit of ray i within the AO radius, Embree's. */
static rt_trace_hit_t embree_closest(RTCScene scene, const rays_t *r,
                                     size_t i) {
  rt_trace_hit_t h = {RT_TRACE_MISS, 0, 0, 0};
  float u, v;
  if (demo_closest_hit(scene, r->o + 3 * i, r->d + 3 * i, 0.0f, r->tfar,
                       &h.prim, &h.t, &u, &v) == 0)
    h.prim = RT_TRACE_MISS, h.t = 0;
  return h;
}

/* Rays whose stream occlusion (occ) differs from Embree's (ref): each is
 * classified by the two tracers' closest hits within the radius, as
 * raytree-pt's agreement (a near tie or an edge, none unexplained). */
static void occlusion_agreement(RTCScene scene, const rt_trace_scene_t *sc,
                                const rays_t *r, const float *tfar,
                                const uint8_t *occ, const uint8_t *ref,
                                rt_trace_agreement_t *total) {
  for (size_t i = 0; i < r->n; i++) {
    total->rays++;
    if (occ[i] == ref[i]) {
      total->same_primitive++;
      continue;
    }
    rt_trace_rays_t one = {r->o + 3 * i, r->d + 3 * i, NULL, tfar + i, 1};
    rt_trace_options_t opt;
    rt_trace_options_default(&opt);
    rt_trace_hit_t a, b = embree_closest(scene, r, i);
    rt_error_t err;
    rt_trace_agreement_t ag;
    if (rt_trace_intersect(sc, &one, &opt, &a, &err) != RT_EOK)
      exit(1);
    rt_trace_agreement(sc, &one, &a, &b, 1e-4, 1e-5, &ag);
    total->near_ties += ag.near_ties, total->shared_edges += ag.shared_edges;
    total->unexplained += ag.unexplained + ag.same_primitive;
  }
}

/* Everything one run holds: the options, the scene, the rays, the tree,
 * the orders, and each rep's times. */
typedef struct {
  rt_flags_conn_t conn; /* --socket, --tcp, --timeout */
  const char *obj, *png;
  int g, w, h, spp, reps, json, shm;
  rt_leaf_order_t leaf_order;
  demo_mesh_t m;
  RTCDevice dev;
  RTCScene scene;
  rays_t r;
  uint32_t hits, index_leaves;
  rt_client_t *c;
  rt_region_t *region; /* --shm: t is a view of it */
  rt_tree_t t;
  uint32_t *lstart, *lcount, *sstart, *scount, *morton, *shuffled;
  uint8_t *hit[8];
  rt_trace_scene_t *tsc;
  float *tfar;
  double classify[31], trace[4][31], morton_sort[31], shuffled_s[31],
      spatial_s[31], leaf_sort_s[31], stream_s[2][31], stream_ratio[3][31];
  size_t differ, occluded;
  rt_trace_agreement_t agree;
} ao_t;

/* The flags into x: RT_FLAGS_RUN, or the exit status. */
static int parse_args(int argc, char **argv, ao_t *x) {
  static const char *const orders[] = {"key", "index", NULL};
  const rt_flag_t flags[] = {
      RT_FLAG_SOCKET(&x->conn),
      RT_FLAG_TCP(&x->conn),
      RT_FLAG_TIMEOUT(&x->conn, "give up on the daemon after this long"),
      RT_FLAG_UINT("--size", x->g, 2, 4096, "G",
                   "a terrain of G x G cells (2 G^2 triangles) with boxes"),
      RT_FLAG_STRING("--obj", x->obj, "FILE",
                     "the triangles of a Wavefront .obj instead"),
      RT_FLAG_UINT("--width", x->w, 1, 16384, "W", "the image's width"),
      RT_FLAG_UINT("--height", x->h, 1, 16384, "H", "the image's height"),
      RT_FLAG_UINT("--spp", x->spp, 1, 4096, "S", "AO rays a pixel"),
      RT_FLAG_STRING("--png", x->png, "OUT.png", "write the AO image"),
      RT_FLAG_UINT("--reps", x->reps, 1, 31, "N", "timed repetitions"),
      RT_FLAG_CHOICE("--leaf-order", x->leaf_order, orders, "key|index",
                     "rays inside a leaf by key or by index"),
      RT_FLAG_SWITCH("--shm", x->shm,
                     "rays and answer through a shared-memory region (Unix "
                     "socket only)"),
      RT_FLAG_SWITCH("--json", x->json, "one JSON object instead of text"),
  };
  const rt_flags_spec_t spec = {
      "raytree-ao",
      "Ambient occlusion through Embree 3, traced in the order the rays were "
      "made,\nin raytreed's orders, in a Morton order and shuffled; every "
      "order checked\nto agree.",
      "Exits 1 when the orders disagree or the daemon fails, 2 on bad flags.",
      NULL,
      NULL,
      flags,
      sizeof(flags) / sizeof(*flags)};
  int rc = rt_flags_parse(&spec, argc, argv);
  if (rc != RT_FLAGS_RUN)
    return rc;
  return rt_flags_check_shm(&spec, x->shm, &x->conn);
}

/* --shm: the rays go into a region once, before the timing, as a renderer
 * would make them there; each build then sends only its request, and its
 * answer is a view of the region (never freed). Origins, directions and
 * the answer each on a 64-byte boundary, which a CPU device reads best
 * (client.h). */
static int shm_region(ao_t *x, const rt_options_t *opt, rt_shm_batch_t *sb) {
  rt_error_t err;
  uint64_t half = (12 * (uint64_t)x->r.n + 63) / 64 * 64;
  uint64_t out = rt_shm_out_bytes(x->r.n, opt);
  if ((x->region = rt_client_region_new(x->c, 2 * half + out, &err)) == NULL) {
    fprintf(stderr, "raytree-ao: %s: %s\n", rt_code_name(err.code), err.msg);
    return 1;
  }
  char *at = rt_region_data(x->region);
  memcpy(at, x->r.o, 12 * x->r.n);
  memcpy(at + half, x->r.d, 12 * x->r.n);
  *sb = (rt_shm_batch_t){x->r.n, 0, half, 2 * half, out};
  return 0;
}

/* Classify with the daemon, reps times: the round trip is the cost of
 * (b), (c). Keeps the last tree. 0, or 1 with a message. */
static int classify(ao_t *x) {
  rt_error_t err;
  x->c = rt_flags_connect(&x->conn, &err);
  if (x->c == NULL) {
    fprintf(stderr, "raytree-ao: %s: %s\n", rt_code_name(err.code), err.msg);
    return 1;
  }
  rt_batch_t batch = {x->r.o, x->r.d, x->r.n};
  rt_options_t opt;
  rt_options_default(&opt);
  opt.leaf_order = x->leaf_order;
  rt_shm_batch_t sb = {0};
  if (x->shm && shm_region(x, &opt, &sb))
    return 1;
  for (int k = 0; k < x->reps; k++) {
    double t0 = rt_now_s();
    rt_code_t rc =
        x->shm ? rt_client_build_shm(x->c, x->region, &sb, &opt, &x->t, &err)
               : rt_client_build(x->c, &batch, &opt, &x->t, &err);
    if (rc != RT_EOK) {
      fprintf(stderr, "raytree-ao: %s: %s\n", rt_code_name(err.code), err.msg);
      return 1;
    }
    x->classify[k] = rt_now_s() - t0;
    if (k + 1 < x->reps && !x->shm)
      rt_tree_free(&x->t);
  }
  return 0;
}

/* The leaves as groups, the shuffle, the hit arrays, the stream tracer's
 * scene and the rays' radius. 0, or 1 with a message. */
static int prepare_orders(ao_t *x) {
  const rt_tree_t *t = &x->t;
  size_t n = x->r.n;
  x->lstart = malloc(4 * (t->n_leaves + 1)),
  x->lcount = malloc(4 * (t->n_leaves + 1));
  x->sstart = malloc(4 * (t->n_leaves + 1)),
  x->scount = malloc(4 * (t->n_leaves + 1));
  /* Leaves whose rays come in index order: all of them under leaf_order =
   * index (SPEC section 5), which shows the order reached the daemon. */
  for (uint32_t l = 0; l < t->n_leaves; l++) {
    x->lstart[l] = t->first[t->leaves[l]];
    x->lcount[l] = t->count[t->leaves[l]];
    uint32_t up = 1;
    for (uint32_t k = 1; k < x->lcount[l] && up; k++)
      up = t->perm[x->lstart[l] + k - 1] < t->perm[x->lstart[l] + k];
    x->index_leaves += up;
  }
  x->morton = malloc(4 * n + 4), x->shuffled = malloc(4 * n + 4);
  for (size_t i = 0; i < n; i++)
    x->shuffled[i] = (uint32_t)i;
  for (size_t i = n; i > 1; i--) { /* Fisher-Yates */
    size_t j = (size_t)(demo_rnd(&rng) * (float)i) % i;
    uint32_t s = x->shuffled[i - 1];
    x->shuffled[i - 1] = x->shuffled[j];
    x->shuffled[j] = s;
  }
  for (int o = 0; o < 8; o++)
    x->hit[o] = calloc(n + 1, 1);
  rt_error_t err;
  if (rt_trace_scene_new(x->m.v, x->m.nv, x->m.tri, x->m.nt, &x->tsc, &err) !=
      RT_EOK) {
    fprintf(stderr, "raytree-ao: the stream tracer's scene: %s\n", err.msg);
    return 1;
  }
  x->tfar = malloc(4 * n + 4);
  for (size_t i = 0; i < n; i++)
    x->tfar[i] = x->r.tfar;
  return 0;
}

/* Rep k: every order once, in the same order each rep. */
static void trace_rep(ao_t *x, int k) {
  const rays_t *r = &x->r;
  const rt_tree_t *t = &x->t;
  x->trace[0][k] = trace_single(x->scene, r, NULL, x->hit[0]);
  x->trace[1][k] = trace_single(x->scene, r, t->perm, x->hit[1]);
  x->trace[2][k] = trace_packets(x->scene, r, t->perm, x->lstart, x->lcount,
                                 t->n_leaves, x->hit[2]);
  double t0 = rt_now_s();
  demo_morton_order(r->o, r->d, 0, r->n, x->m.lo, x->m.hi, x->morton);
  x->morton_sort[k] = rt_now_s() - t0;
  x->trace[3][k] = trace_single(x->scene, r, x->morton, x->hit[3]);
  x->shuffled_s[k] = trace_single(x->scene, r, x->shuffled, x->hit[4]);
  /* (c'): the leaves by their first ray's origin, 10 bits an axis */
  t0 = rt_now_s();
  demo_leaf_groups(r->o, 0, t, x->m.lo, x->m.hi, 10, x->sstart, x->scount);
  x->leaf_sort_s[k] = rt_now_s() - t0;
  x->spatial_s[k] = trace_packets(x->scene, r, t->perm, x->sstart, x->scount,
                                  t->n_leaves, x->hit[5]);
  x->stream_s[0][k] = trace_stream(x->tsc, r, x->tfar, NULL, x->hit[6]);
  x->stream_s[1][k] = trace_stream(x->tsc, r, x->tfar, t->perm, x->hit[7]);
  x->stream_ratio[0][k] = x->trace[0][k] / x->stream_s[0][k];
  x->stream_ratio[1][k] = x->trace[0][k] / x->stream_s[1][k];
  x->stream_ratio[2][k] = x->trace[0][k] / (x->stream_s[1][k] + x->classify[k]);
}

/* Every Embree order must agree on every ray; the stream orders' every
 * difference must be classified. */
static void check(ao_t *x) {
  occlusion_agreement(x->scene, x->tsc, &x->r, x->tfar, x->hit[6], x->hit[0],
                      &x->agree);
  occlusion_agreement(x->scene, x->tsc, &x->r, x->tfar, x->hit[7], x->hit[0],
                      &x->agree);
  for (size_t i = 0; i < x->r.n; i++) {
    x->occluded += x->hit[0][i];
    for (int o = 1; o < 6; o++)
      x->differ += x->hit[o][i] != x->hit[0][i];
  }
}

static void write_png(const ao_t *x) {
  int w = x->w, h = x->h;
  uint8_t *img = malloc((size_t)w * h);
  uint32_t *open_rays = calloc((size_t)w * h, 4),
           *all = calloc((size_t)w * h, 4);
  for (size_t i = 0; i < x->r.n; i++) {
    all[x->r.pixel_of[i]]++;
    open_rays[x->r.pixel_of[i]] += !x->hit[2][i];
  }
  for (int p = 0; p < w * h; p++)
    img[p] = all[p] ? (uint8_t)(255.0 * open_rays[p] / all[p] + 0.5) : 40;
  demo_write_png(x->png, img, w, h, 1);
  free(img), free(open_rays), free(all);
}

/* The medians over the reps. */
typedef struct {
  double cl, ms, ta, tb, tc, td, tsh, tsp, lsort, sn, st, rn, rt, rnet;
} medians_t;

/* rt_median sorts its array: call once the reps' pairings are used. */
static medians_t medians(ao_t *x) {
  size_t n = (size_t)x->reps;
  return (medians_t){
      rt_median(x->classify, n),        rt_median(x->morton_sort, n),
      rt_median(x->trace[0], n),        rt_median(x->trace[1], n),
      rt_median(x->trace[2], n),        rt_median(x->trace[3], n),
      rt_median(x->shuffled_s, n),      rt_median(x->spatial_s, n),
      rt_median(x->leaf_sort_s, n),     rt_median(x->stream_s[0], n),
      rt_median(x->stream_s[1], n),     rt_median(x->stream_ratio[0], n),
      rt_median(x->stream_ratio[1], n), rt_median(x->stream_ratio[2], n)};
}
static void print_json(const ao_t *x, const medians_t *d) {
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
         "\"leaf_order\": \"%s\", \"leaves_in_index_order\": %u, ",
         x->m.nt, x->r.n, x->hits, x->occluded, x->differ, x->t.n_leaves, d->cl,
         x->t.timings.total, d->ms, d->ta, d->tb, d->tc, d->td, d->tsh, d->tsp,
         d->lsort, d->ta / (d->tb + d->cl), d->ta / (d->tc + d->cl),
         d->ta / (d->td + d->ms), d->ta / (d->tsp + d->cl + d->lsort),
         d->tsh / (d->tb + d->cl), d->tsh / (d->tc + d->cl),
         d->tsh / (d->td + d->ms), d->tsh / (d->tsp + d->cl + d->lsort),
         x->shm ? "true" : "false",
         x->leaf_order == RT_LEAF_ORDER_INDEX ? "index" : "key",
         x->index_leaves);
  printf("\"stream\": {\"stream_natural\": {\"trace_s\": %.6f, "
         "\"trace_ratio_median\": %.4f, \"net_ratio_median\": %.4f}, "
         "\"stream_tree\": {\"trace_s\": %.6f, \"trace_ratio_median\": "
         "%.4f, \"net_ratio_median\": %.4f}}, \"agreement\": {\"rays\": "
         "%zu, \"same_occlusion\": %zu, \"near_ties\": %zu, "
         "\"shared_edges\": %zu, \"unexplained\": %zu}}\n",
         d->sn, d->rn, d->rn, d->st, d->rt, d->rnet, x->agree.rays,
         x->agree.same_primitive, x->agree.near_ties, x->agree.shared_edges,
         x->agree.unexplained);
}

static void print_text(const ao_t *x, const medians_t *d) {
  printf("scene         %zu triangles%s%s\n", x->m.nt, x->obj ? " from " : "",
         x->obj ? x->obj : " (terrain and boxes)");
  printf("rays          %zu AO rays from %u hits (%dx%d, %d each), %.1f%% "
         "occluded\n",
         x->r.n, x->hits, x->w, x->h, x->spp,
         100.0 * x->occluded / (x->r.n ? x->r.n : 1));
  printf("classify      raytreed round trip %.2f ms (engine %.2f ms; %s, "
         "leaf_order %s), %u leaves; Morton sort %.2f ms\n",
         d->cl * 1e3, x->t.timings.total * 1e3,
         x->shm ? "shared memory" : "inline",
         x->leaf_order == RT_LEAF_ORDER_INDEX ? "index" : "key", x->t.n_leaves,
         d->ms * 1e3);
  printf("trace ms      (a) original %.2f  (b) perm %.2f  (c) leaf packets "
         "%.2f  (d) Morton %.2f\n",
         d->ta * 1e3, d->tb * 1e3, d->tc * 1e3, d->td * 1e3);
  printf("              (s) shuffled %.2f  (c') leaves by origin %.2f "
         "(+%.2f ms leaf sort)\n",
         d->tsh * 1e3, d->tsp * 1e3, d->lsort * 1e3);
  printf("net speedup   (c') %.2fx over (a), %.2fx over (s)\n",
         d->ta / (d->tsp + d->cl + d->lsort),
         d->tsh / (d->tsp + d->cl + d->lsort));
  printf("net speedup   (b) %.2fx  (c) %.2fx  (d) %.2fx over (a), "
         "classification counted\n",
         d->ta / (d->tb + d->cl), d->ta / (d->tc + d->cl),
         d->ta / (d->td + d->ms));
  printf("              (b) %.2fx  (c) %.2fx  (d) %.2fx over (s)\n",
         d->tsh / (d->tb + d->cl), d->tsh / (d->tc + d->cl),
         d->tsh / (d->td + d->ms));
  printf("stream        natural %.2f ms (%.2fx (a)), tree %.2f ms (%.2fx "
         "(a), %.2fx net); agreement: %zu of %zu same, %zu near ties, %zu "
         "edges, %zu unexplained\n",
         1e3 * d->sn, d->rn, 1e3 * d->st, d->rt, d->rnet,
         x->agree.same_primitive, x->agree.rays, x->agree.near_ties,
         x->agree.shared_edges, x->agree.unexplained);
  printf("check         %s\n", x->differ ? "ORDERS DISAGREE"
                                         : "every order gives the same "
                                           "occlusion for every ray");
}

static void ao_free(ao_t *x) {
  rt_error_t err;
  if (x->shm && x->region) /* t is a view of the region */
    rt_client_region_free(x->c, x->region, &err);
  else
    rt_tree_free(&x->t);
  if (x->c)
    rt_client_close(x->c);
  rtcReleaseScene(x->scene);
  rtcReleaseDevice(x->dev);
  rt_trace_scene_free(x->tsc);
  free(x->tfar), free(x->lstart), free(x->lcount), free(x->sstart);
  free(x->scount), free(x->morton), free(x->shuffled);
  for (int o = 0; o < 8; o++)
    free(x->hit[o]);
  demo_mesh_free(&x->m);
}

int main(int argc, char **argv) {
  static ao_t x; /* big: its per-rep arrays */
  x = (ao_t){.conn = RT_FLAGS_CONN_DEFAULT,
             .g = 300,
             .w = 320,
             .h = 240,
             .spp = 8,
             .reps = 3,
             .leaf_order = RT_LEAF_ORDER_KEY};
  int rc = parse_args(argc, argv, &x);
  if (rc != RT_FLAGS_RUN)
    return rc;
  if (x.obj ? demo_load_obj(&x.m, x.obj, 0)
            : (demo_terrain(&x.m, x.g, &rng, 0, 0), 0)) {
    fprintf(stderr, "raytree-ao: cannot read triangles from %s\n", x.obj);
    return 2;
  }
  demo_mesh_bounds(&x.m);
  x.dev = rtcNewDevice("threads=1");
  x.scene = demo_mesh_bvh(x.dev, &x.m);
  make_rays(x.scene, &x.m, x.w, x.h, x.spp, &x.r, &x.hits);
  if (classify(&x) || prepare_orders(&x))
    return 1;
  for (int k = 0; k < x.reps; k++)
    trace_rep(&x, k);
  check(&x);
  if (x.png)
    write_png(&x);
  medians_t d = medians(&x);
  if (x.json)
    print_json(&x, &d);
  else
    print_text(&x, &d);
  int wrong = x.differ || x.agree.unexplained;
  ao_free(&x);
  return wrong ? 1 : 0;
}
