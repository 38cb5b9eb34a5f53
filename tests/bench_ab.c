/* bench_ab: two versions of the kernels against each other in one process,
 * for kernel work on a noisy machine. Engine A loads its kernels from one
 * folder (or the built-in ones), engine B from another; their builds of the
 * same batch alternate, A B A B ..., so the machine's swings fall on both
 * alike, and each phase's B/A ratio is taken within a pair. Prints every
 * phase's median ratio and its spread, and checks B's trees against A's
 * (byte for byte: kernel work must not change a tree). */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "client/rays/rays.h"
#include "proto/util.h"
#include "server/engine/engine.h"

#define RT_PHASES 8

static const char *const phase_names[RT_PHASES] = {
    "classify", "bounds",      "keys",   "sort",
    "tree",     "node_bounds", "output", "total"};

static double phase(const rt_timings_t *t, int p) {
  const double v[RT_PHASES] = {t->classify, t->bounds, t->keys,
                               t->sort,     t->tree,   t->node_bounds,
                               t->output,   t->total};
  return v[p];
}

static void usage(void) {
  fprintf(stderr,
          "usage: bench_ab [--a DIR] --b DIR [--rays N] [--distribution NAME] "
          "[--leaf-order key|index] [--leaf-size N] [--rounds N]\n"
          "  --a DIR, --b DIR   folders of .cl files (kernels/ layout); "
          "--a defaults to the built-in kernels\n");
}

/* The engine of one side, its host path off: every batch runs the
 * kernels under comparison, however small. */
static rt_engine_t *open_engine(const char *dir) {
  rt_error_t err = {0};
  rt_engine_config_t cfg = {NULL, dir, 0};
  rt_engine_t *e = rt_engine_open(&cfg, &err);
  if (e == NULL)
    fprintf(stderr, "bench_ab: kernels %s: %s: %s\n", dir ? dir : "built in",
            rt_code_name(err.code), err.msg);
  else
    rt_engine_set_host_max(e, 0);
  return e;
}

typedef struct {
  const char *dir_a, *dir_b;
  size_t n;
  int dist, rounds;
  rt_options_t opt;
} args_t;

/* 0 with *a filled, else the exit status. */
static int parse_args(int argc, char **argv, args_t *a) {
  *a = (args_t){.n = 1u << 20, .dist = RT_DIST_UNIFORM, .rounds = 21};
  rt_options_default(&a->opt);
  for (int i = 1; i < argc; i++) {
    const char *k = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
    if (!strcmp(k, "--a") && v)
      a->dir_a = v, i++;
    else if (!strcmp(k, "--b") && v)
      a->dir_b = v, i++;
    else if (!strcmp(k, "--rays") && v)
      a->n = strtoull(v, NULL, 10), i++;
    else if (!strcmp(k, "--distribution") && v) {
      if ((a->dist = rt_dist_parse(v)) < 0) {
        fprintf(stderr, "bench_ab: unknown distribution '%s'\n", v);
        return 2;
      }
      i++;
    } else if (!strcmp(k, "--leaf-order") && v &&
               (!strcmp(v, "key") || !strcmp(v, "index"))) {
      a->opt.leaf_order =
          strcmp(v, "key") ? RT_LEAF_ORDER_INDEX : RT_LEAF_ORDER_KEY;
      i++;
    } else if (!strcmp(k, "--leaf-size") && v)
      a->opt.leaf_size = (uint32_t)strtoul(v, NULL, 10), i++;
    else if (!strcmp(k, "--rounds") && v)
      a->rounds = atoi(v), i++;
    else {
      usage();
      return strcmp(k, "--help") ? 2 : 0;
    }
  }
  if (a->dir_b == NULL || a->rounds < 1 || a->n == 0) {
    usage();
    return 2;
  }
  return 0;
}

int main(int argc, char **argv) {
  rt_malloc_keep();
  args_t args;
  int st = parse_args(argc, argv, &args);
  if (st != 0 || args.dir_b == NULL)
    return st;
  const char *dir_a = args.dir_a, *dir_b = args.dir_b;
  const size_t n = args.n;
  const int dist = args.dist, rounds = args.rounds;
  const rt_options_t opt = args.opt;
  rt_engine_t *ea = open_engine(dir_a), *eb = open_engine(dir_b);
  rt_rays_t rays;
  if (ea == NULL || eb == NULL || rt_rays_alloc(&rays, n) < 0)
    return 1;
  rt_rays_generate(&rays, (rt_dist_t)dist, 1);
  rt_batch_t batch = rt_rays_batch(&rays);
  rt_error_t err = {0};
  double *ratio = malloc(sizeof(double) * RT_PHASES * (size_t)rounds);
  double *ms_a = malloc(sizeof(double) * (size_t)rounds);
  double *ms_b = malloc(sizeof(double) * (size_t)rounds);
  if (ratio == NULL || ms_a == NULL || ms_b == NULL ||
      rt_engine_warm(ea, n, &err) != RT_EOK ||
      rt_engine_warm(eb, n, &err) != RT_EOK) {
    fprintf(stderr, "bench_ab: warm-up: %s\n", err.msg);
    return 1;
  }
  int differ = 0;
  /* Round 0 only warms; B goes first in odd rounds, so neither always
   * follows the other. */
  for (int r = -1; r < rounds; r++) {
    rt_tree_t ta, tb;
    rt_engine_t *first = r & 1 ? eb : ea, *second = r & 1 ? ea : eb;
    rt_tree_t *tf = r & 1 ? &tb : &ta, *ts = r & 1 ? &ta : &tb;
    if (rt_engine_build(first, &batch, &opt, tf, &err) != RT_EOK ||
        rt_engine_build(second, &batch, &opt, ts, &err) != RT_EOK) {
      fprintf(stderr, "bench_ab: build: %s\n", err.msg);
      return 1;
    }
    char msg[256];
    if (rt_tree_diff(&ta, &tb, msg, sizeof(msg)) && differ++ == 0)
      fprintf(stderr, "bench_ab: B's tree differs from A's: %s\n", msg);
    if (r >= 0) {
      for (int p = 0; p < RT_PHASES; p++) {
        double a = phase(&ta.timings, p), b = phase(&tb.timings, p);
        ratio[p * rounds + r] = a > 0 ? b / a : 1.0;
      }
      ms_a[r] = 1e3 * ta.timings.total;
      ms_b[r] = 1e3 * tb.timings.total;
    }
    rt_tree_free(&ta);
    rt_tree_free(&tb);
  }
  printf("%zu %s rays, leaf_order %s, %d rounds; A %s, B %s\n", n,
         rt_dist_name((rt_dist_t)dist),
         opt.leaf_order == RT_LEAF_ORDER_INDEX ? "index" : "key", rounds,
         dir_a ? dir_a : "(built in)", dir_b);
  printf("total ms: A %.2f, B %.2f (medians)\n", rt_median(ms_a, rounds),
         rt_median(ms_b, rounds));
  printf("%-12s %8s %8s %8s\n", "phase", "B/A", "min", "max");
  for (int p = 0; p < RT_PHASES; p++) {
    double *v = ratio + p * rounds, lo = v[0], hi = v[0];
    for (int r = 1; r < rounds; r++)
      lo = v[r] < lo ? v[r] : lo, hi = v[r] > hi ? v[r] : hi;
    printf("%-12s %8.3f %8.3f %8.3f\n", phase_names[p], rt_median(v, rounds),
           lo, hi);
  }
  if (differ)
    printf("trees differ in %d of %d rounds\n", differ, rounds + 1);
  free(ratio), free(ms_a), free(ms_b);
  rt_rays_free(&rays);
  rt_engine_close(ea);
  rt_engine_close(eb);
  return differ ? 1 : 0;
}
