/* One queue per device: the loop thread pushes build jobs, one device
 * thread runs them through the engine in order, and finished jobs come
 * back to the loop thread through a uv_async_t. The loop never blocks on
 * the device. */
#ifndef RT_QUEUE_H
#define RT_QUEUE_H

#include <stdatomic.h>
#include <uv.h>

#include "server/engine/engine.h"

typedef struct rt_job rt_job_t;

struct rt_job {
  rt_job_t *next;   /* queue link, owned by the queue while queued */
  rt_batch_t batch; /* borrowed rays: must live until on_done */
  rt_options_t opt; /* the build's options */
  rt_code_t rc;     /* result: RT_EOK and tree, or an error in err */
  rt_error_t err;   /* the error when rc != RT_EOK */
  rt_tree_t tree;   /* the tree when rc == RT_EOK; the job's owner frees
                       it with rt_job_tree_free */
  rt_perm_place_fn perm_place; /* where perm goes (rt_engine_build_into), */
  void *perm_ctx;              /* with its context; NULL: the tree's own */
  uint32_t *perm_into;         /* the caller's memory perm_place may give */
  atomic_int abandoned; /* the loop thread's word that the client is gone:
                           perm_place then gives no room in its region */
  void *owner;          /* for on_done: the connection's answer slot */
};

typedef struct rt_queue rt_queue_t;

/* Called on the loop thread for each finished job, in completion order. */
typedef void (*rt_job_done_cb)(rt_queue_t *q, rt_job_t *job);

struct rt_queue {
  rt_engine_t *engine;        /* used by the device thread only */
  uv_thread_t thread;         /* the device thread */
  uv_mutex_t lock;            /* guards everything below */
  uv_cond_t wake;             /* signals the device thread */
  rt_job_t *head, *tail;      /* jobs waiting for the device */
  rt_job_t *done, *done_tail; /* finished jobs waiting for the loop */
  unsigned waiting;           /* jobs in head..tail */
  unsigned running;           /* 1 while the device works on a job */
  unsigned capacity;          /* --queue-depth: most jobs waiting */
  size_t engine_held;         /* rt_engine_held_bytes after the last job */
  int stopping;               /* set by rt_queue_stop */
  uv_async_t async;           /* wakes the loop thread for finished jobs */
  rt_job_done_cb on_done;     /* the loop thread's handler */
  void *data;                 /* for the handler */
};

/* Starts the device thread. Returns 0 or a libuv error code. */
int rt_queue_start(rt_queue_t *q, uv_loop_t *loop, rt_engine_t *engine,
                   unsigned capacity, rt_job_done_cb on_done);

/* Queues a job. Returns 0, or -1 when capacity jobs are already waiting
 * (the caller answers BUSY). Loop thread only. */
int rt_queue_push(rt_queue_t *q, rt_job_t *job);

/* Takes a job that is still waiting off the queue: 0, or -1 when it is
 * running or done already (on_done will still see it). Loop thread only. */
int rt_queue_cancel(rt_queue_t *q, rt_job_t *job);

/* Jobs waiting or running now. */
unsigned rt_queue_depth(rt_queue_t *q);

/* The bytes the engine kept for reuse after its last job
 * (rt_engine_held_bytes), read without touching the engine while the
 * device thread may be using it. */
size_t rt_queue_engine_held(rt_queue_t *q);

/* Lets the device thread finish every queued job, joins it and closes the
 * async handle (its close completes on the loop). */
void rt_queue_stop(rt_queue_t *q);

/* Frees job's tree, but not a perm that lies in job->perm_into. */
void rt_job_tree_free(rt_job_t *job);

#endif
