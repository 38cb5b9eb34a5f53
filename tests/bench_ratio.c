/* bench_ratio: the engine against a yardstick, run alternately with it.
 *
 * This machine's speed moves by +-50 % from one run to the next, so no lone
 * time means anything. Each round runs the yardstick, a plain 2-thread LSD
 * radix sort (8-bit digits, 8 passes) of the batch's own 58-bit keys with
 * 32-bit values (its arrays on huge pages, like the engine's buffers), and
 * then the engine's build of the same batch, and takes
 * their ratio; the table reports the median ratio over at least 7 rounds and
 * its spread (min .. max), per distribution, batch size and leaf order, with
 * the engine's median ns a ray (rt_tree_t.timings.total, the figure the
 * daemon reports). Within each round every size and leaf order of a
 * distribution takes its turn, so the rows of one distribution see the
 * machine in the same state and their ns a ray compare. Every timed tree is
 * checked against the first one built of the same batch (SPEC section 8: the
 * same bytes every run).
 *
 * Distributions: uniform; a pinhole camera (one origin), its rays in random
 * order and in pixel order (as a renderer sends them); an area light
 * (origins on a square, directions in a narrow cone); clustered; AO rays on
 * ../shared/data/bunny.obj (skipped, with a note, where it is absent).
 *
 * usage: bench_ratio [--out DIR] [--sizes N,N,...] [--rounds R]
 *                    [--dists NAME,...] [--obj FILE]
 * Writes DIR/ratio.md and DIR/ratio.json when --out is given.
 */
#include <math.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <time.h>

#include "client/rays/rays.h"
#include "proto/util.h"
#include "server/engine/contract.h"
#include "server/engine/engine.h"
#include "tests/support/fixture.h"

#define MAX_ROUNDS 101
#define MAX_SIZES 8
static const double PI = 3.14159265358979323846;

/* ---- the yardstick ---------------------------------------------------- */

typedef struct {
  const uint64_t *keys_in;
  const uint32_t *vals_in;
  uint64_t *keys_out;
  uint32_t *vals_out;
  size_t lo, hi;    /* this thread's share of the input */
  unsigned shift;   /* the digit of this pass */
  size_t hist[256]; /* counts, then this thread's first output slot */
} lsd_part_t;

static void *lsd_count(void *arg) {
  lsd_part_t *p = arg;
  memset(p->hist, 0, sizeof(p->hist));
  for (size_t i = p->lo; i < p->hi; i++)
    p->hist[(p->keys_in[i] >> p->shift) & 255]++;
  return NULL;
}

static void *lsd_scatter(void *arg) {
  lsd_part_t *p = arg;
  for (size_t i = p->lo; i < p->hi; i++) {
    size_t at = p->hist[(p->keys_in[i] >> p->shift) & 255]++;
    p->keys_out[at] = p->keys_in[i];
    p->vals_out[at] = p->vals_in[i];
  }
  return NULL;
}

/* Sorts (k, v) stably by the low 64 bits in 8 passes on 2 threads; t and
 * tv are scratch of n entries. The result ends in k, v. */
static void lsd_sort(uint64_t *k, uint32_t *v, uint64_t *t, uint32_t *tv,
                     size_t n) {
  lsd_part_t part[2];
  for (unsigned shift = 0; shift < 64; shift += 8) {
    for (int w = 0; w < 2; w++) {
      part[w].keys_in = k, part[w].vals_in = v;
      part[w].keys_out = t, part[w].vals_out = tv;
      part[w].lo = n * (size_t)w / 2, part[w].hi = n * (size_t)(w + 1) / 2;
      part[w].shift = shift;
    }
    pthread_t th;
    pthread_create(&th, NULL, lsd_count, &part[1]);
    lsd_count(&part[0]);
    pthread_join(th, NULL);
    size_t at = 0;
    for (int d = 0; d < 256; d++)
      for (int w = 0; w < 2; w++) {
        size_t c = part[w].hist[d];
        part[w].hist[d] = at;
        at += c;
      }
    pthread_create(&th, NULL, lsd_scatter, &part[1]);
    lsd_scatter(&part[0]);
    pthread_join(th, NULL);
    uint64_t *sk = k;
    k = t, t = sk;
    uint32_t *sv = v;
    v = tv, tv = sv;
  }
  /* 8 passes: an even number of swaps, so the result is back in k, v. */
}

/* The batch's exact keys (SPEC section 4, tight bounds, depth 11), from the
 * contract's own functions. Returns 0, or -1 for a batch with invalid
 * rays (the bench makes none). */
static int batch_keys(const rt_batch_t *b, uint64_t *keys) {
  const unsigned depth = RT_MAX_DEPTH;
  float *p = malloc(sizeof(float) * RT_DIMS * (b->n ? b->n : 1));
  unsigned *face = malloc(sizeof(unsigned) * (b->n ? b->n : 1));
  float lo[RT_ROOTS][RT_DIMS], hi[RT_ROOTS][RT_DIMS];
  int seen[RT_ROOTS] = {0};
  for (size_t i = 0; i < b->n; i++) {
    if (rt_classify_ray(b->origins + 3 * i, b->directions + 3 * i,
                        p + RT_DIMS * i, &face[i]) != RT_RAY_VALID) {
      free(p), free(face);
      return -1;
    }
    for (int k = 0; k < RT_DIMS; k++) {
      float x = p[RT_DIMS * i + k];
      if (!seen[face[i]] || x < lo[face[i]][k])
        lo[face[i]][k] = x;
      if (!seen[face[i]] || x > hi[face[i]][k])
        hi[face[i]][k] = x;
    }
    seen[face[i]] = 1;
  }
  float *table = malloc(sizeof(float) * RT_ROOTS * RT_DIMS << depth);
  for (int f = 0; f < RT_ROOTS; f++)
    for (int k = 0; k < RT_DIMS && seen[f]; k++)
      rt_fill_boundaries(lo[f][k], hi[f][k], depth, depth,
                         table + ((size_t)(f * RT_DIMS + k) << depth));
  for (size_t i = 0; i < b->n; i++) {
    uint32_t q[RT_DIMS];
    for (int k = 0; k < RT_DIMS; k++)
      q[k] = rt_cell_index(p[RT_DIMS * i + k],
                           table + ((size_t)(face[i] * RT_DIMS + k) << depth),
                           depth);
    keys[i] = rt_make_key(face[i], q, depth);
  }
  free(table), free(p), free(face);
  return 0;
}

/* ---- the batches ------------------------------------------------------ */

typedef enum {
  D_UNIFORM,
  D_CAMERA,
  D_PIXELS,
  D_AREA,
  D_CLUSTERED,
  D_BUNNY,
  D_COUNT
} dist_t;
static const char *const dist_names[D_COUNT] = {
    "uniform", "camera", "pixels", "area", "clustered", "bunny-ao"};

typedef struct {
  float *v; /* nv x 3 */
  int *f;   /* nf x 3 vertex indices */
  size_t nv, nf;
} mesh_t;

/* The vertices and triangles of an OBJ file (faces of more sides are fanned;
 * "v/t/n" indices keep their vertex). Returns 0, or -1 when unreadable. */
static int load_obj(mesh_t *m, const char *path) {
  FILE *fp = fopen(path, "r");
  if (fp == NULL)
    return -1;
  size_t cv = 1024, cf = 1024;
  m->v = malloc(12 * cv), m->f = malloc(12 * cf), m->nv = m->nf = 0;
  char line[1024];
  while (fgets(line, sizeof(line), fp)) {
    if (line[0] == 'v' && line[1] == ' ') {
      if (m->nv == cv)
        m->v = realloc(m->v, 12 * (cv *= 2));
      float *x = m->v + 3 * m->nv;
      if (sscanf(line + 2, "%f %f %f", x, x + 1, x + 2) == 3)
        m->nv++;
    } else if (line[0] == 'f' && line[1] == ' ') {
      int idx[64], k = 0;
      for (char *s = strtok(line + 2, " \t\r\n"); s && k < 64;
           s = strtok(NULL, " \t\r\n"))
        idx[k++] = atoi(s);
      for (int j = 1; j + 1 < k; j++) {
        if (m->nf == cf)
          m->f = realloc(m->f, 12 * (cf *= 2));
        int t[3] = {idx[0], idx[j], idx[j + 1]};
        for (int c = 0; c < 3; c++)
          m->f[3 * m->nf + c] = t[c] > 0 ? t[c] - 1 : (int)m->nv + t[c];
        m->nf++;
      }
    }
  }
  fclose(fp);
  for (size_t i = 0; i < 3 * m->nf; i++)
    if (m->f[i] < 0 || (size_t)m->f[i] >= m->nv)
      return -1;
  return m->nf > 0 ? 0 : -1;
}

/* A direction in the cone of half-angle `half` (radians) around axis a
 * (unit), from two uniform numbers. */
static void cone_dir(const float a[3], double half, float u1, float u2,
                     float out[3]) {
  double c = 1 - u1 * (1 - cos(half)), s = sqrt(fmax(0, 1 - c * c));
  double phi = 2 * PI * u2;
  float t[3] = {fabsf(a[0]) < 0.9f ? 1.0f : 0.0f,
                fabsf(a[0]) < 0.9f ? 0.0f : 1.0f, 0};
  float b1[3] = {a[1] * t[2] - a[2] * t[1], a[2] * t[0] - a[0] * t[2],
                 a[0] * t[1] - a[1] * t[0]};
  float l = sqrtf(b1[0] * b1[0] + b1[1] * b1[1] + b1[2] * b1[2]);
  for (int k = 0; k < 3; k++)
    b1[k] /= l;
  float b2[3] = {a[1] * b1[2] - a[2] * b1[1], a[2] * b1[0] - a[0] * b1[2],
                 a[0] * b1[1] - a[1] * b1[0]};
  for (int k = 0; k < 3; k++)
    out[k] = (float)(c * a[k] + s * (cos(phi) * b1[k] + sin(phi) * b2[k]));
}

/* AO rays: a point on a random triangle (area-uniform within it), a
 * cosine-weighted direction about its normal. */
static void bunny_rays(rt_rays_t *r, const mesh_t *m, uint64_t seed) {
  uint64_t st = seed;
  for (size_t i = 0; i < r->n; i++) {
    const int *t = m->f + 3 * (rt_rng_next(&st) % m->nf);
    const float *a = m->v + 3 * t[0], *b = m->v + 3 * t[1],
                *c = m->v + 3 * t[2];
    float s = sqrtf(rt_rng_float(&st)), w = rt_rng_float(&st);
    float e1[3], e2[3], n[3];
    for (int k = 0; k < 3; k++) {
      r->origins[3 * i + k] =
          (1 - s) * a[k] + s * (1 - w) * b[k] + s * w * c[k];
      e1[k] = b[k] - a[k], e2[k] = c[k] - a[k];
    }
    n[0] = e1[1] * e2[2] - e1[2] * e2[1];
    n[1] = e1[2] * e2[0] - e1[0] * e2[2];
    n[2] = e1[0] * e2[1] - e1[1] * e2[0];
    float l = sqrtf(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
    if (!(l > 0))
      n[0] = 0, n[1] = 1, n[2] = 0, l = 1;
    for (int k = 0; k < 3; k++)
      n[k] /= l;
    /* Cosine-weighted: a cone of 90 degrees with cos^2 uniform. */
    float u1 = rt_rng_float(&st), u2 = rt_rng_float(&st);
    cone_dir(n, PI / 2, 1 - sqrtf(1 - u1), u2, r->directions + 3 * i);
  }
}

/* Origins on a 2 x 2 square at y = 10, directions within 10 degrees of -y. */
static void area_rays(rt_rays_t *r, uint64_t seed) {
  uint64_t st = seed;
  const float down[3] = {0, -1, 0};
  for (size_t i = 0; i < r->n; i++) {
    r->origins[3 * i] = 2 * rt_rng_float(&st) - 1;
    r->origins[3 * i + 1] = 10;
    r->origins[3 * i + 2] = 2 * rt_rng_float(&st) - 1;
    float u1 = rt_rng_float(&st), u2 = rt_rng_float(&st);
    cone_dir(down, 10 * PI / 180, u1, u2, r->directions + 3 * i);
  }
}

static int make_batch(rt_rays_t *r, dist_t d, size_t n, const mesh_t *bunny) {
  if (rt_rays_alloc(r, n) < 0)
    return -1;
  switch (d) {
  case D_UNIFORM:
    rt_rays_generate(r, RT_DIST_UNIFORM, 1);
    break;
  case D_CAMERA:
    rt_rays_generate(r, RT_DIST_CAMERA, 1);
    break;
  case D_PIXELS:
    rt_rays_generate(r, RT_DIST_PIXELS, 1);
    break;
  case D_CLUSTERED:
    rt_rays_generate(r, RT_DIST_CLUSTERED, 1);
    break;
  case D_AREA:
    area_rays(r, 1);
    break;
  case D_BUNNY:
    bunny_rays(r, bunny, 1);
    break;
  default:
    return -1;
  }
  return 0;
}

/* ---- rounds ------------------------------------------------------------ */

typedef struct {
  const char *dist;
  size_t n;
  const char *order;
  int rounds;
  double ratio_med, ratio_min, ratio_max; /* engine / yardstick */
  double engine_ms, yard_ms;              /* medians */
  double ns_per_ray;                      /* engine median / n */
  rt_timings_t phase_ms; /* each phase's median over the rounds: which one
                            holds a row back */
  int wrong;             /* trees that differed */
} row_t;

/* The yardstick's arrays, bytes in all: a mapping of their own on huge
 * pages, as the engine's buffers of 2 MiB or more are
 * (server/engine/device.c), so the two differ in what they do, not in how
 * their memory is mapped. NULL when out of memory. */
static void *yard_map(size_t bytes) {
  void *p = mmap(NULL, bytes, PROT_READ | PROT_WRITE,
                 MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
  if (p == MAP_FAILED)
    return NULL;
  (void)madvise(p, bytes, MADV_HUGEPAGE);
  return p;
}

/* One batch under measurement: its rays, the yardstick's arrays, the first
 * tree of each leaf order (every later one must equal it), and each
 * round's samples. */
typedef struct {
  rt_rays_t rays;
  rt_batch_t b;
  uint64_t *keys, *k, *t; /* the keys; the yardstick's copy and scratch */
  uint32_t *v, *tv;
  void *yard_mem; /* where all five live */
  size_t yard_len;
  rt_tree_t first[2]; /* by leaf order */
  double ratio[2][MAX_ROUNDS], eng[2][MAX_ROUNDS], yard[2][MAX_ROUNDS];
  rt_timings_t phases[2][MAX_ROUNDS];
  int wrong[2];
} cell_t;

static void cell_free(cell_t *c) {
  if (c->yard_mem)
    munmap(c->yard_mem, c->yard_len);
  rt_tree_free(&c->first[0]);
  rt_tree_free(&c->first[1]);
  rt_rays_free(&c->rays);
}

/* The yardstick's arrays and the first trees (which also warm the engine
 * for the batch's size); -1 when out of memory or the rays are invalid. */
static int cell_setup(rt_engine_t *e, cell_t *c) {
  size_t n = c->rays.n;
  c->b = rt_rays_batch(&c->rays);
  c->yard_len = 32 * (n ? n : 1);
  if ((c->yard_mem = yard_map(c->yard_len)) == NULL)
    return -1;
  c->keys = c->yard_mem;
  c->k = c->keys + n, c->t = c->k + n;
  c->v = (uint32_t *)(c->t + n), c->tv = c->v + n;
  if (batch_keys(&c->b, c->keys) < 0)
    return -1;
  for (int o = 0; o < 2; o++) {
    rt_options_t opt;
    rt_options_default(&opt);
    opt.leaf_order = (rt_leaf_order_t)o;
    rt_error_t err;
    if (rt_engine_build(e, &c->b, &opt, &c->first[o], &err) != RT_EOK) {
      fprintf(stderr, "bench_ratio: %s\n", err.msg);
      exit(1);
    }
  }
  return 0;
}

/* Round i of leaf order o: the yardstick, then the engine. */
static void cell_round(rt_engine_t *e, cell_t *c, int o, int i) {
  size_t n = c->rays.n;
  memcpy(c->k, c->keys, 8 * n);
  for (size_t j = 0; j < n; j++)
    c->v[j] = (uint32_t)j;
  double t0 = rt_now_s();
  lsd_sort(c->k, c->v, c->t, c->tv, n);
  c->yard[o][i] = rt_now_s() - t0;
  rt_options_t opt;
  rt_options_default(&opt);
  opt.leaf_order = (rt_leaf_order_t)o;
  rt_error_t err;
  rt_tree_t tree;
  if (rt_engine_build(e, &c->b, &opt, &tree, &err) != RT_EOK) {
    fprintf(stderr, "bench_ratio: %s\n", err.msg);
    exit(1);
  }
  c->eng[o][i] = tree.timings.total;
  c->phases[o][i] = tree.timings;
  char msg[256];
  c->wrong[o] += rt_tree_diff(&tree, &c->first[o], msg, sizeof(msg)) != 0;
  rt_tree_free(&tree);
  c->ratio[o][i] = c->eng[o][i] / c->yard[o][i];
  /* The yardstick must sort: each result is checked. */
  for (size_t j = 1; j < n; j++)
    if (c->k[j - 1] > c->k[j] ||
        (c->k[j - 1] == c->k[j] && c->v[j - 1] > c->v[j])) {
      c->wrong[o]++;
      break;
    }
}

/* The row of leaf order o after `rounds` rounds. */
static void cell_row(cell_t *c, int o, int rounds, row_t *row) {
  double *ratio = c->ratio[o], *eng = c->eng[o], *yard = c->yard[o];
  double lo = ratio[0], hi = ratio[0], tmp[MAX_ROUNDS];
  for (int i = 1; i < rounds; i++)
    lo = fmin(lo, ratio[i]), hi = fmax(hi, ratio[i]);
  row->n = c->rays.n;
  row->rounds = rounds;
  row->wrong = c->wrong[o];
  row->ratio_min = lo, row->ratio_max = hi;
  row->ratio_med = rt_median(ratio, (size_t)rounds);
  row->engine_ms = 1e3 * rt_median(eng, (size_t)rounds);
  row->yard_ms = 1e3 * rt_median(yard, (size_t)rounds);
  row->ns_per_ray = row->engine_ms * 1e6 / (double)row->n;
#define XX(name)                                                               \
  for (int i = 0; i < rounds; i++)                                             \
    tmp[i] = c->phases[o][i].name;                                             \
  row->phase_ms.name = 1e3 * rt_median(tmp, (size_t)rounds);
  RT_PHASE_MAP(XX)
#undef XX
}

/* The row of (dist, n, order), or NULL. */
static const row_t *find_row(const row_t *rows, int n_rows, const char *dist,
                             size_t n, const char *order) {
  for (int i = 0; i < n_rows; i++)
    if (rows[i].n == n && !strcmp(rows[i].dist, dist) &&
        !strcmp(rows[i].order, order))
      return &rows[i];
  return NULL;
}

/* A table cell: the value, in bold where it meets its target (at most
 * `most`, as printed: two decimals); "-" where a row is missing. Counts
 * the cells and those met. */
static void target_cell(FILE *md, double v, int have, double most, int *met,
                        int *cells) {
  if (!have) {
    fprintf(md, " - |");
    return;
  }
  (*cells)++;
  if (round(v * 100) <= round(most * 100)) {
    (*met)++;
    fprintf(md, " **%.2f** |", v);
  } else {
    fprintf(md, " %.2f |", v);
  }
}

/* The engine's speed targets from the rows: engine / yardstick at most 0.60
 * under key and 0.35 under index at every size; ns a ray at 64K within 1.5x of
 * 1M and at 4M within 1.2x of it. Also said on stdout. */
static void write_targets(FILE *md, const row_t *rows, int n_rows) {
  static const char *const orders[] = {"key", "index"};
  static const double most[] = {0.60, 0.35};
  const size_t sizes[] = {65536, 1048576, 4194304};
  int met[4] = {0}, cells[4] = {0}; /* key, index, 64K, 4M */
  fprintf(md, "\nThe speed targets, from the rows above: engine / "
              "yardstick at most 0.60 under `key` and 0.35 under `index`; ns "
              "a ray at 64K within 1.5x of 1M, at 4M within 1.2x. Cells that "
              "meet their target are in bold.\n\n| batch | leaf_order | 64K "
              "| 1M | 4M | 64K ns / 1M ns | 4M ns / 1M ns |\n| --- | --- | "
              "---: | ---: | ---: | ---: | ---: |\n");
  for (int i = 0; i < n_rows; i++) {
    if (i > 0 && !strcmp(rows[i].dist, rows[i - 1].dist))
      continue; /* rows come grouped by distribution */
    for (int o = 0; o < 2; o++) {
      const row_t *r[3];
      for (int s = 0; s < 3; s++)
        r[s] = find_row(rows, n_rows, rows[i].dist, sizes[s], orders[o]);
      fprintf(md, "| %s | %s |", rows[i].dist, orders[o]);
      /* A row with a wrong tree meets nothing, however fast. */
      for (int s = 0; s < 3; s++)
        target_cell(md, r[s] ? r[s]->ratio_med : 0, r[s] != NULL,
                    r[s] && r[s]->wrong ? -1 : most[o], &met[o], &cells[o]);
      double mid = r[1] ? r[1]->ns_per_ray : 0;
      target_cell(md, r[0] && mid > 0 ? r[0]->ns_per_ray / mid : 0,
                  r[0] && mid > 0, 1.5, &met[2], &cells[2]);
      target_cell(md, r[2] && mid > 0 ? r[2]->ns_per_ray / mid : 0,
                  r[2] && mid > 0, 1.2, &met[3], &cells[3]);
      fprintf(md, "\n");
    }
  }
  char line[256];
  snprintf(line, sizeof(line),
           "Met: key %d of %d, index %d of %d, 64K %d of %d, 4M %d of %d.",
           met[0], cells[0], met[1], cells[1], met[2], cells[2], met[3],
           cells[3]);
  fprintf(md, "\n%s\n", line);
  printf("bench_ratio: targets: %s\n", line);
}

static void write_tables(const char *dir, const row_t *rows, int n_rows,
                         const char *device, const char *note) {
  char path[4096];
  snprintf(path, sizeof(path), "%s/ratio.md", dir);
  FILE *md = fopen(path, "w");
  snprintf(path, sizeof(path), "%s/ratio.json", dir);
  FILE *js = fopen(path, "w");
  if (md == NULL || js == NULL) {
    fprintf(stderr, "bench_ratio: cannot write into %s\n", dir);
    exit(1);
  }
  fprintf(md,
          "# Engine against the yardstick\n\n"
          "`build/bench_ratio --out docs/bench` (part of `make bench`). "
          "Device: %s. Each round runs a plain 2-thread LSD radix sort of "
          "the batch's own 58-bit keys with 32-bit values (8 passes of 8 "
          "bits; its arrays on huge pages, as the engine's buffers are), "
          "then the engine's build of the batch (leaf_size 64, "
          "depth 11, tight bounds; rt_tree_t.timings.total); ratio = "
          "engine / yardstick, median over the rounds and its spread. "
          "Within a round every size and leaf order of a distribution "
          "takes its turn, so that its rows compare. "
          "Only ratios from one run mean anything on this machine.%s\n\n"
          "| batch | rays | leaf_order | rounds | engine / yardstick | "
          "spread | engine ms | yardstick ms | ns a ray | wrong |\n"
          "| --- | ---: | --- | ---: | ---: | --- | ---: | ---: | ---: | "
          "---: |\n",
          device, note);
  fprintf(js, "{\"device\": \"%s\", \"rows\": [\n", device);
  for (int i = 0; i < n_rows; i++) {
    const row_t *r = &rows[i];
    fprintf(md,
            "| %s | %zu | %s | %d | %.2f | %.2f .. %.2f | %.2f | %.2f | "
            "%.1f | %d |\n",
            r->dist, r->n, r->order, r->rounds, r->ratio_med, r->ratio_min,
            r->ratio_max, r->engine_ms, r->yard_ms, r->ns_per_ray, r->wrong);
    fprintf(js,
            "  {\"dist\": \"%s\", \"rays\": %zu, \"leaf_order\": \"%s\", "
            "\"rounds\": %d, \"ratio\": %.4f, \"ratio_min\": %.4f, "
            "\"ratio_max\": %.4f, \"engine_ms\": %.3f, \"yardstick_ms\": "
            "%.3f, \"ns_per_ray\": %.2f, \"wrong\": %d, \"phases_ms\": {",
            r->dist, r->n, r->order, r->rounds, r->ratio_med, r->ratio_min,
            r->ratio_max, r->engine_ms, r->yard_ms, r->ns_per_ray, r->wrong);
    const char *sep = "";
#define XX(name)                                                               \
  fprintf(js, "%s\"" #name "\": %.3f", sep, r->phase_ms.name), sep = ", ";
    RT_PHASE_MAP(XX)
#undef XX
    fprintf(js, "}}%s\n", i + 1 < n_rows ? "," : "");
  }
  fprintf(js, "]}\n");
  write_targets(md, rows, n_rows);
  /* Which phase holds each row: the medians of rt_tree_t.timings. */
  fprintf(md, "\nEach phase's median over the same rounds, ms "
              "(rt_tree_t.timings; the sorts inside the tree stage count as "
              "sort):\n\n| batch | rays | leaf_order |");
#define XX(name) fprintf(md, " " #name " |");
  RT_PHASE_MAP(XX)
#undef XX
  fprintf(md, "\n| --- | ---: | --- |");
#define XX(name) fprintf(md, " ---: |");
  RT_PHASE_MAP(XX)
#undef XX
  fprintf(md, "\n");
  for (int i = 0; i < n_rows; i++) {
    const row_t *r = &rows[i];
    fprintf(md, "| %s | %zu | %s |", r->dist, r->n, r->order);
#define XX(name) fprintf(md, " %.2f |", r->phase_ms.name);
    RT_PHASE_MAP(XX)
#undef XX
    fprintf(md, "\n");
  }
  fclose(md), fclose(js);
}

static void usage(FILE *f) {
  fprintf(f,
          "usage: bench_ratio [--out DIR] [--sizes N,N,...] [--rounds R]\n"
          "                   [--dists NAME,...] [--obj FILE]\n"
          "  --sizes   batch sizes (default 65536,1048576,4194304)\n"
          "  --rounds  rounds per row, 7 .. %d (default 7)\n"
          "  --dists   uniform,camera,pixels,area,clustered,bunny-ao (default: "
          "all)\n"
          "  --obj     the mesh of bunny-ao (default "
          "../shared/data/bunny.obj)\n",
          MAX_ROUNDS);
}

/* The command line's settings. */
typedef struct {
  const char *out, *obj;
  size_t sizes[MAX_SIZES];
  int n_sizes, rounds, want[D_COUNT];
} config_t;

/* --sizes' list into cfg: 0, or -1 after the message for a bad size. */
static int parse_size_list(const char *v, config_t *cfg) {
  cfg->n_sizes = 0;
  char *copy = strdup(v);
  for (char *s = strtok(copy, ","); s && cfg->n_sizes < MAX_SIZES;
       s = strtok(NULL, ","))
    if ((cfg->sizes[cfg->n_sizes++] = strtoull(s, NULL, 10)) == 0) {
      fprintf(stderr, "bench_ratio: bad size '%s'\n", s);
      return -1;
    }
  free(copy);
  return 0;
}

/* --dists' list into want: 0, or -1 after the message for an unknown
 * name. */
static int parse_dist_list(const char *v, int want[D_COUNT]) {
  memset(want, 0, sizeof(int) * D_COUNT);
  char *copy = strdup(v);
  for (char *s = strtok(copy, ","); s; s = strtok(NULL, ",")) {
    int d = 0;
    while (d < D_COUNT && strcmp(dist_names[d], s))
      d++;
    if (d == D_COUNT) {
      fprintf(stderr, "bench_ratio: unknown distribution '%s'\n", s);
      return -1;
    }
    want[d] = 1;
  }
  free(copy);
  return 0;
}

/* One flag a and its value v into cfg: 0, or -1 after the message when
 * either is wrong. */
static int parse_flag(const char *a, const char *v, config_t *cfg) {
  if (!strcmp(a, "--out"))
    cfg->out = v;
  else if (!strcmp(a, "--obj"))
    cfg->obj = v;
  else if (!strcmp(a, "--rounds")) {
    cfg->rounds = atoi(v);
    if (cfg->rounds < 7 || cfg->rounds > MAX_ROUNDS) {
      fprintf(stderr, "bench_ratio: --rounds takes 7 .. %d\n", MAX_ROUNDS);
      return -1;
    }
  } else if (!strcmp(a, "--sizes"))
    return parse_size_list(v, cfg);
  else if (!strcmp(a, "--dists"))
    return parse_dist_list(v, cfg->want);
  else {
    fprintf(stderr, "bench_ratio: unknown option %s\n", a);
    usage(stderr);
    return -1;
  }
  return 0;
}

/* The command line into *cfg: -1 to go on, else the exit code. */
static int parse_args(int argc, char **argv, config_t *cfg) {
  *cfg = (config_t){.obj = "../shared/data/bunny.obj",
                    .sizes = {65536, 1048576, 4194304},
                    .n_sizes = 3,
                    .rounds = 7,
                    .want = {1, 1, 1, 1, 1, 1}};
  for (int i = 1; i < argc; i++) {
    const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
    if (!strcmp(a, "--help") || !strcmp(a, "-h")) {
      usage(stdout);
      return 0;
    }
    if (v == NULL) {
      fprintf(stderr, "bench_ratio: %s needs a value\n", a);
      return 2;
    }
    i++;
    if (parse_flag(a, v, cfg) < 0)
      return 2;
  }
  return -1;
}

/* The bunny's mesh, when bunny-ao is wanted; where it cannot be read,
 * bunny-ao is dropped and note says so. */
static void load_bunny(config_t *cfg, mesh_t *bunny, char *note,
                       size_t note_len) {
  if (cfg->want[D_BUNNY] && load_obj(bunny, cfg->obj) < 0) {
    snprintf(note, note_len,
             " AO rays on the bunny skipped: %s is "
             "absent or unreadable.",
             cfg->obj);
    fprintf(stderr, "bench_ratio: %s cannot be read: bunny-ao skipped\n",
            cfg->obj);
    cfg->want[D_BUNNY] = 0;
  }
}

static const char *const leaf_orders[] = {"key", "index"}; /* RT_LEAF_ORDER_* */
#define N_ORDERS 2

/* The rows of distribution d, appended to rows at *n_rows and printed;
 * their wrong trees and sorts added to *wrong. Every size and order of
 * the distribution takes its turn in each round, so that they all see the
 * machine as it is then: the comparisons between sizes (ns a ray) mean as
 * much as each ratio does. 0, or -1 when a batch could not be made. */
static int run_dist(rt_engine_t *e, const config_t *cfg, dist_t d,
                    const mesh_t *bunny, row_t *rows, int *n_rows, int *wrong) {
  static cell_t cells[MAX_SIZES];
  for (int s = 0; s < cfg->n_sizes; s++) {
    memset(&cells[s], 0, sizeof(cells[s]));
    if (make_batch(&cells[s].rays, d, cfg->sizes[s], bunny) < 0 ||
        cell_setup(e, &cells[s]) < 0) {
      fprintf(stderr,
              "bench_ratio: no %s batch of %zu rays (out of "
              "memory, or invalid rays)\n",
              dist_names[d], cfg->sizes[s]);
      return -1;
    }
  }
  for (int i = 0; i < cfg->rounds; i++)
    for (int s = 0; s < cfg->n_sizes; s++)
      for (int o = 0; o < N_ORDERS; o++)
        cell_round(e, &cells[s], o, i);
  for (int s = 0; s < cfg->n_sizes; s++) {
    for (int o = 0; o < N_ORDERS; o++) {
      row_t *row = &rows[(*n_rows)++];
      row->dist = dist_names[d], row->order = leaf_orders[o];
      cell_row(&cells[s], o, cfg->rounds, row);
      *wrong += row->wrong;
      printf("%-10s %9zu %-6s %7.2f %7.2f..%5.2f %7.2fms %7.2fms %8.1f%s\n",
             row->dist, row->n, row->order, row->ratio_med, row->ratio_min,
             row->ratio_max, row->engine_ms, row->yard_ms, row->ns_per_ray,
             row->wrong ? "  WRONG" : "");
    }
    cell_free(&cells[s]);
  }
  fflush(stdout);
  return 0;
}

int main(int argc, char **argv) {
  rt_malloc_keep(); /* as raytreed runs the engine */
  config_t cfg;
  int rc = parse_args(argc, argv, &cfg);
  if (rc >= 0)
    return rc;
  mesh_t bunny = {0};
  char note[512] = "";
  load_bunny(&cfg, &bunny, note, sizeof(note));
  rt_engine_t *e = rt_test_engine_open();
  if (e == NULL)
    return 1;
  row_t rows[D_COUNT * MAX_SIZES * N_ORDERS];
  int n_rows = 0, wrong = 0;
  printf("%-10s %9s %-6s %7s %15s %9s %9s %8s\n", "batch", "rays", "order",
         "ratio", "spread", "engine", "yard", "ns/ray");
  for (int d = 0; d < D_COUNT; d++)
    if (cfg.want[d] &&
        run_dist(e, &cfg, (dist_t)d, &bunny, rows, &n_rows, &wrong) < 0)
      return 1;
  if (cfg.out) {
    mkdir(cfg.out, 0777);
    write_tables(cfg.out, rows, n_rows, rt_engine_device_name(e), note);
  }
  rt_engine_close(e);
  free(bunny.v), free(bunny.f);
  if (wrong)
    fprintf(stderr, "bench_ratio: %d trees or sorts were wrong\n", wrong);
  return wrong ? 1 : 0;
}
