/* raytree-overlap: a renderer that traces batch k while raytreed
 * classifies batch k + 1, through shared memory (docs/PROTOCOL.md section
 * 12). Two registered regions take turns: the renderer writes batch k + 1's
 * rays straight into one, sends the request, and while the daemon builds
 * from it the renderer traces batch k from the other, whose tree is a view
 * into that region. Every call has a timeout; poll() on rt_client_fd tells
 * whether the next answer is already there when the tracing is done.
 *
 *   raytree-overlap [--socket PATH] [--timeout SECONDS] [--rays N]
 *                   [--batches K] [--work W]
 *
 * It prints the time the batches took one after the other (build, then
 * trace) against the time with the overlap. */
#include <math.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "client/tools/flags.h"
#include "raytree/client.h"

static double wall_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* Camera rays of batch k, written where the daemon will read them: n
 * origins, then n directions (float32 triples). */
static void make_batch(float *o, float *d, size_t n, unsigned k) {
  uint64_t s = 1234567 + k;
  for (size_t i = 0; i < n; i++) {
    s = s * 6364136223846793005ull + 1442695040888963407ull;
    float u = (float)(s >> 40) / 16777216.0f;
    s = s * 6364136223846793005ull + 1442695040888963407ull;
    float v = (float)(s >> 40) / 16777216.0f;
    o[3 * i] = 0.01f * (float)k, o[3 * i + 1] = 0, o[3 * i + 2] = -3;
    d[3 * i] = 2 * u - 1, d[3 * i + 1] = 2 * v - 1, d[3 * i + 2] = 1.5f;
  }
}

/* "Tracing": work per ray in leaf order, as a renderer's intersection
 * tests would be; returns a checksum so the work is not optimized out. */
static double trace(const rt_tree_t *t, const float *d, int work) {
  double sum = 0;
  for (uint32_t l = 0; l < t->n_leaves; l++) {
    uint32_t node = t->leaves[l];
    for (uint32_t j = 0; j < t->count[node]; j++) {
      const float *r = d + 3 * (size_t)t->perm[t->first[node] + j];
      double x = r[0], y = r[1];
      for (int w = 0; w < work; w++)
        x = x * 0.999 + y * 0.001, y = y * 0.999 - x * 0.001;
      sum += x + y;
    }
  }
  return sum;
}

typedef struct {
  rt_flags_conn_t conn; /* --socket, --timeout: shared memory needs Unix */
  size_t n;
  unsigned batches;
  int work;
} cfg_t;

/* The flags into cfg: RT_FLAGS_RUN, or the exit status. --rays is checked
 * against the daemon's limits once connected. */
static int parse(cfg_t *cfg, int argc, char **argv) {
  *cfg = (cfg_t){RT_FLAGS_CONN_DEFAULT, 262144, 8, 20};
  const rt_flag_t flags[] = {
      RT_FLAG_SOCKET(&cfg->conn),
      RT_FLAG_TIMEOUT(&cfg->conn, "of connecting and of each answer"),
      RT_FLAG_UINT("--rays", cfg->n, 1, RT_ENGINE_MAX_RAYS, "N",
                   "rays a batch, at most the daemon's max_rays"),
      RT_FLAG_UINT("--batches", cfg->batches, 1, 100000, "K", "batches"),
      RT_FLAG_UINT("--work", cfg->work, 0, 100000, "W", "tracing work a ray"),
  };
  const rt_flags_spec_t spec = {
      "raytree-overlap",
      "Traces batch k while raytreed classifies batch k + 1, through two "
      "shared-memory\nregions, and prints the time against one after the "
      "other.",
      NULL,
      NULL,
      NULL,
      flags,
      sizeof(flags) / sizeof(*flags)};
  return rt_flags_parse(&spec, argc, argv);
}

/* The bytes of one region for batches of n rays, if the daemon takes
 * them: n within its max_rays, two regions within its max_shm_bytes.
 * Asked before anything is allocated; exits 2 naming the limit. */
static size_t region_bytes(rt_client_t *c, size_t n, const rt_options_t *opt) {
  rt_info_t info;
  rt_error_t err;
  if (rt_client_info(c, &info, &err) != RT_EOK) {
    fprintf(stderr, "raytree-overlap: info: %s: %s\n", rt_code_name(err.code),
            err.msg);
    exit(1);
  }
  uint64_t bytes = (24 * (uint64_t)n + 63) / 64 * 64 + rt_shm_out_bytes(n, opt);
  if (info.max_rays && n > info.max_rays) {
    fprintf(stderr,
            "raytree-overlap: --rays %zu is over the daemon's "
            "max_rays %llu\n",
            n, (unsigned long long)info.max_rays);
    exit(2);
  }
  if (info.max_shm_bytes && 2 * bytes > info.max_shm_bytes) {
    fprintf(stderr,
            "raytree-overlap: --rays %zu needs two regions of %llu "
            "bytes, over the daemon's max_shm_bytes %llu\n",
            n, (unsigned long long)bytes,
            (unsigned long long)info.max_shm_bytes);
    exit(2);
  }
  return (size_t)bytes;
}

/* Batch k's place: region k % 2, rays first, the answer after them. */
static rt_shm_batch_t place(rt_region_t *g, size_t n) {
  uint64_t rays = (24 * (uint64_t)n + 63) / 64 * 64;
  return (rt_shm_batch_t){n, 0, 12 * n, rays, rt_region_size(g) - rays};
}

static int fail(const char *what, const rt_error_t *err) {
  fprintf(stderr, "raytree-overlap: %s: %s: %s\n", what,
          rt_code_name(err->code), err->msg);
  return 1;
}

/* Sends batch k: its rays written into its region, then the request. */
static rt_code_t send_batch(rt_client_t *c, rt_region_t *g[2], size_t n,
                            unsigned k, const rt_options_t *opt,
                            rt_error_t *err) {
  rt_region_t *r = g[k % 2];
  rt_shm_batch_t b = place(r, n);
  float *o = rt_region_data(r);
  make_batch(o, o + 3 * n, n, k);
  return rt_client_send_build_shm(c, r, &b, opt, NULL, err);
}

int main(int argc, char **argv) {
  cfg_t cfg;
  int rc = parse(&cfg, argc, argv);
  if (rc != RT_FLAGS_RUN)
    return rc;
  rt_error_t err;
  rt_client_t *c = rt_flags_connect(&cfg.conn, &err);
  if (c == NULL)
    return fail("connect", &err);
  rt_options_t opt;
  rt_options_default(&opt);
  size_t bytes = region_bytes(c, cfg.n, &opt);
  rt_region_t *g[2] = {rt_client_region_new(c, bytes, &err), NULL};
  if (g[0] == NULL || (g[1] = rt_client_region_new(c, bytes, &err)) == NULL)
    return fail("register a region", &err);
  double build_s = 0, trace_s = 0, sum = 0;
  unsigned ready = 0;
  double t0 = wall_s();
  if (send_batch(c, g, cfg.n, 0, &opt, &err) != RT_EOK)
    return fail("send", &err);
  for (unsigned k = 0; k < cfg.batches; k++) {
    /* Batch k + 1 goes first: the daemon classifies it while we trace. */
    if (k + 1 < cfg.batches &&
        send_batch(c, g, cfg.n, k + 1, &opt, &err) != RT_EOK)
      return fail("send", &err);
    struct pollfd p = {rt_client_fd(c), POLLIN, 0};
    ready += poll(&p, 1, 0) > 0; /* was batch k's answer already here? */
    rt_tree_t t; /* a view into region k % 2: never rt_tree_free it */
    if (rt_client_recv_build(c, NULL, &t, &err) != RT_EOK)
      return fail("build", &err);
    build_s += t.timings.total;
    double s0 = wall_s();
    float *o = rt_region_data(g[k % 2]);
    sum += trace(&t, o + 3 * cfg.n, cfg.work);
    trace_s += wall_s() - s0;
  }
  double overlapped = wall_s() - t0;
  printf("%u batches of %zu rays: builds %.1f ms + tracing %.1f ms = %.1f "
         "ms one after the other; %.1f ms overlapped (%.2fx); %u answers "
         "were waiting when tracing ended (checksum %.3g)\n",
         cfg.batches, cfg.n, 1e3 * build_s, 1e3 * trace_s,
         1e3 * (build_s + trace_s), 1e3 * overlapped,
         (build_s + trace_s) / overlapped, ready, sum);
  for (int i = 0; i < 2; i++)
    rt_client_region_free(c, g[i], &err);
  rt_client_close(c);
  return 0;
}
