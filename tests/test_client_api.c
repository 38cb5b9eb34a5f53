/* The C client's API without traps: NULL
 * options are the defaults in every call that takes them; a
 * shared-memory answer is a view that rt_tree_free frees nothing of;
 * rt_shm_layout and rt_client_region_for_rays lay a region out, and
 * rt_shm_out_bytes is an upper bound that every real tree fits, the hard
 * ones included; a call's timeout is a deadline on the whole call, send
 * and receive. RT_API_MEASURE=1 prints the bound against real answers at
 * 1M rays (test_measure). */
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

#include "client/rays/rays.h"
#include "proto/codec.h"
#include "proto/frame.h"
#include "proto/util.h"
#include "raytree/client.h"
#include "tests/support/daemon.h"
#include "tests/support/fake.h"

/* --- a real daemon ------------------------------------------------------ */

static rt_client_t *connect_real(rt_daemon_t *d) {
  assert_int_equal(rt_daemon_start(d, NULL), 0);
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d->socket, &err);
  if (c == NULL)
    fail_msg("connect: %s", err.msg);
  return c;
}

static void stop_real(rt_daemon_t *d, rt_client_t *c) {
  rt_client_close(c);
  assert_int_equal(rt_daemon_stop(d, SIGTERM), 0);
}

/* A shared-memory build of r's rays in a region of its own, laid out by
 * rt_client_region_for_rays: *t is a view into *g. */
static rt_code_t shm_build(rt_client_t *c, const rt_rays_t *r,
                           const rt_options_t *opt, rt_region_t **g,
                           rt_tree_t *t, rt_error_t *err) {
  rt_shm_batch_t b;
  *g = rt_client_region_for_rays(c, r->n, opt, &b, err);
  if (*g == NULL)
    fail_msg("region for %zu rays: %s", r->n, err->msg);
  memcpy(rt_shm_origins(*g, &b), r->origins, 12 * r->n);
  memcpy(rt_shm_directions(*g, &b), r->directions, 12 * r->n);
  return rt_client_build_shm(c, *g, &b, opt, t, err);
}

/* Item 1: NULL options are the defaults everywhere, never a crash. */
static void test_null_options(void **state) {
  (void)state;
  rt_daemon_t d;
  rt_client_t *c = connect_real(&d);
  rt_error_t err;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 3000), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 5);
  rt_batch_t batch = rt_rays_batch(&r);
  rt_options_t def;
  rt_options_default(&def);
  assert_int_equal(rt_options_check(NULL, &err), RT_EOK);
  assert_int_equal(rt_shm_out_bytes(3000, NULL), rt_shm_out_bytes(3000, &def));
  assert_int_equal(rt_tree_max_nodes(3000, NULL),
                   rt_tree_max_nodes(3000, &def));
  rt_tree_t with_null, with_def, sent, shm;
  assert_int_equal(rt_client_build(c, &batch, NULL, &with_null, &err), RT_EOK);
  assert_int_equal(rt_client_build(c, &batch, &def, &with_def, &err), RT_EOK);
  char msg[256];
  if (rt_tree_diff(&with_null, &with_def, msg, sizeof(msg)))
    fail_msg("NULL options are not the defaults: %s", msg);
  uint32_t id;
  assert_int_equal(rt_client_send_build(c, &batch, NULL, &id, &err), RT_EOK);
  assert_int_equal(rt_client_recv_build(c, NULL, &sent, &err), RT_EOK);
  assert_int_equal(rt_tree_diff(&sent, &with_def, msg, sizeof(msg)), 0);
  rt_region_t *g;
  assert_int_equal(shm_build(c, &r, NULL, &g, &shm, &err), RT_EOK);
  if (rt_tree_diff(&shm, &with_def, msg, sizeof(msg)))
    fail_msg("a shared-memory build with NULL options: %s", msg);
  rt_shm_batch_t b;
  assert_int_equal(rt_shm_layout(3000, NULL, 0, &b),
                   rt_shm_layout(3000, &def, 0, &b));
  assert_int_equal(rt_client_send_build_shm(c, g, &b, NULL, &id, &err), RT_EOK);
  rt_tree_free(&shm);
  assert_int_equal(rt_client_recv_build(c, NULL, &shm, &err), RT_EOK);
  rt_tree_free(&shm);
  assert_int_equal(rt_client_region_free(c, g, &err), RT_EOK);
  rt_tree_free(&with_null);
  rt_tree_free(&with_def);
  rt_tree_free(&sent);
  rt_rays_free(&r);
  stop_real(&d, c);
}

/* Item 2: a shared-memory answer knows it is a view; rt_tree_free (and
 * rt_tree_keep_wanted) free nothing of the region, which stays intact. */
static void test_view_free(void **state) {
  (void)state;
  rt_daemon_t d;
  rt_client_t *c = connect_real(&d);
  rt_error_t err;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 5000), 0);
  rt_rays_generate(&r, RT_DIST_HEMISPHERE, 9);
  rt_options_t opt;
  rt_options_default(&opt);
  opt.want |= RT_WANT_NODE_BOUNDS;
  rt_region_t *g;
  rt_tree_t t, inl;
  assert_int_equal(shm_build(c, &r, &opt, &g, &t, &err), RT_EOK);
  assert_int_equal(t.view, 1);
  rt_batch_t batch = rt_rays_batch(&r);
  assert_int_equal(rt_client_build(c, &batch, &opt, &inl, &err), RT_EOK);
  assert_int_equal(inl.view, 0);
  const uint32_t *perm = t.perm, *leaves = t.leaves;
  const uint32_t n_valid = t.n_valid, n_leaves = t.n_leaves;
  rt_tree_keep_wanted(&t, RT_WANT_NODES); /* drops leaves: never free()s */
  assert_null(t.leaves);
  rt_tree_free(&t); /* aborted ("double free or corruption") before */
  assert_null(t.perm);
  assert_int_equal(t.n_valid, 0);
  assert_int_equal(t.view, 0);
  rt_tree_free(&t); /* a freed tree again, and NULL, are no-ops */
  rt_tree_free(NULL);
  /* The answer is still in the region, untouched. */
  assert_memory_equal(perm, inl.perm, 4 * (size_t)n_valid);
  assert_memory_equal(leaves, inl.leaves, 4 * (size_t)n_leaves);
  rt_tree_free(&inl);
  assert_int_equal(rt_client_region_free(c, g, &err), RT_EOK);
  rt_rays_free(&r);
  stop_real(&d, c);
}

/* A shared-memory build whose tree does not fit its output area is not
 * lost: the daemon answers it inline, and the client hands back a tree of
 * its own (view 0), equal to the inline build's, with nothing of the
 * area written. */
static void test_small_area_answered_inline(void **state) {
  (void)state;
  rt_daemon_t d;
  rt_client_t *c = connect_real(&d);
  rt_error_t err;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 20000), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 11);
  rt_options_t opt;
  rt_options_default(&opt);
  rt_shm_batch_t b;
  rt_region_t *g = rt_client_region_for_rays(c, r.n, &opt, &b, &err);
  assert_non_null(g);
  memcpy(rt_shm_origins(g, &b), r.origins, 12 * r.n);
  memcpy(rt_shm_directions(g, &b), r.directions, 12 * r.n);
  b.out_size = 4 * r.n; /* perm alone fits, the nodes do not */
  uint8_t *area = (uint8_t *)rt_region_data(g) + b.out_offset;
  memset(area, 0xab, (size_t)b.out_size);
  rt_tree_t t, inl;
  assert_int_equal(rt_client_build_shm(c, g, &b, &opt, &t, &err), RT_EOK);
  assert_int_equal(t.view, 0);
  for (uint64_t i = 0; i < b.out_size; i++)
    if (area[i] != 0xab)
      fail_msg("byte %llu of the output area was written",
               (unsigned long long)i);
  rt_batch_t batch = rt_rays_batch(&r);
  assert_int_equal(rt_client_build(c, &batch, &opt, &inl, &err), RT_EOK);
  assert_int_equal(t.n_nodes, inl.n_nodes);
  assert_memory_equal(t.perm, inl.perm, 4 * (size_t)inl.n_valid);
  assert_memory_equal(t.first, inl.first, 4 * (size_t)inl.n_nodes);
  rt_tree_free(&t); /* its own arrays: freed */
  rt_tree_free(&inl);
  assert_int_equal(rt_client_region_free(c, g, &err), RT_EOK);
  rt_rays_free(&r);
  stop_real(&d, c);
}

/* Item 3: rt_shm_layout's offsets are aligned, in order and disjoint, and
 * the region rt_client_region_for_rays makes is its size. */
static void test_layout(void **state) {
  (void)state;
  rt_shm_batch_t b, next;
  const uint64_t end = rt_shm_layout(1001, NULL, 10, &b);
  assert_int_equal(b.n, 1001);
  assert_int_equal(b.origins_offset, 64);
  assert_int_equal(b.directions_offset % 64, 0);
  assert_true(b.directions_offset >= b.origins_offset + 12 * 1001);
  assert_int_equal(b.out_offset % 64, 0);
  assert_true(b.out_offset >= b.directions_offset + 12 * 1001);
  assert_int_equal(b.out_size, rt_shm_out_bytes(1001, NULL));
  assert_int_equal(b.out_size % 8, 0);
  assert_int_equal(end, b.out_offset + b.out_size);
  assert_true(rt_shm_layout(5, NULL, end, &next) > end);
  assert_true(next.origins_offset >= end);
  rt_daemon_t d;
  rt_client_t *c = connect_real(&d);
  rt_error_t err;
  rt_region_t *g = rt_client_region_for_rays(c, 1001, NULL, &b, &err);
  assert_non_null(g);
  assert_int_equal(rt_region_size(g), rt_shm_layout(1001, NULL, 0, &next));
  assert_ptr_equal(rt_shm_origins(g, &b), rt_region_data(g));
  assert_ptr_equal((char *)rt_shm_directions(g, &b),
                   (char *)rt_region_data(g) + b.directions_offset);
  b.directions_offset = rt_region_size(g) - 8; /* rays past its end */
  assert_null(rt_shm_directions(g, &b));
  assert_int_equal(rt_client_region_free(c, g, &err), RT_EOK);
  stop_real(&d, c);
}

/* --- the bound of rt_shm_out_bytes -------------------------------------- */

/* The most nodes the proof of client.c allows, recomputed here from the
 * same two facts so that a slip in either copy shows. */
static uint64_t nodes_allowed(uint64_t n, uint32_t leaf, uint32_t depth) {
  uint64_t q = n / ((uint64_t)leaf + 1), split = q < 6 ? q : 6, a = 0, s = 0;
  for (uint32_t l = 1; l <= depth; l++) {
    uint64_t level = split * 32 < n ? split * 32 : n;
    a += level;
    split = l < depth ? (level < q ? level : q) : 0;
    s += split;
  }
  return 6 + (a < n + s ? a : n + s);
}

/* Rays that make the most nodes: pairs of equal rays chain down to
 * max_depth at leaf_size 1 (11 nodes a pair). */
static void equal_pairs(rt_rays_t *r, uint64_t seed) {
  rt_rays_generate(r, RT_DIST_UNIFORM, seed);
  for (size_t i = 1; i < r->n; i += 2) {
    memcpy(r->origins + 3 * i, r->origins + 3 * (i - 1), 12);
    memcpy(r->directions + 3 * i, r->directions + 3 * (i - 1), 12);
  }
}

/* One build in an output area of exactly rt_shm_out_bytes: it fits, and
 * its nodes are within the bound. Returns the answer's bytes. */
static uint64_t expect_fits(rt_client_t *c, const rt_rays_t *r,
                            const rt_options_t *opt, const char *what) {
  rt_error_t err;
  rt_region_t *g;
  rt_tree_t t;
  if (shm_build(c, r, opt, &g, &t, &err) != RT_EOK)
    fail_msg("%s, leaf_size %u, max_depth %u: %s", what, opt->leaf_size,
             opt->max_depth, err.msg);
  uint64_t bytes = rt_proto_tree_bytes(&t);
  assert_true(bytes <= rt_shm_out_bytes(r->n, opt));
  uint64_t allowed = nodes_allowed(r->n, opt->leaf_size, opt->max_depth);
  assert_int_equal(rt_tree_max_nodes(r->n, opt), allowed);
  assert_true(t.n_nodes <= allowed);
  rt_tree_free(&t);
  assert_int_equal(rt_client_region_free(c, g, &err), RT_EOK);
  return bytes;
}

/* Every distribution of client/rays/rays.h and equal pairs, at leaf_size 1, 2
 * and 64, with node bounds and invalid rays listed, and at a shallow
 * max_depth: each answer fits the bound. Equal pairs at leaf_size 1
 * make 5 nodes a ray, over the estimate rt_shm_out_bytes gave before (2
 * a ray), whose area lost the build. */
static void test_out_bytes_bound(void **state) {
  (void)state;
  rt_daemon_t d;
  rt_client_t *c = connect_real(&d);
  const uint32_t leaves[] = {1, 2, 64};
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 20000), 0);
  for (int dist = 0; dist <= RT_DIST_COUNT; dist++)
    for (size_t k = 0; k < sizeof(leaves) / sizeof(*leaves); k++) {
      rt_options_t opt;
      rt_options_default(&opt);
      opt.leaf_size = leaves[k];
      opt.want |= RT_WANT_NODE_BOUNDS;
      opt.invalid = RT_INVALID_SEPARATE;
      if (dist == RT_DIST_COUNT)
        equal_pairs(&r, 7);
      else
        rt_rays_generate(&r, (rt_dist_t)dist, 3 + (uint64_t)dist);
      const char *what =
          dist == RT_DIST_COUNT ? "equal pairs" : rt_dist_name((rt_dist_t)dist);
      uint64_t bytes = expect_fits(c, &r, &opt, what);
      if (dist == RT_DIST_COUNT && leaves[k] == 1)
        assert_true(bytes > 8 * 20000 + (6 + 2 * 20000) * 66);
      opt.max_depth = 2; /* the levels' bound (a) at work */
      expect_fits(c, &r, &opt, what);
    }
  rt_rays_free(&r);
  stop_real(&d, c);
}

/* The bound and the answers at 1M rays, printed (RT_API_MEASURE=1). */
static void test_measure(void **state) {
  (void)state;
  if (getenv("RT_API_MEASURE") == NULL)
    skip();
  rt_daemon_t d;
  rt_client_t *c = connect_real(&d);
  const size_t n = 1u << 20;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, n), 0);
  const uint32_t leaves[] = {64, 16, 1};
  for (int dist = 0; dist <= RT_DIST_COUNT; dist++)
    for (size_t k = 0; k < 3; k++)
      for (int nb = 0; nb < 2; nb++) {
        rt_options_t opt;
        rt_options_default(&opt);
        opt.leaf_size = leaves[k];
        opt.want |= nb ? RT_WANT_NODE_BOUNDS : 0;
        if (dist == RT_DIST_COUNT)
          equal_pairs(&r, 7);
        else
          rt_rays_generate(&r, (rt_dist_t)dist, 1);
        /* The estimate before: 8 a ray, 26 (+40) a node, 2n*16/leaf. */
        uint64_t nodes =
            6 + (leaves[k] < 16 ? 2 * n : 2 * n * 16 / leaves[k] + 1);
        uint64_t old = 8 * n + nodes * (26 + 40 * nb) + 128;
        uint64_t got = expect_fits(c, &r, &opt, "measure");
        uint64_t now = rt_shm_out_bytes(n, &opt);
        print_message("%-12s leaf %2u%s: answer %6.2f MB, old estimate %6.2f "
                      "MB (%.2fx), bound %6.2f MB (%.2fx)\n",
                      dist == RT_DIST_COUNT ? "equal-pairs"
                                            : rt_dist_name((rt_dist_t)dist),
                      leaves[k], nb ? " +nb" : "    ", got / 1e6, old / 1e6,
                      (double)old / (double)got, now / 1e6,
                      (double)now / (double)got);
      }
  rt_rays_free(&r);
  stop_real(&d, c);
}

/* --- the deadline, against a fake daemon --------------------------------- */

/* A fake daemon serving with serve, and a client of it. */
static rt_client_t *fake_start(rt_fake_t *f, rt_serve_fn serve,
                               int timeout_ms) {
  rt_fake_start(f, serve);
  return rt_fake_connect(f, timeout_ms);
}

static void fake_stop(rt_fake_t *f, rt_client_t *c) {
  rt_client_close(c); /* the fakes serve until the client hangs up */
  rt_fake_stop(f);
}

/* Reads a Ping's 24-byte header, then sends its Pong a byte every 20 ms:
 * steady progress, 0.5 s in all. */
static void serve_trickle_pong(int fd) {
  uint8_t hdr[RT_FRAME_HEADER_SIZE];
  size_t got = 0;
  while (got < sizeof(hdr)) {
    ssize_t r = read(fd, hdr + got, sizeof(hdr) - got);
    if (r <= 0)
      return;
    got += (size_t)r;
  }
  rt_frame_header_t h;
  if (rt_frame_header_read(hdr, &h, NULL) != RT_EOK)
    return;
  rt_encoded_t e;
  if (rt_proto_encode_pong(NULL, 0, h.request_id, &e) != RT_EOK)
    return;
  for (size_t i = 0; i < e.head_len; i++) {
    if (send(fd, e.head + i, 1, MSG_NOSIGNAL) != 1)
      break;
    usleep(20000);
  }
  rt_encoded_free(&e);
  char b;
  while (read(fd, &b, 1) > 0)
    ;
}

/* Reads 4 KiB every 20 ms until the client hangs up: a request of MBs
 * keeps moving, far slower than the deadline allows. */
static void serve_slow_reader(int fd) {
  char buf[4096];
  for (;;) {
    if (read(fd, buf, sizeof(buf)) <= 0)
      return;
    usleep(20000);
  }
}

/* Item 6: the timeout is a deadline on the whole call, however steadily
 * bytes flow, on the answer's side and on the request's; the error says
 * so. */
static void test_deadline(void **state) {
  (void)state;
  rt_fake_t f;
  rt_error_t err;
  rt_client_t *c = fake_start(&f, serve_trickle_pong, 250);
  double t0 = rt_now_s();
  assert_int_equal(rt_client_ping(c, &err), RT_EIO);
  double waited = rt_now_s() - t0;
  assert_true(waited >= 0.24 && waited < 1.0); /* the Pong takes 0.5 s */
  if (strstr(err.msg, "did not complete within the 250 ms timeout") == NULL)
    fail_msg("the timeout's message: %s", err.msg);
  fake_stop(&f, c);

  c = fake_start(&f, serve_slow_reader, 250);
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 200000), 0); /* 4.8 MB: 24 s */
  rt_rays_generate(&r, RT_DIST_UNIFORM, 1);
  rt_batch_t batch = rt_rays_batch(&r);
  rt_tree_t t;
  t0 = rt_now_s();
  assert_int_equal(rt_client_build(c, &batch, NULL, &t, &err), RT_EIO);
  waited = rt_now_s() - t0;
  assert_true(waited >= 0.24 && waited < 2.0); /* the send takes 24 s */
  assert_non_null(strstr(err.msg, "sending to raytreed"));
  assert_non_null(strstr(err.msg, "did not complete within the 250 ms"));
  rt_rays_free(&r);
  fake_stop(&f, c);
}

int main(int argc, char **argv) {
  (void)argc;
  rt_daemon_locate(argv[0]);
  const struct CMUnitTest tests[] = {
      cmocka_unit_test(test_null_options),
      cmocka_unit_test(test_view_free),
      cmocka_unit_test(test_small_area_answered_inline),
      cmocka_unit_test(test_layout),
      cmocka_unit_test(test_out_bytes_bound),
      cmocka_unit_test(test_deadline),
      cmocka_unit_test(test_measure),
  };
  return cmocka_run_group_tests(tests, NULL, NULL);
}
