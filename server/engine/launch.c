/* What every stage of the device pipeline shares: kernel launches (timed
 * apart under $RAYTREE_PROFILE), transfers, the kernel-argument binder,
 * the host scratch buffer and how work is spread over work-items. */
#include <stdlib.h>
#include <string.h>

#include "proto/util.h"
#include "server/engine/launch.h"
#include "server/engine/state.h"

rt_code_t rt_launch(rt_engine_t *e, rt_kernel_id_t k, size_t items,
                    rt_error_t *err) {
  if (items == 0)
    return RT_EOK;
  size_t local = e->dev.local_size;
  size_t global = (items + local - 1) / local * local;
  double t0 = e->profile ? (clFinish(e->dev.queue), rt_now_s()) : 0;
  cl_int st = clEnqueueNDRangeKernel(e->dev.queue, e->dev.kernel[k], 1, NULL,
                                     &global, &local, 0, NULL, NULL);
  if (st != CL_SUCCESS)
    return rt_cl_fail(err, "clEnqueueNDRangeKernel", st);
  e->pending = 1;
  if (e->profile) {
    clFinish(e->dev.queue);
    if (e->kernel_calls[k]++ == 0)
      e->first_s[k] = rt_now_s() - t0;
    else
      e->kernel_s[k] += rt_now_s() - t0;
  }
  return RT_EOK;
}

/* The engine's own memory behind buffer id on a CPU device, or NULL. A
 * transfer there is a memcpy once the queue is idle: each blocking
 * transfer through the queue is a round trip to PoCL's threads, and a
 * small batch makes some twenty of them. */
static void *host_side(rt_engine_t *e, rt_buffer_id_t id, rt_code_t *rc,
                       rt_error_t *err) {
  *rc = RT_EOK;
  if (e->dev.is_gpu || e->dev.host_mem[id] == NULL)
    return NULL;
  if (e->pending && (*rc = rt_finish(e, err)) != RT_EOK)
    return NULL;
  return e->dev.host_mem[id];
}

rt_code_t rt_upload(rt_engine_t *e, rt_buffer_id_t id, const void *src,
                    size_t bytes, rt_error_t *err) {
  rt_code_t rc = rt_device_reserve(&e->dev, id, bytes, err);
  if (rc != RT_EOK || bytes == 0)
    return rc;
  void *dst = host_side(e, id, &rc, err);
  if (dst != NULL) {
    memcpy(dst, src, bytes);
    return RT_EOK;
  }
  if (rc != RT_EOK)
    return rc;
  cl_int st = clEnqueueWriteBuffer(e->dev.queue, e->dev.buf[id], CL_TRUE, 0,
                                   bytes, src, 0, NULL, NULL);
  return st == CL_SUCCESS ? RT_EOK
                          : rt_cl_fail(err, "clEnqueueWriteBuffer", st);
}

/* A CPU device reads the caller's memory in place (CL_MEM_USE_HOST_PTR),
 * which saves copying 24 bytes a ray; a GPU gets a copy in its resident
 * buffer. The kernels only read the input, and the build finishes before
 * it returns, so the borrowed memory is never written or kept. */
rt_code_t rt_stage_input(rt_engine_t *e, rt_buffer_id_t id, const float *src,
                         uint32_t n, rt_error_t *err) {
  if (e->dev.is_gpu || n == 0)
    return rt_upload(e, id, src, 3 * sizeof(float) * (size_t)n, err);
  rt_device_release(&e->dev, id);
  cl_int st;
  e->dev.buf[id] =
      clCreateBuffer(e->dev.context, CL_MEM_READ_ONLY | CL_MEM_USE_HOST_PTR,
                     3 * sizeof(float) * (size_t)n, (void *)src, &st);
  e->dev.buf_size[id] = 0; /* never reused: the next build wraps anew */
  if (st != CL_SUCCESS) {
    e->dev.buf[id] = NULL;
    return rt_cl_fail(err, "clCreateBuffer (input)", st);
  }
  return RT_EOK;
}

rt_code_t rt_download(rt_engine_t *e, rt_buffer_id_t id, size_t offset,
                      void *dst, size_t bytes, rt_error_t *err) {
  if (bytes == 0)
    return RT_EOK;
  rt_code_t rc;
  const char *src = host_side(e, id, &rc, err);
  if (src != NULL) {
    memcpy(dst, src + offset, bytes);
    return RT_EOK;
  }
  if (rc != RT_EOK)
    return rc;
  cl_int st = clEnqueueReadBuffer(e->dev.queue, e->dev.buf[id], CL_TRUE, offset,
                                  bytes, dst, 0, NULL, NULL);
  if (st != CL_SUCCESS)
    return rt_cl_fail(err, "clEnqueueReadBuffer", st);
  e->pending = 0; /* an in-order queue: everything before it is done */
  return RT_EOK;
}

rt_code_t rt_download_start(rt_engine_t *e, rt_buffer_id_t id, size_t offset,
                            void *dst, size_t bytes, cl_event *done,
                            rt_error_t *err) {
  *done = NULL;
  if (bytes == 0)
    return RT_EOK;
  cl_int st = clEnqueueReadBuffer(e->dev.queue, e->dev.buf[id], CL_FALSE,
                                  offset, bytes, dst, 0, NULL, done);
  if (st != CL_SUCCESS) {
    *done = NULL;
    return rt_cl_fail(err, "clEnqueueReadBuffer", st);
  }
  e->pending = 1;
  return RT_EOK;
}

rt_code_t rt_download_done(cl_event *done, rt_error_t *err) {
  if (*done == NULL)
    return RT_EOK;
  cl_int status = CL_COMPLETE;
  cl_int st = clGetEventInfo(*done, CL_EVENT_COMMAND_EXECUTION_STATUS,
                             sizeof(status), &status, NULL);
  clReleaseEvent(*done);
  *done = NULL;
  if (st != CL_SUCCESS)
    return rt_cl_fail(err, "clGetEventInfo", st);
  return status < 0 ? rt_cl_fail(err, "clEnqueueReadBuffer (ended)", status)
                    : RT_EOK;
}

const void *rt_view(rt_engine_t *e, rt_buffer_id_t id, size_t bytes,
                    void **copy, rt_error_t *err) {
  rt_code_t rc;
  *copy = NULL;
  const void *mem = host_side(e, id, &rc, err);
  if (mem != NULL || rc != RT_EOK)
    return mem;
  if ((*copy = malloc(bytes ? bytes : 1)) == NULL) {
    rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory");
    return NULL;
  }
  if (rt_download(e, id, 0, *copy, bytes, err) != RT_EOK) {
    free(*copy);
    *copy = NULL;
  }
  return *copy;
}

rt_code_t rt_finish(rt_engine_t *e, rt_error_t *err) {
  cl_int st = clFinish(e->dev.queue);
  if (st == CL_SUCCESS)
    e->pending = 0;
  return st == CL_SUCCESS ? RT_EOK : rt_cl_fail(err, "clFinish", st);
}

void rt_swap_buffers(rt_engine_t *e, rt_buffer_id_t a, rt_buffer_id_t b) {
  cl_mem m = e->dev.buf[a];
  e->dev.buf[a] = e->dev.buf[b];
  e->dev.buf[b] = m;
  size_t z = e->dev.buf_size[a];
  e->dev.buf_size[a] = e->dev.buf_size[b];
  e->dev.buf_size[b] = z;
  void *h = e->dev.host_mem[a];
  e->dev.host_mem[a] = e->dev.host_mem[b];
  e->dev.host_mem[b] = h;
  z = e->dev.host_mapped[a];
  e->dev.host_mapped[a] = e->dev.host_mapped[b];
  e->dev.host_mapped[b] = z;
}

uint32_t *rt_scratch(rt_engine_t *e, size_t n, rt_error_t *err) {
  if (n > e->scratch_cap) {
    uint32_t *p = realloc(e->scratch, n * sizeof(uint32_t));
    if (p == NULL) {
      rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory for scratch");
      return NULL;
    }
    e->scratch = p;
    e->scratch_cap = n;
  }
  return e->scratch;
}

uint32_t rt_ray_items(const rt_engine_t *e, uint32_t n) {
  uint32_t per = e->dev.is_gpu ? 64 : 2048;
  uint32_t most = e->dev.is_gpu ? 1u << 16 : 16 * e->dev.compute_units;
  uint32_t items = (n + per - 1) / per;
  if (items > most)
    items = most;
  if (items == 0)
    items = 1;
  /* Whole work-groups: every launched item owns a slot of the per-item
   * partials, and the surplus ones get an empty chunk. */
  uint32_t local = (uint32_t)e->dev.local_size;
  return (items + local - 1) / local * local;
}

/* On a CPU a few work-items, each a contiguous chunk of tasks, since every
 * work-group costs PoCL a dispatch; on a GPU one task a work-item. */
uint32_t rt_task_items(const rt_engine_t *e, uint32_t n, cl_uint *chunk) {
  uint32_t items = e->dev.is_gpu ? n : 16 * e->dev.compute_units;
  if (items > n)
    items = n;
  if (items == 0)
    items = 1;
  *chunk = (n + items - 1) / items;
  return items;
}

rt_args_t rt_args(rt_engine_t *e, rt_kernel_id_t k) {
  return (rt_args_t){.e = e, .k = k, .status = CL_SUCCESS};
}

/* Binds the next argument unless an earlier one failed. */
static void arg(rt_args_t *a, size_t size, const void *value) {
  if (a->status == CL_SUCCESS) {
    a->status = clSetKernelArg(a->e->dev.kernel[a->k], a->next, size, value);
    a->failed_at = a->next;
  }
  a->next++;
}

void rt_arg_buf(rt_args_t *a, rt_buffer_id_t id) {
  arg(a, sizeof(cl_mem), &a->e->dev.buf[id]);
}

void rt_arg_u32(rt_args_t *a, cl_uint v) {
  arg(a, sizeof(v), &v);
}

rt_code_t rt_args_done(rt_args_t *a, rt_error_t *err) {
  const char *name = rt_kernel_name(a->k);
  if (a->status != CL_SUCCESS)
    return rt_set_error(err, RT_EDEVICE_ERROR,
                        "clSetKernelArg (%s, argument %u) failed: %s (%d)",
                        name, a->failed_at, rt_cl_error_name(a->status),
                        (int)a->status);
  if (a->next != a->e->dev.n_args[a->k])
    return rt_set_error(err, RT_EDEVICE_ERROR,
                        "%s takes %u arguments but the host bound %u", name,
                        a->e->dev.n_args[a->k], a->next);
  return RT_EOK;
}
