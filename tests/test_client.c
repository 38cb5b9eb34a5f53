/* Unit tests of the C client (client/lib/client.c) against a fake daemon:
 * a Unix socket in a fresh temporary directory, served by a thread that
 * answers from a script. It shows that every call is bounded by its
 * timeout, that a stale or foreign answer is never returned (request ids
 * are checked, and a connection broken mid-frame refuses later calls),
 * that err is cleared on success and that hostile lengths are refused
 * without waiting or allocating for them. */
#include <poll.h>
#include <pthread.h>
#include <setjmp.h>
#include <signal.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

#include <cmocka.h>

#include "proto/codec.h"
#include "proto/frame.h"
#include "proto/util.h"
#include "raytree/client.h"
#include "raytree/version.h"
#include "tests/support/daemon.h"
#include "tests/support/fake.h"

/* --- the fake daemon's side ------------------------------------------- */

/* Reads one request whole; its header goes to *h. */
static int read_request(int fd, rt_frame_header_t *h) {
  uint8_t hdr[RT_FRAME_HEADER_SIZE];
  rt_error_t err;
  if (rt_raw_read_exact(fd, hdr, sizeof(hdr)) < 0 ||
      rt_frame_header_read(hdr, h, &err) != RT_EOK)
    return -1;
  uint64_t left = h->meta_len + h->data_len;
  char buf[4096];
  while (left > 0) {
    size_t n = left < sizeof(buf) ? (size_t)left : sizeof(buf);
    if (rt_raw_read_exact(fd, buf, n) < 0)
      return -1;
    left -= n;
  }
  return 0;
}

/* A fake daemon writes what it can: a client that hung up is a case. */
static void write_n(int fd, const void *buf, size_t n) {
  (void)rt_raw_write(fd, buf, n);
}

static void send_encoded(int fd, rt_encoded_t *e) {
  write_n(fd, e->head, e->head_len);
  for (int i = 0; i < e->n_parts; i++)
    write_n(fd, e->part[i].base, e->part[i].len);
  rt_encoded_free(e);
}

static void send_pong(int fd, uint32_t id) {
  rt_encoded_t e;
  assert_int_equal(rt_proto_encode_pong(NULL, 0, id, &e), RT_EOK);
  send_encoded(fd, &e);
}

static void send_error(int fd, rt_code_t code, const char *msg, uint32_t id) {
  rt_encoded_t e;
  assert_int_equal(rt_proto_encode_error(code, msg, id, &e), RT_EOK);
  send_encoded(fd, &e);
}

/* The arrays of a small tree the fakes send: the six roots and up to two
 * children, four rays at most. */
typedef struct {
  uint32_t perm[4], first[8], count[8], child_first[8], leaves[2];
  uint8_t child_count[8], level[8];
  uint64_t cell[8];
  rt_tree_t t;
} small_tree_t;

/* Six roots, root `face` holding rays 0 .. n - 1 in the order of perm, one
 * leaf (none for 0 rays). */
static void small_tree_roots(small_tree_t *s, uint32_t n, unsigned face,
                             const uint32_t *perm) {
  memset(s, 0, sizeof(*s));
  for (unsigned f = 0; f < 6; f++) {
    s->first[f] = f > face ? n : 0;
    s->count[f] = f == face ? n : 0;
    s->cell[f] = f;
  }
  if (n > 0)
    memcpy(s->perm, perm, n * sizeof(*perm));
  s->leaves[0] = face;
  rt_tree_t *t = &s->t;
  t->n_rays = t->n_valid = n;
  t->perm = s->perm;
  t->n_nodes = 6;
  t->first = s->first;
  t->count = s->count;
  t->child_first = s->child_first;
  t->child_count = s->child_count;
  t->level = s->level;
  t->cell = s->cell;
  t->n_leaves = n ? 1 : 0;
  t->leaves = n ? s->leaves : NULL;
}

/* The answer to a build of 0 rays: the six empty roots, no leaves, an
 * empty perm (docs/PROTOCOL.md section 10.2). */
static void send_empty_tree(int fd, uint32_t id) {
  small_tree_t s;
  small_tree_roots(&s, 0, 0, NULL);
  rt_tree_t t = s.t;
  rt_encoded_t e;
  rt_error_t err;
  assert_int_equal(rt_proto_encode_tree(&t, id, 0.001, &e, &err), RT_EOK);
  send_encoded(fd, &e);
}

/* A bare header, as a hostile or broken daemon might send one. */
static void send_header(int fd, unsigned type, uint32_t id, uint32_t meta_len,
                        uint64_t data_len) {
  uint8_t hdr[RT_FRAME_HEADER_SIZE];
  rt_frame_header_t h = {RT_PROTOCOL_VERSION, (uint16_t)type, id, meta_len,
                         data_len};
  rt_frame_header_write(hdr, &h);
  write_n(fd, hdr, sizeof(hdr));
}

/* Waits until the client hangs up. */
static void wait_hangup(int fd) {
  char b;
  while (read(fd, &b, 1) > 0)
    ;
}

/* --- scripts and their tests ------------------------------------------ */

/* Reads a ping and answers it late: after the client gave up. */
static void serve_late(int fd) {
  rt_frame_header_t h;
  if (read_request(fd, &h) < 0)
    return;
  usleep(500000);
  send_pong(fd, h.request_id);
  wait_hangup(fd);
}

static void test_timeout_then_refuse_stale(void **state) {
  (void)state;
  rt_fake_t f;
  rt_fake_start(&f, serve_late);
  rt_client_t *c = rt_fake_connect(&f, 30000);
  rt_client_set_timeout(c, 150);
  rt_error_t err;
  double t0 = rt_now_s();
  assert_int_equal(rt_client_ping(c, &err), RT_EIO);
  double waited = rt_now_s() - t0;
  assert_true(waited >= 0.14 && waited < 1.5); /* a shared, noisy machine */
  assert_non_null(strstr(err.msg, "within the 150 ms timeout"));
  usleep(600000); /* the late Pong is in the socket now */
  rt_client_set_timeout(c, 2000);
  assert_int_equal(rt_client_ping(c, &err), RT_EIO); /* not that Pong */
  assert_non_null(strstr(err.msg, "broke earlier"));
  rt_client_close(c);
  rt_fake_stop(&f);
}

/* Answers a ping with another request's id. */
static void serve_wrong_id(int fd) {
  rt_frame_header_t h;
  if (read_request(fd, &h) < 0)
    return;
  send_pong(fd, h.request_id + 1);
  send_pong(fd, h.request_id + 1); /* what a second call would read */
  wait_hangup(fd);
}

static void test_wrong_id_refused(void **state) {
  (void)state;
  rt_fake_t f;
  rt_fake_start(&f, serve_wrong_id);
  rt_client_t *c = rt_fake_connect(&f, 5000);
  rt_error_t err;
  assert_int_equal(rt_client_ping(c, &err), RT_EPROTOCOL);
  assert_non_null(strstr(err.msg, "answer to request 2 came where"));
  assert_int_equal(rt_client_ping(c, &err), RT_EIO);
  assert_non_null(strstr(err.msg, "broke earlier"));
  rt_client_close(c);
  rt_fake_stop(&f);
}

/* Hangs up in the middle of an answer. */
static void serve_half_frame(int fd) {
  rt_frame_header_t h;
  if (read_request(fd, &h) < 0)
    return;
  send_header(fd, RT_MSG_BUILD_RESPONSE, h.request_id, 100, 0);
  write_n(fd, "0123456789", 10);
  shutdown(fd, SHUT_WR);
  wait_hangup(fd);
}

static void test_mid_frame_breaks(void **state) {
  (void)state;
  rt_fake_t f;
  rt_fake_start(&f, serve_half_frame);
  rt_client_t *c = rt_fake_connect(&f, 5000);
  rt_error_t err;
  rt_options_t opt;
  rt_options_default(&opt);
  rt_batch_t b = {NULL, NULL, 0};
  rt_tree_t t;
  assert_int_equal(rt_client_build(c, &b, &opt, &t, &err), RT_EIO);
  assert_null(t.perm);
  assert_non_null(strstr(err.msg, "closed the connection"));
  assert_int_equal(rt_client_build(c, &b, &opt, &t, &err), RT_EIO);
  assert_non_null(strstr(err.msg, "broke earlier"));
  rt_client_close(c);
  rt_fake_stop(&f);
}

/* A refused build, then a good answer to each of three kinds. */
static void serve_refuse_then_answer(int fd) {
  rt_frame_header_t h;
  if (read_request(fd, &h) < 0)
    return;
  send_error(fd, RT_EINVALID_RAY, "ray 3 has a zero direction", h.request_id);
  if (read_request(fd, &h) < 0)
    return;
  send_empty_tree(fd, h.request_id);
  if (read_request(fd, &h) < 0)
    return;
  send_error(fd, RT_EBUSY, "the queue is full", h.request_id);
  if (read_request(fd, &h) < 0)
    return;
  send_pong(fd, h.request_id);
  wait_hangup(fd);
}

static void test_err_cleared_on_success(void **state) {
  (void)state;
  rt_fake_t f;
  rt_fake_start(&f, serve_refuse_then_answer);
  rt_client_t *c = rt_fake_connect(&f, 5000);
  rt_error_t err;
  rt_options_t opt;
  rt_options_default(&opt);
  rt_batch_t b = {NULL, NULL, 0};
  rt_tree_t t;
  assert_int_equal(rt_client_build(c, &b, &opt, &t, &err), RT_EINVALID_RAY);
  assert_int_equal(err.code, RT_EINVALID_RAY);
  /* The daemon's message alone: callers print the code themselves. */
  assert_string_equal(err.msg, "ray 3 has a zero direction");
  assert_int_equal(rt_client_build(c, &b, &opt, &t, &err), RT_EOK);
  assert_int_equal(err.code, RT_EOK);
  assert_string_equal(err.msg, "");
  assert_int_equal(t.n_rays, 0);
  assert_int_equal(t.n_valid, 0);
  rt_tree_free(&t);
  assert_int_equal(rt_client_ping(c, &err), RT_EBUSY);
  assert_int_equal(rt_client_ping(c, &err), RT_EOK); /* still usable */
  assert_int_equal(err.code, RT_EOK);
  rt_client_close(c);
  rt_fake_stop(&f);
}

/* A meta length far over the daemon's limit. */
static void serve_huge_meta(int fd) {
  rt_frame_header_t h;
  if (read_request(fd, &h) < 0)
    return;
  send_header(fd, RT_MSG_PONG, h.request_id, 0xffffffffu, 0);
  wait_hangup(fd);
}

/* A Pong claiming 2^60 bytes of data. */
static void serve_huge_data(int fd) {
  rt_frame_header_t h;
  if (read_request(fd, &h) < 0)
    return;
  send_header(fd, RT_MSG_PONG, h.request_id, 0, 1ull << 60);
  wait_hangup(fd);
}

/* A tree whose perm claims more elements than its data holds. */
static void serve_lying_tree(int fd) {
  rt_frame_header_t h;
  if (read_request(fd, &h) < 0)
    return;
  uint32_t perm[4] = {0, 1, 2, 3};
  rt_tree_t t = {0};
  t.n_rays = t.n_valid = 4;
  t.perm = perm;
  rt_encoded_t e;
  rt_error_t err;
  assert_int_equal(rt_proto_encode_tree(&t, h.request_id, 0, &e, &err), RT_EOK);
  /* Shrink the data section under the arrays' feet. */
  rt_frame_header_t eh;
  assert_int_equal(rt_frame_header_read(e.head, &eh, &err), RT_EOK);
  eh.data_len = 8;
  rt_frame_header_write(e.head, &eh);
  write_n(fd, e.head, e.head_len);
  write_n(fd, perm, 8);
  rt_encoded_free(&e);
  wait_hangup(fd);
}

/* The answer to another request: a tree of 0 rays for a build of 4. */
static void serve_wrong_size(int fd) {
  rt_frame_header_t h;
  if (read_request(fd, &h) < 0)
    return;
  send_empty_tree(fd, h.request_id);
  wait_hangup(fd);
}

static void expect_protocol_fast(rt_serve_fn serve, int build) {
  rt_fake_t f;
  rt_fake_start(&f, serve);
  rt_client_t *c = rt_fake_connect(&f, 5000);
  rt_error_t err;
  double t0 = rt_now_s();
  if (build) {
    uint32_t perm_rays[4 * 6] = {0};
    rt_batch_t b = {(const float *)perm_rays, (const float *)perm_rays, 4};
    rt_options_t opt;
    rt_options_default(&opt);
    rt_tree_t t;
    assert_int_equal(rt_client_build(c, &b, &opt, &t, &err), RT_EPROTOCOL);
    assert_null(t.perm);
  } else
    assert_int_equal(rt_client_ping(c, &err), RT_EPROTOCOL);
  assert_true(rt_now_s() - t0 < 2.0); /* refused, not waited on */
  assert_true(strstr(err.msg, "raytreed answer") ||
              strstr(err.msg, "outside") ||
              strstr(err.msg, "not the answer to that request"));
  assert_int_equal(rt_client_ping(c, &err), RT_EIO);
  rt_client_close(c);
  rt_fake_stop(&f);
}

static void test_hostile_lengths(void **state) {
  (void)state;
  expect_protocol_fast(serve_huge_meta, 0);
  expect_protocol_fast(serve_huge_data, 0);
  expect_protocol_fast(serve_lying_tree, 1);
  expect_protocol_fast(serve_wrong_size, 1);
}

/* Three pipelined builds of 0 rays, answered in order; an Info. */
static void serve_pipeline(int fd) {
  rt_frame_header_t h[3];
  for (int i = 0; i < 3; i++)
    if (read_request(fd, &h[i]) < 0)
      return;
  for (int i = 0; i < 3; i++)
    send_empty_tree(fd, h[i].request_id);
  rt_frame_header_t q;
  if (read_request(fd, &q) < 0)
    return;
  const rt_proto_named_t limits[] = {
      {"max_rays", 5000}, {"max_depth", 11}, {"a_limit_from_the_future", 7}};
  rt_proto_info_t info = {"Fake Device", 1, limits, 3};
  rt_encoded_t e;
  assert_int_equal(rt_proto_encode_info(&info, q.request_id, &e), RT_EOK);
  send_encoded(fd, &e);
  wait_hangup(fd);
}

static void test_pipeline_ids_and_info(void **state) {
  (void)state;
  rt_fake_t f;
  rt_fake_start(&f, serve_pipeline);
  rt_client_t *c = rt_fake_connect(&f, 5000);
  rt_error_t err;
  rt_options_t opt;
  rt_options_default(&opt);
  rt_batch_t b = {NULL, NULL, 0};
  rt_tree_t t;
  /* Nothing in flight: refused at once, nothing read. */
  assert_int_equal(rt_client_recv_build(c, NULL, &t, &err),
                   RT_EINVALID_ARGUMENT);
  uint32_t ids[3], got;
  for (int i = 0; i < 3; i++)
    assert_int_equal(rt_client_send_build(c, &b, &opt, &ids[i], &err), RT_EOK);
  assert_int_equal(rt_client_in_flight(c), 3);
  /* A blocking build now would get the first answer: refused, nothing
   * sent. */
  assert_int_equal(rt_client_build(c, &b, &opt, &t, &err),
                   RT_EINVALID_ARGUMENT);
  assert_int_equal(rt_client_in_flight(c), 3);
  rt_info_t info;
  assert_int_equal(rt_client_info(c, &info, &err), RT_EINVALID_ARGUMENT);
  struct pollfd p = {rt_client_fd(c), POLLIN, 0};
  assert_int_equal(poll(&p, 1, 5000), 1); /* the fd polls for answers */
  for (int i = 0; i < 3; i++) {
    assert_int_equal(rt_client_recv_build(c, &got, &t, &err), RT_EOK);
    assert_int_equal(got, ids[i]);
    rt_tree_free(&t);
  }
  assert_int_equal(rt_client_info(c, &info, &err), RT_EOK);
  assert_string_equal(info.device_name, "Fake Device");
  assert_string_equal(info.device_type, "GPU");
  assert_int_equal(info.max_rays, 5000);
  assert_int_equal(info.max_depth, 11);
  assert_int_equal(info.max_frame_bytes, 0); /* not reported */
  rt_client_close(c);
  rt_fake_stop(&f);
}

/* Refuses the connection itself, as a daemon over --max-connections does:
 * an Error with id 0, then it closes. */
static void serve_farewell(int fd) {
  send_error(fd, RT_EBUSY, "too many connections", 0);
  shutdown(fd, SHUT_WR);
  wait_hangup(fd);
}

static void test_farewell(void **state) {
  (void)state;
  rt_fake_t f;
  rt_fake_start(&f, serve_farewell);
  rt_client_t *c = rt_fake_connect(&f, 5000);
  rt_error_t err;
  assert_int_equal(rt_client_ping(c, &err), RT_EBUSY);
  assert_string_equal(err.msg, "too many connections");
  assert_int_equal(rt_client_ping(c, &err), RT_EIO);
  rt_client_close(c);
  rt_fake_stop(&f);
}

static void test_connect_fails_cleanly(void **state) {
  (void)state;
  rt_error_t err;
  rt_client_t *c = rt_client_connect("/nonexistent/raytree.sock", &err);
  assert_null(c);
  assert_int_equal(err.code, RT_EIO);
  assert_non_null(strstr(err.msg, "is raytreed running there?"));
  char longpath[200];
  memset(longpath, 'a', sizeof(longpath) - 1);
  longpath[sizeof(longpath) - 1] = '\0';
  assert_null(rt_client_connect(longpath, &err));
  assert_int_equal(err.code, RT_EINVALID_ARGUMENT);
}

/* The real daemon: its limits are reachable from C, a refusal's message is
 * the daemon's alone (no doubled code prefix), and err is clear after the
 * next good call. */
static void test_real_daemon_info_and_messages(void **state) {
  (void)state;
  rt_daemon_t d;
  assert_int_equal(rt_daemon_start(&d, NULL), 0);
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d.socket, &err);
  assert_non_null(c);
  rt_info_t info;
  assert_int_equal(rt_client_info(c, &info, &err), RT_EOK);
  assert_string_equal(info.version, RT_VERSION);
  assert_int_equal(info.protocol_version, RT_PROTOCOL_VERSION);
  assert_true(info.device_name[0] != '\0');
  assert_int_equal(info.max_rays, 1u << 24);
  assert_int_equal(info.max_depth, RT_MAX_DEPTH);
  assert_int_equal(info.max_leaf_size, RT_MAX_LEAF_SIZE);
  assert_true(info.max_frame_bytes >= 24ull * info.max_rays);
  float o[3 * 8] = {0}, dir[3 * 8];
  for (int i = 0; i < 3 * 8; i++)
    dir[i] = i % 3 == 2 ? 1.0f : 0.1f * (float)(i % 5);
  rt_batch_t b = {o, dir, 8};
  rt_options_t opt;
  rt_options_default(&opt);
  opt.leaf_size = 0;
  rt_tree_t t;
  assert_int_equal(rt_client_build(c, &b, &opt, &t, &err),
                   RT_EINVALID_ARGUMENT);
  assert_ptr_equal(strstr(err.msg, "leaf_size must be"), err.msg);
  rt_options_default(&opt);
  assert_int_equal(rt_client_build(c, &b, &opt, &t, &err), RT_EOK);
  assert_int_equal(err.code, RT_EOK);
  assert_int_equal(t.n_rays, 8);
  rt_tree_free(&t);
  rt_batch_t none = {NULL, NULL, 0}; /* 0 rays: a valid request */
  assert_int_equal(rt_client_build(c, &none, &opt, &t, &err), RT_EOK);
  assert_int_equal(t.n_rays, 0);
  rt_tree_free(&t);
  rt_client_close(c);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* --- options and leaf order ------------------------------------------ */

static int g_builds_seen; /* build requests the fake below received */

/* Answers pings, counts anything else without answering it. */
static void serve_count_builds(int fd) {
  rt_frame_header_t h;
  while (read_request(fd, &h) == 0) {
    if (h.type == RT_MSG_PING)
      send_pong(fd, h.request_id);
    else
      g_builds_seen++;
  }
}

/* An option out of range never goes out as some other option: it is
 * refused before a byte is sent, and the connection stays usable. */
static void test_options_checked_client_side(void **state) {
  (void)state;
  g_builds_seen = 0;
  rt_fake_t f;
  rt_fake_start(&f, serve_count_builds);
  rt_client_t *c = rt_fake_connect(&f, 5000);
  float rays[4 * 3] = {0};
  rt_batch_t b = {rays, rays, 4};
  /* Each case spoils one option (the switch below), named here. */
  const char *cases[] = {"leaf_order", "uv_bounds", "invalid",
                         "leaf_size",  "max_depth", "want"};
  for (size_t i = 0; i < sizeof(cases) / sizeof(cases[0]); i++) {
    rt_options_t opt;
    rt_options_default(&opt);
    switch (i) {
    case 0:
      opt.leaf_order = (rt_leaf_order_t)7;
      break;
    case 1:
      opt.uv_bounds = (rt_uv_bounds_t)9;
      break;
    case 2:
      opt.invalid = (rt_invalid_t)5;
      break;
    case 3:
      opt.leaf_size = 0;
      break;
    case 4:
      opt.max_depth = 99;
      break;
    default:
      opt.want = 0x40;
      break;
    }
    rt_error_t err;
    uint32_t id = 0;
    assert_int_equal(rt_client_send_build(c, &b, &opt, &id, &err),
                     RT_EINVALID_ARGUMENT);
    assert_int_equal(err.code, RT_EINVALID_ARGUMENT);
    if (strstr(err.msg, cases[i]) == NULL)
      fail_msg("case %s: %s", cases[i], err.msg);
    assert_int_equal(rt_client_in_flight(c), 0);
    rt_tree_t t;
    assert_int_equal(rt_client_build(c, &b, &opt, &t, &err),
                     RT_EINVALID_ARGUMENT);
    assert_int_equal(rt_client_ping(c, &err), RT_EOK); /* still usable */
  }
  rt_client_close(c);
  rt_fake_stop(&f);
  assert_int_equal(g_builds_seen, 0); /* nothing was sent */
}

static uint32_t g_leaf_perm[4]; /* the one leaf's rays, as the fake sends */

/* One leaf (the root) holding g_leaf_perm: what a daemon that ignores
 * leaf_order answers when it sorts them by key. */
static void serve_one_leaf(int fd) {
  rt_frame_header_t h;
  if (read_request(fd, &h) < 0)
    return;
  small_tree_t s;
  small_tree_roots(&s, 4, 0, g_leaf_perm);
  rt_encoded_t e;
  rt_error_t err;
  assert_int_equal(rt_proto_encode_tree(&s.t, h.request_id, 0, &e, &err),
                   RT_EOK);
  send_encoded(fd, &e);
  wait_hangup(fd);
}

/* Builds 4 rays against serve_one_leaf sending perm; returns the code. */
static rt_code_t one_leaf_build(const uint32_t perm[4], rt_leaf_order_t order,
                                rt_error_t *err) {
  memcpy(g_leaf_perm, perm, sizeof(g_leaf_perm));
  rt_fake_t f;
  rt_fake_start(&f, serve_one_leaf);
  rt_client_t *c = rt_fake_connect(&f, 5000);
  float rays[4 * 3] = {0};
  rt_batch_t b = {rays, rays, 4};
  rt_options_t opt;
  rt_options_default(&opt);
  opt.leaf_order = order;
  rt_tree_t t;
  rt_code_t rc = rt_client_build(c, &b, &opt, &t, err);
  if (rc == RT_EOK) {
    assert_memory_equal(t.perm, perm, sizeof(g_leaf_perm));
    rt_tree_free(&t);
  } else {
    assert_null(t.perm);
    rt_error_t e2;
    assert_int_equal(rt_client_ping(c, &e2), RT_EIO); /* broken */
  }
  rt_client_close(c);
  rt_fake_stop(&f);
  return rc;
}

/* A daemon without leaf_order ignores field 8 and answers in key order:
 * asked for index order, that answer is refused, not handed back. */
static void test_index_order_checked(void **state) {
  (void)state;
  const uint32_t keyed[4] = {2, 0, 3, 1}, sorted[4] = {0, 1, 2, 3};
  rt_error_t err;
  assert_int_equal(one_leaf_build(keyed, RT_LEAF_ORDER_INDEX, &err),
                   RT_EPROTOCOL);
  if (strstr(err.msg, "does not know leaf_order") == NULL)
    fail_msg("%s", err.msg);
  assert_int_equal(one_leaf_build(sorted, RT_LEAF_ORDER_INDEX, &err), RT_EOK);
  assert_int_equal(one_leaf_build(keyed, RT_LEAF_ORDER_KEY, &err), RT_EOK);
}

/* --- hostile trees ---------------------------------------------------- */

static small_tree_t g_small; /* the tree serve_small sends */

static void serve_small(int fd) {
  rt_frame_header_t h;
  if (read_request(fd, &h) < 0)
    return;
  rt_encoded_t e;
  rt_error_t err;
  assert_int_equal(rt_proto_encode_tree(&g_small.t, h.request_id, 0, &e, &err),
                   RT_EOK);
  send_encoded(fd, &e);
  wait_hangup(fd);
}

/* A good tree of four rays: root 1 split into nodes 6 and 7, two rays
 * each, both leaves. */
static void small_tree_split(small_tree_t *s) {
  const uint32_t perm[4] = {2, 0, 3, 1};
  small_tree_roots(s, 4, 1, perm);
  s->t.n_nodes = 8;
  s->child_first[1] = 6, s->child_count[1] = 2;
  s->first[6] = 0, s->count[6] = 2, s->level[6] = 1;
  s->first[7] = 2, s->count[7] = 2, s->level[7] = 1;
  s->cell[6] = 1 << 5 | 3, s->cell[7] = 1 << 5 | 17;
  s->leaves[0] = 6, s->leaves[1] = 7;
  s->t.n_leaves = 2;
  s->t.depth = 1;
}

/* Spoils s as case i does (the nonsense an attack sent first, then what
 * rt_tree_check refuses); returns what the refusal must say, "" for the
 * unspoiled tree, NULL past the last case. */
static const char *spoil(small_tree_t *s, int i) {
  switch (i) {
  case 0:
    return "";
  case 1:
    s->perm[1] = 0xfffffff0u;
    return "perm[1] = 4294967280 is not a ray";
  case 2:
    s->leaves[1] = 0x7fffffff;
    return "leaf 1 names node 2147483647";
  case 3:
    s->first[7] = 5;
    return "node 7 (child 1 of node 1): first 5,";
  case 4:
    s->count[6] = 0xffffffffu;
    return "count 4294967295, level 1";
  case 5:
    s->child_first[1] = 0x7ffffff0;
    return "node 1: its 2 children from";
  case 6:
    s->child_count[1] = 200;
    return "node 1: its 200 children";
  case 7:
    s->perm[3] = 2;
    return "perm[3] = 2 repeats a ray";
  case 8:
    s->leaves[1] = 6;
    return "leaf 1 names node 6";
  case 9:
    s->leaves[0] = 1, s->t.n_leaves = 1;
    return "leaf 0 names node 1";
  case 10:
    s->count[7] = 1;
    return "children of node 1 hold 3 of its 4 rays";
  case 11:
    s->child_first[6] = 6, s->child_count[6] = 1;
    return "node 6: its 1 children from node 6";
  case 12:
    s->cell[7] = 2 << 5 | 17;
    return "node 7 (child 1 of node 1)";
  case 13:
    s->level[7] = 3;
    return "level 3, cell";
  case 14:
    s->t.cell = NULL;
    return "lacks some node arrays";
  case 15:
    s->t.n_valid = 3;
    return "n_valid 3 + n_invalid 0 is not n_rays 4";
  case 16:
    s->t.leaves = NULL, s->t.n_leaves = 0;
    return "leaves were asked for";
  case 17:
    s->t.first = s->t.count = s->t.child_first = NULL;
    s->t.child_count = s->t.level = NULL, s->t.cell = NULL, s->t.n_nodes = 0;
    return "nodes were asked for";
  default:
    return NULL;
  }
}

/* A daemon's answer that is no tree (indices out of
 * range, a perm that is no permutation, leaves that do not tile it,
 * children outside their parent) is refused with what is wrong, and the
 * connection broken, never handed to the caller, who would index with
 * it. The unspoiled tree passes, so each refusal is that one fault's. */
static void test_hostile_trees_refused(void **state) {
  (void)state;
  const char *want;
  for (int i = 0; (small_tree_split(&g_small), want = spoil(&g_small, i));
       i++) {
    rt_fake_t f;
    rt_fake_start(&f, serve_small);
    rt_client_t *c = rt_fake_connect(&f, 5000);
    float rays[4 * 3] = {0};
    rt_batch_t b = {rays, rays, 4};
    rt_options_t opt;
    rt_options_default(&opt);
    rt_tree_t t;
    rt_error_t err;
    rt_code_t rc = rt_client_build(c, &b, &opt, &t, &err);
    if (!want[0]) {
      if (rc != RT_EOK)
        fail_msg("the good tree was refused: %s", err.msg);
      assert_int_equal(t.n_nodes, 8);
      rt_tree_free(&t);
    } else {
      if (rc != RT_EPROTOCOL || strstr(err.msg, want) == NULL)
        fail_msg("case %d: got %s '%s', want PROTOCOL '%s'", i,
                 rt_code_name(rc), err.msg, want);
      assert_null(t.perm);
      assert_int_equal(rt_client_ping(c, &err), RT_EIO); /* broken */
    }
    rt_client_close(c);
    rt_fake_stop(&f);
  }
}

/* The shared-memory send checks options too, and a real daemon's index
 * order answer passes the client's check. */
static void test_shm_options_checked(void **state) {
  (void)state;
  rt_daemon_t d;
  assert_int_equal(rt_daemon_start(&d, NULL), 0);
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d.socket, &err);
  assert_non_null(c);
  const size_t n = 2000;
  rt_options_t opt;
  rt_options_default(&opt);
  opt.leaf_size = 8;
  uint64_t out = rt_shm_out_bytes(n, &opt);
  rt_region_t *r = rt_client_region_new(c, 24 * n + out, &err);
  if (r == NULL)
    fail_msg("region: %s", err.msg);
  float *o = rt_region_data(r), *dir = o + 3 * n;
  for (size_t i = 0; i < 3 * n; i++) {
    o[i] = (float)((i * 7919) % 1000) / 1000.0f;
    dir[i] = i % 3 == 2 ? 1.0f : (float)((i * 104729) % 997) / 997.0f - 0.5f;
  }
  rt_shm_batch_t b = {n, 0, 12 * n, 24 * n, out};
  opt.leaf_order = (rt_leaf_order_t)3;
  uint32_t id;
  assert_int_equal(rt_client_send_build_shm(c, r, &b, &opt, &id, &err),
                   RT_EINVALID_ARGUMENT);
  assert_non_null(strstr(err.msg, "leaf_order"));
  assert_int_equal(rt_client_in_flight(c), 0);
  opt.leaf_order = RT_LEAF_ORDER_INDEX;
  rt_tree_t t;
  assert_int_equal(rt_client_build_shm(c, r, &b, &opt, &t, &err), RT_EOK);
  assert_true(t.n_leaves > 10); /* the check had leaves to look at */
  assert_int_equal(rt_client_region_free(c, r, &err), RT_EOK);
  rt_client_close(c);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

int main(int argc, char **argv) {
  (void)argc;
  rt_daemon_locate(argv[0]);
  const struct CMUnitTest tests[] = {
      cmocka_unit_test(test_timeout_then_refuse_stale),
      cmocka_unit_test(test_wrong_id_refused),
      cmocka_unit_test(test_mid_frame_breaks),
      cmocka_unit_test(test_err_cleared_on_success),
      cmocka_unit_test(test_hostile_lengths),
      cmocka_unit_test(test_pipeline_ids_and_info),
      cmocka_unit_test(test_farewell),
      cmocka_unit_test(test_connect_fails_cleanly),
      cmocka_unit_test(test_real_daemon_info_and_messages),
      cmocka_unit_test(test_options_checked_client_side),
      cmocka_unit_test(test_index_order_checked),
      cmocka_unit_test(test_shm_options_checked),
      cmocka_unit_test(test_hostile_trees_refused),
  };
  return cmocka_run_group_tests(tests, NULL, NULL);
}
