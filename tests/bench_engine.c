/* bench_engine: the engine benchmark of `make bench`.
 *
 * Two tables, written to DIR/engine.md, DIR/engine.json and DIR/error.json
 * (the error rows alone, for tests/bench_plot.py), and printed to stdout:
 *
 * 1. Speed: for each batch size and distribution, the median over `reps` warm
 *    device builds (after one warm-up build) of the total and per-phase times
 *    of rt_tree_t.timings, the time per ray, the median time of the plain C
 *    reference builder and the speedup. Every timed device tree is compared
 *    with the reference tree byte for byte (rt_tree_diff); where the
 *    reference is skipped (n > --ref-max) the device trees are compared with
 *    the warm-up tree instead (run-to-run determinism, SPEC section 8). Any
 *    mismatch makes the program exit 1 at the end.
 *
 * 2. Speed against coherence error (SPEC section 9): uniform, hemisphere,
 *    camera and clustered rays, max_depth x leaf_size x uv_bounds; median
 *    build time, leaves, and
 *    per leaf with >= 2 rays:
 *    - the cone angle of its normalized directions: the half-angle of the
 *      cone around their (normalized) mean direction m that holds them all,
 *      max_i acos(clamp(dot(d_i, m), -1, 1)). This is an upper bound of the
 *      half-angle of the smallest enclosing cone (which need not be centred
 *      on the mean), and cheap to compute exactly;
 *    - its origin extent relative to its root's: max over the axes x, y, z of
 *      (leaf max - leaf min) / (root max - root min), skipping axes where the
 *      root's extent is 0 (0 when every axis is skipped).
 *    Mean (unweighted, over those leaves) and maximum of both.
 *
 * usage: bench_engine --out DIR [--sizes N,N,...] [--dists NAME,...]
 *                     [--reps N] [--ref-max N] [--quick] [--device SPEC]
 *                     [--error-dists NAME,...] [--error-depths D,D,...]
 *                     [--leaf-order key|index]
 * The error table defaults to max_depth 1, 2, 3, 5, 11. For uniform and
 * hemisphere rays u, v already span [-1, 1] (so tight and full agree) and a
 * batch of 1M rays is split finer than leaf_size 16 by level 3 (6 x 32^3
 * cells), so their error stops moving there; camera and clustered batches
 * show the trade-off over more depths.
 */
#include <errno.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>

#include "client/rays/rays.h"
#include "proto/util.h"
#include "server/engine/engine.h"

#define MAX_SIZES 16
#define MAX_REPS 101
#define REF_FULL_REPS 3    /* reference reps below 4M rays */
#define REF_BIG_N 4194304u /* from here on, one reference rep */
#define ERR_REPS 5
#define ERR_QUICK_REPS 2

static const double PI = 3.14159265358979323846;

/* The phases of rt_timings_t, in order, total last. */
enum {
#define XX(name) PH_##name,
  RT_PHASE_MAP(XX)
#undef XX
      PH_COUNT
};
static const char *const phase_names[PH_COUNT] = {
#define XX(name) #name,
    RT_PHASE_MAP(XX)
#undef XX
};

static void timings_to_array(const rt_timings_t *t, double *a) {
#define XX(name) a[PH_##name] = t->name;
  RT_PHASE_MAP(XX)
#undef XX
}

typedef struct {
  size_t n;
  int dist;
  uint32_t n_nodes, n_leaves, depth;
  int reps;
  double phase_ms[PH_COUNT]; /* medians, total last */
  double wall_ms;            /* median host wall time around rt_engine_build */
  double ns_per_ray;
  int ref_reps; /* 0: the reference was skipped */
  double ref_ms;
  double speedup;
  const char *check; /* "reference", "determinism" */
  int mismatches;    /* device trees that differ */
} speed_row_t;

typedef struct {
  size_t n;
  int dist;
  uint32_t max_depth, leaf_size;
  rt_uv_bounds_t uv;
  int reps;
  double ms;
  uint32_t n_leaves, n_nodes, depth;
  uint32_t n_measured; /* leaves with >= 2 rays */
  double cone_mean_deg, cone_max_deg;
  double extent_mean, extent_max;
} error_row_t;

static void die(const char *fmt, ...) __attribute__((format(printf, 1, 2)));
static void die(const char *fmt, ...) {
  va_list ap;
  va_start(ap, fmt);
  fprintf(stderr, "bench_engine: ");
  vfprintf(stderr, fmt, ap);
  fprintf(stderr, "\n");
  va_end(ap);
  exit(1);
}

/* The leaf_order of every build (--leaf-order). */
static rt_leaf_order_t leaf_order = RT_LEAF_ORDER_KEY;

static void usage(void) {
  fprintf(stderr,
          "usage: bench_engine --out DIR [--sizes N,N,...] [--dists "
          "NAME,...] [--reps N] [--ref-max N] [--quick] [--device SPEC]\n"
          "                    [--error-dists NAME,...] [--error-depths "
          "D,D,...] [--leaf-order key|index]\n"
          "  distributions: uniform camera hemisphere directional "
          "clustered\n");
}

static int parse_sizes(const char *s, size_t *sizes) {
  int k = 0;
  while (*s) {
    char *end;
    errno = 0;
    unsigned long long v = strtoull(s, &end, 10);
    if (end == s || errno || v == 0 || v > RT_ENGINE_MAX_RAYS ||
        (*end && *end != ',') || k == MAX_SIZES)
      return -1;
    sizes[k++] = (size_t)v;
    s = *end ? end + 1 : end;
  }
  return k;
}

static int parse_dists(const char *s, int *dists) {
  int k = 0;
  char buf[64];
  while (*s) {
    size_t len = strcspn(s, ",");
    if (len == 0 || len >= sizeof(buf) || k == RT_DIST_COUNT)
      return -1;
    memcpy(buf, s, len);
    buf[len] = '\0';
    int d = rt_dist_parse(buf);
    if (d < 0)
      return -1;
    dists[k++] = d;
    s += len;
    if (*s == ',')
      s++;
  }
  return k;
}

/* A build on the device that must succeed. */
static void device_build(rt_engine_t *e, const rt_batch_t *b,
                         const rt_options_t *opt, rt_tree_t *t,
                         double *wall_s) {
  rt_error_t err = {0};
  double t0 = rt_now_s();
  rt_code_t rc = rt_engine_build(e, b, opt, t, &err);
  if (wall_s)
    *wall_s = rt_now_s() - t0;
  if (rc != RT_EOK)
    die("device build of %zu rays failed: %s: %s", b->n, rt_code_name(rc),
        err.msg);
}

/* "3.14" with enough digits for times from microseconds to seconds. */
static void fmt_ms(char *buf, size_t len, double ms) {
  if (isnan(ms))
    snprintf(buf, len, "-");
  else if (ms < 1)
    snprintf(buf, len, "%.3f", ms);
  else if (ms < 100)
    snprintf(buf, len, "%.2f", ms);
  else
    snprintf(buf, len, "%.1f", ms);
}

/* ------------------------------------------------------------------------ */
/* The speed table. */

/* The reference builds of a speed row (n <= ref_max): their median time
 * in row, the first one's tree in *ref. 1 when *ref holds a tree, else 0. */
static int reference_runs(const rt_batch_t *batch, const rt_options_t *opt,
                          size_t ref_max, speed_row_t *row, rt_tree_t *ref) {
  rt_error_t err = {0};
  int have_ref = 0;
  memset(ref, 0, sizeof(*ref));
  row->ref_ms = NAN;
  row->speedup = NAN;
  if (row->n > ref_max)
    return 0;
  row->ref_reps = row->n >= REF_BIG_N ? 1 : REF_FULL_REPS;
  double ref_s[REF_FULL_REPS];
  for (int r = 0; r < row->ref_reps; r++) {
    rt_tree_t t;
    rt_code_t rc = rt_reference_build(batch, opt, &t, &err);
    if (rc != RT_EOK)
      die("reference build of %zu %s rays failed: %s: %s", row->n,
          rt_dist_name(row->dist), rt_code_name(rc), err.msg);
    ref_s[r] = t.timings.total;
    if (!have_ref)
      *ref = t, have_ref = 1;
    else
      rt_tree_free(&t);
  }
  row->ref_ms = 1e3 * rt_median(ref_s, (size_t)(row->ref_reps));
  return have_ref;
}

/* The row's timed device builds, each compared with *expect (the
 * reference tree, have_ref, or the warm-up tree): their median phase and
 * wall times, time per ray and speedup in row. */
static void timed_runs(rt_engine_t *e, const rt_batch_t *batch,
                       const rt_options_t *opt, const rt_tree_t *expect,
                       int have_ref, speed_row_t *row) {
  char msg[512];
  int reps = row->reps;
  double ph[PH_COUNT][MAX_REPS], wall[MAX_REPS];
  for (int r = 0; r < reps; r++) {
    rt_tree_t t;
    double a[PH_COUNT];
    device_build(e, batch, opt, &t, &wall[r]);
    timings_to_array(&t.timings, a);
    for (int p = 0; p < PH_COUNT; p++)
      ph[p][r] = a[p];
    if (rt_tree_diff(&t, expect, msg, sizeof(msg))) {
      fprintf(stderr,
              "bench_engine: MISMATCH n=%zu %s (rep %d) against the %s: %s\n",
              row->n, rt_dist_name(row->dist), r,
              have_ref ? "reference" : "warm-up tree", msg);
      row->mismatches++;
    }
    rt_tree_free(&t);
  }
  for (int p = 0; p < PH_COUNT; p++)
    row->phase_ms[p] = 1e3 * rt_median(ph[p], (size_t)(reps));
  row->wall_ms = 1e3 * rt_median(wall, (size_t)(reps));
  row->ns_per_ray = 1e6 * row->phase_ms[PH_total] / (double)row->n;
  if (have_ref)
    row->speedup = row->ref_ms / row->phase_ms[PH_total];
}

static void speed_run(rt_engine_t *e, size_t n, int dist, int reps,
                      size_t ref_max, speed_row_t *row) {
  memset(row, 0, sizeof(*row));
  row->n = n;
  row->dist = dist;
  row->reps = reps;
  rt_rays_t rays;
  if (rt_rays_alloc(&rays, n) < 0)
    die("out of memory for %zu rays", n);
  rt_rays_generate(&rays, (rt_dist_t)dist, 1);
  rt_batch_t batch = rt_rays_batch(&rays);
  rt_options_t opt;
  rt_options_default(&opt);
  opt.leaf_order = leaf_order;
  char msg[512];

  /* The reference first: its tree is what every device tree must equal. */
  rt_tree_t ref;
  int have_ref = reference_runs(&batch, &opt, ref_max, row, &ref);

  /* The warm-up build compiles kernels for new work-group sizes. */
  rt_tree_t warm;
  device_build(e, &batch, &opt, &warm, NULL);
  row->check = have_ref ? "reference" : "determinism";
  const rt_tree_t *expect = have_ref ? &ref : &warm;
  if (have_ref && rt_tree_diff(&warm, &ref, msg, sizeof(msg))) {
    fprintf(stderr,
            "bench_engine: MISMATCH n=%zu %s (warm-up) against the "
            "reference: %s\n",
            n, rt_dist_name(dist), msg);
    row->mismatches++;
  }
  row->n_nodes = warm.n_nodes;
  row->n_leaves = warm.n_leaves;
  row->depth = warm.depth;
  timed_runs(e, &batch, &opt, expect, have_ref, row);

  rt_tree_free(&warm);
  if (have_ref)
    rt_tree_free(&ref);
  rt_rays_free(&rays);
}

/* ------------------------------------------------------------------------ */
/* The coherence error of a tree (SPEC section 9). */

static void coherence(const rt_tree_t *t, const rt_rays_t *rays,
                      error_row_t *row) {
  double cone_sum = 0, cone_max = 0, ext_sum = 0, ext_max = 0;
  uint32_t measured = 0;
  for (uint32_t li = 0; li < t->n_leaves; li++) {
    uint32_t node = t->leaves[li];
    uint32_t first = t->first[node], count = t->count[node];
    if (count < 2)
      continue;
    const uint32_t *idx = t->perm + first;
    /* The mean of the normalized directions. */
    double m[3] = {0, 0, 0};
    double omin[3] = {INFINITY, INFINITY, INFINITY};
    double omax[3] = {-INFINITY, -INFINITY, -INFINITY};
    for (uint32_t j = 0; j < count; j++) {
      const float *d = rays->directions + 3 * (size_t)idx[j];
      const float *o = rays->origins + 3 * (size_t)idx[j];
      double len =
          sqrt((double)d[0] * d[0] + (double)d[1] * d[1] + (double)d[2] * d[2]);
      for (int k = 0; k < 3; k++) {
        m[k] += d[k] / len;
        if (o[k] < omin[k])
          omin[k] = o[k];
        if (o[k] > omax[k])
          omax[k] = o[k];
      }
    }
    double mlen = sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2]);
    double cone = PI; /* directions that cancel out: no cone narrower */
    if (mlen > 0) {
      for (int k = 0; k < 3; k++)
        m[k] /= mlen;
      double min_dot = 1;
      for (uint32_t j = 0; j < count; j++) {
        const float *d = rays->directions + 3 * (size_t)idx[j];
        double len = sqrt((double)d[0] * d[0] + (double)d[1] * d[1] +
                          (double)d[2] * d[2]);
        double dot = (d[0] * m[0] + d[1] * m[1] + d[2] * m[2]) / len;
        if (dot < min_dot)
          min_dot = dot;
      }
      cone = acos(min_dot < -1 ? -1 : min_dot > 1 ? 1 : min_dot);
    }
    /* The leaf's root is the face in the top bits of its cell. */
    unsigned face = (unsigned)(t->cell[node] >> (5 * t->level[node]));
    double ext = 0;
    for (int k = 0; k < 3; k++) {
      double root = (double)t->root_bounds[face][1][k] -
                    (double)t->root_bounds[face][0][k];
      if (root > 0) {
        double rel = (omax[k] - omin[k]) / root;
        if (rel > ext)
          ext = rel;
      }
    }
    cone_sum += cone;
    if (cone > cone_max)
      cone_max = cone;
    ext_sum += ext;
    if (ext > ext_max)
      ext_max = ext;
    measured++;
  }
  row->n_measured = measured;
  double deg = 180.0 / PI;
  row->cone_mean_deg = measured ? deg * cone_sum / measured : 0;
  row->cone_max_deg = deg * cone_max;
  row->extent_mean = measured ? ext_sum / measured : 0;
  row->extent_max = ext_max;
}

static void error_run(rt_engine_t *e, const rt_rays_t *rays, int dist,
                      uint32_t max_depth, uint32_t leaf_size, rt_uv_bounds_t uv,
                      int reps, error_row_t *row) {
  memset(row, 0, sizeof(*row));
  row->n = rays->n;
  row->dist = dist;
  row->max_depth = max_depth;
  row->leaf_size = leaf_size;
  row->uv = uv;
  row->reps = reps;
  rt_batch_t batch = rt_rays_batch(rays);
  rt_options_t opt;
  rt_options_default(&opt);
  opt.leaf_order = leaf_order;
  opt.max_depth = max_depth;
  opt.leaf_size = leaf_size;
  opt.uv_bounds = uv;
  rt_tree_t warm;
  device_build(e, &batch, &opt, &warm, NULL);
  double ms[MAX_REPS];
  for (int r = 0; r < reps; r++) {
    rt_tree_t t;
    device_build(e, &batch, &opt, &t, NULL);
    ms[r] = 1e3 * t.timings.total;
    rt_tree_free(&t);
  }
  row->ms = rt_median(ms, (size_t)(reps));
  row->n_leaves = warm.n_leaves;
  row->n_nodes = warm.n_nodes;
  row->depth = warm.depth;
  coherence(&warm, rays, row);
  rt_tree_free(&warm);
}

/* ------------------------------------------------------------------------ */
/* Output. */

static void json_string(FILE *f, const char *s) {
  fputc('"', f);
  for (; *s; s++) {
    unsigned char c = (unsigned char)*s;
    if (c == '"' || c == '\\')
      fprintf(f, "\\%c", c);
    else if (c < 0x20)
      fprintf(f, "\\u%04x", c);
    else
      fputc(c, f);
  }
  fputc('"', f);
}

static void json_number(FILE *f, double x) {
  if (isfinite(x))
    fprintf(f, "%.6g", x);
  else
    fprintf(f, "null");
}

static void json_speed_row(FILE *f, const speed_row_t *r) {
  fprintf(f, "{\"n\": %zu, \"dist\": \"%s\", \"reps\": %d", r->n,
          rt_dist_name(r->dist), r->reps);
  for (int p = 0; p < PH_COUNT; p++) {
    fprintf(f, ", \"%s_ms\": ", phase_names[p]);
    json_number(f, r->phase_ms[p]);
  }
  fprintf(f, ", \"wall_ms\": ");
  json_number(f, r->wall_ms);
  fprintf(f, ", \"ns_per_ray\": ");
  json_number(f, r->ns_per_ray);
  fprintf(f, ", \"ref_reps\": %d, \"ref_ms\": ", r->ref_reps);
  json_number(f, r->ref_ms);
  fprintf(f, ", \"speedup\": ");
  json_number(f, r->speedup);
  fprintf(f,
          ", \"nodes\": %u, \"leaves\": %u, \"depth\": %u, \"check\": \"%s\", "
          "\"mismatches\": %d}",
          r->n_nodes, r->n_leaves, r->depth, r->check, r->mismatches);
}

static void json_error_row(FILE *f, const error_row_t *r, const char *dev) {
  fprintf(f, "{\"device\": ");
  json_string(f, dev);
  fprintf(f,
          ", \"n\": %zu, \"dist\": \"%s\", \"max_depth\": %u, \"leaf_size\": "
          "%u, \"uv_bounds\": \"%s\", \"reps\": %d, \"ms\": ",
          r->n, rt_dist_name(r->dist), r->max_depth, r->leaf_size,
          r->uv == RT_UV_TIGHT ? "tight" : "full", r->reps);
  json_number(f, r->ms);
  fprintf(f,
          ", \"leaves\": %u, \"nodes\": %u, \"depth\": %u, "
          "\"leaves_measured\": %u, \"cone_mean_deg\": ",
          r->n_leaves, r->n_nodes, r->depth, r->n_measured);
  json_number(f, r->cone_mean_deg);
  fprintf(f, ", \"cone_max_deg\": ");
  json_number(f, r->cone_max_deg);
  fprintf(f, ", \"extent_mean\": ");
  json_number(f, r->extent_mean);
  fprintf(f, ", \"extent_max\": ");
  json_number(f, r->extent_max);
  fprintf(f, "}");
}

static void md_speed_table(FILE *f, const speed_row_t *rows, int k) {
  fprintf(f, "| n | dist | total ms |");
  for (int p = 0; p < PH_total; p++)
    fprintf(f, " %s |", phase_names[p]);
  fprintf(f, " ns/ray | reference ms | speedup | nodes | leaves | check |\n");
  fprintf(f, "| ---: | --- | ---: |");
  for (int p = 0; p < PH_total; p++)
    fprintf(f, " ---: |");
  fprintf(f, " ---: | ---: | ---: | ---: | ---: | --- |\n");
  for (int i = 0; i < k; i++) {
    const speed_row_t *r = &rows[i];
    char b[32];
    fmt_ms(b, sizeof(b), r->phase_ms[PH_total]);
    fprintf(f, "| %zu | %s | %s |", r->n, rt_dist_name(r->dist), b);
    for (int p = 0; p < PH_total; p++) {
      fmt_ms(b, sizeof(b), r->phase_ms[p]);
      fprintf(f, " %s |", b);
    }
    fprintf(f, " %.1f |", r->ns_per_ray);
    if (r->ref_reps) {
      fmt_ms(b, sizeof(b), r->ref_ms);
      fprintf(f, " %s (%d) | %.2fx |", b, r->ref_reps, r->speedup);
    } else
      fprintf(f, " skipped | - |");
    fprintf(f, " %u | %u | %s %s |\n", r->n_nodes, r->n_leaves,
            r->mismatches ? "MISMATCH" : "ok", r->check);
  }
}

static void md_error_table(FILE *f, const error_row_t *rows, int k) {
  fprintf(f, "| n | dist | max_depth | leaf_size | uv_bounds | ms | leaves | "
             "cone mean deg | cone max deg | origin extent mean | origin "
             "extent max |\n");
  fprintf(f, "| ---: | --- | ---: | ---: | --- | ---: | ---: | ---: | ---: | "
             "---: | ---: |\n");
  for (int i = 0; i < k; i++) {
    const error_row_t *r = &rows[i];
    char b[32];
    fmt_ms(b, sizeof(b), r->ms);
    fprintf(f,
            "| %zu | %s | %u | %u | %s | %s | %u | %.2f | %.2f | %.4f | %.4f "
            "|\n",
            r->n, rt_dist_name(r->dist), r->max_depth, r->leaf_size,
            r->uv == RT_UV_TIGHT ? "tight" : "full", b, r->n_leaves,
            r->cone_mean_deg, r->cone_max_deg, r->extent_mean, r->extent_max);
  }
}

static const char *const error_note =
    "Coherence error over the leaves with >= 2 rays (unweighted mean and "
    "max). Cone: the half-angle of the cone about the leaf's mean normalized "
    "direction m holding all its directions, max acos(d_i . m); an upper "
    "bound of the smallest enclosing cone's half-angle. Origin extent: max "
    "over x, y, z of the leaf's origin extent over its root's (axes where "
    "the root's extent is 0 skipped).";

static void write_md(FILE *f, const char *header, const speed_row_t *sp, int ns,
                     const error_row_t *er, int ne, double ratio,
                     double min_speedup) {
  fprintf(f, "# Engine benchmark\n\n%s\n\n## Speed\n\n", header);
  fprintf(f, "Default options (leaf_size 64, max_depth 11, tight, reject, "
             "nodes + leaves); seed 1. Times in ms: rt_tree_t.timings, medians "
             "per phase. Reference: median of the runs in brackets. check: "
             "every timed device tree compared byte for byte with the "
             "reference tree (or, where the reference is skipped, with the "
             "warm-up tree).\n\n");
  md_speed_table(f, sp, ns);
  fprintf(f, "\nuniform ns/ray at 4M over ns/ray at 1M: ");
  if (isfinite(ratio))
    fprintf(f, "%.3f\n", ratio);
  else
    fprintf(f, "- (needs both sizes)\n");
  fprintf(f, "minimum speedup against the reference: ");
  if (isfinite(min_speedup))
    fprintf(f, "%.2fx\n", min_speedup);
  else
    fprintf(f, "-\n");
  fprintf(f, "\n## Speed against coherence error\n\n%s\n\n", error_note);
  md_error_table(f, er, ne);
}

static FILE *open_out(const char *dir, const char *name) {
  char path[4096];
  snprintf(path, sizeof(path), "%s/%s", dir, name);
  FILE *f = fopen(path, "w");
  if (f == NULL)
    die("cannot write %s: %s", path, strerror(errno));
  return f;
}

static void close_out(FILE *f, const char *name) {
  if (ferror(f) | fclose(f))
    die("error writing %s", name);
}

/* ------------------------------------------------------------------------ */

/* The command line's settings, defaults filled in. */
typedef struct {
  const char *out, *device;
  size_t sizes[MAX_SIZES];
  int n_sizes, dists[RT_DIST_COUNT], n_dists, reps, quick;
  size_t ref_max;
  int err_dists[RT_DIST_COUNT], n_err_dists;
  size_t depth_list[MAX_SIZES];
  int n_depths;
  int err_reps;
  size_t err_n;
} config_t;

/* One flag of the command line that takes a list into cfg, with its value
 * v. 1 when it was one (v taken), 0 when not. */
static int parse_list_flag(config_t *cfg, const char *a, const char *v) {
  if (!strcmp(a, "--sizes") && v) {
    if ((cfg->n_sizes = parse_sizes(v, cfg->sizes)) <= 0)
      die("bad --sizes '%s': give up to %d sizes 1..%u, comma-separated", v,
          MAX_SIZES, RT_ENGINE_MAX_RAYS);
  } else if (!strcmp(a, "--dists") && v) {
    if ((cfg->n_dists = parse_dists(v, cfg->dists)) <= 0)
      die("bad --dists '%s': give names of uniform, camera, hemisphere, "
          "directional, clustered, pixels, comma-separated",
          v);
  } else if (!strcmp(a, "--error-dists") && v) {
    if ((cfg->n_err_dists = parse_dists(v, cfg->err_dists)) <= 0)
      die("bad --error-dists '%s': give names of uniform, camera, "
          "hemisphere, directional, clustered, pixels, comma-separated",
          v);
  } else if (!strcmp(a, "--error-depths") && v) {
    cfg->n_depths = parse_sizes(v, cfg->depth_list);
    for (int j = 0; j < cfg->n_depths; j++)
      if (cfg->depth_list[j] > RT_MAX_DEPTH)
        cfg->n_depths = -1;
    if (cfg->n_depths <= 0)
      die("bad --error-depths '%s': give up to %d depths 1..%d, "
          "comma-separated",
          v, MAX_SIZES, RT_MAX_DEPTH);
  } else
    return 0;
  return 1;
}

/* One flag of the command line into cfg, with the argument after it, v
 * (NULL at the end): 2 when it took v, 1 when it took none, 0 when it is
 * not a flag of this program or lacks its value. */
static int parse_flag(config_t *cfg, const char *a, const char *v) {
  if (!strcmp(a, "--out") && v)
    cfg->out = v;
  else if (parse_list_flag(cfg, a, v))
    return 2;
  else if (!strcmp(a, "--reps") && v) {
    cfg->reps = atoi(v);
    if (cfg->reps < 1 || cfg->reps > MAX_REPS)
      die("--reps must be 1..%d, got '%s'", MAX_REPS, v);
  } else if (!strcmp(a, "--ref-max") && v) {
    char *end;
    cfg->ref_max = strtoull(v, &end, 10);
    if (*end || end == v)
      die("--ref-max must be a number of rays, got '%s'", v);
  } else if (!strcmp(a, "--device") && v)
    cfg->device = v;
  else if (!strcmp(a, "--quick")) {
    cfg->quick = 1;
    return 1;
  } else if (!strcmp(a, "--leaf-order") && v) {
    if (strcmp(v, "key") && strcmp(v, "index"))
      die("--leaf-order must be key or index, got '%s'", v);
    leaf_order = strcmp(v, "key") ? RT_LEAF_ORDER_INDEX : RT_LEAF_ORDER_KEY;
  } else
    return 0;
  return 2;
}

/* The command line into *cfg, defaults filled in: 0, or 2 after the usage
 * when it is wrong. */
static int parse_args(int argc, char **argv, config_t *cfg) {
  /* Uniform rays fill every cell by level 3 at 1M rays, so their error
   * hardly moves with depth; the camera and clustered batches show the
   * trade-off. */
  *cfg = (config_t){.n_sizes = -1,
                    .n_dists = -1,
                    .reps = -1,
                    .ref_max = 4194304,
                    .err_dists = {RT_DIST_UNIFORM, RT_DIST_HEMISPHERE,
                                  RT_DIST_CAMERA, RT_DIST_CLUSTERED},
                    .n_err_dists = 4,
                    .depth_list = {1, 2, 3, 5, 11},
                    .n_depths = 5};
  for (int i = 1; i < argc; i++) {
    const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
    int took = parse_flag(cfg, a, v);
    if (took == 0) {
      usage();
      return 2;
    }
    i += took - 1;
  }
  if (cfg->out == NULL) {
    usage();
    return 2;
  }
  return 0;
}

/* The defaults of the settings the command line left out. */
static void fill_defaults(config_t *cfg) {
  if (cfg->n_sizes < 0) {
    static const size_t def[] = {65536, 262144, 1048576, 4194304};
    cfg->n_sizes = cfg->quick ? 2 : 4;
    memcpy(cfg->sizes, def, sizeof(size_t) * (size_t)cfg->n_sizes);
  }
  if (cfg->n_dists < 0)
    for (cfg->n_dists = 0; cfg->n_dists < RT_DIST_COUNT; cfg->n_dists++)
      cfg->dists[cfg->n_dists] = cfg->n_dists;
  if (cfg->reps < 0)
    cfg->reps = cfg->quick ? 3 : 7;
  cfg->err_reps = cfg->quick ? ERR_QUICK_REPS : ERR_REPS;
  cfg->err_n = cfg->quick ? 262144 : 1048576;
}

/* What one run measured, and what the report says of it. */
typedef struct {
  const char *dev;
  char cmdline[2048], date[64], header[4096];
  speed_row_t *sp;
  int n_speed;
  error_row_t *er;
  int n_err;
  int total_mismatches;
  double ratio, min_speedup;
} results_t;

/* The command line and date for the header. */
static void command_and_date(int argc, char **argv, results_t *res) {
  res->cmdline[0] = '\0';
  for (int i = 0; i < argc; i++) {
    size_t len = strlen(res->cmdline);
    snprintf(res->cmdline + len, sizeof(res->cmdline) - len, "%s%s",
             i ? " " : "", argv[i]);
  }
  time_t now = time(NULL);
  strftime(res->date, sizeof(res->date), "%Y-%m-%d %H:%M:%S %Z",
           localtime(&now));
}

/* A speed row's line on stderr, t0 when it started. */
static void log_speed_row(const speed_row_t *r, double t0) {
  fprintf(stderr, "bench_engine: speed %zu %s: device %.2f ms", r->n,
          rt_dist_name(r->dist), r->phase_ms[PH_total]);
  if (r->ref_reps)
    fprintf(stderr, ", reference %.1f ms, speedup %.2fx", r->ref_ms,
            r->speedup);
  fprintf(stderr, "%s (%.1f s)\n", r->mismatches ? ", MISMATCH" : "",
          rt_now_s() - t0);
}

/* 1. Speed: a row for each size and distribution, and the ratios. */
static void speed_table(rt_engine_t *e, const config_t *cfg, results_t *res) {
  res->n_speed = cfg->n_sizes * cfg->n_dists;
  speed_row_t *sp = calloc((size_t)res->n_speed, sizeof(*sp));
  if (sp == NULL)
    die("out of memory");
  res->sp = sp;
  res->total_mismatches = 0;
  double uni_1m = NAN, uni_4m = NAN, min_speedup = NAN;
  for (int s = 0, k = 0; s < cfg->n_sizes; s++)
    for (int d = 0; d < cfg->n_dists; d++, k++) {
      double t0 = rt_now_s();
      speed_run(e, cfg->sizes[s], cfg->dists[d], cfg->reps, cfg->ref_max,
                &sp[k]);
      res->total_mismatches += sp[k].mismatches;
      if (sp[k].dist == RT_DIST_UNIFORM && sp[k].n == 1048576)
        uni_1m = sp[k].ns_per_ray;
      if (sp[k].dist == RT_DIST_UNIFORM && sp[k].n == 4194304)
        uni_4m = sp[k].ns_per_ray;
      if (sp[k].ref_reps && (isnan(min_speedup) || sp[k].speedup < min_speedup))
        min_speedup = sp[k].speedup;
      log_speed_row(&sp[k], t0);
    }
  res->ratio = uni_4m / uni_1m;
  res->min_speedup = min_speedup;
}

/* 2. Speed against error: a row for each error distribution, depth, leaf
 * size and uv_bounds. */
static void error_table(rt_engine_t *e, const config_t *cfg, results_t *res) {
  static const uint32_t leafs[] = {16, 64, 256};
  static const rt_uv_bounds_t uvs[] = {RT_UV_TIGHT, RT_UV_FULL};
  res->n_err = cfg->n_err_dists * cfg->n_depths * 3 * 2;
  error_row_t *er = calloc((size_t)res->n_err, sizeof(*er));
  if (er == NULL)
    die("out of memory");
  res->er = er;
  int k = 0;
  for (int d = 0; d < cfg->n_err_dists; d++) {
    rt_rays_t rays;
    if (rt_rays_alloc(&rays, cfg->err_n) < 0)
      die("out of memory for %zu rays", cfg->err_n);
    rt_rays_generate(&rays, (rt_dist_t)cfg->err_dists[d], 1);
    double t0 = rt_now_s();
    for (int a = 0; a < cfg->n_depths; a++)
      for (int b = 0; b < 3; b++)
        for (int c = 0; c < 2; c++, k++)
          error_run(e, &rays, cfg->err_dists[d], (uint32_t)cfg->depth_list[a],
                    leafs[b], uvs[c], cfg->err_reps, &er[k]);
    fprintf(stderr, "bench_engine: error table %s done (%.1f s)\n",
            rt_dist_name(cfg->err_dists[d]), rt_now_s() - t0);
    rt_rays_free(&rays);
  }
}

/* The tables on stdout. */
static void print_tables(const results_t *res) {
  printf("%s\n\n", res->header);
  printf("Speed (default options):\n\n");
  md_speed_table(stdout, res->sp, res->n_speed);
  printf("\nuniform ns/ray 4M / 1M: ");
  if (isfinite(res->ratio))
    printf("%.3f\n", res->ratio);
  else
    printf("- (needs both sizes)\n");
  printf("min speedup vs reference: ");
  if (isfinite(res->min_speedup))
    printf("%.2fx\n", res->min_speedup);
  else
    printf("-\n");
  printf("\nSpeed against coherence error:\n%s\n\n", error_note);
  md_error_table(stdout, res->er, res->n_err);
}

/* The error rows as the lines of a JSON array's body. */
static void json_error_rows(FILE *f, const results_t *res) {
  for (int i = 0; i < res->n_err; i++) {
    fprintf(f, "  ");
    json_error_row(f, &res->er[i], res->dev);
    fprintf(f, i + 1 < res->n_err ? ",\n" : "\n");
  }
}

/* DIR/engine.json: the header's facts, both tables and the ratios. */
static void write_engine_json(FILE *f, const config_t *cfg,
                              const results_t *res) {
  fprintf(f, "{\"device\": ");
  json_string(f, res->dev);
  fprintf(f, ", \"date\": ");
  json_string(f, res->date);
  fprintf(f, ", \"command\": ");
  json_string(f, res->cmdline);
  fprintf(f, ", \"reps\": %d, \"error_reps\": %d, \"mismatches\": %d,\n",
          cfg->reps, cfg->err_reps, res->total_mismatches);
  fprintf(f, " \"speed\": [\n");
  for (int i = 0; i < res->n_speed; i++) {
    fprintf(f, "  ");
    json_speed_row(f, &res->sp[i]);
    fprintf(f, i + 1 < res->n_speed ? ",\n" : "\n");
  }
  fprintf(f, " ],\n \"error\": [\n");
  json_error_rows(f, res);
  fprintf(f, " ],\n \"ratios\": {\"uniform_4M_per_ray_over_1M\": ");
  json_number(f, res->ratio);
  fprintf(f, ", \"min_speedup_vs_reference\": ");
  json_number(f, res->min_speedup);
  fprintf(f, "}}\n");
}

/* DIR/engine.md, DIR/engine.json and DIR/error.json. */
static void write_files(const config_t *cfg, const results_t *res) {
  const char *out = cfg->out;
  FILE *f = open_out(out, "engine.md");
  write_md(f, res->header, res->sp, res->n_speed, res->er, res->n_err,
           res->ratio, res->min_speedup);
  close_out(f, "engine.md");

  f = open_out(out, "engine.json");
  write_engine_json(f, cfg, res);
  close_out(f, "engine.json");

  /* error.json: the error rows alone, for tests/bench_plot.py; each row
   * names the device, for the plot's title. */
  f = open_out(out, "error.json");
  fprintf(f, "[\n");
  json_error_rows(f, res);
  fprintf(f, "]\n");
  close_out(f, "error.json");

  printf("\nwrote %s/engine.md, %s/engine.json, %s/error.json\n", out, out,
         out);
}

int main(int argc, char **argv) {
  rt_malloc_keep(); /* as raytreed runs the engine */
  static config_t cfg;
  if (parse_args(argc, argv, &cfg))
    return 2;
  if (mkdir(cfg.out, 0777) < 0 && errno != EEXIST)
    die("cannot create %s: %s", cfg.out, strerror(errno));
  fill_defaults(&cfg);
  static results_t res;
  command_and_date(argc, argv, &res);

  rt_error_t err = {0};
  rt_engine_config_t ecfg = {cfg.device, NULL, 0};
  rt_engine_t *e = rt_engine_open(&ecfg, &err);
  if (e == NULL)
    die("cannot open the engine: %s: %s", rt_code_name(err.code), err.msg);
  res.dev = rt_engine_device_name(e);
  printf("device: %s\n", res.dev);
  fflush(stdout);
  snprintf(res.header, sizeof(res.header),
           "Device: %s. Date: %s. Command: `%s`. Figures are medians of %d "
           "warm runs (speed table; %d in the error table), each after one "
           "warm-up build, measured in one run of the program.",
           res.dev, res.date, res.cmdline, cfg.reps, cfg.err_reps);

  speed_table(e, &cfg, &res);
  error_table(e, &cfg, &res);
  print_tables(&res);
  write_files(&cfg, &res);
  if (res.total_mismatches)
    printf("FAILED: %d device trees differ from the reference (or from the "
           "warm-up build)\n",
           res.total_mismatches);
  free(res.sp);
  free(res.er);
  rt_engine_close(e);
  return res.total_mismatches ? 1 : 0;
}
