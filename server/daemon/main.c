/* raytreed: serves 5D ray trees over a Unix socket (and TCP when asked)
 * until SIGTERM or SIGINT (docs/PROTOCOL.md, ../shared/SPEC.md section 10). */
#include <errno.h>
#include <malloc.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "log.h"
#include "server.h"

static void usage(FILE *f) {
  fprintf(f,
          "usage: raytreed --socket PATH [--tcp [HOST:]PORT] [--device SPEC]\n"
          "                [--max-rays N] [--max-frame-bytes N]\n"
          "                [--max-connections N] [--queue-depth N]\n"
          "                [--max-inflight N] [--max-queued-output BYTES]\n"
          "                [--max-buffered-bytes BYTES]\n"
          "                [--idle-timeout S] [--slow-timeout S]\n"
          "                [--socket-mode OCTAL] [--log-level LEVEL]\n"
          "       raytreed --warm-cache [--device SPEC]\n"
          "  --log-level  error, warn, info (default) or debug, on stderr\n"
          "  --warm-cache compile the kernels into $POCL_CACHE_DIR and exit\n"
          "  --device    cpu, gpu or PLATFORM:DEVICE (default: first GPU, "
          "else first device)\n"
          "  --tcp       binds loopback unless a host is named\n");
}

/* Parses a whole unsigned number in [lo, hi] or exits with a message. */
static uint64_t number(const char *flag, const char *v, uint64_t lo,
                       uint64_t hi, int base) {
  char *end;
  errno = 0;
  unsigned long long x = v ? strtoull(v, &end, base) : 0;
  if (!v || *v == '\0' || *end != '\0' || errno || x < lo || x > hi) {
    fprintf(stderr, "raytreed: %s takes a number in %llu .. %llu, got '%s'\n",
            flag, (unsigned long long)lo, (unsigned long long)hi, v ? v : "");
    exit(2);
  }
  return x;
}

static double seconds(const char *flag, const char *v) {
  char *end;
  double x = v ? strtod(v, &end) : -1;
  if (!v || *end != '\0' || !(x > 0) || x > 1e7) {
    fprintf(stderr, "raytreed: %s takes seconds > 0, got '%s'\n", flag,
            v ? v : "");
    exit(2);
  }
  return x;
}

int main(int argc, char **argv) {
  rt_config_t cfg;
  rt_config_default(&cfg);
  int frame_set = 0, warm_only = 0;
  for (int i = 1; i < argc; i++) {
    const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
    if (!strcmp(a, "--help") || !strcmp(a, "-h")) {
      usage(stdout);
      return 0;
    }
    if (!strcmp(a, "--warm-cache")) {
      warm_only = 1;
      continue;
    }
    if (v == NULL) {
      fprintf(stderr, "raytreed: %s needs a value\n", a);
      usage(stderr);
      return 2;
    }
    i++;
    if (!strcmp(a, "--socket"))
      cfg.socket_path = v;
    else if (!strcmp(a, "--tcp"))
      cfg.tcp = v;
    else if (!strcmp(a, "--device"))
      cfg.device = v;
    else if (!strcmp(a, "--max-rays"))
      cfg.max_rays = (uint32_t)number(a, v, 1, RT_ENGINE_MAX_RAYS, 10);
    else if (!strcmp(a, "--max-frame-bytes"))
      cfg.max_frame_bytes =
          number(a, v, 64, 24ull * RT_ENGINE_MAX_RAYS + RT_MAX_META_BYTES, 10),
      frame_set = 1;
    else if (!strcmp(a, "--max-connections"))
      cfg.max_connections = (uint32_t)number(a, v, 1, 1u << 20, 10);
    else if (!strcmp(a, "--queue-depth"))
      cfg.queue_depth = (uint32_t)number(a, v, 1, 1u << 20, 10);
    else if (!strcmp(a, "--max-inflight"))
      cfg.max_inflight = (uint32_t)number(a, v, 1, 1u << 20, 10);
    else if (!strcmp(a, "--max-queued-output"))
      cfg.max_queued_out = number(a, v, 1, UINT64_MAX, 10);
    else if (!strcmp(a, "--idle-timeout"))
      cfg.idle_timeout_s = seconds(a, v);
    else if (!strcmp(a, "--slow-timeout"))
      cfg.slow_timeout_s = seconds(a, v);
    else if (!strcmp(a, "--max-buffered-bytes"))
      cfg.max_buffered_bytes = number(a, v, 1, UINT64_MAX, 10);
    else if (!strcmp(a, "--socket-mode"))
      cfg.socket_mode = (unsigned)number(a, v, 0, 0777, 8);
    else if (!strcmp(a, "--log-level")) {
      if (rt_log_parse(v) < 0) {
        fprintf(stderr,
                "raytreed: --log-level takes error, warn, info or "
                "debug, got '%s'\n",
                v);
        return 2;
      }
      rt_log_level = rt_log_parse(v);
    } else {
      fprintf(stderr, "raytreed: unknown option %s\n", a);
      usage(stderr);
      return 2;
    }
  }
  if (cfg.socket_path == NULL && !warm_only) {
    fprintf(stderr, "raytreed: --socket PATH is required\n");
    usage(stderr);
    return 2;
  }
  if (!frame_set)
    cfg.max_frame_bytes = 24ull * cfg.max_rays + (1u << 20);
  /* One largest request must always fit the budget. */
  if (cfg.max_buffered_bytes < cfg.max_frame_bytes + 128)
    cfg.max_buffered_bytes = cfg.max_frame_bytes + 128;
  if (getenv("POCL_CACHE_DIR") == NULL)
    fprintf(stderr, "raytreed: POCL_CACHE_DIR is not set; PoCL caches "
                    "kernels in its default folder\n");

  /* Every build allocates its result arrays anew (megabytes): keep freed
   * blocks in the heap instead of returning them to the system, so the
   * next build does not pay page faults and zeroing for them again. */
  mallopt(M_MMAP_THRESHOLD, 32 << 20);
  mallopt(M_TRIM_THRESHOLD, 512 << 20);
  rt_block_signals(1); /* before the OpenCL runtime starts its threads */
  rt_error_t err = {0};
  rt_engine_config_t ecfg = {cfg.device, NULL, 0};
  rt_engine_t *engine = rt_engine_open(&ecfg, &err);
  if (engine == NULL) {
    fprintf(stderr, "raytreed: %s: %s\n", rt_code_name(err.code), err.msg);
    return 1;
  }
  /* Warm up: PoCL compiles each kernel at its first launch (POCL_NOTES,
   * pitfall 7); pay that before the ready line, not on the first request. */
  float warm_o[3 * 64], warm_d[3 * 64];
  for (int i = 0; i < 3 * 64; i++) {
    warm_o[i] = (float)(i % 7);
    warm_d[i] = (float)((i * 5) % 11) - 5.0f;
  }
  rt_batch_t warm = {warm_o, warm_d, 64};
  rt_options_t wopt;
  rt_options_default(&wopt);
  wopt.leaf_size = 1;
  wopt.invalid = RT_INVALID_SEPARATE;
  wopt.want |= RT_WANT_NODE_BOUNDS;
  rt_tree_t wt;
  if (rt_engine_build(engine, &warm, &wopt, &wt, &err) != RT_EOK) {
    fprintf(stderr, "raytreed: the device failed its first build: %s: %s\n",
            rt_code_name(err.code), err.msg);
    rt_engine_close(engine);
    return 1;
  }
  rt_tree_free(&wt);
  if (warm_only) {
    /* Builds of a few sizes compile every kernel PoCL specializes. */
    rt_log(RT_LOG_INFO, "warming the kernel cache in %s",
           getenv("POCL_CACHE_DIR") ? getenv("POCL_CACHE_DIR") : "(default)");
    rt_engine_close(engine);
    printf("raytreed: kernels compiled for %s\n",
           ecfg.device ? ecfg.device : "the device");
    return 0;
  }

  uv_loop_t loop;
  uv_loop_init(&loop);
  rt_server_t server;
  if (rt_server_start(&server, &loop, engine, &cfg) < 0) {
    rt_engine_close(engine);
    return 1;
  }
  int rc = rt_server_run(&server);
  rt_engine_close(engine);
  return rc;
}
