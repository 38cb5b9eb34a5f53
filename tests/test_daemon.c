/* Integration tests of raytreed: the real daemon on a socket in a fresh
 * temporary directory, driven by the real C client and by raw bytes. Every
 * answer is checked against the reference builder. */
#include <arpa/inet.h>
#include <dirent.h>
#include <netinet/in.h>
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
#include <sys/stat.h>
#include <sys/time.h>
#include <sys/un.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cmocka.h>

#include "client/rays/rays.h"
#include "client/tools/check.h"
#include "proto/frame.h"
#include "proto/raytree.pb-c.h"
#include "proto/util.h"
#include "raytree/client.h"
#include "raytree/version.h"
#include "server/daemon/dispatch.h"
#include "server/engine/engine.h"
#include "tests/support/daemon.h"

/* One daemon with default limits for most tests. */
static rt_daemon_t daemon_main;

static int start_main(void **state) {
  (void)state;
  /* 32 connections x 4 pipelined builds wait at once: a queue that holds
   * them (the default 64 would answer some BUSY, as test_limits checks). */
  const char *extra[] = {"--tcp", "127.0.0.1:0", "--queue-depth", "256", NULL};
  return rt_daemon_start(&daemon_main, extra);
}

static int stop_main(void **state) {
  (void)state;
  return rt_daemon_stop(&daemon_main, SIGTERM) == 0 ? 0 : -1;
}

static rt_client_t *connect_main(void) {
  rt_error_t err;
  rt_client_t *c = rt_client_connect(daemon_main.socket, &err);
  if (c == NULL)
    fail_msg("connect: %s", err.msg);
  return c;
}

/* The client's tree equals the reference's, byte for byte. */
static void expect_reference(const rt_tree_t *got, const rt_rays_t *r,
                             const rt_options_t *opt) {
  rt_batch_t b = rt_rays_batch(r);
  rt_tree_t ref;
  rt_error_t err;
  assert_int_equal(rt_reference_build(&b, opt, &ref, &err), RT_EOK);
  char msg[256];
  if (rt_tree_diff(got, &ref, msg, sizeof(msg)))
    fail_msg("daemon answer differs from the reference: %s", msg);
  rt_tree_free(&ref);
}

/* A counter of d's stats, over a fresh connection (an old one may have
 * met the idle timeout). */
static uint64_t stat_at(const rt_daemon_t *d, const char *name) {
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d->socket, &err);
  if (c == NULL)
    fail_msg("connect: %s", err.msg);
  uint64_t v = 0;
  assert_int_equal(rt_client_stat(c, name, &v, &err), RT_EOK);
  rt_client_close(c);
  return v;
}

static uint64_t stat_of(const char *name) {
  return stat_at(&daemon_main, name);
}

/* Builds n rays of distribution d (seed) on c and requires the
 * reference's tree, byte for byte. */
static void build_and_check(rt_client_t *c, rt_dist_t d, size_t n,
                            uint64_t seed, const rt_options_t *opt) {
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, n), 0);
  rt_rays_generate(&r, d, seed);
  rt_batch_t b = rt_rays_batch(&r);
  rt_tree_t t;
  rt_error_t err;
  if (rt_client_build(c, &b, opt, &t, &err) != RT_EOK)
    fail_msg("build of %zu %s rays: %s", n, rt_dist_name(d), err.msg);
  expect_reference(&t, &r, opt);
  rt_tree_free(&t);
  rt_rays_free(&r);
}

/* A correct request on a new connection still works. */
static void expect_alive(void) {
  rt_client_t *c = connect_main();
  rt_error_t err;
  assert_int_equal(rt_client_ping(c, &err), RT_EOK);
  rt_options_t opt;
  rt_options_default(&opt);
  build_and_check(c, RT_DIST_UNIFORM, 3000, 77, &opt);
  rt_client_close(c);
}

static void test_builds_match_reference(void **state) {
  (void)state;
  rt_client_t *c = connect_main();
  for (int d = 0; d < RT_DIST_COUNT; d++) {
    rt_rays_t r;
    assert_int_equal(rt_rays_alloc(&r, 20000 + 3 * (size_t)d), 0);
    rt_rays_generate(&r, (rt_dist_t)d, 5);
    rt_batch_t b = rt_rays_batch(&r);
    rt_options_t opt;
    rt_options_default(&opt);
    opt.want = (unsigned)(d % 8) | RT_WANT_LEAVES;
    if (d == 2)
      opt.want |= RT_WANT_NODE_BOUNDS;
    opt.leaf_size = 16u << d;
    rt_tree_t t;
    rt_error_t err;
    assert_int_equal(rt_client_build(c, &b, &opt, &t, &err), RT_EOK);
    expect_reference(&t, &r, &opt);
    assert_true(t.timings.total > 0);
    /* leaf_order=index travels: the reference's index tree, byte for
     * byte, and (with leaves) in index order inside every leaf. */
    rt_tree_t ti;
    opt.leaf_order = RT_LEAF_ORDER_INDEX;
    assert_int_equal(rt_client_build(c, &b, &opt, &ti, &err), RT_EOK);
    expect_reference(&ti, &r, &opt);
    char msg[256];
    if (ti.first != NULL)
      assert_int_equal(rt_check_index_order(&ti, msg, sizeof(msg)), 0);
    rt_tree_free(&ti);
    rt_tree_free(&t);
    rt_rays_free(&r);
  }
  /* Zero rays and invalid rays listed apart. */
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 100), 0);
  rt_rays_generate(&r, RT_DIST_HEMISPHERE, 1);
  r.origins[3 * 40] = 1.0f / 0.0f;
  rt_options_t opt;
  rt_options_default(&opt);
  opt.invalid = RT_INVALID_SEPARATE;
  rt_batch_t b = rt_rays_batch(&r);
  rt_tree_t t;
  rt_error_t err;
  assert_int_equal(rt_client_build(c, &b, &opt, &t, &err), RT_EOK);
  expect_reference(&t, &r, &opt);
  assert_int_equal(t.n_invalid, 1);
  rt_tree_free(&t);
  b.n = 0;
  assert_int_equal(rt_client_build(c, &b, &opt, &t, &err), RT_EOK);
  assert_int_equal(t.n_nodes, 6);
  rt_tree_free(&t);
  rt_rays_free(&r);
  char dev[256];
  assert_int_equal(rt_client_device(c, dev, sizeof(dev), &err), RT_EOK);
  assert_non_null(strstr(dev, "CPU"));
  rt_client_close(c);
}

static void test_tcp(void **state) {
  (void)state;
  rt_error_t err;
  assert_true(daemon_main.tcp_port > 0);
  rt_client_t *c =
      rt_client_connect_tcp("127.0.0.1", daemon_main.tcp_port, &err);
  assert_non_null(c);
  rt_options_t opt;
  rt_options_default(&opt);
  build_and_check(c, RT_DIST_CAMERA, 5000, 2, &opt);
  rt_client_close(c);
}

/* Refusals the client sees as codes, on a connection that stays usable. */
static void test_refused_requests(void **state) {
  (void)state;
  rt_client_t *c = connect_main();
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 1000), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 3);
  rt_batch_t b = rt_rays_batch(&r);
  rt_options_t opt;
  rt_options_default(&opt);
  rt_tree_t t;
  rt_error_t err;
  opt.max_depth = 12;
  assert_int_equal(rt_client_build(c, &b, &opt, &t, &err),
                   RT_EINVALID_ARGUMENT);
  assert_non_null(strstr(err.msg, "max_depth must be in 0 .. 11, got 12"));
  rt_options_default(&opt);
  opt.leaf_size = 0;
  assert_int_equal(rt_client_build(c, &b, &opt, &t, &err),
                   RT_EINVALID_ARGUMENT);
  rt_options_default(&opt);
  r.directions[3 * 500] = r.directions[3 * 500 + 1] =
      r.directions[3 * 500 + 2] = 0;
  assert_int_equal(rt_client_build(c, &b, &opt, &t, &err), RT_EINVALID_RAY);
  assert_non_null(strstr(err.msg, "the first is ray 500"));
  assert_int_equal(rt_client_ping(c, &err), RT_EOK);
  rt_rays_free(&r);
  rt_client_close(c);
}

static void write_header(int fd, const char *magic, unsigned version,
                         unsigned type, uint32_t meta_len, uint64_t data_len) {
  uint8_t h[RT_FRAME_HEADER_SIZE];
  rt_frame_header_t fh = {(uint16_t)version, (uint16_t)type, 9, meta_len,
                          data_len};
  rt_frame_header_write(h, &fh);
  memcpy(h, magic, 4);
  assert_int_equal(rt_raw_write(fd, h, sizeof(h)), 0);
}

/* Headers that lose the framing: PROTOCOL or TOO_LARGE, then closed. */
static void bad_headers(void) {
  char code[64];
  unsigned type;
  /* Wrong magic. */
  int fd = rt_daemon_raw_connect(&daemon_main);
  write_header(fd, "XXXX", 1, RT_MSG_PING, 0, 0);
  assert_int_equal(rt_raw_read_frame(fd, &type, code, sizeof(code)), 0);
  assert_int_equal(type, RT_MSG_ERROR);
  assert_string_equal(code, "PROTOCOL");
  assert_true(rt_raw_closed(fd, 2000));
  close(fd);
  expect_alive();
  /* Wrong version. */
  fd = rt_daemon_raw_connect(&daemon_main);
  write_header(fd, "RTRE", 7, RT_MSG_PING, 0, 0);
  assert_int_equal(rt_raw_read_frame(fd, &type, code, sizeof(code)), 0);
  assert_string_equal(code, "PROTOCOL");
  assert_true(rt_raw_closed(fd, 2000));
  close(fd);
  expect_alive();
  /* A length beyond the limit: refused from the header alone. */
  uint64_t before = stat_of("limit_frame_bytes");
  fd = rt_daemon_raw_connect(&daemon_main);
  write_header(fd, "RTRE", 1, RT_MSG_BUILD_REQUEST, 10, 1ull << 62);
  assert_int_equal(rt_raw_read_frame(fd, &type, code, sizeof(code)), 0);
  assert_string_equal(code, "TOO_LARGE");
  assert_true(rt_raw_closed(fd, 2000));
  close(fd);
  assert_int_equal(stat_of("limit_frame_bytes"), before + 1);
  /* Lengths that overflow when added. */
  fd = rt_daemon_raw_connect(&daemon_main);
  write_header(fd, "RTRE", 1, RT_MSG_BUILD_REQUEST, 0xffffffffu, UINT64_MAX);
  assert_int_equal(rt_raw_read_frame(fd, &type, code, sizeof(code)), 0);
  assert_string_equal(code, "TOO_LARGE");
  close(fd);
  expect_alive();
  /* A truncated frame, then the client leaves. */
  fd = rt_daemon_raw_connect(&daemon_main);
  write_header(fd, "RTRE", 1, RT_MSG_BUILD_REQUEST, 4, 2400);
  assert_int_equal(rt_raw_write(fd, "\x08\x64", 2), 0);
  close(fd);
  expect_alive();
}

/* Reads fd's next answer and checks it is an Error of `want`, or a Pong
 * when want is NULL. */
static void expect_answer(int fd, const char *want) {
  char code[64];
  unsigned type;
  assert_int_equal(rt_raw_read_frame(fd, &type, code, sizeof(code)), 0);
  if (want == NULL)
    assert_int_equal(type, RT_MSG_PONG);
  else
    assert_string_equal(code, want);
}

/* Bodies that keep the framing: an Error each, and the connection serves
 * the next request. */
static void bad_bodies(void) {
  int fd = rt_daemon_raw_connect(&daemon_main);
  /* A malformed protobuf. */
  write_header(fd, "RTRE", 1, RT_MSG_BUILD_REQUEST, 3, 0);
  assert_int_equal(rt_raw_write(fd, "\xff\xff\xff", 3), 0);
  expect_answer(fd, "PROTOCOL");
  write_header(fd, "RTRE", 1, RT_MSG_PING, 0, 0);
  expect_answer(fd, NULL);
  /* A data section that does not match n_rays. */
  Raytree__BuildRequest req = RAYTREE__BUILD_REQUEST__INIT;
  req.n_rays = 10;
  uint8_t meta[32];
  size_t ml = raytree__build_request__pack(&req, meta);
  write_header(fd, "RTRE", 1, RT_MSG_BUILD_REQUEST, (uint32_t)ml, 24 * 9);
  assert_int_equal(rt_raw_write(fd, meta, ml), 0);
  static const uint8_t zeros[24 * 9];
  assert_int_equal(rt_raw_write(fd, zeros, sizeof(zeros)), 0);
  expect_answer(fd, "INVALID_ARGUMENT");
  /* Enums out of range are refused with their value (the decoder used to
   * read them after freeing the message: the ASan daemon aborted). */
  static const uint8_t bad_enums[2][6] = {{0x08, 0x02, 0x12, 0x02, 0x18, 0x02},
                                          {0x08, 0x02, 0x12, 0x02, 0x20, 0x07}};
  for (int k = 0; k < 2; k++) {
    write_header(fd, "RTRE", 1, RT_MSG_BUILD_REQUEST, 6, 48);
    assert_int_equal(rt_raw_write(fd, bad_enums[k], 6), 0);
    assert_int_equal(rt_raw_write(fd, zeros, 48), 0);
    expect_answer(fd, "INVALID_ARGUMENT");
  }
  /* A frame type that is not a request. */
  write_header(fd, "RTRE", 1, RT_MSG_BUILD_RESPONSE, 0, 0);
  expect_answer(fd, "PROTOCOL");
  write_header(fd, "RTRE", 1, RT_MSG_PING, 0, 0);
  expect_answer(fd, NULL);
  close(fd);
  expect_alive();
}

/* A client that leaves before reading its answers: the builds are dropped
 * (run, or cancelled while still queued). */
static void gone_client(void) {
  uint64_t before = stat_of("clients_gone") + stat_of("builds_cancelled");
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 300000), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 8);
  rt_batch_t b = rt_rays_batch(&r);
  rt_options_t opt;
  rt_options_default(&opt);
  rt_error_t err;
  rt_client_t *c = connect_main();
  for (int i = 0; i < 3; i++)
    assert_int_equal(rt_client_send_build(c, &b, &opt, NULL, &err), RT_EOK);
  rt_client_close(c);
  rt_rays_free(&r);
  double t0 = rt_now_s();
  while (stat_of("clients_gone") + stat_of("builds_cancelled") <= before &&
         rt_now_s() - t0 < 10)
    usleep(5000);
  assert_true(stat_of("clients_gone") + stat_of("builds_cancelled") > before);
  expect_alive();
}

/* Each bad input gets a clear error, or a closed connection where the
 * framing is lost; the daemon serves the next client. */
static void test_bad_frames(void **state) {
  (void)state;
  bad_headers();
  bad_bodies();
  gone_client();
}

/* 32 connections, 4 requests pipelined on each, every answer checked. */
#define N_CONNS 32
#define N_PIPE 4
static void test_concurrent_pipelined(void **state) {
  (void)state;
  rt_client_t *c[N_CONNS];
  rt_rays_t r[N_CONNS][N_PIPE];
  rt_options_t opt[N_CONNS][N_PIPE];
  rt_error_t err;
  for (int i = 0; i < N_CONNS; i++) {
    c[i] = connect_main();
    for (int j = 0; j < N_PIPE; j++) {
      assert_int_equal(rt_rays_alloc(&r[i][j], 1500 + 37 * (size_t)(i + j)), 0);
      rt_rays_generate(&r[i][j], (rt_dist_t)((i + j) % RT_DIST_COUNT),
                       (uint64_t)(i * N_PIPE + j));
      rt_options_default(&opt[i][j]);
      opt[i][j].leaf_size = 1u + (unsigned)j * 20;
      rt_batch_t b = rt_rays_batch(&r[i][j]);
      assert_int_equal(rt_client_send_build(c[i], &b, &opt[i][j], NULL, &err),
                       RT_EOK);
    }
  }
  for (int i = 0; i < N_CONNS; i++) {
    for (int j = 0; j < N_PIPE; j++) {
      rt_tree_t t;
      uint32_t id;
      assert_int_equal(rt_client_recv_build(c[i], &id, &t, &err), RT_EOK);
      assert_int_equal(id, (uint32_t)j + 1); /* answers in request order */
      expect_reference(&t, &r[i][j], &opt[i][j]);
      rt_tree_free(&t);
      rt_rays_free(&r[i][j]);
    }
    rt_client_close(c[i]);
  }
}

/* Minor page faults of process pid so far (/proc/PID/stat, field 10). */
static long minor_faults(pid_t pid) {
  char path[64], line[1024];
  snprintf(path, sizeof(path), "/proc/%d/stat", (int)pid);
  FILE *f = fopen(path, "r");
  if (f == NULL)
    return -1;
  size_t n = fread(line, 1, sizeof(line) - 1, f);
  fclose(f);
  line[n] = '\0';
  /* After the name in parentheses (which may hold spaces): state, then
   * fields 4 .. 9, then minflt. */
  const char *p = strrchr(line, ')');
  long v = -1;
  if (p == NULL || sscanf(p + 1, " %*c %*d %*d %*d %*d %*d %*u %ld", &v) != 1)
    return -1;
  return v;
}

/* No cold first build: the first answer after the ready line
 * takes no page faults the later ones do not. The frame buffer grows by
 * doubling as its bytes come (conn.c); before the daemon pre-faulted that
 * very growth, a first request of --warm-rays rays faulted in about a
 * page of it every 4 KiB (1248 faults at 262144 rays, 10 ms of a 1M-ray
 * round trip), later ones none. Not under ASan, whose allocator lays the
 * heap out its own way. */
static void test_first_answer_faults_nothing(void **state) {
  (void)state;
#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
  skip(); /* so does TSan's (make tsan) */
#endif
  enum { RAYS = 262144 };
  const char *const extra[] = {"--warm-rays", "262144", NULL};
  rt_daemon_t d;
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, RAYS), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 10);
  rt_batch_t b = rt_rays_batch(&r);
  rt_options_t opt;
  rt_options_default(&opt);
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d.socket, &err);
  assert_non_null(c);
  long faults[3];
  for (int i = 0; i < 2; i++) {
    rt_tree_t t;
    faults[i] = minor_faults(d.pid);
    assert_int_equal(rt_client_build(c, &b, &opt, &t, &err), RT_EOK);
    if (i == 0)
      expect_reference(&t, &r, &opt);
    rt_tree_free(&t);
  }
  faults[2] = minor_faults(d.pid);
  assert_true(faults[0] >= 0);
  long first = faults[1] - faults[0], second = faults[2] - faults[1];
  /* 64 pages of slack (0.4 % of the frame's) for the odd small malloc. */
  if (first > second + 64)
    fail_msg("the first answer took %ld page faults, the second %ld", first,
             second);
  rt_client_close(c);
  rt_rays_free(&r);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* --queue-depth: many builds at once from several connections; some wait,
 * the rest are refused BUSY, none is lost. --max-inflight pauses reading on
 * each connection meanwhile. */
static void limits_queue(const rt_daemon_t *d, rt_client_t *c,
                         const rt_batch_t *b, const rt_options_t *opt) {
  rt_error_t err;
  rt_tree_t t;
  rt_client_t *more[2];
  for (int k = 0; k < 2; k++)
    assert_non_null(more[k] = rt_client_connect(d->socket, &err));
  int ok = 0, busy = 0;
  for (int k = 0; k < 2; k++)
    for (int i = 0; i < 6; i++)
      assert_int_equal(rt_client_send_build(more[k], b, opt, NULL, &err),
                       RT_EOK);
  for (int k = 0; k < 2; k++)
    for (int i = 0; i < 6; i++) {
      rt_code_t rc = rt_client_recv_build(more[k], NULL, &t, &err);
      if (rc == RT_EOK) {
        ok++;
        rt_tree_free(&t);
      } else {
        assert_int_equal(rc, RT_EBUSY);
        assert_non_null(strstr(err.msg, "--queue-depth"));
        busy++;
      }
    }
  assert_int_equal(ok + busy, 12);
  assert_true(ok >= 1);
  uint64_t v;
  assert_int_equal(rt_client_stat(c, "limit_queue", &v, &err), RT_EOK);
  assert_int_equal(v, (uint64_t)busy);
  assert_int_equal(rt_client_stat(c, "read_paused", &v, &err), RT_EOK);
  assert_true(v >= 1);
  /* --max-connections: with these two, a fourth is refused BUSY and
   * closed. */
  int fd = rt_daemon_raw_connect(d);
  unsigned type;
  char code[64];
  assert_int_equal(rt_raw_read_frame(fd, &type, code, sizeof(code)), 0);
  assert_string_equal(code, "BUSY");
  assert_true(rt_raw_closed(fd, 2000));
  close(fd);
  assert_int_equal(rt_client_stat(c, "limit_connections", &v, &err), RT_EOK);
  assert_int_equal(v, 1);
  for (int k = 0; k < 2; k++)
    rt_client_close(more[k]);
}

/* --idle-timeout closes a silent connection (once the two above have gone,
 * so it is within --max-connections), --slow-timeout one stuck mid-frame,
 * and one that never reads its answers once the unwritten bytes stop
 * moving (two answers with node bounds fill the socket buffer;
 * --max-inflight stops reading more requests). */
static void limits_timeouts(const rt_daemon_t *d, const rt_batch_t *b) {
  double t0 = rt_now_s();
  while (rt_daemon_open_conns(d) > 1 && rt_now_s() - t0 < 10)
    usleep(5000);
  int fd = rt_daemon_raw_connect(d);
  assert_true(rt_raw_closed(fd, 3000));
  close(fd);
  fd = rt_daemon_raw_connect(d);
  assert_int_equal(rt_raw_write(fd, "RTRE\x01", 5), 0);
  assert_true(rt_raw_closed(fd, 3000));
  close(fd);
  rt_error_t err;
  rt_client_t *writer = rt_client_connect(d->socket, &err);
  rt_options_t big;
  rt_options_default(&big);
  big.leaf_size = 1;
  big.want |= RT_WANT_NODE_BOUNDS;
  /* Sends may fail once the daemon has closed the connection: that is the
   * point, and an error code rather than a SIGPIPE. They may block until
   * then, so the count is taken first. */
  uint64_t slow_before = stat_at(d, "closed_slow");
  for (int i = 0; i < 4; i++)
    if (rt_client_send_build(writer, b, &big, NULL, &err) != RT_EOK)
      assert_int_equal(err.code, RT_EIO);
  uint64_t v = rt_daemon_wait_stat(d, "closed_slow", slow_before + 1, 10);
  assert_true(v > slow_before);
  rt_client_close(writer);
}

/* Limits, each with its counter: a daemon started with small ones. */
static void test_limits(void **state) {
  (void)state;
  rt_daemon_t d;
  /* --warm-rays over --max-rays warms for max_rays: the daemon must start
   * and answer exactly as without. */
  const char *extra[] = {"--max-rays",
                         "5000",
                         "--warm-rays",
                         "100000",
                         "--max-connections",
                         "3",
                         "--queue-depth",
                         "1",
                         "--max-inflight",
                         "2",
                         "--idle-timeout",
                         "0.4",
                         "--slow-timeout",
                         "0.4",
                         NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  rt_error_t err;
  rt_tree_t t;
  rt_options_t opt;
  rt_options_default(&opt);
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 5001), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 4);
  rt_batch_t b = rt_rays_batch(&r);
  /* --max-rays */
  rt_client_t *c = rt_client_connect(d.socket, &err);
  assert_non_null(c);
  assert_int_equal(rt_client_build(c, &b, &opt, &t, &err), RT_ETOO_LARGE);
  assert_non_null(strstr(err.msg, "at most 5000 (--max-rays)"));
  b.n = 5000;
  assert_int_equal(rt_client_build(c, &b, &opt, &t, &err), RT_EOK);
  rt_tree_free(&t);
  limits_queue(&d, c, &b, &opt);
  limits_timeouts(&d, &b);
  rt_client_close(c); /* c was idle past the timeout */
  assert_true(stat_at(&d, "closed_idle") >= 1);
  assert_true(stat_at(&d, "closed_slow") >= 2);
  rt_rays_free(&r);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* A device failure (here: a batch over the device's allocation limit)
 * fails that request with DEVICE_ERROR; the daemon serves the next. */
static void test_device_error(void **state) {
  (void)state;
  rt_daemon_t d;
  setenv("RAYTREE_MAX_ALLOC", "1000000", 1);
  int started = rt_daemon_start(&d, NULL);
  unsetenv("RAYTREE_MAX_ALLOC");
  assert_int_equal(started, 0);
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d.socket, &err);
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 100000), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 3);
  rt_batch_t b = rt_rays_batch(&r);
  rt_options_t opt;
  rt_options_default(&opt);
  rt_tree_t t;
  assert_int_equal(rt_client_build(c, &b, &opt, &t, &err), RT_EDEVICE_ERROR);
  assert_non_null(strstr(err.msg, "send smaller batches"));
  r.n = b.n = 1000;
  assert_int_equal(rt_client_build(c, &b, &opt, &t, &err), RT_EOK);
  expect_reference(&t, &r, &opt);
  r.n = 100000;
  rt_tree_free(&t);
  uint64_t v;
  assert_int_equal(rt_client_stat(c, "error_device", &v, &err), RT_EOK);
  assert_int_equal(v, 1);
  rt_client_close(c);
  rt_rays_free(&r);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* Sends one BUILD_REQUEST of b with opt's leaf_size and node bounds as raw
 * bytes: 0, or -1 when a send failed (or timed out). */
static int send_raw_build(int fd, const rt_batch_t *b,
                          const rt_options_t *opt) {
  Raytree__Options o = RAYTREE__OPTIONS__INIT;
  o.has_leaf_size = 1;
  o.leaf_size = opt->leaf_size;
  o.has_want_node_bounds = 1;
  o.want_node_bounds = (opt->want & RT_WANT_NODE_BOUNDS) != 0;
  Raytree__BuildRequest req = RAYTREE__BUILD_REQUEST__INIT;
  req.n_rays = (uint32_t)b->n;
  req.options = &o;
  uint8_t hdr[RT_FRAME_HEADER_SIZE + 64];
  size_t ml = raytree__build_request__pack(&req, hdr + RT_FRAME_HEADER_SIZE);
  rt_frame_header_t fh = {1, RT_MSG_BUILD_REQUEST, 1, (uint32_t)ml,
                          24 * (uint64_t)b->n};
  rt_frame_header_write(hdr, &fh);
  if (rt_raw_write(fd, hdr, RT_FRAME_HEADER_SIZE + ml) < 0 ||
      rt_raw_write(fd, b->origins, 12 * b->n) < 0 ||
      rt_raw_write(fd, b->directions, 12 * b->n) < 0)
    return -1;
  return 0;
}

/* A BuildRequest meta for n rays with default options, in meta. */
static size_t build_meta(uint32_t n, uint8_t meta[32]) {
  Raytree__BuildRequest req = RAYTREE__BUILD_REQUEST__INIT;
  req.n_rays = n;
  return raytree__build_request__pack(&req, meta);
}

/* --max-buffered-bytes: request bytes held over all connections are
 * bounded; a frame whose bytes would pass the budget is refused BUSY, and
 * the budget comes back when frames go. What counts is what arrived (the
 * buffer grows with it, at most doubling), not what a header declares. */
static void test_buffered_budget(void **state) {
  (void)state;
  rt_daemon_t d;
  const char *extra[] = {"--max-frame-bytes", "1100000", "--max-buffered-bytes",
                         "2300000", NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  uint8_t meta[32];
  size_t ml = build_meta(40000, meta); /* 960000 bytes of rays */
  int held[2];
  static uint8_t most[900000];
  for (int k = 0; k < 2; k++) { /* two partial frames hold ~1.9 MB */
    held[k] = rt_daemon_raw_connect(&d);
    write_header(held[k], "RTRE", 1, RT_MSG_BUILD_REQUEST, (uint32_t)ml,
                 24 * 40000);
    assert_int_equal(rt_raw_write(held[k], meta, ml), 0);
    assert_int_equal(rt_raw_write(held[k], most, sizeof(most)), 0);
  }
  /* Wait until the daemon has read both partial frames. */
  uint64_t sent = 2 * (RT_FRAME_HEADER_SIZE + ml + sizeof(most));
  assert_true(rt_daemon_wait_stat(&d, "bytes_in", sent, 10) >= sent);
  /* A third frame fits in the budget only for its first part. */
  int fd = rt_daemon_raw_connect(&d);
  write_header(fd, "RTRE", 1, RT_MSG_BUILD_REQUEST, (uint32_t)ml, 24 * 40000);
  rt_raw_write(fd, meta, ml); /* may fail once refused: that is the point */
  rt_raw_write(fd, most, sizeof(most));
  unsigned type;
  char code[64];
  assert_int_equal(rt_raw_read_frame(fd, &type, code, sizeof(code)), 0);
  assert_string_equal(code, "BUSY");
  assert_true(rt_raw_closed(fd, 2000));
  close(fd);
  assert_int_equal(stat_at(&d, "limit_buffered"), 1);
  uint64_t closed = stat_at(&d, "connections_closed");
  for (int k = 0; k < 2; k++)
    close(held[k]);
  /* Their frames' bytes return to the budget when they close. */
  assert_true(rt_daemon_wait_stat(&d, "connections_closed", closed + 2, 10) >=
              closed + 2);
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d.socket, &err);
  rt_options_t opt;
  rt_options_default(&opt);
  build_and_check(c, RT_DIST_UNIFORM, 40000, 5, &opt);
  rt_client_close(c);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* Headers alone, each declaring a frame near
 * --max-frame-bytes and sending nothing more, take no budget from anyone
 * else's builds. */
static void test_headers_cannot_starve(void **state) {
  (void)state;
  rt_daemon_t d;
  const char *extra[] = {"--max-frame-bytes", "1100000", "--max-buffered-bytes",
                         "2300000", NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  int held[10];
  for (int k = 0; k < 10; k++) {
    held[k] = rt_daemon_raw_connect(&d);
    assert_true(held[k] >= 0);
    write_header(held[k], "RTRE", 1, RT_MSG_BUILD_REQUEST, 10,
                 1100000 - 3 - 10);
  }
  uint64_t sent = 10 * RT_FRAME_HEADER_SIZE;
  assert_true(rt_daemon_wait_stat(&d, "bytes_in", sent, 10) >= sent);
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d.socket, &err);
  assert_non_null(c);
  rt_options_t opt;
  rt_options_default(&opt);
  build_and_check(c, RT_DIST_UNIFORM, 1, 5, &opt);
  build_and_check(c, RT_DIST_UNIFORM, 40000, 6, &opt);
  uint64_t v;
  assert_int_equal(rt_client_stat(c, "limit_buffered", &v, &err), RT_EOK);
  assert_int_equal(v, 0);
  rt_client_close(c);
  for (int k = 0; k < 10; k++) {
    assert_false(rt_raw_closed(held[k], 0)); /* none was refused */
    close(held[k]);
  }
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* Slowloris on connection slots: a frame trickled a byte at a time is
 * closed at its deadline (--frame-timeout plus its size at
 * --min-frame-rate), though each byte restarts --slow-timeout. */
static void test_frame_deadline(void **state) {
  (void)state;
  rt_daemon_t d;
  const char *extra[] = {"--frame-timeout", "0.5", "--slow-timeout", "20",
                         NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  int fd = rt_daemon_raw_connect(&d);
  uint8_t frame[RT_FRAME_HEADER_SIZE + 2 + 48];
  rt_frame_header_t fh = {1, RT_MSG_BUILD_REQUEST, 1, 2, 48};
  rt_frame_header_write(frame, &fh);
  frame[24] = 0x08, frame[25] = 0x02;
  double t0 = rt_now_s();
  int closed = 0;
  for (size_t i = 0; i < sizeof(frame) - 1 && !closed; i++) {
    if (rt_raw_write(fd, frame + i, 1) < 0)
      break;
    closed = rt_raw_closed(fd, 100);
  }
  if (!closed)
    closed = rt_raw_closed(fd, 2000);
  double took = rt_now_s() - t0;
  close(fd);
  assert_true(closed);
  assert_true(took < 5);
  assert_int_equal(stat_at(&d, "closed_frame_deadline"), 1);
  assert_int_equal(stat_at(&d, "closed_slow"), 0);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* Review fault 3: a header declaring 300 MiB, then a byte now and then:
 * past --frame-timeout the body must keep --min-frame-rate, whatever
 * length it declared, so the connection closes within about
 * --frame-timeout, not after 300 MiB at that rate. */
static void test_frame_rate_declared_huge(void **state) {
  (void)state;
  rt_daemon_t d;
  const char *extra[] = {"--frame-timeout", "1", "--slow-timeout", "3", NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  int fd = rt_daemon_raw_connect(&d);
  uint8_t h[RT_FRAME_HEADER_SIZE];
  rt_frame_header_t fh = {1, RT_MSG_BUILD_REQUEST, 1, 2, 300u << 20};
  rt_frame_header_write(h, &fh);
  assert_int_equal(rt_raw_write(fd, h, sizeof(h)), 0);
  double t0 = rt_now_s();
  int closed = 0;
  while (!closed && rt_now_s() - t0 < 5) {
    if (send(fd, "\x08", 1, MSG_NOSIGNAL) < 0)
      break;
    closed = rt_raw_closed(fd, 500);
  }
  if (!closed)
    closed = rt_raw_closed(fd, 100);
  double took = rt_now_s() - t0;
  close(fd);
  if (!closed || took > 3)
    fail_msg("a trickle of a declared 300 MiB frame was %s after %.1f s",
             closed ? "closed only" : "still open", took);
  assert_int_equal(stat_at(&d, "closed_frame_deadline"), 1);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
#define RT_ASAN                                                                \
  1 /* ASan (TSan too) keeps freed memory and maps terabytes                   \
     * of shadow */
#else
#define RT_ASAN 0
#endif

/* A client that pipelines big builds and never reads
 * holds at most --max-queued-output of answers plus the one that crossed
 * it; reading stops before more builds are accepted. */
static void test_never_reading_client(void **state) {
  (void)state;
  rt_daemon_t d;
  const char *extra[] = {"--max-queued-output", "8000000", "--slow-timeout",
                         "30", NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  long rss0 = rt_daemon_status_kb(&d, "VmRSS");
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 100000), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 3);
  rt_batch_t b = rt_rays_batch(&r);
  rt_options_t big;
  rt_options_default(&big);
  big.leaf_size = 1;
  big.want |= RT_WANT_NODE_BOUNDS;
  /* Raw frames with a send timeout: once the daemon stops reading, the
   * sends stop too, instead of blocking the test. */
  int fd = rt_daemon_raw_connect(&d);
  struct timeval tv = {0, 300000};
  setsockopt(fd, SOL_SOCKET, SO_SNDTIMEO, &tv, sizeof(tv));
  for (int i = 0; i < 12; i++)
    if (send_raw_build(fd, &b, &big) < 0)
      break;
  assert_true(rt_daemon_wait_stat(&d, "builds", 1, 30) >= 1);
  /* Nothing more is built while the answer stays unread. */
  double t0 = rt_now_s();
  uint64_t builds = 0;
  while (rt_now_s() - t0 < 2)
    builds = rt_daemon_stat(&d, "builds");
  assert_true(builds <= 2);
  assert_true(rt_daemon_stat(&d, "read_paused") >= 1);
  long hwm = rt_daemon_status_kb(&d, "VmHWM");
  uint64_t bound = 8000000 + rt_build_work_bytes(100000, &big) + (16u << 20);
  if (!RT_ASAN && (uint64_t)(hwm - rss0) * 1024 > bound)
    fail_msg("the daemon grew by %ld kB under a client that never reads; "
             "the bound is %llu kB",
             hwm - rss0, (unsigned long long)bound / 1024);
  close(fd);
  rt_rays_free(&r);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* Review fault 1: pipelined Pings never read. Each answer is owed until
 * its write completes and is charged its slot, so reading pauses and the
 * daemon's memory stays bounded; once the client reads, every Ping is
 * answered, in order. */
static void test_ping_flood_bounded(void **state) {
  (void)state;
  rt_daemon_t d;
  const char *extra[] = {"--max-inflight", "64", NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  long rss0 = rt_daemon_status_kb(&d, "VmRSS");
  int fd = rt_daemon_raw_connect(&d);
  int small = 4096;
  setsockopt(fd, SOL_SOCKET, SO_RCVBUF, &small, sizeof(small));
  struct timeval tv = {0, 300000};
  setsockopt(fd, SOL_SOCKET, SO_SNDTIMEO, &tv, sizeof(tv));
  enum { N = 100000, BATCH = 1000 };
  static uint8_t batch[BATCH * RT_FRAME_HEADER_SIZE];
  uint32_t sent = 0;
  while (sent < N) {
    for (int i = 0; i < BATCH; i++) {
      rt_frame_header_t fh = {1, RT_MSG_PING, sent + (uint32_t)i + 1, 0, 0};
      rt_frame_header_write(batch + i * RT_FRAME_HEADER_SIZE, &fh);
    }
    ssize_t w = send(fd, batch, sizeof(batch), MSG_NOSIGNAL);
    if (w != (ssize_t)sizeof(batch))
      break; /* the daemon stopped reading: the point */
    sent += BATCH;
  }
  assert_true(sent < N);
  assert_true(rt_daemon_wait_stat(&d, "read_paused", 1, 5) >= 1);
  long rss = rt_daemon_status_kb(&d, "VmRSS");
  if (!RT_ASAN && rss - rss0 > 32 * 1024)
    fail_msg("the daemon grew by %ld kB under a Ping flood", rss - rss0);
  /* Read every answer of the whole batches sent, in order. */
  for (uint32_t k = 1; k <= sent; k++) {
    uint8_t h[RT_FRAME_HEADER_SIZE];
    size_t got = 0;
    while (got < sizeof(h)) {
      ssize_t r = recv(fd, h + got, sizeof(h) - got, 0);
      if (r <= 0)
        fail_msg("the connection closed after %u of %u answers", k - 1, sent);
      got += (size_t)r;
    }
    rt_frame_header_t fh;
    rt_error_t err;
    assert_int_equal(rt_frame_header_read(h, &fh, &err), RT_EOK);
    assert_int_equal(fh.request_id, k);
    char skip[256];
    for (uint64_t left = fh.meta_len + fh.data_len; left > 0;) {
      ssize_t r = recv(fd, skip, left < sizeof(skip) ? left : sizeof(skip), 0);
      assert_true(r > 0);
      left -= (uint64_t)r;
    }
  }
  close(fd);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* Review fault 1: a client that floods Pings and reads 4 KiB now and then
 * completes a write often, but reads below --min-read-rate: it is closed
 * within about --slow-timeout. */
static void test_trickle_reader_closed(void **state) {
  (void)state;
  rt_daemon_t d;
  const char *extra[] = {"--slow-timeout", "1", NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  int fd = rt_daemon_raw_connect(&d);
  int small = 4096;
  setsockopt(fd, SOL_SOCKET, SO_RCVBUF, &small, sizeof(small));
  struct timeval tv = {0, 50000};
  setsockopt(fd, SOL_SOCKET, SO_SNDTIMEO, &tv, sizeof(tv));
  enum { BATCH = 1000 };
  static uint8_t batch[BATCH * RT_FRAME_HEADER_SIZE];
  for (int i = 0; i < BATCH; i++) {
    rt_frame_header_t fh = {1, RT_MSG_PING, (uint32_t)i + 1, 0, 0};
    rt_frame_header_write(batch + i * RT_FRAME_HEADER_SIZE, &fh);
  }
  double t0 = rt_now_s();
  int closed = 0;
  char buf[4096];
  while (!closed && rt_now_s() - t0 < 6) {
    if (send(fd, batch, sizeof(batch), MSG_NOSIGNAL) < 0 && errno != EAGAIN &&
        errno != EWOULDBLOCK)
      closed = 1;
    ssize_t r = recv(fd, buf, sizeof(buf), MSG_DONTWAIT);
    if (r == 0 || (r < 0 && errno != EAGAIN && errno != EWOULDBLOCK))
      closed = 1;
    usleep(250000); /* 16 KiB/s at most */
  }
  if (!closed)
    fail_msg("a 16 KiB/s reader under a Ping flood was not closed in 6 s");
  assert_true(rt_daemon_stat(&d, "closed_slow") >= 1);
  close(fd);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* Builds still queued for a client that has gone are dropped, not run. */
static void test_departed_client_builds_cancelled(void **state) {
  (void)state;
  rt_daemon_t d;
  assert_int_equal(rt_daemon_start(&d, NULL), 0);
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 300000), 0);
  rt_rays_generate(&r, RT_DIST_CLUSTERED, 9);
  rt_batch_t b = rt_rays_batch(&r);
  rt_options_t opt;
  rt_options_default(&opt);
  opt.leaf_size = 1;
  int fd = rt_daemon_raw_connect(&d);
  for (int i = 0; i < 10; i++)
    assert_int_equal(send_raw_build(fd, &b, &opt), 0);
  assert_int_equal(rt_daemon_wait_requests(&d, 10, 30), 0);
  close(fd);
  assert_true(rt_daemon_wait_stat(&d, "builds_cancelled", 1, 30) >= 1);
  uint64_t cancelled = rt_daemon_stat(&d, "builds_cancelled");
  assert_true(cancelled != UINT64_MAX);
  /* Every accepted build is either built, dropped after running, or
   * cancelled; the queue is empty once they are all accounted for. */
  double t0 = rt_now_s();
  uint64_t done = 0;
  while (rt_now_s() - t0 < 30 &&
         (done = rt_daemon_stat(&d, "builds") +
                 rt_daemon_stat(&d, "clients_gone") +
                 rt_daemon_stat(&d, "builds_cancelled")) < 10)
    usleep(5000);
  assert_int_equal(done, 10);
  assert_true(
      rt_daemon_stat(&d, "builds") + rt_daemon_stat(&d, "clients_gone") < 10);
  rt_rays_free(&r);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* A daemon that exits after its successor bound the
 * same path leaves the successor's socket alone. */
static void test_successor_socket_kept(void **state) {
  (void)state;
  char dir[] = "/tmp/raytree-succ-XXXXXX", path[64];
  assert_non_null(mkdtemp(dir));
  snprintf(path, sizeof(path), "%s/rt.sock", dir);
  rt_daemon_t a, b;
  rt_daemon_opts_t o = {.socket = path};
  const char *slow[] = {"--slow-timeout", "3", NULL};
  assert_int_equal(rt_daemon_start_opts(&a, &o, slow), 0);
  /* A client that never reads a big answer keeps A draining. */
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 200000), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 2);
  rt_batch_t batch = rt_rays_batch(&r);
  rt_options_t big;
  rt_options_default(&big);
  big.leaf_size = 1;
  big.want |= RT_WANT_NODE_BOUNDS;
  int fd = rt_daemon_raw_connect(&a);
  assert_int_equal(send_raw_build(fd, &batch, &big), 0);
  assert_true(rt_daemon_wait_stat(&a, "builds", 1, 30) >= 1);
  kill(a.pid, SIGTERM);
  assert_int_equal(rt_daemon_start_opts(&b, &o, NULL), 0);
  assert_int_equal(rt_daemon_wait_exit(&a, 30), 0); /* slow-timeout ends A */
  assert_int_equal(access(path, F_OK), 0);
  rt_error_t err;
  rt_client_t *c = rt_client_connect(path, &err);
  if (c == NULL)
    fail_msg("the successor is unreachable: %s", err.msg);
  assert_int_equal(rt_client_ping(c, &err), RT_EOK);
  rt_client_close(c);
  close(fd);
  rt_rays_free(&r);
  assert_int_equal(rt_daemon_stop(&a, SIGTERM), 0);
  assert_int_equal(rt_daemon_stop(&b, SIGTERM), 0);
  assert_int_equal(access(path, F_OK), -1); /* B removed its own */
  rmdir(dir);
}

/* A start that fails after binding leaves no socket. */
static void test_failed_start_leaves_no_socket(void **state) {
  (void)state;
  char dir[] = "/tmp/raytree-fail-XXXXXX", path[64];
  assert_non_null(mkdtemp(dir));
  snprintf(path, sizeof(path), "%s/rt.sock", dir);
  rt_daemon_t d;
  rt_daemon_opts_t o = {.socket = path};
  const char *extra[] = {"--tcp", "localhost:0", NULL};
  assert_int_equal(rt_daemon_start_opts(&d, &o, extra), -1);
  char log[4096];
  rt_daemon_log(&d, log, sizeof(log));
  assert_non_null(strstr(log, "is not an IP address"));
  assert_int_equal(access(path, F_OK), -1);
  rt_daemon_stop(&d, SIGTERM);
  rmdir(dir);
}

/* Polls d's log for `text` for up to timeout_s. */
static int log_has(const rt_daemon_t *d, const char *text, double timeout_s) {
  double t0 = rt_now_s();
  char log[16384];
  do {
    rt_daemon_log(d, log, sizeof(log));
    if (strstr(log, text))
      return 1;
    usleep(5000);
  } while (rt_now_s() - t0 < timeout_s);
  return 0;
}

/* How many of pid's threads other than its main one have SIGTERM blocked
 * (SigBlk of /proc/PID/task/TID/status); fails on one that does not. */
static int threads_block_sigterm(pid_t pid) {
  char path[64];
  snprintf(path, sizeof(path), "/proc/%d/task", (int)pid);
  DIR *dir = opendir(path);
  assert_non_null(dir);
  int blocked = 0;
  struct dirent *e;
  while ((e = readdir(dir)) != NULL) {
    if (e->d_name[0] == '.' || atoi(e->d_name) == (int)pid)
      continue;
    char file[400], line[256];
    snprintf(file, sizeof(file), "%s/%s/status", path, e->d_name);
    FILE *f = fopen(file, "r");
    if (f == NULL)
      continue; /* the thread ended meanwhile */
    unsigned long long mask = 0;
    while (fgets(line, sizeof(line), f))
      if (sscanf(line, "SigBlk: %llx", &mask) == 1)
        break;
    fclose(f);
    if (!(mask & (1ull << (SIGTERM - 1))))
      fail_msg("thread %s of the daemon does not block SIGTERM", e->d_name);
    blocked++;
  }
  closedir(dir);
  return blocked;
}

/* Every signal whose default action kills and that an operator, a timer
 * library or a profiler may send is logged and ignored (SIGALRM, SIGPROF
 * and SIGVTALRM killed the daemon with no drain once); SIGQUIT stops
 * gracefully like SIGTERM, and a SIGTERM after it changes nothing: every
 * accepted build is answered and the exit status is 0. */
static void test_signals(void **state) {
  (void)state;
  rt_daemon_t d;
  assert_int_equal(rt_daemon_start(&d, NULL), 0);
  static const struct {
    int sig;
    const char *logged;
  } ignored[] = {
      {SIGHUP, "SIGHUP: ignored"},       {SIGUSR1, "SIGUSR1: ignored"},
      {SIGUSR2, "SIGUSR2: ignored"},     {SIGALRM, "SIGALRM: ignored"},
      {SIGVTALRM, "SIGVTALRM: ignored"}, {SIGPROF, "SIGPROF: ignored"},
      {SIGIO, "SIGIO: ignored"},         {SIGXFSZ, "SIGXFSZ: ignored"}};
  for (size_t i = 0; i < sizeof(ignored) / sizeof(ignored[0]); i++) {
    kill(d.pid, ignored[i].sig);
    if (!log_has(&d, ignored[i].logged, 10))
      fail_msg("no '%s' in the log: the signal killed the daemon or went "
               "unhandled",
               ignored[i].logged);
  }
  /* Ignored without a line: a timer's or a profiler's real-time signals. */
  int quiet[] = {SIGSTKFLT, SIGRTMIN, SIGRTMIN + 3, SIGRTMAX};
  for (size_t i = 0; i < sizeof(quiet) / sizeof(quiet[0]); i++)
    kill(d.pid, quiet[i]);
  assert_int_equal(rt_daemon_wait_exit(&d, 0.3), -1);
  /* Every thread but the loop's blocks the stopping signals, the thread
   * pool's too (started with them blocked): a second SIGTERM during the
   * orderly exit cannot land where its default action would kill. */
  assert_true(threads_block_sigterm(d.pid) >= 2);
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d.socket, &err);
  assert_non_null(c);
  assert_int_equal(rt_client_ping(c, &err), RT_EOK);
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 200000), 0);
  rt_rays_generate(&r, RT_DIST_CAMERA, 4);
  rt_batch_t b = rt_rays_batch(&r);
  rt_options_t opt;
  rt_options_default(&opt);
  for (int i = 0; i < 4; i++)
    assert_int_equal(rt_client_send_build(c, &b, &opt, NULL, &err), RT_EOK);
  /* The ping above and these 4 builds; the stats polls are not counted. */
  assert_int_equal(rt_daemon_wait_requests(&d, 5, 30), 0);
  kill(d.pid, SIGQUIT);
  assert_true(log_has(&d, "SIGQUIT: answering", 10));
  kill(d.pid, SIGTERM);
  for (int i = 0; i < 4; i++) {
    rt_tree_t t;
    if (rt_client_recv_build(c, NULL, &t, &err) != RT_EOK)
      fail_msg("build %d after SIGQUIT: %s", i, err.msg);
    rt_tree_free(&t);
  }
  rt_client_close(c);
  rt_rays_free(&r);
  char sock[300];
  snprintf(sock, sizeof(sock), "%s", d.socket);
  assert_int_equal(rt_daemon_wait_exit(&d, 60), 0);
  assert_int_equal(access(sock, F_OK), -1);
  rt_daemon_stop(&d, SIGTERM);
}

/* Reads one datagram from fd within timeout_ms into buf; its length or -1. */
static ssize_t recv_within(int fd, char *buf, size_t len, int timeout_ms) {
  struct pollfd p = {fd, POLLIN, 0};
  if (poll(&p, 1, timeout_ms) <= 0)
    return -1;
  ssize_t n = recv(fd, buf, len - 1, 0);
  if (n >= 0)
    buf[n] = '\0';
  return n;
}

/* systemd's Type=notify: READY=1 once serving, STOPPING=1 at the signal;
 * the ready line stays the first line on stderr. */
static void test_systemd_notify(void **state) {
  (void)state;
  char dir[] = "/tmp/raytree-notify-XXXXXX", path[64], env[96];
  assert_non_null(mkdtemp(dir));
  snprintf(path, sizeof(path), "%s/notify", dir);
  int fd = socket(AF_UNIX, SOCK_DGRAM, 0);
  struct sockaddr_un sa = {0};
  sa.sun_family = AF_UNIX;
  snprintf(sa.sun_path, sizeof(sa.sun_path), "%s", path);
  assert_int_equal(bind(fd, (struct sockaddr *)&sa, sizeof(sa)), 0);
  snprintf(env, sizeof(env), "NOTIFY_SOCKET=%s", path);
  const char *envs[] = {env, NULL};
  rt_daemon_opts_t o = {.env = envs};
  rt_daemon_t d;
  assert_int_equal(rt_daemon_start_opts(&d, &o, NULL), 0);
  char msg[512];
  assert_true(recv_within(fd, msg, sizeof(msg), 10000) > 0);
  assert_non_null(strstr(msg, "READY=1"));
  char want[64];
  snprintf(want, sizeof(want), "MAINPID=%d", (int)d.pid);
  assert_non_null(strstr(msg, want));
  char log[4096];
  rt_daemon_log(&d, log, sizeof(log));
  assert_true(strncmp(log, "raytreed: ready ", 16) == 0);
  kill(d.pid, SIGTERM);
  assert_true(recv_within(fd, msg, sizeof(msg), 10000) > 0);
  assert_non_null(strstr(msg, "STOPPING=1"));
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
  close(fd);
  unlink(path);
  rmdir(dir);
}

static int tcp_connect(int port) {
  int fd = socket(AF_INET, SOCK_STREAM, 0);
  struct sockaddr_in sa = {0};
  sa.sin_family = AF_INET;
  sa.sin_port = htons((uint16_t)port);
  sa.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  if (connect(fd, (struct sockaddr *)&sa, sizeof(sa)) < 0) {
    close(fd);
    return -1;
  }
  return fd;
}

/* --max-connections-per-uid (SO_PEERCRED) and --max-connections-per-ip. */
static void test_peer_caps(void **state) {
  (void)state;
  rt_daemon_t d;
  const char *extra[] = {"--tcp",
                         "127.0.0.1:0",
                         "--max-connections-per-uid",
                         "2",
                         "--max-connections-per-ip",
                         "1",
                         NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  int held[2];
  for (int k = 0; k < 2; k++)
    held[k] = rt_daemon_raw_connect(&d);
  unsigned type;
  char code[64];
  int fd = rt_daemon_raw_connect(&d);
  assert_int_equal(rt_raw_read_frame(fd, &type, code, sizeof(code)), 0);
  assert_string_equal(code, "BUSY");
  assert_true(rt_raw_closed(fd, 2000));
  close(fd);
  int t1 = tcp_connect(d.tcp_port), t2 = tcp_connect(d.tcp_port);
  assert_true(t1 >= 0 && t2 >= 0);
  assert_int_equal(rt_raw_read_frame(t2, &type, code, sizeof(code)), 0);
  assert_string_equal(code, "BUSY");
  close(t2);
  /* The first TCP connection is served. */
  write_header(t1, "RTRE", 1, RT_MSG_PING, 0, 0);
  assert_int_equal(rt_raw_read_frame(t1, &type, code, sizeof(code)), 0);
  assert_int_equal(type, RT_MSG_PONG);
  close(t1);
  close(held[1]);
  uint64_t closed = 0;
  double t0 = rt_now_s();
  while ((closed = rt_daemon_stat(&d, "limit_peer")) == UINT64_MAX &&
         rt_now_s() - t0 < 10)
    usleep(5000);
  assert_int_equal(closed, 2);
  close(held[0]);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* A ping from user id 65534 in a child: 0 when answered PONG, 1 BUSY,
 * 2 anything else. */
static int ping_as_nobody(const rt_daemon_t *d) {
  pid_t pid = fork();
  if (pid == 0) {
    if (setgid(65534) != 0 || setuid(65534) != 0)
      _exit(3);
    int fd = rt_daemon_raw_connect(d);
    rt_frame_header_t fh = {1, RT_MSG_PING, 1, 0, 0};
    uint8_t h[RT_FRAME_HEADER_SIZE];
    rt_frame_header_write(h, &fh);
    unsigned type = 0;
    char code[64] = "";
    if (fd < 0 || rt_raw_write(fd, h, sizeof(h)) < 0 ||
        rt_raw_read_frame(fd, &type, code, sizeof(code)) < 0)
      _exit(2);
    _exit(type == RT_MSG_PONG ? 0 : strcmp(code, "BUSY") == 0 ? 1 : 2);
  }
  int status = 0;
  waitpid(pid, &status, 0);
  return WIFEXITED(status) ? WEXITSTATUS(status) : 2;
}

/* Review fault 2: one user's flood of connections, refused by its own
 * --max-connections-per-uid and held open, neither counts toward
 * --max-connections nor holds a descriptor: another user is served. */
static void test_uid_cap_protects_others(void **state) {
  (void)state;
  if (geteuid() != 0)
    skip(); /* needs a second user id */
  rt_daemon_t d;
  const char *extra[] = {"--max-connections",
                         "4",
                         "--max-connections-per-uid",
                         "2",
                         "--socket-mode",
                         "0666",
                         NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  assert_int_equal(chmod(d.dir, 0755), 0);
  enum { FLOOD = 24 };
  int held[FLOOD];
  for (int k = 0; k < FLOOD; k++)
    assert_true((held[k] = rt_daemon_raw_connect(&d)) >= 0);
  /* Refused ones are closed once their Error is written, not drained. */
  unsigned type;
  char code[64];
  assert_int_equal(
      rt_raw_read_frame(held[FLOOD - 1], &type, code, sizeof(code)), 0);
  assert_string_equal(code, "BUSY");
  assert_true(rt_raw_closed(held[FLOOD - 1], 500));
  int rc = ping_as_nobody(&d);
  if (rc != 0)
    fail_msg("user 65534 was not served beside a flood from root (%d: %s)", rc,
             rc == 1 ? "BUSY" : "error");
  for (int k = 0; k < FLOOD; k++)
    close(held[k]);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* Out of file descriptors: connections are refused, the log says so and
 * why, and the daemon serves again once descriptors are free. */
static void test_fd_exhaustion_logged(void **state) {
  (void)state;
  rt_daemon_t d;
  const char *wrap[] = {"prlimit", "--nofile=40", NULL};
  rt_daemon_opts_t o = {.wrapper = wrap};
  assert_int_equal(rt_daemon_start_opts(&d, &o, NULL), 0);
  int fds[64], n = 0;
  for (; n < 64; n++)
    if ((fds[n] = rt_daemon_raw_connect(&d)) < 0)
      break;
  assert_true(log_has(&d, "open-file limit", 10));
  for (int i = 0; i < n; i++)
    if (fds[i] >= 0)
      close(fds[i]);
  double t0 = rt_now_s();
  uint64_t failed = UINT64_MAX;
  while ((failed = rt_daemon_stat(&d, "accept_failed")) == UINT64_MAX &&
         rt_now_s() - t0 < 10)
    usleep(5000);
  assert_true(failed >= 1 && failed != UINT64_MAX);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* Under an address-space limit, a build whose memory
 * estimate does not fit is answered OUT_OF_MEMORY before any work, and the
 * daemon goes on serving (it used to abort inside PoCL). */
static void test_memory_limit_answers(void **state) {
  (void)state;
  if (RT_ASAN) {
    skip(); /* ASan's shadow memory does not fit under RLIMIT_AS */
    return;
  }
  rt_daemon_t d;
  const char *wrap[] = {"prlimit", "--as=1500000000", NULL};
  rt_daemon_opts_t o = {.wrapper = wrap};
  assert_int_equal(rt_daemon_start_opts(&d, &o, NULL), 0);
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 4u << 20), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 1);
  rt_batch_t b = rt_rays_batch(&r);
  rt_options_t big;
  rt_options_default(&big);
  big.leaf_size = 1;
  big.want |= RT_WANT_NODE_BOUNDS;
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d.socket, &err);
  assert_non_null(c);
  rt_tree_t t;
  rt_code_t rc = rt_client_build(c, &b, &big, &t, &err);
  if (rc == RT_EOK)
    rt_tree_free(&t);
  assert_int_equal(rc, RT_EOUT_OF_MEMORY);
  assert_non_null(strstr(err.msg, "RLIMIT_AS"));
  rt_rays_free(&r);
  rt_client_close(c);
  c = rt_client_connect(d.socket, &err);
  assert_non_null(c);
  rt_options_t opt;
  rt_options_default(&opt);
  build_and_check(c, RT_DIST_UNIFORM, 1000, 3, &opt);
  uint64_t v;
  assert_int_equal(rt_client_stat(c, "error_out_of_memory", &v, &err), RT_EOK);
  assert_int_equal(v, 1);
  rt_client_close(c);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* The command line: --help shows every flag with its default, --version
 * the version; both exit 0. A bad flag or value exits 2 naming it. */
static void test_command_line(void **state) {
  (void)state;
  char out[16384];
  assert_int_equal(rt_daemon_command("--help", out, sizeof(out)), 0);
  const char *shown[] = {"--max-rays N",
                         "[default: 16777216]",
                         "--max-frame-bytes",
                         "[default: 24 * max_rays + 1 MiB]",
                         "--frame-timeout",
                         "--max-build-bytes",
                         "--socket-mode OCTAL",
                         "[default: 0600]",
                         "--version"};
  for (size_t i = 0; i < sizeof(shown) / sizeof(*shown); i++)
    if (strstr(out, shown[i]) == NULL)
      fail_msg("--help lacks \"%s\":\n%s", shown[i], out);
  assert_int_equal(rt_daemon_command("--version", out, sizeof(out)), 0);
  assert_string_equal(out, "raytreed " RT_VERSION "\n");
  assert_int_equal(
      rt_daemon_command("--socket /tmp/x --bogus", out, sizeof(out)), 2);
  assert_non_null(strstr(out, "unknown option --bogus"));
  assert_int_equal(
      rt_daemon_command("--socket /tmp/x --max-rays 0", out, sizeof(out)), 2);
  assert_non_null(strstr(out, "--max-rays takes a number in 1 .."));
  assert_int_equal(
      rt_daemon_command("--socket /tmp/x --idle-timeout=-1", out, sizeof(out)),
      2);
  assert_non_null(strstr(out, "--idle-timeout takes seconds > 0"));
  assert_int_equal(rt_daemon_command("--max-rays 10", out, sizeof(out)), 2);
  assert_non_null(strstr(out, "--socket PATH is required"));
}

/* A fake daemon that answers a Ping with a header claiming a 4 GiB meta. */
static void *hostile_server(void *arg) {
  int lfd = *(int *)arg, fd = accept(lfd, NULL, NULL);
  uint8_t buf[RT_FRAME_HEADER_SIZE];
  if (fd >= 0 && read(fd, buf, sizeof(buf)) == (ssize_t)sizeof(buf)) {
    rt_frame_header_t h = {RT_PROTOCOL_VERSION, RT_MSG_PONG, 1, 0xffffffffu, 0};
    rt_frame_header_write(buf, &h);
    rt_raw_write(fd, buf, sizeof(buf));
    usleep(100000);
  }
  if (fd >= 0)
    close(fd);
  return NULL;
}

/* The client never trusts a length: a hostile answer is an error, not an
 * overflow or a 4 GiB allocation. */
static void test_client_refuses_hostile_lengths(void **state) {
  (void)state;
  char path[] = "/tmp/raytree-hostile-XXXXXX";
  int tmp = mkstemp(path);
  close(tmp);
  unlink(path);
  int lfd = socket(AF_UNIX, SOCK_STREAM, 0);
  struct sockaddr_un sa = {0};
  sa.sun_family = AF_UNIX;
  memcpy(sa.sun_path, path, strlen(path) + 1);
  assert_int_equal(bind(lfd, (struct sockaddr *)&sa, sizeof(sa)), 0);
  assert_int_equal(listen(lfd, 1), 0);
  pthread_t th;
  pthread_create(&th, NULL, hostile_server, &lfd);
  rt_error_t err;
  rt_client_t *c = rt_client_connect(path, &err);
  assert_non_null(c);
  assert_int_equal(rt_client_ping(c, &err), RT_EPROTOCOL);
  assert_non_null(strstr(err.msg, "over 1 MiB"));
  rt_client_close(c);
  pthread_join(th, NULL);
  close(lfd);
  unlink(path);
}

/* SIGTERM while requests are in flight: every accepted one is answered,
 * the socket file goes, the exit status is 0. */
static void test_sigterm_answers_in_flight(void **state) {
  (void)state;
  rt_daemon_t d;
  assert_int_equal(rt_daemon_start(&d, NULL), 0);
  rt_error_t err;
  rt_client_t *c[2];
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 200000), 0);
  rt_rays_generate(&r, RT_DIST_CLUSTERED, 6);
  rt_batch_t b = rt_rays_batch(&r);
  rt_options_t opt;
  rt_options_default(&opt);
  for (int k = 0; k < 2; k++) {
    assert_non_null(c[k] = rt_client_connect(d.socket, &err));
    for (int i = 0; i < 4; i++)
      assert_int_equal(rt_client_send_build(c[k], &b, &opt, NULL, &err),
                       RT_EOK);
  }
  /* The signal comes once the daemon has read all 8 frames whole. */
  assert_int_equal(rt_daemon_wait_requests(&d, 8, 30), 0);
  kill(d.pid, SIGTERM);
  int answered = 0;
  for (int k = 0; k < 2; k++)
    for (int i = 0; i < 4; i++) {
      rt_tree_t t;
      rt_code_t rc = rt_client_recv_build(c[k], NULL, &t, &err);
      if (rc != RT_EOK)
        fail_msg("request %d of connection %d: %s", i, k, err.msg);
      if (i == 0)
        expect_reference(&t, &r, &opt);
      rt_tree_free(&t);
      answered++;
    }
  assert_int_equal(answered, 8);
  for (int k = 0; k < 2; k++)
    rt_client_close(c[k]);
  rt_rays_free(&r);
  char sock[300];
  snprintf(sock, sizeof(sock), "%s", d.socket);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
  assert_int_equal(access(sock, F_OK), -1);
}

/* The harness's check passes a right tree and catches wrong ones. */
static void test_load_check(void **state) {
  (void)state;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 5000), 0);
  rt_rays_generate(&r, RT_DIST_CLUSTERED, 12);
  rt_batch_t b = rt_rays_batch(&r);
  rt_options_t opt;
  rt_options_default(&opt);
  rt_tree_t t;
  rt_error_t err;
  char msg[256];
  assert_int_equal(rt_reference_build(&b, &opt, &t, &err), RT_EOK);
  assert_int_equal(rt_check_answer(&t, r.n, msg, sizeof(msg)), 0);
  uint32_t keep = t.perm[7];
  t.perm[7] = t.perm[8]; /* a repeated index */
  assert_int_equal(rt_check_answer(&t, r.n, msg, sizeof(msg)), 1);
  assert_non_null(strstr(msg, "perm[8]"));
  t.perm[7] = keep;
  t.count[t.leaves[3]]++; /* leaves no longer tile perm */
  assert_int_equal(rt_check_answer(&t, r.n, msg, sizeof(msg)), 1);
  t.count[t.leaves[3]]--;
  assert_int_equal(rt_check_answer(&t, r.n + 1, msg, sizeof(msg)), 1);
  /* A key-order answer is not an index-order one (clustered rays: some
   * leaf holds rays out of index order). */
  assert_int_equal(rt_check_index_order(&t, msg, sizeof(msg)), 1);
  assert_non_null(strstr(msg, "leaf_order=index"));
  rt_tree_free(&t);
  rt_rays_free(&r);
}

static char load_path[4200];

/* A short, bounded run of the load harness: every answer valid, no
 * errors, and its JSON report holds the fields of SPEC section 11. */
static void test_load_harness(void **state) {
  (void)state;
  char cmd[8192], out[4096] = "";
  snprintf(cmd, sizeof(cmd),
           "%s --socket %s --connections 4 --inflight 3 --rays 4000 "
           "--distribution hemisphere --requests 60 --json 2>/dev/null",
           load_path, daemon_main.socket);
  FILE *p = popen(cmd, "r");
  assert_non_null(p);
  size_t n = fread(out, 1, sizeof(out) - 1, p);
  out[n] = '\0';
  int status = pclose(p);
  if (status != 0)
    fail_msg("raytree-load exited with %d: %s", status, out);
  const char *fields[] = {"\"requests\": 60,", "\"rays\": 240000,",
                          "\"seconds\":",      "\"requests_per_s\":",
                          "\"rays_per_s\":",   "\"p50\":",
                          "\"p90\":",          "\"p99\":",
                          "\"p999\":",         "\"max\":",
                          "\"errors\": {}",    "\"wrong\": 0}"};
  for (size_t i = 0; i < sizeof(fields) / sizeof(*fields); i++)
    if (strstr(out, fields[i]) == NULL)
      fail_msg("raytree-load's report lacks %s: %s", fields[i], out);
}

int main(int argc, char **argv) {
  (void)argc;
  rt_daemon_locate(argv[0]);
  rt_sibling_path(argv[0], "raytree-load", load_path, sizeof(load_path));
  const struct CMUnitTest tests[] = {
      cmocka_unit_test(test_builds_match_reference),
      cmocka_unit_test(test_tcp),
      cmocka_unit_test(test_refused_requests),
      cmocka_unit_test(test_bad_frames),
      cmocka_unit_test(test_concurrent_pipelined),
      cmocka_unit_test(test_load_check),
      cmocka_unit_test(test_load_harness),
      cmocka_unit_test(test_limits),
      cmocka_unit_test(test_first_answer_faults_nothing),
      cmocka_unit_test(test_device_error),
      cmocka_unit_test(test_client_refuses_hostile_lengths),
      cmocka_unit_test(test_buffered_budget),
      cmocka_unit_test(test_headers_cannot_starve),
      cmocka_unit_test(test_frame_deadline),
      cmocka_unit_test(test_frame_rate_declared_huge),
      cmocka_unit_test(test_never_reading_client),
      cmocka_unit_test(test_ping_flood_bounded),
      cmocka_unit_test(test_trickle_reader_closed),
      cmocka_unit_test(test_departed_client_builds_cancelled),
      cmocka_unit_test(test_successor_socket_kept),
      cmocka_unit_test(test_failed_start_leaves_no_socket),
      cmocka_unit_test(test_signals),
      cmocka_unit_test(test_systemd_notify),
      cmocka_unit_test(test_peer_caps),
      cmocka_unit_test(test_uid_cap_protects_others),
      cmocka_unit_test(test_fd_exhaustion_logged),
      cmocka_unit_test(test_memory_limit_answers),
      cmocka_unit_test(test_command_line),
      cmocka_unit_test(test_sigterm_answers_in_flight),
  };
  return cmocka_run_group_tests(tests, start_main, stop_main);
}
