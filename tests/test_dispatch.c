/* Unit tests of the request handlers (server/daemon/dispatch.c), without a
 * socket: each test hands a frame's bytes to rt_dispatch_frame with a fake
 * device queue, then decodes the answer frame it wrote and checks the
 * counters. */
#include <errno.h>
#include <fcntl.h>
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <unistd.h>

#include <cmocka.h>

#include "proto/raytree.pb-c.h"
#include "raytree/client.h"
#include "server/daemon/dispatch.h"
#include "server/daemon/settings.h"
#include "server/engine/engine.h"

/* The fake device: a queue of `room` places that records what it got. */
typedef struct {
  int room;       /* places left; 0: the queue is full */
  int submitted;  /* jobs taken */
  rt_job_t *last; /* the last job taken */
  unsigned depth; /* what queue_depth reports */
} fake_queue_t;

static int fake_submit(rt_dispatch_t *d, rt_job_t *job) {
  fake_queue_t *q = d->data;
  if (q->room == 0)
    return -1;
  q->room--;
  q->submitted++;
  q->last = job;
  return 0;
}

static unsigned fake_depth(rt_dispatch_t *d) {
  return ((fake_queue_t *)d->data)->depth;
}

typedef struct {
  rt_config_t cfg;
  rt_stats_t stats;
  fake_queue_t q;
  rt_dispatch_t d;
  rt_request_t req; /* what the next frame brings beside its bytes */
} env_t;

static void env_init(env_t *e) {
  memset(e, 0, sizeof(*e));
  rt_config_default(&e->cfg);
  rt_config_derive(&e->cfg);
  e->q.room = 4;
  e->d = (rt_dispatch_t){.cfg = &e->cfg,
                         .stats = &e->stats,
                         .device_name = "fake device",
                         .connections = 3,
                         .submit = fake_submit,
                         .queue_depth = fake_depth,
                         .data = &e->q};
  e->req = (rt_request_t){.fd = -1};
}

/* Dispatches one frame of type with meta and data. */
static void dispatch(env_t *e, unsigned type, uint32_t id, const void *meta,
                     size_t meta_len, const void *data, size_t data_len,
                     rt_answer_t *a) {
  rt_frame_header_t h = {RT_PROTOCOL_VERSION, (uint16_t)type, id,
                         (uint32_t)meta_len, data_len};
  memset(a, 0, sizeof(*a));
  a->job.owner = a;
  rt_dispatch_frame(&e->d, &e->req, &h, meta, data, a);
}

/* The answer's header, checked to be well formed, and its meta. */
static const uint8_t *answer_meta(const rt_answer_t *a, unsigned type,
                                  uint32_t id, rt_frame_header_t *h) {
  assert_true(a->ready);
  assert_non_null(a->enc.head);
  assert_int_equal(rt_frame_header_read(a->enc.head, h, NULL), RT_EOK);
  assert_int_equal(h->type, type);
  assert_int_equal(h->request_id, id);
  assert_int_equal(a->enc.head_len, RT_FRAME_HEADER_SIZE + h->meta_len);
  return a->enc.head + RT_FRAME_HEADER_SIZE;
}

/* The answer is an Error of code whose message holds `says`. */
static void expect_error(const rt_answer_t *a, uint32_t id, const char *code,
                         const char *says) {
  rt_frame_header_t h;
  const uint8_t *meta = answer_meta(a, RT_MSG_ERROR, id, &h);
  Raytree__Error *e = raytree__error__unpack(NULL, h.meta_len, meta);
  assert_non_null(e);
  assert_string_equal(e->code, code);
  if (strstr(e->message, says) == NULL)
    fail_msg("error message \"%s\" lacks \"%s\"", e->message, says);
  raytree__error__free_unpacked(e, NULL);
}

static uint64_t counter(const env_t *e, rt_stat_id_t id) {
  return e->stats.counter[id];
}

static const float two_rays[12] = {0, 0, 0, 1, 2, 3, 1, 0, 0, 0, -1, 0.5f};

static void test_build_queued_then_answered(void **state) {
  (void)state;
  env_t e;
  env_init(&e);
  rt_answer_t a;
  static const uint8_t meta[] = {0x08, 0x02, 0x12, 0x02, 0x08, 0x01};
  dispatch(&e, RT_MSG_BUILD_REQUEST, 7, meta, sizeof(meta), two_rays, 48, &a);
  assert_true(a.queued);
  assert_false(a.ready);
  assert_int_equal(e.q.submitted, 1);
  assert_ptr_equal(e.q.last, &a.job);
  assert_int_equal(a.job.batch.n, 2);
  assert_ptr_equal(a.job.batch.origins, two_rays);
  assert_ptr_equal(a.job.batch.directions, two_rays + 6);
  assert_int_equal(a.job.opt.leaf_size, 1);
  /* The device's part, done here by the reference builder. */
  rt_error_t err;
  a.job.rc = rt_reference_build(&a.job.batch, &a.job.opt, &a.job.tree, &err);
  assert_int_equal(a.job.rc, RT_EOK);
  rt_dispatch_job_done(&e.d, &a, 0.001);
  rt_frame_header_t h;
  const uint8_t *m = answer_meta(&a, RT_MSG_BUILD_RESPONSE, 7, &h);
  Raytree__BuildResponse *r =
      raytree__build_response__unpack(NULL, h.meta_len, m);
  assert_non_null(r);
  assert_int_equal(r->n_rays, 2);
  assert_int_equal(r->n_valid, 2);
  assert_int_equal(h.data_len, a.enc.data_len);
  raytree__build_response__free_unpacked(r, NULL);
  assert_int_equal(counter(&e, RT_STAT_requests), 1);
  assert_int_equal(counter(&e, RT_STAT_builds), 1);
  assert_int_equal(counter(&e, RT_STAT_rays), 2);
  assert_int_equal(counter(&e, RT_STAT_errors), 0);
  rt_answer_free(&a);
}

/* The reproductions of an attack: the option's value is in the
 * message (read before the message is freed; ASan catches the old read). */
static void test_build_bad_enums(void **state) {
  (void)state;
  env_t e;
  env_init(&e);
  rt_answer_t a;
  static const uint8_t uv[] = {0x08, 0x02, 0x12, 0x02, 0x18, 0x02};
  dispatch(&e, RT_MSG_BUILD_REQUEST, 1, uv, sizeof(uv), two_rays, 48, &a);
  expect_error(&a, 1, "INVALID_ARGUMENT",
               "uv_bounds must be UV_TIGHT (0) or UV_FULL (1), got 2");
  rt_answer_free(&a);
  static const uint8_t inv[] = {0x08, 0x02, 0x12, 0x02, 0x20, 0x07};
  dispatch(&e, RT_MSG_BUILD_REQUEST, 2, inv, sizeof(inv), two_rays, 48, &a);
  expect_error(&a, 2, "INVALID_ARGUMENT", "got 7");
  rt_answer_free(&a);
  assert_int_equal(counter(&e, RT_STAT_error_invalid_argument), 2);
  assert_int_equal(e.q.submitted, 0);
}

/* docs/PROTOCOL.md section 4.1: n_rays, then the data size, then the
 * options; the first failure answers. */
static void test_build_check_order(void **state) {
  (void)state;
  env_t e;
  env_init(&e);
  e.cfg.max_rays = 1;
  rt_answer_t a;
  /* Two rays over --max-rays 1, and a bad uv_bounds: TOO_LARGE. */
  static const uint8_t both[] = {0x08, 0x02, 0x12, 0x02, 0x18, 0x02};
  dispatch(&e, RT_MSG_BUILD_REQUEST, 3, both, sizeof(both), two_rays, 48, &a);
  expect_error(&a, 3, "TOO_LARGE", "at most 1 (--max-rays)");
  rt_answer_free(&a);
  assert_int_equal(counter(&e, RT_STAT_limit_rays), 1);
  e.cfg.max_rays = 10;
  /* A short data section and a bad option: the data section is named. */
  dispatch(&e, RT_MSG_BUILD_REQUEST, 4, both, sizeof(both), two_rays, 47, &a);
  expect_error(&a, 4, "INVALID_ARGUMENT", "it holds 47");
  rt_answer_free(&a);
  /* A meta that does not decode. */
  dispatch(&e, RT_MSG_BUILD_REQUEST, 5, "\xff\xff\xff", 3, NULL, 0, &a);
  expect_error(&a, 5, "PROTOCOL", "cannot decode the BuildRequest");
  rt_answer_free(&a);
  assert_int_equal(counter(&e, RT_STAT_error_protocol), 1);
  assert_int_equal(counter(&e, RT_STAT_errors), 3);
}

/* A request meta of more than RT_MAX_META_FIELDS fields, nested ones
 * counted, is refused before protobuf-c allocates for each of them; one
 * with fewer unknown fields still decodes (later versions may add some). */
static void test_meta_fields_bounded(void **state) {
  (void)state;
  env_t e;
  env_init(&e);
  /* n_rays = 2, then unknown varint fields 100 = 1 (3 bytes each). */
  enum { MAX_EXTRA = RT_MAX_META_FIELDS + 8 };
  uint8_t meta[2 + 3 * MAX_EXTRA], nested[5 + 3 * MAX_EXTRA];
  meta[0] = 0x08, meta[1] = 0x02;
  for (int i = 0; i < MAX_EXTRA; i++)
    memcpy(meta + 2 + 3 * i, "\xa0\x06\x01", 3);
  rt_answer_t a;
  size_t few = 2 + 3 * (RT_MAX_META_FIELDS - 1);
  dispatch(&e, RT_MSG_BUILD_REQUEST, 1, meta, few, two_rays, 48, &a);
  assert_true(a.queued);
  rt_dispatch_job_cancelled(&e.d, &a);
  rt_answer_free(&a);
  dispatch(&e, RT_MSG_BUILD_REQUEST, 2, meta, sizeof(meta), two_rays, 48, &a);
  expect_error(&a, 2, "PROTOCOL", "more than 256 fields");
  rt_answer_free(&a);
  /* The same fields inside Options (field 2, a nested message). */
  size_t inner = 3 * MAX_EXTRA;
  nested[0] = 0x08, nested[1] = 0x02, nested[2] = 0x12;
  nested[3] = (uint8_t)(0x80 | (inner & 0x7f));
  uint8_t *at = nested + 4;
  *at++ = (uint8_t)(inner >> 7);
  memcpy(at, meta + 2, inner);
  dispatch(&e, RT_MSG_BUILD_REQUEST, 3, nested, (size_t)(at - nested) + inner,
           two_rays, 48, &a);
  expect_error(&a, 3, "PROTOCOL", "BuildRequest meta holds more than");
  rt_answer_free(&a);
  dispatch(&e, RT_MSG_REGISTER_REGION, 4, meta + 2, 3 * MAX_EXTRA, NULL, 0, &a);
  expect_error(&a, 4, "PROTOCOL", "RegisterRegion meta holds more than");
  rt_answer_free(&a);
  assert_int_equal(e.q.submitted, 1);
}

static void test_build_busy_and_shutting_down(void **state) {
  (void)state;
  env_t e;
  env_init(&e);
  e.q.room = 0;
  rt_answer_t a;
  static const uint8_t meta[] = {0x08, 0x02};
  dispatch(&e, RT_MSG_BUILD_REQUEST, 9, meta, 2, two_rays, 48, &a);
  expect_error(&a, 9, "BUSY", "--queue-depth");
  rt_answer_free(&a);
  assert_int_equal(counter(&e, RT_STAT_limit_queue), 1);
  assert_int_equal(counter(&e, RT_STAT_error_busy), 1);
  e.q.room = 1;
  e.d.stopping = 1;
  dispatch(&e, RT_MSG_BUILD_REQUEST, 10, meta, 2, two_rays, 48, &a);
  expect_error(&a, 10, "SHUTTING_DOWN", "another daemon");
  rt_answer_free(&a);
  assert_int_equal(e.q.submitted, 0);
  assert_int_equal(counter(&e, RT_STAT_error_shutting_down), 1);
}

/* A failed build answers its error; out of memory has its own counter. */
static void test_build_failures_counted_by_code(void **state) {
  (void)state;
  env_t e;
  env_init(&e);
  static const uint8_t meta[] = {0x08, 0x02};
  const rt_code_t codes[] = {RT_EOUT_OF_MEMORY, RT_EDEVICE_ERROR,
                             RT_EINVALID_RAY};
  const char *names[] = {"OUT_OF_MEMORY", "DEVICE_ERROR", "INVALID_RAY"};
  for (int i = 0; i < 3; i++) {
    rt_answer_t a;
    dispatch(&e, RT_MSG_BUILD_REQUEST, 20 + i, meta, 2, two_rays, 48, &a);
    assert_true(a.queued);
    a.job.rc = rt_set_error(&a.job.err, codes[i], "failed on purpose %d", i);
    rt_dispatch_job_done(&e.d, &a, 0);
    expect_error(&a, 20 + i, names[i], "failed on purpose");
    rt_answer_free(&a);
  }
  assert_int_equal(counter(&e, RT_STAT_error_out_of_memory), 1);
  assert_int_equal(counter(&e, RT_STAT_error_device), 1);
  assert_int_equal(counter(&e, RT_STAT_error_invalid_ray), 1);
  assert_int_equal(counter(&e, RT_STAT_errors), 3);
  assert_int_equal(counter(&e, RT_STAT_builds), 0);
}

static void test_ping_echoes_meta(void **state) {
  (void)state;
  env_t e;
  env_init(&e);
  rt_answer_t a;
  static const uint8_t hello[] = {0x0a, 0x05, 'h', 'e', 'l', 'l', 'o'};
  dispatch(&e, RT_MSG_PING, 2, hello, sizeof(hello), "xyz", 3, &a);
  rt_frame_header_t h;
  const uint8_t *m = answer_meta(&a, RT_MSG_PONG, 2, &h);
  assert_int_equal(h.meta_len, sizeof(hello));
  assert_int_equal(h.data_len, 0);
  assert_memory_equal(m, hello, sizeof(hello));
  rt_answer_free(&a);
}

/* Info's limits: the settings marked for it, in the list's order, then
 * the contract's fixed limits (docs/PROTOCOL.md section 6.2). */
static void test_info_limits_in_order(void **state) {
  (void)state;
  env_t e;
  env_init(&e);
  e.cfg.max_rays = 1000;
  e.cfg.idle_timeout = 2.5;
  rt_answer_t a;
  dispatch(&e, RT_MSG_INFO_REQUEST, 4, NULL, 0, NULL, 0, &a);
  rt_frame_header_t h;
  const uint8_t *m = answer_meta(&a, RT_MSG_INFO, 4, &h);
  Raytree__Info *info = raytree__info__unpack(NULL, h.meta_len, m);
  assert_non_null(info);
  assert_string_equal(info->device_name, "fake device");
  assert_string_equal(info->device_type, "CPU");
  const char *names[] = {
      "max_rays",     "max_frame_bytes",   "max_connections",
      "queue_depth",  "idle_timeout_ms",   "slow_timeout_ms",
      "max_inflight", "max_queued_output", "max_buffered_bytes"};
  size_t n = sizeof(names) / sizeof(*names);
  assert_true(info->n_limits >= n + 4);
  for (size_t i = 0; i < n; i++)
    assert_string_equal(info->limits[i]->name, names[i]);
  assert_int_equal(info->limits[0]->value, 1000);
  assert_int_equal(info->limits[4]->value, 2500);
  /* The C client's rt_info_t has a field for each, in the same order. */
  static const char *const client_names[] = {
#define XX(name) #name,
      RT_INFO_LIMIT_MAP(XX)
#undef XX
  };
  assert_int_equal(info->n_limits,
                   sizeof(client_names) / sizeof(*client_names));
  for (size_t i = 0; i < info->n_limits; i++)
    assert_string_equal(info->limits[i]->name, client_names[i]);
  size_t last = info->n_limits;
  assert_string_equal(info->limits[last - 4]->name, "max_meta_bytes");
  assert_string_equal(info->limits[last - 3]->name, "max_meta_fields");
  assert_int_equal(info->limits[last - 3]->value, RT_MAX_META_FIELDS);
  assert_string_equal(info->limits[last - 2]->name, "max_leaf_size");
  assert_string_equal(info->limits[last - 1]->name, "max_depth");
  assert_int_equal(info->limits[last - 1]->value, RT_MAX_DEPTH);
  raytree__info__free_unpacked(info, NULL);
  rt_answer_free(&a);
}

static void test_stats_reports_counters(void **state) {
  (void)state;
  env_t e;
  env_init(&e);
  e.q.depth = 5;
  e.stats.counter[RT_STAT_error_out_of_memory] = 11;
  rt_answer_t a;
  dispatch(&e, RT_MSG_STATS_REQUEST, 6, NULL, 0, NULL, 0, &a);
  rt_frame_header_t h;
  const uint8_t *m = answer_meta(&a, RT_MSG_STATS, 6, &h);
  Raytree__Stats *st = raytree__stats__unpack(NULL, h.meta_len, m);
  assert_non_null(st);
  assert_int_equal(st->queue_depth, 5);
  assert_int_equal(st->connections, 3);
  assert_int_equal(st->n_counters, RT_STAT_COUNT);
  int seen = 0;
  for (size_t i = 0; i < st->n_counters; i++) {
    if (!strcmp(st->counters[i]->name, "error_out_of_memory")) {
      assert_int_equal(st->counters[i]->value, 11);
      seen = 1;
    }
    if (!strcmp(st->counters[i]->name, "requests"))
      assert_int_equal(st->counters[i]->value, 1); /* this one */
  }
  assert_true(seen);
  raytree__stats__free_unpacked(st, NULL);
  rt_answer_free(&a);
}

static void test_unknown_type_refused(void **state) {
  (void)state;
  env_t e;
  env_init(&e);
  rt_answer_t a;
  dispatch(&e, RT_MSG_BUILD_RESPONSE, 8, NULL, 0, NULL, 0, &a);
  expect_error(&a, 8, "PROTOCOL", "frame type 2 (BUILD_RESPONSE)");
  rt_answer_free(&a);
  dispatch(&e, 77, 9, NULL, 0, NULL, 0, &a);
  expect_error(&a, 9, "PROTOCOL", "frame type 77 (UNKNOWN)");
  /* The refusal names every request type of RT_MSG_MAP, and no answer. */
  expect_error(&a, 9, "PROTOCOL",
               "send one of BUILD_REQUEST (1), INFO_REQUEST (4), "
               "STATS_REQUEST (6), PING (8), REGISTER_REGION (16), "
               "UNREGISTER_REGION (18), BUILD_SHM_REQUEST (19)");
  rt_answer_free(&a);
  assert_int_equal(counter(&e, RT_STAT_error_protocol), 2);
  assert_int_equal(counter(&e, RT_STAT_requests), 2);
}

/* A descriptor that the daemon was handed is closed: fcntl fails. */
static int is_closed(int fd) {
  return fcntl(fd, F_GETFD) < 0 && errno == EBADF;
}

/* Every descriptor that comes with a frame is closed, whatever becomes of
 * the frame: with a Ping (refused), with a registration on TCP or of
 * something that is not a memfd. */
static void test_descriptors_always_closed(void **state) {
  (void)state;
  env_t e;
  env_init(&e);
  uint64_t held = 0;
  rt_regions_t regions = {.buffered = &held};
  e.req.regions = &regions;
  rt_answer_t a;
  int p[2];
  assert_int_equal(pipe(p), 0);
  e.req.fd = p[0], e.req.n_fds = 1, e.req.is_unix = 1;
  dispatch(&e, RT_MSG_PING, 3, NULL, 0, NULL, 0, &a);
  expect_error(&a, 3, "INVALID_ARGUMENT", "came with a PING frame");
  assert_true(is_closed(p[0]));
  rt_answer_free(&a);
  e.req.fd = p[1], e.req.n_fds = 1, e.req.is_unix = 0;
  dispatch(&e, RT_MSG_REGISTER_REGION, 4, NULL, 0, NULL, 0, &a);
  expect_error(&a, 4, "INVALID_ARGUMENT", "only on the Unix socket");
  assert_true(is_closed(p[1]));
  rt_answer_free(&a);
  assert_int_equal(pipe(p), 0);
  close(p[1]);
  e.req.fd = p[0], e.req.n_fds = 1, e.req.is_unix = 1;
  dispatch(&e, RT_MSG_REGISTER_REGION, 5, NULL, 0, NULL, 0, &a);
  expect_error(&a, 5, "INVALID_ARGUMENT", "not a sealable memfd");
  assert_true(is_closed(p[0]));
  rt_answer_free(&a);
  assert_int_equal(held, 0);
  rt_regions_clear(&regions);
}

/* A memfd the daemon could not keep (its dup failed at the open-file
 * limit) is the daemon's state, not the client's fault: BUSY, which a
 * client retries, naming the limit; never "not a sealable memfd". */
static void test_descriptor_not_kept_is_busy(void **state) {
  (void)state;
  env_t e;
  env_init(&e);
  uint64_t held = 0;
  rt_regions_t regions = {.buffered = &held};
  e.req.regions = &regions;
  e.req.fd = -1, e.req.fd_errno = EMFILE, e.req.n_fds = 1, e.req.is_unix = 1;
  rt_answer_t a;
  dispatch(&e, RT_MSG_REGISTER_REGION, 6, NULL, 0, NULL, 0, &a);
  expect_error(&a, 6, "BUSY", "out of file descriptors");
  expect_error(&a, 6, "BUSY", "LimitNOFILE");
  rt_answer_free(&a);
  assert_int_equal(counter(&e, RT_STAT_error_busy), 1);
  assert_int_equal(counter(&e, RT_STAT_error_invalid_argument), 0);
  rt_regions_clear(&regions);
}

/* Runs a's queued shared-memory build as the engine would, perm placed
 * where perm_place says once the tree's counts are known, and checks the
 * answer: a BUILD_SHM_RESPONSE of `region` whose perm lies in the output
 * area (from out_offset in the mapping m) and equals the reference's. */
static void build_in_region(env_t *e, rt_answer_t *a, const uint8_t *m,
                            uint32_t region, uint64_t out_offset) {
  rt_tree_t ref;
  rt_error_t err;
  assert_int_equal(rt_reference_build(&a->job.batch, &a->job.opt, &ref, &err),
                   RT_EOK);
  assert_int_equal(
      rt_reference_build(&a->job.batch, &a->job.opt, &a->job.tree, &err),
      RT_EOK);
  uint32_t *perm = a->job.tree.perm;
  a->job.tree.perm = NULL;
  uint32_t *into = a->job.perm_place(a->job.perm_ctx, &a->job.tree);
  assert_ptr_equal(into, a->job.perm_into);
  memcpy(into, perm, 4 * (size_t)a->job.tree.n_valid);
  free(perm);
  a->job.tree.perm = into;
  a->job.rc = RT_EOK;
  rt_dispatch_job_done(&e->d, a, 0.001);
  rt_frame_header_t h;
  const uint8_t *meta = answer_meta(a, RT_MSG_BUILD_SHM_RESPONSE, 2, &h);
  assert_int_equal(h.data_len, 0);
  Raytree__BuildResponse *b =
      raytree__build_response__unpack(NULL, h.meta_len, meta);
  assert_non_null(b);
  assert_true(b->has_region && b->region == region);
  for (size_t i = 0; i < b->n_arrays; i++)
    if (!strcmp(b->arrays[i]->name, "perm")) {
      assert_true(b->arrays[i]->offset >= out_offset);
      assert_memory_equal(m + b->arrays[i]->offset, ref.perm, 4 * ref.n_valid);
    }
  raytree__build_response__free_unpacked(b, NULL);
  rt_tree_free(&ref);
}

/* A registered region's build reads its rays in place and writes the
 * tree into the output area, arrays where the answer says; the mapping
 * counts against the budget until it is unregistered. */
static void test_shm_build_into_region(void **state) {
  (void)state;
  env_t e;
  env_init(&e);
  uint64_t held = 0;
  rt_regions_t regions = {.buffered = &held};
  e.req.regions = &regions;
  e.req.is_unix = 1;
  size_t size = 1 << 16, n = 500;
  int fd = memfd_create("t", MFD_ALLOW_SEALING);
  assert_int_equal(ftruncate(fd, (off_t)size), 0);
  assert_int_equal(fcntl(fd, F_ADD_SEALS, F_SEAL_SHRINK), 0);
  float *m = mmap(NULL, size, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
  for (size_t i = 0; i < 3 * n; i++)
    m[i] = 0.01f * (float)(i % 13), m[3 * n + i] = i % 3 ? 0.5f : -1.0f;
  rt_answer_t a;
  e.req.fd = fd, e.req.n_fds = 1;
  dispatch(&e, RT_MSG_REGISTER_REGION, 1, NULL, 0, NULL, 0, &a);
  rt_frame_header_t h;
  const uint8_t *meta = answer_meta(&a, RT_MSG_REGION, 1, &h);
  Raytree__Region *r = raytree__region__unpack(NULL, h.meta_len, meta);
  assert_non_null(r);
  assert_int_equal(r->size, size);
  assert_int_equal(held, size);
  assert_true(is_closed(fd)); /* the mapping is enough */
  rt_answer_free(&a);
  Raytree__ShmBuildRequest q = RAYTREE__SHM_BUILD_REQUEST__INIT;
  q.region = r->region, q.n_rays = (uint32_t)n, q.origins_offset = 0;
  q.directions_offset = 12 * n, q.out_offset = 24 * n;
  q.out_size = size - 24 * n;
  uint8_t req[64];
  size_t len = raytree__shm_build_request__pack(&q, req);
  e.req.n_fds = 0;
  dispatch(&e, RT_MSG_BUILD_SHM_REQUEST, 2, req, len, NULL, 0, &a);
  assert_true(a.queued);
  /* In place, no copy: the batch is the daemon's mapping of the file. */
  float keep = m[1];
  m[1] = 42.0f;
  assert_true(a.job.batch.origins[1] == 42.0f);
  m[1] = keep;
  assert_true(a.job.batch.directions[0] == m[3 * n]);
  build_in_region(&e, &a, (const uint8_t *)m, r->region, q.out_offset);
  /* Unregistered while the answer still holds it: unmapped when it goes. */
  Raytree__UnregisterRegion u = RAYTREE__UNREGISTER_REGION__INIT;
  u.region = r->region;
  len = raytree__unregister_region__pack(&u, req);
  rt_answer_t a2;
  dispatch(&e, RT_MSG_UNREGISTER_REGION, 3, req, len, NULL, 0, &a2);
  answer_meta(&a2, RT_MSG_REGION, 3, &h);
  assert_int_equal(held, size);
  rt_answer_free(&a);
  assert_int_equal(held, 0);
  rt_answer_free(&a2);
  raytree__region__free_unpacked(r, NULL);
  munmap(m, size);
  rt_regions_clear(&regions);
}

/* Registers a sealed memfd of size bytes on e; its region id. */
static uint32_t register_memfd(env_t *e, size_t size) {
  int fd = memfd_create("t", MFD_ALLOW_SEALING);
  assert_int_equal(ftruncate(fd, (off_t)size), 0);
  assert_int_equal(fcntl(fd, F_ADD_SEALS, F_SEAL_SHRINK), 0);
  rt_answer_t a;
  e->req.fd = fd, e->req.n_fds = 1;
  dispatch(e, RT_MSG_REGISTER_REGION, 1, NULL, 0, NULL, 0, &a);
  e->req.n_fds = 0;
  rt_frame_header_t h;
  const uint8_t *meta = answer_meta(&a, RT_MSG_REGION, 1, &h);
  Raytree__Region *r = raytree__region__unpack(NULL, h.meta_len, meta);
  assert_non_null(r);
  uint32_t id = r->region;
  raytree__region__free_unpacked(r, NULL);
  rt_answer_free(&a);
  return id;
}

/* Review fault 5: a shared-memory build is sized against
 * --max-output-bytes by its answer (a meta message), not by the inline
 * answer it does not send; an output area too small for any tree of its
 * rays is refused before the build is queued. */
static void test_shm_build_sizes(void **state) {
  (void)state;
  env_t e;
  env_init(&e);
  uint64_t held = 0;
  rt_regions_t regions = {.buffered = &held};
  e.req.regions = &regions;
  e.req.is_unix = 1;
  uint32_t n = 5000;
  size_t size = 1 << 20;
  uint32_t id = register_memfd(&e, size);
  e.cfg.max_output_bytes = 100000; /* below the inline answer of n rays */
  e.d.output_held = 1;
  assert_true(rt_build_answer_bytes(n, &(rt_options_t){.leaf_size = 1}) >
              e.cfg.max_output_bytes);
  Raytree__ShmBuildRequest q = RAYTREE__SHM_BUILD_REQUEST__INIT;
  q.region = id, q.n_rays = n, q.origins_offset = 0;
  q.directions_offset = 12 * n, q.out_offset = 24 * n;
  q.out_size = size - 24 * n;
  uint8_t req[64];
  size_t len = raytree__shm_build_request__pack(&q, req);
  rt_answer_t a;
  dispatch(&e, RT_MSG_BUILD_SHM_REQUEST, 2, req, len, NULL, 0, &a);
  if (!a.queued)
    fail_msg("a shared-memory build was refused by the inline answer's "
             "size against --max-output-bytes");
  assert_true(a.est_out <= 8192);
  assert_int_equal(counter(&e, RT_STAT_limit_output), 0);
  rt_answer_t tiny;
  q.out_size = 8;
  len = raytree__shm_build_request__pack(&q, req);
  dispatch(&e, RT_MSG_BUILD_SHM_REQUEST, 3, req, len, NULL, 0, &tiny);
  expect_error(&tiny, 3, "INVALID_ARGUMENT", "out_size 8 cannot hold");
  assert_int_equal(e.q.submitted, 1); /* refused before the device */
  rt_answer_free(&tiny);
  a.job.rc = RT_EDEVICE_ERROR; /* the queued one, ended unbuilt */
  rt_set_error(&a.job.err, RT_EDEVICE_ERROR, "test");
  rt_dispatch_job_done(&e.d, &a, 0.001);
  rt_answer_free(&a);
  rt_regions_clear(&regions);
  assert_int_equal(held, 0);
}

int main(void) {
  const struct CMUnitTest tests[] = {
      cmocka_unit_test(test_build_queued_then_answered),
      cmocka_unit_test(test_build_bad_enums),
      cmocka_unit_test(test_build_check_order),
      cmocka_unit_test(test_meta_fields_bounded),
      cmocka_unit_test(test_build_busy_and_shutting_down),
      cmocka_unit_test(test_build_failures_counted_by_code),
      cmocka_unit_test(test_ping_echoes_meta),
      cmocka_unit_test(test_info_limits_in_order),
      cmocka_unit_test(test_stats_reports_counters),
      cmocka_unit_test(test_unknown_type_refused),
      cmocka_unit_test(test_descriptors_always_closed),
      cmocka_unit_test(test_descriptor_not_kept_is_busy),
      cmocka_unit_test(test_shm_build_into_region),
      cmocka_unit_test(test_shm_build_sizes),
  };
  return cmocka_run_group_tests(tests, NULL, NULL);
}
