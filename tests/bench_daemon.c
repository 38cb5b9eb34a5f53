/* bench_daemon: round-trip latency over the Unix socket against the
 * engine's own build time, for 64K, 1M and 4M rays (and 64 and 512),
 * inline and through a shared-memory region in turn, raytree-load in both
 * modes, and the first answers of fresh daemons against their later ones
 * (make bench). Starts
 * the real daemon (tests/support/daemon.c) and measures with the C client;
 * every answer's first one is checked against the reference builder. Writes
 * DIR/daemon.md and DIR/daemon.json. */
#include <math.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>

#include "client/rays/rays.h"
#include "proto/util.h"
#include "raytree/client.h"
#include "raytree/version.h"
#include "server/engine/engine.h"
#include "tests/support/daemon.h"

static void usage(FILE *f) {
  fprintf(f, "usage: bench_daemon [--out DIR]\n"
             "  Starts raytreed beside this program and times round trips of "
             "64K, 1M and 4M rays,\n"
             "  inline and through shared memory, and raytree-load in both "
             "modes.\n"
             "  --out DIR   also write DIR/daemon.md and DIR/daemon.json "
             "(default: stdout only)\n"
             "  --help, --version\n");
}

/* One size's medians: [0] inline, [1] shared memory. */
typedef struct {
  double rtt[2], eng[2];
  double copy_ms; /* the daemon's one copy of an answer into a region,
                     timed here as the same memcpy */
} row_t;

/* Bytes of a tree's arrays. */
static uint64_t tree_bytes(const rt_tree_t *t) {
  uint64_t b = 0;
#define XX(field, type, dtype, n, per, want)                                   \
  if (t->field)                                                                \
    b += (uint64_t)sizeof(type) * (per)*t->n;
  RT_TREE_ARRAY_MAP(XX)
#undef XX
  return b;
}

/* n uniform rays from `seed` in *r, their batch and the default options:
 * what every measurement here sends. */
static void uniform_batch(size_t n, uint64_t seed, rt_rays_t *r, rt_batch_t *b,
                          rt_options_t *opt) {
  rt_rays_alloc(r, n);
  rt_rays_generate(r, RT_DIST_UNIFORM, seed);
  *b = rt_rays_batch(r);
  rt_options_default(opt);
}

/* Checks t against the reference build of b; counts a wrong answer. */
static void check(const rt_batch_t *b, const rt_options_t *opt,
                  const rt_tree_t *t, const char *how, int *wrong) {
  rt_tree_t ref;
  rt_error_t err;
  char msg[256];
  rt_reference_build(b, opt, &ref, &err);
  if (rt_tree_diff(t, &ref, msg, sizeof(msg))) {
    fprintf(stderr, "bench_daemon: WRONG %s answer at n=%zu: %s\n", how, b->n,
            msg);
    (*wrong)++;
  }
  rt_tree_free(&ref);
}

/* Round trips of n rays, inline and through a region in turn: inline
 * sends the rays and reads every array; shm sends the request (the rays
 * are in the region already, as a renderer writes them there) and reads
 * the answer's meta, its arrays a view of the region. */
static int measure_size(rt_client_t *c, size_t n, int reps, row_t *row,
                        int *wrong) {
  rt_rays_t r;
  rt_error_t err;
  rt_batch_t b;
  rt_options_t opt;
  uniform_batch(n, 1, &r, &b, &opt);
  uint64_t rays = (24 * (uint64_t)n + 63) / 64 * 64;
  rt_region_t *g =
      rt_client_region_new(c, rays + rt_shm_out_bytes(n, &opt), &err);
  if (g == NULL) {
    fprintf(stderr, "bench_daemon: %s\n", err.msg);
    return -1;
  }
  uint8_t *base = rt_region_data(g);
  memcpy(base, r.origins, 12 * n);
  memcpy(base + 12 * n, r.directions, 12 * n);
  rt_shm_batch_t sb = {n, 0, 12 * n, rays, rt_region_size(g) - rays};
  double v[2][2][64], copy[64];
  for (int i = -1; i < reps; i++) { /* i = -1: warm-up, checked */
    for (int mode = 0; mode < 2; mode++) {
      rt_tree_t t;
      double t0 = rt_now_s();
      rt_code_t rc = mode ? rt_client_build_shm(c, g, &sb, &opt, &t, &err)
                          : rt_client_build(c, &b, &opt, &t, &err);
      double dt = rt_now_s() - t0;
      if (rc != RT_EOK) {
        fprintf(stderr, "bench_daemon: %s\n", err.msg);
        return -1;
      }
      if (i < 0)
        check(&b, &opt, &t, mode ? "shm" : "inline", wrong);
      else {
        v[mode][0][i] = dt * 1e3;
        v[mode][1][i] = t.timings.total * 1e3;
      }
      if (mode == 0 && i >= 0) { /* the same bytes the daemon copies */
        /* All but perm, which the engine writes into the region itself. */
        uint64_t bytes = tree_bytes(&t) - 4 * (uint64_t)t.n_valid;
        uint8_t *src = malloc(bytes);
        memset(src, 1, bytes);
        double c0 = rt_now_s();
        memcpy(base + rays, src, bytes);
        copy[i] = (rt_now_s() - c0) * 1e3;
        free(src);
      }
      if (mode == 0)
        rt_tree_free(&t);
    }
  }
  for (int mode = 0; mode < 2; mode++) {
    row->rtt[mode] = rt_median(v[mode][0], (size_t)reps);
    row->eng[mode] = rt_median(v[mode][1], (size_t)reps);
  }
  row->copy_ms = rt_median(copy, (size_t)reps);
  rt_client_region_free(c, g, &err);
  rt_rays_free(&r);
  return 0;
}

/* Rounds of the load comparison. */
#define LOAD_ROUNDS 3

/* Runs raytree-load (8 connections x 4 in flight, 256K rays, 5 s) with
 * extra flags: its rays/s and p99 latency; 0 when it failed. */
static int run_load(const char *load_path, const char *sock, const char *extra,
                    double *rate, double *p99, double *busy, int *wrong) {
  char cmd[8600], line[4096] = "";
  snprintf(cmd, sizeof(cmd),
           "%s --socket %s --connections 8 --inflight 4 --rays 262144 "
           "--duration 5 %s --json 2>/dev/null",
           load_path, sock, extra);
  FILE *p = popen(cmd, "r");
  if (p == NULL || fgets(line, sizeof(line), p) == NULL) {
    fprintf(stderr, "bench_daemon: raytree-load gave no report\n");
    if (p)
      pclose(p);
    return -1;
  }
  if (pclose(p) != 0)
    (*wrong)++;
  const char *es = strstr(line, "\"engine_seconds\": ");
  const char *sec = strstr(line, "\"seconds\": ");
  const char *rs = strstr(line, "\"rays_per_s\": ");
  const char *q = strstr(line, "\"p99\": ");
  *rate = rs ? atof(rs + 14) : 0;
  *p99 = q ? atof(q + 7) : 0;
  /* How much of the run the device spent building: the builds' own times
   * over the run's wall time. */
  *busy = es && sec && atof(sec + 11) > 0 ? atof(es + 18) / atof(sec + 11) : 0;
  fprintf(stderr, "bench_daemon: load %s: %s", extra[0] ? extra : "inline",
          line);
  return 0;
}

/* The engine's single-batch rate at 256K rays: median of 11 builds. */
static double single_batch_rate(rt_client_t *c) {
  rt_rays_t r;
  rt_error_t err;
  rt_batch_t b;
  rt_options_t opt;
  uniform_batch(262144, 1000, &r, &b, &opt);
  double eng[11];
  for (int i = -1; i < 11; i++) {
    rt_tree_t t;
    if (rt_client_build(c, &b, &opt, &t, &err) != RT_EOK)
      return 0;
    if (i >= 0)
      eng[i] = t.timings.total;
    rt_tree_free(&t);
  }
  rt_rays_free(&r);
  return 262144 / rt_median(eng, 11);
}

/* Fresh daemons for the first-answer measurement, and answers each. */
#define FIRST_DAEMONS 5
#define FIRST_ANSWERS 10

/* The first answers of fresh daemons (as fast as the tenth):
 * FIRST_DAEMONS daemons started one after the other, each answering
 * FIRST_ANSWERS inline builds of 1M uniform rays. For each daemon the
 * first answer's engine time over the median of the later ones; the
 * median of those ratios, and its spread, in first[0..2], and the same of
 * the round trips in first[3..5]. 0, or -1 when a daemon failed. */
static int first_answers(double first[6], int *wrong) {
  rt_rays_t r;
  rt_error_t err;
  rt_batch_t b;
  rt_options_t opt;
  uniform_batch(1048576, 3, &r, &b, &opt);
  double ratio[2][FIRST_DAEMONS];
  /* The daemon's own default warm-up (tests/support/daemon.c turns it off). */
  const char *const warm[] = {"--warm-rays", "1048576", NULL};
  int failed = 0;
  for (int k = 0; k < FIRST_DAEMONS && !failed; k++) {
    rt_daemon_t d;
    if (rt_daemon_start(&d, warm) < 0) {
      failed = 1;
      break;
    }
    rt_client_t *c = rt_client_connect(d.socket, &err);
    double eng[FIRST_ANSWERS], rtt[FIRST_ANSWERS];
    failed = c == NULL;
    for (int i = 0; !failed && i < FIRST_ANSWERS; i++) {
      rt_tree_t t;
      double t0 = rt_now_s();
      if (rt_client_build(c, &b, &opt, &t, &err) != RT_EOK) {
        failed = 1;
        break;
      }
      rtt[i] = rt_now_s() - t0;
      eng[i] = t.timings.total;
      if (i == 0 && k == 0)
        check(&b, &opt, &t, "first", wrong);
      rt_tree_free(&t);
    }
    if (c != NULL)
      rt_client_close(c);
    rt_daemon_stop(&d, SIGTERM);
    if (failed) {
      fprintf(stderr, "bench_daemon: %s\n", err.msg);
      break;
    }
    ratio[0][k] = eng[0] / rt_median(eng + 1, FIRST_ANSWERS - 1);
    ratio[1][k] = rtt[0] / rt_median(rtt + 1, FIRST_ANSWERS - 1);
    fprintf(stderr,
            "bench_daemon: daemon %d: first answer engine %.2f ms (later "
            "median %.2f), first/later %.2f; round trip %.2fx\n",
            k + 1, 1e3 * eng[0], 1e3 * rt_median(eng + 1, FIRST_ANSWERS - 1),
            ratio[0][k], ratio[1][k]);
  }
  rt_rays_free(&r);
  if (failed)
    return -1;
  for (int m = 0; m < 2; m++) {
    double lo = ratio[m][0], hi = ratio[m][0];
    for (int k = 1; k < FIRST_DAEMONS; k++)
      lo = fmin(lo, ratio[m][k]), hi = fmax(hi, ratio[m][k]);
    first[3 * m] = rt_median(ratio[m], FIRST_DAEMONS);
    first[3 * m + 1] = lo, first[3 * m + 2] = hi;
  }
  return 0;
}

/* The report, in Markdown. */
static void write_md(FILE *f, const char *dev, const char *date,
                     const row_t *rows, const size_t *sizes,
                     const double *single, const double *load_rate,
                     const double *load_p99, const double *busy,
                     const double *share, const row_t *tiny,
                     const size_t *tiny_sizes, const double *first) {
  fprintf(f,
          "# Daemon round trip\n\nDevice: %s. Date: %s. Uniform rays, "
          "default options, one connection over the Unix socket, the C "
          "client; medians of 31 / 11 / 7 warm requests of each kind, "
          "inline and shared memory alternating, measured in one run. "
          "Inline: send the rays, receive and decode every array. Shm: the "
          "rays are in a registered region already; send the request, "
          "receive the answer's meta, the arrays a view of the region. "
          "Engine: the build alone (`timings.total` of the same answers). "
          "Answer copy: the daemon's one copy of the tree's arrays into the "
          "region (all but perm, which the engine downloads into the region "
          "itself), timed as the same memcpy in this process.\n\n",
          dev, date);
  fprintf(f, "| n | inline ms | inline / engine | shm ms | shm / engine | "
             "shm - engine ms | engine ms (shm) | answer copy ms |\n"
             "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n");
  for (int s = 0; s < 3; s++)
    fprintf(f, "| %zu | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f |\n",
            sizes[s], rows[s].rtt[0], rows[s].rtt[0] / rows[s].eng[0],
            rows[s].rtt[1], rows[s].rtt[1] / rows[s].eng[1],
            rows[s].rtt[1] - rows[s].eng[1], rows[s].eng[1], rows[s].copy_ms);
  fprintf(f,
          "\nTargets: a 1M shm round trip at most 1.10x the engine "
          "(measured %.2fx); a 64K shm round trip at most the engine + "
          "0.5 ms (measured + %.2f ms).\n",
          rows[1].rtt[1] / rows[1].eng[1], rows[0].rtt[1] - rows[0].eng[1]);
  const char *name[2] = {"inline", "`--shm`"};
  fprintf(f,
          "\n## Under load\n\n`raytree-load --connections 8 --inflight 4 "
          "--rays 262144 --duration 5`, against the engine's "
          "single-batch rate at 256K (median of 11 builds, same daemon, "
          "just before each run); %d rounds of inline then `--shm`, "
          "medians. Share: each run's rate over the single-batch rate "
          "measured just before it. Device busy: the answers' own build "
          "times over the run's wall time; engine rate under load: the "
          "rays over those build times.\n\n| mode | rays/s | p99 ms | "
          "single-batch rays/s | share | device busy | engine rate under "
          "load |\n| --- | ---: | ---: | ---: | ---: | ---: | ---: |\n",
          LOAD_ROUNDS);
  for (int m = 0; m < 2; m++)
    fprintf(f, "| %s | %.3g | %.1f | %.3g | %.0f%% | %.0f%% | %.3g |\n",
            name[m], load_rate[m], load_p99[m], single[m], 100 * share[m],
            100 * busy[m], busy[m] > 0 ? load_rate[m] / busy[m] : 0);
  fprintf(f, "\nTargets: inline at least 70%%, `--shm` at least 90%%.\n");
  fprintf(f, "\n## Tiny batches\n\nAs the first table, medians of 63 "
             "requests. On a CPU device batches of up to 512 rays are built "
             "on the host (docs/ALGORITHM.md, the host path): no launch.\n\n"
             "| n | inline ms | engine ms | shm ms | engine ms (shm) |\n"
             "| ---: | ---: | ---: | ---: | ---: |\n");
  for (int s = 0; s < 2; s++)
    fprintf(f, "| %zu | %.3f | %.3f | %.3f | %.3f |\n", tiny_sizes[s],
            tiny[s].rtt[0], tiny[s].eng[0], tiny[s].rtt[1], tiny[s].eng[1]);
  fprintf(f,
          "\n## The first answer\n\n%d fresh daemons one after the other "
          "(the default `--warm-rays 1048576`), each answering %d inline "
          "builds of 1M uniform rays: the first "
          "answer's engine time (`timings.total`) over the median of the "
          "later ones, for each daemon; the median and spread of those "
          "ratios. The same of the round trips.\n\n| | first / later, "
          "median | spread |\n| --- | ---: | --- |\n| engine | %.2f | "
          "%.2f .. %.2f |\n| round trip | %.2f | %.2f .. %.2f |\n\n"
          "Target: 1.00 (the first answer as fast as the tenth).\n",
          FIRST_DAEMONS, FIRST_ANSWERS, first[0], first[1], first[2], first[3],
          first[4], first[5]);
}

/* Everything one run measures, for the report. */
typedef struct {
  char dev[256], date[64];
  row_t rows[3], tiny[2];
  double single[2], load_rate[2], load_p99[2], busy[2], share[2];
  double first[6];
  int wrong;
} report_t;

/* The sizes of the first table, their repetitions, and the tiny ones. */
static const size_t ROW_SIZES[3] = {65536, 1048576, 4194304};
static const int ROW_REPS[3] = {31, 11, 7};
static const size_t TINY_SIZES[2] = {64, 512};

/* The command line: *out set by --out; -1 to go on, else the exit code. */
static int parse_args(int argc, char **argv, const char **out) {
  for (int i = 1; i < argc; i++) {
    if (!strcmp(argv[i], "--help") || !strcmp(argv[i], "-h")) {
      usage(stdout);
      return 0;
    } else if (!strcmp(argv[i], "--version")) {
      printf("bench_daemon %s\n", RT_VERSION);
      return 0;
    } else if (!strcmp(argv[i], "--out") && i + 1 < argc)
      *out = argv[++i];
    else {
      fprintf(stderr,
              "bench_daemon: unknown option or missing value '%s' "
              "(see --help)\n",
              argv[i]);
      return 2;
    }
  }
  return -1;
}

/* The first table's rows: 64K, 1M and 4M rays. 0, or -1 on a failure. */
static int measure_rows(rt_client_t *c, report_t *rep) {
  for (int s = 0; s < 3; s++) {
    row_t *row = &rep->rows[s];
    if (measure_size(c, ROW_SIZES[s], ROW_REPS[s], row, &rep->wrong) < 0)
      return -1;
    fprintf(stderr,
            "bench_daemon: n=%zu inline %.2f ms (engine %.2f), shm %.2f ms "
            "(engine %.2f), answer copy %.2f ms\n",
            ROW_SIZES[s], row->rtt[0], row->eng[0], row->rtt[1], row->eng[1],
            row->copy_ms);
  }
  return 0;
}

/* Under load (SPEC section 11's harness): 8 connections x 4 in flight,
 * 256K-ray batches, inline then through shared memory, against the
 * engine's single-batch rate at 256K measured just before each on the
 * same daemon. LOAD_ROUNDS rounds of (single-batch rate, inline load,
 * single-batch rate, --shm load): each share is a load run's rate over the
 * rate measured just before it, and the table gives the medians, so that
 * a burst on the shared machine moves one round, not the result. 0, or -1
 * on a failure. */
static int measure_load(rt_client_t *c, const char *load_path, const char *sock,
                        report_t *rep) {
  double v[5][2][LOAD_ROUNDS];
  const char *load_flags[2] = {"", "--shm"};
  for (int round = 0; round < LOAD_ROUNDS; round++)
    for (int mode = 0; mode < 2; mode++) {
      double *x = &v[0][mode][round];
      x[0] = single_batch_rate(c);
      if (x[0] == 0 ||
          run_load(load_path, sock, load_flags[mode], &v[1][mode][round],
                   &v[2][mode][round], &v[3][mode][round], &rep->wrong) < 0)
        return -1;
      v[4][mode][round] = v[1][mode][round] / x[0];
    }
  for (int mode = 0; mode < 2; mode++) {
    rep->single[mode] = rt_median(v[0][mode], LOAD_ROUNDS);
    rep->load_rate[mode] = rt_median(v[1][mode], LOAD_ROUNDS);
    rep->load_p99[mode] = rt_median(v[2][mode], LOAD_ROUNDS);
    rep->busy[mode] = rt_median(v[3][mode], LOAD_ROUNDS);
    rep->share[mode] = rt_median(v[4][mode], LOAD_ROUNDS);
  }
  return 0;
}

/* The tiny batches: 64 and 512 rays. 0, or -1 on a failure. */
static int measure_tiny(rt_client_t *c, report_t *rep) {
  for (int s = 0; s < 2; s++) {
    row_t *row = &rep->tiny[s];
    if (measure_size(c, TINY_SIZES[s], 63, row, &rep->wrong) < 0)
      return -1;
    fprintf(stderr,
            "bench_daemon: n=%zu inline %.3f ms (engine %.3f), shm "
            "%.3f ms (engine %.3f)\n",
            TINY_SIZES[s], row->rtt[0], row->eng[0], row->rtt[1], row->eng[1]);
  }
  return 0;
}

/* Every measurement of one run into *rep: starts the daemon, measures
 * over one connection, stops it, then the fresh daemons' first answers.
 * 0, or -1 on a failure. */
static int measure_all(const char *argv0, report_t *rep) {
  rt_daemon_locate(argv0);
  char load_path[4200];
  rt_sibling_path(argv0, "raytree-load", load_path, sizeof(load_path));
  rt_daemon_t d;
  if (rt_daemon_start(&d, NULL) < 0)
    return -1;
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d.socket, &err);
  if (c == NULL) {
    fprintf(stderr, "bench_daemon: %s\n", err.msg);
    return -1;
  }
  rt_client_device(c, rep->dev, sizeof(rep->dev), &err);
  if (measure_rows(c, rep) < 0 ||
      measure_load(c, load_path, d.socket, rep) < 0 || measure_tiny(c, rep) < 0)
    return -1;
  rt_client_close(c);
  rt_daemon_stop(&d, SIGTERM);
  return first_answers(rep->first, &rep->wrong);
}

/* The report to f, in Markdown. */
static void report_md(FILE *f, const report_t *rep) {
  write_md(f, rep->dev, rep->date, rep->rows, ROW_SIZES, rep->single,
           rep->load_rate, rep->load_p99, rep->busy, rep->share, rep->tiny,
           TINY_SIZES, rep->first);
}

/* The report to f, as one line of JSON. */
static void report_json(FILE *f, const report_t *rep) {
  const row_t *rows = rep->rows, *tiny = rep->tiny;
  const double *first = rep->first;
  fprintf(f, "{\"device\": \"%s\", \"date\": \"%s\", \"rows\": [", rep->dev,
          rep->date);
  for (int s = 0; s < 3; s++)
    fprintf(f,
            "%s{\"n\": %zu, \"round_trip_ms\": %.4f, \"engine_ms\": %.4f, "
            "\"shm_round_trip_ms\": %.4f, \"shm_engine_ms\": %.4f, "
            "\"answer_copy_ms\": %.4f}",
            s ? ", " : "", ROW_SIZES[s], rows[s].rtt[0], rows[s].eng[0],
            rows[s].rtt[1], rows[s].eng[1], rows[s].copy_ms);
  fprintf(f,
          "], \"load\": {\"rays_per_s\": %.1f, \"p99_ms\": %.3f, "
          "\"single_batch_rays_per_s\": %.1f, \"device_busy\": %.4f, "
          "\"share\": %.4f}, \"load_shm\": {\"rays_per_s\": %.1f, "
          "\"p99_ms\": %.3f, \"single_batch_rays_per_s\": %.1f, "
          "\"device_busy\": %.4f, \"share\": %.4f}, \"tiny\": [",
          rep->load_rate[0], rep->load_p99[0], rep->single[0], rep->busy[0],
          rep->share[0], rep->load_rate[1], rep->load_p99[1], rep->single[1],
          rep->busy[1], rep->share[1]);
  for (int s = 0; s < 2; s++)
    fprintf(f,
            "%s{\"n\": %zu, \"round_trip_ms\": %.4f, \"engine_ms\": "
            "%.4f, \"shm_round_trip_ms\": %.4f, \"shm_engine_ms\": %.4f}",
            s ? ", " : "", TINY_SIZES[s], tiny[s].rtt[0], tiny[s].eng[0],
            tiny[s].rtt[1], tiny[s].eng[1]);
  fprintf(f,
          "], \"first_answer\": {\"engine_ratio\": %.4f, "
          "\"engine_ratio_min\": %.4f, \"engine_ratio_max\": %.4f, "
          "\"round_trip_ratio\": %.4f, \"round_trip_ratio_min\": %.4f, "
          "\"round_trip_ratio_max\": %.4f}, \"wrong\": %d}\n",
          first[0], first[1], first[2], first[3], first[4], first[5],
          rep->wrong);
}

/* The report to stdout and, with out, to OUT/daemon.md and
 * OUT/daemon.json. 0, or -1 when a file could not be opened. */
static int write_report(const char *out, const report_t *rep) {
  report_md(stdout, rep);
  if (!out)
    return 0;
  char path[4096];
  snprintf(path, sizeof(path), "%s/daemon.md", out);
  FILE *f = fopen(path, "w");
  if (f == NULL)
    return -1;
  report_md(f, rep);
  fclose(f);
  snprintf(path, sizeof(path), "%s/daemon.json", out);
  if ((f = fopen(path, "w")) == NULL)
    return -1;
  report_json(f, rep);
  fclose(f);
  printf("wrote %s/daemon.md, %s/daemon.json\n", out, out);
  return 0;
}

int main(int argc, char **argv) {
  const char *out = NULL;
  int rc = parse_args(argc, argv, &out);
  if (rc >= 0)
    return rc;
  static report_t rep; /* zeroed */
  if (out)
    mkdir(out, 0777);
  if (measure_all(argv[0], &rep) < 0)
    return 1;
  time_t now = time(NULL);
  strftime(rep.date, sizeof(rep.date), "%Y-%m-%d %H:%M:%S %Z", localtime(&now));
  if (write_report(out, &rep) < 0)
    return 1;
  return rep.wrong ? 1 : 0;
}
