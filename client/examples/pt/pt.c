/* raytree-pt: does the ray tree pay where rays are incoherent? A small
 * wavefront diffuse path tracer on Embree 3 (README.md). Each bounce's
 * batch of rays, in the order the wavefront makes it (pixel x sample, dead
 * paths compacted out), is traced in several orders:
 *   natural          as made, one ray at a time;
 *   natural_packets  as made, 16 consecutive rays a packet;
 *   tree_key         raytreed's leaves ordered by origin, each leaf in
 *                    packets of 16 (raytree-ao's (c')), leaf_order = key;
 *   tree_index       the same with leaf_order = index;
 *   tree_origin      the same with each leaf's rays sorted by origin (a
 *                    finer origin order inside leaves; --leaf-orders);
 *   morton           a radix sort by a Morton origin-direction key;
 *   shuffled         a random order, the incoherent yardstick.
 * Every order runs a wavefront of its own from its own hits, and must give
 * the same hit for every ray of every bounce and the same radiance for
 * every path: it checks both. The tree and Morton orders classify the
 * stream in chunks; they are timed twice: serial (classify a chunk, then
 * trace it) and overlapped (chunk k + 1 is classified while chunk k is
 * traced: sent to raytreed before the trace, or sorted on a thread).
 *
 * usage: raytree-pt [--socket PATH | --tcp [HOST:]PORT] [--size G | --obj
 *          FILE] [--width W] [--height H] [--spp S] [--bounces B] ...;
 *          raytree-pt --help lists every flag (the table in parse_args,
 *          client/tools/flags.h). */
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <embree3/rtcore.h>

#include "client/examples/common/morton.h"
#include "client/examples/common/png.h"
#include "client/examples/pt/order.h"
#include "client/examples/pt/scene.h"
#include "client/examples/pt/streamtrace.h"
#include "client/examples/pt/trace.h"
#include "client/examples/pt/wavefront.h"
#include "client/tools/flags.h"
#include "proto/util.h"
#include "raytree/client.h"

#define MAX_REPS 31

typedef enum {
  K_NATURAL,
  K_NATURAL_PACKETS,
  K_TREE,
  K_MORTON,
  K_SHUFFLED,
  K_STREAM_NATURAL, /* libraytree_trace, groups of G in stream order */
  K_STREAM_TREE     /* libraytree_trace, groups of G of the tree order */
} kind_t;

/* The stream orders trace natural's rays (they run no wavefront of their
 * own, so one differing hit cannot change their later bounces) and are
 * checked against natural's hits by classification, not bit for bit. */
#define IS_STREAM(k) ((k) == K_STREAM_NATURAL || (k) == K_STREAM_TREE)
#define IS_TREE(k) ((k) == K_TREE || (k) == K_STREAM_TREE)

/* The order of the rays inside a tree's leaves: SPEC section 5's key and
 * index, or by origin (a Morton code at 21 bits an axis, sorted here). */
typedef enum { LEAF_KEY, LEAF_INDEX, LEAF_ORIGIN } leaf_mode_t;

/* One order, with the wavefront it runs and its timings of the bounce
 * being measured. */
typedef struct {
  const char *name;
  kind_t kind;
  leaf_mode_t leaf_mode;   /* tree: the order inside each leaf */
  int candidate;           /* a renderer might choose it: may be best_order */
  rt_options_t opt;        /* tree: the build options */
  pt_stream_t s;           /* this bounce's rays */
  pt_paths_t paths;        /* every path's throughput and radiance */
  pt_hit_t *hit, *hit2;    /* hits of the serial and the overlapped run */
  uint32_t *order;         /* stream indices in trace order */
  uint32_t *start, *count; /* groups (leaves or packets) of order */
  size_t n_groups, cap;
  double trace[MAX_REPS], classify[MAX_REPS], roundtrip[MAX_REPS],
      leafwork[MAX_REPS], overlapped[MAX_REPS]; /* seconds, per rep */
} order_t;

/* How the grouped orders (natural_packets, tree_*) trace a group: in
 * packets of 16, one ray at a time, or as one rtcIntersect1M stream
 * (natural_packets then groups 64 rays, a leaf's worth). */
enum { TRACE_PACKETS, TRACE_SINGLE, TRACE_STREAM };
static const char *const group_trace_names[] = {"packets", "single", "stream",
                                                NULL};

/* Slots of the --shm region: the overlapped run has chunk c's answer in
 * use while c + 1 and c + 2 are at raytreed. */
#define SHM_SLOTS 3

typedef struct {
  pt_scene_t sc;
  RTCScene scene;
  rt_client_t *client;
  int threads;
  size_t chunk;    /* rays a classification request */
  int fault;       /* --inject-fault: the test's proof that the check bites */
  int group_trace; /* --group-trace: TRACE_PACKETS, _SINGLE or _STREAM */
  pt_tracer_t tracer; /* the stream orders' */
  int light;          /* --light: bounce 0 is photons from the lights */
  /* --shm: the chunks go through a shared-memory region of n_slots
   * slots (at most SHM_SLOTS), each with room for a chunk and its answer */
  rt_region_t *region;
  rt_shm_batch_t slot[SHM_SLOTS];
  size_t n_slots;
} ctx_t;

static void *xcalloc(size_t n, size_t size) {
  void *p = calloc(n ? n : 1, size);
  if (p == NULL) {
    fprintf(stderr, "raytree-pt: out of memory (%zu x %zu bytes)\n", n, size);
    exit(1);
  }
  return p;
}

/* ---- leaf_order ----------------------------------------------------- */

/* The daemon makes the index order (SPEC sections 1 and 5: leaf_order).
 * A daemon too old to know the option answers in key order; then each
 * leaf's range is sorted by ray index here (pt_leaf_order_index, the same
 * definition), and the JSON's "leaf_order_source" says "client". */
static const char *leaf_order_source = "server";

static void leaf_order_request(rt_options_t *opt, int index) {
  opt->leaf_order = index ? RT_LEAF_ORDER_INDEX : RT_LEAF_ORDER_KEY;
}

static void leaf_order_apply(rt_tree_t *t, int index) {
  if (!index)
    return;
  for (uint32_t l = 0; l < t->n_leaves; l++) {
    uint32_t f = t->first[t->leaves[l]], n = t->count[t->leaves[l]];
    for (uint32_t i = f + 1; i < f + n; i++)
      if (t->perm[i - 1] > t->perm[i]) {
        pt_leaf_order_index(t);
        leaf_order_source = "client";
        return;
      }
  }
}

/* ---- classification -------------------------------------------------- */

static void die_rt(const char *what, const rt_error_t *err) {
  fprintf(stderr, "raytree-pt: %s: %s\n", what, err->msg);
  exit(1);
}

static size_t n_chunks(const ctx_t *x, size_t n) {
  return x->chunk ? (n + x->chunk - 1) / x->chunk : 1;
}

static rt_batch_t chunk_batch(const ctx_t *x, const pt_stream_t *s, size_t c) {
  size_t base = x->chunk ? c * x->chunk : 0;
  size_t len = x->chunk && s->n - base > x->chunk ? x->chunk : s->n - base;
  rt_batch_t b = {s->o + 3 * base, s->d + 3 * base, len};
  return b;
}

/* --shm: the region, made once for bounce 0's n0 rays (bounces only lose
 * rays): slots of slot_rays rays each (the most a request holds), as many
 * as can be in use at once, up to SHM_SLOTS (one when a bounce is one
 * chunk: a slot of 1M rays takes about 57 MB). */
static void shm_open(ctx_t *x, size_t n0, const rt_options_t *opt) {
  rt_error_t err;
  size_t slot_rays = x->chunk && x->chunk < n0 ? x->chunk : n0;
  x->n_slots = n_chunks(x, n0) < SHM_SLOTS ? n_chunks(x, n0) : SHM_SLOTS;
  uint64_t at = 0;
  for (size_t k = 0; k < x->n_slots; k++)
    at = rt_shm_layout(slot_rays, opt, at, &x->slot[k]);
  if ((x->region = rt_client_region_new(x->client, (size_t)at, &err)) == NULL)
    die_rt("making the shared-memory region (--shm)", &err);
}

/* Chunk c to raytreed: on the socket, or (--shm) copied into slot
 * c mod n_slots, the copy timed with the request as a renderer writing
 * its rays there would pay for it. */
static void send_chunk(ctx_t *x, order_t *o, size_t c) {
  rt_batch_t b = chunk_batch(x, &o->s, c);
  rt_error_t err;
  uint32_t id;
  rt_code_t rc;
  if (x->region) {
    rt_shm_batch_t sb = x->slot[c % x->n_slots];
    sb.n = b.n;
    memcpy(rt_shm_origins(x->region, &sb), b.origins, 12 * b.n);
    memcpy(rt_shm_directions(x->region, &sb), b.directions, 12 * b.n);
    rc =
        rt_client_send_build_shm(x->client, x->region, &sb, &o->opt, &id, &err);
  } else {
    rc = rt_client_send_build(x->client, &b, &o->opt, &id, &err);
  }
  if (rc != RT_EOK)
    die_rt("sending a batch to raytreed", &err);
}

static void recv_chunk(ctx_t *x, rt_tree_t *t) {
  rt_error_t err;
  if (rt_client_recv_build(x->client, NULL, t, &err) != RT_EOK)
    die_rt("raytreed did not classify a chunk", &err);
}

/* Turns chunk c's tree into groups appended to o's; returns the first. */
static size_t tree_groups(ctx_t *x, order_t *o, size_t c, rt_tree_t *t) {
  size_t base = x->chunk ? c * x->chunk : 0, g0 = o->n_groups;
  if (t->n_valid != t->n_rays) {
    fprintf(stderr, "raytree-pt: raytreed left out %u rays\n",
            t->n_rays - t->n_valid);
    exit(1);
  }
  leaf_order_apply(t, o->leaf_mode == LEAF_INDEX);
  o->n_groups += pt_leaf_groups(&o->s, base, t, x->sc.m.lo, x->sc.m.hi,
                                o->order, o->start + g0, o->count + g0);
  if (o->leaf_mode == LEAF_ORIGIN)
    for (size_t g = g0; g < o->n_groups; g++)
      pt_sort_by_origin(&o->s, o->order + o->start[g], o->count[g], x->sc.m.lo,
                        x->sc.m.hi);
  return g0;
}

/* Traces o's groups g0 .. n_groups of order the way --group-trace says. */
static void trace_grouped(ctx_t *x, order_t *o, const uint32_t *order,
                          size_t g0, pt_hit_t *hit) {
  const uint32_t *start = o->start + g0, *count = o->count + g0;
  size_t n_groups = o->n_groups - g0;
  if (x->group_trace == TRACE_STREAM)
    pt_trace_streams(x->scene, &o->s, order, start, count, n_groups, hit,
                     x->threads);
  else if (x->group_trace == TRACE_PACKETS)
    pt_trace_groups(x->scene, &o->s, order, start, count, n_groups, hit,
                    x->threads);
  else /* one ray at a time, group after group */
    for (size_t g = 0; g < n_groups; g++) {
      pt_stream_t view = o->s; /* with no order: the rays from start[g] */
      size_t skip = order ? 0 : start[g];
      view.o += 3 * skip, view.d += 3 * skip, view.path += skip;
      pt_trace_single(x->scene, &view, order ? order + start[g] : NULL,
                      count[g], hit + skip, 1);
    }
}

/* Traces chunk c's groups g0 .. (tree orders) or its stream tree order. */
static void trace_chunk(ctx_t *x, order_t *o, size_t c, size_t g0,
                        pt_hit_t *hit) {
  if (o->kind != K_STREAM_TREE) {
    trace_grouped(x, o, o->order, g0, hit);
    return;
  }
  rt_batch_t b = chunk_batch(x, &o->s, c);
  size_t base = (size_t)(b.origins - o->s.o) / 3;
  const uint32_t *local =
      pt_stream_local(&x->tracer, o->order + base, base, b.n);
  pt_stream_trace(&x->tracer, &o->s, base, b.n, local, hit);
}

/* Classify a chunk, then trace it; chunk after chunk. */
static void tree_serial(ctx_t *x, order_t *o, int rep) {
  double rt = 0, leaf = 0, tr = 0;
  o->n_groups = 0;
  for (size_t c = 0; c < n_chunks(x, o->s.n); c++) {
    double t0 = rt_now_s();
    rt_tree_t t;
    send_chunk(x, o, c);
    recv_chunk(x, &t);
    double t1 = rt_now_s();
    size_t g0 = tree_groups(x, o, c, &t);
    rt_tree_free(&t);
    double t2 = rt_now_s();
    trace_chunk(x, o, c, g0, o->hit);
    double t3 = rt_now_s();
    rt += t1 - t0, leaf += t2 - t1, tr += t3 - t2;
  }
  o->roundtrip[rep] = rt, o->leafwork[rep] = leaf;
  o->classify[rep] = rt + leaf, o->trace[rep] = tr;
}

/* Two chunks ahead at raytreed: it classifies chunk c + 1 (and holds
 * c + 2) while chunk c is traced here. */
static void tree_overlapped(ctx_t *x, order_t *o, int rep) {
  size_t nc = n_chunks(x, o->s.n), sent = 0;
  double t0 = rt_now_s();
  o->n_groups = 0;
  for (; sent < nc && sent < 2; sent++)
    send_chunk(x, o, sent);
  for (size_t c = 0; c < nc; c++) {
    rt_tree_t t;
    recv_chunk(x, &t);
    if (sent < nc)
      send_chunk(x, o, sent++);
    size_t g0 = tree_groups(x, o, c, &t);
    rt_tree_free(&t);
    trace_chunk(x, o, c, g0, o->hit2);
  }
  o->overlapped[rep] = rt_now_s() - t0;
}

/* ---- the Morton sort ------------------------------------------------ */

typedef struct {
  ctx_t *x;
  order_t *o;
  size_t c;
} sort_job_t;

static void *morton_chunk(void *arg) {
  sort_job_t *j = arg;
  rt_batch_t b = chunk_batch(j->x, &j->o->s, j->c);
  size_t base = (size_t)(b.origins - j->o->s.o) / 3;
  demo_morton_order(j->o->s.o, j->o->s.d, base, b.n, j->x->sc.m.lo,
                    j->x->sc.m.hi, j->o->order + base);
  return NULL;
}

static void morton_trace(ctx_t *x, order_t *o, size_t c, pt_hit_t *hit) {
  rt_batch_t b = chunk_batch(x, &o->s, c);
  size_t base = (size_t)(b.origins - o->s.o) / 3;
  pt_trace_single(x->scene, &o->s, o->order + base, b.n, hit, x->threads);
}

static void morton_serial(ctx_t *x, order_t *o, int rep) {
  double so = 0, tr = 0;
  for (size_t c = 0; c < n_chunks(x, o->s.n); c++) {
    sort_job_t j = {x, o, c};
    double t0 = rt_now_s();
    morton_chunk(&j);
    double t1 = rt_now_s();
    morton_trace(x, o, c, o->hit);
    tr += rt_now_s() - t1, so += t1 - t0;
  }
  o->classify[rep] = so, o->trace[rep] = tr;
  o->roundtrip[rep] = o->leafwork[rep] = 0;
}

/* Chunk c + 1 is sorted on a thread of its own while chunk c is traced. */
static void morton_overlapped(ctx_t *x, order_t *o, int rep) {
  size_t nc = n_chunks(x, o->s.n);
  double t0 = rt_now_s();
  sort_job_t j = {x, o, 0};
  morton_chunk(&j);
  for (size_t c = 0; c < nc; c++) {
    sort_job_t next = {x, o, c + 1};
    pthread_t tid;
    int threaded =
        c + 1 < nc && pthread_create(&tid, NULL, morton_chunk, &next) == 0;
    morton_trace(x, o, c, o->hit2);
    if (threaded)
      pthread_join(tid, NULL);
    else if (c + 1 < nc)
      morton_chunk(&next);
  }
  o->overlapped[rep] = rt_now_s() - t0;
}

/* ---- one bounce ----------------------------------------------------- */

static void run_order(ctx_t *x, order_t *o, int rep) {
  size_t n = o->s.n;
  double t0 = rt_now_s();
  switch (o->kind) {
  case K_NATURAL:
    pt_trace_single(x->scene, &o->s, NULL, n, o->hit, x->threads);
    break;
  case K_NATURAL_PACKETS:
    trace_grouped(x, o, NULL, 0, o->hit);
    break;
  case K_SHUFFLED:
    pt_trace_single(x->scene, &o->s, o->order, n, o->hit, x->threads);
    if (x->fault && n > 0) /* one ray's hit a step further away */
      o->hit[n / 2].t = nextafterf(o->hit[n / 2].t, INFINITY);
    break;
  case K_STREAM_NATURAL:
    pt_stream_trace(&x->tracer, &o->s, 0, n, NULL, o->hit);
    if (x->fault && n > 0) /* a hit half as far again, or one made up */
      o->hit[n / 2] =
          o->hit[n / 2].prim == PT_MISS
              ? (pt_hit_t){0, 1.0f}
              : (pt_hit_t){o->hit[n / 2].prim, 1.5f * o->hit[n / 2].t};
    break;
  case K_TREE:
  case K_STREAM_TREE:
    tree_serial(x, o, rep);
    tree_overlapped(x, o, rep);
    return;
  case K_MORTON:
    morton_serial(x, o, rep);
    morton_overlapped(x, o, rep);
    return;
  }
  o->trace[rep] = o->overlapped[rep] = rt_now_s() - t0;
  o->classify[rep] = o->roundtrip[rep] = o->leafwork[rep] = 0;
}

/* Sizes o's arrays for its stream and makes the orders that cost the
 * renderer nothing: packets of 16 in stream order, the shuffle. */
static void prepare(order_t *o, int bounce, int group_trace,
                    const pt_stream_t *nat) {
  if (IS_STREAM(o->kind)) { /* natural's rays, as they are this bounce */
    pt_stream_reserve(&o->s, nat->n);
    o->s.n = nat->n;
    memcpy(o->s.o, nat->o, 12 * nat->n), memcpy(o->s.d, nat->d, 12 * nat->n);
    memcpy(o->s.path, nat->path, 4 * nat->n);
  }
  size_t n = o->s.n;
  if (n + 1 > o->cap) { /* only what the order uses: big scenes are big */
    int chunked = IS_TREE(o->kind) || o->kind == K_MORTON,
        grouped = IS_TREE(o->kind) || o->kind == K_NATURAL_PACKETS;
    free(o->hit), free(o->hit2), free(o->order), free(o->start), free(o->count);
    o->cap = n + 1;
    o->hit = xcalloc(o->cap, sizeof(pt_hit_t));
    o->hit2 = chunked ? xcalloc(o->cap, sizeof(pt_hit_t)) : NULL;
    o->order = chunked || o->kind == K_SHUFFLED ? xcalloc(o->cap, 4) : NULL;
    o->start = grouped ? xcalloc(o->cap, 4) : NULL;
    o->count = grouped ? xcalloc(o->cap, 4) : NULL;
  }
  if (o->kind == K_NATURAL_PACKETS) {
    o->n_groups = 0;
    size_t gs = group_trace == TRACE_STREAM ? 64 : 16; /* a leaf's worth */
    for (size_t at = 0; at < n; at += gs, o->n_groups++) {
      o->start[o->n_groups] = (uint32_t)at;
      o->count[o->n_groups] = (uint32_t)(n - at < gs ? n - at : gs);
    }
  }
  if (o->kind == K_SHUFFLED)
    pt_shuffle(o->order, n, 0x5eed0000u + (uint64_t)bounce);
}

static int same_stream(const pt_stream_t *a, const pt_stream_t *b) {
  return a->n == b->n && !memcmp(a->o, b->o, 12 * a->n) &&
         !memcmp(a->d, b->d, 12 * a->n) && !memcmp(a->path, b->path, 4 * a->n);
}

/* Rays of o whose hit differs from ref's (every ray when the streams
 * differ): same triangle and the same t, bit for bit. */
static size_t hit_differences(const order_t *ref, const order_t *o,
                              const pt_hit_t *hit) {
  if (!same_stream(&ref->s, &o->s))
    return o->s.n > ref->s.n ? o->s.n : ref->s.n;
  size_t diff = 0;
  for (size_t i = 0; i < o->s.n; i++)
    diff += ref->hit[i].prim != hit[i].prim ||
            memcmp(&ref->hit[i].t, &hit[i].t, sizeof(float)) != 0;
  return diff;
}

/* ---- results -------------------------------------------------------- */

#define MAX_ORDERS 10

typedef struct {
  double trace, classify, roundtrip, leaf, serial, overlapped; /* ms */
  double origin_step; /* mean origin distance of rays traced one after
                         the other, in scene extents */
  double dir_step;    /* mean angle between their directions, degrees */
  double trace_ratio, net_ratio; /* medians of natural's trace time over
                                    this order's trace, overlapped net */
} order_result_t;

typedef struct {
  size_t rays;
  order_result_t r[MAX_ORDERS];
  size_t hit_diff; /* rays, over every order but natural, both runs */
} bounce_result_t;

/* The k-th ray o traced in its last run. */
static uint32_t traced(const order_t *o, size_t *g, size_t *r, size_t k) {
  if (o->kind == K_NATURAL || o->kind == K_NATURAL_PACKETS ||
      o->kind == K_STREAM_NATURAL)
    return (uint32_t)k;
  if (!IS_TREE(o->kind))
    return o->order[k];
  while (*r >= o->count[*g]) /* groups in trace order */
    *r = 0, ++*g;
  return o->order[o->start[*g] + (*r)++];
}

/* How coherent o's sequence was: the mean step in origin and direction
 * from one traced ray to the next, the quantities the orders trade. */
static void coherence(const order_t *o, const pt_scene_t *sc,
                      order_result_t *r) {
  double ext = 0, os = 0, ds = 0;
  for (int k = 0; k < 3; k++)
    ext = fmax(ext, sc->m.hi[k] - sc->m.lo[k]);
  size_t g = 0, at = 0, n = o->s.n;
  uint32_t prev = n ? traced(o, &g, &at, 0) : 0;
  for (size_t k = 1; k < n; k++) {
    uint32_t i = traced(o, &g, &at, k);
    const float *a = o->s.o + 3 * (size_t)prev, *b = o->s.o + 3 * (size_t)i,
                *da = o->s.d + 3 * (size_t)prev, *db = o->s.d + 3 * (size_t)i;
    double dot = 0, la = 0, lb = 0, dist = 0;
    for (int c = 0; c < 3; c++) {
      dist += ((double)a[c] - b[c]) * ((double)a[c] - b[c]);
      dot += (double)da[c] * db[c];
      la += (double)da[c] * da[c], lb += (double)db[c] * db[c];
    }
    os += sqrt(dist);
    ds += acos(fmax(-1.0, fmin(1.0, dot / sqrt(la * lb))));
    prev = i;
  }
  r->origin_step = n > 1 ? os / ((double)(n - 1) * ext) : 0;
  r->dir_step = n > 1 ? ds / (double)(n - 1) * 180 / M_PI : 0;
}

static double median_ms(double *v, int reps) {
  return 1e3 * rt_median(v, (size_t)reps);
}

/* Medians over the reps of o's times, and of its ratios to natural's
 * (nat) in the same rep: the orders of a rep ran one after the other, so
 * a rep's ratio is the steadier figure on a shared machine. */
static void summarize(const order_t *o, const order_t *nat, int reps,
                      order_result_t *r) {
  double v[6][MAX_REPS];
  for (int k = 0; k < reps; k++) {
    v[0][k] = o->trace[k], v[1][k] = o->classify[k];
    v[2][k] = o->roundtrip[k], v[3][k] = o->leafwork[k];
    v[4][k] = o->overlapped[k], v[5][k] = o->trace[k] + o->classify[k];
  }
  r->trace = median_ms(v[0], reps), r->classify = median_ms(v[1], reps);
  r->roundtrip = median_ms(v[2], reps), r->leaf = median_ms(v[3], reps);
  r->overlapped = median_ms(v[4], reps), r->serial = median_ms(v[5], reps);
  for (int k = 0; k < reps; k++) {
    v[0][k] = nat->trace[k] / o->trace[k];
    v[1][k] = nat->trace[k] / o->overlapped[k];
  }
  r->trace_ratio = rt_median(v[0], (size_t)reps);
  r->net_ratio = rt_median(v[1], (size_t)reps);
}

/* The candidate with the least overlapped net time (natural among them:
 * it wins when no classification pays), and the best tree order. */
static void best_orders(const order_t *ords, int n_ord,
                        const bounce_result_t *b, int *best, int *best_tree) {
  *best = 0, *best_tree = -1;
  for (int i = 0; i < n_ord; i++) {
    double t = b->r[i].overlapped;
    if (ords[i].candidate && t < b->r[*best].overlapped)
      *best = i;
    if (ords[i].kind == K_TREE &&
        (*best_tree < 0 || t < b->r[*best_tree].overlapped))
      *best_tree = i;
  }
}

static void print_json(const ctx_t *x, const order_t *ords, int n_ord,
                       const bounce_result_t *res, int n_b, int w, int h,
                       int spp, int reps, size_t image_diff, size_t hit_diff) {
  printf("{\"triangles\": %zu, \"scene\": \"%s\", \"width\": %d, "
         "\"height\": %d, \"spp\": %d, \"bounces_traced\": %d, "
         "\"threads\": %d, \"chunk_rays\": %zu, \"shm\": %s, "
         "\"leaf_size\": %u, "
         "\"reps\": %d, \"mode\": \"%s\", \"group_trace\": \"%s\", "
         "\"leaf_order_source\": "
         "\"%s\", \"rays_per_bounce\": [",
         x->sc.m.nt, x->sc.sky ? "terrain" : "room", w, h, spp, n_b, x->threads,
         x->chunk, x->region ? "true" : "false", ords[0].opt.leaf_size, reps,
         x->light ? "light" : "camera", group_trace_names[x->group_trace],
         leaf_order_source);
  for (int b = 0; b < n_b; b++)
    printf("%s%zu", b ? ", " : "", res[b].rays);
  const rt_trace_agreement_t *ag = &x->tracer.agree;
  const rt_trace_options_t *so = &x->tracer.opt;
  printf("], \"identical\": %s, \"hit_differences\": %zu, "
         "\"image_differences\": %zu, \"agreement\": {\"rays\": %zu, "
         "\"same_primitive\": %zu, \"near_ties\": %zu, \"shared_edges\": "
         "%zu, \"unexplained\": %zu, \"max_rel_t\": %.3g}, \"stream\": "
         "{\"group_size\": %u, \"beam\": %d, \"child_order\": %d, "
         "\"single_max\": %u, "
         "\"isa\": \"%s\", \"bvh_build_ms\": %.1f}, \"bounces\": [",
         hit_diff || image_diff ? "false" : "true", hit_diff, image_diff,
         ag->rays, ag->same_primitive, ag->near_ties, ag->shared_edges,
         ag->unexplained, ag->max_rel_t, so->group_size, so->beam,
         (int)so->child_order, so->single_max,
         rt_trace_isa_supported(RT_TRACE_ISA_AVX2) ? "avx2" : "scalar",
         1e3 * x->tracer.build_s);
  for (int b = 0; b < n_b; b++) {
    const bounce_result_t *r = &res[b];
    int best, best_tree;
    best_orders(ords, n_ord, r, &best, &best_tree);
    double nat = r->r[0].trace;
    printf("%s{\"bounce\": %d, \"rays\": %zu, \"natural_ms\": %.6f, "
           "\"orders\": {",
           b ? ", " : "", b, r->rays, nat);
    for (int i = 0; i < n_ord; i++) {
      const order_result_t *o = &r->r[i];
      printf("%s\"%s\": {\"trace_ms\": %.6f, \"classify_ms\": %.6f, "
             "\"net_ms_serial\": %.6f, \"net_ms_overlapped\": %.6f, "
             "\"roundtrip_ms\": %.6f, \"leaf_ms\": %.6f, "
             "\"trace_speedup\": %.4f, \"net_speedup_serial\": %.4f, "
             "\"net_speedup_overlapped\": %.4f, \"trace_ratio_median\": "
             "%.4f, \"net_ratio_median\": %.4f, \"origin_step\": %.6f, "
             "\"direction_step_deg\": %.3f}",
             i ? ", " : "", ords[i].name, o->trace, o->classify, o->serial,
             o->overlapped, o->roundtrip, o->leaf, nat / o->trace,
             nat / o->serial, nat / o->overlapped, o->trace_ratio, o->net_ratio,
             o->origin_step, o->dir_step);
    }
    printf("}, \"best_order\": \"%s\", \"net_speedup\": %.4f, "
           "\"policy\": \"%s\"",
           ords[best].name, nat / r->r[best].overlapped,
           ords[best].kind == K_TREE || ords[best].kind == K_MORTON ? "reorder"
           : ords[best].kind == K_STREAM_TREE ? "reorder, stream tracer"
           : ords[best].kind == K_STREAM_NATURAL
               ? "stream tracer, natural order"
               : "keep the natural order: no classification pays");
    if (best_tree >= 0) {
      const order_result_t *t = &r->r[best_tree];
      printf(", \"best_tree_order\": \"%s\", \"tree_net_speedup\": %.4f, "
             "\"tree_net_speedup_serial\": %.4f, \"tree_trace_speedup\": "
             "%.4f, \"tree_hidden_fraction\": %.4f",
             ords[best_tree].name, nat / t->overlapped, nat / t->serial,
             nat / t->trace,
             t->classify > 0 ? (t->serial - t->overlapped) / t->classify : 0);
    }
    printf("}");
  }
  printf("]}\n");
}

static void print_text(const ctx_t *x, const order_t *ords, int n_ord,
                       const bounce_result_t *res, int n_b, size_t image_diff,
                       size_t hit_diff) {
  printf("scene    %zu triangles (%s), Embree on %d thread%s, chunks of "
         "%zu rays; leaf_order index made on the %s\n",
         x->sc.m.nt, x->sc.sky ? "terrain and boxes, sky" : "room with a light",
         x->threads, x->threads > 1 ? "s" : "", x->chunk, leaf_order_source);
  for (int b = 0; b < n_b; b++) {
    const bounce_result_t *r = &res[b];
    int best, best_tree;
    best_orders(ords, n_ord, r, &best, &best_tree);
    printf("bounce %d %zu rays: natural %.1f ms\n", b, r->rays, r->r[0].trace);
    for (int i = 1; i < n_ord; i++) {
      const order_result_t *o = &r->r[i];
      printf("  %-16s trace %8.1f  classify %7.1f  net serial %8.1f  "
             "overlapped %8.1f ms  (%.2fx)\n",
             ords[i].name, o->trace, o->classify, o->serial, o->overlapped,
             r->r[0].trace / o->overlapped);
    }
    printf("  best %s: %.2fx net%s\n", ords[best].name,
           r->r[0].trace / r->r[best].overlapped,
           best == 0 ? " (keeps the natural order: no classification pays)"
                     : "");
  }
  const rt_trace_agreement_t *ag = &x->tracer.agree;
  printf("stream   agreement with Embree over %zu rays: %zu same, %zu near "
         "ties, %zu shared edges, %zu unexplained\n",
         ag->rays, ag->same_primitive, ag->near_ties, ag->shared_edges,
         ag->unexplained);
  printf("check    %s (%zu hit, %zu radiance differences)\n",
         hit_diff || image_diff ? "ORDERS DISAGREE"
                                : "every order gives the same hit for every "
                                  "ray and the same image",
         hit_diff, image_diff);
}

/* ---- main ----------------------------------------------------------- */

/* The orders --orders may name, as order_t names them (natural is always
 * traced: the baseline), and the tree orders --leaf-orders makes. */
static const char *const order_names[] = {"natural",     "natural_packets",
                                          "tree_key",    "tree_index",
                                          "tree_origin", "morton",
                                          "shuffled",    "stream_natural",
                                          "stream_tree", NULL};
static const char *const leaf_mode_names[] = {"key", "index", "origin", NULL};

/* The orders a comma list names into bits of order_names; NULL, or where
 * the name it does not know starts. */
static const char *order_bits(const char *list, uint64_t *bits) {
  *bits = 0;
  for (const char *p = list;; p++) {
    size_t n = strcspn(p, ","), k = 0;
    while (order_names[k] &&
           (strlen(order_names[k]) != n || strncmp(order_names[k], p, n)))
      k++;
    if (order_names[k] == NULL)
      return p;
    *bits |= 1ull << k;
    p += n;
    if (*p == '\0')
      return NULL;
  }
}

/* Keeps the orders whose bit is set in only (natural always). */
static int keep_orders(order_t *ords, int n, uint64_t only) {
  int kept = 1;
  for (int i = 1; i < n; i++)
    for (int k = 0; order_names[k]; k++)
      if (!strcmp(ords[i].name, order_names[k]) && (only >> k & 1))
        ords[kept++] = ords[i];
  return kept;
}

/* Adds the tree orders --leaf-orders names: any of key, index, origin. */
static int add_tree_orders(order_t *ords, int n, uint64_t modes,
                           uint32_t leaf_size) {
  for (int m = LEAF_KEY; m <= LEAF_ORIGIN; m++) {
    if (!(modes >> m & 1))
      continue;
    order_t *o = &ords[n++];
    o->name = order_names[2 + m]; /* tree_key, tree_index, tree_origin */
    o->kind = K_TREE;
    o->leaf_mode = (leaf_mode_t)m;
    o->candidate = 1;
    rt_options_default(&o->opt);
    o->opt.leaf_size = leaf_size;
    leaf_order_request(&o->opt, m == LEAF_INDEX);
  }
  return n;
}

/* The command line. */
typedef struct {
  rt_flags_conn_t conn; /* --socket, --tcp, --timeout */
  const char *obj, *png;
  uint64_t leaf_orders; /* bits of leaf_mode_names */
  uint64_t only;        /* --orders: bits of order_names */
  int g, w, h, spp, bounces, threads, reps, json, fault, group_trace, light;
  int shm;
  int stream_beam, stream_child;
  long chunk, leaf_size, stream_group, stream_single;
} args_t;

static const args_t default_args = {
    .conn = RT_FLAGS_CONN_DEFAULT,
    .leaf_orders = 1u << LEAF_KEY | 1u << LEAF_INDEX,
    .only = (1u << (sizeof(order_names) / sizeof(*order_names) - 1)) - 1,
    .g = 300,
    .w = 320,
    .h = 240,
    .spp = 4,
    .bounces = 3,
    .threads = 1,
    .reps = 3,
    .group_trace = TRACE_PACKETS,
    .chunk = 1 << 17,
    .leaf_size = 64,
    .stream_group = 4096,
    .stream_single = 4,
    .stream_child = RT_TRACE_CHILDREN_DIRECTION};

/* Fills o from argv; RT_FLAGS_RUN to go on, else the exit status. */
static int parse_args(int argc, char **argv, args_t *o) {
  const char *only = NULL, *bad = NULL;
  *o = default_args;
  const rt_flag_t flags[] = {
      RT_FLAG_SOCKET(&o->conn),
      RT_FLAG_TCP(&o->conn),
      RT_FLAG_TIMEOUT(&o->conn, "of connecting and of each answer"),
      RT_FLAG_UINT("--size", o->g, 2, 20000, "G",
                   "a G x G terrain with boxes (2 G^2 triangles)"),
      RT_FLAG_STRING("--obj", o->obj, "FILE",
                     "a room around the triangles of a Wavefront .obj "
                     "instead"),
      RT_FLAG_UINT("--width", o->w, 1, 16384, "W", "the image's width"),
      RT_FLAG_UINT("--height", o->h, 1, 16384, "H", "the image's height"),
      RT_FLAG_UINT("--spp", o->spp, 1, 4096, "S", "paths a pixel"),
      RT_FLAG_UINT("--bounces", o->bounces, 0, 64, "B",
                   "diffuse bounces after the first rays"),
      RT_FLAG_UINT("--threads", o->threads, 1, 64, "N",
                   "Embree's and the stream tracer's threads"),
      RT_FLAG_UINT("--chunk-rays", o->chunk, 0, 1l << 30, "C",
                   "rays a classification request (0: a bounce's all)"),
      RT_FLAG_UINT("--leaf-size", o->leaf_size, 1, 1l << 30, "L",
                   "the tree's leaf size"),
      RT_FLAG_SET("--leaf-orders", o->leaf_orders, leaf_mode_names, "LIST",
                  "the tree orders: rays inside a leaf by key, by index, or "
                  "sorted by origin"),
      RT_FLAG_STRING("--orders", only, "LIST",
                     "trace only these orders, a comma list of "
                     "natural_packets, tree_key, tree_index, tree_origin, "
                     "morton, shuffled, stream_natural and stream_tree "
                     "(natural always: the baseline; default: every one)"),
      RT_FLAG_CHOICE("--group-trace", o->group_trace, group_trace_names,
                     "packets|single|stream",
                     "how the grouped orders trace a group: packets of 16, "
                     "one ray at a time, or one rtcIntersect1M stream"),
      RT_FLAG_UINT("--reps", o->reps, 1, MAX_REPS, "R", "timed repetitions"),
      RT_FLAG_STRING("--png", o->png, "OUT.png",
                     "write the image (not with --light)"),
      RT_FLAG_SWITCH("--json", o->json, "one JSON object instead of text"),
      RT_FLAG_SWITCH("--shm", o->shm,
                     "the tree orders' rays and answers through a "
                     "shared-memory region (Unix socket only)"),
      RT_FLAG_SWITCH("--light", o->light,
                     "trace photons from the lights instead of camera rays"),
      RT_FLAG_UINT("--stream-group", o->stream_group, 1, 65536, "G",
                   "the stream tracer's groups of G rays"),
      RT_FLAG_UINT("--stream-beam", o->stream_beam, 0, 1, "0|1",
                   "the stream tracer's beam test"),
      RT_FLAG_UINT("--stream-child", o->stream_child, 0, 2, "0|1|2",
                   "the stream tracer's child order: direction, axis, stored"),
      RT_FLAG_UINT("--stream-single", o->stream_single, 0, 65536, "N",
                   "lists of up to N rays go on alone"),
      RT_FLAG_SWITCH("--inject-fault", o->fault,
                     "move one hit in one order: the check must catch it "
                     "(tests/test_pt.sh)"),
  };
  const rt_flags_spec_t spec = {
      "raytree-pt",
      "A wavefront diffuse path tracer on Embree 3: each bounce's rays traced "
      "in\nseveral orders, with and without raytreed's tree, each checked to "
      "give the same\nhits.",
      "Exits 1 when the orders disagree or raytreed cannot be reached, 2 on "
      "bad flags.",
      NULL,
      NULL,
      flags,
      sizeof(flags) / sizeof(*flags)};
  int rc = rt_flags_parse(&spec, argc, argv);
  if (rc != RT_FLAGS_RUN)
    return rc;
  if (only && (bad = order_bits(only, &o->only)) != NULL)
    return rt_flags_fail(&spec, "--orders names no order '%.*s'",
                         (int)strcspn(bad, ","), bad);
  if ((rc = rt_flags_check_shm(&spec, o->shm, &o->conn)) != RT_FLAGS_RUN)
    return rc;
  if ((double)o->w * o->h * o->spp > 0x7fffffff)
    return rt_flags_fail(&spec, "--width x --height x --spp must stay below "
                                "2^31 paths");
  return RT_FLAGS_RUN;
}

/* The orders to trace, natural first; returns how many. */
static int make_orders(order_t *ords, const args_t *a) {
  memset(ords, 0, sizeof(order_t) * MAX_ORDERS);
  ords[0] = (order_t){.name = "natural", .kind = K_NATURAL, .candidate = 1};
  ords[1] = (order_t){
      .name = "natural_packets", .kind = K_NATURAL_PACKETS, .candidate = 1};
  int n = add_tree_orders(ords, 2, a->leaf_orders, (uint32_t)a->leaf_size);
  ords[n++] = (order_t){.name = "morton", .kind = K_MORTON, .candidate = 1};
  ords[n++] = (order_t){.name = "shuffled", .kind = K_SHUFFLED};
  ords[n++] = (order_t){
      .name = "stream_natural", .kind = K_STREAM_NATURAL, .candidate = 1};
  ords[n++] =
      (order_t){.name = "stream_tree", .kind = K_STREAM_TREE, .candidate = 1};
  n = keep_orders(ords, n, a->only);
  for (int i = 0; i < n; i++)
    if (ords[i].kind != K_TREE) {
      rt_options_default(&ords[i].opt);
      ords[i].opt.leaf_size = (uint32_t)a->leaf_size;
    }
  return n;
}

/* Bounce b in every order, reps times interleaved; checks the hits
 * (Embree orders bit for bit, stream orders classified), then shades. */
static void run_bounce(ctx_t *x, order_t *ords, int n_ord, const args_t *a,
                       int b, bounce_result_t *res) {
  for (int i = 0; i < n_ord; i++)
    prepare(&ords[i], b, x->group_trace, &ords[0].s);
  for (int k = 0; k < a->reps; k++)
    for (int j = 0; j < n_ord; j++) /* a new first order each rep */
      run_order(x, &ords[(j + k) % n_ord], k);
  res->rays = ords[0].s.n;
  for (int i = 0; i < n_ord; i++) {
    order_t *o = &ords[i];
    summarize(o, &ords[0], a->reps, &res->r[i]);
    coherence(o, &x->sc, &res->r[i]);
    if (IS_STREAM(o->kind)) { /* classified, not bit for bit */
      pt_stream_agree(&x->tracer, &ords[0].s, ords[0].hit, o->hit);
      if (o->kind == K_STREAM_TREE)
        pt_stream_agree(&x->tracer, &ords[0].s, ords[0].hit, o->hit2);
    } else if (i > 0) {
      res->hit_diff += hit_differences(&ords[0], o, o->hit);
      if (o->kind == K_TREE || o->kind == K_MORTON)
        res->hit_diff += hit_differences(&ords[0], o, o->hit2);
    }
  }
  for (int i = 0; i < n_ord; i++)
    if (!IS_STREAM(ords[i].kind))
      pt_shade(&x->sc, &ords[i].s, ords[i].hit, b, a->bounces, &ords[i].paths,
               &ords[i].s);
}

/* The image's check: every Embree order's radiance, path by path. */
static size_t image_differences(const order_t *ords, int n_ord) {
  size_t diff = 0;
  for (int i = 1; i < n_ord; i++)
    for (size_t p = 0;
         !IS_STREAM(ords[i].kind) && p < 3 * ords[0].paths.n_paths; p++)
      diff += memcmp(&ords[i].paths.radiance[p], &ords[0].paths.radiance[p],
                     sizeof(float)) != 0;
  return diff;
}

/* The scene, Embree's BVH and the stream tracer's; 0, or 2 on failure. */
static int open_scene(ctx_t *x, const args_t *a, RTCDevice *dev) {
  if (a->obj ? pt_scene_room(&x->sc, a->obj)
             : (pt_scene_terrain(&x->sc, a->g), 0)) {
    fprintf(stderr, "raytree-pt: cannot read triangles from %s\n", a->obj);
    return 2;
  }
  char cfg[32];
  snprintf(cfg, sizeof(cfg), "threads=%d", a->threads);
  *dev = rtcNewDevice(cfg);
  x->scene = pt_scene_bvh(*dev, &x->sc);
  pt_tracer_init(&x->tracer, &x->sc.m, a->threads);
  x->tracer.opt.group_size = (uint32_t)a->stream_group;
  x->tracer.opt.beam = a->stream_beam;
  x->tracer.opt.child_order = (rt_trace_child_order_t)a->stream_child;
  x->tracer.opt.single_max = (uint32_t)a->stream_single;
  return 0;
}

static void write_png(const order_t *nat, const args_t *a) {
  if (a->png == NULL || a->light) /* photons make no picture here */
    return;
  uint8_t *rgb = xcalloc(3 * (size_t)a->w * (size_t)a->h, 1);
  pt_image(&nat->paths, a->w, a->h, a->spp, rgb);
  if (demo_write_png(a->png, rgb, a->w, a->h, 3) != 0)
    fprintf(stderr, "raytree-pt: cannot write %s\n", a->png);
  free(rgb);
}

/* The daemon as the flags say; NULL after saying how to start one. */
static rt_client_t *connect_daemon(const rt_flags_conn_t *conn) {
  rt_error_t err;
  char where[300], port[16];
  rt_client_t *c = rt_flags_connect(conn, &err);
  if (c == NULL) {
    snprintf(port, sizeof(port), "%d", conn->port);
    rt_flags_where(conn, where, sizeof(where));
    fprintf(stderr,
            "raytree-pt: cannot reach raytreed at %s: %s (start one with: "
            "raytreed %s %s)\n",
            where, err.msg, rt_flags_is_tcp(conn) ? "--tcp" : "--socket",
            rt_flags_is_tcp(conn) ? port : conn->socket);
  }
  return c;
}

int main(int argc, char **argv) {
  args_t a;
  int rc = parse_args(argc, argv, &a);
  if (rc != RT_FLAGS_RUN)
    return rc;
  /* The daemon first: with none to talk to there is nothing to measure. */
  ctx_t x = {.threads = a.threads,
             .chunk = (size_t)a.chunk,
             .fault = a.fault,
             .group_trace = a.group_trace,
             .light = a.light};
  if ((x.client = connect_daemon(&a.conn)) == NULL)
    return 1;
  order_t ords[MAX_ORDERS];
  int n_ord = make_orders(ords, &a);
  RTCDevice dev;
  if (open_scene(&x, &a, &dev))
    return 2;
  for (int i = 0; i < n_ord; i++) {
    pt_paths_init(&ords[i].paths, a.w, a.h, a.spp);
    if (a.light)
      pt_light_rays(&x.sc, &ords[i].paths, &ords[i].s);
    else
      pt_camera_rays(&x.sc, a.w, a.h, a.spp, &ords[i].paths, &ords[i].s);
  }
  for (int i = 0; a.shm && x.region == NULL && i < n_ord; i++)
    if (IS_TREE(ords[i].kind)) /* the only orders raytreed classifies */
      shm_open(&x, ords[0].s.n, &ords[i].opt);
  bounce_result_t *res = xcalloc((size_t)a.bounces + 1, sizeof(*res));
  size_t hit_diff = 0;
  int n_b = 0;
  for (int b = 0; b <= a.bounces && ords[0].s.n > 0; b++, n_b++) {
    run_bounce(&x, ords, n_ord, &a, b, &res[b]);
    hit_diff += res[b].hit_diff;
  }
  size_t image_diff = image_differences(ords, n_ord);
  write_png(&ords[0], &a);
  if (a.json)
    print_json(&x, ords, n_ord, res, n_b, a.w, a.h, a.spp, a.reps, image_diff,
               hit_diff);
  else
    print_text(&x, ords, n_ord, res, n_b, image_diff, hit_diff);
  for (int i = 0; i < n_ord; i++) {
    order_t *o = &ords[i];
    pt_stream_free(&o->s);
    pt_paths_free(&o->paths);
    free(o->hit), free(o->hit2), free(o->order), free(o->start), free(o->count);
  }
  free(res);
  int wrong = x.tracer.agree.unexplained > 0;
  pt_tracer_free(&x.tracer);
  rt_error_t err;
  if (x.region && rt_client_region_free(x.client, x.region, &err) != RT_EOK)
    fprintf(stderr, "raytree-pt: freeing the region: %s\n", err.msg);
  rt_client_close(x.client);
  rtcReleaseScene(x.scene);
  rtcReleaseDevice(dev);
  pt_scene_free(&x.sc);
  return hit_diff || image_diff || wrong ? 1 : 0;
}
