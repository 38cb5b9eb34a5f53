/* launch.c: the device calls of every stage: kernel launches, transfers,
 * the host scratch buffer, how work is spread over work-items, and the
 * kernel-argument binder. */
#ifndef RT_LAUNCH_H
#define RT_LAUNCH_H

#include "server/engine/device.h"

/* Enqueues kernel k over `items` work-items (rounded up to the fixed
 * work-group size; the kernels ignore the excess). */
rt_code_t rt_launch(rt_engine_t *e, rt_kernel_id_t k, size_t items,
                    rt_error_t *err);
/* Grows buffer id to `bytes` and writes src there, blocking. */
rt_code_t rt_upload(rt_engine_t *e, rt_buffer_id_t id, const void *src,
                    size_t bytes, rt_error_t *err);
/* Reads `bytes` of buffer id from `offset` into dst, blocking. */
rt_code_t rt_download(rt_engine_t *e, rt_buffer_id_t id, size_t offset,
                      void *dst, size_t bytes, rt_error_t *err);
/* Starts reading `bytes` of buffer id from `offset` into dst, through the
 * queue even on a CPU device, where one of its threads copies: the host
 * may work meanwhile. dst must not be read or freed before rt_finish;
 * then rt_download_done says whether the read succeeded (clFinish does not
 * report a command that failed) and releases *done, which is NULL when
 * nothing was started. */
rt_code_t rt_download_start(rt_engine_t *e, rt_buffer_id_t id, size_t offset,
                            void *dst, size_t bytes, cl_event *done,
                            rt_error_t *err);
rt_code_t rt_download_done(cl_event *done, rt_error_t *err);
/* Read access to the first `bytes` of buffer id, after everything
 * enqueued: the engine's own memory on a CPU, else a copy in *copy, which
 * the caller frees. NULL with err filled on failure. */
const void *rt_view(rt_engine_t *e, rt_buffer_id_t id, size_t bytes,
                    void **copy, rt_error_t *err);
/* Waits for everything enqueued. */
rt_code_t rt_finish(rt_engine_t *e, rt_error_t *err);

/* Puts n rays' worth of one input array (3 floats a ray) where the
 * kernels read it; see launch.c for why the CPU reads it in place. */
rt_code_t rt_stage_input(rt_engine_t *e, rt_buffer_id_t id, const float *src,
                         uint32_t n, rt_error_t *err);
/* Swaps the roles (and sizes) of two resident buffers. */
void rt_swap_buffers(rt_engine_t *e, rt_buffer_id_t a, rt_buffer_id_t b);

/* The host scratch buffer: room for n uint32s, or NULL with err filled.
 * A later rt_scratch call may move it, so a caller takes one region, uses
 * it and drops it before calling anything else that takes scratch (the
 * sorts do): no pointer into scratch lives across such a call. */
uint32_t *rt_scratch(rt_engine_t *e, size_t n, rt_error_t *err);

/* How many work-items take a batch of n rays, one contiguous chunk each. */
uint32_t rt_ray_items(const rt_engine_t *e, uint32_t n);
/* Spreads n small independent tasks over the device; returns the
 * work-items and sets *chunk to the tasks of each. */
uint32_t rt_task_items(const rt_engine_t *e, uint32_t n, cl_uint *chunk);

/* The kernel-argument binder. Arguments are bound in the kernel's order,
 * each call numbering the next; the first failure is kept, and
 * rt_args_done reports it (kernel and argument index) or a count that
 * differs from the kernel's CL_KERNEL_NUM_ARGS. A buffer is bound as the
 * cl_mem it is now, so bind after every rt_device_reserve or rt_upload
 * that may grow it:
 *   rt_args_t a = rt_args(e, RT_K_rt_keys);
 *   rt_arg_buf(&a, RT_BUF_pts);
 *   rt_arg_u32(&a, stride);
 *   ...
 *   rc = rt_args_done(&a, err); */
typedef struct {
  rt_engine_t *e;    /* whose kernel */
  rt_kernel_id_t k;  /* the kernel being bound */
  cl_uint next;      /* index of the next argument */
  cl_int status;     /* first failure, CL_SUCCESS while none */
  cl_uint failed_at; /* the argument that failed */
} rt_args_t;

rt_args_t rt_args(rt_engine_t *e, rt_kernel_id_t k);
void rt_arg_buf(rt_args_t *a, rt_buffer_id_t id);
void rt_arg_u32(rt_args_t *a, cl_uint v);
rt_code_t rt_args_done(rt_args_t *a, rt_error_t *err);

#endif
