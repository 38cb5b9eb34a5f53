/* raytree-classify: builds the tree of one generated batch on the device,
 * checks it against the reference builder, and prints a summary. The main
 * job of `make run` until the daemon and its clients land. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "client/rays/rays.h"
#include "client/tools/flags.h"
#include "proto/util.h"
#include "server/engine/engine.h"

#define RT_EVICT_BYTES (64u << 20)

typedef struct {
  size_t n;
  int dist, no_check, repeat, cold;
  const char *device;
  const char *dump; /* --dump-rays: write the batch there and exit */
  rt_options_t opt;
} classify_cfg_t;

/* The batch as raw float32: n x 3 origins, then n x 3 directions (what
 * the Python package's generator is checked against). 0 or 1. */
static int dump_rays(const char *path, const rt_rays_t *r) {
  FILE *f = fopen(path, "wb");
  int ok = f != NULL && fwrite(r->origins, 12, r->n, f) == r->n &&
           fwrite(r->directions, 12, r->n, f) == r->n;
  if (f != NULL && fclose(f) != 0)
    ok = 0;
  if (!ok)
    fprintf(stderr, "raytree-classify: cannot write the rays to %s\n", path);
  return ok ? 0 : 1;
}

/* The flags into cfg: RT_FLAGS_RUN, or the exit status. */
static int parse_flags(classify_cfg_t *cfg, int argc, char **argv) {
  static const char *dists[RT_DIST_COUNT + 1];
  static const char *const orders[] = {"key", "index", NULL};
  for (int d = 0; d < RT_DIST_COUNT; d++)
    dists[d] = rt_dist_name((rt_dist_t)d);
  const rt_flag_t flags[] = {
      RT_FLAG_UINT("--rays", cfg->n, 0, RT_ENGINE_MAX_RAYS, "N",
                   "rays in the batch"),
      RT_FLAG_CHOICE("--distribution", cfg->dist, dists, "NAME",
                     "the rays (client/rays/rays.h)"),
      RT_FLAG_UINT("--leaf-size", cfg->opt.leaf_size, 1, RT_MAX_LEAF_SIZE, "N",
                   "split leaves with more rays"),
      RT_FLAG_UINT("--max-depth", cfg->opt.max_depth, 0, RT_MAX_DEPTH, "D",
                   "the deepest level"),
      RT_FLAG_CHOICE("--leaf-order", cfg->opt.leaf_order, orders, "key|index",
                     "rays inside a leaf by key or by index"),
      RT_FLAG_STRING("--device", cfg->device, "SPEC",
                     "cpu, gpu or PLATFORM:DEVICE (default: the first GPU, "
                     "else the first device)"),
      RT_FLAG_UINT("--repeat", cfg->repeat, 1, 10000, "N",
                   "timed builds; the median's timings are reported"),
      RT_FLAG_SWITCH("--cold", cfg->cold,
                     "write 64 MiB between builds, pushing the batch out of "
                     "the caches as a renderer's tracing does"),
      RT_FLAG_SWITCH("--no-check", cfg->no_check,
                     "skip the check against the reference builder"),
      RT_FLAG_STRING("--dump-rays", cfg->dump, "FILE",
                     "write the batch (float32 origins, then directions) to "
                     "FILE and exit"),
  };
  const rt_flags_spec_t spec = {
      "raytree-classify",
      "Builds one generated batch on the device, checks the tree against the "
      "reference\nbuilder and prints the tree and the phases' times.",
      "Exits 1 when the tree differs from the reference's.",
      NULL,
      NULL,
      flags,
      sizeof(flags) / sizeof(*flags)};
  return rt_flags_parse(&spec, argc, argv);
}

static int fail(const char *what, const rt_error_t *err) {
  fprintf(stderr, "raytree-classify: %s%s%s: %s\n", what, *what ? ": " : "",
          rt_code_name(err->code), err->msg);
  return 1;
}

/* Builds --repeat times into t (the first build, untimed, compiles
 * kernels for new work-group sizes), t's timings the median run's. */
static int timed_builds(rt_engine_t *e, const classify_cfg_t *cfg,
                        const rt_batch_t *batch, rt_tree_t *t) {
  rt_error_t err;
  if (rt_engine_build(e, batch, &cfg->opt, t, &err) == RT_EOK)
    rt_tree_free(t);
  rt_timings_t *runs = calloc((size_t)cfg->repeat, sizeof(*runs));
  /* --cold: 64 MiB written between builds push the batch's buffers out
   * of the caches, as a renderer's tracing does between its batches. */
  char *evict = cfg->cold ? malloc(RT_EVICT_BYTES) : NULL;
  for (int r = 0; r < cfg->repeat; r++) {
    if (evict)
      memset(evict, r, RT_EVICT_BYTES);
    if (r > 0)
      rt_tree_free(t);
    if (rt_engine_build(e, batch, &cfg->opt, t, &err) != RT_EOK)
      return fail("", &err);
    runs[r] = t->timings;
  }
  for (int a = 1; a < cfg->repeat; a++) /* insertion sort by total */
    for (int b = a; b > 0 && runs[b].total < runs[b - 1].total; b--) {
      rt_timings_t x = runs[b];
      runs[b] = runs[b - 1];
      runs[b - 1] = x;
    }
  t->timings = runs[cfg->repeat / 2];
  free(runs);
  free(evict);
  return 0;
}

static void print_tree(rt_engine_t *e, const classify_cfg_t *cfg,
                       const rt_tree_t *t) {
  printf("device      %s\n", rt_engine_device_name(e));
  printf("rays        %u (%s), %u valid\n", t->n_rays, rt_dist_name(cfg->dist),
         t->n_valid);
  printf("tree        %u nodes, %u leaves, depth %u (leaf_size %u, "
         "max_depth %u)\n",
         t->n_nodes, t->n_leaves, t->depth, cfg->opt.leaf_size,
         cfg->opt.max_depth);
  printf("timings ms%s", cfg->repeat > 1 ? " (median run)" : "");
#define XX(name) printf(" " #name " %.2f", t->timings.name * 1e3);
  RT_PHASE_MAP(XX)
#undef XX
  printf("\n");
}

/* 0 when t is the reference builder's tree of batch, else 1. */
static int check_reference(const classify_cfg_t *cfg, const rt_batch_t *batch,
                           const rt_tree_t *t) {
  rt_tree_t ref;
  rt_error_t err;
  char msg[256];
  int rc = 0;
  if (rt_reference_build(batch, &cfg->opt, &ref, &err) != RT_EOK)
    return fail("reference", &err);
  if (rt_tree_diff(t, &ref, msg, sizeof(msg))) {
    printf("check       MISMATCH against the reference: %s\n", msg);
    rc = 1;
  } else
    printf("check       identical to the reference builder (%.1f ms, "
           "%.1fx slower)\n",
           ref.timings.total * 1e3, ref.timings.total / t->timings.total);
  rt_tree_free(&ref);
  return rc;
}

int main(int argc, char **argv) {
  rt_malloc_keep();
  classify_cfg_t cfg = {.n = 1u << 20, .dist = RT_DIST_UNIFORM, .repeat = 1};
  rt_options_default(&cfg.opt);
  int rc = parse_flags(&cfg, argc, argv);
  if (rc != RT_FLAGS_RUN)
    return rc;
  rt_rays_t rays;
  if (rt_rays_alloc(&rays, cfg.n) < 0) {
    fprintf(stderr, "raytree-classify: out of memory for %zu rays\n", cfg.n);
    return 1;
  }
  rt_rays_generate(&rays, (rt_dist_t)cfg.dist, 1);
  if (cfg.dump != NULL) {
    rc = dump_rays(cfg.dump, &rays);
    rt_rays_free(&rays);
    return rc;
  }
  rt_error_t err = {0};
  rt_engine_config_t ecfg = {cfg.device, NULL, 1};
  rt_engine_t *e = rt_engine_open(&ecfg, &err);
  if (e == NULL)
    return fail("", &err);
  rt_batch_t batch = rt_rays_batch(&rays);
  rt_tree_t t;
  if (timed_builds(e, &cfg, &batch, &t))
    return 1;
  print_tree(e, &cfg, &t);
  rc = cfg.no_check ? 0 : check_reference(&cfg, &batch, &t);
  rt_tree_free(&t);
  rt_rays_free(&rays);
  rt_engine_close(e);
  return rc;
}
