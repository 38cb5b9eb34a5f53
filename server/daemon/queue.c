#include "server/daemon/queue.h"

static void device_thread(void *arg) {
  rt_queue_t *q = arg;
  uv_mutex_lock(&q->lock);
  for (;;) {
    while (q->head == NULL && !q->stopping)
      uv_cond_wait(&q->wake, &q->lock);
    if (q->head == NULL)
      break; /* stopping, and nothing left to do */
    rt_job_t *job = q->head;
    q->head = job->next;
    if (q->head == NULL)
      q->tail = NULL;
    q->waiting--;
    q->running = 1;
    uv_mutex_unlock(&q->lock);

    job->rc =
        rt_engine_build_into(q->engine, &job->batch, &job->opt, job->perm_place,
                             job->perm_ctx, &job->tree, &job->err);

    size_t held = rt_engine_held_bytes(q->engine);
    uv_mutex_lock(&q->lock);
    q->running = 0;
    q->engine_held = held;
    job->next = NULL;
    if (q->done_tail)
      q->done_tail->next = job;
    else
      q->done = job;
    q->done_tail = job;
    uv_async_send(&q->async);
  }
  uv_mutex_unlock(&q->lock);
}

/* On the loop thread: hand every finished job to the handler. */
static void on_async(uv_async_t *a) {
  rt_queue_t *q = a->data;
  uv_mutex_lock(&q->lock);
  rt_job_t *job = q->done;
  q->done = q->done_tail = NULL;
  uv_mutex_unlock(&q->lock);
  while (job) {
    rt_job_t *next = job->next;
    q->on_done(q, job);
    job = next;
  }
}

int rt_queue_start(rt_queue_t *q, uv_loop_t *loop, rt_engine_t *engine,
                   unsigned capacity, rt_job_done_cb on_done) {
  int r;
  q->engine = engine;
  q->capacity = capacity;
  q->on_done = on_done;
  q->head = q->tail = q->done = q->done_tail = NULL;
  q->waiting = q->running = 0;
  q->stopping = 0;
  q->engine_held = rt_engine_held_bytes(engine); /* no thread yet */
  if ((r = uv_mutex_init(&q->lock)) != 0)
    return r;
  if ((r = uv_cond_init(&q->wake)) != 0)
    return r;
  if ((r = uv_async_init(loop, &q->async, on_async)) != 0)
    return r;
  q->async.data = q;
  return uv_thread_create(&q->thread, device_thread, q);
}

int rt_queue_push(rt_queue_t *q, rt_job_t *job) {
  uv_mutex_lock(&q->lock);
  if (q->waiting >= q->capacity) {
    uv_mutex_unlock(&q->lock);
    return -1;
  }
  job->next = NULL;
  if (q->tail)
    q->tail->next = job;
  else
    q->head = job;
  q->tail = job;
  q->waiting++;
  uv_cond_signal(&q->wake);
  uv_mutex_unlock(&q->lock);
  return 0;
}

int rt_queue_cancel(rt_queue_t *q, rt_job_t *job) {
  uv_mutex_lock(&q->lock);
  rt_job_t **at = &q->head, *prev = NULL;
  while (*at && *at != job) {
    prev = *at;
    at = &(*at)->next;
  }
  int found = *at == job;
  if (found) {
    *at = job->next;
    if (q->tail == job)
      q->tail = prev;
    q->waiting--;
    job->next = NULL;
  }
  uv_mutex_unlock(&q->lock);
  return found ? 0 : -1;
}

unsigned rt_queue_depth(rt_queue_t *q) {
  uv_mutex_lock(&q->lock);
  unsigned d = q->waiting + q->running;
  uv_mutex_unlock(&q->lock);
  return d;
}

size_t rt_queue_engine_held(rt_queue_t *q) {
  uv_mutex_lock(&q->lock);
  size_t held = q->engine_held;
  uv_mutex_unlock(&q->lock);
  return held;
}

void rt_queue_stop(rt_queue_t *q) {
  uv_mutex_lock(&q->lock);
  q->stopping = 1;
  uv_cond_signal(&q->wake);
  uv_mutex_unlock(&q->lock);
  uv_thread_join(&q->thread);
  on_async(&q->async); /* jobs that finished after the last wake-up */
  uv_close((uv_handle_t *)&q->async, NULL);
  uv_mutex_destroy(&q->lock);
  uv_cond_destroy(&q->wake);
}

void rt_job_tree_free(rt_job_t *job) {
  if (job->tree.perm != NULL && job->tree.perm == job->perm_into)
    job->tree.perm = NULL; /* the region's memory */
  rt_tree_free(&job->tree);
}
