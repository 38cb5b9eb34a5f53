/* Shared-memory batches through the real daemon (docs/PROTOCOL.md section
 * 12): the same trees as inline builds, every refusal with its message,
 * and no descriptor or mapping left behind after many requests and
 * clients killed mid-request. RT_SHM_REQUESTS and RT_SHM_KILLS raise the
 * leak test's counts (make soak-shm: 10000 and 200). */
#include <dirent.h>
#include <errno.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <poll.h>
#include <setjmp.h>
#include <signal.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cmocka.h>

#include "client/rays/rays.h"
#include "proto/codec.h"
#include "proto/frame.h"
#include "proto/raytree.pb-c.h"
#include "proto/util.h"
#include "raytree/client.h"
#include "tests/support/daemon.h"

/* A memfd of `bytes`; sealed against shrinking when `seal`. */
static int make_memfd(size_t bytes, int seal) {
  int fd =
      memfd_create("test", MFD_CLOEXEC | (seal >= 0 ? MFD_ALLOW_SEALING : 0));
  assert_true(fd >= 0);
  assert_int_equal(ftruncate(fd, (off_t)bytes), 0);
  if (seal > 0)
    assert_int_equal(fcntl(fd, F_ADD_SEALS, F_SEAL_SHRINK), 0);
  return fd;
}

/* A frame sent, or the test failed. */
static void send_or_fail(int sock, unsigned type, uint32_t id, const void *meta,
                         size_t meta_len, const int *fds, int n_fds) {
  assert_int_equal(rt_raw_send(sock, type, id, meta, meta_len, fds, n_fds), 0);
}

/* One answer read whole, or the test failed. */
static rt_raw_answer_t read_answer_of(int sock) {
  rt_raw_answer_t a;
  assert_int_equal(rt_raw_read_answer(sock, &a), 0);
  return a;
}

static rt_raw_answer_t shm_build(int sock, uint32_t region, uint32_t n,
                                 uint64_t o_off, uint64_t d_off,
                                 uint64_t out_off, uint64_t out_size) {
  Raytree__ShmBuildRequest m = RAYTREE__SHM_BUILD_REQUEST__INIT;
  m.region = region;
  m.n_rays = n;
  m.origins_offset = o_off;
  m.directions_offset = d_off;
  m.out_offset = out_off;
  m.out_size = out_size;
  uint8_t meta[128];
  size_t len = raytree__shm_build_request__pack(&m, meta);
  send_or_fail(sock, RT_MSG_BUILD_SHM_REQUEST, 7, meta, len, NULL, 0);
  return read_answer_of(sock);
}

/* Writes r's rays into a region at offset 0: origins, then directions. */
static rt_shm_batch_t fill_region(rt_region_t *g, const rt_rays_t *r,
                                  const rt_options_t *opt) {
  uint8_t *base = rt_region_data(g);
  memcpy(base, r->origins, 12 * r->n);
  memcpy(base + 12 * r->n, r->directions, 12 * r->n);
  uint64_t out = (24 * r->n + 63) / 64 * 64;
  rt_shm_batch_t b = {r->n, 0, 12 * r->n, out, rt_region_size(g) - out};
  (void)opt;
  return b;
}

static size_t region_bytes(size_t n, const rt_options_t *opt) {
  return (24 * n + 63) / 64 * 64 + rt_shm_out_bytes(n, opt);
}

/* One batch built into a region and inline: the trees byte for byte.
 * Returns the rays built. */
static uint64_t expect_same_tree(rt_client_t *c, rt_dist_t dist, size_t n,
                                 uint64_t seed, uint32_t leaf_size,
                                 int invalid_ray) {
  rt_error_t err;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, n), 0);
  rt_rays_generate(&r, dist, seed);
  if (invalid_ray)
    r.directions[3 * 5] = r.directions[3 * 5 + 1] = r.directions[3 * 5 + 2] = 0;
  rt_options_t opt;
  rt_options_default(&opt);
  opt.leaf_size = leaf_size;
  opt.want |= RT_WANT_NODE_BOUNDS;
  opt.invalid = RT_INVALID_SEPARATE;
  rt_region_t *g = rt_client_region_new(c, region_bytes(n, &opt), &err);
  assert_non_null(g);
  rt_shm_batch_t b = fill_region(g, &r, &opt);
  rt_tree_t shm, inl;
  assert_int_equal(rt_client_build_shm(c, g, &b, &opt, &shm, &err), RT_EOK);
  rt_batch_t batch = rt_rays_batch(&r);
  assert_int_equal(rt_client_build(c, &batch, &opt, &inl, &err), RT_EOK);
  char msg[256];
  if (rt_tree_diff(&shm, &inl, msg, sizeof(msg)))
    fail_msg("%s, %zu rays: %s", rt_dist_name(dist), n, msg);
  assert_true((uint8_t *)shm.perm >=
              (uint8_t *)rt_region_data(g) + b.out_offset);
  assert_true(shm.timings.total > 0);
  rt_tree_free(&inl);
  assert_int_equal(rt_client_region_free(c, g, &err), RT_EOK);
  rt_rays_free(&r);
  return 2 * (uint64_t)n;
}

/* Shared-memory trees are the inline trees, byte for byte, for every
 * distribution and with node bounds and invalid rays listed; and a tree
 * large enough that its leaves are walked while perm is copied into the
 * region (RT_WALK_MEANWHILE nodes). */
static void test_same_trees(void **state) {
  (void)state;
  rt_daemon_t d;
  assert_int_equal(rt_daemon_start(&d, NULL), 0);
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d.socket, &err);
  assert_non_null(c);
  rt_info_t info;
  assert_int_equal(rt_client_info(c, &info, &err), RT_EOK);
  assert_int_equal(info.max_regions, 16);
  assert_int_equal(info.max_shm_bytes, 1ull << 30);
  uint64_t rays = 0; /* built, shared-memory and inline alike */
  for (int dist = 0; dist < RT_DIST_COUNT; dist++)
    rays +=
        expect_same_tree(c, (rt_dist_t)dist, 3000 + 1000 * (size_t)dist,
                         11 + (uint64_t)dist, dist == 1 ? 1 : 16, dist == 2);
  rays += expect_same_tree(c, RT_DIST_UNIFORM, 300000, 3, 8, 1);
  assert_int_equal(rt_daemon_stat(&d, "rays"), rays);
  rt_client_close(c);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* Every wrong registration is refused with what to change, and the
 * connection stays usable. */
static void test_register_refusals(void **state) {
  (void)state;
  rt_daemon_t d;
  const char *extra[] = {"--max-shm-bytes", "1048576", "--max-regions", "2",
                         NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  int s = rt_daemon_raw_connect(&d);
  assert_true(s >= 0);
  rt_expect_error(rt_raw_register(s, NULL, 0, 0), "INVALID_ARGUMENT",
                  "without a file descriptor");
  rt_expect_alive(s);
  int two[2] = {make_memfd(4096, 1), make_memfd(4096, 1)};
  rt_expect_error(rt_raw_register(s, two, 2, 0), "INVALID_ARGUMENT",
                  "came with 2 file descriptors");
  rt_expect_alive(s);
  int p[2];
  assert_int_equal(pipe(p), 0);
  rt_expect_error(rt_raw_register(s, p, 1, 0), "INVALID_ARGUMENT",
                  "not a sealable memfd");
  int unsealable = make_memfd(4096, -1), unsealed = make_memfd(4096, 0);
  rt_expect_error(rt_raw_register(s, &unsealable, 1, 0), "INVALID_ARGUMENT",
                  "not sealed against shrinking");
  rt_expect_error(rt_raw_register(s, &unsealed, 1, 0), "INVALID_ARGUMENT",
                  "F_SEAL_SHRINK");
  int empty = make_memfd(0, 1), small = make_memfd(4096, 1);
  rt_expect_error(rt_raw_register(s, &empty, 1, 0), "INVALID_ARGUMENT",
                  "holds 0 bytes");
  rt_expect_error(rt_raw_register(s, &small, 1, 8192), "INVALID_ARGUMENT",
                  "holds 4096 bytes, not the 8192");
  char path[64];
  snprintf(path, sizeof(path), "/proc/self/fd/%d", small);
  int readonly = open(path, O_RDONLY);
  assert_true(readonly >= 0);
  rt_expect_error(rt_raw_register(s, &readonly, 1, 0), "INVALID_ARGUMENT",
                  "cannot map the memfd");
  int big = make_memfd(2 << 20, 1);
  rt_expect_error(rt_raw_register(s, &big, 1, 0), "BUSY", "--max-shm-bytes");
  /* The kernel keeps the seal: a registered file can never shrink. */
  assert_int_equal(ftruncate(small, 100), -1);
  assert_int_equal(errno, EPERM);
  rt_raw_answer_t r1 = rt_raw_register(s, &small, 1, 4096);
  rt_raw_answer_t r2 = rt_raw_register(s, &small, 1, 0);
  assert_int_equal(r1.type, RT_MSG_REGION);
  assert_int_equal(r1.size, 4096);
  assert_int_equal(r2.type, RT_MSG_REGION);
  assert_true(r2.region != r1.region);
  rt_expect_error(rt_raw_register(s, &small, 1, 0), "BUSY", "--max-regions");
  send_or_fail(s, RT_MSG_PING, 3, NULL, 0, &small, 1);
  rt_expect_error(read_answer_of(s), "INVALID_ARGUMENT",
                  "came with a PING frame");
  Raytree__UnregisterRegion u = RAYTREE__UNREGISTER_REGION__INIT;
  u.region = 99;
  uint8_t meta[16];
  size_t len = raytree__unregister_region__pack(&u, meta);
  send_or_fail(s, RT_MSG_UNREGISTER_REGION, 4, meta, len, NULL, 0);
  rt_expect_error(read_answer_of(s), "INVALID_ARGUMENT", "no region 99");
  u.region = r1.region;
  len = raytree__unregister_region__pack(&u, meta);
  send_or_fail(s, RT_MSG_UNREGISTER_REGION, 4, meta, len, NULL, 0);
  rt_raw_answer_t gone = read_answer_of(s);
  assert_int_equal(gone.type, RT_MSG_REGION);
  assert_int_equal(gone.size, 0);
  /* Its slot is free again. */
  assert_int_equal(rt_raw_register(s, &small, 1, 0).type, RT_MSG_REGION);
  int all[] = {two[0],   two[1], p[0],  p[1],     unsealable,
               unsealed, empty,  small, readonly, big};
  for (size_t i = 0; i < sizeof(all) / sizeof(*all); i++)
    close(all[i]);
  close(s);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* A build names ranges of a region: each out of range or misaligned
 * offset, an unknown region and an output area too small for any tree of
 * its rays are refused; one too small for this tree gets it inline. */
static void test_build_refusals(void **state) {
  (void)state;
  rt_daemon_t d;
  assert_int_equal(rt_daemon_start(&d, NULL), 0);
  int s = rt_daemon_raw_connect(&d);
  int fd = make_memfd(65536, 1);
  float *m = mmap(NULL, 65536, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
  assert_true(m != MAP_FAILED);
  for (int i = 0; i < 3 * 1000; i++)
    m[3000 + i] = i % 3 == 2 ? 1.0f : 0.01f * (float)(i % 7);
  rt_raw_answer_t r = rt_raw_register(s, &fd, 1, 0);
  assert_int_equal(r.type, RT_MSG_REGION);
  uint32_t g = r.region;
  rt_expect_error(shm_build(s, g + 1, 10, 0, 120, 0, 0), "INVALID_ARGUMENT",
                  "no region");
  rt_expect_error(shm_build(s, g, 1000, 60000, 12000, 24000, 4096),
                  "INVALID_ARGUMENT", "origins_offset 60000");
  rt_expect_error(shm_build(s, g, 1000, 0, UINT64_MAX - 3, 24000, 4096),
                  "INVALID_ARGUMENT", "outside the region of 65536 bytes");
  rt_expect_error(shm_build(s, g, 1000, 2, 12000, 24000, 4096),
                  "INVALID_ARGUMENT",
                  "origins_offset 2 is not a multiple of 4");
  rt_expect_error(shm_build(s, g, 1000, 0, 12000, 24004, 4096),
                  "INVALID_ARGUMENT",
                  "out_offset 24004 is not a multiple of 8");
  rt_expect_error(shm_build(s, g, 1000, 0, 12000, 24000, 65536),
                  "INVALID_ARGUMENT", "out_offset 24000 with 65536 bytes");
  /* Too small for any tree of 1000 rays: refused before the build. */
  rt_expect_error(shm_build(s, g, 1000, 0, 12000, 24000, 64),
                  "INVALID_ARGUMENT",
                  "out_size 64 cannot hold the answer of 1000 rays");
  /* Room for perm, not for the nodes: found once the tree is built, and
   * answered inline (a BUILD_RESPONSE with the arrays in its data
   * section), so the build is not lost, with nothing of the area written
   * (perm would go there first); on the device (1000 rays) and on the
   * host path (300). */
  uint8_t *out = (uint8_t *)m + 24000;
  memset(out, 0xab, 4000);
  rt_raw_answer_t big = shm_build(s, g, 1000, 0, 12000, 24000, 4000);
  assert_int_equal(big.type, RT_MSG_BUILD_RESPONSE);
  assert_true(big.data_len > 4000);
  rt_raw_answer_t host = shm_build(s, g, 300, 0, 12000, 24000, 1200);
  assert_int_equal(host.type, RT_MSG_BUILD_RESPONSE);
  assert_true(host.data_len > 1200);
  for (int i = 0; i < 4000; i++)
    if (out[i] != 0xab)
      fail_msg("an answer sent inline wrote byte %d of its output area", i);
  rt_expect_error(shm_build(s, g, 1u << 25, 0, 0, 0, 0), "TOO_LARGE",
                  "--max-rays");
  rt_expect_alive(s);
  rt_raw_answer_t ok = shm_build(s, g, 1000, 0, 12000, 24000, 65536 - 24000);
  assert_int_equal(ok.type, RT_MSG_BUILD_SHM_RESPONSE);
  /* Growing the file and punching out its pages changes nothing the
   * daemon maps: the rays read as zeros, which are invalid. */
  assert_int_equal(ftruncate(fd, 1 << 20), 0);
  assert_int_equal(
      fallocate(fd, FALLOC_FL_PUNCH_HOLE | FALLOC_FL_KEEP_SIZE, 0, 1 << 20), 0);
  rt_expect_error(shm_build(s, g, 1000, 0, 12000, 24000, 65536 - 24000),
                  "INVALID_RAY", "invalid");
  munmap(m, 65536);
  close(fd);
  close(s);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* A client whose connection breaks while its shared-memory build runs
 * gets nothing more written into its memory: the engine writes perm into
 * the output area itself (rt_engine_build_into), and the daemon tells it
 * the client is gone (conn_close). The connection is reset (closed with an
 * answer unread) right after the build of 2M rays is sent. */
static void test_gone_client_written_nothing(void **state) {
  (void)state;
  enum { N = 2097152 };
  rt_options_t opt;
  rt_options_default(&opt);
  uint64_t rays = (24 * (uint64_t)N + 63) / 64 * 64;
  uint64_t out = rt_shm_out_bytes(N, &opt), small = rt_shm_out_bytes(64, &opt);
  size_t bytes = (size_t)(rays + out + small);
  rt_daemon_t d;
  assert_int_equal(rt_daemon_start(&d, NULL), 0);
  int fd = make_memfd(bytes, 1);
  uint8_t *m = mmap(NULL, bytes, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
  assert_true(m != MAP_FAILED);
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, N), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 8);
  memcpy(m, r.origins, 12 * (size_t)N);
  memcpy(m + 12 * (size_t)N, r.directions, 12 * (size_t)N);
  rt_rays_free(&r);
  memset(m + rays, 0xab, (size_t)out);
  int s = rt_daemon_raw_connect(&d);
  rt_raw_answer_t reg = rt_raw_register(s, &fd, 1, 0);
  assert_int_equal(reg.type, RT_MSG_REGION);
  /* A small build whose answer stays unread, so that close() resets. */
  Raytree__ShmBuildRequest q = RAYTREE__SHM_BUILD_REQUEST__INIT;
  q.region = reg.region, q.n_rays = 64;
  q.origins_offset = 0, q.directions_offset = 12 * (uint64_t)N;
  q.out_offset = rays + out, q.out_size = small;
  uint8_t meta[128];
  send_or_fail(s, RT_MSG_BUILD_SHM_REQUEST, 7, meta,
               raytree__shm_build_request__pack(&q, meta), NULL, 0);
  struct pollfd pf = {s, POLLIN, 0};
  assert_int_equal(poll(&pf, 1, 60000), 1);
  q.n_rays = N, q.out_offset = rays, q.out_size = out;
  send_or_fail(s, RT_MSG_BUILD_SHM_REQUEST, 8, meta,
               raytree__shm_build_request__pack(&q, meta), NULL, 0);
  close(s);
  /* Dropped once built (clients_gone), or cancelled while still queued. */
  for (int waited = 0;; waited++) {
    uint64_t gone = rt_daemon_stat(&d, "clients_gone");
    uint64_t cancelled = rt_daemon_stat(&d, "builds_cancelled");
    if (gone != UINT64_MAX && cancelled != UINT64_MAX && gone + cancelled >= 1)
      break;
    if (waited > 24000)
      fail_msg("the gone client's build neither ended nor was cancelled");
    usleep(5000);
  }
  for (uint64_t i = 0; i < out; i++)
    if (m[rays + i] != 0xab)
      fail_msg("byte %llu of a gone client's output area was written",
               (unsigned long long)i);
  munmap(m, bytes);
  close(fd);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* Over TCP no descriptor can come: registrations and shared-memory builds
 * are refused, and the C client says so before asking. Mapped bytes count
 * against --max-buffered-bytes. */
static void test_tcp_and_budget(void **state) {
  (void)state;
  rt_daemon_t d;
  const char *extra[] = {
      "--tcp", "0", "--max-rays", "1000", "--max-buffered-bytes", "1", NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  int t = socket(AF_INET, SOCK_STREAM, 0);
  struct sockaddr_in sa = {0};
  sa.sin_family = AF_INET;
  sa.sin_port = htons((uint16_t)d.tcp_port);
  sa.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  assert_int_equal(connect(t, (struct sockaddr *)&sa, sizeof(sa)), 0);
  rt_expect_error(rt_raw_register(t, NULL, 0, 0), "INVALID_ARGUMENT",
                  "only on the Unix socket");
  rt_expect_error(shm_build(t, 1, 10, 0, 120, 240, 4096), "INVALID_ARGUMENT",
                  "only on the Unix socket");
  rt_expect_alive(t);
  close(t);
  rt_error_t err;
  rt_client_t *c = rt_client_connect_tcp("127.0.0.1", d.tcp_port, &err);
  assert_non_null(c);
  assert_null(rt_client_region_new(c, 4096, &err));
  assert_int_equal(err.code, RT_EINVALID_ARGUMENT);
  rt_client_close(c);
  /* --max-buffered-bytes is raised to one frame (24 * 1000 + 1 MiB + 128):
   * regions may never take that frame's room, so none fits. */
  int s = rt_daemon_raw_connect(&d);
  int small = make_memfd(4096, 1);
  rt_expect_error(rt_raw_register(s, &small, 1, 0), "BUSY",
                  "--max-frame-bytes");
  close(small);
  close(s);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* Review fault 4: regions of two connections may not take the room of one
 * largest frame out of --max-buffered-bytes: the second registration that
 * would is refused BUSY (naming the flags), and a third client's inline
 * build is still served. */
static void test_regions_leave_a_frame(void **state) {
  (void)state;
  rt_daemon_t d;
  /* One frame: 24 * 1000 + 1 MiB = 1072576 bytes; 4 MiB over all. */
  const char *extra[] = {"--max-rays", "1000", "--max-buffered-bytes",
                         "4194304", NULL};
  assert_int_equal(rt_daemon_start(&d, extra), 0);
  int s1 = rt_daemon_raw_connect(&d), s2 = rt_daemon_raw_connect(&d);
  int a = make_memfd(2 << 20, 1), b = make_memfd((2 << 20) - (16 << 10), 1);
  assert_int_equal(rt_raw_register(s1, &a, 1, 0).type, RT_MSG_REGION);
  rt_raw_answer_t second = rt_raw_register(s2, &b, 1, 0);
  rt_expect_error(second, "BUSY", "--max-buffered-bytes");
  assert_non_null(strstr(second.msg, "--max-frame-bytes"));
  int fits = make_memfd(768 << 10, 1); /* leaves the frame's room */
  assert_int_equal(rt_raw_register(s2, &fits, 1, 0).type, RT_MSG_REGION);
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d.socket, &err);
  assert_non_null(c);
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 1000), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 5);
  rt_batch_t batch = rt_rays_batch(&r);
  rt_options_t opt;
  rt_options_default(&opt);
  rt_tree_t t;
  if (rt_client_build(c, &batch, &opt, &t, &err) != RT_EOK)
    fail_msg("an inline build beside two regions: %s", err.msg);
  rt_tree_free(&t);
  rt_client_close(c);
  rt_rays_free(&r);
  close(a);
  close(b);
  close(fits);
  close(s1);
  close(s2);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* Review fault 6: a hugetlbfs memfd passes the seal checks, but a hole
 * punched in it may fault: only tmpfs memfds are registered. And 200
 * descriptors on one frame, of which libuv passes on 64, are reported as
 * "at least 64". */
static void test_register_tmpfs_only(void **state) {
  (void)state;
  rt_daemon_t d;
  assert_int_equal(rt_daemon_start(&d, NULL), 0);
  int s = rt_daemon_raw_connect(&d);
  int fds[200];
  int one = make_memfd(4096, 1);
  for (int i = 0; i < 200; i++)
    fds[i] = one;
  rt_expect_error(rt_raw_register(s, fds, 200, 0), "INVALID_ARGUMENT",
                  "came with at least 64 file descriptors");
  int two[2] = {one, one};
  rt_expect_error(rt_raw_register(s, two, 2, 0), "INVALID_ARGUMENT",
                  "came with 2 file descriptors");
  close(one);
  int huge =
      memfd_create("huge", MFD_CLOEXEC | MFD_HUGETLB | MFD_ALLOW_SEALING);
  if (huge >= 0 && (ftruncate(huge, 2 << 20) < 0 ||
                    fcntl(huge, F_ADD_SEALS, F_SEAL_SHRINK) < 0)) {
    close(huge);
    huge = -1;
  }
  if (huge >= 0) {
    rt_expect_error(rt_raw_register(s, &huge, 1, 0), "INVALID_ARGUMENT",
                    "not on tmpfs");
    close(huge);
  } else
    print_message("no hugetlbfs memfd here: its refusal is not tested\n");
  rt_expect_alive(s);
  close(s);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* A client may scribble over its rays (NaNs, garbage) while the daemon
 * builds from them: wrong trees for that client at worst, never a
 * crash. */
static void test_hostile_writer(void **state) {
  (void)state;
  rt_daemon_t d;
  assert_int_equal(rt_daemon_start(&d, NULL), 0);
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d.socket, &err);
  rt_options_t opt;
  rt_options_default(&opt);
  opt.invalid = RT_INVALID_SEPARATE;
  size_t n = 100000;
  rt_region_t *g = rt_client_region_new(c, region_bytes(n, &opt), &err);
  assert_non_null(g);
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, n), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 5);
  rt_shm_batch_t b = fill_region(g, &r, &opt);
  pid_t child = fork();
  if (child == 0) { /* the scribbler: writes through its own mapping */
    uint32_t *w = rt_region_data(g);
    uint64_t seed = 1;
    for (;;)
      for (size_t i = 0; i < 6 * n; i++)
        w[i] = (uint32_t)rt_rng_next(&seed) | (i % 7 ? 0 : 0x7fc00000u);
  }
  for (int i = 0; i < 20; i++) {
    rt_tree_t t;
    rt_code_t rc = rt_client_build_shm(c, g, &b, &opt, &t, &err);
    assert_true(rc == RT_EOK || rc == RT_EINVALID_RAY);
    if (rc == RT_EOK)
      assert_true(t.n_valid + t.n_invalid == n);
  }
  kill(child, SIGKILL);
  waitpid(child, NULL, 0);
  assert_int_equal(rt_client_ping(c, &err), RT_EOK);
  rt_client_close(c);
  assert_int_equal(rt_client_region_free(NULL, g, &err), RT_EOK);
  rt_rays_free(&r);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

/* The daemon's open descriptors (their targets, sorted into one string)
 * and its mappings of files (the count of lines naming a file, and of
 * memfd lines). Anonymous mappings are the allocators' (glibc's arenas,
 * ASan's shadow), made and dropped as they see fit: a region that stays
 * mapped is a file line, "/memfd:... (deleted)". */
typedef struct {
  char fds[8192];
  int maps, memfd_maps;
} footprint_t;

static int by_name(const struct dirent **a, const struct dirent **b) {
  return strcmp((*a)->d_name, (*b)->d_name);
}

static footprint_t footprint(pid_t pid) {
  footprint_t f = {{0}, 0, 0};
  char path[64], target[256], line[512];
  snprintf(path, sizeof(path), "/proc/%d/fd", (int)pid);
  struct dirent **names;
  int n = scandir(path, &names, NULL, by_name);
  for (int i = 0; i < n; i++) {
    char link[320];
    snprintf(link, sizeof(link), "%s/%s", path, names[i]->d_name);
    ssize_t len = readlink(link, target, sizeof(target) - 1);
    target[len > 0 ? len : 0] = '\0';
    /* socket:[inode] differs per connection; the kind is what counts. */
    char *inode = strchr(target, '[');
    if (inode && strncmp(target, "socket:", 7) == 0)
      *inode = '\0';
    size_t at = strlen(f.fds);
    snprintf(f.fds + at, sizeof(f.fds) - at, "%s=%s ", names[i]->d_name,
             target);
    free(names[i]);
  }
  free(names);
  snprintf(path, sizeof(path), "/proc/%d/maps", (int)pid);
  FILE *m = fopen(path, "r");
  while (m && fgets(line, sizeof(line), m)) {
    f.maps += strchr(line, '/') != NULL;
    f.memfd_maps += strstr(line, "/memfd:") != NULL;
  }
  if (m)
    fclose(m);
  return f;
}

static long env_count(const char *name, long dflt) {
  const char *v = getenv(name);
  return v && atol(v) > 0 ? atol(v) : dflt;
}

/* One client's work: region registered, requests through it, the region
 * swapped for a new one every 50. */
static void many_requests(const rt_daemon_t *d, long requests) {
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d->socket, &err);
  assert_non_null(c);
  rt_options_t opt;
  rt_options_default(&opt);
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 2000), 0);
  rt_rays_generate(&r, RT_DIST_CAMERA, 3);
  rt_region_t *g = NULL;
  rt_shm_batch_t b;
  for (long i = 0; i < requests; i++) {
    if (i % 50 == 0) {
      assert_int_equal(rt_client_region_free(c, g, &err), RT_EOK);
      assert_non_null(
          g = rt_client_region_new(c, region_bytes(r.n, &opt), &err));
      b = fill_region(g, &r, &opt);
    }
    rt_tree_t t;
    if (rt_client_build_shm(c, g, &b, &opt, &t, &err) != RT_EOK)
      fail_msg("shared-memory build %ld: %s: %s", i, rt_code_name(err.code),
               err.msg);
    assert_int_equal(t.n_valid, r.n);
  }
  rt_client_close(c); /* the daemon unmaps g with the connection */
  rt_client_region_free(NULL, g, &err);
  rt_rays_free(&r);
}

/* A child that registers a region, sends a big build and waits to be
 * killed; it says on `ready` when its build is sent. */
static void doomed_client(const rt_daemon_t *d, int ready, size_t n) {
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d->socket, &err);
  rt_options_t opt;
  rt_options_default(&opt);
  rt_region_t *g =
      c ? rt_client_region_new(c, region_bytes(n, &opt), &err) : NULL;
  if (g != NULL) {
    float *o = rt_region_data(g);
    for (size_t i = 0; i < 6 * n; i++)
      o[i] = i >= 3 * n && i % 3 == 2 ? 1.0f : 0.001f * (float)(i % 997);
    rt_shm_batch_t b = {n, 0, 12 * n, 24 * n, rt_region_size(g) - 24 * n};
    rt_client_send_build_shm(c, g, &b, &opt, NULL, &err);
  }
  if (write(ready, "x", 1) != 1)
    _exit(1);
  pause();
  _exit(0);
}

/* Waits until d has closed every connection but `watch` (its own count,
 * the Stats answer's `connections`, asked over watch, which stays open
 * from before the first footprint to after the last, so that asking
 * opens and closes nothing) and runs no build; then polls until d's
 * footprint is `want` again (builds of killed clients may still be
 * releasing their regions), or with want NULL until it holds no region
 * and is the same twice in a row: the last one seen. A snapshot taken
 * while the daemon was still closing a connection once caught its
 * descriptor: fd 13 in "before", gone "after". */
static footprint_t settle(const rt_daemon_t *d, int watch,
                          const footprint_t *want) {
  assert_int_equal(rt_daemon_wait_conns(d, watch, 0, 60), 0);
  footprint_t now = footprint(d->pid), last = now;
  for (double t0 = rt_now_s(); rt_now_s() - t0 < 30;) {
    const footprint_t *w = want ? want : &last;
    if (now.memfd_maps == 0 && !strcmp(now.fds, w->fds) &&
        now.maps == w->maps && (want || now.maps > 0))
      break;
    usleep(100000);
    last = now;
    now = footprint(d->pid);
  }
  /* Nothing opened meanwhile: the footprint is of an idle daemon. */
  assert_int_equal(rt_daemon_wait_conns(d, watch, 0, 0), 0);
  if (getenv("RT_SHM_VERBOSE"))
    fprintf(stderr, "settle: maps %d memfd %d fds %s\n", now.maps,
            now.memfd_maps, now.fds);
  return now;
}

/* The same descriptors and mappings before and after many requests,
 * regions swapped, and clients killed with builds queued or running. */
static void test_no_leaks(void **state) {
  (void)state;
  long requests = env_count("RT_SHM_REQUESTS", 600);
  long kills = env_count("RT_SHM_KILLS", 16);
  rt_daemon_t d;
  /* The daemon's own warm-up launches every kernel: PoCL maps each one's
   * code at its first launch, which is no leak. */
  const char *const warm[] = {"--warm-rays", "200000", NULL};
  assert_int_equal(rt_daemon_start(&d, warm), 0);
  int watch = rt_daemon_raw_connect(&d); /* in both footprints */
  assert_true(watch >= 0);
  many_requests(&d, 60); /* warm: the device, its buffers, malloc arenas */
  footprint_t before = settle(&d, watch, NULL);
  assert_int_equal(before.memfd_maps, 0);
  many_requests(&d, requests);
  /* Descriptors the daemon must close unused: two with a registration,
   * one with a Ping, one that is no memfd. */
  int s = rt_daemon_raw_connect(&d);
  for (int i = 0; i < 20; i++) {
    int two[2] = {make_memfd(4096, 1), make_memfd(4096, 1)}, p[2];
    assert_int_equal(pipe(p), 0);
    rt_expect_error(rt_raw_register(s, two, 2, 0), "INVALID_ARGUMENT",
                    "came with");
    send_or_fail(s, RT_MSG_PING, 3, NULL, 0, two, 1);
    rt_expect_error(read_answer_of(s), "INVALID_ARGUMENT", "PING");
    rt_expect_error(rt_raw_register(s, p, 1, 0), "INVALID_ARGUMENT", "memfd");
    close(two[0]), close(two[1]), close(p[0]), close(p[1]);
  }
  close(s);
  for (long k = 0; k < kills; k++) {
    int p[2];
    assert_int_equal(pipe(p), 0);
    pid_t child = fork();
    if (child == 0) {
      close(p[0]);
      doomed_client(&d, p[1], k % 2 ? 200000 : 20000);
    }
    close(p[1]);
    char x;
    assert_int_equal(read(p[0], &x, 1), 1);
    if (k % 3 == 0)
      usleep(20000); /* some die with their build running */
    kill(child, SIGKILL);
    waitpid(child, NULL, 0);
    close(p[0]);
  }
  footprint_t after = settle(&d, watch, &before);
  if (strcmp(before.fds, after.fds))
    fail_msg("descriptors before: %s\nafter: %s", before.fds, after.fds);
  assert_int_equal(after.memfd_maps, 0);
  assert_int_equal(after.maps, before.maps);
  close(watch);
  assert_true(rt_daemon_stat(&d, "builds") >= (uint64_t)requests);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

static const char *argv0;

/* Runs a tool beside this program with args; its exit status, and its
 * stdout in out. */
static int run_tool(const char *tool, const char *args, char *out, size_t len) {
  char path[4200], cmd[8600];
  rt_sibling_path(argv0, tool, path, sizeof(path));
  snprintf(cmd, sizeof(cmd), "%s %s 2>/dev/null", path, args);
  FILE *p = popen(cmd, "r");
  assert_non_null(p);
  size_t got = fread(out, 1, len - 1, p);
  out[got] = '\0';
  return pclose(p);
}

/* raytree-load --shm checks every answer it gets through shared memory;
 * the overlap example traces from its regions. */
static void test_tools(void **state) {
  (void)state;
  rt_daemon_t d;
  assert_int_equal(rt_daemon_start(&d, NULL), 0);
  char args[600], out[16384];
  snprintf(args, sizeof(args),
           "--socket %s --shm --connections 2 --inflight 3 --rays 20000 "
           "--requests 24 --json",
           d.socket);
  assert_int_equal(run_tool("raytree-load", args, out, sizeof(out)), 0);
  assert_non_null(strstr(out, "\"requests\": 24,"));
  assert_non_null(strstr(out, "\"errors\": {}"));
  assert_non_null(strstr(out, "\"wrong\": 0}"));
  assert_non_null(strstr(out, "\"sent_bytes_per_s\": ")); /* headers only */
  snprintf(args, sizeof(args), "--socket %s --rays 20000 --batches 4 --work 1",
           d.socket);
  assert_int_equal(run_tool("raytree-overlap", args, out, sizeof(out)), 0);
  assert_non_null(strstr(out, "4 batches of 20000 rays"));
  assert_true(rt_daemon_stat(&d, "builds") >= 28);
  assert_int_equal(rt_daemon_stop(&d, SIGTERM), 0);
}

int main(int argc, char **argv) {
  (void)argc;
  signal(SIGPIPE, SIG_IGN);
  argv0 = argv[0];
  rt_daemon_locate(argv[0]);
  if (getenv("RT_TEST_FILTER")) /* one test, e.g. for repeated runs */
    cmocka_set_test_filter(getenv("RT_TEST_FILTER"));
  const struct CMUnitTest tests[] = {
      cmocka_unit_test(test_same_trees),
      cmocka_unit_test(test_register_refusals),
      cmocka_unit_test(test_build_refusals),
      cmocka_unit_test(test_gone_client_written_nothing),
      cmocka_unit_test(test_tcp_and_budget),
      cmocka_unit_test(test_regions_leave_a_frame),
      cmocka_unit_test(test_register_tmpfs_only),
      cmocka_unit_test(test_hostile_writer),
      cmocka_unit_test(test_no_leaks),
      cmocka_unit_test(test_tools),
  };
  return cmocka_run_group_tests(tests, NULL, NULL);
}
