/* A libFuzzer target for the C client's answer decoder (client/lib/
 * client.c), as tests/fuzz_decode.c is the daemon's: the client sends a
 * request over a real Unix socket and reads the fuzzed bytes as the
 * daemon's answer. Whatever comes, a call either fails with a code and a
 * message, or succeeds with a tree that passes rt_tree_check and that can
 * be walked the way a renderer walks it (every leaf's rays, every node's
 * children, perm, invalid and node_bounds whole) under ASan and UBSan.
 *
 * Input layout: byte 0 is the number of rays sent (0 .. 15, low 4 bits)
 * and the call (bits 4..5: build, ping, info, stats); byte 1 the build's
 * options (bits 0..2 want, bit 3 leaf_order = index, bit 4 invalid =
 * separate); the rest is the byte stream the fake daemon answers with
 * (the client's first request id is 1). The seeds in tests/corpus/client/
 * come from this file's generator:
 *
 *   cc -DFUZZ_CLIENT_GEN -Iinclude -Iproto -Ibuild/proto tests/fuzz_client.c \
 *     build/libraytree_client.a -lprotobuf-c -o /tmp/gen && /tmp/gen DIR */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

#include "proto/codec.h"
#include "proto/frame.h"
#include "raytree/client.h"

#define CHECK(cond)                                                            \
  do {                                                                         \
    if (!(cond)) {                                                             \
      fprintf(stderr, "fuzz_client: %s:%d: check failed: %s\n", __FILE__,      \
              __LINE__, #cond);                                                \
      abort();                                                                 \
    }                                                                          \
  } while (0)

#ifndef FUZZ_CLIENT_GEN

/* The options byte 1 names. */
static void options_of(uint8_t b, rt_options_t *opt) {
  rt_options_default(opt);
  opt->want = b & 7u;
  opt->leaf_order = b & 8 ? RT_LEAF_ORDER_INDEX : RT_LEAF_ORDER_KEY;
  opt->invalid = b & 16 ? RT_INVALID_SEPARATE : RT_INVALID_REJECT;
}

static int g_listen = -1;
static char g_path[108];

/* One listener for the whole run, in a fresh directory. */
static void listen_once(void) {
  if (g_listen >= 0)
    return;
  char dir[] = "/tmp/raytree-fuzz-client-XXXXXX";
  CHECK(mkdtemp(dir) != NULL);
  snprintf(g_path, sizeof(g_path), "%s/fake.sock", dir);
  struct sockaddr_un sa = {0};
  sa.sun_family = AF_UNIX;
  snprintf(sa.sun_path, sizeof(sa.sun_path), "%s", g_path);
  g_listen = socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
  CHECK(g_listen >= 0);
  CHECK(bind(g_listen, (struct sockaddr *)&sa, sizeof(sa)) == 0);
  CHECK(listen(g_listen, 4) == 0);
}

/* What a renderer reads off an accepted tree, every byte of it: ASan
 * reports a read outside an array, CHECK a value outside its range. */
static void walk(const rt_tree_t *t) {
  rt_error_t err;
  CHECK(rt_tree_check(t, &err) == RT_EOK);
  volatile uint64_t sum = 0;
  for (uint32_t l = 0; t->leaves && t->first && l < t->n_leaves; l++) {
    uint32_t node = t->leaves[l];
    CHECK(node < t->n_nodes);
    for (uint32_t i = 0; i < t->count[node]; i++)
      CHECK(t->perm[t->first[node] + i] < t->n_rays);
  }
  for (uint32_t i = 0; t->first && i < t->n_nodes; i++)
    for (uint32_t c = 0; c < t->child_count[i]; c++)
      sum += t->count[t->child_first[i] + c] + t->level[i] + t->cell[i];
  for (uint32_t i = 0; i < t->n_invalid; i++)
    CHECK(t->invalid[i] < t->n_rays);
  for (size_t i = 0; t->node_bounds && i < 10 * (size_t)t->n_nodes; i++)
    sum += t->node_bounds[i] > 0;
  (void)sum;
}

/* The call byte 0 names, against the answer already in the socket. */
static void call(rt_client_t *c, const uint8_t *data, size_t size) {
  static float rays[16 * 3];
  rt_error_t err;
  rt_code_t rc;
  unsigned what = size > 0 ? (data[0] >> 4) & 3 : 0;
  if (what == 0) {
    rt_options_t opt;
    options_of(size > 1 ? data[1] : 0, &opt);
    rt_batch_t b = {rays, rays, size > 0 ? data[0] & 15u : 0};
    rt_tree_t t;
    rc = rt_client_build(c, &b, &opt, &t, &err);
    if (rc == RT_EOK) {
      CHECK(t.n_rays == b.n);
      walk(&t);
    } else
      CHECK(t.perm == NULL && t.first == NULL && t.leaves == NULL);
    rt_tree_free(&t);
  } else if (what == 1) {
    rc = rt_client_ping(c, &err);
  } else if (what == 2) {
    rt_info_t info;
    rc = rt_client_info(c, &info, &err);
    CHECK(memchr(info.device_name, 0, sizeof(info.device_name)) != NULL);
  } else {
    uint64_t v;
    rc = rt_client_stat(c, "builds", &v, &err);
  }
  CHECK(err.code == rc);
  CHECK(rc == RT_EOK ? err.msg[0] == '\0' : err.msg[0] != '\0');
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
  listen_once();
  rt_error_t err;
  rt_client_t *c = rt_client_connect_timeout(g_path, 2000, &err);
  CHECK(c != NULL);
  int fd = accept(g_listen, NULL, NULL);
  CHECK(fd >= 0);
  /* The whole answer, then EOF: it fits the socket's buffer (make fuzz
   * caps inputs), so the client never waits on a length that lies. */
  size_t off = size < 2 ? size : 2;
  while (off < size) {
    ssize_t w = send(fd, data + off, size - off, MSG_NOSIGNAL);
    CHECK(w > 0);
    off += (size_t)w;
  }
  shutdown(fd, SHUT_WR);
  call(c, data, size);
  rt_client_close(c);
  close(fd);
  return 0;
}

#else /* the seed generator */

static void put(const char *dir, const char *name, uint8_t b0, uint8_t b1,
                rt_encoded_t *e) {
  char path[512];
  snprintf(path, sizeof(path), "%s/%s", dir, name);
  FILE *f = fopen(path, "wb");
  CHECK(f != NULL);
  fputc(b0, f), fputc(b1, f);
  fwrite(e->head, 1, e->head_len, f);
  for (int i = 0; i < e->n_parts; i++)
    fwrite(e->part[i].base, 1, e->part[i].len, f);
  fclose(f);
  rt_encoded_free(e);
}

/* Four rays, root 1 split into nodes 6 and 7, as tests/test_client.c's
 * small tree; with node bounds, and with one ray invalid when asked. */
static void split_tree(const char *dir, const char *name, uint8_t opts) {
  uint32_t perm[4] = {0, 1, 2, 3}, first[8] = {0, 0, 4, 4, 4, 4, 0, 2};
  uint32_t count[8] = {0, 4, 0, 0, 0, 0, 2, 2}, child_first[8] = {0, 6};
  uint8_t child_count[8] = {0, 2}, level[8] = {0, 0, 0, 0, 0, 0, 1, 1};
  uint64_t cell[8] = {0, 1, 2, 3, 4, 5, 1 << 5 | 3, 1 << 5 | 17};
  uint32_t leaves[2] = {6, 7}, invalid[1] = {4};
  float bounds[80] = {0};
  rt_tree_t t = {0};
  t.n_rays = opts & 16 ? 5 : 4, t.n_valid = 4, t.perm = perm;
  t.n_nodes = 8, t.first = first, t.count = count;
  t.child_first = child_first, t.child_count = child_count;
  t.level = level, t.cell = cell, t.depth = 1;
  t.n_leaves = 2, t.leaves = leaves;
  if (opts & 4)
    t.node_bounds = bounds;
  if (opts & 16)
    t.n_invalid = 1, t.invalid = invalid;
  rt_encoded_t e;
  rt_error_t err;
  CHECK(rt_proto_encode_tree(&t, 1, 0.001, &e, &err) == RT_EOK);
  put(dir, name, (uint8_t)t.n_rays, opts, &e);
}

int main(int argc, char **argv) {
  if (argc != 2) {
    fprintf(stderr, "usage: gen DIR\n");
    return 2;
  }
  const char *dir = argv[1];
  split_tree(dir, "split", 3);
  split_tree(dir, "split-index-bounds", 3 | 4 | 8);
  split_tree(dir, "split-invalid", 3 | 16);
  uint32_t first[6] = {0}, count[6] = {0}, zero[6] = {0};
  uint8_t zero8[6] = {0};
  uint64_t cell[6] = {0, 1, 2, 3, 4, 5};
  rt_tree_t t = {0};
  t.n_nodes = 6, t.first = first, t.count = count, t.child_first = zero;
  t.child_count = zero8, t.level = zero8, t.cell = cell;
  rt_encoded_t e;
  rt_error_t err;
  CHECK(rt_proto_encode_tree(&t, 1, 0, &e, &err) == RT_EOK);
  put(dir, "empty", 0, 3, &e);
  CHECK(rt_proto_encode_pong(NULL, 0, 1, &e) == RT_EOK);
  put(dir, "pong", 1 << 4, 0, &e);
  const rt_proto_named_t limits[] = {{"max_rays", 5000}, {"max_depth", 11}};
  rt_proto_info_t info = {"Fake Device", 1, limits, 2};
  CHECK(rt_proto_encode_info(&info, 1, &e) == RT_EOK);
  put(dir, "info", 2 << 4, 0, &e);
  CHECK(rt_proto_encode_error(RT_EBUSY, "the queue is full", 1, &e) == RT_EOK);
  put(dir, "error", 4, 3, &e);
  return 0;
}

#endif
