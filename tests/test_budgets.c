/* The daemon's budgets under clients that do not play fair: answers nobody
 * reads must not cost other clients their service, a steady reader of a
 * large answer is not cut off, and a build that fit under RLIMIT_AS keeps
 * fitting. Each runs the real raytreed with the limits it needs. */
#include <errno.h>
#include <fcntl.h>
#include <pthread.h>
#include <setjmp.h>
#include <signal.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <sys/time.h>
#include <unistd.h>

#include <cmocka.h>

#include "client/rays/rays.h"
#include "proto/frame.h"
#include "proto/raytree.pb-c.h"
#include "proto/util.h"
#include "raytree/client.h"
#include "tests/support/daemon.h"

#ifdef __SANITIZE_ADDRESS__
#define RT_ASAN 1
#else
#define RT_ASAN 0
#endif

/* A C client's build of n rays of dist: RT_EOK or its error in err. */
static rt_code_t build_rays(const rt_daemon_t *d, rt_dist_t dist, size_t n,
                            const rt_options_t *opt, rt_error_t *err) {
  rt_client_t *c = rt_client_connect(d->socket, err);
  if (c == NULL)
    return err->code;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, n), 0);
  rt_rays_generate(&r, dist, 7);
  rt_batch_t b = rt_rays_batch(&r);
  rt_tree_t t;
  rt_code_t rc = rt_client_build(c, &b, opt, &t, err);
  if (rc == RT_EOK) {
    assert_int_equal(t.n_rays, n);
    rt_tree_free(&t);
  }
  rt_rays_free(&r);
  rt_client_close(c);
  return rc;
}

/* Sends Pings with a meta of meta_len bytes on fd until one send times
 * out (the daemon stopped reading) or n are sent; returns how many went. */
static int send_pings(int fd, int n, size_t meta_len) {
  uint8_t *frame = calloc(1, RT_FRAME_HEADER_SIZE + meta_len);
  assert_non_null(frame);
  int sent = 0;
  for (; sent < n; sent++) {
    rt_frame_header_t fh = {1, RT_MSG_PING, (uint32_t)sent + 1,
                            (uint32_t)meta_len, 0};
    rt_frame_header_write(frame, &fh);
    if (rt_raw_write(fd, frame, RT_FRAME_HEADER_SIZE + meta_len) < 0)
      break;
  }
  free(frame);
  return sent;
}

/* Opens n raw connections that each send `pings` Pings with metas of
 * meta_len bytes and never read, into fds; returns the Pings sent. */
static int open_unread(const rt_daemon_t *d, int *fds, int n, int pings,
                       size_t meta_len) {
  int pinged = 0;
  for (int i = 0; i < n; i++) {
    fds[i] = rt_daemon_raw_connect(d);
    assert_true(fds[i] >= 0);
    int small = 4096;
    setsockopt(fds[i], SOL_SOCKET, SO_RCVBUF, &small, sizeof(small));
    struct timeval tv = {0, 300000};
    setsockopt(fds[i], SOL_SOCKET, SO_SNDTIMEO, &tv, sizeof(tv));
    pinged += send_pings(fds[i], pings, meta_len);
  }
  return pinged;
}

/* Connections that send 32 Pings with 1 MiB metas each and never read
 * their Pongs once owed the daemon far more than --max-output-bytes, and
 * every other client's build was refused BUSY until --slow-timeout closed
 * them. Each connection may owe only its share: reading stops there, the
 * daemon's memory stays within the budget, and another client's build is
 * answered. */
static void test_unread_answers_leave_room(void **state) {
  (void)state;
  enum { ATTACKERS = 8, PINGS = 32, META = 1 << 20 };
  const uint64_t budget = 64ull << 20;
  rt_daemon_t d;
  const char *extra[] = {"--max-output-bytes", "67108864", "--warm-rays", "0",
                         NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  long rss0 = rt_daemon_status_kb(&d, "VmRSS");
  int fds[ATTACKERS];
  int pinged = open_unread(&d, fds, ATTACKERS, PINGS, META);
  /* Far more was asked than the budget holds: the daemon stopped reading
   * before all of it. */
  assert_true((uint64_t)pinged * META > budget);
  /* Once their connections owed their shares or the budget's last quarter
   * was all that was left, reading stopped or the Pings were refused. */
  assert_true(rt_daemon_stat(&d, "read_paused") +
                  rt_daemon_stat(&d, "limit_output") >
              0);
  long rss = rt_daemon_status_kb(&d, "VmRSS");
  /* What is owed, the frames being read (at most one each) and slack. */
  uint64_t bound = budget + ATTACKERS * (2ull << 20) + (48ull << 20);
  if (!RT_ASAN && (uint64_t)(rss - rss0) * 1024 > bound)
    fail_msg("the daemon grew by %ld kB under unread Pings; the bound is "
             "%llu kB",
             rss - rss0, (unsigned long long)bound / 1024);
  rt_options_t opt;
  rt_options_default(&opt);
  rt_error_t err;
  for (int i = 0; i < 3; i++)
    if (build_rays(&d, RT_DIST_UNIFORM, 1000, &opt, &err) != RT_EOK)
      fail_msg("a well-behaved client's build %d beside unread Pings: %s", i,
               err.msg);
  for (int i = 0; i < ATTACKERS; i++)
    close(fds[i]);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* A client that pipelines builds and reads its answers is not refused
 * because of other connections' unread answers: it owes little, and the
 * budget's reserve is for such connections. */
static void test_pipelining_reader_served(void **state) {
  (void)state;
  enum { ATTACKERS = 8, PIPELINED = 4 };
  rt_daemon_t d;
  const char *extra[] = {"--max-output-bytes", "67108864", "--warm-rays", "0",
                         NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  int fds[ATTACKERS];
  open_unread(&d, fds, ATTACKERS, 32, 1 << 20);
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d.socket, &err);
  assert_non_null(c);
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 1000), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 3);
  rt_batch_t b = rt_rays_batch(&r);
  for (int i = 0; i < PIPELINED; i++)
    assert_int_equal(rt_client_send_build(c, &b, NULL, NULL, &err), RT_EOK);
  for (int i = 0; i < PIPELINED; i++) {
    rt_tree_t t;
    if (rt_client_recv_build(c, NULL, &t, &err) != RT_EOK)
      fail_msg("pipelined build %d of a reading client: %s", i, err.msg);
    rt_tree_free(&t);
  }
  rt_client_close(c);
  rt_rays_free(&r);
  for (int i = 0; i < ATTACKERS; i++)
    close(fds[i]);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* Many fresh connections that each send one 1 MiB Ping and never read
 * take the whole budget (a connection owing nothing may use the reserve
 * for a small request). Those that read none of their answers while the
 * reserve is in use are closed within about a second, not at
 * --slow-timeout (30 s here), so another client's build gets through. */
static void test_stalled_readers_closed_under_pressure(void **state) {
  (void)state;
  enum { ATTACKERS = 80 };
  rt_daemon_t d;
  const char *extra[] = {"--max-output-bytes", "67108864", "--warm-rays", "0",
                         NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  static int fds[ATTACKERS];
  open_unread(&d, fds, ATTACKERS, 1, 1 << 20);
  rt_options_t opt;
  rt_options_default(&opt);
  rt_error_t err;
  rt_code_t rc = RT_EBUSY;
  double t0 = rt_now_s();
  while (rc == RT_EBUSY && rt_now_s() - t0 < 8)
    if ((rc = build_rays(&d, RT_DIST_UNIFORM, 100000, &opt, &err)) == RT_EBUSY)
      usleep(100000);
  if (rc != RT_EOK)
    fail_msg("a build beside 80 stalled readers, after %.1f s: %s",
             rt_now_s() - t0, err.msg);
  for (int i = 0; i < ATTACKERS; i++)
    close(fds[i]);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* Sends the header of a REGISTER_REGION frame with memfd fd and none of
 * its meta (2 bytes declared): the daemon holds the descriptor until the
 * frame is whole. A connection refused already may be gone. */
static void partial_register(int s, int fd) {
  uint8_t hdr[RT_FRAME_HEADER_SIZE];
  rt_frame_header_t h = {RT_PROTOCOL_VERSION, RT_MSG_REGISTER_REGION, 1, 2, 0};
  rt_frame_header_write(hdr, &h);
  rt_raw_send_bytes(s, hdr, sizeof(hdr), &fd, 1);
}

/* Out of descriptors, the daemon's own state is never blamed on a good
 * client: connections holding descriptors in frames they never finish
 * count against the open-file limit, and a registration then gets BUSY
 * (retryable, naming the limit), never INVALID_ARGUMENT ("came without a
 * file descriptor", when the kernel dropped the one it could not hold). */
static void test_fd_limit_is_busy(void **state) {
  (void)state;
  enum { HOLDERS = 38 };
  rt_daemon_t d;
  const char *wrap[] = {"prlimit", "--nofile=80", NULL};
  rt_daemon_opts_t o = {.wrapper = wrap};
  const char *extra[] = {"--warm-rays", "0", NULL};
  assert_int_equal(rt_daemon_start_opts(&d, &o, extra), 0);
  int fd = memfd_create("region", MFD_CLOEXEC | MFD_ALLOW_SEALING);
  assert_true(fd >= 0);
  assert_int_equal(ftruncate(fd, 1 << 20), 0);
  assert_int_equal(fcntl(fd, F_ADD_SEALS, F_SEAL_SHRINK), 0);
  int holders[HOLDERS];
  for (int i = 0; i < HOLDERS; i++) {
    holders[i] = rt_daemon_raw_connect(&d);
    partial_register(holders[i], fd);
    usleep(2000);
  }
  close(fd);
  for (int i = 0; i < 3; i++) {
    rt_error_t err;
    rt_client_t *c = rt_client_connect(d.socket, &err);
    rt_region_t *g = c ? rt_client_region_new(c, 1 << 20, &err) : NULL;
    if (g != NULL)
      rt_client_region_free(c, g, &err);
    else if (err.code != RT_EBUSY)
      fail_msg("registration %d at the open-file limit: %s: %s", i,
               rt_code_name(err.code), err.msg);
    rt_client_close(c);
  }
  for (int i = 0; i < HOLDERS; i++)
    close(holders[i]);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* A client pinging d until told to stop: the longest round trip. */
typedef struct {
  const rt_daemon_t *d;
  volatile int stop;
  double worst_s;
  int pings;
} pinger_t;

static void *pinger(void *arg) {
  pinger_t *p = arg;
  rt_error_t err;
  rt_client_t *c = rt_client_connect(p->d->socket, &err);
  assert_non_null(c);
  while (!p->stop) {
    double t0 = rt_now_s();
    assert_int_equal(rt_client_ping(c, &err), RT_EOK);
    double took = rt_now_s() - t0;
    p->worst_s = took > p->worst_s ? took : p->worst_s;
    p->pings++;
    usleep(2000);
  }
  rt_client_close(c);
  return NULL;
}

/* No system call that scales with a client's sizes runs on the loop
 * thread: registering a 1 GiB region faulted all of it in there
 * (MAP_POPULATE, most of a second), and every other client's Ping waited
 * that long. Now its pages fault in on the device thread, at the first
 * build that uses them, and unmapping runs on libuv's thread pool. */
static void test_large_region_no_stall(void **state) {
  (void)state;
  rt_daemon_t d;
  const char *extra[] = {"--warm-rays", "0", NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  pinger_t p = {.d = &d};
  pthread_t t;
  assert_int_equal(pthread_create(&t, NULL, pinger, &p), 0);
  while (p.pings < 5)
    usleep(1000);
  int s = rt_daemon_raw_connect(&d);
  double t0 = rt_now_s();
  for (int i = 0; i < 10 && rt_now_s() - t0 < 3; i++) {
    /* A fresh memfd, none of its pages touched: faulting them in is what
     * took the loop thread most of a second. */
    int fd = memfd_create("region", MFD_CLOEXEC | MFD_ALLOW_SEALING);
    assert_true(fd >= 0);
    assert_int_equal(ftruncate(fd, 1l << 30), 0);
    assert_int_equal(fcntl(fd, F_ADD_SEALS, F_SEAL_SHRINK), 0);
    rt_raw_answer_t reg = rt_raw_register(s, &fd, 1, 0);
    close(fd);
    assert_int_equal(reg.type, RT_MSG_REGION);
    assert_int_equal(rt_raw_unregister(s, reg.region).type, RT_MSG_REGION);
  }
  p.stop = 1;
  pthread_join(t, NULL);
  close(s);
  print_message("worst Ping beside registrations of 1 GiB: %.1f ms (%d "
                "Pings)\n",
                p.worst_s * 1e3, p.pings);
  assert_true(p.pings >= 5);
  if (p.worst_s > 0.25)
    fail_msg("a Ping waited %.0f ms while 1 GiB regions were registered",
             p.worst_s * 1e3);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* Reads one answer of fd at about rate bytes a second; returns its bytes,
 * or 0 when the connection closed before the last. */
static uint64_t read_paced(int fd, double rate) {
  uint8_t hdr[RT_FRAME_HEADER_SIZE];
  size_t got = 0;
  while (got < sizeof(hdr)) {
    ssize_t r = recv(fd, hdr + got, sizeof(hdr) - got, 0);
    if (r <= 0)
      return 0;
    got += (size_t)r;
  }
  rt_frame_header_t fh;
  assert_int_equal(rt_frame_header_read(hdr, &fh, NULL), RT_EOK);
  assert_int_equal(fh.type, RT_MSG_BUILD_RESPONSE);
  uint64_t left = fh.meta_len + fh.data_len, total = left;
  static char buf[32 << 10];
  double t0 = rt_now_s(), done = 0;
  while (left > 0) {
    ssize_t r = recv(fd, buf, left < sizeof(buf) ? left : sizeof(buf), 0);
    if (r <= 0)
      return 0;
    left -= (uint64_t)r;
    done += (double)r;
    double ahead = done / rate - (rt_now_s() - t0);
    if (ahead > 0)
      usleep((useconds_t)(ahead * 1e6));
  }
  return total;
}

/* PROTOCOL section 7.3: a client that reads its answers at --min-read-rate
 * or faster is never closed as slow. A steady reader of a large answer (one
 * write that completes only at its end) was cut off after --slow-timeout,
 * since only completed writes counted: bytes the kernel took count now. */
static void test_steady_reader_of_large_answer(void **state) {
  (void)state;
  rt_daemon_t d;
  const char *extra[] = {"--slow-timeout",
                         "1",
                         "--min-read-rate",
                         "200000",
                         "--warm-rays",
                         "0",
                         NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 40000), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 5);
  rt_batch_t b = rt_rays_batch(&r);
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d.socket, &err);
  assert_non_null(c);
  rt_options_t opt;
  rt_options_default(&opt);
  opt.leaf_size = 1;
  opt.want |= RT_WANT_NODE_BOUNDS;
  int fd = rt_client_fd(c);
  int small = 32 << 10;
  setsockopt(fd, SOL_SOCKET, SO_RCVBUF, &small, sizeof(small));
  assert_int_equal(rt_client_send_build(c, &b, &opt, NULL, &err), RT_EOK);
  /* 10x --min-read-rate: over 3 MB, so it takes more than --slow-timeout. */
  uint64_t bytes = read_paced(fd, 2e6);
  if (bytes == 0)
    fail_msg("a reader at 10x --min-read-rate was cut off mid-answer");
  assert_true(bytes > 3000000);
  assert_int_equal(rt_daemon_stat(&d, "closed_slow"), 0);
  rt_client_close(c);
  rt_rays_free(&r);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* Under RLIMIT_AS a build that succeeded was refused OUT_OF_MEMORY from
 * then on: the buffers the engine kept for reuse counted as taken. The
 * limit here leaves room for one such build beside what the daemon maps
 * at start, and not for what the engine keeps after it. */
static void test_memory_limit_build_repeats(void **state) {
  (void)state;
  if (RT_ASAN) {
    skip(); /* ASan's shadow memory does not fit under RLIMIT_AS */
    return;
  }
  rt_daemon_t d;
  const char *extra[] = {"--warm-rays", "0", NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  enum { N = 1 << 20 };
  rt_options_t big;
  rt_options_default(&big);
  big.leaf_size = 1;
  big.want |= RT_WANT_NODE_BOUNDS;
  /* A smaller build first compiles the kernels (a cold PoCL cache JITs
   * them in the daemon, and the warm-up of 64 rays takes the host path):
   * the limit is then set against what the daemon maps with its code
   * compiled, and only the engine's buffers grow with the 1M builds. */
  rt_error_t err;
  assert_int_equal(build_rays(&d, RT_DIST_UNIFORM, 65536, &big, &err), RT_EOK);
  long vm = rt_daemon_status_kb(&d, "VmSize");
  assert_true(vm > 0);
  /* The daemon keeps 32 MiB for itself beside a build (loop.c). */
  uint64_t need = 96ull * N + (6 + 2ull * N) * 190 + (1u << 20);
  struct rlimit lim;
  lim.rlim_cur = lim.rlim_max = (rlim_t)vm * 1024 + need + (112ull << 20);
  assert_int_equal(prlimit(d.pid, RLIMIT_AS, &lim, NULL), 0);
  for (int i = 0; i < 3; i++)
    if (build_rays(&d, RT_DIST_UNIFORM, N, &big, &err) != RT_EOK)
      fail_msg("build %d of 3 identical ones under RLIMIT_AS: %s", i + 1,
               err.msg);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

int main(int argc, char **argv) {
  (void)argc;
  rt_daemon_locate(argv[0]);
  const struct CMUnitTest tests[] = {
      cmocka_unit_test(test_unread_answers_leave_room),
      cmocka_unit_test(test_pipelining_reader_served),
      cmocka_unit_test(test_stalled_readers_closed_under_pressure),
      cmocka_unit_test(test_steady_reader_of_large_answer),
      cmocka_unit_test(test_large_region_no_stall),
      cmocka_unit_test(test_fd_limit_is_busy),
      cmocka_unit_test(test_memory_limit_build_repeats),
  };
  return cmocka_run_group_tests(tests, NULL, NULL);
}
