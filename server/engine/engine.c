/* The engine's lifecycle: open the device and its program, report the
 * per-kernel profile at close, name the device. The build itself is
 * pipeline.c. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "server/engine/state.h"
#include "server/engine/subtree.h"
#include "server/engine/tuning.h"

rt_engine_t *rt_engine_open(const rt_engine_config_t *cfg, rt_error_t *err) {
  rt_engine_t *e = calloc(1, sizeof(*e));
  if (e == NULL) {
    rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory");
    return NULL;
  }
  if (rt_device_open(&e->dev, cfg, err) != RT_EOK) {
    free(e);
    return NULL;
  }
  const char *prof = getenv("RAYTREE_PROFILE");
  e->profile = prof != NULL && *prof && strcmp(prof, "0");
  e->local_max = RT_LOCAL_MAX;
  e->reduce_apart = e->dev.is_gpu;
  e->host_max = e->dev.is_gpu ? 0 : RT_HOST_MAX;
  e->hist_in_keys = !e->dev.is_gpu;
  e->number_apart = RT_NUMBER_APART;
  e->stream_min_pairs = RT_STREAM_MIN_PAIRS;
  return e;
}

size_t rt_engine_set_host_max(rt_engine_t *e, size_t n) {
  size_t was = e->host_max;
  e->host_max = e->dev.is_gpu ? 0 : n;
  return was;
}

/* Under $RAYTREE_PROFILE: calls and time of every kernel launched. */
static void report_profile(const rt_engine_t *e) {
  fprintf(stderr, "raytree profile: kernel, calls, first call ms, "
                  "later calls ms\n");
  for (int k = 0; k < RT_K_COUNT; k++)
    if (e->kernel_calls[k])
      fprintf(stderr, "  %-20s %6u %9.2f %9.2f\n",
              rt_kernel_name((rt_kernel_id_t)k), e->kernel_calls[k],
              e->first_s[k] * 1e3, e->kernel_s[k] * 1e3);
}

void rt_engine_close(rt_engine_t *e) {
  if (e == NULL)
    return;
  if (e->profile)
    report_profile(e);
  rt_device_close(&e->dev);
  free(e->scratch);
  rt_subtrees_free(&e->sub);
  free(e);
}

const char *rt_engine_device_name(const rt_engine_t *e) {
  return e->dev.name;
}

int rt_engine_device_is_gpu(const rt_engine_t *e) {
  return e->dev.is_gpu;
}

size_t rt_engine_held_bytes(const rt_engine_t *e) {
  size_t held = e->scratch_cap * sizeof(uint32_t);
  for (int id = 0; id < RT_BUF_COUNT; id++)
    held += e->dev.host_mem[id] != NULL ? e->dev.buf_size[id] : 0;
  return held;
}
