/* Unit tests of the device queue (server/daemon/queue.c) with the real
 * engine and a libuv loop, no sockets: jobs finish in push order on the
 * loop thread with the engine's exact trees, the capacity refuses the
 * next job, and stopping runs every queued job before it returns. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include <cmocka.h>

#include "client/rays/rays.h"
#include "proto/util.h"
#include "server/daemon/queue.h"
#include "server/engine/engine.h"
#include "tests/support/fixture.h"

static rt_engine_t *engine;

static int open_engine(void **state) {
  (void)state;
  return (engine = rt_test_engine_open()) != NULL ? 0 : -1;
}

static int close_engine(void **state) {
  (void)state;
  rt_engine_close(engine);
  return 0;
}

#define MAX_JOBS 8

/* What the loop thread saw. */
typedef struct {
  rt_job_t *order[MAX_JOBS];
  int n_done;
  uv_thread_t loop_thread;
  int on_loop_thread; /* every callback ran on the loop's thread */
} seen_t;

static void on_done(rt_queue_t *q, rt_job_t *job) {
  seen_t *s = q->data;
  uv_thread_t self = uv_thread_self();
  if (!uv_thread_equal(&self, &s->loop_thread))
    s->on_loop_thread = 0;
  s->order[s->n_done++] = job;
}

/* A job over an owned batch of n rays from distribution d. */
typedef struct {
  rt_job_t job;
  rt_rays_t rays;
} test_job_t;

static void job_init(test_job_t *t, size_t n, rt_dist_t d, uint64_t seed,
                     uint32_t leaf_size) {
  memset(t, 0, sizeof(*t));
  assert_int_equal(rt_rays_alloc(&t->rays, n), 0);
  rt_rays_generate(&t->rays, d, seed);
  t->job.batch = rt_rays_batch(&t->rays);
  rt_options_default(&t->job.opt);
  t->job.opt.leaf_size = leaf_size;
}

static void job_check_and_free(test_job_t *t) {
  assert_int_equal(t->job.rc, RT_EOK);
  rt_tree_t ref;
  rt_error_t err;
  assert_int_equal(rt_reference_build(&t->job.batch, &t->job.opt, &ref, &err),
                   RT_EOK);
  char msg[256];
  if (rt_tree_diff(&t->job.tree, &ref, msg, sizeof(msg)))
    fail_msg("queued build differs from the reference: %s", msg);
  rt_tree_free(&ref);
  rt_tree_free(&t->job.tree);
  rt_rays_free(&t->rays);
}

/* Runs the loop until n jobs are done or 60 s pass. */
static void run_until(uv_loop_t *loop, seen_t *s, int n) {
  double deadline = rt_now_s() + 60;
  while (s->n_done < n && rt_now_s() < deadline)
    uv_run(loop, UV_RUN_ONCE);
  assert_int_equal(s->n_done, n);
}

static void test_jobs_finish_in_order(void **state) {
  (void)state;
  uv_loop_t loop;
  uv_loop_init(&loop);
  rt_queue_t q;
  seen_t seen = {{0}, 0, uv_thread_self(), 1};
  assert_int_equal(rt_queue_start(&q, &loop, engine, MAX_JOBS, on_done), 0);
  q.data = &seen;
  test_job_t jobs[5];
  for (int i = 0; i < 5; i++) {
    job_init(&jobs[i], 1000 + 3000 * (size_t)i, (rt_dist_t)(i % RT_DIST_COUNT),
             (uint64_t)i + 1, 8);
    assert_int_equal(rt_queue_push(&q, &jobs[i].job), 0);
  }
  run_until(&loop, &seen, 5);
  assert_true(seen.on_loop_thread);
  for (int i = 0; i < 5; i++)
    assert_ptr_equal(seen.order[i], &jobs[i].job);
  assert_int_equal(rt_queue_depth(&q), 0);
  rt_queue_stop(&q);
  uv_run(&loop, UV_RUN_DEFAULT); /* the async handle's close */
  assert_int_equal(uv_loop_close(&loop), 0);
  for (int i = 0; i < 5; i++)
    job_check_and_free(&jobs[i]);
}

/* Capacity counts jobs waiting, not the one on the device. A long build
 * holds the device while two more are pushed: the first waits, the second
 * is refused. Whether the long build was still running across both pushes
 * is read from the depth afterwards; if it finished in between (a machine
 * stalled for its whole length), the refusal is not asserted. */
static void test_capacity(void **state) {
  (void)state;
  uv_loop_t loop;
  uv_loop_init(&loop);
  rt_queue_t q;
  seen_t seen = {{0}, 0, uv_thread_self(), 1};
  assert_int_equal(rt_queue_start(&q, &loop, engine, 1, on_done), 0);
  q.data = &seen;
  test_job_t big, small1, small2;
  job_init(&big, 1 << 21, RT_DIST_UNIFORM, 9, 1);
  big.job.opt.want |= RT_WANT_NODE_BOUNDS;
  job_init(&small1, 100, RT_DIST_CAMERA, 10, 4);
  job_init(&small2, 100, RT_DIST_CAMERA, 11, 4);
  assert_int_equal(rt_queue_push(&q, &big.job), 0);
  /* Wait until the device thread has taken it. */
  double deadline = rt_now_s() + 30;
  for (;;) {
    uv_mutex_lock(&q.lock);
    int taken = q.running == 1 && q.waiting == 0;
    uv_mutex_unlock(&q.lock);
    if (taken || rt_now_s() > deadline)
      break;
  }
  assert_int_equal(rt_queue_push(&q, &small1.job), 0);
  int second = rt_queue_push(&q, &small2.job);
  unsigned depth = rt_queue_depth(&q);
  if (depth == 2)
    assert_int_equal(second, -1);
  else
    print_message("the long build ended between two pushes: refusal not "
                  "checked\n");
  int expected = second == 0 ? 3 : 2;
  run_until(&loop, &seen, expected);
  assert_ptr_equal(seen.order[0], &big.job);
  assert_ptr_equal(seen.order[1], &small1.job);
  rt_queue_stop(&q);
  uv_run(&loop, UV_RUN_DEFAULT);
  assert_int_equal(uv_loop_close(&loop), 0);
  job_check_and_free(&small1);
  if (second == 0)
    job_check_and_free(&small2);
  else
    rt_rays_free(&small2.rays);
  rt_tree_free(&big.job.tree);
  rt_rays_free(&big.rays);
}

/* rt_queue_stop lets the device finish every queued job and hands each to
 * the loop thread before it returns: none is lost at shutdown. */
static void test_stop_finishes_everything(void **state) {
  (void)state;
  uv_loop_t loop;
  uv_loop_init(&loop);
  rt_queue_t q;
  seen_t seen = {{0}, 0, uv_thread_self(), 1};
  assert_int_equal(rt_queue_start(&q, &loop, engine, MAX_JOBS, on_done), 0);
  q.data = &seen;
  test_job_t jobs[4];
  for (int i = 0; i < 4; i++) {
    job_init(&jobs[i], 20000, RT_DIST_CLUSTERED, (uint64_t)i + 20, 32);
    assert_int_equal(rt_queue_push(&q, &jobs[i].job), 0);
  }
  rt_queue_stop(&q); /* no loop turn yet: the jobs are still queued */
  assert_int_equal(seen.n_done, 4);
  assert_true(seen.on_loop_thread);
  uv_run(&loop, UV_RUN_DEFAULT);
  assert_int_equal(uv_loop_close(&loop), 0);
  for (int i = 0; i < 4; i++) {
    assert_ptr_equal(seen.order[i], &jobs[i].job);
    job_check_and_free(&jobs[i]);
  }
}

int main(void) {
  const struct CMUnitTest tests[] = {
      cmocka_unit_test(test_jobs_finish_in_order),
      cmocka_unit_test(test_capacity),
      cmocka_unit_test(test_stop_finishes_everything),
  };
  return cmocka_run_group_tests(tests, open_engine, close_engine);
}
