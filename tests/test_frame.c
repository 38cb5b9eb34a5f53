/* Unit tests of the frame header (proto/frame.c), in the manner of h2o's
 * unit tests: exact bytes on the wire, every field at its extremes, and
 * every way a header can be wrong. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include <cmocka.h>

#include "proto/frame.h"

/* The layout of docs/PROTOCOL.md, written out by hand: magic, then
 * little-endian version, type, request id, meta length, data length. */
static void test_header_bytes(void **state) {
  (void)state;
  rt_frame_header_t h = {1, RT_MSG_BUILD_REQUEST, 0x04030201u, 0x0a090807u,
                         0x1211100f0e0d0c0bull};
  uint8_t buf[RT_FRAME_HEADER_SIZE];
  rt_frame_header_write(buf, &h);
  static const uint8_t want[RT_FRAME_HEADER_SIZE] = {
      'R',  'T',  'R',  'E',  0x01, 0x00, 0x01, 0x00, 0x01, 0x02, 0x03, 0x04,
      0x07, 0x08, 0x09, 0x0a, 0x0b, 0x0c, 0x0d, 0x0e, 0x0f, 0x10, 0x11, 0x12};
  assert_memory_equal(buf, want, sizeof(want));
}

static void test_round_trip_extremes(void **state) {
  (void)state;
  const rt_frame_header_t cases[] = {
      {RT_PROTOCOL_VERSION, 0, 0, 0, 0},
      {RT_PROTOCOL_VERSION, 0xffff, UINT32_MAX, UINT32_MAX, UINT64_MAX},
      {RT_PROTOCOL_VERSION, RT_MSG_PONG, 1, 1u << 20, 24ull << 31},
  };
  for (size_t i = 0; i < sizeof(cases) / sizeof(*cases); i++) {
    uint8_t buf[RT_FRAME_HEADER_SIZE];
    rt_frame_header_write(buf, &cases[i]);
    rt_frame_header_t back;
    rt_error_t err;
    assert_int_equal(rt_frame_header_read(buf, &back, &err), RT_EOK);
    assert_int_equal(back.version, cases[i].version);
    assert_int_equal(back.type, cases[i].type);
    assert_int_equal(back.request_id, cases[i].request_id);
    assert_int_equal(back.meta_len, cases[i].meta_len);
    assert_true(back.data_len == cases[i].data_len);
  }
}

static void test_bad_magic(void **state) {
  (void)state;
  rt_frame_header_t h = {RT_PROTOCOL_VERSION, RT_MSG_PING, 7, 0, 0};
  uint8_t buf[RT_FRAME_HEADER_SIZE];
  for (int byte = 0; byte < 4; byte++) {
    rt_frame_header_write(buf, &h);
    buf[byte] ^= 0x20; /* "rTRE", "RtRE", ... */
    rt_frame_header_t back;
    rt_error_t err;
    assert_int_equal(rt_frame_header_read(buf, &back, &err), RT_EPROTOCOL);
    assert_int_equal(err.code, RT_EPROTOCOL);
    assert_non_null(strstr(err.msg, "'RTRE'"));
  }
}

static void test_bad_version(void **state) {
  (void)state;
  for (unsigned v = 0; v < 4; v++) {
    if (v == RT_PROTOCOL_VERSION)
      continue;
    rt_frame_header_t h = {(uint16_t)v, RT_MSG_PING, 7, 0, 0};
    uint8_t buf[RT_FRAME_HEADER_SIZE];
    rt_frame_header_write(buf, &h);
    rt_frame_header_t back;
    rt_error_t err;
    assert_int_equal(rt_frame_header_read(buf, &back, &err), RT_EPROTOCOL);
    assert_non_null(strstr(err.msg, "not supported"));
    /* The request id is read all the same, so the refusal can echo it. */
    assert_int_equal(back.request_id, 7);
  }
}

static void test_type_names(void **state) {
  (void)state;
  assert_string_equal(rt_msg_type_name(RT_MSG_BUILD_REQUEST), "BUILD_REQUEST");
  assert_string_equal(rt_msg_type_name(RT_MSG_STATS), "STATS");
  assert_string_equal(rt_msg_type_name(RT_MSG_PONG), "PONG");
  assert_string_equal(rt_msg_type_name(0), "UNKNOWN");
  assert_string_equal(rt_msg_type_name(10), "UNKNOWN");
  assert_string_equal(rt_msg_type_name(0xffff), "UNKNOWN");
}

static void test_align(void **state) {
  (void)state;
  assert_true(rt_frame_align(0) == 0);
  assert_true(rt_frame_align(1) == RT_FRAME_ALIGN);
  assert_true(rt_frame_align(RT_FRAME_ALIGN) == RT_FRAME_ALIGN);
  assert_true(rt_frame_align(RT_FRAME_ALIGN + 1) == 2 * RT_FRAME_ALIGN);
  assert_true(rt_frame_align(4000000001ull) % RT_FRAME_ALIGN == 0);
}

int main(void) {
  const struct CMUnitTest tests[] = {
      cmocka_unit_test(test_header_bytes),
      cmocka_unit_test(test_round_trip_extremes),
      cmocka_unit_test(test_bad_magic),
      cmocka_unit_test(test_bad_version),
      cmocka_unit_test(test_type_names),
      cmocka_unit_test(test_align),
  };
  return cmocka_run_group_tests(tests, NULL, NULL);
}
