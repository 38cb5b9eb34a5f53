/* Unit tests of the message codec (proto/codec.c) on bytes, no sockets:
 * what each encoder writes, read back with protobuf-c, and every refusal
 * of the BuildRequest decoder with the option it names. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include <cmocka.h>

#include "client/rays/rays.h"
#include "proto/codec.h"
#include "proto/raytree.pb-c.h"
#include "raytree/version.h"
#include "server/engine/engine.h"

/* Packs a BuildRequest meta with n rays and the options given. */
static size_t pack_request(uint8_t *buf, uint32_t n,
                           const Raytree__Options *o) {
  Raytree__BuildRequest req = RAYTREE__BUILD_REQUEST__INIT;
  req.n_rays = n;
  req.options = (Raytree__Options *)o;
  return raytree__build_request__pack(&req, buf);
}

static rt_code_t decode(const uint8_t *meta, size_t len, uint64_t data_len,
                        uint32_t max_rays, rt_options_t *opt, uint32_t *n,
                        rt_error_t *err) {
  rt_proto_limits_t limits = {max_rays};
  return rt_proto_decode_build(meta, len, data_len, &limits, opt, n, err);
}

static void test_decode_defaults(void **state) {
  (void)state;
  uint8_t meta[64];
  size_t len = pack_request(meta, 10, NULL);
  rt_options_t opt, def;
  rt_options_default(&def);
  uint32_t n = 0;
  rt_error_t err;
  assert_int_equal(decode(meta, len, 240, 100, &opt, &n, &err), RT_EOK);
  assert_int_equal(n, 10);
  assert_memory_equal(&opt, &def, sizeof(opt));
}

static void test_decode_options(void **state) {
  (void)state;
  Raytree__Options o = RAYTREE__OPTIONS__INIT;
  o.has_leaf_size = o.has_max_depth = o.has_uv_bounds = o.has_invalid = 1;
  o.has_want_nodes = o.has_want_node_bounds = 1;
  o.leaf_size = 7;
  o.max_depth = 3;
  o.uv_bounds = RAYTREE__UV_BOUNDS__UV_FULL;
  o.invalid = RAYTREE__INVALID_POLICY__INVALID_SEPARATE;
  o.want_nodes = 0;
  o.want_node_bounds = 1;
  o.has_leaf_order = 1;
  o.leaf_order = RAYTREE__LEAF_ORDER__LEAF_ORDER_INDEX;
  uint8_t meta[64];
  size_t len = pack_request(meta, 2, &o);
  rt_options_t opt;
  uint32_t n;
  rt_error_t err;
  assert_int_equal(decode(meta, len, 48, 100, &opt, &n, &err), RT_EOK);
  assert_int_equal(opt.leaf_size, 7);
  assert_int_equal(opt.max_depth, 3);
  assert_int_equal(opt.uv_bounds, RT_UV_FULL);
  assert_int_equal(opt.invalid, RT_INVALID_SEPARATE);
  assert_int_equal(opt.want, RT_WANT_LEAVES | RT_WANT_NODE_BOUNDS);
  assert_int_equal(opt.leaf_order, RT_LEAF_ORDER_INDEX);
}

/* Each refusal names what to change. */
static void expect_refusal(const uint8_t *meta, size_t len, uint64_t data_len,
                           uint32_t max_rays, rt_code_t code,
                           const char *needle) {
  rt_options_t opt;
  uint32_t n;
  rt_error_t err;
  assert_int_equal(decode(meta, len, data_len, max_rays, &opt, &n, &err), code);
  assert_int_equal(err.code, code);
  if (strstr(err.msg, needle) == NULL)
    fail_msg("'%s' does not mention '%s'", err.msg, needle);
}

static void test_decode_refusals(void **state) {
  (void)state;
  uint8_t meta[64];
  /* Not a protobuf message at all. */
  static const uint8_t junk[] = {0xff, 0xff, 0xff, 0xff, 0x0f};
  expect_refusal(junk, sizeof(junk), 0, 100, RT_EPROTOCOL, "BuildRequest");
  /* n_rays missing: a required field. */
  expect_refusal(meta, 0, 0, 100, RT_EPROTOCOL, "BuildRequest");
  size_t len = pack_request(meta, 101, NULL);
  expect_refusal(meta, len, 24 * 101, 100, RT_ETOO_LARGE, "--max-rays");
  len = pack_request(meta, 10, NULL);
  expect_refusal(meta, len, 239, 100, RT_EINVALID_ARGUMENT, "240");
  expect_refusal(meta, len, 0, 100, RT_EINVALID_ARGUMENT, "24 * 10");
  Raytree__Options o = RAYTREE__OPTIONS__INIT;
  o.has_leaf_size = 1;
  o.leaf_size = 0;
  len = pack_request(meta, 10, &o);
  expect_refusal(meta, len, 240, 100, RT_EINVALID_ARGUMENT, "leaf_size");
  o = (Raytree__Options)RAYTREE__OPTIONS__INIT;
  o.has_max_depth = 1;
  o.max_depth = RT_MAX_DEPTH + 1;
  len = pack_request(meta, 10, &o);
  expect_refusal(meta, len, 240, 100, RT_EINVALID_ARGUMENT, "max_depth");
  /* An enum value the schema does not have (a newer or broken client). */
  o = (Raytree__Options)RAYTREE__OPTIONS__INIT;
  o.has_leaf_order = 1;
  o.leaf_order = (Raytree__LeafOrder)5;
  len = pack_request(meta, 10, &o);
  expect_refusal(meta, len, 240, 100, RT_EINVALID_ARGUMENT, "leaf_order");
}

/* A small real tree, encoded, then read back the way a client would. */
static void test_encode_tree(void **state) {
  (void)state;
  rt_rays_t r;
  assert_int_equal(rt_rays_alloc(&r, 3000), 0);
  rt_rays_generate(&r, RT_DIST_UNIFORM, 5);
  rt_batch_t b = rt_rays_batch(&r);
  rt_options_t opt;
  rt_options_default(&opt);
  opt.leaf_size = 16;
  opt.want |= RT_WANT_NODE_BOUNDS;
  rt_tree_t t;
  rt_error_t err;
  assert_int_equal(rt_reference_build(&b, &opt, &t, &err), RT_EOK);
  rt_encoded_t e;
  assert_int_equal(rt_proto_encode_tree(&t, 42, 0.5, &e, &err), RT_EOK);
  rt_frame_header_t h;
  assert_int_equal(rt_frame_header_read(e.head, &h, &err), RT_EOK);
  assert_int_equal(h.type, RT_MSG_BUILD_RESPONSE);
  assert_int_equal(h.request_id, 42);
  assert_int_equal(h.meta_len, e.head_len - RT_FRAME_HEADER_SIZE);
  assert_true(h.data_len == e.data_len);
  /* The data section as the wire carries it: the parts, in order. */
  uint8_t *data = malloc(e.data_len + 1);
  uint64_t at = 0;
  for (int i = 0; i < e.n_parts; i++) {
    memcpy(data + at, e.part[i].base, e.part[i].len);
    at += e.part[i].len;
  }
  assert_true(at == e.data_len);
  Raytree__BuildResponse *m = raytree__build_response__unpack(
      NULL, h.meta_len, e.head + RT_FRAME_HEADER_SIZE);
  assert_non_null(m);
  assert_int_equal(m->n_valid, t.n_valid);
  assert_int_equal(m->n_nodes, t.n_nodes);
  assert_int_equal(m->n_leaves, t.n_leaves);
  assert_int_equal(m->n_arrays, 9); /* all but invalid (reject) */
  const void *want_base[] = {t.perm,        t.first,       t.count,
                             t.child_first, t.child_count, t.level,
                             t.cell,        t.leaves,      t.node_bounds};
  for (size_t i = 0; i < m->n_arrays; i++) {
    const Raytree__Array *a = m->arrays[i];
    assert_true(a->offset % RT_FRAME_ALIGN == 0);
    size_t elem = a->dtype[2] - '0';
    assert_true(a->offset + a->count * elem <= e.data_len);
    assert_memory_equal(data + a->offset, want_base[i], a->count * elem);
  }
  assert_string_equal(m->arrays[0]->name, "perm");
  assert_string_equal(m->arrays[8]->name, "node_bounds");
  assert_true(m->arrays[8]->count == 10ull * t.n_nodes);
  assert_string_equal(m->timings[m->n_timings - 1]->phase, "server");
  assert_true(m->timings[m->n_timings - 1]->seconds == 0.5);
  raytree__build_response__free_unpacked(m, NULL);
  free(data);
  rt_encoded_free(&e);
  rt_tree_free(&t);
  rt_rays_free(&r);
}

static void test_encode_error_and_pong(void **state) {
  (void)state;
  rt_encoded_t e;
  assert_int_equal(rt_proto_encode_error(RT_EBUSY, "retry later", 9, &e),
                   RT_EOK);
  rt_frame_header_t h;
  rt_error_t err;
  assert_int_equal(rt_frame_header_read(e.head, &h, &err), RT_EOK);
  assert_int_equal(h.type, RT_MSG_ERROR);
  assert_int_equal(h.request_id, 9);
  assert_true(h.data_len == 0);
  Raytree__Error *m =
      raytree__error__unpack(NULL, h.meta_len, e.head + RT_FRAME_HEADER_SIZE);
  assert_non_null(m);
  assert_string_equal(m->code, "BUSY");
  assert_string_equal(m->message, "retry later");
  raytree__error__free_unpacked(m, NULL);
  rt_encoded_free(&e);
  /* A Pong echoes the Ping's meta byte for byte, even if it is junk. */
  static const uint8_t ping[] = {0x0a, 0x03, 'a', 'b', 'c', 0xff};
  assert_int_equal(rt_proto_encode_pong(ping, sizeof(ping), 3, &e), RT_EOK);
  assert_int_equal(rt_frame_header_read(e.head, &h, &err), RT_EOK);
  assert_int_equal(h.type, RT_MSG_PONG);
  assert_int_equal(h.meta_len, sizeof(ping));
  assert_memory_equal(e.head + RT_FRAME_HEADER_SIZE, ping, sizeof(ping));
  rt_encoded_free(&e);
}

static void test_encode_info_and_stats(void **state) {
  (void)state;
  const rt_proto_named_t limits[] = {{"max_rays", 5}, {"queue_depth", 2}};
  rt_proto_info_t info = {"dev", 1, limits, 2};
  rt_encoded_t e;
  assert_int_equal(rt_proto_encode_info(&info, 1, &e), RT_EOK);
  Raytree__Info *m = raytree__info__unpack(
      NULL, e.head_len - RT_FRAME_HEADER_SIZE, e.head + RT_FRAME_HEADER_SIZE);
  assert_non_null(m);
  assert_string_equal(m->version, RT_VERSION);
  assert_string_equal(m->device_type, "GPU");
  assert_int_equal(m->n_limits, 2);
  assert_string_equal(m->limits[1]->name, "queue_depth");
  assert_true(m->limits[1]->value == 2);
  raytree__info__free_unpacked(m, NULL);
  rt_encoded_free(&e);
  const rt_proto_named_t counters[] = {{"builds", 11}};
  const double bounds[] = {1.0, 2.0};
  const uint64_t counts[] = {3, 4, 5};
  rt_proto_stats_t st = {counters, 1, bounds, counts, 2, 6, 7, 8.5, 41.25};
  assert_int_equal(rt_proto_encode_stats(&st, 2, &e), RT_EOK);
  Raytree__Stats *s = raytree__stats__unpack(
      NULL, e.head_len - RT_FRAME_HEADER_SIZE, e.head + RT_FRAME_HEADER_SIZE);
  assert_non_null(s);
  assert_int_equal(s->n_counters, 1);
  assert_true(s->counters[0]->value == 11);
  assert_int_equal(s->n_latency_counts, 3);
  assert_true(s->latency_counts[2] == 5);
  assert_int_equal(s->queue_depth, 6);
  assert_int_equal(s->connections, 7);
  assert_true(s->uptime_s == 8.5);
  assert_true(s->has_latency_sum_ms && s->latency_sum_ms == 41.25);
  raytree__stats__free_unpacked(s, NULL);
  rt_encoded_free(&e);
}

int main(void) {
  const struct CMUnitTest tests[] = {
      cmocka_unit_test(test_decode_defaults),
      cmocka_unit_test(test_decode_options),
      cmocka_unit_test(test_decode_refusals),
      cmocka_unit_test(test_encode_tree),
      cmocka_unit_test(test_encode_error_and_pong),
      cmocka_unit_test(test_encode_info_and_stats),
  };
  return cmocka_run_group_tests(tests, NULL, NULL);
}
