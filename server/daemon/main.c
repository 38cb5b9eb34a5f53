/* raytreed: serves 5D ray trees over a Unix socket (and TCP when asked)
 * until SIGTERM or SIGINT (docs/PROTOCOL.md, ../shared/SPEC.md section 10).
 * Its flags are the settings of settings.h. */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "proto/util.h"
#include "server/daemon/log.h"
#include "server/daemon/server.h"

/* The first request of `rays` rays reads its frame (24 bytes a ray) into
 * a buffer that conn.c grows by doubling as the bytes come (realloc, from
 * its first 64 KiB chunk), and its answer is encoded into another (10-16
 * bytes a ray): fresh pages, a fault every 4 KiB. Grown the same way here,
 * touched and freed into the heap that rt_malloc_keep keeps, they are the
 * first request's pages; the heap holds them from then on, as it would
 * after the first request anyway. A copy of the final sizes alone is not
 * enough: a doubling buffer that realloc moves needs more heap than its
 * last size, and the first 1M-ray request still took 4372 faults (about
 * 10 ms of its round trip; test_daemon's test_first_answer_faults_nothing
 * checks 262144 rays). Blocks past glibc's mmap threshold are unmapped
 * when freed, so each stays below it. */
static void prefault_heap(size_t rays) {
  const size_t most = 32u << 20; /* rt_malloc_keep's M_MMAP_THRESHOLD */
  size_t frame = 24 * rays + (1u << 20), answer = 16 * rays;
  if (frame > most - 4096)
    frame = most - 4096;
  if (answer > most - 4096)
    answer = most - 4096;
  /* As conn.c grows a frame: from its first chunk, doubling. */
  uint8_t *f = NULL;
  for (size_t size = 64u << 10;; size = 2 * size < frame ? 2 * size : frame) {
    uint8_t *g = realloc(f, size);
    if (g == NULL)
      break;
    f = g;
    memset(f, 0, size);
    if (size == frame)
      break;
  }
  uint8_t *a = malloc(answer);
  if (a != NULL)
    memset(a, 0, answer);
  /* The stores must happen: memory written and freed unread is
   * otherwise no work at all to the compiler. */
  __asm__ volatile("" : : "r"(f), "r"(a) : "memory");
  free(f);
  free(a);
}

/* PoCL compiles each kernel at its first launch (POCL_NOTES, pitfall 7),
 * and the first build of a size faults its buffers in: one small build
 * proves the device works, then rt_engine_warm pays the rest for a batch
 * of --warm-rays before the ready line, so the first answer is as fast as
 * the tenth. 0, or -1 with a message. */
static int warm_up(rt_engine_t *engine, const rt_config_t *cfg) {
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
  rt_error_t err = {0};
  /* On the device, though batches this small go to the host later. */
  size_t host_max = rt_engine_set_host_max(engine, 0);
  rt_code_t rc = rt_engine_build(engine, &warm, &wopt, &wt, &err);
  rt_engine_set_host_max(engine, host_max);
  if (rc != RT_EOK) {
    fprintf(stderr, "raytreed: the device failed its first build: %s: %s\n",
            rt_code_name(err.code), err.msg);
    return -1;
  }
  rt_tree_free(&wt);
  size_t hint = cfg->warm_rays < cfg->max_rays ? cfg->warm_rays : cfg->max_rays;
  if (hint > 64 && rt_engine_warm(engine, hint, &err) != RT_EOK)
    rt_log(RT_LOG_WARN,
           "warming up for %zu rays failed (%s: %s): the first "
           "large builds will be slower; lower --warm-rays",
           hint, rt_code_name(err.code), err.msg);
  else if (hint > 64)
    prefault_heap(hint);
  return 0;
}

/* Opens the device with the signals blocked, so the OpenCL runtime's
 * threads inherit the block, and warms it up. NULL on failure. */
static rt_engine_t *open_engine(const rt_config_t *cfg) {
  rt_malloc_keep();
  rt_block_signals(1);
  rt_error_t err = {0};
  rt_engine_config_t ecfg = {cfg->device, NULL, 0};
  rt_engine_t *engine = rt_engine_open(&ecfg, &err);
  if (engine == NULL) {
    fprintf(stderr, "raytreed: %s: %s\n", rt_code_name(err.code), err.msg);
    return NULL;
  }
  if (warm_up(engine, cfg) < 0) {
    rt_engine_close(engine);
    return NULL;
  }
  return engine;
}

static void close_handle(uv_handle_t *h, void *arg) {
  (void)arg;
  if (!uv_is_closing(h))
    uv_close(h, NULL);
}

int main(int argc, char **argv) {
  rt_config_t cfg;
  switch (rt_config_parse(&cfg, argc, argv)) {
  case RT_CONFIG_EXIT_OK:
    return 0;
  case RT_CONFIG_EXIT_USAGE:
    return 2;
  case RT_CONFIG_RUN:
    break;
  }
  rt_log_level = cfg.log_level;
  rt_engine_t *engine = open_engine(&cfg);
  if (engine == NULL)
    return 1;
  if (cfg.warm_cache) {
    rt_log(RT_LOG_INFO, "warming the kernel cache in %s",
           getenv("POCL_CACHE_DIR") ? getenv("POCL_CACHE_DIR") : "(default)");
    rt_engine_close(engine);
    printf("raytreed: kernels compiled for %s\n",
           cfg.device ? cfg.device : "the device");
    return 0;
  }
  uv_loop_t loop;
  uv_loop_init(&loop);
  rt_server_t server;
  if (rt_server_start(&server, &loop, engine, &cfg) < 0) {
    uv_walk(&loop, close_handle, NULL); /* what the start had opened */
    uv_run(&loop, UV_RUN_DEFAULT);
    uv_loop_close(&loop);
    rt_engine_close(engine);
    return 1;
  }
  if (getenv("POCL_CACHE_DIR") == NULL)
    rt_log(RT_LOG_WARN, "POCL_CACHE_DIR is not set; PoCL caches kernels in "
                        "its default folder");
  int rc = rt_server_run(&server);
  rt_engine_close(engine);
  return rc;
}
