/* A libFuzzer target for the wire protocol's decode and encode side
 * (docs/PROTOCOL.md): the 24-byte frame header, the BuildRequest decoder
 * with its limits, the raw protobuf-c unpackers of every message of
 * proto/raytree.proto, and the encoders of Error, Pong, Info, Stats and
 * BuildResponse frames, each checked by reading back what it wrote.
 *
 *   clang -g -O1 -fsanitize=fuzzer,address,undefined -Iserver -Ibuild/proto \
 *     tests/fuzz_decode.c server/frame.c server/proto_io.c server/rt_error.c \
 *     server/contract.c server/stats.c build/proto/raytree.pb-c.c \
 *     -lprotobuf-c -lm -o build/fuzz_decode
 *   build/fuzz_decode -max_total_time=60 -max_len=4096 build/fuzz-corpus
 *
 * Input layout: bytes 0..23 are a frame header (zero-padded when the input
 * is shorter); the rest is the frame body: meta_len bytes of meta (clamped
 * to what is there), then whatever follows, used as the data section and as
 * the source of the encoders' inputs. The header's type picks the message
 * the meta is unpacked as; a header that does not read (bad magic or
 * version) or an unknown type unpacks the body as every message. A broken
 * invariant calls abort(), which libFuzzer reports as a crash. */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "proto/codec.h"
#include "proto/frame.h"
#include "proto/raytree.pb-c.h"
#include "raytree/error.h"
#include "server/daemon/stats.h"

#define CHECK(cond)                                                            \
  do {                                                                         \
    if (!(cond)) {                                                             \
      fprintf(stderr, "fuzz_decode: %s:%d: check failed: %s\n", __FILE__,      \
              __LINE__, #cond);                                                \
      abort();                                                                 \
    }                                                                          \
  } while (0)

/* A little reader over the fuzzed bytes that yields zeros once they run
 * out, so every input drives every step. */
typedef struct {
  const uint8_t *p;
  size_t n, at;
} src_t;

static uint8_t take8(src_t *s) {
  return s->at < s->n ? s->p[s->at++] : 0;
}

static uint32_t take32(src_t *s) {
  uint32_t v = 0;
  for (int i = 0; i < 4; i++)
    v |= (uint32_t)take8(s) << (8 * i);
  return v;
}

static uint64_t take64(src_t *s) {
  return (uint64_t)take32(s) | (uint64_t)take32(s) << 32;
}

/* Up to max bytes of the input as a NUL-terminated string (malloc'ed). */
static char *take_str(src_t *s, size_t max) {
  size_t len = take8(s);
  len = len * 16 + take8(s) % 16;
  if (len > max)
    len = max;
  if (len > s->n - s->at)
    len = s->n - s->at;
  char *str = malloc(len + 1);
  if (str == NULL)
    abort();
  memcpy(str, s->p + s->at, len);
  str[len] = '\0';
  s->at += len;
  return str;
}

/* err must hold the code that came back and a message a person can read. */
static void check_error(rt_code_t rc, const rt_error_t *err) {
  CHECK(err->code == rc);
  CHECK(memchr(err->msg, '\0', sizeof(err->msg)) != NULL);
  CHECK(err->msg[0] != '\0');
}

/* A successfully unpacked message packs back to its announced size. */
static void check_repack(const ProtobufCMessage *m) {
  size_t want = protobuf_c_message_get_packed_size(m);
  uint8_t *buf = malloc(want ? want : 1);
  if (buf == NULL)
    abort();
  CHECK(protobuf_c_message_pack(m, buf) == want);
  free(buf);
}

/* Unpacks meta as one message type, touches it, repacks it, frees it. */
#define UNPACK(Type, lower, meta, len)                                         \
  do {                                                                         \
    Raytree__##Type *_m = raytree__##lower##__unpack(NULL, len, meta);         \
    if (_m != NULL) {                                                          \
      check_repack(&_m->base);                                                 \
      raytree__##lower##__free_unpacked(_m, NULL);                             \
    }                                                                          \
  } while (0)

/* A BuildResponse as a client reads it: every array's bytes must lie inside
 * the data section, with the sizes its dtype implies. Only a check that
 * nothing overflows; a hostile meta is allowed to fail it. */
static void walk_build_response(const uint8_t *meta, size_t len,
                                uint64_t data_len) {
  Raytree__BuildResponse *r = raytree__build_response__unpack(NULL, len, meta);
  if (r == NULL)
    return;
  check_repack(&r->base);
  volatile size_t sink = 0;
  for (size_t i = 0; i < r->n_arrays; i++) {
    const Raytree__Array *a = r->arrays[i];
    CHECK(a != NULL && a->name != NULL && a->dtype != NULL);
    unsigned elem = !strcmp(a->dtype, "<u1")   ? 1
                    : !strcmp(a->dtype, "<u8") ? 8
                                               : 4;
    int fits = a->count <= UINT64_MAX / elem && a->offset <= data_len &&
               a->count * elem <= data_len - a->offset;
    sink += (size_t)fits + strlen(a->name);
  }
  for (size_t i = 0; i < r->n_timings; i++)
    sink += strlen(r->timings[i]->phase);
  for (size_t i = 0; i < r->n_root_bounds; i++)
    sink += r->root_bounds[i] == r->root_bounds[i];
  (void)sink;
  raytree__build_response__free_unpacked(r, NULL);
}

static void unpack_all(const uint8_t *meta, size_t len, uint64_t data_len) {
  UNPACK(Options, options, meta, len);
  UNPACK(BuildRequest, build_request, meta, len);
  UNPACK(Array, array, meta, len);
  UNPACK(Timing, timing, meta, len);
  walk_build_response(meta, len, data_len);
  UNPACK(Error, error, meta, len);
  UNPACK(InfoRequest, info_request, meta, len);
  UNPACK(Limit, limit, meta, len);
  UNPACK(Info, info, meta, len);
  UNPACK(StatsRequest, stats_request, meta, len);
  UNPACK(Counter, counter, meta, len);
  UNPACK(Stats, stats, meta, len);
  UNPACK(Ping, ping, meta, len);
}

/* rt_proto_decode_build as the daemon calls it, with a small limit, and
 * the contract of its answer. */
static void fuzz_decode_build(const uint8_t *meta, size_t len,
                              uint64_t data_len, uint32_t max_rays) {
  rt_proto_limits_t limits = {max_rays};
  rt_options_t opt;
  memset(&opt, 0xa5, sizeof(opt));
  uint32_t n = 0xdeadbeef;
  rt_error_t err = {0};
  rt_code_t rc =
      rt_proto_decode_build(meta, len, data_len, &limits, &opt, &n, &err);
  switch (rc) {
  case RT_EOK: {
    CHECK(n <= max_rays);
    CHECK(data_len == 24 * (uint64_t)n);
    rt_error_t again = {0};
    CHECK(rt_options_check(&opt, &again) == RT_EOK);
    CHECK(opt.leaf_size >= 1 && opt.leaf_size <= RT_MAX_LEAF_SIZE);
    CHECK(opt.max_depth <= RT_MAX_DEPTH);
    break;
  }
  case RT_ETOO_LARGE:
    CHECK(n > max_rays);
    check_error(rc, &err);
    break;
  case RT_EINVALID_ARGUMENT:
    /* The ray count is checked first (docs/PROTOCOL.md section 4.1), and a
     * data section of the wrong size before any option. */
    CHECK(n <= max_rays);
    if (data_len != 24 * (uint64_t)n)
      CHECK(strstr(err.msg, "the data section must hold") != NULL);
    check_error(rc, &err);
    break;
  case RT_EPROTOCOL:
    check_error(rc, &err);
    break;
  default:
    CHECK(!"rt_proto_decode_build returned an unexpected code");
  }
}

/* The shared-memory decoders: a success keeps the limits; every refusal
 * has its message. */
static void fuzz_decode_shm(const uint8_t *meta, size_t len,
                            uint32_t max_rays) {
  rt_proto_limits_t limits = {max_rays};
  rt_proto_shm_build_t req;
  rt_options_t opt;
  rt_error_t err = {0};
  rt_code_t rc =
      rt_proto_decode_shm_build(meta, len, &limits, &req, &opt, &err);
  if (rc == RT_EOK)
    CHECK(req.n_rays <= max_rays && rt_options_check(&opt, &err) == RT_EOK);
  else
    check_error(rc, &err);
  uint64_t size;
  uint32_t region;
  if ((rc = rt_proto_decode_register(meta, len, &size, &err)) != RT_EOK)
    check_error(rc, &err);
  if ((rc = rt_proto_decode_unregister(meta, len, &region, &err)) != RT_EOK)
    check_error(rc, &err);
}

/* The encoded head must read back as the frame it claims to be. */
static void check_head(const rt_encoded_t *e, unsigned type, uint32_t id,
                       uint64_t data_len) {
  CHECK(e->head != NULL && e->head_len >= RT_FRAME_HEADER_SIZE);
  rt_frame_header_t h;
  rt_error_t err = {0};
  CHECK(rt_frame_header_read(e->head, &h, &err) == RT_EOK);
  CHECK(h.version == RT_PROTOCOL_VERSION);
  CHECK(h.type == type);
  CHECK(h.request_id == id);
  CHECK(h.meta_len == e->head_len - RT_FRAME_HEADER_SIZE);
  CHECK(h.data_len == data_len);
  CHECK(e->data_len == data_len);
  uint64_t parts = 0;
  for (int i = 0; i < e->n_parts; i++)
    parts += e->part[i].len;
  CHECK(parts == data_len);
}

static void fuzz_encode_error(src_t *s) {
  /* Every code, and a few that are not one. */
  rt_code_t code = (rt_code_t)(take8(s) % (RT_E_COUNT + 2));
  uint32_t id = take32(s);
  char *msg = take_str(s, 600);
  rt_encoded_t e;
  CHECK(rt_proto_encode_error(code, msg, id, &e) == RT_EOK);
  check_head(&e, RT_MSG_ERROR, id, 0);
  CHECK(e.n_parts == 0);
  Raytree__Error *m = raytree__error__unpack(
      NULL, e.head_len - RT_FRAME_HEADER_SIZE, e.head + RT_FRAME_HEADER_SIZE);
  CHECK(m != NULL);
  CHECK(!strcmp(m->code, rt_code_name(code)));
  CHECK(!strcmp(m->message, msg));
  /* A client maps the wire name back to the code. */
  if ((unsigned)code < RT_E_COUNT)
    CHECK(rt_code_from_name(m->code) == code);
  else
    CHECK(rt_code_from_name(m->code) == RT_E_COUNT);
  raytree__error__free_unpacked(m, NULL);
  rt_encoded_free(&e);
  CHECK(e.head == NULL);
  free(msg);
}

static void fuzz_encode_pong(const uint8_t *meta, size_t len, uint32_t id) {
  rt_encoded_t e;
  CHECK(rt_proto_encode_pong(meta, len, id, &e) == RT_EOK);
  check_head(&e, RT_MSG_PONG, id, 0);
  CHECK(e.head_len == RT_FRAME_HEADER_SIZE + len);
  CHECK(len == 0 || !memcmp(e.head + RT_FRAME_HEADER_SIZE, meta, len));
  rt_encoded_free(&e);
}

static void fuzz_encode_info(src_t *s) {
  char *name = take_str(s, 200);
  static const char *const names[] = {"max_rays", "max_frame_bytes",
                                      "queue_depth", "idle_timeout_ms"};
  rt_proto_named_t limits[16];
  size_t n = take8(s) % 17;
  for (size_t i = 0; i < n; i++) {
    limits[i].name = names[i % 4];
    limits[i].value = take64(s);
  }
  rt_proto_info_t info = {name, take8(s) & 1, limits, n};
  uint32_t id = take32(s);
  rt_encoded_t e;
  CHECK(rt_proto_encode_info(&info, id, &e) == RT_EOK);
  check_head(&e, RT_MSG_INFO, id, 0);
  Raytree__Info *m = raytree__info__unpack(
      NULL, e.head_len - RT_FRAME_HEADER_SIZE, e.head + RT_FRAME_HEADER_SIZE);
  CHECK(m != NULL);
  CHECK(m->protocol_version == RT_PROTOCOL_VERSION);
  CHECK(!strcmp(m->device_name, name));
  CHECK(!strcmp(m->device_type, info.device_is_gpu ? "GPU" : "CPU"));
  CHECK(m->n_limits == n);
  for (size_t i = 0; i < n; i++) /* in the order given */
    CHECK(!strcmp(m->limits[i]->name, limits[i].name) &&
          m->limits[i]->value == limits[i].value);
  CHECK(m->n_options == 9 && !strcmp(m->options[8], "shm"));
  raytree__info__free_unpacked(m, NULL);
  rt_encoded_free(&e);
  free(name);
}

static void fuzz_encode_stats(src_t *s) {
  rt_stats_t st;
  memset(&st, 0, sizeof(st));
  for (int i = 0; i < RT_STAT_COUNT; i++)
    st.counter[i] = take8(s) & 1 ? take64(s) : take8(s);
  unsigned n_lat = take8(s) % 32;
  double want_sum = 0;
  for (unsigned i = 0; i < n_lat; i++) {
    /* Latencies from 0 to ~70 s, the overflow bucket included. */
    double ms = (double)take32(s) / 65536.0;
    rt_stats_latency(&st, ms);
    want_sum += ms;
  }
  CHECK(st.latency_sum_ms == want_sum); /* the same additions, in order */
  uint64_t sum = 0;
  for (int i = 0; i <= RT_LATENCY_BUCKETS; i++)
    sum += st.latency[i];
  CHECK(sum == n_lat);
  uint32_t qd = take32(s), conns = take32(s), id = take32(s);
  double up = (double)take32(s) / 1000.0;
  rt_stats_view_t v;
  rt_stats_view(&st, &v);
  v.msg.queue_depth = qd;
  v.msg.connections = conns;
  v.msg.uptime_s = up;
  rt_encoded_t e;
  CHECK(rt_proto_encode_stats(&v.msg, id, &e) == RT_EOK);
  check_head(&e, RT_MSG_STATS, id, 0);
  Raytree__Stats *m = raytree__stats__unpack(
      NULL, e.head_len - RT_FRAME_HEADER_SIZE, e.head + RT_FRAME_HEADER_SIZE);
  CHECK(m != NULL);
  CHECK(m->n_counters == RT_STAT_COUNT);
  for (int i = 0; i < RT_STAT_COUNT; i++) {
    CHECK(!strcmp(m->counters[i]->name, rt_stat_name((rt_stat_id_t)i)));
    CHECK(m->counters[i]->value == st.counter[i]);
  }
  CHECK(m->queue_depth == qd && m->connections == conns);
  CHECK(m->has_latency_sum_ms && m->latency_sum_ms == want_sum);
  CHECK(m->n_latency_bounds_ms == RT_LATENCY_BUCKETS);
  CHECK(m->n_latency_counts == RT_LATENCY_BUCKETS + 1);
  for (int i = 0; i < RT_LATENCY_BUCKETS; i++)
    CHECK(m->latency_bounds_ms[i] == 0.25 * (double)(1u << i));
  for (int i = 0; i <= RT_LATENCY_BUCKETS; i++)
    CHECK(m->latency_counts[i] == st.latency[i]);
  raytree__stats__free_unpacked(m, NULL);
  rt_encoded_free(&e);
}

/* rt_proto_encode_tree on a made-up tree (the encoder does not look inside
 * the arrays): the layout of docs/PROTOCOL.md, read back from the meta. */
#define FAKE_MAX 64

/* The made-up tree from s into *t, its arrays all views of one static
 * backing: perm always, the rest as the bits of the returned `want` say
 * (1 the nodes' arrays, 2 leaves, 4 invalid, 8 node_bounds). */
static unsigned fake_tree(src_t *s, rt_tree_t *t) {
  static uint8_t backing[FAKE_MAX * 2 * RT_DIMS * 4 + 8];
  memset(t, 0, sizeof(*t));
  unsigned want = take8(s);
  t->n_rays = take32(s);
  t->n_valid = take8(s) % FAKE_MAX;
  t->n_nodes = take8(s) % FAKE_MAX;
  t->n_leaves = take8(s) % FAKE_MAX;
  t->n_invalid = take8(s) % FAKE_MAX;
  t->depth = take8(s);
  t->perm = (uint32_t *)backing;
  if (want & 1) {
    t->first = t->count = t->child_first = (uint32_t *)backing;
    t->child_count = t->level = backing;
    t->cell = (uint64_t *)backing;
  }
  if (want & 2)
    t->leaves = (uint32_t *)backing;
  if (want & 4)
    t->invalid = (uint32_t *)backing;
  if (want & 8)
    t->node_bounds = (float *)backing;
  for (int f = 0; f < RT_ROOTS; f++)
    for (int k = 0; k < RT_DIMS; k++) {
      uint32_t lo = take32(s), hi = take32(s);
      memcpy(&t->root_bounds[f][0][k], &lo, 4);
      memcpy(&t->root_bounds[f][1][k], &hi, 4);
    }
  t->timings.total = (double)take32(s);
  return want;
}

/* The answer's arrays: those `want` asks for, in the documented order,
 * each at the padded end of the last, data_len bytes in all. */
static void check_tree_arrays(const Raytree__BuildResponse *r,
                              const rt_tree_t *t, unsigned want,
                              uint64_t data_len) {
  static const struct {
    const char *name, *dtype;
    unsigned size, want_bit;
  } order[] = {
      {"perm", "<u4", 4, 0},        {"first", "<u4", 4, 1},
      {"count", "<u4", 4, 1},       {"child_first", "<u4", 4, 1},
      {"child_count", "<u1", 1, 1}, {"level", "<u1", 1, 1},
      {"cell", "<u8", 8, 1},        {"leaves", "<u4", 4, 2},
      {"invalid", "<u4", 4, 4},     {"node_bounds", "<f4", 4, 8},
  };
  size_t k = 0;
  uint64_t at = 0;
  for (size_t i = 0; i < sizeof(order) / sizeof(*order); i++) {
    if (order[i].want_bit && !(want & order[i].want_bit))
      continue;
    CHECK(k < r->n_arrays);
    const Raytree__Array *a = r->arrays[k++];
    CHECK(!strcmp(a->name, order[i].name));
    CHECK(!strcmp(a->dtype, order[i].dtype));
    CHECK(a->offset == at && a->offset % RT_FRAME_ALIGN == 0);
    uint64_t count = !strcmp(a->name, "perm")          ? t->n_valid
                     : !strcmp(a->name, "leaves")      ? t->n_leaves
                     : !strcmp(a->name, "invalid")     ? t->n_invalid
                     : !strcmp(a->name, "node_bounds") ? 10ull * t->n_nodes
                                                       : t->n_nodes;
    CHECK(a->count == count);
    at += rt_frame_align(count * order[i].size);
  }
  CHECK(k == r->n_arrays);
  CHECK(at == data_len);
}

static void fuzz_encode_tree(src_t *s) {
  rt_tree_t t;
  unsigned want = fake_tree(s, &t);
  uint32_t id = take32(s);
  double server_s = (double)take32(s) / 1e6;

  rt_encoded_t e;
  rt_error_t err = {0};
  CHECK(rt_proto_encode_tree(&t, id, server_s, &e, &err) == RT_EOK);
  CHECK(e.n_parts <= RT_MAX_PARTS);
  check_head(&e, RT_MSG_BUILD_RESPONSE, id, e.data_len);
  CHECK(e.data_len % RT_FRAME_ALIGN == 0);
  Raytree__BuildResponse *r = raytree__build_response__unpack(
      NULL, e.head_len - RT_FRAME_HEADER_SIZE, e.head + RT_FRAME_HEADER_SIZE);
  CHECK(r != NULL);
  CHECK(r->n_rays == t.n_rays && r->n_valid == t.n_valid);
  CHECK(r->n_nodes == t.n_nodes && r->n_leaves == t.n_leaves);
  CHECK(r->n_invalid == t.n_invalid && r->depth == t.depth);
  CHECK(r->n_root_bounds == RT_ROOTS * 2 * RT_DIMS);
  CHECK(!memcmp(r->root_bounds, t.root_bounds, sizeof(t.root_bounds)));
  CHECK(r->n_timings == 9);
  CHECK(!strcmp(r->timings[8]->phase, "server"));
  CHECK(r->timings[8]->seconds == server_s);
  check_tree_arrays(r, &t, want, e.data_len);
  raytree__build_response__free_unpacked(r, NULL);
  rt_encoded_free(&e);
}

/* 1. The header: the first 24 bytes of the input, zero-padded, into hdr,
 * read into *h; what rt_frame_header_read returned. */
static rt_code_t fuzz_header(const uint8_t *data, size_t size,
                             uint8_t hdr[RT_FRAME_HEADER_SIZE],
                             rt_frame_header_t *h) {
  memset(hdr, 0, RT_FRAME_HEADER_SIZE);
  if (size > 0)
    memcpy(hdr, data,
           size < RT_FRAME_HEADER_SIZE ? size : RT_FRAME_HEADER_SIZE);
  memset(h, 0, sizeof(*h));
  rt_error_t err = {0};
  rt_code_t hrc = rt_frame_header_read(hdr, h, &err);
  if (hrc == RT_EOK) {
    /* A header that reads writes back to the same 24 bytes. */
    uint8_t again[RT_FRAME_HEADER_SIZE];
    rt_frame_header_write(again, h);
    CHECK(!memcmp(again, hdr, RT_FRAME_HEADER_SIZE));
    CHECK(h->version == RT_PROTOCOL_VERSION);
  } else {
    CHECK(hrc == RT_EPROTOCOL);
    check_error(hrc, &err);
    CHECK(memcmp(hdr, RT_FRAME_MAGIC, 4) != 0 ||
          (uint16_t)(hdr[4] | hdr[5] << 8) != RT_PROTOCOL_VERSION);
  }
  (void)rt_msg_type_name(h->type);
  return hrc;
}

/* 3. Decodes the meta as the message type says (0: none read), h the
 * header, hdr its bytes, rest_len the bytes after the meta. */
static void fuzz_decode_type(unsigned type, const uint8_t *meta,
                             size_t meta_len, const rt_frame_header_t *h,
                             const uint8_t *hdr, size_t rest_len) {
  uint32_t max_rays = 1 + hdr[8] % 64; /* a small --max-rays */
  switch (type) {
  case RT_MSG_BUILD_REQUEST:
    /* The fuzzed data_len, and the one the rest of the input implies. */
    fuzz_decode_build(meta, meta_len, h->data_len, max_rays);
    fuzz_decode_build(meta, meta_len, rest_len, max_rays);
    UNPACK(BuildRequest, build_request, meta, meta_len);
    UNPACK(Options, options, meta, meta_len);
    break;
  case RT_MSG_BUILD_RESPONSE:
    walk_build_response(meta, meta_len, h->data_len);
    UNPACK(Array, array, meta, meta_len);
    UNPACK(Timing, timing, meta, meta_len);
    break;
  case RT_MSG_ERROR:
    UNPACK(Error, error, meta, meta_len);
    break;
  case RT_MSG_INFO_REQUEST:
    UNPACK(InfoRequest, info_request, meta, meta_len);
    break;
  case RT_MSG_INFO:
    UNPACK(Info, info, meta, meta_len);
    UNPACK(Limit, limit, meta, meta_len);
    break;
  case RT_MSG_STATS_REQUEST:
    UNPACK(StatsRequest, stats_request, meta, meta_len);
    break;
  case RT_MSG_STATS:
    UNPACK(Stats, stats, meta, meta_len);
    UNPACK(Counter, counter, meta, meta_len);
    break;
  case RT_MSG_REGISTER_REGION:
  case RT_MSG_UNREGISTER_REGION:
  case RT_MSG_BUILD_SHM_REQUEST:
    fuzz_decode_shm(meta, meta_len, max_rays);
    UNPACK(ShmBuildRequest, shm_build_request, meta, meta_len);
    UNPACK(RegisterRegion, register_region, meta, meta_len);
    UNPACK(UnregisterRegion, unregister_region, meta, meta_len);
    UNPACK(Region, region, meta, meta_len);
    break;
  case RT_MSG_PING:
  case RT_MSG_PONG:
    UNPACK(Ping, ping, meta, meta_len);
    fuzz_encode_pong(meta, meta_len, h->request_id);
    break;
  default:
    /* No type to go by: everything, the build decoder included. */
    unpack_all(meta, meta_len, h->data_len);
    fuzz_decode_build(meta, meta_len, 24ull * (hdr[9] % 8), max_rays);
    break;
  }
}

/* 4. The encode side, from the bytes after the meta (rest). */
static void fuzz_encode_all(src_t *rest, const uint8_t *meta, size_t meta_len,
                            uint32_t request_id) {
  fuzz_encode_error(rest);
  fuzz_encode_pong(meta, meta_len, request_id ^ 0x5a5a5a5au);
  switch (take8(rest) % 3) {
  case 0:
    fuzz_encode_tree(rest);
    break;
  case 1:
    fuzz_encode_info(rest);
    break;
  default:
    fuzz_encode_stats(rest);
    break;
  }
  /* A client maps any wire name back to a code, or to "unknown". */
  char *name = take_str(rest, 64);
  rt_code_t c = rt_code_from_name(name);
  CHECK((unsigned)c <= RT_E_COUNT);
  if (c < RT_E_COUNT)
    CHECK(!strcmp(rt_code_name(c), name));
  free(name);
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
  uint8_t hdr[RT_FRAME_HEADER_SIZE];
  rt_frame_header_t h;
  rt_code_t hrc = fuzz_header(data, size, hdr, &h);

  /* 2. The body: meta_len bytes of meta (clamped), then the rest. */
  const uint8_t *body =
      size > RT_FRAME_HEADER_SIZE ? data + RT_FRAME_HEADER_SIZE : data + size;
  size_t body_len =
      size > RT_FRAME_HEADER_SIZE ? size - RT_FRAME_HEADER_SIZE : 0;
  size_t meta_len =
      hrc == RT_EOK && h.meta_len < body_len ? h.meta_len : body_len;
  /* A copy of its own size, so ASan sees any read past the meta. */
  uint8_t *meta = malloc(meta_len ? meta_len : 1);
  if (meta == NULL)
    abort();
  memcpy(meta, body, meta_len);
  src_t rest = {body + meta_len, body_len - meta_len, 0};

  fuzz_decode_type(hrc == RT_EOK ? h.type : 0, meta, meta_len, &h, hdr, rest.n);
  fuzz_encode_all(&rest, meta, meta_len, h.request_id);
  free(meta);
  return 0;
}
